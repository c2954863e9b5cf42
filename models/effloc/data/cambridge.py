"""Cambridge Landmarks: dataset_train.txt / dataset_test.txt, three header lines, then
`seqN/frameXXXXX.png X Y Z W P Q R`: the camera centre and the world-to-camera rotation
quaternion (VisualSFM's NVM convention); reconstruction.nvm, the VisualSFM model the
poses come from, is read by the map builder only."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import geometry
from .frame import DatasetError, Frame, Scene, split_file_lines

NAME = "cambridge"
SPLIT_FILES = {"train": "dataset_train.txt", "test": "dataset_test.txt"}
MODEL_FILE = "reconstruction.nvm"
HEADER = ["Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", ""]


def sequence_name(index: int) -> str:
    return f"seq{index}"


def image_name(sequence: str, index: int) -> str:
    return f"{sequence}/frame{index:05d}.png"


def read_split(root: Path, split: str) -> list[Frame]:
    path = root / SPLIT_FILES[split]
    frames = []
    for number, line in split_file_lines(path, f"Cambridge Landmarks lists each split's images and poses in "
                                               f"{SPLIT_FILES['train']} and {SPLIT_FILES['test']}"):
        if number <= len(HEADER) or not line.strip():
            continue
        fields = line.split()
        if len(fields) != 8:
            raise DatasetError(f"{path}:{number}: expected 'IMAGE X Y Z W P Q R', got {line.strip()!r}")
        try:
            values = np.array([float(v) for v in fields[1:]])
        except ValueError:
            raise DatasetError(f"{path}:{number}: pose is not 7 numbers: {line.strip()!r}") from None
        if not np.isfinite(values).all():
            raise DatasetError(f"{path}:{number}: pose is not finite: {line.strip()!r}")
        norm = np.linalg.norm(values[3:])
        if abs(norm - 1.0) > geometry.RIGID_TOLERANCE:
            raise DatasetError(f"{path}:{number}: quaternion is not unit length (|q| = {norm:.6g})")
        image = root / fields[0]
        if not image.is_file():
            raise DatasetError(f"{path}:{number}: image {image} does not exist")
        world_to_camera = geometry.matrix_from_quaternion(values[3:])
        frames.append(Frame(image=image, name=fields[0], sequence=Path(fields[0]).parts[0],
                            rotation=world_to_camera.T, position=values[:3]))
    if not frames:
        raise DatasetError(f"{path}: the {split} split lists no images")
    return frames


def read(root: Path) -> Scene:
    root = Path(root)
    return Scene(root=root, format=NAME, train=read_split(root, "train"), test=read_split(root, "test"))


def write_nvm(path: Path, frames: list[Frame], camera, points=()) -> None:
    """VisualSFM's NVM_V3 model of `frames` (as Cambridge's reconstruction.nvm): one
    focal length and no distortion per camera, measurements relative to the image's
    centre. camera: (width, height, fx, fy, cx, cy), pixel centres at integers."""
    width, height, fx, _, _, _ = camera
    lines = ["NVM_V3", "", str(len(frames))]
    for f in frames:
        w, p, q, r = geometry.quaternion_from_matrix(f.rotation.T)
        x, y, z = f.position
        lines.append(f"{f.name} {fx:.6f} {w:.12f} {p:.12f} {q:.12f} {r:.12f} {x:.9f} {y:.9f} {z:.9f} 0 0")
    lines += ["", str(len(points))]
    centre = (width / 2 - 0.5, height / 2 - 0.5)
    features = [0] * len(frames)  # each image's next feature index
    for point in points:
        measured = []
        for i, u, v in point.observations:
            measured.append(f"{i} {features[i]} {u - centre[0]:.3f} {v - centre[1]:.3f}")
            features[i] += 1
        x, y, z = point.xyz
        lines.append(f"{x:.6f} {y:.6f} {z:.6f} 128 128 128 {len(measured)} {' '.join(measured)}")
    lines += ["", "0", ""]  # no further models
    path.write_text("\n".join(lines))


def write_poses(root: Path, train: list[Frame], test: list[Frame], camera=None, points=()) -> None:
    if camera is not None:
        write_nvm(Path(root) / MODEL_FILE, [*train, *test], camera, points)
    for split, frames in (("train", train), ("test", test)):
        lines = list(HEADER)
        for f in frames:
            w, p, q, r = geometry.quaternion_from_matrix(f.rotation.T)
            x, y, z = f.position
            lines.append(f"{f.name} {x:.9f} {y:.9f} {z:.9f} {w:.12f} {p:.12f} {q:.12f} {r:.12f}")
        (Path(root) / SPLIT_FILES[split]).write_text("\n".join(lines) + "\n")
