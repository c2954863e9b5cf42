"""Give an EffLoc export its scene index, so the service answers a confidence with every pose.

    python -m effloc.index MODEL.onnx --format 7scenes --data DIR [--calibrate-on val] [--out OUT.onnx]

Works on any export, new or old, fp32 or int8, without its checkpoint:
1. the graph gains a second output, `descriptor` [N, C]: the second backbone stage's
   feature map, average-pooled (chosen by measurement, RESULTS.md), so one pass gives both;
2. every training frame's descriptor (centre crop, the service's preprocessing) is
   stored L2-normalised as int8, with the frame's pose and name (effloc.index.*);
3. the confidence is calibrated on held-out frames with ground truth (`--calibrate-on`:
   the dataset's validation split by default, never the frames Table I reports on
   unless you say `test`, and then evaluation says so beside its table).

`python -m effloc.export ... --data DIR --format F` does the same at export time.
What the score is: effloc/confidence.py. Without an index a model still serves, with
no `confidence` in its answers.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper

from .confidence import INDEX_KEYS, SceneIndex, assess, calibrate, gather
from .data.cache import ImageCache, PoseDataset
from .data.frame import DatasetError, Frame, positions, quaternions
from .data.layouts import FORMATS, add_dataset_options, dataset_options, read_dataset
from .data.targets import poses_from_output
from .runtime import OnnxModel, pose_errors

DESCRIPTOR_OUTPUT = "descriptor"
# Measured on the shipped room against the alternatives (models/RESULTS.md, "Which
# descriptor"): the second stage's pooled feature tells the room from another room
# and from photos far better than the last stage's (which the regressor reads) and
# retrieves better poses.
DESCRIPTOR_STAGE = 1
DESCRIPTOR = f"stage-{DESCRIPTOR_STAGE} feature map, global average pooled, L2-normalised"


def _next_stage_prefixes(stage: int) -> tuple[str, ...]:
    """Where the stage after `stage` begins, by the legacy exporter's node names: EffLoc's
    /backbone/stages/stages.N/; the ResNet-34 of the baselines (effloc/baselines.py),
    whose four layers stand to EffLoc's three stages as layer3 to stage 1 (the last but
    one, at 1/16 of the input), /backbone/layerN/."""
    return f"/backbone/stages/stages.{stage + 1}/", f"/backbone/layer{stage + 3}/"


def _stage_output(graph: onnx.GraphProto, stage: int) -> str:
    """The tensor a backbone stage hands to the next: the first input of the next
    stage's first node."""
    produced = {o for node in graph.node for o in node.output}
    prefixes = _next_stage_prefixes(stage)
    for prefix in prefixes:
        for node in graph.node:
            if node.name.startswith(prefix):
                for name in node.input:
                    if name in produced and not name.startswith(prefix):
                        return name
    raise ValueError(f"cannot find the output of backbone stage {stage} (no node named {' or '.join(prefixes)}...): "
                     f"export with `python -m effloc.export` (the legacy exporter names the nodes)")


