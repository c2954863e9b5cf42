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

A flag given on the command line always wins over the recipe.
"""

from __future__ import annotations

PAPER = {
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

RECIPES = {"effloc": EFFLOC, "paper": PAPER}

# What a recipe changes for one variant (measured; see the module's text).
VARIANT_CHANGES = {"effloc": {"tiny": {"alpha": -3.0, "dropout": 0.5}}, "paper": {}}


def recipe_for(name: str, variant: str) -> dict:
    """The recipe `name` as it applies to `variant`."""
    return {**RECIPES[name], **VARIANT_CHANGES[name].get(variant, {})}


def describe(name: str, variant: str = "effloc") -> str:
    r = recipe_for(name, variant)
    jitter = "ColorJitter" + str(tuple(r["color_jitter"])) if r["color_jitter"] else "no ColorJitter"
    warmup = f", warm-up {r['warmup_epochs']} epochs" if r["warmup_epochs"] else ""
    name = name if variant not in VARIANT_CHANGES[name] else f"{name} for {variant}"
    crops = "crops anywhere" if r["crop_shift"] == "any" else f"crops within {r['crop_shift']} px of the centre"
    return (f"{name}: alpha {r['alpha']:g} / beta {r['beta']:g}, batch {r['batch_size']}, lr {r['lr']:g} "
            f"({r['schedule']} cosine{warmup}), dropout {r['dropout']:g}, {jitter}, {crops}")
