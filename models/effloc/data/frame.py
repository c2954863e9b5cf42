"""The one internal pose convention every reader produces."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import geometry


class DatasetError(Exception):
    """A dataset that cannot be used; the message names the file and what is wrong."""


@dataclass(frozen=True)
class Frame:
    """One image and where its camera was.

    rotation: camera-to-world, 3x3 (columns are the camera's x right, y down, z forward
    axes in world coordinates, the 7-Scenes / OpenCV camera). position: the camera
    centre in world coordinates, metres. name: the image's path relative to the
    dataset root (what the predictions CSV and the layouts' pose files refer to).
    timestamp: the image's capture time in microseconds, where the layout has one
    (RobotCar). bayer: the mosaic pattern when `image` is a raw one-channel Bayer image
    that decoding must demosaic (RobotCar's unprocessed stereo images: "gbrg").
    """

    image: Path
    name: str
    sequence: str
    rotation: np.ndarray = field(repr=False)
    position: np.ndarray
    timestamp: int | None = None
    bayer: str | None = None

    @property
    def quaternion(self) -> np.ndarray:
        """w-first unit quaternion of the camera-to-world rotation, w >= 0."""
        return geometry.quaternion_from_matrix(self.rotation)


SPLITS = ("train", "test", "val")


@dataclass
class Scene:
    """A dataset's train and test splits, read from `root` in layout `format`, and its
    validation split: held-out frames with ground truth that are neither trained on nor
    reported in Table I (the confidence is calibrated on them)."""

    root: Path
    format: str
    train: list[Frame]
    test: list[Frame]
    val: list[Frame] = field(default_factory=list)
    # What tables and figures call a sequence (RobotCar: "LOOP1" for 2014-06-23-15-41-25).
    labels: dict[str, str] = field(default_factory=dict)
    # The named split of a published benchmark this scene is (RobotCar: "loop", "full"),
    # so that evaluation can print the paper's numbers beside ours.
    benchmark: str | None = None
    # Anything the reader wants the user to know (frames it had to leave out, and why).
    notes: list[str] = field(default_factory=list)

    def split(self, name: str) -> list[Frame]:
        if name not in SPLITS:
            raise ValueError(f"unknown split {name!r} ({', '.join(SPLITS)})")
        return {"train": self.train, "test": self.test, "val": self.val}[name]

    def hold_out(self, sequences: list[str]) -> "Scene":
        """These training sequences become the validation split."""
        known = set(self.sequences("train"))
        missing = [s for s in sequences if s not in known]
        if missing:
            raise DatasetError(f"--val-sequences: {', '.join(missing)} not in the training split "
                               f"(it has {', '.join(sorted(known)) or 'none'})")
        chosen = set(sequences)
        self.val = self.val + [f for f in self.train if f.sequence in chosen]
        self.train = [f for f in self.train if f.sequence not in chosen]
        return self

    def hold_out_last_walk(self) -> "Scene":
        """The last training sequence becomes the validation split, whole: frames of a
        walk the network never saw, as the service will see them (a tail of a training
        walk is next to frames it trained on, and calibrates an optimistic confidence)."""
        walks = self.sequences("train")
        if len(walks) < 2:
            raise DatasetError("one training walk: no whole walk can be held out")
        self.hold_out([walks[-1]])
        self.notes.append(f"validation: training walk {walks[-1]} held out whole ({len(self.val)} frames; "
                          f"no validation split in the layout; --val-sequences picks another)")
        return self

    def hold_out_tails(self, fraction: float) -> "Scene":
        """The last `fraction` of every training sequence becomes the validation split:
        contiguous tails, so held-out frames are not the neighbours of training frames
        on both sides, as every k-th frame would be."""
        if not 0.0 < fraction < 1.0:
            raise DatasetError(f"--val-fraction {fraction:g}: must lie between 0 and 1")
        keep, held = [], []
        for sequence in self.sequences("train"):
            frames = [f for f in self.train if f.sequence == sequence]
            n = int(round(len(frames) * fraction))
            n = min(n, len(frames) - 1)  # every sequence keeps training frames
            keep += frames[:len(frames) - n]
            held += frames[len(frames) - n:]
        self.train, self.val = keep, self.val + held
        self.notes.append(f"validation: the last {fraction:.0%} of every training sequence ({len(held)} frames), "
                          f"held out from training (no validation split in the layout; --val-sequences picks one)")
        return self

    def sequences(self, split: str) -> list[str]:
        """Sequence names in order of first appearance."""
        return list(dict.fromkeys(f.sequence for f in self.split(split)))

    def label(self, sequence: str) -> str:
        return self.labels.get(sequence, sequence)


def split_file_lines(path: Path, what: str) -> list[tuple[int, str]]:
    """(line number, line) of a split file, or one clear line saying it is missing and
    what it should hold."""
    if not path.is_file():
        raise DatasetError(f"{path}: split file missing ({what})")
    return list(enumerate(path.read_text().splitlines(), 1))


def positions(frames: list[Frame]) -> np.ndarray:
    return np.stack([f.position for f in frames]) if frames else np.zeros((0, 3))


def quaternions(frames: list[Frame]) -> np.ndarray:
    return np.stack([f.quaternion for f in frames]) if frames else np.zeros((0, 4))
