"""Checkpoints and model runners: what evaluation, the scene index and export share.

A checkpoint of `effloc.train` (or a bare state_dict) is read once (`read_checkpoint`)
and loaded into its network (`load_checkpoint`); an ONNX export's metadata is read
without its weights (`read_metadata`). `load_model` gives either as one callable
(`CheckpointModel` on PyTorch, `OnnxModel` on ONNX Runtime, as the service runs it)
with the preprocessing and pose statistics it needs; `predict` runs a dataset through
it and `pose_errors` scores the poses against the frames' truth. This module imports
none of the commands (evaluate, export, index), so each of them can import it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch

from .confidence import SceneIndex
from .data.cache import PoseDataset
from .data.frame import Frame, positions, quaternions
from .data.targets import PoseStats
from .model import build_model, network_label
from .pose import rotation_error_deg

# The paper normalises inputs to [-1, 1].
PAPER_MEAN = [0.5, 0.5, 0.5]
PAPER_STD = [0.5, 0.5, 0.5]


def read_metadata(path: str | Path) -> dict[str, str]:
    """An ONNX file's metadata_props (the `effloc.*` keys among them), without its weights."""
    model = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in model.metadata_props}


@dataclass(frozen=True)
class Checkpoint:
    """A checkpoint read once: what effloc.train says about it (`info`: variant, img_size,
    resize, scene, pose_stats {mean, std}, epoch; empty for a bare state_dict) and the
    model's tensors (`state`)."""

    path: str
    info: dict
    state: dict


def read_checkpoint(path: str | Path) -> Checkpoint:
    """Accept effloc.train's checkpoints, a bare state_dict, or AtLoc-style
    {'model_state_dict': ...} / {'state_dict': ...}; one clear line for anything else."""
    path = str(path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise SystemExit(f"{path}: no such checkpoint") from None
    except Exception as e:  # pickle, zip and weights-only errors all mean: not a checkpoint we can read
        raise SystemExit(f"{path}: not a readable PyTorch checkpoint ({type(e).__name__}: {e})") from None
    info = dict(ckpt.get("effloc", {})) if isinstance(ckpt, dict) else {}
    state = ckpt
    for key in ("model_state_dict", "state_dict", "model"):
        if isinstance(ckpt, dict) and key in ckpt and isinstance(ckpt[key], dict):
            state = ckpt[key]
            break
    return Checkpoint(path, info, {k.removeprefix("module."): v for k, v in state.items()})


def checkpoint_info(path: str | Path) -> dict:
    """`read_checkpoint(path).info`."""
    return read_checkpoint(path).info


def load_checkpoint(model: torch.nn.Module, checkpoint: Checkpoint | str) -> None:
    """Puts the checkpoint's weights into `model` (a path is read first)."""
    if not isinstance(checkpoint, Checkpoint):
        checkpoint = read_checkpoint(checkpoint)
    path = checkpoint.path
    try:
        missing, unexpected = model.load_state_dict(checkpoint.state, strict=False)
    except RuntimeError as e:  # same names, other shapes: another variant's weights
        first = next((line.strip() for line in str(e).splitlines()[1:] if line.strip()), str(e))
        raise SystemExit(f"{path}: checkpoint does not match {network_label(model.variant)} '{model.variant}': {first}") from None
    if missing or unexpected:
        raise SystemExit(f"{path}: checkpoint does not match {network_label(model.variant)} '{model.variant}': "
                         f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
                         f"unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}")


@dataclass
class Preprocessing:
    resize: int
    crop: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]


