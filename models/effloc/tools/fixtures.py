"""Regenerate the Rust tests' fixtures: tiny model, JPEG/PNG frames and golden poses.

    python -m effloc.tools.fixtures --out tests/fixtures

Golden outputs come from PyTorch through the reference preprocessing (Pillow decode,
torchvision Resize(shorter side), CenterCrop, ToTensor, Normalize with the file's
mean/std), so the Rust side tests against PyTorch without PyTorch installed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFilter
from torchvision import transforms

from ..export import export
from ..runtime import read_metadata
from ..model import random_model
from ..pose import decode_output

# name, size (w, h), format, JPEG quality, scene seed
FRAMES = [
    ("street_640x480_q90.jpg", (640, 480), "JPEG", 90, 1),
    ("street_640x480_q75.jpg", (640, 480), "JPEG", 75, 2),
    ("plaza_1280x960_q90.jpg", (1280, 960), "JPEG", 90, 3),
    ("plaza_1280x960_q75.jpg", (1280, 960), "JPEG", 75, 4),
    ("portrait_480x640_q90.jpg", (480, 640), "JPEG", 90, 5),
    ("corridor_800x600.png", (800, 600), "PNG", None, 6),
]


def synthetic_scene(size: tuple[int, int], seed: int) -> Image.Image:
    """A camera-frame-like picture: sky gradient, textured ground, buildings with
    windows, a little blur and sensor noise, so JPEG coding and decoding see
    photographic statistics (edges, smooth areas, noise) rather than flat colour."""
    w, h = size
    rng = np.random.default_rng(seed)
    horizon = int(h * rng.uniform(0.35, 0.6))
    img = np.zeros((h, w, 3), np.float32)
    top, bottom = rng.uniform(90, 200, 3), rng.uniform(150, 250, 3)
    t = np.linspace(0, 1, horizon)[:, None, None]
    img[:horizon] = top * (1 - t) + bottom * t
    ground = rng.uniform(60, 140, 3)
    rows = np.arange(h - horizon)[:, None, None] / max(1, h - horizon)
    img[horizon:] = ground * (0.7 + 0.5 * rows)
    pil = Image.fromarray(img.clip(0, 255).astype(np.uint8))
    draw = ImageDraw.Draw(pil)
    for _ in range(rng.integers(5, 10)):
        bw, bh = int(w * rng.uniform(0.08, 0.25)), int(h * rng.uniform(0.15, 0.5))
        x0 = int(rng.uniform(-0.05, 0.95) * w)
        y1 = horizon + int(rng.uniform(0, 0.1) * h)
        colour = tuple(int(c) for c in rng.uniform(40, 220, 3))
        draw.rectangle([x0, y1 - bh, x0 + bw, y1], fill=colour, outline=(20, 20, 20))
        win = max(4, bw // 8)
        for wy in range(y1 - bh + win, y1 - win, 2 * win):
            for wx in range(x0 + win // 2, x0 + bw - win, 2 * win):
                lit = rng.uniform() < 0.4
                draw.rectangle([wx, wy, wx + win, wy + win], fill=(250, 230, 150) if lit else (30, 40, 60))
    for _ in range(40):  # paving lines in perspective
        x = rng.uniform(0, w)
        draw.line([(w / 2, horizon), (x, h)], fill=tuple(int(c) for c in ground * 0.6), width=2)
    pil = pil.filter(ImageFilter.GaussianBlur(0.8))
    arr = np.asarray(pil).astype(np.float32) + rng.normal(0, 4.0, (h, w, 3))
    return Image.fromarray(arr.clip(0, 255).astype(np.uint8))


def write_golden(path: Path, model: str, command: str, frames: list[dict]) -> None:
    """The golden outputs the Rust tests read, saying what made them."""
    doc = {
        "model": model,
        "produced_by": f"{command} (PyTorch, Pillow, torchvision reference preprocessing)",
        "frames": frames,
    }
    path.write_text(json.dumps(doc, indent=2) + "\n")


def reference_transform(meta: dict[str, str]) -> transforms.Compose:
    """The preprocessing a PyTorch user would write, driven by the file's metadata."""
    return transforms.Compose([
        transforms.Resize(int(meta["effloc.resize"]), interpolation=transforms.InterpolationMode.BILINEAR),
        transforms.CenterCrop(int(meta["effloc.crop"])),
        transforms.ToTensor(),
        transforms.Normalize(json.loads(meta["effloc.mean"]), json.loads(meta["effloc.std"])),
    ])


