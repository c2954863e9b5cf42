"""The paper's baselines as variants of the same pipeline: PoseNet+, MapNet and AtLoc.

Each is its authors' public network on a ResNet-34 trunk (timm's `resnet34`, average
pooled to 512 features), rebuilt here so it trains, exports and serves like EffLoc:

- `posenet`: PoseNet+ as MapNet's paper defines it (geomapnet's `models/posenet.py`,
  class PoseNet): fc 512 -> 2048, ReLU, dropout, fc_xyz / fc_wpqr, trained with the
  learned-weight loss (eq. 7 here; geomapnet's PoseNetCriterion).
- `mapnet`: the same network trained on tuples of frames of a walk with MapNet's
  relative-pose terms (geomapnet's MapNetCriterion, its PGO-free form: `loss.MapNetLoss`).
- `atloc`: AtLoc (BingCS/AtLoc's `network/atloc.py`): the same trunk and fc, then its
  non-local self-attention over the 2048 features (`AttentionBlock`) before dropout and
  the heads.

Two differences from the public code, both so that a served pose is deterministic:
dropout follows `self.training` (both repositories call `F.dropout` without it, which
leaves dropout on at test time unless their scripts set the rate to 0), and the
network outputs [t_norm, log q] as EffLoc does (their layout too).
"""

from __future__ import annotations

from dataclasses import dataclass

import timm
import torch
import torch.nn.functional as F
from torch import nn

TRUNK = "resnet34"
FEATURE_DIM = 2048


@dataclass(frozen=True)
class BaselineConfig:
    """One baseline: its trunk (a timm name), its head, and how it is trained."""

    timm_name: str
    attention: bool
    # "frames": one image per sample; "tuples": MapNet's tuples of a walk's frames.
    samples: str
    paper: str


BASELINES: dict[str, BaselineConfig] = {
    "posenet": BaselineConfig(TRUNK, attention=False, samples="frames",
                              paper="PoseNet+ (Kendall & Cipolla 2017, as Brahmbhatt et al. 2018 train it)"),
    "mapnet": BaselineConfig(TRUNK, attention=False, samples="tuples", paper="MapNet (Brahmbhatt et al. 2018)"),
    "atloc": BaselineConfig(TRUNK, attention=True, samples="frames", paper="AtLoc (Wang et al. 2020)"),
}


LABELS = {"posenet": "PoseNet+", "mapnet": "MapNet", "atloc": "AtLoc"}


class AttentionBlock(nn.Module):
    """AtLoc's non-local self-attention on a feature vector: g, theta, phi project the C
    features to C/8; the C/8 x C/8 affinity phi theta^T, softmaxed over its last axis,
    mixes g; W projects back and the input is added."""

    def __init__(self, channels: int):
        super().__init__()
        self.g = nn.Linear(channels, channels // 8)
        self.theta = nn.Linear(channels, channels // 8)
        self.phi = nn.Linear(channels, channels // 8)
        self.W = nn.Linear(channels // 8, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c = x.shape
        g = self.g(x).view(n, c // 8, 1)
        theta = self.theta(x).view(n, c // 8, 1).permute(0, 2, 1)
        phi = self.phi(x).view(n, c // 8, 1)
        affinity = F.softmax(torch.matmul(phi, theta), dim=-1)
        y = torch.matmul(affinity, g).view(n, c // 8)
        return self.W(y) + x


class BaselineRegressor(nn.Module):
    """Pooled trunk features -> [t_norm (3), log q (3)]: fc to 2048, ReLU, AtLoc's
    attention where the baseline has it, dropout, the two heads."""

    def __init__(self, in_features: int, attention: bool, dropout: float = 0.5, hidden: int = FEATURE_DIM):
        super().__init__()
        self.fc = nn.Linear(in_features, hidden)
        self.att = AttentionBlock(hidden) if attention else None
        self.fc_xyz = nn.Linear(hidden, 3)
        self.fc_wpqr = nn.Linear(hidden, 3)
        self.dropout = dropout

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.fc(features))
        if self.att is not None:
            x = self.att(x)
        x = F.dropout(x, p=self.dropout, training=self.training)
        return torch.cat([self.fc_xyz(x), self.fc_wpqr(x)], dim=1)


class Baseline(nn.Module):
    """Baseline(variant, img_size): image [N,3,S,S] -> pose [N,6] = [t_norm, log q], with
    EffLoc's interface (`variant`, `img_size`, `backbone`, `pose`, `feature_dim`)."""

    def __init__(self, variant: str, img_size: int = 256, dropout: float = 0.5):
        super().__init__()
        if variant not in BASELINES:
            raise ValueError(f"unknown baseline {variant!r}; choose one of {sorted(BASELINES)}")
        cfg = BASELINES[variant]
        self.variant, self.img_size = variant, img_size
        self.backbone = timm.create_model(cfg.timm_name, pretrained=False, num_classes=0)
        self.pose = BaselineRegressor(self.backbone.num_features, cfg.attention, dropout)
        # The public code's initialisation of what it adds to the trunk.
        for module in self.pose.modules():
            if isinstance(module, nn.Linear):
                nn.init.kaiming_normal_(module.weight)
                nn.init.zeros_(module.bias)

    @property
    def feature_dim(self) -> int:
        return self.backbone.num_features

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.pose(self.backbone(image))
