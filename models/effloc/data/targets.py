"""The network's targets, AtLoc's: t_norm = (c - mean) / std with the training split's
per-axis statistics (AtLoc's pose_stats.txt), and log q of the camera-to-world
orientation on the w >= 0 hemisphere. `poses_from_output` is the inverse."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..pose import decode_output, qlog
from .frame import DatasetError, Frame, positions, quaternions

# A split that never moves along an axis (a planar walk) has std 0 there; dividing
# by it would blow the targets up. AtLoc would produce NaNs; use 1 m instead.
MIN_STD = 1e-6


@dataclass(frozen=True)
class PoseStats:
    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def of(cls, frames: list[Frame]) -> "PoseStats":
        if not frames:
            raise DatasetError("cannot compute pose statistics of an empty training split")
        p = positions(frames)
        std = p.std(axis=0)
        return cls(p.mean(axis=0), np.where(std < MIN_STD, 1.0, std))

    def save(self, path: str | Path) -> None:
        """AtLoc's pose_stats.txt: row 0 the mean, row 1 the std, metres."""
        np.savetxt(path, np.stack([self.mean, self.std]), fmt="%.9f")

    @classmethod
    def load(cls, path: str | Path) -> "PoseStats":
        from ..pose import load_pose_stats

        mean, std = load_pose_stats(str(path))
        return cls(np.array(mean), np.array(std))

    def as_lists(self) -> tuple[list[float], list[float]]:
        return [float(v) for v in self.mean], [float(v) for v in self.std]


def targets(frames: list[Frame], stats: PoseStats) -> torch.Tensor:
    """[N, 6] float32 = [t_norm, log q] for these frames."""
    t = (positions(frames) - stats.mean) / stats.std
    log_q = qlog(torch.from_numpy(quaternions(frames)))
    return torch.cat([torch.from_numpy(t), log_q], dim=1).float()


def poses_from_output(output: torch.Tensor, stats: PoseStats) -> tuple[np.ndarray, np.ndarray]:
    """Network output [N, 6] -> (positions [N, 3] in metres, unit quaternions [N, 4])."""
    position, quaternion = decode_output(output.double(), torch.from_numpy(stats.mean), torch.from_numpy(stats.std))
    return position.numpy(), quaternion.numpy()
