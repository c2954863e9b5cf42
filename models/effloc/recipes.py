"""Training recipes: the hyper-parameters `effloc.train` starts from.

`effloc` is the default: the paper's recipe with AtLoc's initial loss weights (alpha = 0,
beta = -3), batch 32, dropout 0.1 and no ColorJitter; for `tiny`, equal initial weights
(alpha = beta = -3) and the paper's dropout 0.5. The paper's initial weights (alpha = -5,
beta = -1) weigh position 55:1 over rotation (e^5 / e^1), and the learnable weights move too
slowly to correct that in any budget short of the paper's 340 epochs: a short run learns
position and barely learns rotation. Measured (`python -m effloc.ablation`, models/RESULTS.md
"Training defaults"), `tiny`, 25 epochs, two training seeds each: rotation 0.2-0.3x the mean
training pose's error with `effloc`, ~1x (nothing learnt) with `paper`, on two rooms; `tiny`'s
position is its weak side, and the equal start improves it by 0.11-0.25 m on three rooms (the
third, room-seed13, rendered after the choice was proposed and used for nothing else) for
1.6-3.9 deg of rotation. The full EffLoc keeps AtLoc's start (50 epochs: below retrieval in
position on three rooms, in rotation on one); of its other levers only dropout 0.1 lowered
rotation on every room and seed it ran on (1.9-2.3 deg on two rooms, 0.4 on the shipped room,
two seeds each), so it is the default. For `tiny` dropout 0.1 moved rotation the same way by less than its seeds' spread
and position both ways, so the CI's small net keeps 0.5.

`paper` is shared/paper/effloc.tex's Implementation details, exactly: 340 epochs, AdamW,
lr 1e-3 with a per-epoch cosine schedule, weight decay 3.5e-2, batch 64, dropout 0.5,
alpha = -5, beta = -1, ColorJitter(0.7, 0.7, 0.7, 0.5).

The baselines' recipes are their public code's for 7-Scenes (effloc/baselines.py):
- `posenet`: geomapnet's posenet.ini: Adam (L2 weight decay 5e-4), lr 1e-4 constant,
  300 epochs, batch 64, dropout 0.5, alpha = 0, beta = -3, no ColorJitter.
- `mapnet`: geomapnet's mapnet.ini: the same with batch 20 tuples of 3 frames 10 apart,
  gamma = -3 on the relative terms, gradients clipped to norm 5.
- `atloc`: BingCS/AtLoc's tools/options.py: Adam (5e-4), lr 5e-5 constant, 100 epochs,
  batch 64, dropout 0.5, alpha = 0, beta = -3, ColorJitter(0.7, 0.7, 0.7, 0.5).
Two things stay this pipeline's for every recipe, so that only the network and its
recipe differ between the columns of a comparison: the images (random 256 crops of the
Resize(256) image, centre crops to evaluate, as the service preprocesses) and the loss
weights' optimisation (without weight decay; geomapnet and AtLoc decay them too).
A variant's default recipe is its own: `effloc` for EffLoc's variants, the baseline's for
a baseline.

A flag given on the command line always wins over the recipe.
"""

from __future__ import annotations

PAPER = {
    "optimizer": "adamw",
    "max_grad_norm": None,
    # MapNet's tuples (used by the mapnet variant only): frames per tuple, frames apart,
    # initial weight of the relative rotation term.
    "tuple_steps": 3,
    "tuple_skip": 10,
    "gamma": -3.0,
    "epochs": 340,
    "batch_size": 64,
    "lr": 1e-3,
    "weight_decay": 3.5e-2,
    "dropout": 0.5,
    "alpha": -5.0,
    "beta": -1.0,
    "color_jitter": [0.7, 0.7, 0.7, 0.5],
    "schedule": "epoch",
    "warmup_epochs": 0,
    # Training crops anywhere in the resized image (AtLoc's and the paper's protocol).
    "crop_shift": "any",
}

EFFLOC = {
    **PAPER,
    "alpha": 0.0,
    "beta": -3.0,
    "batch_size": 32,
    # Measured on the full EffLoc (M5), 50 epochs: 1.9-2.3 deg less rotation error than the
    # paper's 0.5 on two rooms and 0.4 on the third, every seed below every seed of 0.5
    # (RESULTS.md).
    "dropout": 0.1,
    # The paper jitters colour for RobotCar's weather and daylight; a scene whose light
    # does not change gains nothing from it (ablation) and learns slower. --color-jitter
    # turns it back on.
    "color_jitter": None,
}

POSENET = {
    **PAPER,
    "optimizer": "adam",
    "epochs": 300,
    "batch_size": 64,
    "lr": 1e-4,
    "weight_decay": 5e-4,
    "schedule": "constant",
    "dropout": 0.5,
    "alpha": 0.0,
    "beta": -3.0,
    "color_jitter": None,
}

MAPNET = {**POSENET, "batch_size": 20, "gamma": -3.0, "tuple_steps": 3, "tuple_skip": 10, "max_grad_norm": 5.0}

ATLOC = {
    **POSENET,
    "epochs": 100,
    "lr": 5e-5,
    "color_jitter": [0.7, 0.7, 0.7, 0.5],
}

RECIPES = {"effloc": EFFLOC, "paper": PAPER, "posenet": POSENET, "mapnet": MAPNET, "atloc": ATLOC}

# What a recipe changes for one variant (measured; see the module's text).
VARIANT_CHANGES = {"effloc": {"tiny": {"alpha": -3.0, "dropout": 0.5}}}


def default_recipe(variant: str) -> str:
    """A variant's own recipe: a baseline's public code's, else the measured `effloc`."""
    return variant if variant in RECIPES and variant not in ("effloc", "paper") else "effloc"


def recipe_for(name: str, variant: str) -> dict:
    """The recipe `name` as it applies to `variant`."""
    return {**RECIPES[name], **VARIANT_CHANGES.get(name, {}).get(variant, {})}


def describe(name: str, variant: str = "effloc") -> str:
    r = recipe_for(name, variant)
    jitter = "ColorJitter" + str(tuple(r["color_jitter"])) if r["color_jitter"] else "no ColorJitter"
    warmup = f", warm-up {r['warmup_epochs']} epochs" if r["warmup_epochs"] else ""
    name = name if variant not in VARIANT_CHANGES.get(name, {}) else f"{name} for {variant}"
    crops = "crops anywhere" if r["crop_shift"] == "any" else f"crops within {r['crop_shift']} px of the centre"
    schedule = "constant" if r["schedule"] == "constant" else f"{r['schedule']} cosine{warmup}"
    tuples = (f", tuples of {r['tuple_steps']} frames {r['tuple_skip']} apart (gamma {r['gamma']:g})"
              if variant == "mapnet" else "")
    clip = f", gradients clipped at {r['max_grad_norm']:g}" if r["max_grad_norm"] else ""
    return (f"{name}: {r['optimizer']}, alpha {r['alpha']:g} / beta {r['beta']:g}, batch {r['batch_size']}, "
            f"lr {r['lr']:g} ({schedule}), weight decay {r['weight_decay']:g}, dropout {r['dropout']:g}, {jitter}, "
            f"{crops}{tuples}{clip}")
