"""Evaluate a trained EffLoc, from a checkpoint or an exported ONNX file, as the paper's Table I.

    python -m effloc.evaluate MODEL --format 7scenes --data DIR [--out DIR] [--log train_log.csv]

MODEL is a checkpoint of `effloc.train` (its variant and pose statistics travel in
it) or an ONNX export (its preprocessing and statistics are in the metadata, and it
runs on ONNX Runtime, as the service does). Both are evaluated on the same centre
crops, which are bit-exact with what the service computes from the image files.

Writes to --out (default: beside MODEL, `eval-<split>/`):
  table.md          Table I: median and mean position (m) and rotation (deg) error per
                    test sequence and overall, beside two baselines on the same split:
                    the mean training pose, and nearest-neighbour image retrieval over
                    the training images (Sattler et al., CVPR 2019)
  results.json      the same numbers
  predictions.csv   one row per image: truth, prediction, raw network output, errors,
                    and the retrieved training image
  trajectory.png    Figure 3: top view, ground truth black, prediction red, start star,
                    a panel per test sequence; and trajectory-<sequence>.png, one each
  convergence.png   Figure 5, when a training log is given or lies beside MODEL
  paper_table.md    RobotCar named splits only: Table I with the paper's PoseNet+,
                    MapNet, AtLoc and EffLoc numbers beside ours (see effloc.paper)

An export with a scene index (`python -m effloc.index`, or export with --data) adds
retrieval in the network's own descriptor and the fused poses to Table I, the
confidence columns to predictions.csv, and (effloc.trust):
  confidence.md     out-of-scene AUROC of the score against --ood's frames and real
                    photos, in_scene rates, Spearman of score and error, the gap to the
                    oracle closed by keeping the most confident half, expected vs real error
  confidence.json   the same numbers and the sparsification curves
  sparsification.png  error of the most confident x % of frames against x, beside the oracle
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import trust
from .confidence import assess
from .data.cache import ImageCache, PoseDataset
from .data.frame import DatasetError, Frame, positions, quaternions
from .data.geometry import mean_quaternion
from .data.layouts import FORMATS, add_dataset_options, dataset_options, read_dataset
from .data.targets import poses_from_output, targets
from .index import run_descriptors
from .model import network_label
from .paper import comparison_markdown, our_rows
from .runtime import OnnxModel, load_model, pose_errors, predict, summarize

# Retrieval descriptor: a centre-crop thumbnail, normalised (zero mean, unit norm per
# image) and compared by correlation. No learned descriptor can be downloaded here;
# on a textured scene this is a strong baseline, on real scenes a weak one.
THUMBNAIL = 32


def frames_confidence(model: OnnxModel, frames: list[Frame], cache_dir: Path, progress: bool, batch_size: int = 32):
    """The poses and confidences the service would answer for these frames' images."""
    raw, desc = run_descriptors(model.session, frames, model.preprocessing, cache_dir, progress, batch_size)
    pos, q = poses_from_output(torch.from_numpy(raw), model.stats)
    return raw, desc, pos, q, assess(model.index, desc, pos, q)


def mean_pose_baseline(train: list[Frame], n: int) -> tuple[np.ndarray, np.ndarray]:
    """Every test frame answered with the mean training position and orientation."""
    return (np.repeat(positions(train).mean(axis=0)[None], n, axis=0),
            np.repeat(mean_quaternion(quaternions(train))[None], n, axis=0))


def thumbnails(cache: ImageCache, crop: int) -> np.ndarray:
    """[N, D] unit-norm, zero-mean descriptors of the centre crops."""
    block = crop // THUMBNAIL
    out = []
    for i in range(len(cache)):
        img = cache.centre_crop(i, crop)[:block * THUMBNAIL, :block * THUMBNAIL].astype(np.float32)
        small = img.reshape(THUMBNAIL, block, THUMBNAIL, block, 3).mean(axis=(1, 3)).ravel()
        small -= small.mean()
        out.append(small / max(np.linalg.norm(small), 1e-6))
    return np.stack(out)


def retrieval_baseline(train_cache: ImageCache, test_cache: ImageCache, crop: int):
    """Each test frame answered with the pose of its most similar training image:
    (positions, quaternions, index of the retrieved training frame)."""
    similarity = thumbnails(test_cache, crop) @ thumbnails(train_cache, crop).T
    nearest = similarity.argmax(axis=1)
    train = train_cache.frames
    return positions(train)[nearest], quaternions(train)[nearest], nearest


METHODS = (("mean_pose", "Mean training pose"), ("retrieval", "NN retrieval"), ("effloc", "EffLoc"))
# With a scene index: retrieval in the network's own descriptor, and fused poses.
INDEX_METHODS = (("own_retrieval", "NN retrieval, own descriptor"),
                 ("fused_rotation", "EffLoc position + NN rotation"),
                 ("fused_blend", "Midpoint position + NN rotation"))


