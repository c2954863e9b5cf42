"""The paper's figures, as PNG.

    python -m effloc.plots trajectory predictions.csv --out trajectory.png
    python -m effloc.plots convergence train_log.csv --out convergence.png [--results results.json]

trajectory (Figure 3): each test sequence seen from above, ground truth black,
prediction red, the start marked with a yellow star. "Above" is the plane of the two
principal directions of the ground-truth positions (the least-spread direction of a
walking or driving camera is the vertical), so it needs no knowledge of the
dataset's axes. convergence (Figure 5): validation median errors and training loss
against epoch, from the training log, with the baselines when given.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display on servers
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def top_view_axes(positions: np.ndarray) -> np.ndarray:
    """[3, 2]: the two principal directions of `positions` (largest spread first)."""
    centred = positions - positions.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return vt[:2].T


def trajectory_figure(truth: np.ndarray, predicted: np.ndarray, sequences: list[str], out: str | Path,
                      title: str = "") -> None:
    """truth, predicted: [N, 3] metres; sequences: N names (one panel each)."""
    names = list(dict.fromkeys(sequences))
    axes_3d = top_view_axes(truth)
    origin = truth.mean(axis=0)
    fig, panels = plt.subplots(1, len(names), figsize=(5.0 * len(names), 4.8), squeeze=False)
    seq = np.asarray(sequences)
    for panel, name in zip(panels[0], names):
        rows = seq == name
        t = (truth[rows] - origin) @ axes_3d
        p = (predicted[rows] - origin) @ axes_3d
        panel.plot(t[:, 0], t[:, 1], color="black", linewidth=1.6, label="ground truth")
        panel.plot(p[:, 0], p[:, 1], color="red", linewidth=0.9, label="prediction")
        panel.plot(t[0, 0], t[0, 1], marker="*", markersize=16, color="yellow", markeredgecolor="black",
                   linestyle="none", label="start")
        style_top_view(panel, name)
    save_panels(fig, panels, out, title)


def style_top_view(panel, title: str) -> None:
    """A panel of a walk seen from above: equal axes in metres, a light grid."""
    panel.set_title(title)
    panel.set_aspect("equal", adjustable="datalim")
    panel.set_xlabel("m")
    panel.set_ylabel("m")
    panel.grid(True, alpha=0.3)


def save_panels(fig, panels, out: str | Path, title: str = "") -> None:
    """The legend on the first panel, the title above, written to `out`."""
    panels[0][0].legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def read_log(path: str | Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: the training log has no epochs yet")

    def column(name):
        return np.array([float(r[name]) if r.get(name) not in (None, "") else np.nan for r in rows])

    return {name: column(name) for name in rows[0]}


def convergence_figure(log_path: str | Path, out: str | Path, baselines: dict | None = None,
                       title: str = "") -> None:
    """Validation median position / rotation error and training loss per epoch.
    baselines: {"mean pose": (m, deg), "retrieval": (m, deg)} drawn as dashed lines."""
    log = read_log(log_path)
    epoch = log["epoch"]
    fig, (pos, rot, loss) = plt.subplots(1, 3, figsize=(15, 4.2))
    has_val = ~np.isnan(log["val_median_m"])
    pos.plot(epoch[has_val], log["val_median_m"][has_val], color="red", marker=".", label="EffLoc (validation median)")
    rot.plot(epoch[has_val], log["val_median_deg"][has_val], color="red", marker=".",
             label="EffLoc (validation median)")
    styles = {"mean pose": "tab:gray", "retrieval": "tab:blue"}
    for name, (m, deg) in (baselines or {}).items():
        colour = styles.get(name, "tab:green")
        pos.axhline(m, color=colour, linestyle="--", label=name)
        rot.axhline(deg, color=colour, linestyle="--", label=name)
    pos.set_ylabel("median position error (m)")
    rot.set_ylabel("median rotation error (deg)")
    loss.plot(epoch, log["loss"], color="black", label="training loss (eq. 7)")
    loss.set_ylabel("loss")
    for ax in (pos, rot, loss):
        ax.set_xlabel("epoch")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    pos.set_ylim(bottom=0)
    rot.set_ylim(bottom=0)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _read_predictions(path: str | Path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    truth = np.array([[float(r[k]) for k in ("x", "y", "z")] for r in rows])
    pred = np.array([[float(r[k]) for k in ("pred_x", "pred_y", "pred_z")] for r in rows])
    return truth, pred, [r["sequence"] for r in rows]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m effloc.plots", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="figure", required=True)
    t = sub.add_parser("trajectory", help="Figure 3 from a predictions CSV of effloc.evaluate")
    t.add_argument("predictions")
    t.add_argument("--out", required=True)
    c = sub.add_parser("convergence", help="Figure 5 from a training log CSV of effloc.train")
    c.add_argument("log")
    c.add_argument("--out", required=True)
    c.add_argument("--results", help="results.json of effloc.evaluate, for the baselines")
    args = parser.parse_args(argv)
    if args.figure == "trajectory":
        truth, pred, sequences = _read_predictions(args.predictions)
        trajectory_figure(truth, pred, sequences, args.out)
    else:
        baselines = None
        if args.results:
            overall = json.loads(Path(args.results).read_text())["overall"]
            baselines = {name: (overall[key]["median_m"], overall[key]["median_deg"])
                         for name, key in (("mean pose", "mean_pose"), ("retrieval", "retrieval"))}
        convergence_figure(args.log, args.out, baselines)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
