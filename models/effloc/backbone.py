"""A network's initial backbone weights: ImageNet-1K through timm (from the Hugging
Face hub, or a local file through the same call), a plain local checkpoint for a
variant timm does not know, or random; with an error that says what to do when none
can be had."""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torch import nn

from .baselines import BASELINES
from .model import VARIANTS


class InitError(Exception):
    """The backbone's initial weights cannot be had; the message says what to do."""


def hub_reachable(host: str = "huggingface.co", timeout: float = 3.0) -> bool:
    """Whether the Hugging Face hub's name resolves: without it, timm would retry for a
    minute before failing."""
    import concurrent.futures
    import socket

    pool = concurrent.futures.ThreadPoolExecutor(1)
    try:
        pool.submit(socket.getaddrinfo, host, 443).result(timeout)
        return True
    except Exception:
        return False
    finally:
        pool.shutdown(wait=False)


def initialise_backbone(model: nn.Module, args: argparse.Namespace) -> str:
    """The backbone's start: ImageNet-1K through timm (from the hub, or from a local
    file through the same call), a plain local checkpoint, or random."""
    baseline = model.variant in BASELINES
    timm_name = (BASELINES if baseline else VARIANTS)[model.variant].timm_name
    has_weights = timm_name != "custom"
    if args.from_scratch or (not has_weights and not args.init_backbone):
        if args.pretrained:
            raise InitError(f"--pretrained: timm has no ImageNet weights for the '{model.variant}' variant; "
                            f"train it --from-scratch")
        return "from scratch"
    if not has_weights:
        return load_backbone(model, args.init_backbone)
    import timm

    overlay = {"file": str(args.init_backbone)} if args.init_backbone else None
    if overlay is None:
        import huggingface_hub.constants

        # Offline, timm still finds weights an earlier run left in the Hugging Face cache.
        huggingface_hub.constants.HF_HUB_OFFLINE = huggingface_hub.constants.HF_HUB_OFFLINE or not hub_reachable()
    elif not Path(args.init_backbone).is_file():
        raise InitError(f"--init-backbone {args.init_backbone}: no such file")
    try:
        # A ResNet takes any input size; EfficientViT's attention biases are sized for one.
        size = {} if baseline else {"img_size": model.img_size}
        imagenet = timm.create_model(timm_name, pretrained=True, num_classes=0, pretrained_cfg_overlay=overlay, **size)
    except Exception as e:  # the hub's, torch.load's and timm's errors: all mean "not here"
        if overlay:
            first_line = str(e).strip().splitlines()[0][:160] if str(e).strip() else ""
            raise InitError(f"--init-backbone {args.init_backbone}: not a timm checkpoint of {timm_name} "
                            f"({type(e).__name__}{': ' + first_line if first_line else ''})") from None
        raise InitError(f"ImageNet weights for {timm_name} cannot be downloaded here ({type(e).__name__}); "
                        f"fetch them where there is a network (timm.create_model('{timm_name}', pretrained=True) "
                        f"caches them) and pass --init-backbone FILE, or train --from-scratch") from None
    model.backbone.load_state_dict(imagenet.state_dict())
    source = args.init_backbone or f"timm's {imagenet.pretrained_cfg.get('hf_hub_id') or timm_name}"
    return f"ImageNet-1K backbone ({source})"


def load_backbone(model: nn.Module, path: str) -> str:
    """Weights of a variant timm does not know (`tiny`) into the backbone; the classifier
    head is ignored."""
    if not Path(path).is_file():
        raise InitError(f"--init-backbone {path}: no such file")
    state = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("state_dict", "model", "model_state_dict"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    state = {k.removeprefix("module.").removeprefix("backbone."): v for k, v in state.items()
             if not k.removeprefix("module.").startswith("head.")}
    try:
        missing, unexpected = model.backbone.load_state_dict(state, strict=False)
    except RuntimeError as e:  # shapes of another configuration
        first = next((line.strip() for line in str(e).splitlines()[1:] if line.strip()), str(e))
        raise InitError(f"{path}: does not match EffLoc '{model.variant}''s backbone: {first}") from None
    # The attention bias index tables are buffers built from the configuration.
    missing = [k for k in missing if "attention_bias_idxs" not in k]
    if missing or len(unexpected) > 0:
        raise InitError(f"{path}: does not match EffLoc '{model.variant}''s backbone: missing {missing[:4]}, "
                        f"unexpected {unexpected[:4]}")
    return f"backbone from {path} ({len(state)} tensors)"
