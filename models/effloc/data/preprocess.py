"""MapNet's RobotCar preprocessing, once per drive: demosaic the raw Bayer images,
undistort them with the SDK's camera model when given, resize the shorter side to
256 (Pillow bilinear, what torchvision's Resize does) and store them as PNG in
`<drive>/stereo/centre_processed/`, which the reader then prefers to the raw images.

Full-size images are 1280x960; decoding and demosaicing them costs more than a
training step, and the processed drive is ~4x smaller on disk. The work goes into
`centre_processed.partial/` and is renamed when complete, so an interrupted run
continues where it stopped and a half-done folder is never read as a whole one.
"""

from __future__ import annotations

import os
import sys
from multiprocessing import get_context
from pathlib import Path

from PIL import Image

from . import robotcar
from .bayer import DistortionTable, load_raw
from .cache import resize_shorter_side
from .frame import DatasetError

_distortion: DistortionTable | None = None


def _init(distortion_path: str | None) -> None:
    global _distortion
    _distortion = DistortionTable(distortion_path) if distortion_path else None


def _process(job: tuple[Path, Path, int]) -> None:
    raw, out, resize = job
    rgb = load_raw(raw, robotcar.BAYER_PATTERN, _distortion)
    small = resize_shorter_side(Image.fromarray(rgb), resize) if resize else rgb
    tmp = out.with_name(out.name + ".tmp")
    Image.fromarray(small).save(tmp, format="PNG", compress_level=1)
    os.replace(tmp, out)


def preprocess_drive(root: Path, drive: str, camera_models: Path | None = None, resize: int = 256,
                     workers: int | None = None, progress: bool = True) -> int:
    """Process one drive; returns the number of images written (0 if already done)."""
    folder = Path(root) / drive
    done = folder / robotcar.PROCESSED_IMAGES
    if done.is_dir():
        return 0
    times = robotcar.read_timestamps(folder / robotcar.TIMESTAMPS)
    raw_folder = folder / robotcar.RAW_IMAGES
    partial = done.with_name(done.name + ".partial")
    partial.mkdir(parents=True, exist_ok=True)
    jobs = []
    for t in times:
        raw = raw_folder / f"{t}.png"
        if not raw.is_file():
            raise DatasetError(f"{raw}: image missing (listed in {folder / robotcar.TIMESTAMPS})")
        out = partial / f"{t}.png"
        if not out.is_file():
            jobs.append((raw, out, resize))
    distortion = None
    if camera_models:
        distortion = Path(camera_models) / f"{robotcar.CAMERA_MODEL}_distortion_lut.bin"
        if not distortion.is_file():
            raise DatasetError(f"{distortion}: missing; --camera-models is the SDK's models/ folder")
        DistortionTable(distortion)  # a broken table fails here, before the workers start
    from tqdm import tqdm

    workers = workers or len(os.sched_getaffinity(0))
    with get_context("fork").Pool(workers, initializer=_init,
                                  initargs=(str(distortion) if distortion else None,)) as pool:
        for _ in tqdm(pool.imap_unordered(_process, jobs, chunksize=8), total=len(jobs), unit="img",
                      desc=f"{drive}: {len(jobs)} of {len(times)} images", disable=not progress, file=sys.stderr):
            pass
    os.replace(partial, done)
    return len(jobs)
