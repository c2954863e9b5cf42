"""Inspect a dataset before training on it.

    python -m effloc.data poses --format 7scenes DIR [--out poses.csv]

Writes one row per image, `sequence,timestamp,x,y,z,qw,qx,qy,qz` (camera-to-world;
timestamp = the image's path relative to DIR; training split first, then test), to
--out or standard output, and a summary of counts and extents per split to standard
error.
"""

from __future__ import annotations

import argparse
import csv
import sys

import numpy as np

from .frame import DatasetError, Scene, positions
from .layouts import FORMATS, read_dataset

CSV_HEADER = ["sequence", "timestamp", "x", "y", "z", "qw", "qx", "qy", "qz"]


def write_poses_csv(scene: Scene, out) -> None:
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CSV_HEADER)
    for split in ("train", "test"):
        for f in scene.split(split):
            writer.writerow([f.sequence, f.name, *(f"{v:.6f}" for v in f.position),
                             *(f"{v:.9f}" for v in f.quaternion)])


def summary(scene: Scene) -> str:
    lines = [f"{scene.root} ({scene.format})"]
    for split in ("train", "test"):
        frames = scene.split(split)
        p = positions(frames)
        lo, hi = p.min(axis=0), p.max(axis=0)
        steps = [np.linalg.norm(np.diff(positions([f for f in frames if f.sequence == s]), axis=0), axis=1).sum()
                 for s in scene.sequences(split)]
        lines.append(f"  {split}: {len(frames)} images in {len(steps)} sequences "
                     f"({', '.join(scene.sequences(split))}); path length {sum(steps):.1f} m; "
                     f"x {lo[0]:.2f}..{hi[0]:.2f}, y {lo[1]:.2f}..{hi[1]:.2f}, z {lo[2]:.2f}..{hi[2]:.2f} m")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m effloc.data", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    poses = sub.add_parser("poses", help="one CSV row per image, summary on stderr")
    poses.add_argument("root", help="the dataset folder")
    poses.add_argument("--format", choices=sorted(FORMATS), required=True)
    poses.add_argument("--out", help="CSV file (default: standard output)")
    args = parser.parse_args(argv)
    try:
        scene = read_dataset(args.format, args.root)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.out:
        with open(args.out, "w", newline="") as out:
            write_poses_csv(scene, out)
    else:
        write_poses_csv(scene, sys.stdout)
    print(summary(scene), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
