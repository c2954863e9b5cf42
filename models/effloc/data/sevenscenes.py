"""Microsoft 7-Scenes: seq-XX/frame-XXXXXX.color.png + frame-XXXXXX.pose.txt (4x4
camera-to-world, camera x right, y down, z forward), TrainSplit.txt / TestSplit.txt
listing `sequenceN`."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from . import geometry
from .frame import DatasetError, Frame, Scene, split_file_lines

NAME = "7scenes"
# ValSplit.txt is ours (7-Scenes has none): held-out walks for calibration, optional.
SPLIT_FILES = {"train": "TrainSplit.txt", "test": "TestSplit.txt", "val": "ValSplit.txt"}


def sequence_name(index: int) -> str:
    return f"seq-{index:02d}"


def image_name(sequence: str, index: int) -> str:
    return f"{sequence}/frame-{index:06d}.color.png"


def _pose_path(image: Path) -> Path:
    return image.with_name(image.name.replace(".color.png", ".pose.txt"))


def read_pose_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A 4x4 camera-to-world matrix -> (rotation, centre)."""
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: cannot read a 4x4 pose matrix ({e})") from None
    if m.shape != (4, 4):
        raise DatasetError(f"{path}: expected a 4x4 pose matrix, got shape {m.shape}")
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
        raise DatasetError(f"{path}: last row of the pose matrix must be 0 0 0 1, got {m[3].tolist()}")
    problem = geometry.rigidity_problem(m[:3, :3])
    if problem:
        raise DatasetError(f"{path}: not a rigid camera-to-world pose: {problem}")
    if not np.isfinite(m[:3, 3]).all():
        raise DatasetError(f"{path}: camera position is not finite")
    return geometry.orthonormalize(m[:3, :3]), m[:3, 3].copy()


def _split_sequences(root: Path, split: str) -> list[str]:
    path = root / SPLIT_FILES[split]
    sequences = []
    for number, line in split_file_lines(path, f"7-Scenes lists its sequences in {SPLIT_FILES['train']} and "
                                               f"{SPLIT_FILES['test']}"):
        line = line.strip()
        if not line:
            continue
        match = re.fullmatch(r"sequence\s*(\d+)", line, flags=re.IGNORECASE)
        if not match:
            raise DatasetError(f"{path}:{number}: expected 'sequenceN', got {line!r}")
        sequences.append(sequence_name(int(match.group(1))))
    if not sequences:
        raise DatasetError(f"{path}: the {split} split lists no sequences")
    return sequences


def read_split(root: Path, split: str) -> list[Frame]:
    frames = []
    for sequence in _split_sequences(root, split):
        folder = root / sequence
        if not folder.is_dir():
            raise DatasetError(f"{root / SPLIT_FILES[split]}: lists {sequence}, but {folder} does not exist")
        images = sorted(folder.glob("frame-*.color.png"))
        if not images:
            raise DatasetError(f"{folder}: no frame-XXXXXX.color.png images")
        for image in images:
            pose = _pose_path(image)
            if not pose.is_file():
                raise DatasetError(f"{pose}: pose file missing for {image.name}")
            rotation, position = read_pose_file(pose)
            frames.append(Frame(image=image, name=image.relative_to(root).as_posix(), sequence=sequence,
                                rotation=rotation, position=position))
    return frames


def read(root: Path) -> Scene:
    root = Path(root)
    val = read_split(root, "val") if (root / SPLIT_FILES["val"]).is_file() else []
    return Scene(root=root, format=NAME, train=read_split(root, "train"), test=read_split(root, "test"), val=val)


def write_poses(root: Path, train: list[Frame], test: list[Frame], camera=None, val: list[Frame] = ()) -> None:
    """Pose files beside the images (already at root/name) and the split files."""
    root = Path(root)
    for frame in [*train, *test, *val]:
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = frame.rotation, frame.position
        np.savetxt(_pose_path(root / frame.name), m, fmt="%.9e", delimiter="\t")
    for split, frames in (("train", train), ("test", test), ("val", val)):
        if not frames:
            continue
        numbers = dict.fromkeys(int(f.sequence.removeprefix("seq-")) for f in frames)
        (root / SPLIT_FILES[split]).write_text("".join(f"sequence{n}\n" for n in numbers))
