"""Table I of what the service answers, for several service configurations, on the
same held-out frames: how much a speed option (reduced-scale JPEG decoding, an INT8
model) costs in accuracy, measured where users feel it.

    python -m effloc.tools.served_accuracy --format 7scenes --data DIR --binary target/release/effloc \\
        --config "exact=models/effloc.onnx --jpeg-decoding exact" --config "dct=models/effloc.onnx" \\
        [--config "int8=models/effloc-int8.onnx"] [--jpeg-quality 90] [--out results.json]

Every test frame is re-encoded once as a JPEG (--jpeg-quality; what cameras send) and
POSTed to each configuration in turn (`NAME=MODEL [serve flags]`). Prints median and
mean position / rotation error against the truth per configuration, and each one's
pose change against the first configuration, frame by frame.
"""

from __future__ import annotations

import argparse
import io
import json
import shlex
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from ..data.frame import DatasetError, positions, quaternions
from ..data.layouts import FORMATS, add_dataset_options, dataset_options, read_dataset
from .servecheck import Service


def jpeg_bytes(path: Path, quality: int) -> bytes:
    out = io.BytesIO()
    with Image.open(path) as img:
        img.convert("RGB").save(out, format="JPEG", quality=quality)
    return out.getvalue()


def rotation_deg(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    import torch

    from ..pose import rotation_error_deg

    return rotation_error_deg(torch.from_numpy(np.asarray(q1, np.float64)),
                              torch.from_numpy(np.asarray(q2, np.float64))).numpy()


def served_poses(binary: str, model: str, flags: list[str], bodies: list[bytes]) -> tuple[np.ndarray, np.ndarray, dict]:
    with Service(binary, model, extra_args=flags) as service:
        info = service.model_info()
        answers = [service.relocalize_bytes(b, "image/jpeg") for b in bodies]
    position = np.array([a["position"] for a in answers])
    orientation = np.array([[a["orientation"][k] for k in "wxyz"] for a in answers])
    return position, orientation, info


def summarize(metres: np.ndarray, degrees: np.ndarray) -> dict:
    return {"median_m": float(np.median(metres)), "mean_m": float(metres.mean()),
            "median_deg": float(np.median(degrees)), "mean_deg": float(degrees.mean())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m effloc.tools.served_accuracy", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--format", choices=sorted(FORMATS), required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--binary", default="../target/release/effloc")
    parser.add_argument("--config", action="append", required=True, metavar="NAME=MODEL [FLAGS]")
    parser.add_argument("--jpeg-quality", type=int, default=90)
    parser.add_argument("--out", type=Path, help="also write the numbers as JSON")
    add_dataset_options(parser)
    args = parser.parse_args(argv)
    try:
        scene = read_dataset(args.format, args.data, **dataset_options(args))
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    frames = scene.test
    bodies = [jpeg_bytes(f.image, args.jpeg_quality) for f in frames]
    truth_p, truth_q = positions(frames), quaternions(frames)
    results, first = {}, None
    for config in args.config:
        name, _, rest = config.partition("=")
        model, *flags = shlex.split(rest)
        p, q, info = served_poses(args.binary, model, flags, bodies)
        entry = {"model": model, "flags": flags, "precision": info["models"][0]["precision"],
                 "errors": summarize(np.linalg.norm(p - truth_p, axis=1), rotation_deg(q, truth_q))}
        if first is None:
            first = (p, q)
        else:
            dm, dd = np.linalg.norm(p - first[0], axis=1), rotation_deg(q, first[1])
            entry["change_vs_first"] = {"median_m": float(np.median(dm)), "max_m": float(dm.max()),
                                        "median_deg": float(np.median(dd)), "max_deg": float(dd.max())}
        results[name] = entry
        print(f"[served_accuracy] {name}: {entry['errors']}", file=sys.stderr)
    names = list(results)
    lines = [f"{len(frames)} test frames of {args.data}, sent as JPEG q{args.jpeg_quality}\n",
             f"| configuration | median | mean | pose change vs {names[0]} (median, max) |", "| --- | --- | --- | --- |"]
    for name, r in results.items():
        e, c = r["errors"], r.get("change_vs_first")
        change = f"{c['median_m']:.3f} m, {c['median_deg']:.2f}° (max {c['max_m']:.3f} m, {c['max_deg']:.2f}°)" if c \
            else "—"
        lines.append(f"| {name} (`{r['model']}{' ' + ' '.join(r['flags']) if r['flags'] else ''}`) | "
                     f"{e['median_m']:.3f} m, {e['median_deg']:.2f}° | {e['mean_m']:.3f} m, {e['mean_deg']:.2f}° | {change} |")
    print("\n".join(lines))
    if args.out:
        args.out.write_text(json.dumps({"frames": len(frames), "jpeg_quality": args.jpeg_quality,
                                        "configs": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
