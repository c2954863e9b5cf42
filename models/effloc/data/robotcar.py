"""Oxford RobotCar, as downloaded: one folder per drive (its date), each with

    <date>/stereo.timestamps            image timestamps, microseconds (+ chunk number)
    <date>/stereo/centre/<ts>.png       raw Bayer (GBRG) images of the centre stereo camera
    <date>/stereo/centre_processed/     the same demosaiced, undistorted, 256 px (optional,
                                        made by `python -m effloc.data preprocess`)
    <date>/gps/ins.csv                  the INS: timestamp, ins_status, ..., northing,
                                        easting, ..., altitude, ..., roll, pitch, yaw

Poses are the INS's (the vehicle's, as MapNet uses them): position (northing,
easting, altitude) in metres, UTM; orientation R = Rz(yaw) Ry(pitch) Rx(roll), the
SDK's Euler convention (vehicle x forward, y right, z down, to north-east-down).
Only rows whose status is INS_SOLUTION_GOOD are used, as in MapNet. Like MapNet's,
the position's third axis is altitude (up) while the orientation's is down: errors
(distances, angles) are unaffected; composing the two as one transform is not.

Two ways to put a pose on each image (`poses=`):

- "interpolated" (default): the pose at the image's own timestamp, linear in position
  and spherical-linear in rotation between the INS rows around it (a yaw going
  through +-pi takes the short way). Images outside the INS's time span are left out.
- "mapnet": what MapNet's pipeline computed, so numbers can be set beside published
  ones. Its SDK divides integer microseconds with floor division, so the
  "interpolation" fraction is always 0: each image gets the last INS row at or before
  its timestamp. And its loader passes its own timestamp list to the SDK, which
  inserts the origin timestamp at the front, so image k is paired with the pose of
  image k + 1 (image 0 appears twice and the last image never; SDK issue #33).

Splits: `split="loop"` / `"full"` (the paper's Table II: two training drives, two test
drives each, named LOOP1, LOOP2, FULL1, FULL2), `"mapnet-loop"` / `"mapnet-full"`
(MapNet's released split files, which test on LOOP1 and FULL2 only), any lists
(`train_sequences=`, `test_sequences=`), or MapNet's `train_split.txt` /
`test_split.txt` in the root (lines starting with # are left out).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .frame import DatasetError, Frame, Scene, split_file_lines

NAME = "robotcar"
BAYER_PATTERN = "gbrg"  # the stereo camera's (the SDK's BAYER_STEREO)
RAW_IMAGES = "stereo/centre"
PROCESSED_IMAGES = "stereo/centre_processed"
TIMESTAMPS = "stereo.timestamps"
INS = "gps/ins.csv"
# The SDK's camera model for the centre image of the Bumblebee XB3.
CAMERA_MODEL = "stereo_narrow_left"
GOOD_STATUS = "INS_SOLUTION_GOOD"
POSE_MODES = ("interpolated", "mapnet")
INS_COLUMNS = ("timestamp", "ins_status", "northing", "easting", "altitude", "roll", "pitch", "yaw")
SPLIT_FILES = {"train": "train_split.txt", "test": "test_split.txt"}


@dataclass(frozen=True)
class NamedSplit:
    train: tuple[str, ...]
    test: dict[str, str]  # label -> drive
    description: str


# The paper's Table II; MapNet's own split files comment out one test drive of each.
SPLITS = {
    "loop": NamedSplit(("2014-06-26-08-53-56", "2014-06-26-09-24-58"),
                       {"LOOP1": "2014-06-23-15-41-25", "LOOP2": "2014-06-23-15-36-04"},
                       "LOOP (1120 m), the paper's Table II: 2 cloudy training drives, 2 sunny test drives"),
    "full": NamedSplit(("2014-11-28-12-07-13", "2014-12-02-15-30-08"),
                       {"FULL1": "2014-12-09-13-21-02", "FULL2": "2014-12-12-10-45-15"},
                       "FULL (9562 m), the paper's Table II: 2 training drives, 2 test drives, all cloudy"),
    "mapnet-loop": NamedSplit(("2014-06-26-08-53-56", "2014-06-26-09-24-58"), {"LOOP1": "2014-06-23-15-41-25"},
                              "MapNet's loop/test_split.txt: LOOP1 only (LOOP2 commented out)"),
    "mapnet-full": NamedSplit(("2014-11-28-12-07-13", "2014-12-02-15-30-08"), {"FULL2": "2014-12-12-10-45-15"},
                              "MapNet's full/test_split.txt: FULL2 only (FULL1 commented out)"),
}


def image_name(sequence: str, timestamp: int) -> str:
    return f"{sequence}/{RAW_IMAGES}/{timestamp}.png"


@dataclass
class InsTrack:
    """The INS rows of one drive whose status is good, in time order."""

    path: Path
    timestamps: np.ndarray  # int64 microseconds [N]
    positions: np.ndarray  # [N, 3] northing, easting, altitude (m)
    rpy: np.ndarray  # [N, 3] roll, pitch, yaw (rad)
    rows: int  # rows in the file, good or not


def read_ins(path: Path) -> InsTrack:
    try:
        handle = open(path, newline="")
    except OSError as e:
        raise DatasetError(f"{path}: INS file missing or unreadable ({e.strerror}); "
                           f"download the drive's gps archive") from None
    with handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        if header is None:
            raise DatasetError(f"{path}: empty INS file")
        header = [h.strip() for h in header]
        missing = [c for c in INS_COLUMNS if c not in header]
        if missing:
            raise DatasetError(f"{path}:1: INS header lacks {', '.join(missing)} (has {', '.join(header)})")
        at = {c: header.index(c) for c in INS_COLUMNS}
        timestamps, values, rows = [], [], 0
        for number, row in enumerate(reader, 2):
            if not row:
                continue
            rows += 1
            if len(row) != len(header):
                raise DatasetError(f"{path}:{number}: {len(row)} fields, the header has {len(header)}")
            if row[at["ins_status"]].strip() != GOOD_STATUS:
                continue
            try:
                t = int(row[at["timestamp"]])
                v = [float(row[at[c]]) for c in INS_COLUMNS[2:]]
            except ValueError:
                raise DatasetError(f"{path}:{number}: unparsable INS row {','.join(row)[:120]!r}") from None
            if not np.isfinite(v).all():
                raise DatasetError(f"{path}:{number}: INS row is not finite")
            if timestamps and t <= timestamps[-1]:
                raise DatasetError(f"{path}:{number}: timestamp {t} is not after the previous good row's "
                                   f"{timestamps[-1]}")
            timestamps.append(t)
            values.append(v)
    if not timestamps:
        raise DatasetError(f"{path}: no INS row has status {GOOD_STATUS} ({rows} rows)")
    v = np.asarray(values, dtype=np.float64)
    return InsTrack(path, np.asarray(timestamps, dtype=np.int64), v[:, :3].copy(), v[:, 3:].copy(), rows)


def read_timestamps(path: Path) -> np.ndarray:
    """stereo.timestamps: `<microseconds> <chunk>` per line -> int64 [N]."""
    if not path.is_file():
        raise DatasetError(f"{path}: image timestamps missing; download the drive's stereo_centre archive")
    out = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            t = int(line.split()[0])
        except ValueError:
            raise DatasetError(f"{path}:{number}: expected '<timestamp> <chunk>', got {line!r}") from None
        if out and t <= out[-1]:
            raise DatasetError(f"{path}:{number}: timestamp {t} is not after the previous one ({out[-1]})")
        out.append(t)
    if not out:
        raise DatasetError(f"{path}: no image timestamps")
    return np.asarray(out, dtype=np.int64)


def quaternions_from_rpy(rpy: np.ndarray) -> np.ndarray:
    """[N, 3] roll, pitch, yaw -> [N, 4] w-first quaternions of Rz(yaw) Ry(pitch) Rx(roll)."""
    half = np.asarray(rpy, dtype=np.float64) / 2
    cr, cp, cy = np.cos(half).T
    sr, sp, sy = np.sin(half).T
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=1)


def matrices_from_quaternions(q: np.ndarray) -> np.ndarray:
    """[N, 4] w-first unit quaternions -> [N, 3, 3]."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1),
    ], axis=1)


