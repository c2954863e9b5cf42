"""Export EffLoc to a self-describing ONNX file (plus safetensors for the candle reference).

    python -m effloc.export --variant effloc [--checkpoint ckpt.pt] [--pose-stats FILE]
                            [--scene NAME] --out models/effloc.onnx
    python -m effloc.export --checkpoint runs/room/last.pth --precision int8 \
                            --calibration data/room --format 7scenes --out effloc-int8.onnx
    python -m effloc.export --checkpoint runs/room/last.pth --data data/room --format 7scenes \
                            --out effloc.onnx          # with the scene index: a confidence per pose

Everything the service needs to use the model correctly travels in the file's
metadata_props (keys `effloc.*`, see METADATA_KEYS): input size, resize and crop,
channel mean/std, translation mean/std, scene, output layout and provenance.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import onnx
import timm
import torch
from safetensors.torch import save_file

from .baselines import BASELINES
from .data.frame import DatasetError
from .data.layouts import FORMATS, add_dataset_options, dataset_options, read_dataset
from .index import build_index, print_report
from .model import all_variants, build_model, network_label, random_model
from .pose import load_pose_stats
from .quantize import DEFAULT_KEEP_FP32, calibration_batches, quantize_int8
from .runtime import PAPER_MEAN, PAPER_STD, load_checkpoint, read_checkpoint

FORMAT_VERSION = "1"
OUTPUT_LAYOUT = "t_norm_x,t_norm_y,t_norm_z,log_q_x,log_q_y,log_q_z"

METADATA_KEYS = (
    "effloc.format_version", "effloc.name", "effloc.variant", "effloc.input_size",
    "effloc.resize", "effloc.crop", "effloc.interpolation", "effloc.mean", "effloc.std",
    "effloc.translation_mean", "effloc.translation_std", "effloc.scene",
    "effloc.output_layout", "effloc.trained", "effloc.seed", "effloc.exporter",
    "effloc.torch_version", "effloc.timm_version", "effloc.onnx_version", "effloc.precision",
)


def build_metadata(*, name: str, variant: str, img_size: int, resize: int, mean, std,
                   t_mean, t_std, scene: str, trained: bool, seed: int | None, exporter: str) -> dict[str, str]:
    meta = {
        "effloc.format_version": FORMAT_VERSION,
        "effloc.name": name,
        "effloc.variant": variant,
        "effloc.input_size": str(img_size),
        "effloc.resize": str(resize),
        "effloc.crop": str(img_size),
        "effloc.interpolation": "bilinear",
        "effloc.mean": json.dumps([float(x) for x in mean]),
        "effloc.std": json.dumps([float(x) for x in std]),
        "effloc.translation_mean": json.dumps([float(x) for x in t_mean]),
        "effloc.translation_std": json.dumps([float(x) for x in t_std]),
        "effloc.scene": scene,
        "effloc.output_layout": OUTPUT_LAYOUT,
        "effloc.trained": "true" if trained else "false",
        "effloc.seed": "" if seed is None else str(seed),
        "effloc.exporter": exporter,
        "effloc.torch_version": torch.__version__,
        "effloc.timm_version": timm.__version__,
        "effloc.onnx_version": onnx.__version__,
        "effloc.precision": "fp32",
    }
    assert tuple(meta) == METADATA_KEYS
    return meta


def timm_state_dict(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Backbone tensors under timm's own names, the regressor under `pose.*`."""
    tensors = {k: v for k, v in model.backbone.state_dict().items() if not k.endswith("num_batches_tracked")}
    tensors.update({f"pose.{k}": v for k, v in model.pose.state_dict().items()})
    return {k: v.detach().contiguous().float() for k, v in tensors.items()}


