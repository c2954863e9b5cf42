"""EffLoc = timm's EfficientViT-MSRA backbone + the AtLoc-style pose regressor (eq. 6).

The backbone is timm's, unchanged: only its configuration is chosen here, so a
checkpoint trained with timm's module names loads as-is and the candle reference in
the Rust tests can address every tensor by timm's parameter name. `build_model` makes
any network of the pipeline: EffLoc's variants, or the paper's baselines (baselines.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from timm.models.efficientvit_msra import EfficientVitMsra

from .baselines import BASELINES, LABELS, Baseline


@dataclass(frozen=True)
class VariantConfig:
    """One EfficientViT-MSRA configuration (timm's constructor arguments)."""

    timm_name: str
    embed_dim: tuple[int, int, int]
    depth: tuple[int, int, int]
    num_heads: tuple[int, int, int]
    kernels: tuple[int, int, int, int]
    window_size: tuple[int, int, int] = (7, 7, 7)
    key_dim: tuple[int, int, int] = (16, 16, 16)


VARIANTS: dict[str, VariantConfig] = {
    # The paper's three models (Table / Fig. 1), timm's M5, M4 and M3.
    "effloc": VariantConfig("efficientvit_m5", (192, 288, 384), (1, 3, 4), (3, 3, 4), (7, 5, 3, 3)),
    "small": VariantConfig("efficientvit_m4", (128, 256, 384), (1, 2, 3), (4, 4, 4), (7, 5, 3, 3)),
    "xs": VariantConfig("efficientvit_m3", (128, 240, 320), (1, 2, 3), (4, 3, 4), (5, 5, 5, 5)),
    # Test fixtures only: same code path, a few hundred kB. Stage 0 still runs at 16x16
    # tokens, so its 7x7 window attention pads to 21x21 and crops back.
    "tiny": VariantConfig("custom", (32, 48, 64), (1, 1, 1), (2, 2, 2), (5, 5, 5, 5)),
}


class PoseRegressor(nn.Module):
    """Pooled features -> [t_normalized (3), log q (3)], AtLoc's layout and names."""

    def __init__(self, in_features: int, hidden: int = 2048, dropout: float = 0.5):
        super().__init__()
        self.fc = nn.Linear(in_features, hidden)
        self.fc_xyz = nn.Linear(hidden, 3)
        self.fc_wpqr = nn.Linear(hidden, 3)
        self.dropout = dropout

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.fc(features))
        # Passing self.training matters: AtLoc's F.dropout stays on in eval mode otherwise.
        x = F.dropout(x, p=self.dropout, training=self.training)
        return torch.cat([self.fc_xyz(x), self.fc_wpqr(x)], dim=1)


class EffLoc(nn.Module):
    """EffLoc(variant, img_size): image [N,3,S,S] -> pose [N,6] = [t_norm, log q]."""

    def __init__(self, variant: str = "effloc", img_size: int = 256, dropout: float = 0.5):
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; choose one of {sorted(VARIANTS)}")
        cfg = VARIANTS[variant]
        self.variant = variant
        self.img_size = img_size
        self.backbone = EfficientVitMsra(
            img_size=img_size,
            num_classes=0,
            embed_dim=cfg.embed_dim,
            key_dim=cfg.key_dim,
            depth=cfg.depth,
            num_heads=cfg.num_heads,
            window_size=cfg.window_size,
            kernels=cfg.kernels,
        )
        self.pose = PoseRegressor(self.backbone.num_features, dropout=dropout)

    @property
    def feature_dim(self) -> int:
        return self.backbone.num_features

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.pose(self.backbone(image))


def all_variants() -> list[str]:
    """Every network `build_model` makes: EffLoc's variants and the paper's baselines."""
    return sorted([*VARIANTS, *BASELINES])


def network_label(variant: str) -> str:
    """What a table calls the network of `variant`: EffLoc, or the baseline's name."""
    return LABELS.get(variant, "EffLoc")


def is_baseline(variant: str) -> bool:
    return variant in BASELINES


def build_model(variant: str, img_size: int = 256, dropout: float = 0.5) -> nn.Module:
    """The network of `variant`: EffLoc (effloc, small, xs, tiny) or a baseline of the
    paper's comparison (posenet, mapnet, atloc: effloc/baselines.py). Both map an image
    [N,3,S,S] to [N,6] = [t_norm, log q] and expose `variant`, `img_size`, `backbone`,
    `pose` and `feature_dim`."""
    if is_baseline(variant):
        return Baseline(variant, img_size=img_size, dropout=dropout)
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose one of {all_variants()}")
    return EffLoc(variant, img_size=img_size, dropout=dropout)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_macs(model: nn.Module, img_size: int = 256) -> int:
    """Multiply-accumulates of one forward pass (torchstat's "FLOPs" are MACs too)."""
    from torch.utils.flop_counter import FlopCounterMode

    model = model.eval()
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(torch.zeros(1, 3, img_size, img_size))
    return counter.get_total_flops() // 2


