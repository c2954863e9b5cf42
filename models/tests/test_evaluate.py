"""Evaluation: the baselines, Table I, and preprocessing that is the service's."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from effloc.data import Frame
from effloc.data.cache import ImageCache, PoseDataset
from effloc.data.geometry import matrix_from_quaternion, mean_quaternion
from effloc.evaluate import mean_pose_baseline, retrieval_baseline, table_markdown
from effloc.runtime import pose_errors, summarize
from effloc.tools.fixtures import reference_tensor

FIXTURES = Path(__file__).resolve().parents[2] / "tests/fixtures"


def frames_with_images(root: Path, n: int, seed: int, size=(320, 240)) -> list[Frame]:
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        path = root / f"{seed}_{i}.png"
        Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(path)
        q = rng.normal(size=4)
        frames.append(Frame(image=path, name=path.name, sequence=f"s{i % 2}", rotation=matrix_from_quaternion(q),
                            position=rng.uniform(-5, 5, 3)))
    return frames


def test_the_mean_pose_baseline_is_the_mean_position_and_the_chordal_mean_rotation():
    half = math.radians(20) / 2
    rotations = [matrix_from_quaternion([math.cos(s * half), 0, 0, math.sin(s * half)]) for s in (-1, 1)]
    train = [Frame(Path(), "a", "s", rotations[0], np.array([0.0, 0, 0])),
             Frame(Path(), "b", "s", rotations[1], np.array([2.0, 4, 6]))]
    positions, quaternions = mean_pose_baseline(train, 3)
    assert positions.shape == (3, 3) and np.allclose(positions[0], [1, 2, 3])
    assert np.allclose(quaternions[0], [1, 0, 0, 0], atol=1e-12)
    # sign-blind: -q is the same rotation and must not cancel q out
    assert np.allclose(mean_quaternion(np.array([[0.0, 1, 0, 0], [0.0, -1, 0, 0]])), [0, 1, 0, 0])
    err_m, err_deg = pose_errors(positions[:2], quaternions[:2], train)
    assert np.allclose(err_m, math.sqrt(14)) and np.allclose(err_deg, 20.0)


def test_retrieval_answers_with_the_pose_of_the_most_similar_training_image(tmp_path):
    train = frames_with_images(tmp_path, 12, seed=1)
    # test images: training images 3, 7, 10 with a little noise
    rng = np.random.default_rng(9)
    test = []
    for k in (3, 7, 10):
        img = np.asarray(Image.open(train[k].image)).astype(int) + rng.integers(-6, 7, (240, 320, 3))
        path = tmp_path / f"test_{k}.png"
        Image.fromarray(img.clip(0, 255).astype(np.uint8)).save(path)
        test.append(Frame(path, path.name, "t", train[k].rotation, train[k].position + 0.25))
    train_cache = ImageCache(train, 256, tmp_path / "cache", progress=False)
    test_cache = ImageCache(test, 256, tmp_path / "cache", progress=False)
    positions, quaternions, nearest = retrieval_baseline(train_cache, test_cache, 256)
    assert list(nearest) == [3, 7, 10]
    err_m, err_deg = pose_errors(positions, quaternions, test)
    assert np.allclose(err_m, 0.25 * math.sqrt(3)) and np.allclose(err_deg, 0.0, atol=1e-5)


def test_the_table_has_table_i_layout():
    stats = summarize(np.array([1.0, 2.0, 9.0]), np.array([3.0, 4.0, 5.0]))
    assert stats == {"median_m": 2.0, "mean_m": 4.0, "median_deg": 4.0, "mean_deg": 4.0, "frames": 3}
    row = {k: stats for k in ("mean_pose", "retrieval", "effloc")}
    table = table_markdown({"per_sequence": {"seq-05": row, "seq-06": row}, "average": row, "overall": row,
                            "frames": 3})
    lines = table.strip().splitlines()
    assert lines[0].startswith("| Sequence | Mean training pose median | Mean training pose mean | NN retrieval")
    assert [l.split("|")[1].strip() for l in lines[2:]] == ["seq-05", "seq-06", "Average", "**All 3 frames**"]
    assert "2.00 m, 4.00°" in lines[2] and "4.00 m, 4.00°" in lines[2]


@pytest.mark.parametrize("name", ["street_640x480_q90.jpg", "plaza_1280x960_q75.jpg", "portrait_480x640_q90.jpg",
                                  "corridor_800x600.png"])
def test_evaluation_crops_are_bit_exact_with_the_reference_the_service_matches(tmp_path, name):
    meta = {"effloc.resize": "256", "effloc.crop": "256", "effloc.mean": "[0.5, 0.5, 0.5]",
            "effloc.std": "[0.5, 0.5, 0.5]"}
    frame = Frame(FIXTURES / name, name, "s", np.eye(3), np.zeros(3))
    cache = ImageCache([frame], 256, tmp_path, progress=False)
    dataset = PoseDataset(cache, torch.zeros(1, 6), crop=256)
    x, _ = dataset[0]
    assert torch.equal(x, reference_tensor(FIXTURES / name, meta))


def test_training_crops_lie_within_the_shift_asked_for_and_shift_zero_is_the_served_crop(tmp_path):
    name = "street_640x480_q90.jpg"  # 341 x 256 once resized: the free crop moves 0..85 px sideways
    frame = Frame(FIXTURES / name, name, "s", np.eye(3), np.zeros(3))
    cache = ImageCache([frame], 256, tmp_path, progress=False)
    served, _ = PoseDataset(cache, torch.zeros(1, 6), crop=256)[0]
    pixels = torch.from_numpy(np.array(cache[0])).permute(2, 0, 1).float() / 255.0
    width = pixels.shape[2]
    centre = int(round((width - 256) / 2))

    def lefts(max_shift) -> set[int]:
        """Where 200 training crops began, found by matching their pixels."""
        dataset = PoseDataset(cache, torch.zeros(1, 6), crop=256, train=True, max_shift=max_shift)
        torch.manual_seed(0)
        found = set()
        for _ in range(200):
            x = dataset[0][0] * 0.5 + 0.5
            # One row tells where the crop began; the whole crop must then match there.
            left = next(l for l in range(width - 256 + 1) if torch.allclose(x[:, 128], pixels[:, 128, l:l + 256],
                                                                             atol=1e-6))
            assert torch.allclose(x, pixels[:, :, left:left + 256], atol=1e-6)
            found.add(left)
        return found

    near = set(range(centre - 8, centre + 9))
    assert lefts(None) - near, "a free crop should leave the centre's 8 px"
    assert lefts(8) <= near and len(lefts(8)) > 5
    assert lefts(0) == {centre}
    assert torch.equal(PoseDataset(cache, torch.zeros(1, 6), crop=256, train=True, max_shift=0)[0][0], served)
    with pytest.raises(ValueError, match="max_shift"):
        PoseDataset(cache, torch.zeros(1, 6), crop=256, train=True, max_shift=-1)
