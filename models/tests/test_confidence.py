"""The scene index and the confidence score: quantisation, search, calibration, the
ranking measures, the index inside an ONNX file, and the descriptor output."""

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from effloc.confidence import (KEEP_IN_SCENE, SceneIndex, assess, auroc, calibrate, code_norms, gap_closed, gather,
                               quantize, sparsification, spearman)
from effloc.index import DESCRIPTOR_OUTPUT, with_descriptor_output

FIXTURES = Path(__file__).resolve().parents[2] / "tests/fixtures"


def test_quantize_rounds_half_to_even_with_one_scale_per_row():
    codes = quantize(np.array([[1.0, 0.5, -1.0, 0.25], [0.0, 0.0, 0.0, 0.0]], np.float32))
    # 0.5 * 127 = 63.5 -> 64 (even), 0.25 * 127 = 31.75 -> 32: the Rust test pins the same values.
    assert codes.tolist() == [[127, 64, -127, 32], [0, 0, 0, 0]]
    # The codes' direction does not depend on the row's scale.
    assert (quantize(np.array([[3.0, 1.5, -3.0, 0.75]], np.float32)) == codes[:1]).all()


def _index(n=50, d=16, seed=0, extent=5.0):
    rng = np.random.default_rng(seed)
    desc = rng.normal(size=(n, d)).astype(np.float32)
    pos = rng.uniform(0, extent, size=(n, 3))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, :1] < 0, -1, 1)
    return SceneIndex.build(desc, pos, q, [f"f{i}" for i in range(n)]), desc, pos, q


def test_nearest_finds_a_training_frame_itself_and_orders_by_similarity():
    index, desc, _, _ = _index()
    neighbours, sims = index.nearest(desc[[3, 7]], k=4)
    assert neighbours[:, 0].tolist() == [3, 7]
    assert np.allclose(sims[:, 0], 1.0)
    assert (np.diff(sims, axis=1) <= 0).all()
    assert np.allclose(index.norms, code_norms(index.codes))


def test_equal_similarities_keep_the_lower_frame_first():
    codes = np.array([[0, 100, 0], [100, 0, 0], [100, 0, 0], [70, 70, 0]], np.int8)
    index = SceneIndex(codes, np.zeros((4, 3), np.float32), np.tile([1, 0, 0, 0], (4, 1)).astype(np.float32),
                       ["a", "b", "c", "d"])
    neighbours, _ = index.nearest(np.array([[1.0, 0.1, 0.0]], np.float32), k=3)
    assert neighbours[0].tolist() == [1, 2, 3]  # as the Rust unit test of the same index


def test_calibration_keeps_95_percent_and_scores_disagreement_lower():
    # Training frames close together: the agreement is then the regressed pose's shift.
    index, desc, pos, q = _index(200, extent=0.1)
    rng = np.random.default_rng(1)
    held = desc[:100] + rng.normal(scale=0.3, size=(100, 16)).astype(np.float32)
    shift = rng.uniform(0, 1.5, size=100)
    pred = pos[:100] + shift[:, None] * np.array([1.0, 0, 0])
    err_m = shift + 0.05
    err_deg = rng.uniform(2, 10, size=100)
    ev = gather(index, held, pred, q[:100])
    index.calibration = calibrate(ev, err_m, err_deg, "test split (synthetic), 100 frames")
    c = assess(index, held, pred, q[:100])
    assert c.in_scene.mean() == pytest.approx(KEEP_IN_SCENE, abs=0.011)
    assert spearman(c.score, err_m) < -0.3
    assert ((c.score >= 0) & (c.score <= 1)).all() and (c.expected_deg <= 180).all()
    # Round trip through the model's metadata.
    again = SceneIndex.from_metadata(index.to_metadata())
    assert again.calibration == index.calibration and again.names == index.names
    assert np.array_equal(again.codes, index.codes)
    assert np.allclose(assess(again, held, pred, q[:100]).score, c.score)


def test_a_calibration_needs_enough_frames():
    index, desc, pos, q = _index()
    with pytest.raises(ValueError, match="at least 8"):
        calibrate(gather(index, desc[:3], pos[:3], q[:3]), np.ones(3), np.ones(3), "x")


def test_ranking_measures_on_known_cases():
    assert auroc(np.array([3.0, 4.0]), np.array([1.0, 2.0])) == 1.0
    assert auroc(np.array([1.0]), np.array([1.0])) == 0.5
    assert spearman(np.arange(10), np.arange(10) ** 3) == pytest.approx(1.0)
    assert spearman(np.arange(10), -np.arange(10)) == pytest.approx(-1.0)
    errors = np.arange(1.0, 11.0)
    perfect = -errors  # most confident = smallest error
    assert gap_closed(errors, perfect, 0.5, 90) == pytest.approx(1.0)
    curve = sparsification(errors, perfect, np.array([0.5, 1.0]))
    assert curve["score"] == curve["oracle"] == [3.0, 5.5]


def test_the_descriptor_output_is_the_pooled_stage_feature(tmp_path):
    model, width = with_descriptor_output(onnx.load(str(FIXTURES / "tiny.onnx")))
    assert width == 48  # tiny's second stage
    again, same = with_descriptor_output(model)  # idempotent
    assert same == width and [o.name for o in again.graph.output].count(DESCRIPTOR_OUTPUT) == 1
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).uniform(-1, 1, size=(2, 3, 256, 256)).astype(np.float32)
    pose, descriptor = session.run(["pose", DESCRIPTOR_OUTPUT], {"image": x})
    plain = ort.InferenceSession(str(FIXTURES / "tiny.onnx"), providers=["CPUExecutionProvider"])
    assert np.allclose(pose, plain.run(["pose"], {"image": x})[0], atol=1e-6)  # the pose is unchanged
    assert descriptor.shape == (2, 48) and not np.allclose(descriptor[0], descriptor[1])
