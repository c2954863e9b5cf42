"""EffLoc: a lightweight vision transformer for 6-DoF camera relocalization.

The network (`model`), the paper's loss (`loss`), the pose conventions shared by
training and evaluation (`pose`) and the self-describing ONNX export (`export`).
"""

from .model import EffLoc, VARIANTS, VariantConfig
from .loss import EffLocLoss

__all__ = ["EffLoc", "EffLocLoss", "VARIANTS", "VariantConfig"]
