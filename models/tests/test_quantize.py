"""INT8 export: quantized (QDQ, int8 weights), calibrated on the dataset's training
images, recorded in the metadata, close to its fp32 source, and served as int8."""

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from effloc.data import read_dataset
from effloc.export import main as export_main
from effloc.runtime import read_metadata
from effloc.model import random_model
from effloc.quantize import calibration_batches
from effloc.tools.servecheck import Service
from effloc.synth import Camera, render_dataset

BINARY = Path(__file__).resolve().parents[2] / "target/release/effloc"


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    base = tmp_path_factory.mktemp("int8")
    data = base / "room"
    render_dataset(data, "7scenes", train_frames=24, test_frames=6, train_walks=2, test_walks=1,
                   camera=Camera(160, 120, 131.25, 131.25), seed=3, progress=False)
    info = {"variant": "small", "img_size": 96, "resize": 96, "scene": "int8-room",
            "pose_stats": {"mean": [4.0, 3.0, 1.5], "std": [1.0, 0.8, 0.2]}}
    # The seeded random model: its outputs follow its input (a fresh init is nearly constant).
    torch.save({"model_state_dict": random_model("small", 5, 96).state_dict(), "effloc": info}, base / "last.pth")
    fp32, int8, partly = base / "fp32.onnx", base / "int8.onnx", base / "int8-default.onnx"
    assert export_main(["--checkpoint", str(base / "last.pth"), "--out", str(fp32)]) == 0
    int8_args = ["--checkpoint", str(base / "last.pth"), "--precision", "int8", "--calibration", str(data),
                 "--format", "7scenes", "--calibration-images", "12"]
    assert export_main([*int8_args, "--keep-fp32", "", "--out", str(int8)]) == 0  # everything quantized
    assert export_main([*int8_args, "--out", str(partly)]) == 0  # the default: some layers stay float
    return data, fp32, int8, partly


def test_the_int8_file_is_quantized_and_says_so(exports):
    _, fp32, int8, partly = exports
    meta = read_metadata(int8)
    assert meta["effloc.precision"] == "int8" and read_metadata(fp32)["effloc.precision"] == "fp32"
    assert meta["effloc.translation_mean"] == read_metadata(fp32)["effloc.translation_mean"]
    assert meta["effloc.name"].endswith("-int8")
    quantization = json.loads(meta["effloc.quantization"])
    assert quantization["calibration_images"] == 12 and "Conv" in quantization["op_types"]
    assert quantization["kept_fp32"] == [] and quantization["float_nodes"] == 0
    graph = onnx.load(str(int8)).graph
    ops = {n.op_type for n in graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    int8_weights = [i for i in graph.initializer if i.data_type == onnx.TensorProto.INT8]
    assert len(int8_weights) > 20
    assert int8.stat().st_size < 0.45 * fp32.stat().st_size
    # The default keeps the depthwise convolutions and the last stage float.
    default = json.loads(read_metadata(partly)["effloc.quantization"])
    assert default["kept_fp32"] == ["depthwise", "stages.2"] and default["float_nodes"] > 10
    assert int8.stat().st_size < partly.stat().st_size < fp32.stat().st_size


def test_int8_stays_close_to_fp32_on_the_scenes_images(exports):
    data, fp32, int8, _ = exports
    scene = read_dataset("7scenes", data)
    batches = calibration_batches(scene.test, 96, 96, data / ".effloc-cache", 6, [0.5] * 3, [0.5] * 3)
    reference = ort.InferenceSession(str(fp32), providers=["CPUExecutionProvider"])
    quantized = ort.InferenceSession(str(int8), providers=["CPUExecutionProvider"])
    a = np.concatenate([reference.run(None, {"image": b})[0] for b in batches])
    b = np.concatenate([quantized.run(None, {"image": b})[0] for b in batches])
    spread = a.std(axis=0).mean()
    assert np.abs(a - b).mean() < 0.5 * spread, (np.abs(a - b).mean(), spread)
    assert not np.array_equal(a, b)  # it really is another computation


def test_effloc_serves_the_int8_file_as_int8(exports):
    if not BINARY.is_file():
        pytest.fail(f"{BINARY} missing: scripts/setup.sh builds it before the tests")
    int8 = exports[2]
    with Service(BINARY, int8) as service:
        model = service.model_info()["models"][0]
    assert model["precision"] == "int8" and model["trained"] is True


def test_served_accuracy_compares_configurations_on_the_held_out_frames(exports, tmp_path):
    from effloc.tools.served_accuracy import main as served_accuracy

    data, fp32, int8, _ = exports
    out = tmp_path / "served.json"
    assert served_accuracy(["--format", "7scenes", "--data", str(data), "--binary", str(BINARY),
                            "--config", f"fp32={fp32} --jpeg-decoding exact", "--config", f"fp32-dct={fp32}",
                            "--config", f"int8={int8}", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["frames"] == 6 and list(result["configs"]) == ["fp32", "fp32-dct", "int8"]
    assert [c["precision"] for c in result["configs"].values()] == ["fp32", "fp32", "int8"]
    assert "change_vs_first" not in result["configs"]["fp32"]
    assert result["configs"]["int8"]["change_vs_first"]["max_m"] > 0  # int8 answers differ from fp32
    assert result["configs"]["fp32"]["flags"] == ["--jpeg-decoding", "exact"]
    assert result["configs"]["fp32-dct"]["flags"] == []
    for config in result["configs"].values():
        assert all(np.isfinite(v) for v in config["errors"].values())