def slerp(q0: np.ndarray, q1: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Row-wise spherical linear interpolation of unit quaternions, the short way."""
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    close = sin < 1e-9  # (nearly) the same rotation: linear is exact enough, and finite
    safe = np.where(close, 1.0, sin)
    s0 = np.where(close, 1 - f, np.sin((1 - f) * theta) / safe)
    s1 = np.where(close, f, np.sin(f * theta) / safe)
    q = s0[:, None] * q0 + s1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def interpolate(track: InsTrack, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SE(3) poses at `times` (int64 us): (positions [M, 3], rotations [M, 3, 3], inside [M]);
    rows outside the track's time span are not meaningful and flagged False."""
    ts = track.timestamps
    upper = np.searchsorted(ts, times, side="right")  # the SDK's bisect.bisect
    inside = (upper >= 1) & (times <= ts[-1])
    lower = np.clip(upper - 1, 0, len(ts) - 1)
    upper = np.clip(upper, 0, len(ts) - 1)
    span = (ts[upper] - ts[lower]).astype(np.float64)
    f = np.where(span > 0, (times - ts[lower]) / np.where(span > 0, span, 1.0), 0.0)
    positions = (1 - f)[:, None] * track.positions[lower] + f[:, None] * track.positions[upper]
    q = slerp(quaternions_from_rpy(track.rpy[lower]), quaternions_from_rpy(track.rpy[upper]), f)
    return positions, matrices_from_quaternions(q), inside


def hold(track: InsTrack, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MapNet's poses at `times`: the last good row at or before each (floor division
    made the SDK's fraction 0)."""
    upper = np.searchsorted(track.timestamps, times, side="right")
    inside = (upper >= 1) & (times <= track.timestamps[-1])
    lower = np.clip(upper - 1, 0, len(track.timestamps) - 1)
    return (track.positions[lower].copy(), matrices_from_quaternions(quaternions_from_rpy(track.rpy[lower])),
            inside)


def image_folder(drive: Path) -> tuple[Path, str | None]:
    """The processed images when they exist (RGB, no demosaicing), else the raw ones."""
    processed = drive / PROCESSED_IMAGES
    return (processed, None) if processed.is_dir() else (drive / RAW_IMAGES, BAYER_PATTERN)


def read_drive(root: Path, drive_name: str, poses: str, listed_in: str) -> tuple[list[Frame], str | None]:
    """Frames of one drive, and a note when some images had no INS pose."""
    drive = root / drive_name
    if not drive.is_dir():
        raise DatasetError(f"{listed_in}: lists drive {drive_name}, but {drive} does not exist "
                           f"(download its stereo_centre and gps archives into {root})")
    times = read_timestamps(drive / TIMESTAMPS)
    track = read_ins(drive / INS)
    positions, rotations, inside = (interpolate if poses == "interpolated" else hold)(track, times)
    images = times
    if poses == "mapnet":
        # MapNet's loader: the SDK inserted the origin into the loader's own list.
        images = np.concatenate([times[:1], times[:-1]])
    folder, bayer = image_folder(drive)
    frames = []
    for i in np.flatnonzero(inside):
        path = folder / f"{images[i]}.png"
        if not path.is_file():
            raise DatasetError(f"{path}: image missing (listed in {drive / TIMESTAMPS})")
        frames.append(Frame(image=path, name=path.relative_to(root).as_posix(), sequence=drive_name,
                            rotation=rotations[i], position=positions[i], timestamp=int(times[i]), bayer=bayer))
    if not frames:
        raise DatasetError(f"{drive / INS}: no image of {drive / TIMESTAMPS} lies within the INS's good rows "
                           f"({track.timestamps[0]}..{track.timestamps[-1]})")
    note = None
    if len(frames) < len(times):
        note = (f"{drive_name}: {len(times) - len(frames)} of {len(times)} images lie outside the good INS rows "
                f"({track.timestamps[0]}..{track.timestamps[-1]}) and are left out")
    return frames, note


def _split_file(root: Path, split: str) -> list[str]:
    path = root / SPLIT_FILES[split]
    drives = [line.strip() for _, line in split_file_lines(
        path, f"one drive folder per line; or choose a named split ({', '.join(SPLITS)}) or list the drives")
        if line.strip() and not line.lstrip().startswith("#")]
    if not drives:
        raise DatasetError(f"{path}: the {split} split lists no drives")
    return drives


def choose_split(root: Path, split: str | None, train_sequences, test_sequences):
    """(train drives, test drives, labels, benchmark name, where the lists came from)."""
    if split is not None and split not in SPLITS:
        raise DatasetError(f"unknown RobotCar split {split!r}; choose one of {', '.join(SPLITS)}")
    labels, benchmark = {}, None
    if split:
        named = SPLITS[split]
        train, test = list(named.train), list(named.test.values())
        labels = {drive: label for label, drive in named.test.items()}
        benchmark, source = split.removeprefix("mapnet-"), f"split {split!r}"
    elif not (train_sequences or test_sequences):
        train, test, source = _split_file(root, "train"), _split_file(root, "test"), f"{root}/*_split.txt"
    else:
        train, test, source = [], [], "the listed drives"
    train = list(train_sequences or train)
    test = list(test_sequences or test)
    if not train or not test:
        raise DatasetError(f"{root}: name both the training and the test drives (or a split: {', '.join(SPLITS)})")
    return train, test, labels, benchmark, source


def read(root: Path, split: str | None = None, train_sequences=None, test_sequences=None,
         poses: str = "interpolated") -> Scene:
    root = Path(root)
    if poses not in POSE_MODES:
        raise DatasetError(f"unknown RobotCar pose mode {poses!r}; choose one of {', '.join(POSE_MODES)}")
    train_drives, test_drives, labels, benchmark, source = choose_split(root, split, train_sequences,
                                                                        test_sequences)
    scene = Scene(root=root, format=NAME, train=[], test=[], labels=labels, benchmark=benchmark)
    for frames, drives in ((scene.train, train_drives), (scene.test, test_drives)):
        for drive in drives:
            drive_frames, note = read_drive(root, drive, poses, source)
            frames.extend(drive_frames)
            if note:
                scene.notes.append(note)
    return scene
