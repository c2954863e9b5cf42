"""Show that a running `effloc serve` answers what the evaluation computed.

    python -m effloc.tools.servecheck --model run/effloc.onnx --predictions run/eval-onnx/predictions.csv \
                                --data DIR --binary target/release/effloc [--frames 8]

Starts the service on the exported model (loopback, free ports), POSTs the first
--frames test images of the predictions CSV as the files they are, and compares the
served position and orientation with the evaluation's prediction for that image,
and, for a model with a scene index, the served confidence (score, expected errors,
nearest training frame) with the evaluation's. Prints the largest differences; exits 1 if one exceeds --tolerance or the service
does not say it serves a trained model.
"""

from __future__ import annotations

import argparse
import csv
import json
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CONTENT_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Service:
    """`effloc serve` on loopback for the duration of a `with` block."""

    def __init__(self, binary: str | Path, model: str | Path, ready_timeout: float = 120.0,
                 extra_args: list[str] | tuple[str, ...] = ()):
        binary = Path(binary).resolve()
        if not binary.is_file():
            raise SystemExit(f"{binary}: no effloc binary (build it with `cargo build --release`)")
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        command = [str(binary), "serve", "--model", str(Path(model).resolve()), "--addr", f"127.0.0.1:{self.port}",
                   "--grpc-addr", f"127.0.0.1:{free_port()}", "--log-format", "json", *extra_args]
        # The library the repository's setup puts in .cache/, when the binary is its build.
        ort = binary.parents[2] / ".cache/onnxruntime/libonnxruntime.so"
        if ort.is_file():
            command += ["--onnxruntime-lib", str(ort)]
        self.command, self.ready_timeout = command, ready_timeout
        self.process: subprocess.Popen | None = None

    def __enter__(self) -> "Service":
        self.process = subprocess.Popen(self.command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + self.ready_timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"effloc serve exited with {self.process.returncode}: {self.process.stderr.read()}")
            try:
                with urllib.request.urlopen(f"{self.url}/readyz", timeout=2) as r:
                    if r.status == 200:
                        return self
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                pass
            time.sleep(0.2)
        self.__exit__()
        raise RuntimeError(f"effloc serve was not ready within {self.ready_timeout} s")

    def __exit__(self, *exc) -> None:
        if self.process and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.process.kill()

    def relocalize(self, image: Path) -> dict:
        return self.relocalize_bytes(image.read_bytes(),
                                     CONTENT_TYPES.get(image.suffix.lower(), "application/octet-stream"))

    def relocalize_bytes(self, body: bytes, content_type: str) -> dict:
        request = urllib.request.Request(f"{self.url}/v1/relocalize", data=body, method="POST",
                                         headers={"Content-Type": content_type})
        with urllib.request.urlopen(request, timeout=30) as r:
            return json.loads(r.read())

    def model_info(self) -> dict:
        with urllib.request.urlopen(f"{self.url}/v1/models", timeout=10) as r:
            return json.loads(r.read())


@dataclass
class Comparison:
    frames: int
    max_position_diff_m: float
    max_quaternion_diff: float
    model: dict
    # With a scene index: the largest relative difference of score and expected
    # errors, and the frames whose nearest training frame differs; None without one.
    max_confidence_diff: float | None = None
    nearest_mismatches: int | None = None

    def __str__(self) -> str:
        m = self.model
        confidence = "" if self.max_confidence_diff is None else (
            f"; confidence: max relative |served - evaluation| = {self.max_confidence_diff:.2e}, nearest frame "
            f"differs for {self.nearest_mismatches}")
        return (f"served {self.frames} test frames: max |position - evaluation| = {self.max_position_diff_m:.2e} m, "
                f"max |quaternion - evaluation| = {self.max_quaternion_diff:.2e}{confidence}; model {m.get('name')} "
                f"(scene {m.get('scene')}, trained {str(m.get('trained')).lower()})")


def compare(binary: str | Path, model: str | Path, predictions: str | Path, data: str | Path,
            frames: int = 8) -> Comparison:
    with open(predictions, newline="") as f:
        rows = list(csv.DictReader(f))[:frames]
    if not rows:
        raise SystemExit(f"{predictions}: no predictions")
    worst_p, worst_q, served_model = 0.0, 0.0, {}
    indexed = "score" in rows[0]
    worst_c, mismatches = (0.0, 0) if indexed else (None, None)
    # Exact decoding: the evaluation's preprocessing is the reference's, bit for bit.
    with Service(binary, model, extra_args=["--jpeg-decoding", "exact"]) as service:
        for row in rows:
            answer = service.relocalize(Path(data) / row["image"])
            served_model = answer["model"]
            p = np.array(answer["position"])
            o = answer["orientation"]
            q = np.array([o["w"], o["x"], o["y"], o["z"]])
            expected_p = np.array([float(row[k]) for k in ("pred_x", "pred_y", "pred_z")])
            expected_q = np.array([float(row[k]) for k in ("pred_qw", "pred_qx", "pred_qy", "pred_qz")])
            worst_p = max(worst_p, float(np.abs(p - expected_p).max()))
            # q and -q are one rotation; both sides keep w >= 0, but be safe at w = 0.
            worst_q = max(worst_q, float(min(np.abs(q - expected_q).max(), np.abs(q + expected_q).max())))
            if indexed:
                if "confidence" not in answer:
                    raise SystemExit("the evaluation computed a confidence but the service answered none")
                c = answer["confidence"]
                # An out-of-scene frame's answer carries no expected error (its error is unknown).
                in_scene = row["in_scene"] == "true"
                if c["in_scene"] != in_scene:
                    raise SystemExit(f"{row['image']}: served in_scene {c['in_scene']}, evaluation {in_scene}")
                keys = ("score", "expected_error_m", "expected_error_deg") if in_scene else ("score",)
                served = [c["score"], *((c["expected_error"]["position_m"], c["expected_error"]["rotation_deg"])
                                        if in_scene else ())]
                expected = [float(row[k]) for k in keys]
                worst_c = max(worst_c, max(abs(a - b) / max(abs(b), 1e-3) for a, b in zip(served, expected)))
                mismatches += c["nearest"]["name"] != row["nearest_image"]
    return Comparison(len(rows), worst_p, worst_q, served_model, worst_c, mismatches)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m effloc.tools.servecheck", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="the exported .onnx")
    parser.add_argument("--predictions", required=True, help="predictions.csv of effloc.evaluate on that model")
    parser.add_argument("--data", required=True, help="the dataset folder the CSV's image paths are relative to")
    parser.add_argument("--binary", default="../target/release/effloc")
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--tolerance", type=float, default=1e-4)
    args = parser.parse_args(argv)
    result = compare(args.binary, args.model, args.predictions, args.data, args.frames)
    print(result)
    ok = (result.max_position_diff_m <= args.tolerance and result.max_quaternion_diff <= args.tolerance
          and result.model.get("trained") is True
          and (result.max_confidence_diff is None or (result.max_confidence_diff <= args.tolerance
                                                      and result.nearest_mismatches == 0)))
    if not ok:
        print(f"FAILED: differences above {args.tolerance} or the model is not reported as trained", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
