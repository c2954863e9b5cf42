"""Inspect a dataset before training on it, and prepare RobotCar's images.

    python -m effloc.data poses --format 7scenes DIR [--out poses.csv]
    python -m effloc.data poses --format robotcar DIR --robotcar-split loop [--robotcar-poses mapnet]
    python -m effloc.data preprocess DIR --robotcar-split loop [--camera-models SDK/models]
    python -m effloc.data pose-modes DIR --robotcar-split loop

poses writes one row per image, `sequence,timestamp,x,y,z,qw,qx,qy,qz` (camera- or,
for RobotCar, vehicle-to-world; timestamp = the image's timestamp in microseconds for
RobotCar, else the image's path relative to DIR; training split first, then test),
to --out or standard output, and a summary of counts and extents per split to
standard error.

preprocess demosaics, undistorts (with the SDK's camera models, when given) and
resizes the RobotCar drives of a split once, as MapNet's process_robotcar_images.py
(see effloc/data/preprocess.py).

pose-modes prints, per RobotCar drive, how far the poses MapNet's pipeline put on each
image are from the image's interpolated pose (see effloc/data/robotcar.py): from
holding the last INS row alone, and from that plus the one-image shift.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from . import robotcar
from .frame import DatasetError, Frame, Scene, positions
from .layouts import FORMATS, add_dataset_options, dataset_options, read_dataset

CSV_HEADER = ["sequence", "timestamp", "x", "y", "z", "qw", "qx", "qy", "qz"]


def write_poses_csv(scene: Scene, out) -> None:
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CSV_HEADER)
    for split in ("train", "test"):
        for f in scene.split(split):
            writer.writerow([f.sequence, f.name if f.timestamp is None else f.timestamp,
                             *(f"{v:.6f}" for v in f.position), *(f"{v:.9f}" for v in f.quaternion)])


def summary(scene: Scene) -> str:
    lines = [f"{scene.root} ({scene.format})"]
    for split in ("train", "test"):
        frames = scene.split(split)
        p = positions(frames)
        lo, hi = p.min(axis=0), p.max(axis=0)
        steps = [np.linalg.norm(np.diff(positions([f for f in frames if f.sequence == s]), axis=0), axis=1).sum()
                 for s in scene.sequences(split)]
        names = [s if scene.label(s) == s else f"{scene.label(s)} {s}" for s in scene.sequences(split)]
        lines.append(f"  {split}: {len(frames)} images in {len(steps)} sequences "
                     f"({', '.join(names)}); path length {sum(steps):.1f} m; "
                     f"x {lo[0]:.2f}..{hi[0]:.2f}, y {lo[1]:.2f}..{hi[1]:.2f}, z {lo[2]:.2f}..{hi[2]:.2f} m")
    lines += [f"  note: {n}" for n in scene.notes]
    return "\n".join(lines)


def _preprocess(args: argparse.Namespace) -> int:
    from .preprocess import preprocess_drive

    root = Path(args.root)
    train, test, *_ = robotcar.choose_split(root, args.robotcar_split, args.train_drives, args.test_drives)
    for drive in dict.fromkeys(train + test):
        written = preprocess_drive(root, drive, args.camera_models, args.resize, args.workers,
                                   progress=not args.no_progress)
        state = f"{written} images processed" if written else "already processed"
        print(f"{drive}: {state} -> {root / drive / robotcar.PROCESSED_IMAGES}", file=sys.stderr)
    return 0


def _difference(a: list, b: list) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and rotation (deg) differences of paired frames."""
    from ..pose import rotation_error_deg
    import torch

    metres = np.linalg.norm(positions(a) - positions(b), axis=1)
    degrees = rotation_error_deg(torch.from_numpy(np.stack([f.quaternion for f in a])),
                                 torch.from_numpy(np.stack([f.quaternion for f in b]))).numpy()
    return metres, degrees


def _pose_modes(args: argparse.Namespace) -> int:
    options = {**dataset_options(args), "poses": None}
    exact = read_dataset("robotcar", args.root, **options)
    mapnet = read_dataset("robotcar", args.root, **{**options, "poses": "mapnet"})
    tracks = {}
    for drive in dict.fromkeys(f.sequence for f in exact.train + exact.test):
        track = robotcar.read_ins(Path(args.root) / drive / robotcar.INS)
        tracks[drive] = track
    print("drive,images,quirk,median_m,mean_m,max_m,median_deg,mean_deg,max_deg")
    for split in ("train", "test"):
        for drive in exact.sequences(split):
            e = [f for f in exact.split(split) if f.sequence == drive]
            m = [f for f in mapnet.split(split) if f.sequence == drive]
            times = np.array([f.timestamp for f in e], dtype=np.int64)
            p, r, _ = robotcar.hold(tracks[drive], times)
            hold_only = [Frame(f.image, f.name, drive, r[i], p[i]) for i, f in enumerate(e)]
            # mapnet frame k + 1 shows image k: compare each image's two poses.
            by_image = {f.name: f for f in e}
            shown = [(by_image[g.name], g) for g in m[1:] if g.name in by_image]
            for quirk, (a, b) in (("floor division", (e, hold_only)),
                                  ("floor division + shift", ([x for x, _ in shown], [y for _, y in shown]))):
                metres, degrees = _difference(a, b)
                print(f"{exact.label(drive)},{len(a)},{quirk},{np.median(metres):.3f},{metres.mean():.3f},"
                      f"{metres.max():.3f},{np.median(degrees):.3f},{degrees.mean():.3f},{degrees.max():.3f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m effloc.data", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    poses = sub.add_parser("poses", help="one CSV row per image, summary on stderr")
    poses.add_argument("root", help="the dataset folder")
    poses.add_argument("--format", choices=sorted(FORMATS), required=True)
    poses.add_argument("--out", help="CSV file (default: standard output)")
    add_dataset_options(poses, val_fraction=None)
    prep = sub.add_parser("preprocess", help="RobotCar: demosaic, undistort, resize once")
    prep.add_argument("root", help="the RobotCar folder holding the drives")
    prep.add_argument("--camera-models", type=Path, help="the RobotCar SDK's models/ folder (undistorts)")
    prep.add_argument("--resize", type=int, default=256, help="shorter side in pixels (0: keep 1280x960)")
    prep.add_argument("--workers", type=int, help="processes (default: one per core)")
    prep.add_argument("--no-progress", action="store_true")
    add_dataset_options(prep, val_fraction=None)
    modes = sub.add_parser("pose-modes", help="RobotCar: how far MapNet's poses are from interpolated ones")
    modes.add_argument("root", help="the RobotCar folder holding the drives")
    add_dataset_options(modes, val_fraction=None)
    args = parser.parse_args(argv)
    try:
        if args.command == "preprocess":
            return _preprocess(args)
        if args.command == "pose-modes":
            return _pose_modes(args)
        scene = read_dataset(args.format, args.root, **dataset_options(args))
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.out:
        with open(args.out, "w", newline="") as out:
            write_poses_csv(scene, out)
    else:
        try:
            write_poses_csv(scene, sys.stdout)
        except BrokenPipeError:  # `| head`: the reader has what it wanted
            sys.stdout = None
            return 0
    print(summary(scene), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
