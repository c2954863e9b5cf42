"""The refined report reads what `effloc map evaluate --csv` writes (the column names
are the Rust writer's) and computes its statistics with the confidence report's
definitions."""

import csv

import numpy as np
import pytest

from effloc import refined
from effloc.confidence import gap_closed

HEADER = ("name,tx,ty,tz,qw,qx,qy,qz,reg_tx,reg_ty,reg_tz,reg_qw,reg_qx,reg_qy,reg_qz,pose_source,reason,"
          "ans_tx,ans_ty,ans_tz,ans_qw,ans_qx,ans_qy,ans_qz,matches,inliers,reprojection_px,refine_ms,err_m,err_deg,"
          "reg_err_m,reg_err_deg,cand_err_m,cand_err_deg,similarity,in_scene,sigma_m,sigma_deg,pass_gap_m,"
          "pass_gap_deg,score,basis,expected_m,expected_deg").split(",")


def write_rows(path, n=40, seed=0):
    """Two walks; every fourth frame kept regressed (1 m off), the rest refined with
    millimetre errors that the score ranks imperfectly."""
    rng = np.random.default_rng(seed)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, HEADER)
        w.writeheader()
        for i in range(n):
            refined_here = i % 4 != 0
            truth = np.array([np.cos(i / 5), np.sin(i / 5), 0.1 * i])
            err = rng.uniform(0.001, 0.01) if refined_here else 1.0
            answered = truth + [err, 0, 0]
            regressed = truth + [0.8, 0.3, 0]
            score = (0.99 - 2 * err + rng.normal(0, 0.004)) if refined_here else 0.4
            row = {k: "0" for k in HEADER}
            row.update(name=f"seq-0{1 + i % 2}/frame-{i:06d}.color.png",
                       pose_source="refined" if refined_here else "regressed",
                       reason="" if refined_here else "few_inliers",
                       err_m=err, err_deg=0.05 if refined_here else 12.0,
                       reg_err_m=float(np.linalg.norm(regressed - truth)), reg_err_deg=12.0,
                       score=score, basis="geometry" if refined_here else "descriptor")
            for prefix, p in (("t", truth), ("reg_t", regressed), ("ans_t", answered)):
                row.update({f"{prefix}{a}": v for a, v in zip("xyz", p)})
            w.writerow(row)


def test_report_tables_and_confidence_follow_the_rows(tmp_path):
    path = tmp_path / "rows.csv"
    write_rows(path)
    rows = refined.read_rows(path)
    r = refined.report(rows)
    assert r["frames"] == 40 and r["refined_share"] == pytest.approx(0.75)
    assert set(r["sequences"]) == {"seq-01", "seq-02"}
    assert r["answered"]["within_5cm_5deg"] == pytest.approx(0.75)
    assert r["regressed"]["within_5cm_5deg"] == 0.0
    assert r["answered"]["median_m"] < 0.01 < r["regressed"]["median_m"]
    c = r["confidence"]
    assert c["geometry_based"] == 30
    assert c["gap_closed_p90_m"] == pytest.approx(gap_closed(rows["err_m"], rows["score"], 0.5, 90.0))
    # The score ranks the metre-level frames last: keeping half drops them all.
    assert c["gap_closed_p90_m"] > 0.9
    md = refined.markdown(r, "rows.csv")
    assert "| all | 40 | 75.0 % |" in md and "built on geometry" in md


def test_the_command_writes_the_report_and_its_figures(tmp_path, capsys):
    path = tmp_path / "rows.csv"
    write_rows(path)
    assert refined.main([str(path), "--out", str(tmp_path / "report")]) == 0
    for name in ("refined.md", "refined.json", "trajectory.png", "sparsification.png"):
        assert (tmp_path / "report" / name).stat().st_size > 0, name
    assert "75.0 % refined" in capsys.readouterr().out


def test_a_csv_of_something_else_is_refused_naming_what_is_missing(tmp_path):
    path = tmp_path / "other.csv"
    path.write_text("name,x,y\na,1,2\n")
    with pytest.raises(refined.ReportError, match="missing columns: tx"):
        refined.read_rows(path)
    with pytest.raises(SystemExit) as stop:
        refined.main([str(path), "--out", str(tmp_path / "r")])
    assert stop.value.code == 2
