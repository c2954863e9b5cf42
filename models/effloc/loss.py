"""The paper's loss, eq. (7): L1 on position and log-quaternion, balanced by learnable
alpha and beta (homoscedastic weighting, as in MapNet / AtLoc's AtLocCriterion)."""

from __future__ import annotations

import torch
from torch import nn


class EffLocLoss(nn.Module):
    """loss = |p - p^|_1 e^-alpha + alpha + |log q - log q^|_1 e^-beta + beta.

    Inputs are [N, 6] = [t_norm, log q] for prediction and target; the L1 terms are
    means over the batch and the three components, as in AtLoc.
    """

    def __init__(self, alpha: float = -5.0, beta: float = -1.0, learn_weights: bool = True):
        super().__init__()
        self.alpha = nn.Parameter(torch.tensor([alpha]), requires_grad=learn_weights)
        self.beta = nn.Parameter(torch.tensor([beta]), requires_grad=learn_weights)
        self.l1 = nn.L1Loss()

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        if pred.shape != target.shape or pred.shape[-1] != 6:
            raise ValueError(f"expected [N, 6] prediction and target, got {tuple(pred.shape)} and {tuple(target.shape)}")
        position = self.l1(pred[:, :3], target[:, :3])
        rotation = self.l1(pred[:, 3:], target[:, 3:])
        return (torch.exp(-self.alpha) * position + self.alpha
                + torch.exp(-self.beta) * rotation + self.beta).squeeze(0)
