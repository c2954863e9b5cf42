"""The reconstruction the synthetic room writes beside its COLMAP and Cambridge layouts
(points3D.txt, reconstruction.nvm), read by the real map builder (`effloc map build`,
built by scripts/setup.sh): the same frames in either layout give the same map, their
points reproject onto their observations, and a camera read wrong is refused at build
time naming the file."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from effloc.data.layouts import read_dataset
from effloc.synth import Camera, render_dataset

ROOT = Path(__file__).resolve().parents[2]
BINARY = ROOT / "target/release/effloc"
CAMERA = Camera(320, 240, 262.5, 262.5)


@pytest.fixture(scope="module")
def rooms(tmp_path_factory):
    if not BINARY.is_file():
        pytest.fail(f"{BINARY} is missing: scripts/setup.sh builds it")
    base = tmp_path_factory.mktemp("reconstruction")
    rooms = {}
    for fmt in ("cambridge", "colmap"):
        rooms[fmt] = base / fmt
        render_dataset(rooms[fmt], fmt, train_frames=24, test_frames=4, train_walks=2, test_walks=1,
                       camera=CAMERA, seed=3, progress=False)
    return rooms


def build(data: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(BINARY), "map", "build", "--data", str(data), "--geometry", "triangulate",
                           "--out", str(out)], capture_output=True, text=True, timeout=300)


def test_both_layouts_give_the_same_map_and_their_points_reproject_exactly(rooms, tmp_path):
    reports = {}
    for fmt, data in rooms.items():
        run = build(data, tmp_path / f"{fmt}.effmap")
        assert run.returncode == 0, run.stderr
        reports[fmt] = json.loads(run.stdout)
    for fmt, report in reports.items():
        check = report["reconstruction_check"]
        assert check["views_checked"] == 24 and check["observations"] > 24, (fmt, check)
        assert check["median_px"] < 0.01 and check["p90_px"] < 0.01, (fmt, check)
        k = report["intrinsics"]
        assert (k["width"], k["height"], k["fx"], k["cx"], k["cy"]) == (320, 240, 262.5, 159.5, 119.5), (fmt, k)
    assert reports["cambridge"]["reconstruction_check"]["source"].endswith("reconstruction.nvm")
    assert reports["colmap"]["reconstruction_check"]["source"].endswith("points3D.txt")
    assert reports["cambridge"]["points"] == reports["colmap"]["points"] > 0
    # Training reads the same layouts as before the reconstruction was written.
    assert len(read_dataset("cambridge", rooms["cambridge"]).train) == 24


def test_a_camera_read_wrong_is_refused_naming_the_file(rooms, tmp_path):
    # Cambridge: every focal length of the model 10 % long (a resized image's camera).
    nvm = rooms["cambridge"] / "reconstruction.nvm"
    original = nvm.read_text()
    lines = original.split("\n")
    count = int(lines[2])
    for i in range(3, 3 + count):
        fields = lines[i].split(" ")
        fields[1] = f"{float(fields[1]) * 1.1:.6f}"
        lines[i] = " ".join(fields)
    nvm.write_text("\n".join(lines))
    try:
        run = build(rooms["cambridge"], tmp_path / "wrong.effmap")
    finally:
        nvm.write_text(original)
    assert run.returncode != 0
    assert "reconstruction.nvm" in run.stderr and "px (median)" in run.stderr, run.stderr
    assert not (tmp_path / "wrong.effmap").exists()
    # COLMAP: the principal point at the image's corner instead of its centre.
    cameras = rooms["colmap"] / "sparse/0/cameras.txt"
    original = cameras.read_text()
    cameras.write_text(original.replace(" 160.0 120.0", " 0.5 0.5"))
    try:
        run = build(rooms["colmap"], tmp_path / "wrong.effmap")
    finally:
        cameras.write_text(original)
    assert run.returncode != 0 and "points3D.txt" in run.stderr, run.stderr


def test_a_distorted_cambridge_camera_is_refused_until_a_camera_is_given(rooms, tmp_path):
    nvm = rooms["cambridge"] / "reconstruction.nvm"
    original = nvm.read_text()
    lines = original.split("\n")
    for i in range(3, 3 + int(lines[2])):
        fields = lines[i].split(" ")
        fields[9] = "-0.05"  # VisualSFM's radial distortion: ~5 px at this image's corners
        lines[i] = " ".join(fields)
    nvm.write_text("\n".join(lines))
    try:
        refused = build(rooms["cambridge"], tmp_path / "distorted.effmap")
        given = subprocess.run([str(BINARY), "map", "build", "--data", str(rooms["cambridge"]), "--geometry",
                                "triangulate", "--intrinsics", "262.5,262.5,159.5,119.5", "--out",
                                str(tmp_path / "given.effmap")], capture_output=True, text=True, timeout=300)
    finally:
        nvm.write_text(original)
    assert refused.returncode != 0
    assert "radial distortion" in refused.stderr and "--intrinsics" in refused.stderr, refused.stderr
    assert given.returncode == 0, given.stderr
    report = json.loads(given.stdout)
    assert report["reconstruction_check"] is None and report["points"] > 0