def export_onnx(model: torch.nn.Module, out: Path, exporter: str = "legacy") -> None:
    model.eval()
    # A batch of 2: the dynamo exporter silently fixes the batch axis at 1 otherwise.
    example = torch.zeros(2, 3, model.img_size, model.img_size)
    if exporter == "legacy":
        torch.onnx.export(model, (example,), str(out), input_names=["image"], output_names=["pose"],
                          dynamic_axes={"image": {0: "batch"}, "pose": {0: "batch"}},
                          opset_version=17, dynamo=False)
    elif exporter == "dynamo":
        batch = torch.export.Dim("batch", min=1, max=1024)
        program = torch.onnx.export(model, (example,), input_names=["image"], output_names=["pose"],
                                    dynamic_shapes={"image": {0: batch}}, dynamo=True)
        program.save(str(out))
    else:
        raise ValueError(f"unknown exporter {exporter!r}")


def export(*, variant: str | None, out: Path, checkpoint: str | None = None, pose_stats: str | None = None,
           scene: str | None = None, name: str | None = None, img_size: int = 256, resize: int | None = None,
           seed: int = 0, exporter: str = "legacy",
           translation_stats: tuple[list[float], list[float]] | None = None) -> dict[str, str]:
    """Write `out` (ONNX) and `out` with suffix .safetensors; return the metadata written."""
    trained = checkpoint is not None
    read = read_checkpoint(checkpoint) if trained else None
    info = read.info if read else {}
    # A checkpoint of effloc.train knows its variant, input size, statistics and scene.
    if info.get("variant") and variant and variant != info["variant"]:
        raise SystemExit(f"{checkpoint}: the checkpoint is {network_label(info['variant'])} '{info['variant']}', not '{variant}'")
    variant = variant or info.get("variant") or "effloc"
    img_size = int(info.get("img_size", img_size))
    resize = resize or info.get("resize")
    if translation_stats is None and pose_stats is None and "pose_stats" in info:
        translation_stats = (info["pose_stats"]["mean"], info["pose_stats"]["std"])
    scene = scene or info.get("scene")
    if trained:
        model = build_model(variant, img_size=img_size)
        load_checkpoint(model, read)
        model.eval()
    else:
        model = random_model(variant, seed, img_size)
    if translation_stats is None:
        translation_stats = load_pose_stats(pose_stats) if pose_stats else ([0.0] * 3, [1.0] * 3)
    t_mean, t_std = translation_stats
    scene = scene or ("random" if not trained else Path(checkpoint).stem)
    name = name or f"effloc-{variant}-{scene}"

    out.parent.mkdir(parents=True, exist_ok=True)
    export_onnx(model, out, exporter)
    onnx_model = onnx.load(str(out))
    meta = build_metadata(name=name, variant=variant, img_size=img_size, resize=resize or img_size,
                          mean=PAPER_MEAN, std=PAPER_STD, t_mean=t_mean, t_std=t_std, scene=scene,
                          trained=trained, seed=None if trained else seed, exporter=f"torch.onnx {exporter}")
    del onnx_model.metadata_props[:]
    for key, value in meta.items():
        onnx_model.metadata_props.add(key=key, value=value)
    network = "EffLoc" if variant not in BASELINES else BASELINES[variant].paper
    onnx_model.doc_string = f"{network} ({variant}) camera pose regressor; see metadata_props effloc.*"
    onnx.checker.check_model(onnx_model)
    onnx.save(onnx_model, str(out))
    save_file(timm_state_dict(model), str(out.with_suffix(".safetensors")), metadata=meta)
    return meta


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m effloc.export", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", choices=all_variants(),
                        help="default: the checkpoint's (effloc.train records it), else effloc")
    parser.add_argument("--checkpoint", help="trained weights: a checkpoint of effloc.train or a state_dict; "
                        "without it a seeded random model")
    parser.add_argument("--pose-stats", help="AtLoc pose_stats.txt: translation mean (row 0) and std (row 1) "
                        "(default: the checkpoint's, else 0 / 1)")
    parser.add_argument("--scene", help="scene name recorded in the metadata (default: the checkpoint's)")
    parser.add_argument("--name", help="model name (default effloc-VARIANT-SCENE)")
    parser.add_argument("--img-size", type=int, default=256,
                        help="network input (crop) size (a checkpoint of effloc.train records its own)")
    parser.add_argument("--resize", type=int, help="shorter-side resize before the crop (default: img-size)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random model")
    parser.add_argument("--exporter", choices=["legacy", "dynamo"], default="legacy",
                        help="torch.onnx exporter: legacy (opset 17, ~7 s) or dynamo (opset 18, ~40 s)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--precision", choices=["fp32", "int8"], default="fp32",
                        help="int8: ONNX Runtime static quantization, calibrated on --calibration's training images")
    parser.add_argument("--calibration", help="int8: the dataset whose training images calibrate the ranges")
    parser.add_argument("--format", choices=sorted(FORMATS), help="int8: the calibration dataset's layout")
    parser.add_argument("--calibration-images", type=int, default=64, help="int8: how many (spread over the split)")
    parser.add_argument("--data", help="the training dataset (--format its layout): build the scene index from its "
                        "training split and calibrate the confidence on its validation split (effloc.index)")
    parser.add_argument("--keep-fp32", default=",".join(DEFAULT_KEEP_FP32),
                        help="int8: what stays float, comma-separated: depthwise (the depthwise convolutions) and "
                             "parts of node names (stages.2: the last stage; /pose: the regressor); '' for nothing "
                             "(default: %(default)s, from Table-I errors, BENCHMARKS.md)")
    add_dataset_options(parser)
    args = parser.parse_args(argv)
    if args.precision == "int8" and not (args.calibration and args.format):
        parser.error("--precision int8 needs --calibration DIR and --format")
    if args.data and not args.format:
        parser.error("--data needs --format")

    def add_index() -> int:
        if not args.data:
            return 0
        try:
            print_report(build_index(args.out, args.format, args.data, options=dataset_options(args)))
        except (DatasetError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        return 0

    started = time.perf_counter()
    if args.precision == "fp32":
        meta = export(variant=args.variant, out=args.out, checkpoint=args.checkpoint, pose_stats=args.pose_stats,
                      scene=args.scene, name=args.name, img_size=args.img_size, resize=args.resize,
                      seed=args.seed, exporter=args.exporter)
        print(f"wrote {args.out} and {args.out.with_suffix('.safetensors')} in {time.perf_counter() - started:.1f} s "
              f"(variant {meta['effloc.variant']}, trained {meta['effloc.trained']})", file=sys.stderr)
        return add_index()
    with tempfile.TemporaryDirectory() as tmp:
        fp32 = Path(tmp) / "fp32.onnx"
        meta = export(variant=args.variant, out=fp32, checkpoint=args.checkpoint, pose_stats=args.pose_stats,
                      scene=args.scene, name=args.name, img_size=args.img_size, resize=args.resize,
                      seed=args.seed, exporter=args.exporter)
        try:
            # Calibration wants the scene's images, not a validation split: none held out.
            scene = read_dataset(args.format, args.calibration, **{**dataset_options(args), "val_fraction": None})
        except DatasetError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        batches = calibration_batches(scene.train, int(meta["effloc.resize"]), int(meta["effloc.crop"]),
                                      Path(args.calibration) / ".effloc-cache", args.calibration_images,
                                      json.loads(meta["effloc.mean"]), json.loads(meta["effloc.std"]))
        args.out.parent.mkdir(parents=True, exist_ok=True)
        meta = quantize_int8(fp32, args.out, batches, keep_fp32=tuple(k for k in args.keep_fp32.split(",") if k))
    print(f"wrote {args.out} in {time.perf_counter() - started:.1f} s (int8, {meta['effloc.quantization']})",
          file=sys.stderr)
    return add_index()


if __name__ == "__main__":
    raise SystemExit(main())
