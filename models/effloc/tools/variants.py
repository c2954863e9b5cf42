"""The paper's Table III here: EffLoc, EffLoc-Small and EffLoc-XS trained with the same
budget on the same scene, then measured the same way, as one table.

    python -m effloc.tools.variants --format 7scenes --data data/room --out runs/variants \\
        [--epochs 20] [--variants effloc,small,xs] [--noise-seeds 1] [--binary ../target/release/effloc]

For each variant: train (the paper's recipe, `--epochs`, `effloc.train` defaults
otherwise, plus any --train-arg), evaluate the final checkpoint on the test split,
export to ONNX, then, once every variant is trained (so no measurement shares the
CPU with training): parameters, multiply-accumulates per image (PyTorch's FLOP
counter / 2), ONNX Runtime CPU ms per image at batch 1 and 4 on one thread, and
`effloc serve` requests/s at 16 concurrent clients (wrk, a 1280x960 JPEG).
--noise-seeds N trains the cheapest variant N more times with other seeds: the
spread of its errors is the run-to-run noise the table's differences are read against.
Writes variants.md and variants.json to --out; a finished variant is not retrained.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .compare import cpu_ms_per_image, parameters_and_macs, served


def train_and_evaluate(args, variant: str, seed: int) -> dict:
    from ..evaluate import evaluate
    from ..export import export
    from ..train import main as train_main

    run = args.out / (variant if seed == args.seed else f"{variant}-seed{seed}")
    done = run / "eval-test/results.json"
    if not done.is_file():
        started = time.perf_counter()
        code = train_main(["--format", args.format, "--data", str(args.data), "--out", str(run), "--variant", variant,
                           "--epochs", str(args.epochs), "--seed", str(seed), "--val-every", str(args.epochs),
                           "--save-every", "0", "--no-progress", *args.train_arg])
        if code != 0:
            raise SystemExit(f"training {variant} failed ({code})")
        (run / "train_seconds.txt").write_text(f"{time.perf_counter() - started:.0f}\n")
        evaluate(run / "last.pth", args.format, args.data, out=run / "eval-test", progress=False)
    if not (run / "effloc.onnx").is_file():
        export(variant=None, out=run / "effloc.onnx", checkpoint=str(run / "last.pth"))
    results = json.loads(done.read_text())["overall"]["effloc"]
    return {"run": str(run), "seed": seed, "train_seconds": float((run / "train_seconds.txt").read_text()),
            **{k: results[k] for k in ("median_m", "mean_m", "median_deg", "mean_deg")}}


def main(argv: list[str] | None = None) -> int:
    from ..data.layouts import FORMATS

    parser = argparse.ArgumentParser(prog="python -m effloc.tools.variants", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--format", choices=sorted(FORMATS), required=True)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--variants", default="effloc,small,xs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise-seeds", type=int, default=0)
    parser.add_argument("--train-arg", action="append", default=[], help="passed to effloc.train (repeatable)")
    parser.add_argument("--binary", default=str(Path(__file__).resolve().parents[3] / "target/release/effloc"))
    args = parser.parse_args(argv)
    variants = args.variants.split(",")
    rows = {v: train_and_evaluate(args, v, args.seed) for v in variants}
    noise = [train_and_evaluate(args, variants[-1], args.seed + 1 + i) for i in range(args.noise_seeds)]
    print("[variants] trained; measuring (nothing else should run now)", file=sys.stderr, flush=True)
    for v, row in rows.items():
        onnx_path = Path(row["run"]) / "effloc.onnx"
        row["parameters"], row["macs"] = parameters_and_macs(v, 256)
        row["cpu_ms_batch1"] = cpu_ms_per_image(onnx_path, 1, 256)
        row["cpu_ms_batch4"] = cpu_ms_per_image(onnx_path, 4, 256)
        row["served_rps_c16"] = served(args.binary, onnx_path)["served_rps_c16"]
        print(f"[variants] {v}: {row}", file=sys.stderr, flush=True)
    lines = [f"Same budget: {args.epochs} epochs of the paper's recipe on {args.data} "
             f"(extra training flags: {' '.join(args.train_arg) or 'none'}); errors on the test split, final checkpoint.\n",
             "| variant | parameters | MACs / image | CPU ms / image (batch 1, batch 4; 1 thread) | served req/s, c=16 "
             "| median | mean | training |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for v, r in rows.items():
        lines.append(f"| {v} | {r['parameters'] / 1e6:.2f} M | {r['macs'] / 1e6:.0f} M | {r['cpu_ms_batch1']:.1f}, "
                     f"{r['cpu_ms_batch4']:.1f} | {r['served_rps_c16']:.1f} | {r['median_m']:.2f} m, "
                     f"{r['median_deg']:.2f}° | {r['mean_m']:.2f} m, {r['mean_deg']:.2f}° | {r['train_seconds'] / 60:.0f} min |")
    if noise:
        runs = [rows[variants[-1]], *noise]
        spread = {k: float(np.ptp([r[k] for r in runs])) for k in ("median_m", "median_deg", "mean_m", "mean_deg")}
        lines.append(f"\nRun-to-run noise ({variants[-1]}, seeds {', '.join(str(r['seed']) for r in runs)}): "
                     f"median {spread['median_m']:.2f} m, {spread['median_deg']:.2f}°; mean {spread['mean_m']:.2f} m, "
                     f"{spread['mean_deg']:.2f}° (max - min).")
    else:
        spread = None
    table = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "variants.md").write_text(table)
    (args.out / "variants.json").write_text(json.dumps({"epochs": args.epochs, "rows": rows, "noise_runs": noise,
                                                        "noise_spread": spread}, indent=2) + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
