"""The training command's options: every flag of `python -m effloc.train`, their
parsers, and the recipe (effloc/recipes.py) filling in what the command line left out."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from .data.layouts import FORMATS, add_dataset_options
from .model import all_variants
from .recipes import RECIPES, default_recipe, recipe_for


def build_parser(description: str) -> argparse.ArgumentParser:
    """`python -m effloc.train`'s options; `description` is its help's text."""
    p = argparse.ArgumentParser(prog="python -m effloc.train", description=description,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--format", choices=sorted(FORMATS), required=True, help="dataset layout")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--out", required=True, type=Path, help="run folder: log, checkpoints, pose_stats.txt")
    p.add_argument("--scene", help="scene name for the export (default: the dataset folder's name)")
    p.add_argument("--variant", choices=all_variants(), default="effloc",
                   help="EffLoc (effloc, small, xs; tiny for tests) or a baseline of the paper's comparison: "
                        "posenet (PoseNet+), mapnet, atloc (effloc/baselines.py)")
    p.add_argument("--recipe", choices=sorted(RECIPES),
                   help="the hyper-parameters to start from (default: the variant's own: effloc, measured, for "
                        "EffLoc; a baseline's public code's for a baseline; paper: EffLoc's paper's exactly)")
    p.add_argument("--optimizer", choices=["adamw", "adam"],
                   help="AdamW (decoupled weight decay) or Adam (L2, the baselines' code) (recipe: effloc adamw)")
    p.add_argument("--max-grad-norm", type=float, help="clip the gradients' norm (recipe: mapnet 5, else off)")
    p.add_argument("--tuple-steps", type=int, help="mapnet: frames per tuple (recipe: 3)")
    p.add_argument("--tuple-skip", type=int, help="mapnet: frames between a tuple's members (recipe: 10)")
    p.add_argument("--gamma", type=float, help="mapnet: initial weight of the relative rotation term (recipe: -3)")
    p.add_argument("--epochs", type=int, help="default: the recipe's (340)")
    p.add_argument("--batch-size", type=int, help="per step, over all ranks (recipe: effloc 32, paper 64)")
    p.add_argument("--lr", type=float, help="peak learning rate (recipe: 1e-3)")
    p.add_argument("--schedule", choices=["epoch", "step", "constant"],
                   help="cosine decay once per epoch (the paper's), at every step, or none (the baselines') "
                        "(recipe: effloc epoch)")
    p.add_argument("--warmup-epochs", type=float, help="linear warm-up from 0, per step (recipe: 0)")
    p.add_argument("--weight-decay", type=float, help="(recipe: 3.5e-2)")
    p.add_argument("--dropout", type=float, help="of the regressor (recipe effloc: 0.1, 0.5 for tiny; paper: 0.5)")
    p.add_argument("--alpha", type=float, help="initial position weight of eq. 7 (recipe: effloc 0, for tiny -3; paper -5)")
    p.add_argument("--beta", type=float, help="initial rotation weight of eq. 7 (recipe: effloc -3, paper -1)")
    p.add_argument("--no-learn-weights", action="store_true", help="keep alpha and beta fixed")
    p.add_argument("--color-jitter", type=float, nargs=4, metavar=("BRIGHTNESS", "CONTRAST", "SATURATION", "HUE"),
                   help="(recipe: effloc off, paper 0.7 0.7 0.7 0.5)")
    p.add_argument("--no-color-jitter", action="store_true")
    init = p.add_mutually_exclusive_group()
    init.add_argument("--pretrained", action="store_true",
                      help="backbone from timm's ImageNet-1K weights (the default where the variant has them)")
    init.add_argument("--from-scratch", action="store_true", help="a randomly initialised backbone")
    init.add_argument("--init-backbone", metavar="FILE",
                      help="a local timm checkpoint for the backbone (e.g. the ImageNet weights, fetched elsewhere)")
    p.add_argument("--img-size", type=int, default=256, help="crop size (the network's input)")
    p.add_argument("--crop-shift", type=crop_shift, metavar="PIXELS|any",
                   help="how far a training crop may lie off the centre, each way; 0: the centre crop the service "
                        "takes; any: anywhere in the image (recipe: any)")
    p.add_argument("--focal-length", type=positive_float, metavar="PX",
                   help="the camera's focal length in the stored images' pixels (7-Scenes and the synthetic "
                        "room: 525); given, a training crop off the centre is labelled with the rotation of the "
                        "camera turned to look through the crop's centre, not the frame's own")
    p.add_argument("--resize", type=int, help="shorter side before cropping (default: img-size)")
    p.add_argument("--val-every", type=int, default=1, help="validate every N epochs (0: never)")
    p.add_argument("--save-every", type=int, default=20, help="keep epoch_NNN.pth every N epochs (0: never)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pth (same schedule, same result "
                   "as an uninterrupted run)")
    p.add_argument("--stop-after", type=int, metavar="EPOCH",
                   help="end this run after EPOCH (the schedule still spans --epochs; --resume continues)")
    p.add_argument("--validate-on", choices=["val", "test"], default="val",
                   help="the split that validates and picks best.pth (default: val; test reports on test data)")
    p.add_argument("--workers", type=int, default=None, help="data-loader workers (default: min(4, cores - 1))")
    p.add_argument("--cache", type=Path, help="image cache folder (default: DATA/.effloc-cache)")
    p.add_argument("--device", help="cpu, cuda, cuda:1 (default: cuda when available)")
    p.add_argument("--amp", choices=["auto", "on", "off"], default="auto",
                   help="mixed precision: auto = on CUDA, and on CPUs with bf16 matrix units (AMX / AVX512-BF16)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    add_dataset_options(p)
    return p


def crop_shift(text: str) -> int | str:
    """`--crop-shift`: pixels (>= 0) or `any`."""
    if text == "any":
        return text
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number of pixels >= 0 or 'any', not {text!r}")
    return value


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0 or math.isinf(value):
        raise argparse.ArgumentTypeError(f"expected a positive number, not {text!r}")
    return value


def apply_recipe(args: argparse.Namespace) -> argparse.Namespace:
    """Every hyper-parameter the command line left out, from the recipe."""
    args.recipe = args.recipe or default_recipe(args.variant)
    recipe = recipe_for(args.recipe, args.variant)
    for key, value in recipe.items():
        if key != "color_jitter" and getattr(args, key) is None:
            setattr(args, key, value)
    if args.no_color_jitter:
        args.color_jitter = None
    elif args.color_jitter is None:
        args.color_jitter = recipe["color_jitter"]
    return args
