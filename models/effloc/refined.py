"""The refined report: Table I of the regressed and the refined poses, the share refined,
the sparsification of the answers' confidence, and the trajectories, from the per-frame
CSV of the service's own pipeline.

    effloc map evaluate --model MODEL.onnx --data DIR --split test --csv rows.csv
    python -m effloc.refined rows.csv --out report/

Refinement runs in Rust only (the service's features, matching and PnP): this module
reads what `effloc map evaluate` answered for every frame, so the numbers are the
served ones, and computes the statistics with the same definitions as the network's
confidence report (`confidence.sparsification`, `confidence.gap_closed`).

Writes into --out: refined.md (the tables), refined.json (the same numbers),
trajectory.png (each walk from above: truth, the network's poses, the answered ones),
sparsification.png (error of the most confident x % of frames, beside the oracle).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from .confidence import gap_closed, sparsification, spearman

FRACTIONS = np.linspace(0.1, 1.0, 10)


class ReportError(ValueError):
    """The CSV is not one `effloc map evaluate --csv` wrote."""


COLUMNS = ("name", "tx", "ty", "tz", "reg_tx", "reg_ty", "reg_tz", "ans_tx", "ans_ty", "ans_tz", "pose_source",
           "err_m", "err_deg", "reg_err_m", "reg_err_deg", "score", "basis")


def read_rows(path: str | Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ReportError(f"{path}: no frames")
    missing = [c for c in COLUMNS if c not in rows[0]]
    if missing:
        raise ReportError(f"{path}: not a CSV of `effloc map evaluate --csv` (missing columns: {', '.join(missing)})")

    def numbers(*keys):
        return np.array([[float(r[k]) for k in keys] for r in rows])

    return {
        "name": np.array([r["name"] for r in rows]),
        "sequence": np.array([r["name"].split("/")[0] if "/" in r["name"] else "all" for r in rows]),
        "truth": numbers("tx", "ty", "tz"),
        "regressed": numbers("reg_tx", "reg_ty", "reg_tz"),
        "answered": numbers("ans_tx", "ans_ty", "ans_tz"),
        "refined": np.array([r["pose_source"] == "refined" for r in rows]),
        "err_m": numbers("err_m")[:, 0], "err_deg": numbers("err_deg")[:, 0],
        "reg_err_m": numbers("reg_err_m")[:, 0], "reg_err_deg": numbers("reg_err_deg")[:, 0],
        "score": numbers("score")[:, 0],
        "geometry": np.array([r["basis"] == "geometry" for r in rows]),
    }


def table(err_m: np.ndarray, err_deg: np.ndarray) -> dict[str, float]:
    within = lambda m, d: float(np.mean((err_m <= m) & (err_deg <= d)))  # noqa: E731
    return {"median_m": float(np.median(err_m)), "median_deg": float(np.median(err_deg)),
            "mean_m": float(np.mean(err_m)), "mean_deg": float(np.mean(err_deg)),
            "within_5cm_5deg": within(0.05, 5.0), "within_2cm_2deg": within(0.02, 2.0)}


def report(rows: dict[str, np.ndarray]) -> dict:
    out = {"frames": int(len(rows["name"])), "refined_share": float(rows["refined"].mean()), "sequences": {}}
    for seq in dict.fromkeys(rows["sequence"]):
        at = rows["sequence"] == seq
        out["sequences"][seq] = {"frames": int(at.sum()), "refined_share": float(rows["refined"][at].mean()),
                                 "regressed": table(rows["reg_err_m"][at], rows["reg_err_deg"][at]),
                                 "answered": table(rows["err_m"][at], rows["err_deg"][at])}
    out["regressed"] = table(rows["reg_err_m"], rows["reg_err_deg"])
    out["answered"] = table(rows["err_m"], rows["err_deg"])
    scored = np.isfinite(rows["score"])
    if scored.any():
        err, score = rows["err_m"][scored], rows["score"][scored]
        out["confidence"] = {
            "frames": int(scored.sum()), "geometry_based": int(rows["geometry"][scored].sum()),
            "gap_closed_p90_m": gap_closed(err, score, 0.5, 90.0),
            "gap_closed_median_m": gap_closed(err, score, 0.5, 50.0),
            "spearman_score_error_m": spearman(score, err),
            "sparsification_median_m": sparsification(err, score, FRACTIONS),
            "sparsification_p90_m": sparsification(err, score, FRACTIONS, lambda e: np.percentile(e, 90)),
        }
    return out


def markdown(r: dict, source: str) -> str:
    def cell(t):
        return f"{t['median_m']:.3f} m, {t['median_deg']:.2f}°"

    lines = [f"Refined report of {source}: {r['frames']} frames, {100 * r['refined_share']:.1f} % refined.", "",
             "| sequence | frames | refined | regressed (median) | answered (median) | within 5 cm / 5° | "
             "within 2 cm / 2° |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for seq, s in [*r["sequences"].items(), ("all", {**r, "frames": r["frames"]})]:
        a = s["answered"]
        lines.append(f"| {seq} | {s['frames']} | {100 * s['refined_share']:.1f} % | {cell(s['regressed'])} | "
                     f"{cell(a)} | {100 * a['within_5cm_5deg']:.1f} % | {100 * a['within_2cm_2deg']:.1f} % |")
    c = r.get("confidence")
    if c:
        s = c["sparsification_p90_m"]
        half = len(s["fractions"]) // 2 - 1
        lines += ["", f"Confidence ({c['geometry_based']} of {c['frames']} built on geometry): keeping the most "
                  f"confident half moves the p90 position error from {s['score'][-1]:.4f} m to "
                  f"{s['score'][half]:.4f} m (oracle {s['oracle'][half]:.4f} m): "
                  f"{100 * c['gap_closed_p90_m']:.1f} % of the gap closed (median: "
                  f"{100 * c['gap_closed_median_m']:.1f} %); Spearman(score, position error) "
                  f"{c['spearman_score_error_m']:.2f}."]
    return "\n".join(lines) + "\n"


def trajectory_figure(rows: dict[str, np.ndarray], out: str | Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plots import save_panels, style_top_view, top_view_axes

    names = list(dict.fromkeys(rows["sequence"]))
    axes_3d = top_view_axes(rows["truth"])
    origin = rows["truth"].mean(axis=0)
    fig, panels = plt.subplots(1, len(names), figsize=(5.0 * len(names), 4.8), squeeze=False)
    for panel, name in zip(panels[0], names):
        at = rows["sequence"] == name
        t, g, a = ((rows[k][at] - origin) @ axes_3d for k in ("truth", "regressed", "answered"))
        refined = rows["refined"][at]
        panel.plot(g[:, 0], g[:, 1], color="tab:red", linewidth=0.7, alpha=0.6, label="regressed (network)")
        panel.plot(t[:, 0], t[:, 1], color="black", linewidth=1.6, label="ground truth")
        panel.plot(a[refined, 0], a[refined, 1], ".", color="tab:blue", markersize=4, label="refined")
        panel.plot(a[~refined, 0], a[~refined, 1], "x", color="tab:orange", markersize=5, label="kept regressed")
        style_top_view(panel, f"{name}: {100 * refined.mean():.0f} % refined")
    save_panels(fig, panels, out, title)


def sparsification_figure(c: dict, out: str | Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9.5, 3.8))
    for ax, key, label in zip(axes, ("sparsification_median_m", "sparsification_p90_m"),
                              ("median position error (m)", "p90 position error (m)")):
        s = c[key]
        x = 100 * np.array(s["fractions"])
        ax.plot(x, s["score"], "o-", color="tab:red", label="most confident first (score)")
        ax.plot(x, s["oracle"], "s--", color="black", label="oracle (truly best first)")
        ax.set_yscale("log")
        ax.set_xlabel("frames kept (%)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m effloc.refined", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("csv", help="the per-frame CSV of `effloc map evaluate --csv`")
    parser.add_argument("--out", required=True, help="folder for refined.md, refined.json and the figures")
    args = parser.parse_args(argv)
    try:
        rows = read_rows(args.csv)
    except (OSError, ReportError) as e:
        parser.exit(2, f"error: {e}\n")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    r = report(rows)
    (out / "refined.json").write_text(json.dumps(r, indent=2) + "\n")
    (out / "refined.md").write_text(markdown(r, args.csv))
    trajectory_figure(rows, out / "trajectory.png", "regressed and refined poses, seen from above")
    if "confidence" in r:
        sparsification_figure(r["confidence"], out / "sparsification.png", "Sparsification of the answered poses")
    print(markdown(r, args.csv), end="")
    print(f"wrote {out}/refined.md, refined.json, trajectory.png" + (", sparsification.png" if "confidence" in r
                                                                         else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
