"""Training plumbing that needs no training: backbone initialisation, checkpoint metadata."""

import pytest
import torch

from effloc.export import checkpoint_info, export, read_metadata
from effloc.model import EffLoc
from effloc.train import load_backbone


def test_init_backbone_loads_timm_weights_and_ignores_the_classifier(tmp_path):
    torch.manual_seed(1)
    source = EffLoc("tiny")
    state = {k: v + 0.5 if v.is_floating_point() else v  # recognisably not the init
             for k, v in source.backbone.state_dict().items()}
    state["head.l.weight"] = torch.zeros(1000, 64)  # timm's ImageNet classifier
    torch.save({"state_dict": state}, tmp_path / "imagenet.pth")
    model = EffLoc("tiny")
    load_backbone(model, str(tmp_path / "imagenet.pth"))
    for k, v in model.backbone.state_dict().items():
        assert torch.equal(v, state[k]), k


def test_init_backbone_refuses_another_variant(tmp_path):
    torch.save(EffLoc("xs").backbone.state_dict(), tmp_path / "m3.pth")
    with pytest.raises(SystemExit, match="does not match"):
        load_backbone(EffLoc("tiny"), str(tmp_path / "m3.pth"))


def test_export_takes_variant_statistics_and_scene_from_a_training_checkpoint(tmp_path):
    model = EffLoc("tiny")
    info = {"variant": "tiny", "img_size": 256, "resize": 256, "scene": "lab",
            "pose_stats": {"mean": [1.0, 2.0, 3.0], "std": [0.5, 0.25, 2.0]}, "epoch": 7}
    torch.save({"model_state_dict": model.state_dict(), "effloc": info}, tmp_path / "last.pth")
    assert checkpoint_info(tmp_path / "last.pth")["scene"] == "lab"
    meta = export(variant=None, out=tmp_path / "m.onnx", checkpoint=str(tmp_path / "last.pth"))
    assert meta == read_metadata(tmp_path / "m.onnx")
    assert (meta["effloc.variant"], meta["effloc.scene"], meta["effloc.trained"]) == ("tiny", "lab", "true")
    assert meta["effloc.translation_mean"] == "[1.0, 2.0, 3.0]"
    assert meta["effloc.translation_std"] == "[0.5, 0.25, 2.0]"
    with pytest.raises(SystemExit, match="is EffLoc 'tiny', not 'effloc'"):
        export(variant="effloc", out=tmp_path / "x.onnx", checkpoint=str(tmp_path / "last.pth"))
    (tmp_path / "junk.pth").write_text("not a checkpoint")
    with pytest.raises(SystemExit, match="not a readable PyTorch checkpoint"):
        export(variant=None, out=tmp_path / "y.onnx", checkpoint=str(tmp_path / "junk.pth"))
