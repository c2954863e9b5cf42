"""The paper's loss, eq. (7): L1 on position and log-quaternion, balanced by learnable
alpha and beta (homoscedastic weighting, as in MapNet / AtLoc's AtLocCriterion); and
MapNet's, which adds the same terms on relative poses within tuples of a walk's frames."""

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


class MapNetLoss(nn.Module):
    """MapNet's loss without pose-graph optimisation (geomapnet's MapNetCriterion, L_D of
    its eq. 2): eq. 7 on every frame of each tuple, plus the same form on the relative
    poses between consecutive frames of the tuple, computed as MapNet's `calc_vos_simple`
    does (differences of [t_norm, log q]), with its own learnable weights gamma_t, gamma_q.

    Inputs are [N, T, 6] for prediction and target: N tuples of T frames."""

    def __init__(self, alpha: float = 0.0, beta: float = -3.0, gamma: float = -3.0, learn_weights: bool = True):
        super().__init__()
        self.absolute = EffLocLoss(alpha, beta, learn_weights)
        self.gamma_t = nn.Parameter(torch.tensor([0.0]), requires_grad=learn_weights)
        self.gamma_q = nn.Parameter(torch.tensor([gamma]), requires_grad=learn_weights)
        self.l1 = nn.L1Loss()

    @property
    def alpha(self) -> nn.Parameter:
        return self.absolute.alpha

    @property
    def beta(self) -> nn.Parameter:
        return self.absolute.beta

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        if pred.shape != target.shape or pred.dim() != 3 or pred.shape[1] < 2 or pred.shape[-1] != 6:
            raise ValueError(f"expected [N, T >= 2, 6] prediction and target, got {tuple(pred.shape)} and "
                             f"{tuple(target.shape)}")
        absolute = self.absolute(pred.reshape(-1, 6), target.reshape(-1, 6))
        pred_rel, target_rel = pred[:, 1:] - pred[:, :-1], target[:, 1:] - target[:, :-1]
        position = self.l1(pred_rel[..., :3], target_rel[..., :3])
        rotation = self.l1(pred_rel[..., 3:], target_rel[..., 3:])
        relative = (torch.exp(-self.gamma_t) * position + self.gamma_t
                    + torch.exp(-self.gamma_q) * rotation + self.gamma_q).squeeze(0)
        return absolute + relative
