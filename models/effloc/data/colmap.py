"""A COLMAP text model: how users get poses for their own recordings.

    ROOT/images/NAME                          the images
    ROOT/sparse/0/images.txt                  (or ROOT/sparse/images.txt, ROOT/images.txt)
    ROOT/train.txt, ROOT/test.txt             the split

images.txt holds two lines per image: `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`
(world-to-camera: x_cam = R x_world + t, so the centre is -R^T t), then its 2D points,
which are not needed here. Each line of a split file is an image NAME, or a sequence:
the folder part of NAMEs (`walk1` selects every `walk1/...` image).
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath

import numpy as np

from . import geometry
from .frame import DatasetError, Frame, Scene, split_file_lines

NAME = "colmap"
SPLIT_FILES = {"train": "train.txt", "test": "test.txt"}
MODEL_CANDIDATES = ("sparse/0/images.txt", "sparse/images.txt", "images.txt")


def sequence_name(index: int) -> str:
    return f"seq{index}"


def image_name(sequence: str, index: int) -> str:
    return f"images/{sequence}/frame{index:05d}.png"


def sequence_of(name: str) -> str:
    parent = PurePosixPath(name).parent.as_posix()
    return "" if parent == "." else parent


def _model_file(root: Path) -> Path:
    for candidate in MODEL_CANDIDATES:
        if (root / candidate).is_file():
            return root / candidate
    raise DatasetError(f"{root}: no COLMAP text model (looked for {', '.join(MODEL_CANDIDATES)}; "
                       "convert a binary model with `colmap model_converter --output_type TXT`)")


def read_images_txt(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """NAME -> (camera-to-world rotation, camera centre)."""
    # Comment lines go; the rest alternate pose line / points line (possibly empty).
    lines = [(n, line) for n, line in enumerate(path.read_text().splitlines(), 1) if not line.startswith("#")]
    poses = {}
    for i in range(0, len(lines), 2):
        number, line = lines[i]
        if not line.strip():
            continue
        fields = line.split()
        if len(fields) < 10:
            raise DatasetError(f"{path}:{number}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME', "
                               f"got {line.strip()!r}")
        try:
            values = np.array([float(v) for v in fields[1:8]])
        except ValueError:
            raise DatasetError(f"{path}:{number}: pose is not 7 numbers: {line.strip()!r}") from None
        norm = np.linalg.norm(values[:4])
        if not np.isfinite(values).all() or abs(norm - 1.0) > geometry.RIGID_TOLERANCE:
            raise DatasetError(f"{path}:{number}: quaternion is not a finite unit quaternion (|q| = {norm:.6g})")
        name = " ".join(fields[9:])  # COLMAP names may contain spaces
        world_to_camera = geometry.matrix_from_quaternion(values[:4])
        poses[name] = (world_to_camera.T, -world_to_camera.T @ values[4:])
    if not poses:
        raise DatasetError(f"{path}: no images in the COLMAP model")
    return poses


def _read_split(root: Path, split: str, poses: dict, model: Path) -> list[Frame]:
    path = root / SPLIT_FILES[split]
    lines = split_file_lines(path, "one image NAME or sequence folder per line")
    by_sequence: dict[str, list[str]] = {}
    for name in sorted(poses):
        by_sequence.setdefault(sequence_of(name), []).append(name)
    names = []
    for number, line in lines:
        entry = line.strip()
        if not entry or entry.startswith("#"):
            continue
        if entry in poses:
            names.append(entry)
        elif entry.rstrip("/") in by_sequence:
            names.extend(by_sequence[entry.rstrip("/")])
        else:
            raise DatasetError(f"{path}:{number}: {entry!r} is neither an image nor a sequence of {model}")
    frames = []
    for name in names:
        image = root / "images" / name
        if not image.is_file():
            raise DatasetError(f"{model}: image {image} does not exist")
        rotation, position = poses[name]
        frames.append(Frame(image=image, name=f"images/{name}", sequence=sequence_of(name) or "all",
                            rotation=rotation, position=position))
    if not frames:
        raise DatasetError(f"{path}: the {split} split lists no images")
    return frames


def read(root: Path) -> Scene:
    root = Path(root)
    model = _model_file(root)
    poses = read_images_txt(model)
    return Scene(root=root, format=NAME, train=_read_split(root, "train", poses, model),
                 test=_read_split(root, "test", poses, model))


def write_poses(root: Path, train: list[Frame], test: list[Frame], camera=None, points=()) -> None:
    """camera: (width, height, fx, fy, cx, cy) of a PINHOLE camera shared by all images,
    cx, cy with the first pixel's centre at 0 (COLMAP's file puts it at 0.5: written
    moved by half a pixel); points: sfm.Point observed in [*train, *test]."""
    root = Path(root)
    sparse = root / "sparse/0"
    sparse.mkdir(parents=True, exist_ok=True)
    width, height, fx, fy, cx, cy = camera or (640, 480, 525.0, 525.0, 319.5, 239.5)
    (sparse / "cameras.txt").write_text("# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
                                        f"1 PINHOLE {width} {height} {fx} {fy} {cx + 0.5} {cy + 0.5}\n")
    frames = [*train, *test]
    seen: list[list[str]] = [[] for _ in frames]
    point_lines = ["# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    for point_id, point in enumerate(points, 1):
        track = []
        for index, u, v in point.observations:
            track.append(f"{index + 1} {len(seen[index])}")
            seen[index].append(f"{u + 0.5:.3f} {v + 0.5:.3f} {point_id}")
        x, y, z = point.xyz
        point_lines.append(f"{point_id} {x:.6f} {y:.6f} {z:.6f} 128 128 128 0.5 {' '.join(track)}")
    lines = ["# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "#   POINTS2D[] as (X, Y, POINT3D_ID)"]
    for image_id, f in enumerate(frames, 1):
        world_to_camera = f.rotation.T
        q = geometry.quaternion_from_matrix(world_to_camera)
        t = -world_to_camera @ f.position
        name = f.name.removeprefix("images/")
        lines.append(f"{image_id} {' '.join(f'{v:.12f}' for v in q)} {' '.join(f'{v:.9f}' for v in t)} 1 {name}")
        lines.append(" ".join(seen[image_id - 1]))
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")
    (sparse / "points3D.txt").write_text("\n".join(point_lines) + "\n")
    for split, frames in (("train", train), ("test", test)):
        sequences = dict.fromkeys(f.sequence for f in frames)
        (root / SPLIT_FILES[split]).write_text("".join(f"{s}\n" for s in sequences))
