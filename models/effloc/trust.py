"""Measuring the confidence like the pose: out-of-scene frames, ranking, sparsification.

`effloc.evaluate` calls `evaluate_confidence` for an export that carries a scene index.
The held-out frames (the evaluated split) are the in-scene positives; the negatives are
another scene's frames (`--ood DIR --ood-format F`: its test split; render one with
`python -m effloc.synth --seed 7`) and real photos that are not of the scene
(`--ood-photos DIR`, default: the photographs that installed packages ship and the
synthetic room does not use as textures, each also cropped four ways).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .confidence import Confidences, auroc, gap_closed, sparsification, spearman
from .data.frame import Frame

FRACTIONS = np.linspace(0.1, 1.0, 10)


def _package_photos() -> list[tuple[str, Path]]:
    """Photographs shipped inside installed packages. The synthetic room hangs
    scikit-image's astronaut, cat, coffee, rocket and others on its walls (synth.py),
    so those are not "not of the scene" and are left out."""
    import matplotlib
    import skimage

    sample = Path(matplotlib.get_data_path()) / "sample_data"
    skdata = Path(skimage.__file__).parent / "data"
    candidates = [("grace_hopper", sample / "grace_hopper.jpg"), ("present", sample / "Minduka_Present_Blue_Pack.png"),
                  ("motorcycle_left", skdata / "motorcycle_left.png"),
                  ("motorcycle_right", skdata / "motorcycle_right.png")]
    return [(name, path) for name, path in candidates if path.is_file()]


def photo_frames(folder: Path, photos_dir: str | Path | None = None) -> list[Frame]:
    """The photos as frames (no pose), written once to `folder` as PNGs: each whole and
    cropped to its four 70 % corners, so a handful of photos gives a few dozen views."""
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    if photos_dir:
        sources = [(p.stem, p) for p in sorted(Path(photos_dir).iterdir())
                   if p.suffix.lower() in (".jpg", ".jpeg", ".png")]
    else:
        sources = _package_photos()
    frames = []
    for name, path in sources:
        with Image.open(path) as img:
            rgb = img.convert("RGB")
        w, h = rgb.size
        cw, ch = int(w * 0.7), int(h * 0.7)
        views = {"full": rgb, "tl": rgb.crop((0, 0, cw, ch)), "tr": rgb.crop((w - cw, 0, w, ch)),
                 "bl": rgb.crop((0, h - ch, cw, h)), "br": rgb.crop((w - cw, h - ch, w, h))}
        for view, image in views.items():
            out = folder / f"{name}-{view}.png"
            if not out.is_file():
                image.save(out)
            frames.append(Frame(image=out, name=out.name, sequence="photos", rotation=np.eye(3),
                                position=np.zeros(3)))
    return frames


def evaluate_confidence(held_out: Confidences, err_m: np.ndarray, err_deg: np.ndarray,
                        negatives: dict[str, Confidences], calibration_source: str, split: str) -> dict:
    """The numbers issue 'Poses a fleet can trust' asks for, in one dict."""
    score = held_out.score
    out = {"calibrated_on": calibration_source, "split": split, "frames": int(len(score)),
           "calibrated_on_reported_frames": calibration_source.startswith(f"{split} split"),
           "in_scene_true": float(held_out.in_scene.mean()),
           "spearman_score_error_m": spearman(score, err_m), "spearman_score_error_deg": spearman(score, err_deg),
           "expected_over_real_median_m": float(np.median(held_out.expected_m) / np.median(err_m)),
           "expected_over_real_median_deg": float(np.median(held_out.expected_deg) / np.median(err_deg)),
           "per_frame_ratio_median_m": float(np.median(held_out.expected_m / np.maximum(err_m, 1e-6))),
           "per_frame_ratio_median_deg": float(np.median(held_out.expected_deg / np.maximum(err_deg, 1e-6))),
           "gap_closed_p90_m": gap_closed(err_m, score, 0.5, 90), "gap_closed_median_m": gap_closed(err_m, score, 0.5, 50),
           "gap_closed_p90_deg": gap_closed(err_deg, score, 0.5, 90),
           "gap_closed_median_deg": gap_closed(err_deg, score, 0.5, 50),
           "sparsification_median_m": sparsification(err_m, score, FRACTIONS),
           "sparsification_p90_m": sparsification(err_m, score, FRACTIONS, lambda e: np.percentile(e, 90)),
           "sparsification_median_deg": sparsification(err_deg, score, FRACTIONS),
           "out_of_scene": {}}
    all_neg = []
    for name, neg in negatives.items():
        out["out_of_scene"][name] = {"frames": int(len(neg.score)), "auroc_score": auroc(score, neg.score),
                                     "auroc_similarity": auroc(held_out.evidence.similarity, neg.evidence.similarity),
                                     "in_scene_false": float((~neg.in_scene).mean()),
                                     "median_score": float(np.median(neg.score))}
        all_neg.append(neg)
    if all_neg:
        scores = np.concatenate([n.score for n in all_neg])
        sims = np.concatenate([n.evidence.similarity for n in all_neg])
        out["out_of_scene"]["all"] = {"frames": int(len(scores)), "auroc_score": auroc(score, scores),
                                      "auroc_similarity": auroc(held_out.evidence.similarity, sims),
                                      "in_scene_false": float(np.mean(np.concatenate([~n.in_scene for n in all_neg]))),
                                      "median_score": float(np.median(scores))}
    out["median_score"] = float(np.median(score))
    return out


def confidence_markdown(c: dict, description: str) -> str:
    def pct(x):
        return f"{100 * x:.1f} %"

    lines = [f"Confidence of {description} on the {c['split']} split ({c['frames']} frames); calibrated on the "
             f"{c['calibrated_on']}" + (" — **the same frames as this table**: the expected errors are fitted on "
             "them" if c["calibrated_on_reported_frames"] else " (not these frames)") + ".", "",
             "| out-of-scene set | frames | AUROC of score | AUROC of similarity alone | in_scene false | median score |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name, r in c["out_of_scene"].items():
        lines.append(f"| {name} | {r['frames']} | {r['auroc_score']:.4f} | {r['auroc_similarity']:.4f} | "
                     f"{pct(r['in_scene_false'])} | {r['median_score']:.3f} |")
    s = c["sparsification_p90_m"]
    half = len(s["fractions"]) // 2 - 1
    lines += ["", "| held-out frames | value |", "| --- | --- |",
              f"| in_scene true | {pct(c['in_scene_true'])} |",
              f"| median score | {c['median_score']:.3f} |",
              f"| Spearman(score, position error) | {c['spearman_score_error_m']:.3f} |",
              f"| Spearman(score, rotation error) | {c['spearman_score_error_deg']:.3f} |",
              f"| p90 position error: all / 50 % most confident / oracle's best 50 % | "
              f"{s['score'][-1]:.2f} / {s['score'][half]:.2f} / {s['oracle'][half]:.2f} m |",
              f"| gap to the oracle closed, 50 % kept: p90 / median position | "
              f"{pct(c['gap_closed_p90_m'])} / {pct(c['gap_closed_median_m'])} |",
              f"| gap to the oracle closed, 50 % kept: p90 / median rotation | "
              f"{pct(c['gap_closed_p90_deg'])} / {pct(c['gap_closed_median_deg'])} |",
              f"| median expected / median real error | {c['expected_over_real_median_m']:.2f} x (m), "
              f"{c['expected_over_real_median_deg']:.2f} x (deg) |",
              f"| median of per-frame expected / real | {c['per_frame_ratio_median_m']:.2f} x (m), "
              f"{c['per_frame_ratio_median_deg']:.2f} x (deg) |"]
    return "\n".join(lines) + "\n"


def sparsification_figure(c: dict, out: str | Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, key, label in zip(axes, ("sparsification_median_m", "sparsification_p90_m", "sparsification_median_deg"),
                              ("median position error (m)", "p90 position error (m)", "median rotation error (deg)")):
        s = c[key]
        x = 100 * np.array(s["fractions"])
        ax.plot(x, s["score"], "o-", color="tab:red", label="most confident first (score)")
        ax.plot(x, s["oracle"], "s--", color="black", label="oracle (truly best first)")
        ax.set_xlabel("frames kept (%)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def write(c: dict, out: Path, description: str) -> None:
    (out / "confidence.json").write_text(json.dumps(c, indent=2) + "\n")
    (out / "confidence.md").write_text(confidence_markdown(c, description))
    sparsification_figure(c, out / "sparsification.png", f"Sparsification: {description}")