class CheckpointModel:
    """A checkpoint of effloc.train (or a bare state_dict with --variant / --pose-stats)."""

    kind = "checkpoint"

    def __init__(self, path: Path, variant: str | None = None, pose_stats: str | None = None, device=None):
        checkpoint = read_checkpoint(path)
        info = checkpoint.info
        variant = variant or info.get("variant")
        if not variant:
            raise SystemExit(f"{path}: the checkpoint does not say its variant: pass --variant")
        img_size = int(info.get("img_size", 256))
        self.variant = variant
        self.model = build_model(variant, img_size=img_size)
        load_checkpoint(self.model, checkpoint)
        self.device = device or torch.device("cuda" if torch.cuda.is_available() else "cpu")
        self.model.to(self.device).eval()
        if pose_stats:
            self.stats = PoseStats.load(pose_stats)
        elif "pose_stats" in info:
            self.stats = PoseStats(np.array(info["pose_stats"]["mean"]), np.array(info["pose_stats"]["std"]))
        else:
            raise SystemExit(f"{path}: the checkpoint carries no pose statistics: pass --pose-stats")
        self.preprocessing = Preprocessing(int(info.get("resize", img_size)), img_size, tuple(PAPER_MEAN),
                                           tuple(PAPER_STD))
        self.description = f"{path.name} ({variant}, PyTorch on {self.device.type})"

    @torch.no_grad()
    def __call__(self, batch: torch.Tensor) -> np.ndarray:
        return self.model(batch.to(self.device)).float().cpu().numpy()


class OnnxModel:
    """An export of effloc.export, run by ONNX Runtime on the CPU (as the service)."""

    kind = "onnx"

    def __init__(self, path: Path):
        import onnxruntime as ort  # only where an export is run: it loads its own libraries

        meta = read_metadata(path)
        if "effloc.translation_mean" not in meta:
            raise SystemExit(f"{path}: not an EffLoc export (no effloc.* metadata)")
        self.meta = meta
        self.variant = meta.get("effloc.variant", "effloc")
        self.session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        outputs = [o.name for o in self.session.get_outputs()]
        # A scene index (effloc.index) and the descriptor output travel together.
        self.index = SceneIndex.from_metadata(meta) if "descriptor" in outputs else None
        self.stats = PoseStats(np.array(json.loads(meta["effloc.translation_mean"])),
                               np.array(json.loads(meta["effloc.translation_std"])))
        self.preprocessing = Preprocessing(int(meta["effloc.resize"]), int(meta["effloc.crop"]),
                                           tuple(json.loads(meta["effloc.mean"])),
                                           tuple(json.loads(meta["effloc.std"])))
        self.description = (f"{path.name} ({meta.get('effloc.variant')}, scene {meta.get('effloc.scene')}, "
                            f"ONNX Runtime {ort.__version__})")

    def __call__(self, batch: torch.Tensor) -> np.ndarray:
        return self.session.run(["pose"], {"image": batch.numpy()})[0]


def load_model(path: str | Path, variant: str | None = None, pose_stats: str | None = None):
    path = Path(path)
    if not path.is_file():
        raise SystemExit(f"{path}: no such model file")
    return OnnxModel(path) if path.suffix == ".onnx" else CheckpointModel(path, variant, pose_stats)


def predict(model, dataset: PoseDataset, batch_size: int = 32) -> np.ndarray:
    """Raw network outputs [N, 6] for a dataset, in order."""
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False)
    with torch.no_grad():
        return np.concatenate([model(x) for x, _ in loader]) if len(dataset) else np.zeros((0, 6), np.float32)


def pose_errors(pred_positions: np.ndarray, pred_quaternions: np.ndarray, frames: list[Frame]):
    """(position error m [N], rotation error deg [N])."""
    err_m = np.linalg.norm(pred_positions - positions(frames), axis=1)
    err_deg = rotation_error_deg(torch.from_numpy(np.asarray(pred_quaternions, np.float64)),
                                 torch.from_numpy(quaternions(frames))).numpy()
    return err_m, err_deg


def summarize(err_m: np.ndarray, err_deg: np.ndarray) -> dict[str, float]:
    return {"median_m": float(np.median(err_m)), "mean_m": float(np.mean(err_m)),
            "median_deg": float(np.median(err_deg)), "mean_deg": float(np.mean(err_deg)), "frames": int(len(err_m))}
