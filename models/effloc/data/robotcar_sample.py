"""A small synthetic RobotCar download, in the dataset's real layout, for the tests and
for trying the commands without the data:

    python -m effloc.data.robotcar_sample OUT [--images 40] [--size 64x48]

Four drives named as the LOOP split's (two training, LOOP1 and LOOP2), each a car at
~12 m/s turning through yaw = +-pi, with its INS at ~50 Hz (a few rows of bad status
holding wrong values, which must be ignored), image timestamps at ~16 Hz with jitter,
and raw GBRG Bayer PNGs whose colours follow the car's position. Deterministic for
a seed: the same files every time, which is what the golden values rest on.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

from . import robotcar
from .bayer import bayer_masks

DRIVES = [*robotcar.SPLITS["loop"].train, *robotcar.SPLITS["loop"].test.values()]
START_US = 1403774000000000
INS_PERIOD_US = 20000
IMAGE_PERIOD_US = 62500
HEADER = ("timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,"
          "velocity_north,velocity_east,velocity_down,roll,pitch,yaw")


def _motion(rng: np.random.Generator, seconds: float):
    """A function t (s) -> (northing, easting, altitude, roll, pitch, yaw)."""
    speed = 11.0 + 2.0 * rng.random()
    yaw0, rate = np.pi - 0.6 + 0.2 * rng.random(), 0.35 + 0.1 * rng.random()  # through +pi
    north0, east0 = 5735400.0 + 100 * rng.random(), 620000.0 + 100 * rng.random()
    phase = rng.random(3) * 2 * np.pi
    grid = np.linspace(0.0, seconds, 4001)
    yaw_grid = yaw0 + rate * grid
    dt = grid[1] - grid[0]
    north = north0 + np.concatenate([[0], np.cumsum(speed * np.cos(yaw_grid[:-1]) * dt)])
    east = east0 + np.concatenate([[0], np.cumsum(speed * np.sin(yaw_grid[:-1]) * dt)])

    def at(t):
        t = np.asarray(t, dtype=np.float64)
        yaw = np.angle(np.exp(1j * (yaw0 + rate * t)))  # wrapped to (-pi, pi], as the INS reports it
        return np.stack([np.interp(t, grid, north), np.interp(t, grid, east),
                         110.0 + 0.8 * np.sin(0.7 * t + phase[0]), 0.02 * np.sin(2.1 * t + phase[1]),
                         0.015 * np.sin(1.3 * t + phase[2]), yaw], axis=-1)
    return at


def _mosaic(rgb: np.ndarray) -> np.ndarray:
    red, green, blue = bayer_masks(rgb.shape[:2], robotcar.BAYER_PATTERN)
    return (rgb[..., 0] * red + rgb[..., 1] * green + rgb[..., 2] * blue).astype(np.uint8)


def _picture(pose: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """An RGB picture that changes with where the car is and which way it faces."""
    w, h = size
    y, x = np.mgrid[0:h, 0:w] / max(w, h)
    n, e, _, _, _, yaw = pose
    r = 128 + 100 * np.sin(6 * x + 0.3 * n + yaw)
    g = 128 + 100 * np.sin(5 * y - 0.2 * e)
    b = 128 + 100 * np.sin(4 * (x + y) + 2 * yaw)
    return np.clip(np.stack([r, g, b], axis=-1), 0, 255).astype(np.uint8)


def write_drive(root: Path, drive: str, seed: int, images: int, size: tuple[int, int]) -> None:
    rng = np.random.default_rng(seed)
    folder = Path(root) / drive
    (folder / robotcar.RAW_IMAGES).mkdir(parents=True, exist_ok=True)
    (folder / "gps").mkdir(parents=True, exist_ok=True)
    start = START_US + seed * 3_600_000_000
    image_times = start + 300_000 + np.arange(images) * IMAGE_PERIOD_US + rng.integers(-3000, 3000, images)
    end = int(image_times[-1]) + 300_000
    ins_times = np.arange(start, end, INS_PERIOD_US)
    ins_times = ins_times + rng.integers(-1500, 1500, len(ins_times))
    seconds = (end - start) / 1e6 + 1
    motion = _motion(rng, seconds)
    bad = set(rng.choice(np.arange(5, len(ins_times) - 5), size=4, replace=False).tolist())
    lines = [HEADER]
    for i, t in enumerate(ins_times):
        n, e, alt, roll, pitch, yaw = motion((t - start) / 1e6)
        status = robotcar.GOOD_STATUS
        if i in bad:  # what must not be used: far off, and said to be so
            status, n, e, yaw = "INS_BAD_GPS_AGREEMENT", n + 40.0, e - 25.0, yaw + 0.5
        lines.append(f"{t},{status},51.7{i % 10:04d},-1.25{i % 7:04d},{alt:.6f},{n:.6f},{e:.6f},{-alt:.6f},30U,"
                     f"0.0,0.0,0.0,{roll:.6f},{pitch:.6f},{yaw:.6f}")
    (folder / robotcar.INS).write_text("\n".join(lines) + "\n")
    (folder / robotcar.TIMESTAMPS).write_text("".join(f"{t} 1\n" for t in image_times))
    for t in image_times:
        pose = motion((t - start) / 1e6)
        Image.fromarray(_mosaic(_picture(pose, size))).save(folder / robotcar.RAW_IMAGES / f"{t}.png")


def write_sample(root: Path, images: int = 40, size: tuple[int, int] = (64, 48), seed: int = 0) -> list[str]:
    """The four LOOP drives under `root`; returns their names."""
    for i, drive in enumerate(DRIVES):
        write_drive(root, drive, seed * 10 + i + 1, images, size)
    return DRIVES


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m effloc.data.robotcar_sample", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path)
    parser.add_argument("--images", type=int, default=40, help="images per drive")
    parser.add_argument("--size", default="64x48", help="WxH of the raw images")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    drives = write_sample(args.out, args.images, (w, h), args.seed)
    print(f"wrote {len(drives)} drives ({', '.join(drives)}) to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