def _cell(s: dict, which: str) -> str:
    return f"{s[which + '_m']:.2f} m, {s[which + '_deg']:.2f}°"


def fused_poses(pred_pos, pred_q, index, neighbours):
    """Combinations of the regressed pose and its nearest training frame's pose:
    {method: (positions, quaternions)}."""
    nn_pos = index.positions[neighbours[:, 0]].astype(np.float64)
    nn_q = index.quaternions[neighbours[:, 0]].astype(np.float64)
    return {"own_retrieval": (nn_pos, nn_q), "fused_rotation": (pred_pos, nn_q),
            "fused_blend": ((pred_pos + nn_pos) / 2, nn_q)}


def table_markdown(results: dict) -> str:
    """Table I's layout: a row per test sequence, then the average of the sequences'
    numbers (the paper's 'Average') and the numbers over all frames."""
    network = results.get("network", "EffLoc")
    methods = [(k, network if k == "effloc" else label.replace("EffLoc", network))
               for k, label in METHODS + INDEX_METHODS if k in results["overall"]]
    header = "| Sequence | " + " | ".join(f"{label} median | {label} mean" for _, label in methods) + " |"
    lines = [header, "|" + " --- |" * (1 + 2 * len(methods))]
    labels = results.get("labels", {})
    named = [(f"{labels[s]} ({s})" if s in labels else s, r) for s, r in results["per_sequence"].items()]
    rows = named + [("Average", results["average"]),
                                                    (f"All {results['frames']} frames", results["overall"])]
    for name, r in rows:
        cells = [f"{_cell(r[key], 'median')} | {_cell(r[key], 'mean')}" for key, _ in methods]
        bold = "**" if name.startswith("All") else ""
        lines.append(f"| {bold}{name}{bold} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


@dataclass
class SplitPredictions:
    """What a model and the two baselines said of a split's frames."""
    raw: np.ndarray  # [N, 6], the network's output
    position: np.ndarray  # [N, 3]
    quaternion: np.ndarray  # [N, 4]
    confidence: object | None  # confidence.assess's, with a scene index
    nearest: np.ndarray  # the retrieval baseline's training frame of each
    errors: dict  # key -> (metres [N], degrees [N]): effloc, mean_pose, retrieval (and the fused poses)


def predict_split(model, scene, frames: list[Frame], cache_dir: Path, progress: bool,
                  batch_size: int) -> SplitPredictions:
    """The model's poses (and confidence, with a scene index) for `frames`, the baselines'
    poses, and every pose's errors."""
    pre = model.preprocessing
    test_cache = ImageCache(frames, pre.resize, cache_dir, progress)
    train_cache = ImageCache(scene.train, pre.resize, cache_dir, progress)
    dataset = PoseDataset(test_cache, targets(frames, model.stats), crop=pre.crop, mean=pre.mean, std=pre.std)
    conf = None
    if getattr(model, "index", None) is not None:
        raw, _, pred_pos, pred_q, conf = frames_confidence(model, frames, cache_dir, progress, batch_size)
    else:
        raw = predict(model, dataset, batch_size)
        pred_pos, pred_q = poses_from_output(torch.from_numpy(raw), model.stats)
    mp_pos, mp_q = mean_pose_baseline(scene.train, len(frames))
    nn_pos, nn_q, nearest = retrieval_baseline(train_cache, test_cache, pre.crop)
    errors = {"effloc": pose_errors(pred_pos, pred_q, frames), "mean_pose": pose_errors(mp_pos, mp_q, frames),
              "retrieval": pose_errors(nn_pos, nn_q, frames)}
    if conf is not None:
        for key, (p, q) in fused_poses(pred_pos, pred_q, model.index, conf.evidence.neighbours).items():
            errors[key] = pose_errors(p, q, frames)
    return SplitPredictions(raw, pred_pos, pred_q, conf, nearest, errors)


def summarize_split(model, model_path: Path, scene, fmt: str, data, split: str, frames: list[Frame],
                    errors: dict) -> dict:
    """Table I's numbers: per sequence, their average, and over all frames."""
    sequences = np.array([f.sequence for f in frames])
    per_sequence = {}
    for name in scene.sequences(split):
        rows = sequences == name
        per_sequence[name] = {key: summarize(e_m[rows], e_deg[rows]) for key, (e_m, e_deg) in errors.items()}
    average = {key: {k: float(np.mean([per_sequence[s][key][k] for s in per_sequence]))
                     for k in ("median_m", "mean_m", "median_deg", "mean_deg")} for key in errors}
    return {"model": str(model_path), "model_kind": model.kind, "description": model.description,
            "variant": model.variant, "network": network_label(model.variant),
            "dataset": str(data), "format": fmt, "split": split, "frames": len(frames),
            "labels": {s: scene.label(s) for s in scene.sequences(split) if scene.label(s) != s},
            "benchmark": scene.benchmark,
            "per_sequence": per_sequence, "average": average,
            "overall": {key: summarize(*e) for key, e in errors.items()}}


def write_tables(out: Path, model, results: dict, data, split: str) -> None:
    """results.json, table.md, and for RobotCar's named splits paper_table.md."""
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "table.md").write_text(f"{model.description}, {split} split of {data} ({results['frames']} frames)\n\n"
                                  + table_markdown(results))
    if results["benchmark"] and split == "test":
        (out / "paper_table.md").write_text(f"Table I, RobotCar {results['benchmark'].upper()}: the paper's numbers "
                                            f"beside {model.description}\n\n" + comparison_markdown(our_rows(results)))


