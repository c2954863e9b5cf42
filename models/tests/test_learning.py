"""End to end: render a small room, train `tiny` on it, evaluate the checkpoint and its
ONNX export, give the export its scene index, and serve it. Not timed: it asserts what
was learned, that the confidence tells the room from another room and from photos, and
that every stage agrees with the next. ~3 minutes on 2 cores."""

import csv
import json
import subprocess
import sys
import urllib.error
from pathlib import Path

import numpy as np
import pytest

from effloc.evaluate import evaluate
from effloc.export import export
from effloc.runtime import read_metadata
from effloc.index import build_index
from effloc.tools.servecheck import Service, compare
from effloc.synth import Camera, render_dataset
from effloc.train import main as train_main

ROOT = Path(__file__).resolve().parents[2]
BINARY = ROOT / "target/release/effloc"
# `tiny` (0.34 M parameters) with the defaults a user gets (`effloc` for tiny: equal
# initial weights -3 / -3, batch 32, lr 1e-3, dropout 0.5). Measured here with training
# seeds 0 / 1: 0.82 / 0.93 m against the mean pose's 1.16 m (0.71x / 0.80x), 16.6 / 17.8
# deg (0.18x / 0.20x); the test trains with seed 0. Its position plateaus near 0.7x the
# mean pose (capacity: a 64-d pooled feature), which is what it is asked.
EPOCHS = 60
TINY_RECIPE = ["--variant", "tiny"]


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    base = tmp_path_factory.mktemp("learning")
    data, run = base / "room", base / "run"
    camera = Camera(320, 240, 262.5, 262.5)
    # The validation walk calibrates the confidence; another room's walks are frames
    # that are not of the scene.
    render_dataset(data, "7scenes", train_frames=240, test_frames=60, train_walks=8, test_walks=2,
                   val_frames=40, val_walks=1, camera=camera, seed=0, progress=False)
    other = base / "other-room"
    render_dataset(other, "7scenes", train_frames=2, test_frames=40, train_walks=1, test_walks=2, camera=camera,
                   seed=7, progress=False)
    code = train_main(["--format", "7scenes", "--data", str(data), "--out", str(run), *TINY_RECIPE,
                       "--epochs", str(EPOCHS), "--val-every", "10", "--scene", "ci-room", "--workers", "0",
                       "--no-progress"])
    assert code == 0
    checkpoint = evaluate(run / "last.pth", "7scenes", data, out=run / "eval-checkpoint", progress=False)
    export(variant=None, out=run / "effloc.onnx", checkpoint=str(run / "last.pth"))
    index = build_index(run / "effloc.onnx", "7scenes", data, progress=False)
    onnx = evaluate(run / "effloc.onnx", "7scenes", data, out=run / "eval-onnx", log=run / "train_log.csv",
                    progress=False, ood=(str(other), "7scenes"))
    return {"data": data, "run": run, "checkpoint": checkpoint, "onnx": onnx, "index": index, "other": other}


def test_training_relocalizes_well_below_the_mean_pose(learned):
    overall = learned["checkpoint"]["overall"]
    effloc, mean_pose = overall["effloc"], overall["mean_pose"]
    print(f"\ntiny after {EPOCHS} epochs: {effloc['median_m']:.3f} m / {effloc['median_deg']:.2f} deg; mean pose "
          f"{mean_pose['median_m']:.3f} m / {mean_pose['median_deg']:.2f} deg; retrieval "
          f"{overall['retrieval']['median_m']:.3f} m / {overall['retrieval']['median_deg']:.2f} deg")
    # Measured here (seed 0): 0.82 m / 16.6 deg against 1.16 m / 90.8 deg (0.71x, 0.18x).
    assert effloc["median_m"] < 0.85 * mean_pose["median_m"]
    assert effloc["mean_m"] < 0.85 * mean_pose["mean_m"]
    assert effloc["median_deg"] < 0.35 * mean_pose["median_deg"]


