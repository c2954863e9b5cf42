"""Rotations in float64 numpy: matrices, w-first quaternions, rigidity checks."""

from __future__ import annotations

import numpy as np

# Pose files carry 6-7 significant digits; a rotation further than this from
# orthonormal is not a rotation but a broken (or scaled, or sheared) matrix.
RIGID_TOLERANCE = 1e-3


def quaternion_from_matrix(r: np.ndarray) -> np.ndarray:
    """3x3 rotation -> w-first unit quaternion with w >= 0 (Shepperd's method, stable
    for every angle)."""
    r = np.asarray(r, dtype=np.float64)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def matrix_from_quaternion(q) -> np.ndarray:
    """w-first quaternion (normalised here) -> 3x3 rotation."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rigidity_problem(r: np.ndarray) -> str | None:
    """Why `r` is not a rotation matrix, or None if it is one (within RIGID_TOLERANCE)."""
    if r.shape != (3, 3) or not np.isfinite(r).all():
        return "not a finite 3x3 rotation"
    off = np.abs(r.T @ r - np.eye(3)).max()
    if off > RIGID_TOLERANCE:
        return f"rotation is not orthonormal (|R^T R - I| = {off:.3g})"
    if np.linalg.det(r) < 0:
        return "rotation is a reflection (det < 0)"
    return None


def orthonormalize(r: np.ndarray) -> np.ndarray:
    """The nearest rotation (SVD), so quaternions of slightly noisy matrices are exact."""
    u, _, vt = np.linalg.svd(r)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def mean_quaternion(q: np.ndarray) -> np.ndarray:
    """The chordal L2 mean of unit quaternions (Markley et al. 2007): the principal
    eigenvector of sum q q^T, which is indifferent to each quaternion's sign."""
    q = np.asarray(q, dtype=np.float64)
    _, vectors = np.linalg.eigh(q.T @ q)
    m = vectors[:, -1]
    return -m if m[0] < 0 else m
