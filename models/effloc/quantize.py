"""INT8 EffLoc: ONNX Runtime static quantization (QDQ, per-channel int8 weights,
uint8 activations, the layout its x86 VNNI / AMX integer kernels run), calibrated on
the scene's own training images through the service's exact preprocessing.

Used by `python -m effloc.export --precision int8 --calibration DIR --format F`; the
result carries the fp32 export's metadata plus `effloc.precision` = int8 and
`effloc.quantization` (what was quantized, what was kept in float, the calibration).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx

# What is quantized. Convolutions (the patch embedding and the depthwise token mixers)
# and the matrix products (attention projections, feed-forward layers, the regressor)
# are where the time goes; elementwise ops stay float.
DEFAULT_OP_TYPES = ("Conv", "MatMul", "Gemm")
# What stays float by default, from Table-I errors on the trained synthetic room
# (BENCHMARKS.md): quantizing everything costs +43% median rotation error; keeping
# the depthwise convolutions float, +12%; keeping the last stage float too, +1.4%.
DEFAULT_KEEP_FP32 = ("depthwise", "stages.2")


def calibration_batches(frames, resize: int, crop: int, cache_dir: Path, count: int, mean, std):
    """Centre crops of `count` training frames spread over the split, as [1, 3, crop, crop]."""
    import torch

    from .data.cache import ImageCache, PoseDataset

    if not frames:
        raise SystemExit("the calibration split has no images")
    picks = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    chosen = [frames[i] for i in dict.fromkeys(picks.tolist())]
    cache = ImageCache(chosen, resize, cache_dir, progress=False)
    dataset = PoseDataset(cache, torch.zeros(len(chosen), 6), crop=crop, mean=mean, std=std)
    return [dataset[i][0].unsqueeze(0).numpy() for i in range(len(dataset))]


class _Reader:
    """ONNX Runtime's CalibrationDataReader protocol over a list of batches."""

    def __init__(self, batches: list[np.ndarray]):
        self.batches = iter(batches)

    def get_next(self):
        batch = next(self.batches, None)
        return None if batch is None else {"image": batch}


def depthwise_convolutions(model: onnx.ModelProto) -> list[str]:
    """Names of the Conv nodes whose group equals their input channels."""
    shapes = {init.name: list(init.dims) for init in model.graph.initializer}
    out = []
    for node in model.graph.node:
        if node.op_type != "Conv":
            continue
        group = next((a.i for a in node.attribute if a.name == "group"), 1)
        weight = shapes.get(node.input[1])
        if group > 1 and weight is not None and weight[1] == 1:
            out.append(node.name)
    return out


def kept_nodes(model: onnx.ModelProto, keep: tuple[str, ...], op_types) -> list[str]:
    """Nodes to leave float: "depthwise" = every depthwise Conv; anything else is a part
    of node names (e.g. "stages.2", the backbone's last stage; "/pose", the regressor)."""
    names = set(depthwise_convolutions(model)) if "depthwise" in keep else set()
    parts = [k for k in keep if k != "depthwise"]
    names |= {n.name for n in model.graph.node if n.op_type in op_types and any(p in n.name for p in parts)}
    return sorted(names)


def quantize_int8(fp32: Path, out: Path, batches: list[np.ndarray], *, keep_fp32: tuple[str, ...] = DEFAULT_KEEP_FP32,
                  op_types=DEFAULT_OP_TYPES) -> dict[str, str]:
    """Quantize `fp32` into `out`; return the metadata written (fp32's + precision)."""
    import tempfile

    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    source = onnx.load(str(fp32))
    metadata = {p.key: p.value for p in source.metadata_props}
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        # Shape inference and graph optimisation first, as ORT's quantization guide asks.
        quant_pre_process(str(fp32), str(prepared), skip_symbolic_shape=True)
        excluded = kept_nodes(onnx.load(str(prepared)), tuple(keep_fp32), op_types)
        quantize_static(str(prepared), str(out), _Reader(batches), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        op_types_to_quantize=list(op_types), nodes_to_exclude=excluded,
                        calibrate_method=CalibrationMethod.MinMax)
    model = onnx.load(str(out))
    metadata["effloc.precision"] = "int8"
    metadata["effloc.quantization"] = json.dumps({
        "method": "onnxruntime quantize_static, QDQ, per-channel int8 weights, uint8 activations, MinMax",
        "op_types": list(op_types), "kept_fp32": list(keep_fp32), "float_nodes": len(excluded),
        "calibration_images": len(batches)})
    metadata["effloc.name"] = metadata["effloc.name"] + "-int8"
    del model.metadata_props[:]
    for key, value in metadata.items():
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(out))
    return metadata