def reference_tensor(path: Path, meta: dict[str, str]) -> torch.Tensor:
    with Image.open(path) as img:
        return reference_transform(meta)(img.convert("RGB"))


def write_broken_models(out: Path, meta: dict[str, str]) -> None:
    """Two ONNX files the server must handle: one that is not EffLoc (a 1x1 identity
    without metadata: start-up must refuse it), and one with EffLoc's signature and
    metadata whose graph fails inside ONNX Runtime on bright images (a Gather whose
    index grows with the brightest pixel runs out of bounds when any pixel is above
    ~190): the server must answer those with 500, serve dark images, and survive."""
    import onnx
    from onnx import TensorProto, helper

    opset = [helper.make_opsetid("", 17)]
    identity = helper.make_graph(
        [helper.make_node("Identity", ["x"], ["y"])], "not_effloc",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1])])
    onnx.save(helper.make_model(identity, opset_imports=opset, ir_version=8), str(out / "not_effloc.onnx"))

    size = int(meta["effloc.input_size"])
    nodes = [
        helper.make_node("ReduceMean", ["image"], ["mean"], axes=[2, 3], keepdims=0),
        helper.make_node("Concat", ["mean", "mean"], ["pose6"], axis=1),
        # index = int(10 * max + 10): 0..20 over the normalised range [-1, 1]
        helper.make_node("ReduceMax", ["image"], ["peak"], keepdims=0),
        helper.make_node("Mul", ["peak", "ten"], ["scaled"]),
        helper.make_node("Add", ["scaled", "ten"], ["shifted"]),
        helper.make_node("Cast", ["shifted"], ["index"], to=TensorProto.INT64),
        helper.make_node("Gather", ["table", "index"], ["offset"]),
        helper.make_node("Add", ["pose6", "offset"], ["pose"]),
    ]
    graph = helper.make_graph(
        nodes, "fails_on_bright",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["batch", 3, size, size])],
        [helper.make_tensor_value_info("pose", TensorProto.FLOAT, ["batch", 6])],
        initializer=[
            helper.make_tensor("ten", TensorProto.FLOAT, [], [10.0]),
            helper.make_tensor("table", TensorProto.FLOAT, [15], [0.0] * 15),
        ])
    model = helper.make_model(graph, opset_imports=opset, ir_version=8)
    for key, value in (meta | {"effloc.name": "effloc-fails-on-bright", "effloc.scene": "broken"}).items():
        model.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(model)
    onnx.save(model, str(out / "fails_on_bright.onnx"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m effloc.tools.fixtures", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("tests/fixtures"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)

    model_path = out / "tiny.onnx"
    # Non-trivial translation statistics, so that the Rust side's de-normalization is
    # tested too (with 0 / 1 a missing or swapped step would go unnoticed).
    export(variant="tiny", out=model_path, seed=args.seed, scene="fixture", name="effloc-tiny-fixture",
           translation_stats=([12.5, -3.25, 1.5], [8.0, 4.0, 0.5]))
    meta = read_metadata(model_path)
    model = random_model("tiny", args.seed)
    t_mean = torch.tensor(json.loads(meta["effloc.translation_mean"]))
    t_std = torch.tensor(json.loads(meta["effloc.translation_std"]))

    write_broken_models(out, meta)

    golden = []
    for name, size, fmt, quality, seed in FRAMES:
        path = out / name
        scene = synthetic_scene(size, seed)
        scene.save(path, fmt, **({"quality": quality} if quality else {}))
        x = reference_tensor(path, meta).unsqueeze(0)
        with torch.no_grad():
            raw = model(x)
        position, orientation = decode_output(raw, t_mean, t_std)
        golden.append({
            "file": name,
            "width": size[0],
            "height": size[1],
            "output": [float(v) for v in raw[0]],
            "position": [float(v) for v in position[0]],
            "orientation": dict(zip("wxyz", (float(v) for v in orientation[0]))),
        })
    write_golden(out / "golden.json", model_path.name, "python -m effloc.tools.fixtures", golden)
    write_indexed_model(out)
    print(f"wrote {len(golden)} frames, {model_path}, golden.json and the indexed model to {out}")
    return 0


INDEXED = "tiny-indexed.onnx"
ELSEWHERE = ("elsewhere_640x480.png", (640, 480), 99)


def write_indexed_model(out: Path) -> None:
    """tiny.onnx with a scene index whose training frames are the fixture frames (at
    made-up poses), and `confidence-golden.json`: the confidence evaluation computes
    for each frame and for a picture of somewhere else. The in_scene threshold sits
    between the two, so the service's out-of-scene refusal can be tested too. A
    fixture, not a measurement: the calibration is set by hand."""
    import onnx
    import onnxruntime as ort

    from ..confidence import Calibration, SceneIndex, assess
    from ..index import DESCRIPTOR, DESCRIPTOR_OUTPUT, with_descriptor_output

    model, _ = with_descriptor_output(onnx.load(str(out / "tiny.onnx")))
    meta = {p.key: p.value for p in model.metadata_props}
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    name, size, seed = ELSEWHERE
    synthetic_scene(size, seed).save(out / name, "PNG")
    files = [f for f, *_ in FRAMES] + [name]
    batch = torch.stack([reference_tensor(out / f, meta) for f in files]).numpy()
    raw, descriptors = session.run(["pose", DESCRIPTOR_OUTPUT], {"image": batch})
    t_mean = torch.tensor(json.loads(meta["effloc.translation_mean"]), dtype=torch.float64)
    t_std = torch.tensor(json.loads(meta["effloc.translation_std"]), dtype=torch.float64)
    position, orientation = (v.numpy() for v in decode_output(torch.from_numpy(raw).double(), t_mean, t_std))
    n = len(FRAMES)
    # Training poses near (not at) the frames' own regressed poses: agreement is small but not zero.
    train_pos = position[:n] + np.linspace(0.1, 0.6, n)[:, None]
    train_q = orientation[:n] + np.array([0.0, 0.05, -0.03, 0.02])
    train_q /= np.linalg.norm(train_q, axis=1, keepdims=True)
    index = SceneIndex.build(descriptors[:n], train_pos, train_q, [f for f, *_ in FRAMES], DESCRIPTOR)
    elsewhere = float(index.nearest(descriptors[n:])[1][0, 0])
    if elsewhere > 0.9999:
        raise SystemExit(f"{name} is as similar as a training frame ({elsewhere}): pick another seed")
    index.calibration = Calibration(threshold=(1.0 + elsewhere) / 2, median_similarity=1.0,
                                    position_coef=[0.0, 1.0, 0.0], rotation_coef=[0.0, 1.0, 0.0],
                                    typical_error_m=0.5, typical_error_deg=10.0, frames=0,
                                    source="none (a test fixture; set by hand)")
    for key, value in index.to_metadata().items():
        model.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(model)
    onnx.save(model, str(out / INDEXED))
    c = assess(index, descriptors, position, orientation)
    frames = [{"file": f, "in_scene": bool(c.in_scene[i]), "score": float(c.score[i]),
               "expected_error": {"position_m": float(c.expected_m[i]), "rotation_deg": float(c.expected_deg[i])},
               "nearest": {"name": index.names[c.evidence.neighbours[i, 0]],
                           "similarity": float(c.evidence.similarity[i])}} for i, f in enumerate(files)]
    write_golden(out / "confidence-golden.json", INDEXED, "python -m effloc.tools.fixtures (write_indexed_model)", frames)


if __name__ == "__main__":
    raise SystemExit(main())
