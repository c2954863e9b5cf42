"""The registry of dataset layouts: one module each.

Every layout has `NAME` and `read(root, **options)`. The layouts a scene can be
written in (the synthetic room's) also have `sequence_name`, `image_name` and
`write_poses`. Only RobotCar takes options (its split and pose mode); they come from
the command line through `add_dataset_options` / `dataset_options`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from . import cambridge, colmap, robotcar, sevenscenes
from .frame import DatasetError, Frame, Scene

FORMATS = {m.NAME: m for m in (sevenscenes, cambridge, colmap, robotcar)}
WRITABLE = {name: m for name, m in FORMATS.items() if hasattr(m, "write_poses")}


def layout(fmt: str):
    if fmt not in FORMATS:
        raise DatasetError(f"unknown dataset format {fmt!r}; choose one of {', '.join(FORMATS)}")
    return FORMATS[fmt]


# Training walks from which one is held out whole for validation, where the layout has
# no validation split: with fewer, holding one out would take too much of the training.
MIN_WALKS_TO_HOLD_ONE_OUT = 3


def read_dataset(fmt: str, root: str | Path, **options) -> Scene:
    """The scene in `root`; `val_sequences` (any layout) moves those training sequences
    to the validation split; where there is still none and `val_fraction` is set, the
    last training walk is held out whole when there are MIN_WALKS_TO_HOLD_ONE_OUT or
    more, else the last `val_fraction` of every training walk."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset folder does not exist")
    options = {k: v for k, v in options.items() if v is not None}
    val_sequences = options.pop("val_sequences", None)
    val_fraction = options.pop("val_fraction", None)
    if options and fmt != robotcar.NAME:
        raise DatasetError(f"{', '.join(options)}: only the robotcar format takes these options")
    scene = layout(fmt).read(root, **options)
    if val_sequences:
        scene.hold_out(val_sequences)
    if val_fraction and not scene.val:
        if len(scene.sequences("train")) >= MIN_WALKS_TO_HOLD_ONE_OUT:
            scene.hold_out_last_walk()
        else:
            scene.hold_out_tails(val_fraction)
    return scene


def write_dataset(fmt: str, root: str | Path, train: list[Frame], test: list[Frame], camera=None,
                  val: list[Frame] = (), points=()) -> None:
    """Write the pose and split files of `fmt` for frames whose images are already at
    root/frame.name (names made with the layout's `image_name`); `points` (sfm.Point,
    observed in train + test frames), where the layout records a reconstruction."""
    if fmt not in WRITABLE:
        raise DatasetError(f"{fmt}: scenes cannot be written in this layout; choose one of {', '.join(WRITABLE)}")
    if val and fmt != "7scenes":
        raise DatasetError(f"{fmt}: validation walks are written in the 7scenes layout only (ValSplit.txt); "
                           f"elsewhere hold out training sequences with --val-sequences")
    extra = {"val": list(val)} if val else {}
    if points:  # the layouts that record a reconstruction (COLMAP, Cambridge) take them
        extra["points"] = list(points)
    WRITABLE[fmt].write_poses(Path(root), train, test, camera=camera, **extra)


def _drives(text: str) -> list[str]:
    return [s for s in text.split(",") if s]


def add_dataset_options(parser: argparse.ArgumentParser, val_fraction: float | None = 0.1) -> None:
    """The readers' options (validation split; RobotCar's), for every command that reads a
    dataset. Commands that look at a dataset as it is (`effloc.data`) pass val_fraction=None:
    no training frames held out unless asked."""
    parser.add_argument("--val-sequences", type=_drives, metavar="SEQ,SEQ",
                        help="hold these training sequences out as the validation split (default: the "
                             "layout's own, e.g. 7-Scenes' ValSplit.txt, which the synthetic room writes)")
    parser.add_argument("--val-fraction", type=float, default=val_fraction, metavar="F",
                        help="where the scene has no validation split (and no --val-sequences): with "
                             f"{MIN_WALKS_TO_HOLD_ONE_OUT} or more training walks the last is held out whole, "
                             "with fewer the last F of every training walk (default: "
                             f"{val_fraction or 'none'}; 0: none)")
    group = parser.add_argument_group("RobotCar (--format robotcar)")
    group.add_argument("--robotcar-split", choices=sorted(robotcar.SPLITS),
                       help="a named split: loop, full (the paper's Table II), mapnet-loop, mapnet-full "
                            "(MapNet's split files); default: DIR/train_split.txt and test_split.txt")
    group.add_argument("--train-drives", type=_drives, metavar="DATE,DATE", help="training drives (folders of DIR)")
    group.add_argument("--test-drives", type=_drives, metavar="DATE,DATE", help="test drives")
    group.add_argument("--robotcar-poses", choices=robotcar.POSE_MODES,
                       help="interpolated (default): the INS pose at each image's timestamp; mapnet: what "
                            "MapNet's pipeline computed (the last INS row, paired with the next image's time)")


def dataset_options(args: argparse.Namespace) -> dict:
    return {"val_sequences": args.val_sequences, "val_fraction": args.val_fraction, "split": args.robotcar_split,
            "train_sequences": args.train_drives, "test_sequences": args.test_drives, "poses": args.robotcar_poses}
