"""What moves a short training run: one recipe change at a time, on several scenes and seeds.

    python -m effloc.ablation --format 7scenes --data data/synthetic-room data/room-seed11 \\
        --variant tiny --epochs 25 --seeds 0 1 --out runs/ablation [--rows paper atloc-start ...] [--jobs 2]

Every row is `effloc.train` with the flags of ABLATION (from the paper's recipe, one
change per row unless it says otherwise), trained on every --data scene with every
--seed, and its final checkpoint evaluated on the scene's test split. The test split
chooses nothing: each run validates on the validation split, as training always does.
Writes OUT/table.md (the median errors of each row on each scene, both seeds, and their
ratio to the mean training pose and to thumbnail retrieval), OUT/results.json and
OUT/ablation.png (each run's median position against rotation, one panel per scene).
A run whose evaluation is already in OUT is not trained again, so an interrupted
ablation continues where it stopped.

--jobs N trains N runs at once with cores / N threads each: two `tiny` runs side by side
on two cores train 1.55x as many images per second as one run with both cores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from .data.layouts import FORMATS


@dataclass(frozen=True)
class Row:
    name: str
    change: str
    flags: tuple[str, ...]


PAPER = ("--recipe", "paper")
# The `effloc` recipe as the rows measured it: dropout 0.5, the paper's, pinned since 0.1
# became the full EffLoc's default, so that each row keeps the meaning of its results.
EFFLOC = ("--recipe", "effloc", "--dropout", "0.5")
# ...with AtLoc's start pinned: the rows mean the same for every variant (the recipe's own
# start differs for `tiny`).
ATLOC = (*EFFLOC, "--alpha", "0", "--beta", "-3")
ABLATION = [
    Row("paper", "the paper's recipe (alpha -5 / beta -1, batch 64, ColorJitter)", PAPER),
    Row("no-jitter", "paper, no ColorJitter", (*PAPER, "--no-color-jitter")),
    Row("atloc-start", "no-jitter + AtLoc's initial weights alpha 0 / beta -3", (*PAPER, "--no-color-jitter",
                                                                                 "--alpha", "0", "--beta", "-3")),
    Row("effloc", "AtLoc's initial weights alpha 0 / beta -3, batch 32, no ColorJitter, dropout 0.5 "
        "(the full EffLoc's default until dropout 0.1)",
        ATLOC),
    Row("equal-start", "effloc with equal initial weights alpha -3 / beta -3 (tiny's default)",
        (*EFFLOC, "--alpha", "-3", "--beta", "-3")),
    Row("position-start", "effloc with position weighed 7.4:1 at the start: alpha -5 / beta -3",
        (*EFFLOC, "--alpha", "-5", "--beta", "-3")),
    Row("position-start-mild", "effloc with position weighed 2.7:1 at the start: alpha -4 / beta -3",
        (*EFFLOC, "--alpha", "-4", "--beta", "-3")),
    Row("rotation-start", "effloc with rotation weighed 55:1 at the start: alpha 0 / beta -4",
        (*EFFLOC, "--alpha", "0", "--beta", "-4")),
    Row("lr-3e-3", "effloc with lr 3e-3", (*ATLOC, "--lr", "3e-3")),
    Row("warmup", "effloc with a per-step cosine and 2 warm-up epochs", (*ATLOC, "--schedule", "step",
                                                                       "--warmup-epochs", "2")),
    Row("dropout-0.1", "effloc with dropout 0.1 (the full EffLoc's default)", (*ATLOC, "--dropout", "0.1")),
    Row("batch-16", "effloc with batch 16", (*ATLOC, "--batch-size", "16")),
    Row("dropout-batch-16", "dropout-0.1 with batch 16 (twice the steps for the same images)",
        (*ATLOC, "--dropout", "0.1", "--batch-size", "16")),
    Row("dropout-lr-3e-3", "dropout-0.1 with lr 3e-3", (*ATLOC, "--dropout", "0.1", "--lr", "3e-3")),
    Row("centre-crop", "effloc training on the centre crop the service takes (no crop shift)",
        (*ATLOC, "--crop-shift", "0")),
    Row("crop-shift-8", "effloc with training crops within 8 px of the centre (~1.6 deg of yaw)",
        (*ATLOC, "--crop-shift", "8")),
    Row("crop-labels", "effloc with each crop's rotation label turned with the crop (f = 525 px)",
        (*ATLOC, "--focal-length", "525")),
    Row("equal-crop-labels", "equal-start with each crop's rotation label turned with the crop (f = 525 px)",
        (*EFFLOC, "--alpha", "-3", "--beta", "-3", "--focal-length", "525")),
    Row("dropout-crop-labels", "dropout-0.1 with each crop's rotation label turned with the crop (f = 525 px)",
        (*ATLOC, "--dropout", "0.1", "--focal-length", "525")),
    Row("equal-centre-crop", "equal-start training on the centre crop (no crop shift)",
        (*EFFLOC, "--alpha", "-3", "--beta", "-3", "--crop-shift", "0")),
    Row("equal-dropout-0.1", "equal-start with dropout 0.1", (*EFFLOC, "--alpha", "-3", "--beta", "-3",
                                                              "--dropout", "0.1")),
    Row("equal-warmup", "equal-start with a per-step cosine and 2 warm-up epochs",
        (*EFFLOC, "--alpha", "-3", "--beta", "-3", "--schedule", "step", "--warmup-epochs", "2")),
    Row("ci-recipe", "the CI learning test's former recipe: equal start, lr 3e-3, dropout 0.1, batch 16",
        (*EFFLOC, "--alpha", "-3", "--beta", "-3", "--lr", "3e-3", "--dropout", "0.1", "--batch-size",
         "16")),
]
ROWS = {r.name: r for r in ABLATION}
DEFAULT_ROWS = ["paper", "no-jitter", "atloc-start", "effloc", "dropout-0.1"]


def run_one(row: Row, data: Path, fmt: str, seed: int, args: argparse.Namespace, threads: int) -> dict | None:
    run = args.out / data.name / row.name / f"seed{seed}"
    result = run / "eval-test" / "results.json"
    if not result.is_file() and args.table_only:
        return None
    if not result.is_file():  # else trained and evaluated before: an interrupted ablation goes on
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
        train = [sys.executable, "-m", "effloc.train", "--format", fmt, "--data", str(data), "--out", str(run),
                 "--variant", args.variant, "--epochs", str(args.epochs), "--seed", str(seed), "--from-scratch",
                 "--val-every", str(args.val_every), "--workers", "0", "--no-progress", *row.flags]
        if (run / "last.pth").is_file():
            train.append("--resume")
        started = time.perf_counter()
        log = run.parent / f"seed{seed}.log"
        run.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "a") as f:  # a resumed run keeps the log of its start
            done = subprocess.run(train, stdout=f, stderr=subprocess.STDOUT, env=env)
            if done.returncode == 0:
                done = subprocess.run([sys.executable, "-m", "effloc.evaluate", str(run / "last.pth"), "--format",
                                       fmt, "--data", str(data), "--out", str(run / "eval-test"), "--no-progress"],
                                      stdout=f, stderr=subprocess.STDOUT, env=env)
        if done.returncode != 0:
            raise RuntimeError(f"{row.name} on {data.name}, seed {seed}: failed, see {log}")
        (run / "ablation-seconds.txt").write_text(f"{time.perf_counter() - started:.0f}\n")
    overall = json.loads(result.read_text())["overall"]
    print(f"[ablation] {data.name} {row.name} seed {seed}: {overall['effloc']['median_m']:.3f} m / "
          f"{overall['effloc']['median_deg']:.2f} deg", file=sys.stderr, flush=True)
    return {"row": row.name, "scene": data.name, "seed": seed,
            **{k: overall[k] for k in ("effloc", "mean_pose", "retrieval")}}


def table(runs: list[dict], rows: list[Row], scenes: list[str], seeds: list[int]) -> str:
    def mean(values: list[float]) -> float:
        return sum(values) / len(values)

    def cell(values: list[float], unit: str, fmt: str) -> str:
        return f"{mean(values):{fmt}}{unit} ({' / '.join(f'{v:{fmt}}' for v in values)})"

    head = ["recipe", "change"]
    for s in scenes:
        head += [f"{s}: median position", "median rotation", "x mean pose", "x retrieval"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for row in rows:
        cells = [f"`{row.name}`", row.change]
        for s in scenes:
            got = [r for r in runs if r["row"] == row.name and r["scene"] == s]
            got.sort(key=lambda r: r["seed"])
            if not got:
                cells += ["not run", "", "", ""]
                continue
            m = [r["effloc"]["median_m"] for r in got]
            deg = [r["effloc"]["median_deg"] for r in got]
            base, retrieval = got[0]["mean_pose"], got[0]["retrieval"]
            mm, md = mean(m), mean(deg)
            cells += [cell(m, " m", ".2f"), cell(deg, "°", ".1f"),
                      f"{mm / base['median_m']:.2f} / {md / base['median_deg']:.2f}",
                      f"{mm / retrieval['median_m']:.2f} / {md / retrieval['median_deg']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    baselines = []
    for s in scenes:
        r = next(r for r in runs if r["scene"] == s)
        baselines.append(f"{s}: mean training pose {r['mean_pose']['median_m']:.2f} m / "
                         f"{r['mean_pose']['median_deg']:.1f}°, thumbnail retrieval {r['retrieval']['median_m']:.2f} m"
                         f" / {r['retrieval']['median_deg']:.1f}°")
    return ("\n".join(lines) + "\n\nMedians over the test split of each run's final checkpoint; the first number is "
            f"the mean over training seeds {', '.join(map(str, seeds))}, the bracket each seed's. Baselines: "
            + "; ".join(baselines) + ".\n")


def plot(runs: list[dict], rows: list[Row], scenes: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(scenes), figsize=(5.5 * len(scenes), 4.5), squeeze=False)
    for ax, s in zip(axes[0], scenes):
        for i, row in enumerate(rows):
            got = [r for r in runs if r["row"] == row.name and r["scene"] == s]
            ax.scatter([r["effloc"]["median_m"] for r in got], [r["effloc"]["median_deg"] for r in got],
                       color=f"C{i}", label=row.name, s=36)
        r = next(r for r in runs if r["scene"] == s)
        for key, marker, label in (("retrieval", "*", "thumbnail retrieval"), ("mean_pose", "x", "mean pose")):
            ax.scatter([r[key]["median_m"]], [r[key]["median_deg"]], color="black", marker=marker, s=90, label=label)
        ax.set_title(s)
        ax.set_xlabel("median position error (m)")
        ax.set_ylabel("median rotation error (deg)")
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m effloc.ablation", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--format", choices=sorted(FORMATS), required=True)
    p.add_argument("--data", nargs="+", type=Path, required=True, help="one or more scenes (dataset folders)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--variant", default="tiny")
    p.add_argument("--epochs", type=int, default=25)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--rows", nargs="+", choices=list(ROWS), default=DEFAULT_ROWS,
                   help=f"which rows (default: {' '.join(DEFAULT_ROWS)}); all: {' '.join(ROWS)}")
    p.add_argument("--val-every", type=int, default=5)
    p.add_argument("--jobs", type=int, default=1, help="runs trained at once (each with cores / jobs threads)")
    p.add_argument("--table-only", action="store_true",
                   help="train nothing: the table and figure of the runs already in OUT (the others: 'not run')")
    args = p.parse_args(argv)
    for data in args.data:
        if not data.is_dir():
            print(f"error: {data}: dataset folder does not exist", file=sys.stderr)
            return 2
    rows = [ROWS[name] for name in args.rows]
    threads = max(1, (os.cpu_count() or 1) // args.jobs)
    plan = [(row, data, seed) for data in args.data for row in rows for seed in args.seeds]
    print(f"[ablation] {len(plan)} runs of {args.variant} x {args.epochs} epochs, {args.jobs} at a time",
          file=sys.stderr, flush=True)
    with ThreadPoolExecutor(args.jobs) as pool:
        try:
            runs = [r for r in pool.map(lambda job: run_one(*job[:2], args.format, job[2], args, threads), plan) if r]
        except RuntimeError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
    scenes = [d.name for d in args.data if any(r["scene"] == d.name for r in runs)]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps({"variant": args.variant, "epochs": args.epochs,
                                                       "seeds": args.seeds, "runs": runs}, indent=2) + "\n")
    md = table(runs, rows, scenes, args.seeds)
    (args.out / "table.md").write_text(f"# {args.variant}, {args.epochs} epochs\n\n{md}")
    plot(runs, rows, scenes, args.out / "ablation.png")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
