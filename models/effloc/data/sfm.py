"""The points of a structure-from-motion reconstruction, as the layouts that record
one write them (COLMAP's points3D.txt with each image's 2D points, Cambridge's
reconstruction.nvm). Training does not read them; the map builder (`effloc map build`)
checks a scene's poses and camera against them before it maps.

A point's observations name frames by their index in the written order (train frames,
then test frames) and their pixels with the first pixel's centre at (0, 0)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Point:
    xyz: np.ndarray
    # (frame index, u, v): pixel centres at integers (OpenCV's convention).
    observations: list[tuple[int, float, float]] = field(default_factory=list)
