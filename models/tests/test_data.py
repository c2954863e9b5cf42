"""Dataset readers: one pose convention from every layout, and one clear line for bad data."""

import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from effloc.data import DatasetError, Frame, read_dataset, write_dataset
from effloc.data import geometry
from effloc.data.layouts import WRITABLE, layout
from effloc.data.targets import PoseStats, poses_from_output, targets
from effloc.pose import qlog

MODELS = Path(__file__).resolve().parents[1]


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return geometry.matrix_from_quaternion(q / np.linalg.norm(q))


def make_frames(fmt: str, rng, walks=(1, 2, 3), per_walk=4) -> list[Frame]:
    mod = layout(fmt)
    frames = []
    for w in walks:
        seq = mod.sequence_name(w)
        for i in range(per_walk):
            frames.append(Frame(image=Path(), name=mod.image_name(seq, i), sequence=seq,
                                rotation=random_rotation(rng), position=rng.uniform(-20, 20, 3)))
    return frames


def write(fmt: str, root: Path, seed: int = 0):
    """A dataset of `fmt` with tiny images: 2 training walks, 1 test walk."""
    rng = np.random.default_rng(seed)
    frames = make_frames(fmt, rng)
    train, test = frames[:8], frames[8:]
    for f in frames:
        (root / f.name).parent.mkdir(parents=True, exist_ok=True)
        Image.new("RGB", (8, 6), (10, 20, 30)).save(root / f.name)
    write_dataset(fmt, root, train, test)
    return train, test


def assert_same_poses(read: list[Frame], written: list[Frame]):
    assert [f.sequence for f in read] == [f.sequence for f in written]
    for r, w in zip(read, written):
        assert np.abs(r.position - w.position).max() <= 1e-6
        assert np.abs(r.rotation - w.rotation).max() <= 1e-6
        assert np.abs(r.quaternion - w.quaternion).max() <= 1e-6


@pytest.mark.parametrize("fmt", sorted(WRITABLE))
def test_every_layout_reads_back_the_poses_it_wrote(tmp_path, fmt):
    train, test = write(fmt, tmp_path)
    scene = read_dataset(fmt, tmp_path)
    assert scene.format == fmt
    assert_same_poses(scene.train, train)
    assert_same_poses(scene.test, test)
    assert [f.name for f in scene.test] == [f.name for f in test]
    assert all(f.image.is_file() for f in scene.train + scene.test)


