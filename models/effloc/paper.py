"""The paper's Table I (Oxford RobotCar), set beside our own evaluations.

    python -m effloc.paper loop/eval-test/results.json full/eval-test/results.json [--out table.md]

Each results.json is what `python -m effloc.evaluate` wrote for a model evaluated on
a RobotCar named split (`--robotcar-split loop` or `full`); its trajectories (LOOP1,
LOOP2, FULL1, FULL2) become rows, with PoseNet+, MapNet, AtLoc and EffLoc as the
paper reports them, then ours. The Average row averages the rows shown, for the
paper's methods too (over all four it is the paper's own Average row).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

# (median m, median deg, mean m, mean deg), Table I of shared/paper/effloc.tex.
TABLE_I = {
    "LOOP1": {"PoseNet+": (6.91, 2.06, 25.39, 17.49), "MapNet": (5.79, 1.54, 8.79, 3.53),
              "AtLoc": (5.68, 2.23, 8.61, 4.58), "EffLoc": (5.23, 2.18, 7.58, 3.72)},
    "LOOP2": {"PoseNet+": (5.83, 2.05, 28.89, 19.65), "MapNet": (4.93, 1.67, 9.81, 3.86),
              "AtLoc": (5.05, 2.01, 8.86, 4.67), "EffLoc": (4.76, 2.06, 7.89, 4.19)},
    "FULL1": {"PoseNet+": (107.8, 23.5, 125.6, 28.10), "MapNet": (17.91, 6.68, 41.2, 13.5),
              "AtLoc": (11.1, 5.28, 29.6, 12.4), "EffLoc": (10.28, 4.98, 27.23, 11.41)},
    "FULL2": {"PoseNet+": (101.9, 21.1, 131.1, 26.55), "MapNet": (20.34, 6.39, 59.5, 14.7),
              "AtLoc": (12.2, 4.63, 48.2, 11.1), "EffLoc": (11.12, 4.17, 44.82, 9.87)},
}
PAPER_METHODS = ("PoseNet+", "MapNet", "AtLoc", "EffLoc")
TRAJECTORIES = tuple(TABLE_I)


def our_rows(results: dict) -> dict[str, tuple[float, float, float, float]]:
    """Trajectory label -> our EffLoc's (median m, median deg, mean m, mean deg)."""
    labels = results.get("labels", {})
    rows = {}
    for sequence, numbers in results["per_sequence"].items():
        label = labels.get(sequence)
        if label in TABLE_I:
            e = numbers["effloc"]
            rows[label] = (e["median_m"], e["median_deg"], e["mean_m"], e["mean_deg"])
    return rows


def _cells(v) -> str:
    return f"{v[0]:.2f} m, {v[1]:.2f}° | {v[2]:.2f} m, {v[3]:.2f}°"


def comparison_markdown(ours: dict[str, tuple[float, float, float, float]], label: str = "EffLoc (ours)") -> str:
    """Table I's layout: a row per trajectory we evaluated, the paper's methods, then ours."""
    if not ours:
        raise ValueError("no RobotCar trajectory (LOOP1, LOOP2, FULL1, FULL2) among the results")
    names = [t for t in TRAJECTORIES if t in ours]
    methods = [*(f"{m} (paper)" for m in PAPER_METHODS), label]
    lines = ["| Trajectory | " + " | ".join(f"{m} median | {m} mean" for m in methods) + " |",
             "|" + " --- |" * (1 + 2 * len(methods))]
    columns = {m: [TABLE_I[t][m] for t in names] for m in PAPER_METHODS}
    columns[label] = [ours[t] for t in names]
    keys = [*PAPER_METHODS, label]
    for i, name in enumerate(names):
        lines.append(f"| {name} | " + " | ".join(_cells(columns[k][i]) for k in keys) + " |")
    lines.append(f"| **Average** ({', '.join(names)}) | "
                 + " | ".join(_cells(np.mean(columns[k], axis=0)) for k in keys) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m effloc.paper", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", nargs="+", type=Path, help="results.json files of effloc.evaluate")
    parser.add_argument("--out", type=Path, help="also write the table here")
    args = parser.parse_args(argv)
    ours = {}
    for path in args.results:
        try:
            rows = our_rows(json.loads(path.read_text()))
        except (OSError, ValueError, KeyError) as e:
            print(f"error: {path}: not a results.json of effloc.evaluate ({e})", file=sys.stderr)
            return 2
        if not rows:
            print(f"error: {path}: no RobotCar trajectory in it (evaluate with --robotcar-split loop or full)",
                  file=sys.stderr)
            return 2
        ours.update(rows)
    table = comparison_markdown(ours)
    if args.out:
        args.out.write_text(table)
    print(table, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
