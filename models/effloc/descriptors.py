"""Which of the network's own features makes the best scene index: the measurement
behind effloc.index's choice (models/RESULTS.md, "Which descriptor").

    python -m effloc.descriptors MODEL.onnx --format 7scenes --data DIR --ood OTHER_DIR

For each candidate (every backbone stage's feature map, average- and max-pooled; the
regressor's hidden layer; concatenations), built into a scene index of the training
split exactly as the export builds it: the out-of-scene AUROC of the nearest-frame
similarity (the test split against --ood's test split and against photos), retrieval
in that descriptor (median error of the nearest training frame's pose), and how much
of the gap to the oracle the agreement closes at p90 when half the frames are kept.
Prints a markdown table.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper

from .confidence import SceneIndex, auroc, gap_closed, gather
from .data.cache import ImageCache, PoseDataset
from .data.frame import DatasetError, positions, quaternions
from .data.layouts import FORMATS, read_dataset
from .data.targets import poses_from_output
from .runtime import OnnxModel, pose_errors
from .index import _stage_output
from .trust import photo_frames


def candidate_graph(path: Path, stages: int = 3) -> tuple[onnx.ModelProto, list[str]]:
    """The model with every candidate feature as an extra output; their names."""
    model = onnx.load(str(path))
    graph = model.graph
    names = []
    for stage in range(stages):
        if stage + 1 < stages:
            feature = _stage_output(graph, stage)
        else:  # the last stage feeds the pooling: the regressor's input before pooling
            feature = next(n.input[0] for n in graph.node if n.op_type == "GlobalAveragePool"
                           and n.name.startswith("/backbone/global_pool"))
        for op, pool in (("GlobalAveragePool", "avg"), ("GlobalMaxPool", "max")):
            name = f"stage{stage}_{pool}"
            graph.node.append(helper.make_node(op, [feature], [f"{name}_4d"]))
            graph.node.append(helper.make_node("Flatten", [f"{name}_4d"], [name]))
            graph.output.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, None))
            names.append(name)
    hidden = next(n.output[0] for n in graph.node if n.name == "/pose/Relu")
    graph.output.append(helper.make_tensor_value_info(hidden, TensorProto.FLOAT, None))
    return model, names + [hidden]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m effloc.descriptors", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", type=Path, help="an export of effloc.export (.onnx), with or without an index")
    parser.add_argument("--format", choices=sorted(FORMATS), required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--ood", required=True, help="another scene (its test split: out-of-scene frames)")
    parser.add_argument("--ood-format", choices=sorted(FORMATS), default="7scenes")
    args = parser.parse_args(argv)
    import onnxruntime as ort

    try:
        scene = read_dataset(args.format, args.data)
        other = read_dataset(args.ood_format, args.ood)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    base = OnnxModel(args.model)
    pre = base.preprocessing
    model, names = candidate_graph(args.model)
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])

    def run(frames, cache_dir):
        cache = ImageCache(frames, pre.resize, cache_dir, False)
        dataset = PoseDataset(cache, torch.zeros(len(frames), 6), crop=pre.crop, mean=pre.mean, std=pre.std)
        outs = {n: [] for n in ["pose", *names]}
        for x, _ in torch.utils.data.DataLoader(dataset, batch_size=32):
            for n, v in zip(outs, session.run(list(outs), {"image": x.numpy()})):
                outs[n].append(v)
        return {n: np.concatenate(v) for n, v in outs.items()}

    cache = Path(args.data) / ".effloc-cache"
    train, test = run(scene.train, cache), run(scene.test, cache)
    ood = run(other.test, Path(args.ood) / ".effloc-cache")
    photos = run(photo_frames(cache / "photos"), cache)
    pos, q = poses_from_output(torch.from_numpy(test["pose"]), base.stats)
    err_m, err_deg = pose_errors(pos, q, scene.test)
    label = {names[-1]: "regressor hidden layer (2048, ReLU)"}
    combos = [[n] for n in names] + [["stage1_avg", "stage2_avg"], ["stage0_avg", "stage1_avg", "stage2_avg"]]

    def unit(d, parts):
        return np.concatenate([d[p] / np.linalg.norm(d[p], axis=1, keepdims=True) for p in parts], axis=1)

    print("| descriptor | width | AUROC vs another room | AUROC vs photos | own retrieval median | "
          "gap closed at p90, position / rotation |")
    print("| --- | --- | --- | --- | --- | --- |")
    for parts in combos:
        index = SceneIndex.build(unit(train, parts), positions(scene.train), quaternions(scene.train),
                                 [f.name for f in scene.train])
        ev = gather(index, unit(test, parts), pos, q)
        sim = lambda d: index.nearest(unit(d, parts), 1)[1][:, 0]  # noqa: E731
        nn = ev.neighbours[:, 0]
        r_m, r_deg = pose_errors(index.positions[nn].astype(float), index.quaternions[nn].astype(float), scene.test)
        name = " + ".join(label.get(p, p.replace("_", ", ").replace("avg", "average-pooled")
                                    .replace("max", "max-pooled").replace("stage", "stage ")) for p in parts)
        print(f"| {name} | {index.dim} | {auroc(ev.similarity, sim(ood)):.3f} | {auroc(ev.similarity, sim(photos)):.3f} | "
              f"{np.median(r_m):.2f} m, {np.median(r_deg):.2f}° | {100 * gap_closed(err_m, -ev.agreement_m):.0f} % / "
              f"{100 * gap_closed(err_deg, -ev.agreement_deg):.0f} % |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