def test_the_same_poses_come_back_identical_from_every_layout(tmp_path):
    """One set of poses written in every layout: the readers agree to 1e-6."""
    rng = np.random.default_rng(7)
    poses = [(random_rotation(rng), rng.uniform(-50, 50, 3)) for _ in range(12)]
    read = {}
    for fmt in WRITABLE:
        mod = layout(fmt)
        sequences = [mod.sequence_name(1 + i // 6) for i in range(len(poses))]
        frames = [Frame(image=Path(), name=mod.image_name(seq, i), sequence=seq, rotation=r, position=c)
                  for i, (seq, (r, c)) in enumerate(zip(sequences, poses))]
        root = tmp_path / fmt
        for f in frames:
            (root / f.name).parent.mkdir(parents=True, exist_ok=True)
            Image.new("RGB", (4, 4)).save(root / f.name)
        write_dataset(fmt, root, frames[:6], frames[6:])
        scene = read_dataset(fmt, root)
        read[fmt] = scene.train + scene.test
    for fmt, frames in read.items():
        for f, (r, c) in zip(frames, poses):
            assert np.abs(f.position - c).max() <= 1e-6, fmt
            assert np.abs(f.rotation - r).max() <= 1e-6, fmt


def test_cambridge_reads_the_nvm_convention_it_documents(tmp_path):
    """Camera centre as given; WPQR is world-to-camera, so camera-to-world is its transpose."""
    (tmp_path / "seq1").mkdir()
    Image.new("RGB", (4, 4)).save(tmp_path / "seq1/frame00001.png")
    half = math.radians(30) / 2  # 30 degrees about z, world to camera
    line = f"seq1/frame00001.png 1.5 -2.0 3.25 {math.cos(half)} 0 0 {math.sin(half)}\n"
    header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    for name in ("dataset_train.txt", "dataset_test.txt"):
        (tmp_path / name).write_text(header + line)
    frame = read_dataset("cambridge", tmp_path).train[0]
    assert np.allclose(frame.position, [1.5, -2.0, 3.25])
    # camera-to-world is the inverse rotation: -30 degrees about z
    assert np.allclose(frame.quaternion, [math.cos(half), 0, 0, -math.sin(half)])


def test_colmap_centre_is_minus_r_transpose_t(tmp_path):
    (tmp_path / "images/walk").mkdir(parents=True)
    Image.new("RGB", (4, 4)).save(tmp_path / "images/walk/a.png")
    Image.new("RGB", (4, 4)).save(tmp_path / "images/walk/b.png")
    r = geometry.matrix_from_quaternion([0.9, 0.1, -0.3, 0.2])
    q = geometry.quaternion_from_matrix(r)
    t = np.array([0.5, -1.0, 2.0])
    (tmp_path / "images.txt").write_text(
        "# comment\n"
        f"1 {' '.join(map(str, q))} {' '.join(map(str, t))} 1 walk/a.png\n"
        "10.0 20.0 -1 30.0 40.0 7\n"
        f"2 1 0 0 0 0 0 0 1 walk/b.png\n\n")
    (tmp_path / "train.txt").write_text("walk/a.png\n")
    (tmp_path / "test.txt").write_text("walk/b.png\n")
    scene = read_dataset("colmap", tmp_path)
    assert np.allclose(scene.train[0].position, -r.T @ t)
    assert np.allclose(scene.train[0].rotation, r.T)
    assert scene.train[0].sequence == "walk"
    # a split by sequence selects every image of that folder
    (tmp_path / "train.txt").write_text("walk\n")
    assert [f.name for f in read_dataset("colmap", tmp_path).train] == ["images/walk/a.png", "images/walk/b.png"]


# --- bad datasets: one clear line naming the file --------------------------------------

# (description, how to break a good dataset, what the message must name)
BAD_7SCENES = [
    ("missing split file", lambda r: (r / "TestSplit.txt").unlink(), "TestSplit.txt"),
    ("empty split", lambda r: (r / "TrainSplit.txt").write_text("\n"), "TrainSplit.txt"),
    ("split lists a missing sequence", lambda r: (r / "TrainSplit.txt").write_text("sequence9\n"), "TrainSplit.txt"),
    ("bad split line", lambda r: (r / "TrainSplit.txt").write_text("seq one\n"), "TrainSplit.txt:1"),
    ("missing pose file", lambda r: (r / "seq-01/frame-000002.pose.txt").unlink(), "frame-000002.pose.txt"),
    ("non-rigid matrix", lambda r: (r / "seq-01/frame-000001.pose.txt").write_text(
        "2 0 0 1\n0 1 0 2\n0 0 1 3\n0 0 0 1\n"), "frame-000001.pose.txt"),
    ("reflection", lambda r: (r / "seq-01/frame-000001.pose.txt").write_text(
        "-1 0 0 1\n0 1 0 2\n0 0 1 3\n0 0 0 1\n"), "frame-000001.pose.txt"),
    ("not a matrix", lambda r: (r / "seq-02/frame-000000.pose.txt").write_text("1 2 3\n"), "frame-000000.pose.txt"),
]
BAD_CAMBRIDGE = [
    ("missing split file", lambda r: (r / "dataset_train.txt").unlink(), "dataset_train.txt"),
    ("empty split", lambda r: (r / "dataset_test.txt").write_text("a\nb\n\n"), "dataset_test.txt"),
    ("missing image", lambda r: (r / "seq1/frame00003.png").unlink(), "dataset_train.txt:7"),
    ("short line", lambda r: (r / "dataset_test.txt").write_text("a\nb\n\nseq3/frame00000.png 1 2 3\n"),
     "dataset_test.txt:4"),
    ("non-unit quaternion", lambda r: (r / "dataset_test.txt").write_text(
        "a\nb\n\nseq3/frame00000.png 1 2 3 2 0 0 0\n"), "dataset_test.txt:4"),
]
BAD_COLMAP = [
    ("no model", lambda r: (r / "sparse/0/images.txt").unlink(), "no COLMAP text model"),
    ("missing split file", lambda r: (r / "test.txt").unlink(), "test.txt"),
    ("empty split", lambda r: (r / "train.txt").write_text("# nothing\n"), "train.txt"),
    ("unknown entry", lambda r: (r / "train.txt").write_text("seq9\n"), "train.txt:1"),
    ("missing image", lambda r: (r / "images/seq1/frame00000.png").unlink(), "images.txt"),
    ("bad pose line", lambda r: (r / "sparse/0/images.txt").write_text("1 0.5 x 0 0 0 0 0 1 seq1/frame00000.png\n\n"),
     "images.txt:1"),
]


@pytest.mark.parametrize("fmt,case", [("7scenes", c) for c in BAD_7SCENES] + [("cambridge", c) for c in BAD_CAMBRIDGE]
                         + [("colmap", c) for c in BAD_COLMAP], ids=lambda v: v if isinstance(v, str) else v[0])
def test_a_bad_dataset_stops_with_one_line_naming_the_file(tmp_path, fmt, case):
    _, breakage, named = case
    write(fmt, tmp_path)
    breakage(tmp_path)
    with pytest.raises(DatasetError) as err:
        read_dataset(fmt, tmp_path)
    message = str(err.value)
    assert "\n" not in message
    assert named in message


def test_the_poses_command_prints_a_csv_and_a_summary_and_fails_cleanly(tmp_path):
    train, test = write("7scenes", tmp_path / "ok")
    out = tmp_path / "poses.csv"
    run = subprocess.run([sys.executable, "-m", "effloc.data", "poses", "--format", "7scenes", str(tmp_path / "ok"),
                          "--out", str(out)], cwd=MODELS, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    rows = list(csv.DictReader(out.open()))
    assert list(rows[0]) == ["sequence", "timestamp", "x", "y", "z", "qw", "qx", "qy", "qz"]
    assert len(rows) == len(train) + len(test)
    assert float(rows[0]["x"]) == pytest.approx(train[0].position[0], abs=1e-6)
    assert "train: 8 images in 2 sequences" in run.stderr
    (tmp_path / "ok/seq-01/frame-000000.pose.txt").write_text("nonsense\n")
    bad = subprocess.run([sys.executable, "-m", "effloc.data", "poses", "--format", "7scenes", str(tmp_path / "ok")],
                         cwd=MODELS, capture_output=True, text=True)
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "frame-000000.pose.txt" in bad.stderr and "Traceback" not in bad.stderr


# --- targets ------------------------------------------------------------------------------

def test_targets_are_atloc_normalised_positions_and_log_quaternions(tmp_path):
    rng = np.random.default_rng(3)
    frames = make_frames("7scenes", rng)
    stats = PoseStats.of(frames)
    p = np.stack([f.position for f in frames])
    assert np.allclose(stats.mean, p.mean(0)) and np.allclose(stats.std, p.std(0))
    t = targets(frames, stats)
    assert t.shape == (len(frames), 6) and t.dtype == torch.float32
    assert np.allclose(t[:, :3].numpy(), (p - p.mean(0)) / p.std(0), atol=1e-5)
    q = torch.from_numpy(np.stack([f.quaternion for f in frames]))
    assert (q[:, 0] >= 0).all()
    assert torch.allclose(t[:, 3:], qlog(q).float())
    # the inverse gives the poses back
    position, quaternion = poses_from_output(t, stats)
    assert np.abs(position - p).max() < 1e-4
    assert np.abs(quaternion - q.numpy()).max() < 1e-5
    stats.save(tmp_path / "pose_stats.txt")
    again = PoseStats.load(tmp_path / "pose_stats.txt")
    assert np.allclose(again.mean, stats.mean) and np.allclose(again.std, stats.std)


def test_a_flat_axis_does_not_divide_by_zero():
    rng = np.random.default_rng(4)
    frames = [Frame(image=Path(), name=f"{i}", sequence="s", rotation=np.eye(3),
                    position=np.array([rng.uniform(), rng.uniform(), 1.5])) for i in range(5)]
    stats = PoseStats.of(frames)
    assert stats.std[2] == 1.0
    assert torch.isfinite(targets(frames, stats)).all()


def test_quaternion_and_matrix_round_trip_at_every_angle():
    rng = np.random.default_rng(5)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = -q if q[0] < 0 else q
        assert np.allclose(geometry.quaternion_from_matrix(geometry.matrix_from_quaternion(q)), q, atol=1e-12)
    # 180 degrees: w = 0, where the trace-based formula alone would divide by zero
    r = np.diag([1.0, -1.0, -1.0])
    assert np.allclose(np.abs(geometry.quaternion_from_matrix(r)), [0, 1, 0, 0])
    assert geometry.rigidity_problem(r) is None
    assert "orthonormal" in geometry.rigidity_problem(r * 1.01)
