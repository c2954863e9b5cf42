"""ONNX Runtime against PyTorch on every variant, the metadata, and the random model's
sensitivity to its input (without which every parity tolerance would be vacuous)."""

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from safetensors import safe_open

from effloc.export import METADATA_KEYS, export
from effloc.runtime import read_metadata
from effloc.model import EffLoc, calibration_images, random_model

TOLERANCE = 1e-5
VARIANTS = ["tiny", "xs", "small", "effloc"]


@pytest.fixture(scope="module", params=VARIANTS)
def exported(request, tmp_path_factory):
    variant = request.param
    out = tmp_path_factory.mktemp(variant) / f"{variant}.onnx"
    meta = export(variant=variant, out=out, seed=7, scene="unit-test")
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    return variant, out, meta, session, random_model(variant, seed=7)


@pytest.mark.parametrize("batch", [1, 8])
def test_onnxruntime_matches_pytorch(exported, batch):
    variant, _, _, session, model = exported
    x = calibration_images(batch, 256, torch.Generator().manual_seed(100 + batch))
    with torch.no_grad():
        expected = model(x).numpy()
    got = session.run(["pose"], {"image": x.numpy()})[0]
    diff = float(np.abs(got - expected).max())
    print(f"{variant} batch {batch}: max |onnxruntime - torch| = {diff:.2e}")
    assert got.shape == (batch, 6)
    assert diff <= TOLERANCE


def test_every_batch_size_runs(tmp_path):
    out = tmp_path / "tiny.onnx"
    export(variant="tiny", out=out, seed=3)
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    x = calibration_images(16, 256, torch.Generator().manual_seed(5)).numpy()
    full = session.run(["pose"], {"image": x})[0]
    for n in range(1, 17):
        part = session.run(["pose"], {"image": x[:n]})[0]
        assert part.shape == (n, 6)
        assert np.abs(part - full[:n]).max() <= TOLERANCE


def test_random_model_output_depends_on_the_image(exported):
    variant, _, _, session, _ = exported
    x = calibration_images(4, 256, torch.Generator().manual_seed(11)).numpy()
    out = session.run(["pose"], {"image": x})[0]
    for i in range(4):
        for j in range(i + 1, 4):
            spread = float(np.abs(out[i] - out[j]).max())
            assert spread >= 0.05, f"{variant}: images {i} and {j} differ by only {spread:.2e}"


def test_metadata_round_trips(exported):
    variant, path, meta, session, _ = exported
    assert read_metadata(path) == meta
    assert tuple(meta) == METADATA_KEYS
    assert meta["effloc.variant"] == variant
    assert meta["effloc.trained"] == "false"
    assert meta["effloc.scene"] == "unit-test"
    assert (meta["effloc.input_size"], meta["effloc.resize"], meta["effloc.crop"]) == ("256", "256", "256")
    assert json.loads(meta["effloc.mean"]) == [0.5, 0.5, 0.5]
    assert json.loads(meta["effloc.std"]) == [0.5, 0.5, 0.5]
    # ONNX Runtime exposes the same map to the serving side
    assert dict(session.get_modelmeta().custom_metadata_map) == meta
    (inp,), (out,) = session.get_inputs(), session.get_outputs()
    assert (inp.name, inp.shape[1:], inp.type) == ("image", [3, 256, 256], "tensor(float)")
    assert (out.name, out.shape[1:], out.type) == ("pose", [6], "tensor(float)")
    assert isinstance(inp.shape[0], str) and isinstance(out.shape[0], str), "batch axis must be dynamic"


def test_safetensors_hold_timm_names_and_the_same_weights(exported):
    variant, path, meta, _, model = exported
    with safe_open(str(path.with_suffix(".safetensors")), "pt") as f:
        keys = set(f.keys())
        assert f.metadata() == meta
        assert "patch_embed.conv1.c.weight" not in keys  # timm's ConvNorm names are conv/bn
        assert "patch_embed.conv1.conv.weight" in keys
        assert "stages.0.blocks.0.mixer.m.attn.attention_biases" in keys
        assert {"pose.fc.weight", "pose.fc_xyz.weight", "pose.fc_wpqr.weight"} <= keys
        expected = {f"pose.{k}": v for k, v in model.pose.state_dict().items()}
        expected.update({k: v for k, v in model.backbone.state_dict().items() if not k.endswith("num_batches_tracked")})
        assert keys == set(expected)
        for key in ("stages.0.blocks.0.mixer.m.attn.attention_biases", "pose.fc.weight"):
            assert torch.equal(f.get_tensor(key), expected[key])


def test_translation_stats_and_checkpoint_export(tmp_path):
    model = EffLoc("tiny")
    ckpt = tmp_path / "ckpt.pt"
    torch.save({"model_state_dict": {f"module.{k}": v for k, v in model.state_dict().items()}}, ckpt)
    stats = tmp_path / "pose_stats.txt"
    stats.write_text("1.5 -2 3\n2 0.5 4\n")
    meta = export(variant="tiny", out=tmp_path / "trained.onnx", checkpoint=str(ckpt), pose_stats=str(stats),
                  scene="office")
    assert meta["effloc.trained"] == "true"
    assert json.loads(meta["effloc.translation_mean"]) == [1.5, -2.0, 3.0]
    assert json.loads(meta["effloc.translation_std"]) == [2.0, 0.5, 4.0]
    assert meta["effloc.name"] == "effloc-tiny-office"
    onnx.checker.check_model(str(tmp_path / "trained.onnx"))


def test_mismatched_checkpoint_is_refused(tmp_path):
    ckpt = tmp_path / "wrong.pt"
    torch.save(EffLoc("tiny").state_dict() | {"extra.weight": torch.zeros(1)}, ckpt)
    with pytest.raises(SystemExit, match="unexpected"):
        export(variant="tiny", out=tmp_path / "x.onnx", checkpoint=str(ckpt))


def test_regressor_dropout_is_off_in_eval_mode():
    model = random_model("tiny", seed=1)
    x = calibration_images(2, 256, torch.Generator().manual_seed(2))
    with torch.no_grad():
        assert torch.equal(model(x), model(x))
    model.train()
    with torch.no_grad():
        assert not torch.equal(model(x), model(x))
