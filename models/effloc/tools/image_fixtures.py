"""Regenerate the Rust tests' fixtures for the images people really send, with their
golden outputs through the PyPI Pillow + torchvision reference and the tiny fixture
model (tests/fixtures/tiny.onnx, seed 0):

    python -m effloc.tools.image_fixtures --out tests/fixtures/variants

CMYK, progressive and arithmetic-coded JPEGs (the last made with libjpeg-turbo's
jpegtran), trailing bytes after the image, an EXIF-rotated JPEG (golden both as
Pillow opens it, orientation ignored, and after ImageOps.exif_transpose), RGBA,
grey+alpha, grey, paletted and transparent-paletted PNGs, and 16-bit PNGs. For
16-bit PNGs the reference is the image scaled to 8 bits, round(v * 255 / 65535):
Pillow 13 clips 16-bit values to 255 when it converts them to RGB, which would make
every real 16-bit frame white; the service scales instead, on purpose.
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageOps

from ..runtime import read_metadata
from .fixtures import reference_transform, synthetic_scene, write_golden
from ..model import random_model
from ..pose import decode_output

SIZE = (400, 300)
TRAILING = b"\x00\xff\x00 trailing bytes after the image " * 64


def png_16bit(pixels: np.ndarray) -> bytes:
    """A 16-bit PNG (grey if 2-D, RGB if 3 channels) written by hand: Pillow cannot save 16-bit RGB."""
    height, width = pixels.shape[:2]
    colour_type = 0 if pixels.ndim == 2 else 2
    rows = pixels.astype(">u2").reshape(height, -1)
    raw = b"".join(b"\x00" + row.tobytes() for row in rows)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 16, colour_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")


def to_8bit(pixels: np.ndarray) -> Image.Image:
    scaled = ((pixels.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    return Image.fromarray(scaled)


def write_variants(out: Path, base: Image.Image) -> dict[str, Image.Image | None]:
    """Writes every variant; returns, per file, the reference image where it is not
    simply what Pillow opens (None: open the file)."""
    special: dict[str, Image.Image | None] = {}

    def save(name: str, image: Image.Image, **options) -> None:
        image.save(out / name, **options)
        special[name] = None

    jpeg = io.BytesIO()
    base.save(jpeg, "JPEG", quality=90)
    save("cmyk.jpg", base.convert("CMYK"), format="JPEG", quality=90)
    save("progressive.jpg", base, format="JPEG", quality=90, progressive=True)
    (out / "baseline.jpg").write_bytes(jpeg.getvalue())
    jpegtran = shutil.which("jpegtran")
    if jpegtran is None:
        raise SystemExit("jpegtran not found: apt-get install libjpeg-turbo-progs (arithmetic-coded JPEG)")
    arithmetic = subprocess.run([jpegtran, "-arithmetic", str(out / "baseline.jpg")], check=True,
                                capture_output=True).stdout
    (out / "baseline.jpg").unlink()
    (out / "arithmetic.jpg").write_bytes(arithmetic)
    special["arithmetic.jpg"] = None
    (out / "trailing.jpg").write_bytes(jpeg.getvalue() + TRAILING)
    special["trailing.jpg"] = None
    exif = Image.Exif()
    exif[0x0112] = 6  # orientation: rotate 90 degrees clockwise to view
    save("exif_rotated.jpg", base, format="JPEG", quality=90, exif=exif.tobytes())

    rgba = base.copy()
    rgba.putalpha(Image.linear_gradient("L").resize(SIZE))
    save("rgba.png", rgba)
    save("grey_alpha.png", base.convert("LA"))
    save("grey.png", base.convert("L"))
    save("palette.png", base.quantize(256))
    transparent = base.quantize(64)
    save("palette_transparent.png", transparent, transparency=0)
    png = io.BytesIO()
    base.save(png, "PNG")
    (out / "trailing.png").write_bytes(png.getvalue() + TRAILING)
    special["trailing.png"] = None

    rng = np.random.default_rng(7)
    wide = np.asarray(base).astype(np.uint32) * 257 + rng.integers(0, 257, (*base.size[::-1], 3))
    wide = wide.clip(0, 65535).astype(np.uint16)
    (out / "rgb16.png").write_bytes(png_16bit(wide))
    special["rgb16.png"] = to_8bit(wide)
    grey = wide[..., 1]
    (out / "grey16.png").write_bytes(png_16bit(grey))
    special["grey16.png"] = to_8bit(grey).convert("RGB")
    return special


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m effloc.tools.image_fixtures", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("tests/fixtures/variants"))
    parser.add_argument("--model", type=Path, default=Path("tests/fixtures/tiny.onnx"))
    parser.add_argument("--seed", type=int, default=0, help="the tiny model's seed (tests/fixtures/tiny.onnx: 0)")
    args = parser.parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    meta = read_metadata(args.model)
    model = random_model("tiny", args.seed)
    t_mean = torch.tensor(json.loads(meta["effloc.translation_mean"]))
    t_std = torch.tensor(json.loads(meta["effloc.translation_std"]))
    transform = reference_transform(meta)

    def golden(image: Image.Image) -> dict:
        with torch.no_grad():
            raw = model(transform(image.convert("RGB")).unsqueeze(0))
        position, orientation = decode_output(raw, t_mean, t_std)
        return {
            "output": [float(v) for v in raw[0]],
            "position": [float(v) for v in position[0]],
            "orientation": dict(zip("wxyz", (float(v) for v in orientation[0]))),
        }

    frames = []
    for name, reference in write_variants(out, synthetic_scene(SIZE, 11)).items():
        with Image.open(out / name) as opened:
            opened.load()
            entry = {"file": name, "mode": opened.mode, **golden(reference if reference is not None else opened)}
            if name == "exif_rotated.jpg":
                entry["exif_applied"] = golden(ImageOps.exif_transpose(opened))
        frames.append(entry)
    write_golden(out / "golden.json", args.model.name, "python -m effloc.tools.image_fixtures", frames)
    print(f"wrote {len(frames)} images and golden.json to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