def write_predictions(path: Path, model, scene, frames: list[Frame], pred: SplitPredictions) -> None:
    """predictions.csv: one row per frame (truth, prediction, raw output, errors, the
    retrieved training frame, and the confidence's columns with a scene index)."""
    conf, errors, indexed = pred.confidence, pred.errors, pred.confidence is not None
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["sequence", "image", "x", "y", "z", "qw", "qx", "qy", "qz",
                    "pred_x", "pred_y", "pred_z", "pred_qw", "pred_qx", "pred_qy", "pred_qz",
                    *(f"output_{i}" for i in range(6)), "error_m", "error_deg",
                    "retrieved_image", "retrieval_error_m", "retrieval_error_deg",
                    *(["score", "in_scene", "expected_error_m", "expected_error_deg", "nearest_image",
                       "similarity", "agreement_m", "agreement_deg"] if indexed else [])])
        for i, fr in enumerate(frames):
            extra = [f"{conf.score[i]:.6f}", str(bool(conf.in_scene[i])).lower(), f"{conf.expected_m[i]:.6f}",
                     f"{conf.expected_deg[i]:.6f}", model.index.names[conf.evidence.neighbours[i, 0]],
                     f"{conf.evidence.similarity[i]:.6f}", f"{conf.evidence.agreement_m[i]:.6f}",
                     f"{conf.evidence.agreement_deg[i]:.6f}"] if indexed else []
            w.writerow([fr.sequence, fr.name, *(f"{v:.6f}" for v in fr.position), *(f"{v:.8f}" for v in fr.quaternion),
                        *(f"{v:.6f}" for v in pred.position[i]), *(f"{v:.8f}" for v in pred.quaternion[i]),
                        *(f"{v:.8f}" for v in pred.raw[i]), f"{errors['effloc'][0][i]:.6f}",
                        f"{errors['effloc'][1][i]:.6f}", scene.train[pred.nearest[i]].name,
                        f"{errors['retrieval'][0][i]:.6f}", f"{errors['retrieval'][1][i]:.6f}", *extra])


def write_figures(out: Path, model, model_path: Path, scene, split: str, frames: list[Frame],
                  position: np.ndarray, results: dict, log: Path) -> None:
    """Figure 3 (trajectory.png, and one per sequence) and, given a training log,
    Figure 5 (convergence.png)."""
    # matplotlib only where figures are drawn.
    from .plots import convergence_figure, trajectory_figure

    sequences = np.array([f.sequence for f in frames])
    truth = positions(frames)
    trajectory_figure(truth, position, [scene.label(s) for s in sequences], out / "trajectory.png",
                      title=f"{model.description}: {split} split")
    for name in scene.sequences(split):
        rows = sequences == name
        trajectory_figure(truth[rows], position[rows], [scene.label(name)] * int(rows.sum()),
                          out / f"trajectory-{scene.label(name)}.png", title=model.description)
    if log.is_file():
        overall = results["overall"]
        convergence_figure(log, out / "convergence.png",
                           {"mean pose": (overall["mean_pose"]["median_m"], overall["mean_pose"]["median_deg"]),
                            "retrieval": (overall["retrieval"]["median_m"], overall["retrieval"]["median_deg"])},
                           # The curve is what training validated on (its log), the baselines
                           # this evaluation's split: the title says both.
                           title=f"Convergence: {model_path.parent.name} (curve: training's validation; "
                                 f"baselines: the {split} split)")


