"""The registry of dataset layouts: one module each, the same four functions."""

from __future__ import annotations

from pathlib import Path

from . import cambridge, colmap, sevenscenes
from .frame import DatasetError, Frame, Scene

FORMATS = {m.NAME: m for m in (sevenscenes, cambridge, colmap)}


def layout(fmt: str):
    if fmt not in FORMATS:
        raise DatasetError(f"unknown dataset format {fmt!r}; choose one of {', '.join(FORMATS)}")
    return FORMATS[fmt]


def read_dataset(fmt: str, root: str | Path) -> Scene:
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset folder does not exist")
    return layout(fmt).read(root)


def write_dataset(fmt: str, root: str | Path, train: list[Frame], test: list[Frame], camera=None) -> None:
    """Write the pose and split files of `fmt` for frames whose images are already at
    root/frame.name (names made with the layout's `image_name`)."""
    layout(fmt).write_poses(Path(root), train, test, camera=camera)
