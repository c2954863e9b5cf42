"""The Python peer: EffLoc served the way a competent Python engineer would.

FastAPI + uvicorn + ONNX Runtime + Pillow, the same model file and the same
preprocessing (read from the model's metadata), inference off the event loop in
the thread pool. Best configuration measured here: 2 uvicorn workers of 1 ONNX
Runtime thread each, spinning off, and Pillow's JPEG draft mode (DCT scaling).

    PEER_MODEL=models/effloc.onnx .venv-peer/bin/uvicorn --app-dir bench/peer app:app --workers 2
"""

import io
import json
import math
import os

import numpy as np
import onnxruntime as ort
from fastapi import FastAPI, HTTPException, Request
from PIL import Image
from starlette.concurrency import run_in_threadpool

MODEL = os.environ.get("PEER_MODEL", "models/effloc.onnx")
THREADS = int(os.environ.get("PEER_THREADS", "1"))
DRAFT = os.environ.get("PEER_DRAFT", "1") == "1"

options = ort.SessionOptions()
options.intra_op_num_threads = THREADS
options.inter_op_num_threads = 1
options.add_session_config_entry("session.intra_op.allow_spinning", "0")
session = ort.InferenceSession(MODEL, options, providers=["CPUExecutionProvider"])
meta = session.get_modelmeta().custom_metadata_map
RESIZE, CROP = int(meta["effloc.resize"]), int(meta["effloc.crop"])
MEAN = np.array(json.loads(meta["effloc.mean"]), np.float32).reshape(3, 1, 1)
STD = np.array(json.loads(meta["effloc.std"]), np.float32).reshape(3, 1, 1)
T_MEAN = np.array(json.loads(meta["effloc.translation_mean"]))
T_STD = np.array(json.loads(meta["effloc.translation_std"]))

app = FastAPI()


def preprocess(data: bytes) -> np.ndarray:
    img = Image.open(io.BytesIO(data))
    if DRAFT and img.format == "JPEG":
        w, h = img.size
        short = min(w, h)
        img.draft("RGB", (math.ceil(w * RESIZE / short), math.ceil(h * RESIZE / short)))
    img = img.convert("RGB")
    w, h = img.size
    if w <= h:
        size = (RESIZE, int(RESIZE * h / w))
    else:
        size = (int(RESIZE * w / h), RESIZE)
    img = img.resize(size, Image.BILINEAR)
    left, top = int(round((size[0] - CROP) / 2.0)), int(round((size[1] - CROP) / 2.0))
    img = img.crop((left, top, left + CROP, top + CROP))
    x = np.asarray(img, np.float32).transpose(2, 0, 1) / 255.0
    return ((x - MEAN) / STD)[None]


def relocalize_bytes(data: bytes) -> dict:
    out = session.run(["pose"], {"image": preprocess(data)})[0][0].astype(np.float64)
    position = out[:3] * T_STD + T_MEAN
    log_q = out[3:]
    n = np.linalg.norm(log_q)
    q = np.concatenate([[np.cos(n)], np.sinc(n / np.pi) * log_q])
    if q[0] < 0:
        q = -q
    return {"position": position.tolist(), "orientation": dict(zip("wxyz", q.tolist())), "log_quaternion": log_q.tolist()}


@app.post("/v1/relocalize")
async def relocalize(request: Request) -> dict:
    data = await request.body()
    if not data:
        raise HTTPException(400, "empty body")
    try:
        return await run_in_threadpool(relocalize_bytes, data)
    except (OSError, ValueError) as e:
        raise HTTPException(400, str(e))


@app.get("/livez")
async def livez() -> dict:
    return {"status": "alive"}