def test_the_log_and_checkpoints_are_written(learned):
    run = learned["run"]
    rows = list(csv.DictReader((run / "train_log.csv").open()))
    assert [int(r["epoch"]) for r in rows] == list(range(1, EPOCHS + 1))
    assert float(rows[-1]["loss"]) < float(rows[0]["loss"])
    assert rows[9]["val_median_m"] and not rows[8]["val_median_m"]  # --val-every 10
    assert float(rows[-1]["lr"]) < float(rows[0]["lr"])  # cosine
    for name in ("last.pth", "best.pth", "epoch_020.pth", "epoch_060.pth", "pose_stats.txt", "config.json",
                 "summary.json"):
        assert (run / name).is_file(), name
    # tiny's defaults; validation (and best.pth) on the validation walk, not on test.
    config = json.loads((run / "config.json").read_text())
    assert (config["recipe"], config["alpha"], config["beta"], config["validate_on"]) == ("effloc", -3.0, -3.0, "val")
    assert config["weight_decay"] == 3.5e-2 and config["schedule"] == "epoch"  # the rest from the recipe


def test_the_onnx_export_evaluates_like_the_checkpoint(learned):
    def outputs(which):
        rows = list(csv.DictReader((learned["run"] / f"eval-{which}/predictions.csv").open()))
        return np.array([[float(r[f"output_{i}"]) for i in range(6)] for r in rows])

    diff = np.abs(outputs("checkpoint") - outputs("onnx")).max()
    print(f"\nmax |ONNX Runtime - PyTorch| over the test split: {diff:.2e}")
    assert diff <= 1e-4
    a, b = learned["checkpoint"]["overall"]["effloc"], learned["onnx"]["overall"]["effloc"]
    assert a["median_m"] == pytest.approx(b["median_m"], abs=1e-4)
    assert a["median_deg"] == pytest.approx(b["median_deg"], abs=1e-3)
    for name in ("table.md", "results.json", "predictions.csv", "trajectory.png", "convergence.png"):
        assert (learned["run"] / "eval-onnx" / name).is_file(), name
    assert (learned["run"] / "eval-onnx/trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_export_carries_the_scene_and_the_training_statistics(learned):
    meta = read_metadata(learned["run"] / "effloc.onnx")
    stats = np.loadtxt(learned["run"] / "pose_stats.txt")
    assert meta["effloc.trained"] == "true" and meta["effloc.scene"] == "ci-room"
    assert meta["effloc.variant"] == "tiny"
    assert np.allclose(json.loads(meta["effloc.translation_mean"]), stats[0])
    assert np.allclose(json.loads(meta["effloc.translation_std"]), stats[1])


def test_the_running_service_answers_what_the_evaluation_computed(learned):
    if not BINARY.is_file():
        pytest.fail(f"{BINARY} missing: scripts/setup.sh builds it before the tests")
    run = learned["run"]
    result = compare(BINARY, run / "effloc.onnx", run / "eval-onnx/predictions.csv", learned["data"], frames=6)
    print(f"\n{result}")
    assert result.model["trained"] is True and result.model["scene"] == "ci-room"
    assert result.max_position_diff_m <= 1e-4 and result.max_quaternion_diff <= 1e-4
    # The served confidence is the one evaluation computed.
    assert result.max_confidence_diff is not None and result.max_confidence_diff <= 1e-4
    assert result.nearest_mismatches == 0


def test_the_confidence_tells_the_scene_from_another_room_and_from_photos(learned):
    c = learned["onnx"]["confidence"]
    index = learned["index"]
    others = c["out_of_scene"]
    print(f"\nindex of {index['frames']} frames x {index['dim']} built in {index['seconds']} s; held-out median score "
          f"{c['median_score']:.3f}, in_scene {c['in_scene_true']:.2f}; " + "; ".join(
              f"{name}: AUROC {r['auroc_score']:.3f}, median score {r['median_score']:.3f}, in_scene false "
              f"{r['in_scene_false']:.2f}" for name, r in others.items()))
    assert not c["calibrated_on_reported_frames"] and c["calibrated_on"].startswith("val split")
    assert index["frames"] == 240
    photos = others["photos"]
    room = next(r for name, r in others.items() if name.startswith("other scene"))
    # Held-out frames of the room score higher than another room's frames and photos.
    # Measured with the defaults (seed 0): AUROC 0.854 against the room, 0.857 against
    # photos; in_scene true for 97 % of the held-out frames. The test's former recipe
    # (lr 3e-3, dropout 0.1, batch 16) told photos apart better (0.99) and the room
    # alike (0.84): on this small net the descriptor depends on the recipe
    # (models/RESULTS.md, "On a scene nothing was tuned on").
    for r in (room, photos):
        assert r["median_score"] < c["median_score"]
    assert room["auroc_score"] >= 0.75 and photos["auroc_score"] >= 0.8
    assert c["in_scene_true"] >= 0.75
    # Rotation errors rank with the score (negative correlation) on this net.
    assert c["spearman_score_error_deg"] < 0
    for name in ("confidence.md", "confidence.json", "sparsification.png"):
        assert (learned["run"] / "eval-onnx" / name).is_file(), name


def test_a_fleet_that_prefers_no_answer_gets_422_out_of_scene_for_a_photo(learned):
    from effloc.trust import photo_frames

    photo = photo_frames(learned["data"] / ".effloc-cache" / "photos")[0].image
    with Service(BINARY, learned["run"] / "effloc.onnx", extra_args=["--refuse-out-of-scene"]) as service:
        with pytest.raises(urllib.error.HTTPError) as refused:
            service.relocalize(photo)
        body = json.loads(refused.value.read())
        assert refused.value.code == 422 and body["error"]["code"] == "out_of_scene"
        assert body["error"]["confidence"]["in_scene"] is False
        assert body["error"]["confidence"]["score"] < 0.5
        # A frame of the room whose similarity passes the threshold is answered.
        rows = list(csv.DictReader((learned["run"] / "eval-onnx/predictions.csv").open()))
        inside = next(r for r in rows if r["in_scene"] == "true")
        answer = service.relocalize(learned["data"] / inside["image"])
        assert answer["confidence"]["in_scene"] is True


def test_resuming_repeats_an_uninterrupted_run_exactly(learned, tmp_path):
    data = learned["data"]
    common = ["--format", "7scenes", "--data", str(data), "--variant", "tiny", "--epochs", "3", "--batch-size", "32",
              "--val-every", "0", "--workers", "1", "--no-progress"]
    assert train_main([*common, "--out", str(tmp_path / "straight")]) == 0
    assert train_main([*common, "--out", str(tmp_path / "resumed"), "--stop-after", "2"]) == 0
    assert json.loads((tmp_path / "resumed/summary.json").read_text())["last_epoch"] == 2
    assert train_main([*common, "--out", str(tmp_path / "resumed"), "--resume"]) == 0
    straight = json.loads((tmp_path / "straight/summary.json").read_text())
    resumed = json.loads((tmp_path / "resumed/summary.json").read_text())
    assert resumed["final_weights_digest"] == straight["final_weights_digest"]
    rows = list(csv.DictReader((tmp_path / "resumed/train_log.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3]


def test_bad_training_input_is_one_clear_line(tmp_path):
    (tmp_path / "TrainSplit.txt").write_text("sequence1\n")
    run = subprocess.run([sys.executable, "-m", "effloc.train", "--format", "7scenes", "--data", str(tmp_path),
                          "--out", str(tmp_path / "run"), "--variant", "tiny"], cwd=ROOT / "models",
                         capture_output=True, text=True)
    assert run.returncode == 2
    assert "Traceback" not in run.stderr and "TrainSplit.txt" in run.stderr and run.stderr.count("\n") == 1
