"""Pose conventions shared by training, evaluation and the export (AtLoc / MapNet).

Quaternions are w-first [w, x, y, z] and kept on the w >= 0 hemisphere. The network
regresses log q (3 numbers); qexp maps it back to a unit quaternion.
"""

from __future__ import annotations

import math

import torch


def hemisphere(q: torch.Tensor) -> torch.Tensor:
    """q and -q are one rotation: choose the representative with w >= 0."""
    sign = torch.where(q[..., :1] < 0, -1.0, 1.0).to(q.dtype)
    return q * sign


def qlog(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternion [..., 4] -> [..., 3]: acos(w) * v / |v|, zero where v = 0."""
    q = hemisphere(q / q.norm(dim=-1, keepdim=True))
    w, v = q[..., :1], q[..., 1:]
    vnorm = v.norm(dim=-1, keepdim=True)
    angle = torch.acos(w.clamp(-1.0, 1.0))
    safe = torch.where(vnorm > 0, vnorm, torch.ones_like(vnorm))
    return torch.where(vnorm > 0, angle * v / safe, torch.zeros_like(v))


def qexp(log_q: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> unit quaternion [..., 4] = [cos|l|, sinc(|l|/pi) * l] (numpy's sinc)."""
    n = log_q.norm(dim=-1, keepdim=True)
    # torch.sinc is the normalized sinc, like numpy's: sin(pi x) / (pi x).
    return hemisphere(torch.cat([torch.cos(n), torch.sinc(n / math.pi) * log_q], dim=-1))


def qmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of w-first quaternions [..., 4]: the rotation R(a) R(b)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], dim=-1)


def turned_to_look_through(log_q: torch.Tensor, x: float, y: float) -> torch.Tensor:
    """log q of a camera-to-world rotation, turned about the camera centre so that the
    optical axis goes through the normalised image point (x, y) = (du / f, dv / f) of the
    camera (x right, y down): a yaw of atan(x) about the camera's y axis, then a pitch of
    atan(y / sqrt(1 + x^2)) about the turned x axis (down is +y: looking down turns about -x)."""
    yaw, pitch = math.atan(x), math.atan(y / math.sqrt(1.0 + x * x))
    q_yaw = torch.tensor([math.cos(yaw / 2), 0.0, math.sin(yaw / 2), 0.0], dtype=log_q.dtype)
    q_pitch = torch.tensor([math.cos(pitch / 2), -math.sin(pitch / 2), 0.0, 0.0], dtype=log_q.dtype)
    return qlog(qmul(qexp(log_q), qmul(q_yaw, q_pitch)))


def rotation_error_deg(q_pred: torch.Tensor, q_true: torch.Tensor) -> torch.Tensor:
    """Angle between two orientations: 2 acos(|<q, q^>|) in degrees."""
    q_pred = q_pred / q_pred.norm(dim=-1, keepdim=True)
    q_true = q_true / q_true.norm(dim=-1, keepdim=True)
    d = (q_pred * q_true).sum(dim=-1).abs().clamp(0.0, 1.0)
    return torch.rad2deg(2 * torch.acos(d))


def translation_error_m(t_pred: torch.Tensor, t_true: torch.Tensor) -> torch.Tensor:
    return (t_pred - t_true).norm(dim=-1)


def normalize_translation(t: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Metres -> the network's target space, with the training set's per-axis stats."""
    return (t - mean) / std


def denormalize_translation(t_norm: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    return t_norm * std + mean


def decode_output(output: torch.Tensor, t_mean: torch.Tensor, t_std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Network output [N, 6] -> (position in metres [N, 3], unit quaternion [N, 4])."""
    return denormalize_translation(output[:, :3], t_mean, t_std), qexp(output[:, 3:])


def load_pose_stats(path: str) -> tuple[list[float], list[float]]:
    """AtLoc's pose_stats.txt: row 0 the per-axis mean, row 1 the std, in metres."""
    rows = [[float(x) for x in line.split()] for line in open(path) if line.strip()]
    if len(rows) != 2 or any(len(r) != 3 for r in rows):
        raise ValueError(f"{path}: expected 2 rows of 3 numbers (mean, std), got {rows}")
    if any(s <= 0 for s in rows[1]):
        raise ValueError(f"{path}: translation std must be positive, got {rows[1]}")
    return rows[0], rows[1]