def with_descriptor_output(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    """The model with output `descriptor` [N, C] (if not yet): stage DESCRIPTOR_STAGE's
    feature map [N, C, H, W] average-pooled; returns the model and C."""
    graph = model.graph
    existing = [o for o in graph.output if o.name == DESCRIPTOR_OUTPUT]
    if existing:
        return model, existing[0].type.tensor_type.shape.dim[1].dim_value
    feature = _stage_output(graph, DESCRIPTOR_STAGE)
    inferred = onnx.shape_inference.infer_shapes(model)
    width = None
    for info in inferred.graph.value_info:
        if info.name == feature:
            dims = info.type.tensor_type.shape.dim
            width = dims[1].dim_value if len(dims) == 4 else None
    if not width:
        raise ValueError(f"cannot infer the channels of {feature!r} (expected [N, C, H, W])")
    pooled = "/effloc/descriptor/GlobalAveragePool_output_0"
    graph.node.append(helper.make_node("GlobalAveragePool", [feature], [pooled], name="/effloc/descriptor/pool"))
    graph.node.append(helper.make_node("Flatten", [pooled], [DESCRIPTOR_OUTPUT], name="/effloc/descriptor/flatten"))
    graph.output.append(helper.make_tensor_value_info(DESCRIPTOR_OUTPUT, TensorProto.FLOAT, ["batch", width]))
    return model, width


def run_descriptors(session, frames: list[Frame], preprocessing, cache_dir: Path, progress: bool,
                    batch_size: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """(raw pose outputs [N, 6], descriptors [N, D]) of frames' centre crops."""
    cache = ImageCache(frames, preprocessing.resize, cache_dir, progress)
    dataset = PoseDataset(cache, torch.zeros(len(frames), 6), crop=preprocessing.crop, mean=preprocessing.mean,
                          std=preprocessing.std)
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False)
    poses, descriptors = [], []
    for x, _ in loader:
        pose, descriptor = session.run(["pose", DESCRIPTOR_OUTPUT], {"image": x.numpy()})
        poses.append(pose)
        descriptors.append(descriptor)
    return np.concatenate(poses), np.concatenate(descriptors)


def build_index(model_path: str | Path, fmt: str, data: str | Path, *, out: str | Path | None = None,
                calibrate_on: str = "val", cache_dir: str | Path | None = None, progress: bool = True,
                options: dict | None = None) -> dict:
    """Write `out` (default: in place) with the descriptor output and the scene index;
    return a report: frames, dimensions, bytes, seconds, calibration."""
    import onnxruntime as ort  # as in runtime.OnnxModel: only where an export is run

    started = time.perf_counter()
    model_path = Path(model_path)
    out = Path(out) if out else model_path
    scene = read_dataset(fmt, data, **(options or {}))
    if not scene.train:
        raise DatasetError(f"{data}: the training split is empty: nothing to index")
    held_out = scene.split(calibrate_on)
    if not held_out:
        raise DatasetError(f"{data}: the {calibrate_on} split is empty: nothing to calibrate the confidence on "
                           f"(hold out sequences with --val-sequences, or pass --calibrate-on test and "
                           f"report Table I on other frames)")
    model = onnx.load(str(model_path))
    model, width = with_descriptor_output(model)
    meta = {p.key: p.value for p in model.metadata_props if p.key not in INDEX_KEYS}
    base = OnnxModel(model_path)  # the export's own preprocessing and statistics
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    cache_dir = Path(cache_dir) if cache_dir else Path(data) / ".effloc-cache"
    _, train_desc = run_descriptors(session, scene.train, base.preprocessing, cache_dir, progress)
    index = SceneIndex.build(train_desc, positions(scene.train), quaternions(scene.train),
                             [f.name for f in scene.train], DESCRIPTOR)
    raw, held_desc = run_descriptors(session, held_out, base.preprocessing, cache_dir, progress)
    pred_pos, pred_q = poses_from_output(torch.from_numpy(raw), base.stats)
    err_m, err_deg = pose_errors(pred_pos, pred_q, held_out)
    sequences = ", ".join(dict.fromkeys(f.sequence for f in held_out))
    optimistic = calibration_is_optimistic(scene.train, held_out)
    source = f"{calibrate_on} split ({sequences}), {len(held_out)} frames"
    if optimistic:
        source += " (optimistic: from walks the network trained on)"
    index.calibration = calibrate(gather(index, held_desc, pred_pos, pred_q), err_m, err_deg, source=source)
    check = assess(index, held_desc, pred_pos, pred_q)

    del model.metadata_props[:]
    for key, value in {**meta, **index.to_metadata()}.items():
        model.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(model)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=out.parent, suffix=".onnx.partial", delete=False) as tmp:
        tmp.write(model.SerializeToString())
    Path(tmp.name).replace(out)  # never a half-written model where the service looks
    c = index.calibration
    return {"out": str(out), "frames": len(index), "dim": width, "index_bytes": int(index.codes.nbytes + 28 * len(index)),
            "seconds": round(time.perf_counter() - started, 2), "calibration": c.source,
            "threshold": c.threshold, "in_scene_kept": float(check.in_scene.mean()),
            "typical_error": (c.typical_error_m, c.typical_error_deg), "optimistic": optimistic}


def calibration_is_optimistic(train: list, held_out: list) -> bool:
    """Whether the calibration frames come from walks the network trained on (tails of
    training walks): their errors are smaller than a new walk's, so the confidence's
    typical error and in-scene threshold come out optimistic."""
    return bool({f.sequence for f in train} & {f.sequence for f in held_out})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m effloc.index", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="an export of effloc.export (.onnx)")
    parser.add_argument("--format", choices=sorted(FORMATS), required=True, help="dataset layout")
    parser.add_argument("--data", required=True, help="the dataset the model was trained on")
    parser.add_argument("--calibrate-on", choices=["val", "test"], default="val",
                        help="held-out frames with ground truth the confidence is calibrated on (default: val)")
    parser.add_argument("--out", help="write here instead of replacing MODEL")
    parser.add_argument("--cache", help="image cache folder (default: DATA/.effloc-cache)")
    parser.add_argument("--no-progress", action="store_true")
    add_dataset_options(parser)
    args = parser.parse_args(argv)
    try:
        report = build_index(args.model, args.format, args.data, out=args.out, calibrate_on=args.calibrate_on,
                             cache_dir=args.cache, progress=not args.no_progress, options=dataset_options(args))
    except (DatasetError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print_report(report)
    return 0


def print_report(report: dict) -> None:
    m, deg = report["typical_error"]
    print(f"wrote {report['out']}: scene index of {report['frames']} training frames x {report['dim']} (int8, "
          f"{report['index_bytes'] / 1024:.0f} KiB with poses) in {report['seconds']} s; calibrated on the "
          f"{report['calibration']}: in_scene threshold {report['threshold']:.4f} keeps "
          f"{100 * report['in_scene_kept']:.0f} %, typical error {m:.2f} m / {deg:.1f} deg", file=sys.stderr)
    if report.get("optimistic"):
        print("warning: the calibration frames are tails of walks the network trained on: on a new walk expect "
              "larger errors than the typical error above and fewer frames in scene than the threshold keeps; "
              "hold out a whole walk (--val-sequences) to calibrate on frames like the service's", file=sys.stderr)


if __name__ == "__main__":
    raise SystemExit(main())