def calibration_images(n: int, img_size: int, gen: torch.Generator) -> torch.Tensor:
    """Smooth random scenes in the network's [-1, 1] input range: coarse colour fields
    plus a per-image brightness shift, so images differ the way photographs do."""
    coarse = torch.randn(n, 3, 6, 6, generator=gen) * 0.6
    coarse = F.interpolate(coarse, size=img_size, mode="bilinear", align_corners=False)
    detail = F.interpolate(torch.randn(n, 3, 64, 64, generator=gen) * 0.2, size=img_size, mode="bilinear",
                           align_corners=False)
    shift = torch.randn(n, 3, 1, 1, generator=gen) * 0.3
    return (coarse + detail + shift).clamp(-1.0, 1.0)


@torch.no_grad()
def randomize_for_export(model: nn.Module, seed: int, calibration: int = 32) -> nn.Module:
    """Make an untrained model whose every layer matters, for parity tests.

    A fresh timm EfficientViT (or ResNet) has BatchNorm gamma = 0 at the end of each residual
    branch: the branches output zero and the exporter folds them away, so a parity
    check would pass while testing nothing. So every BN gets random affine parameters,
    and statistics measured on random images (then perturbed), which keeps the
    activations at a trained network's scale instead of decaying layer by layer.
    The regressor is centred on the pooled features of those images, so the pose
    depends on the image far more than any parity tolerance: with timm's default
    initialisation it moves by ~4e-4 between unrelated images.
    """
    gen = torch.Generator().manual_seed(seed)

    def uniform(t: torch.Tensor, lo: float, hi: float) -> None:
        t.copy_(torch.rand(t.shape, generator=gen) * (hi - lo) + lo)

    def normal(t: torch.Tensor, std: float) -> None:
        t.copy_(torch.randn(t.shape, generator=gen) * std)

    named_norms = [(n, m) for n, m in model.named_modules() if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d))]
    norms = [m for _, m in named_norms]
    for name, bn in named_norms:
        # Gains are kept where a trained network keeps them, because larger ones make
        # the network amplify float rounding beyond any useful parity tolerance:
        # - timm zero-initialises the BN that closes each residual branch; gains near 1
        #   there compound through the residual stream;
        # - q and k gains set the attention logits' scale: large ones saturate softmax.
        closes_residual = bool((bn.weight == 0).all())
        feeds_attention = ".attn.qkvs." in name or ".attn.dws." in name
        if closes_residual:
            uniform(bn.weight, 0.1, 0.4)
        elif feeds_attention:
            uniform(bn.weight, 0.25, 0.5)
        else:
            uniform(bn.weight, 0.5, 1.5)
        normal(bn.bias, 0.2)
        bn.reset_running_stats()
        bn.momentum = None  # cumulative average: the statistics of exactly this batch
    for module in model.modules():
        if hasattr(module, "attention_biases"):
            normal(module.attention_biases, 0.5)

    images = calibration_images(calibration, model.img_size, gen)
    model.train()
    model.backbone(images)
    model.eval()
    for bn in norms:
        bn.momentum = 0.1
        bn.running_mean.add_(torch.randn(bn.running_mean.shape, generator=gen) * 0.05)
        bn.running_var.mul_(torch.rand(bn.running_var.shape, generator=gen) * 0.4 + 0.8)
        # A channel that barely varied on the calibration batch would be divided by
        # ~sqrt(eps) and amplify float rounding by hundreds: floor its variance.
        bn.running_var.clamp_(min=0.05 * bn.running_var.median().item())

    # Centre the hidden layer on these images' pooled features, so that what differs
    # between images drives the output rather than the features' common offset. (No
    # whitening: dividing by small spreads would amplify float rounding as well.)
    features = model.backbone(images)
    feat = model.feature_dim
    hidden = model.pose.fc.out_features
    weight = torch.randn(hidden, feat, generator=gen) / feat**0.5
    if is_baseline(model.variant):
        # A ResNet's pooled features leave 34 randomised BatchNorms with a spread of
        # tens: one scalar brings them to EffLoc's scale, and the outputs with them.
        weight /= float(features.std())
    model.pose.fc.weight.copy_(weight)
    model.pose.fc.bias.copy_(-(weight @ features.mean(0)) + torch.randn(hidden, generator=gen) * 0.1)
    for head in (model.pose.fc_xyz, model.pose.fc_wpqr):
        # Outputs of ~0.3 spread: far above parity tolerances, and a small absolute
        # rounding error, which grows with the output's magnitude.
        normal(head.weight, 0.6 / hidden**0.5)
        normal(head.bias, 0.2)
    return model


def random_model(variant: str, seed: int = 0, img_size: int = 256) -> nn.Module:
    """The seeded untrained model that `export` writes without a checkpoint: the same
    seed gives the same weights, so tests can rebuild the exported network exactly."""
    torch.manual_seed(seed)
    return randomize_for_export(build_model(variant, img_size=img_size), seed)