def confidence_report(model, out: Path, pred: SplitPredictions, split: str, cache_dir: Path,
                      ood: tuple[str, str] | None, ood_photos, photos: bool, progress: bool,
                      batch_size: int) -> dict:
    """The confidence against the frames' errors and against images of elsewhere (--ood's
    scene, real photos): confidence.md, confidence.json, sparsification.png."""
    negatives = {}
    if ood:
        ood_data, ood_format = ood
        other = read_dataset(ood_format, ood_data).test
        negatives[f"other scene ({Path(ood_data).name})"] = frames_confidence(
            model, other, Path(ood_data) / ".effloc-cache", progress, batch_size)[4]
    if photos:
        shots = trust.photo_frames(cache_dir / "photos", ood_photos)
        if shots:
            negatives["photos"] = frames_confidence(model, shots, cache_dir, progress, batch_size)[4]
    confidence = trust.evaluate_confidence(pred.confidence, *pred.errors["effloc"], negatives,
                                           model.index.calibration.source, split)
    trust.write(confidence, out, model.description)
    return confidence


def evaluate(model_path: str | Path, fmt: str, data: str | Path, *, out: str | Path | None = None,
             split: str = "test", log: str | Path | None = None, cache_dir: str | Path | None = None,
             variant: str | None = None, pose_stats: str | None = None, batch_size: int = 32,
             progress: bool = True, options: dict | None = None, ood: tuple[str, str] | None = None,
             ood_photos: str | Path | None = None, photos: bool = True) -> dict:
    """Table I of `model_path` on `data`'s `split`, with every output the module's
    docstring lists, written to `out`; returns the results."""
    model_path = Path(model_path)
    model = load_model(model_path, variant, pose_stats)
    scene = read_dataset(fmt, data, **(options or {}))
    for note in scene.notes:
        print(f"note: {note}", file=sys.stderr)
    frames = scene.split(split)
    cache_dir = Path(cache_dir) if cache_dir else Path(data) / ".effloc-cache"
    pred = predict_split(model, scene, frames, cache_dir, progress, batch_size)
    results = summarize_split(model, model_path, scene, fmt, data, split, frames, pred.errors)
    out = Path(out) if out else model_path.parent / f"eval-{split}"
    out.mkdir(parents=True, exist_ok=True)
    write_tables(out, model, results, data, split)
    write_predictions(out / "predictions.csv", model, scene, frames, pred)
    log = Path(log) if log else model_path.parent / "train_log.csv"
    write_figures(out, model, model_path, scene, split, frames, pred.position, results, log)
    if pred.confidence is not None:
        results["confidence"] = confidence_report(model, out, pred, split, cache_dir, ood, ood_photos, photos,
                                                  progress, batch_size)
    results["out"] = str(out)
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m effloc.evaluate", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="checkpoint (.pth) of effloc.train or exported .onnx")
    parser.add_argument("--format", choices=sorted(FORMATS), required=True, help="dataset layout")
    parser.add_argument("--data", required=True, help="dataset folder")
    parser.add_argument("--split", choices=["train", "test", "val"], default="test")
    parser.add_argument("--out", help="output folder (default: beside MODEL, eval-SPLIT/)")
    parser.add_argument("--log", help="training log CSV for the convergence figure (default: beside MODEL)")
    parser.add_argument("--cache", help="image cache folder (default: DATA/.effloc-cache)")
    parser.add_argument("--variant", help="for a bare state_dict: its variant")
    parser.add_argument("--pose-stats", help="for a bare state_dict: AtLoc's pose_stats.txt")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--no-progress", action="store_true")
    trust = parser.add_argument_group("confidence (an export with a scene index)")
    trust.add_argument("--ood", metavar="DIR", help="another scene's dataset: its test frames are out-of-scene "
                       "negatives (e.g. python -m effloc.synth --seed 7 --out DIR)")
    trust.add_argument("--ood-format", choices=sorted(FORMATS), default="7scenes", help="--ood's layout")
    trust.add_argument("--ood-photos", metavar="DIR", help="photos not of the scene (JPEG/PNG; default: those that "
                       "installed packages ship)")
    trust.add_argument("--no-photos", action="store_true", help="no photos among the negatives")
    add_dataset_options(parser)
    args = parser.parse_args(argv)
    try:
        results = evaluate(args.model, args.format, args.data, out=args.out, split=args.split, log=args.log,
                           cache_dir=args.cache, variant=args.variant, pose_stats=args.pose_stats,
                           batch_size=args.batch_size, progress=not args.no_progress,
                           options=dataset_options(args), ood=(args.ood, args.ood_format) if args.ood else None,
                           ood_photos=args.ood_photos, photos=not args.no_photos)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print((Path(results["out"]) / "table.md").read_text())
    if "confidence" in results:
        print((Path(results["out"]) / "confidence.md").read_text())
    paper = Path(results["out"]) / "paper_table.md"
    if paper.is_file():
        print(paper.read_text())
    print(f"wrote table.md, results.json, predictions.csv and figures to {results['out']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
