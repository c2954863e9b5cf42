"""Dataset readers: every layout read into one pose convention.

    from effloc.data import read_dataset
    scene = read_dataset("7scenes", "/data/chess")      # -> Scene(train=[Frame], test=[Frame])

A `Frame` is one image with its camera-to-world rotation (3x3) and camera centre in
metres, in the dataset's world frame; the quaternion of that rotation is w-first on
the w >= 0 hemisphere. Readers for each layout live in their own module; `targets`
turns frames into the network's [t_norm, log q] targets.

    python -m effloc.data poses --format 7scenes DIR --out poses.csv
    python -m effloc.data poses --format robotcar DIR --robotcar-split loop
    python -m effloc.data preprocess DIR --robotcar-split loop     # RobotCar's raw images, once
"""

from .frame import DatasetError, Frame, Scene
from .layouts import FORMATS, read_dataset, write_dataset

__all__ = ["DatasetError", "Frame", "Scene", "FORMATS", "read_dataset", "write_dataset"]
