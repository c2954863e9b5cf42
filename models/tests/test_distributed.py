"""Data-parallel training under torchrun: 2 processes on CPU (gloo)."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import torch

from effloc.model import EffLoc
from effloc.synth import Camera, render_dataset
from effloc.distributed import weights_digest

MODELS = Path(__file__).resolve().parents[1]


def test_two_ranks_end_with_the_same_weights_and_write_once(tmp_path):
    data, run = tmp_path / "room", tmp_path / "run"
    render_dataset(data, "7scenes", train_frames=32, test_frames=8, train_walks=2, test_walks=1,
                   camera=Camera(160, 120, 131.25, 131.25), seed=1, progress=False)
    torchrun = Path(sys.executable).with_name("torchrun")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([str(torchrun), "--standalone", "--nproc-per-node", "2", "-m", "effloc.train",
                           "--format", "7scenes", "--data", str(data), "--out", str(run), "--variant", "tiny",
                           "--epochs", "2", "--batch-size", "8", "--workers", "0", "--save-every", "1",
                           "--no-progress"], cwd=MODELS, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["world_size"] == 2
    digests = summary["rank_weight_digests"]
    assert len(digests) == 2 and digests[0] == digests[1]
    # the checkpoint on disk is those weights
    model = EffLoc("tiny")
    model.load_state_dict(torch.load(run / "last.pth", weights_only=True)["model_state_dict"])
    assert weights_digest(model) == digests[0]
    # one log row per epoch (rank 1 writes nothing), one of each checkpoint
    rows = list(csv.DictReader((run / "train_log.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert sorted(p.name for p in run.glob("*.pth")) == ["best.pth", "epoch_001.pth", "epoch_002.pth", "last.pth"]
    assert proc.stderr.count("[train] epoch 2:") == 1
    assert json.loads((run / "config.json").read_text())["world_size"] == 2
