"""RobotCar: the reader against the SDK's own numbers on a synthetic drive in the real
layout, MapNet's compatibility mode, the splits, preprocessing, and bad downloads.

The golden values in data/robotcar_sdk_golden.json were computed once, outside this
repository, by the RobotCar SDK fork MapNet links (interpolate_ins_poses, as written
and with its fraction's division made a floor division as Python 2 made it, paired
as MapNet's loader pairs them), by colour-demosaicing through the upstream SDK's
image loader, and by its camera model's undistortion; the provenance string in the
file names the commits. No SDK code is here.
"""

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from effloc.data import DatasetError, read_dataset
from effloc.data import bayer, robotcar
from effloc.data.cache import ImageCache, decode_rgb, resize_shorter_side
from effloc.data.robotcar_sample import DRIVES, write_sample
from effloc.paper import TABLE_I, comparison_markdown
from effloc.pose import rotation_error_deg

GOLDEN = json.loads((Path(__file__).parent / "data" / "robotcar_sdk_golden.json").read_text())
MODELS = Path(__file__).resolve().parents[1]
LOOP1, LOOP2 = robotcar.SPLITS["loop"].test["LOOP1"], robotcar.SPLITS["loop"].test["LOOP2"]


@pytest.fixture(scope="module")
def sample(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("robotcar")
    write_sample(root)
    return root


@pytest.fixture
def copy(sample, tmp_path) -> Path:
    """A private copy to break."""
    shutil.copytree(sample, tmp_path / "rc")
    return tmp_path / "rc"


def by_drive(scene):
    out = {}
    for f in scene.train + scene.test:
        out.setdefault(f.sequence, []).append(f)
    return out


def rotation_angle_deg(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    return rotation_error_deg(torch.from_numpy(np.asarray(q1, np.float64)),
                              torch.from_numpy(np.asarray(q2, np.float64))).numpy()


def test_the_sample_is_the_one_the_golden_values_were_computed_on(sample):
    for drive, gold in GOLDEN["drives"].items():
        assert hashlib.sha256((sample / drive / robotcar.INS).read_bytes()).hexdigest() == gold["ins_sha256"]
        assert hashlib.sha256((sample / drive / robotcar.TIMESTAMPS).read_bytes()).hexdigest() == \
            gold["timestamps_sha256"]


@pytest.mark.parametrize("mode", robotcar.POSE_MODES)
def test_poses_equal_the_sdks_on_the_sample(sample, mode):
    """interpolated = the SDK with true division; mapnet = floor division and MapNet's
    pairing of images with poses."""
    drives = by_drive(read_dataset("robotcar", sample, split="loop", poses=mode))
    assert sorted(drives) == sorted(GOLDEN["drives"])
    for drive, gold in GOLDEN["drives"].items():
        frames, expected = drives[drive], np.array(gold[mode])
        assert len(frames) == len(expected)
        np.testing.assert_allclose([f.position for f in frames], expected[:, :3], rtol=0, atol=1e-6)
        assert rotation_angle_deg(np.array([f.quaternion for f in frames]), expected[:, 3:]).max() < 1e-5
        assert [f.timestamp for f in frames] == gold["image_timestamps"]
        images = [int(Path(f.name).stem) for f in frames]
        assert images == (gold["mapnet_images"] if mode == "mapnet" else gold["image_timestamps"])


def test_mapnet_mode_is_off_by_what_its_two_quirks_cost(sample):
    """At ~12 m/s, holding the last 50 Hz row costs up to a fifth of a metre and pairing
    with the next image (62.5 ms later) most of a metre: the modes must differ by that."""
    exact = by_drive(read_dataset("robotcar", sample, split="loop"))
    mapnet = by_drive(read_dataset("robotcar", sample, split="loop", poses="mapnet"))
    for drive in exact:
        # The same image in both modes: mapnet frame k + 1 shows image k.
        e = np.array([f.position for f in exact[drive][:-1]])
        m = np.array([f.position for f in mapnet[drive][1:]])
        shift = np.linalg.norm(e - m, axis=1)
        assert 0.4 < np.median(shift) < 1.2, np.median(shift)


def test_bad_status_rows_are_left_out(sample):
    track = robotcar.read_ins(sample / DRIVES[0] / robotcar.INS)
    assert track.rows - len(track.timestamps) == 4
    assert np.all(np.diff(track.timestamps) > 0)


def test_euler_convention_is_the_sdks():
    rng = np.random.default_rng(1)
    for roll, pitch, yaw in rng.uniform(-3, 3, (20, 3)):
        rx = np.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
        ry = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
        rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        q = robotcar.quaternions_from_rpy(np.array([[roll, pitch, yaw]]))
        np.testing.assert_allclose(robotcar.matrices_from_quaternions(q)[0], rz @ ry @ rx, atol=1e-12)


def test_interpolation_takes_the_short_way_through_yaw_pi(tmp_path):
    track = robotcar.InsTrack(tmp_path, np.array([0, 100], dtype=np.int64), np.array([[0.0, 0, 0], [10.0, 0, 0]]),
                              np.array([[0, 0, np.pi - 0.1], [0, 0, -np.pi + 0.1]]), 2)
    positions, rotations, inside = robotcar.interpolate(track, np.array([25, 50, 100, 101, -1], dtype=np.int64))
    assert inside.tolist() == [True, True, True, False, False]
    np.testing.assert_allclose(positions[:3, 0], [2.5, 5.0, 10.0])
    yaw = np.arctan2(rotations[:, 1, 0], rotations[:, 0, 0])
    np.testing.assert_allclose(np.abs(yaw[1]), np.pi, atol=1e-9)  # halfway is pi, not 0
    np.testing.assert_allclose(yaw[0], np.pi - 0.05, atol=1e-9)


def test_named_splits_and_labels(sample):
    scene = read_dataset("robotcar", sample, split="loop")
    assert scene.sequences("train") == list(robotcar.SPLITS["loop"].train)
    assert scene.sequences("test") == [LOOP1, LOOP2]
    assert [scene.label(s) for s in scene.sequences("test")] == ["LOOP1", "LOOP2"]
    assert scene.benchmark == "loop"
    mapnet = read_dataset("robotcar", sample, split="mapnet-loop")
    assert mapnet.sequences("test") == [LOOP1] and mapnet.benchmark == "loop"
    listed = read_dataset("robotcar", sample, train_sequences=[DRIVES[0]], test_sequences=[LOOP2])
    assert listed.sequences("train") == [DRIVES[0]] and listed.sequences("test") == [LOOP2]
    assert listed.benchmark is None


def test_mapnets_split_files_with_comments(copy):
    (copy / "train_split.txt").write_text(f"{DRIVES[1]}\n{DRIVES[0]}\n")
    (copy / "test_split.txt").write_text(f"# {LOOP2}\n{LOOP1}\n")
    scene = read_dataset("robotcar", copy)
    assert scene.sequences("train") == [DRIVES[1], DRIVES[0]] and scene.sequences("test") == [LOOP1]


def test_images_outside_the_ins_are_left_out_with_a_note(copy):
    ins = copy / LOOP1 / robotcar.INS
    lines = ins.read_text().splitlines()
    ins.write_text("\n".join(lines[:1] + lines[40:]) + "\n")  # the first 0.8 s of the INS gone
    scene = read_dataset("robotcar", copy, split="loop")
    assert len([f for f in scene.test if f.sequence == LOOP1]) < 40
    assert any(LOOP1 in n and "left out" in n for n in scene.notes)


def _break(root: Path, how: str) -> str:
    """Break one file of the copy; return what the error must name."""
    ins = root / LOOP1 / robotcar.INS
    if how == "missing drive":
        shutil.rmtree(root / LOOP2)
        return str(root / LOOP2)
    if how == "missing ins":
        ins.unlink()
        return str(ins)
    if how == "missing timestamps":
        (root / LOOP1 / robotcar.TIMESTAMPS).unlink()
        return robotcar.TIMESTAMPS
    if how == "missing image":
        image = sorted((root / LOOP1 / robotcar.RAW_IMAGES).iterdir())[5]
        image.unlink()
        return str(image)
    lines = ins.read_text().splitlines()
    if how == "header":
        lines[0] = lines[0].replace("northing", "north")
        expected = f"{ins}:1"
    elif how == "unparsable":
        fields = lines[7].split(",")
        fields[1], fields[5] = robotcar.GOOD_STATUS, "5735x12.5"  # northing
        lines[7] = ",".join(fields)
        expected = f"{ins}:8"
    elif how == "out of order":
        lines[9], lines[10] = lines[10], lines[9]
        expected = f"{ins}:"
    elif how == "no good rows":
        lines = lines[:1] + [line.replace(robotcar.GOOD_STATUS, "INS_ALIGNING") for line in lines[1:]]
        expected = str(ins)
    elif how == "short row":
        lines[12] = ",".join(lines[12].split(",")[:-2])
        expected = f"{ins}:13"
    else:
        raise AssertionError(how)
    ins.write_text("\n".join(lines) + "\n")
    return expected


@pytest.mark.parametrize("how", ["missing drive", "missing ins", "missing timestamps", "missing image", "header",
                                 "unparsable", "out of order", "no good rows", "short row"])
def test_a_broken_download_is_one_line_naming_the_file(copy, how):
    expected = _break(copy, how)
    with pytest.raises(DatasetError) as error:
        read_dataset("robotcar", copy, split="loop")
    message = str(error.value)
    assert "\n" not in message and expected in message, message


def test_split_errors(sample):
    with pytest.raises(DatasetError, match="unknown RobotCar split"):
        read_dataset("robotcar", sample, split="city")
    with pytest.raises(DatasetError, match="train_split.txt: split file missing"):
        read_dataset("robotcar", sample)
    with pytest.raises(DatasetError, match="only the robotcar format"):
        read_dataset("7scenes", sample, split="loop")


def test_demosaic_equals_the_sdks_and_clips_where_it_wraps():
    g = GOLDEN["demosaic"]
    raw = np.array(g["raw"], dtype=np.uint8)
    sdk_float, sdk_uint8 = np.array(g["sdk_float"]), np.array(g["sdk_uint8"])
    ours = bayer.demosaic_float(raw, g["pattern"])
    np.testing.assert_allclose(ours, sdk_float, atol=1e-9)
    clipped = bayer.demosaic(raw, g["pattern"])
    over = sdk_float > 255
    assert over.any() and (sdk_uint8[over] < 255).any()  # the SDK wraps these ...
    assert (clipped[over] == 255).all()  # ... we saturate them
    np.testing.assert_array_equal(clipped[~over], sdk_uint8[~over])


def test_undistortion_equals_the_sdks(tmp_path):
    g = GOLDEN["demosaic"]
    raw = np.array(g["raw"], dtype=np.uint8)
    lut = tmp_path / f"{robotcar.CAMERA_MODEL}_distortion_lut.bin"
    np.array(g["lut"], dtype=np.float64).tofile(lut)
    table = bayer.DistortionTable(lut)
    np.testing.assert_allclose(table.undistort(np.array(g["sdk_float"])), np.array(g["sdk_undistorted_float"]),
                               atol=1e-9)
    path = tmp_path / "raw.png"
    Image.fromarray(raw).save(path)
    sdk = np.array(g["sdk_undistorted_uint8"])
    over = np.array(g["sdk_undistorted_float"]) > 255
    ours = bayer.load_raw(path, g["pattern"], table)
    np.testing.assert_array_equal(ours[~over], sdk[~over])
    assert (ours[over] == 255).all()
    with pytest.raises(DatasetError, match="for 48 pixels"):
        table.undistort(np.zeros((5, 5, 3)))


def test_raw_images_are_demosaiced_when_cached(sample, tmp_path):
    scene = read_dataset("robotcar", sample, split="loop")
    frame = scene.test[3]
    assert frame.bayer == "gbrg"
    cache = ImageCache(scene.test[:5], 64, tmp_path, progress=False)
    expected = resize_shorter_side(Image.fromarray(bayer.load_raw(frame.image, "gbrg")), 64)
    np.testing.assert_array_equal(cache[3], expected)
    assert cache[3].shape == (64, 85, 3)


def test_preprocess_writes_what_the_cache_would_decode_and_resumes(copy):
    partial = copy / DRIVES[0] / (robotcar.PROCESSED_IMAGES + ".partial")
    partial.mkdir(parents=True)
    first = robotcar.read_timestamps(copy / DRIVES[0] / robotcar.TIMESTAMPS)[0]
    Image.new("RGB", (4, 4)).save(partial / f"{first}.png")  # "done" before an interruption
    run = subprocess.run([sys.executable, "-m", "effloc.data", "preprocess", str(copy), "--robotcar-split", "loop",
                          "--workers", "2", "--no-progress"], cwd=MODELS, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert not partial.exists()
    for drive in DRIVES:
        assert len(list((copy / drive / robotcar.PROCESSED_IMAGES).glob("*.png"))) == 40
    scene = read_dataset("robotcar", copy, split="loop")
    frame = scene.test[0]
    assert frame.bayer is None and robotcar.PROCESSED_IMAGES in frame.name
    raw = copy / frame.sequence / robotcar.RAW_IMAGES / Path(frame.name).name
    expected = resize_shorter_side(Image.fromarray(bayer.load_raw(raw, "gbrg")), 256)
    np.testing.assert_array_equal(np.asarray(decode_rgb(frame.image)), expected)
    again = subprocess.run([sys.executable, "-m", "effloc.data", "preprocess", str(copy), "--robotcar-split", "loop",
                            "--no-progress"], cwd=MODELS, capture_output=True, text=True)
    assert again.returncode == 0 and "already processed" in again.stderr


def test_poses_command_prints_timestamps_and_a_summary(sample, tmp_path):
    out = tmp_path / "poses.csv"
    run = subprocess.run([sys.executable, "-m", "effloc.data", "poses", "--format", "robotcar", str(sample),
                          "--robotcar-split", "loop", "--out", str(out)], cwd=MODELS, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    rows = out.read_text().splitlines()
    assert rows[0] == "sequence,timestamp,x,y,z,qw,qx,qy,qz" and len(rows) == 161
    sequence, timestamp, *values = rows[1].split(",")
    assert sequence == DRIVES[0] and int(timestamp) == GOLDEN["drives"][DRIVES[0]]["image_timestamps"][0]
    assert "test: 80 images in 2 sequences (LOOP1 " in run.stderr
    bad = subprocess.run([sys.executable, "-m", "effloc.data", "poses", "--format", "robotcar", str(sample)],
                         cwd=MODELS, capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "train_split.txt" in bad.stderr


def test_paper_table_averages_are_the_papers():
    ours = {t: (1.0, 1.0, 2.0, 2.0) for t in TABLE_I}
    table = comparison_markdown(ours)
    average = next(line for line in table.splitlines() if line.startswith("| **Average**"))
    # The paper's Average row for PoseNet+ and EffLoc (Table I).
    assert "55.61 m, 12.18° | 77.75 m, 22.95°" in average  # the paper rounds 12.18 to 12.2
    # EffLoc: the paper prints 7.40° for the mean rotation; its four rows average 7.30°.
    assert "7.85 m, 3.35° | 21.88 m, 7.30°" in average


def test_the_table_i_protocol_end_to_end(sample, tmp_path):
    """Train `tiny` for two epochs on the raw sample (not for accuracy: for the
    protocol), evaluate it on the LOOP split: Table I per trajectory, the paper's
    numbers beside ours, Figure 3 per trajectory, and effloc.paper combining results."""
    from effloc.evaluate import main as evaluate_main
    from effloc.train import main as train_main

    run = tmp_path / "run"
    code = train_main(["--format", "robotcar", "--data", str(sample), "--robotcar-split", "loop", "--out", str(run),
                       "--variant", "tiny", "--epochs", "2", "--batch-size", "16", "--img-size", "64",
                       "--cache", str(tmp_path / "cache"), "--workers", "0", "--no-progress"])
    assert code == 0
    from effloc.runtime import checkpoint_info

    assert json.loads((run / "config.json").read_text())["robotcar_split"] == "loop"
    assert checkpoint_info(run / "last.pth")["scene"] == f"{sample.name}-loop"
    out = tmp_path / "eval"
    code = evaluate_main([str(run / "last.pth"), "--format", "robotcar", "--data", str(sample), "--robotcar-split",
                          "loop", "--out", str(out), "--cache", str(tmp_path / "cache"), "--no-progress"])
    assert code == 0
    table = (out / "table.md").read_text()
    assert f"| LOOP1 ({LOOP1}) |" in table and f"| LOOP2 ({LOOP2}) |" in table
    paper = (out / "paper_table.md").read_text()
    assert "| LOOP1 | 6.91 m, 2.06° | 25.39 m, 17.49° |" in paper  # PoseNet+ as the paper prints it
    results = json.loads((out / "results.json").read_text())
    ours = results["per_sequence"][LOOP2]["effloc"]
    assert f"{ours['median_m']:.2f} m, {ours['median_deg']:.2f}° | {ours['mean_m']:.2f} m" in paper
    for name in ("trajectory.png", "trajectory-LOOP1.png", "trajectory-LOOP2.png"):
        assert (out / name).stat().st_size > 10_000
    combined = subprocess.run([sys.executable, "-m", "effloc.paper", str(out / "results.json")], cwd=MODELS,
                              capture_output=True, text=True)
    assert combined.returncode == 0 and combined.stdout.count("\n") == 5  # header, rule, 2 rows, average
