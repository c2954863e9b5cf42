"""Raw camera images: Bayer demosaicing and look-up-table undistortion, as the RobotCar
SDK does them, with one deliberate difference.

The SDK demosaics with colour-demosaicing's bilinear filter (convolution with the
usual 3x3 kernels, edges reflected) and casts the float result to uint8. Reflection
at the border doubles the weight of same-colour neighbours, so edge pixels overshoot
up to twice the true value, and the cast wraps them modulo 256 (a bright edge turns
dark). Here the same filter is clipped to 0..255 before the same truncating cast:
every pixel the SDK gets right is identical, the overshooting ones saturate instead
of wrapping.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from .frame import DatasetError

PATTERNS = ("rggb", "bggr", "grbg", "gbrg")

_KERNEL_GREEN = np.array([[0, 1, 0], [1, 4, 1], [0, 1, 0]], dtype=np.float64) / 4
_KERNEL_RED_BLUE = np.array([[1, 2, 1], [2, 4, 2], [1, 2, 1]], dtype=np.float64) / 4


def bayer_masks(shape: tuple[int, int], pattern: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boolean (red, green, blue) masks of a 2x2-periodic Bayer mosaic, `pattern`
    naming the top-left 2x2 block row by row (RobotCar's stereo camera: gbrg)."""
    pattern = pattern.lower()
    if pattern not in PATTERNS:
        raise ValueError(f"unknown Bayer pattern {pattern!r}; choose one of {', '.join(PATTERNS)}")
    masks = {c: np.zeros(shape, dtype=bool) for c in "rgb"}
    for (dy, dx), colour in zip(((0, 0), (0, 1), (1, 0), (1, 1)), pattern):
        masks[colour][dy::2, dx::2] = True
    return masks["r"], masks["g"], masks["b"]


def demosaic_float(raw: np.ndarray, pattern: str) -> np.ndarray:
    """[H, W] mosaic -> [H, W, 3] float64 RGB, unclipped (the SDK's values)."""
    from scipy.ndimage import convolve

    cfa = np.asarray(raw, dtype=np.float64)
    red, green, blue = bayer_masks(cfa.shape, pattern)
    return np.stack([convolve(cfa * red, _KERNEL_RED_BLUE), convolve(cfa * green, _KERNEL_GREEN),
                     convolve(cfa * blue, _KERNEL_RED_BLUE)], axis=-1)


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Clip, then truncate as numpy's cast does (the SDK casts without clipping)."""
    return np.clip(image, 0, 255).astype(np.uint8)


def demosaic(raw: np.ndarray, pattern: str) -> np.ndarray:
    """[H, W] uint8 mosaic -> [H, W, 3] uint8 RGB."""
    return to_uint8(demosaic_float(raw, pattern))


class DistortionTable:
    """A RobotCar SDK camera model's undistortion look-up table
    (`<model>_distortion_lut.bin`: float64, 2 x H*W, the distorted (u, v) of every
    undistorted pixel), applied with bilinear interpolation and black outside, as the
    SDK's `CameraModel.undistort`."""

    def __init__(self, path: str | Path):
        path = Path(path)
        try:
            table = np.fromfile(path, dtype=np.float64)
        except OSError as e:
            raise DatasetError(f"{path}: cannot read the distortion table ({e})") from None
        if table.size == 0 or table.size % 2:
            raise DatasetError(f"{path}: a distortion table holds 2 x H*W float64 values, this one {table.size}")
        self.path = path
        self.uv = table.reshape(2, -1)

    def undistort(self, image: np.ndarray) -> np.ndarray:
        """[H, W, C] float or uint8 -> the same shape, float64."""
        from scipy.ndimage import map_coordinates

        h, w = image.shape[:2]
        if h * w != self.uv.shape[1]:
            raise DatasetError(f"{self.path}: the table is for {self.uv.shape[1]} pixels, the image has {w}x{h}")
        rows_cols = self.uv[::-1].reshape(2, h, w)  # (v, u): map_coordinates takes (row, column)
        return np.stack([map_coordinates(np.asarray(image[..., c], np.float64), rows_cols, order=1)
                         for c in range(image.shape[2])], axis=-1)


def load_raw(path: str | Path, pattern: str, distortion: DistortionTable | None = None) -> np.ndarray:
    """A raw Bayer PNG -> uint8 RGB [H, W, 3], demosaiced (and undistorted)."""
    try:
        with Image.open(path) as img:
            if img.mode != "L":
                raise DatasetError(f"{path}: expected a one-channel Bayer mosaic, got a {img.mode} image "
                                   f"(already demosaiced? then read it without the raw-image option)")
            raw = np.asarray(img)
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: cannot decode image ({e})") from None
    rgb = demosaic_float(raw, pattern)
    if distortion is not None:
        rgb = distortion.undistort(rgb)
    return to_uint8(rgb)
