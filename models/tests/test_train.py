"""Training plumbing that needs no training: recipes, the schedule, backbone
initialisation, checkpoint metadata."""

import math
import subprocess
import sys
from pathlib import Path

import pytest
import timm
import torch

from effloc.export import export
from effloc.runtime import checkpoint_info, read_metadata
from effloc.model import EffLoc
from effloc.recipes import PAPER
from effloc import backbone
from effloc.backbone import InitError, initialise_backbone, load_backbone
from effloc.train import lr_factor, parse_args

MODELS = Path(__file__).resolve().parents[1]
BASE = ["--format", "7scenes", "--data", "d", "--out", "o"]


def test_the_default_recipe_is_effloc_and_paper_is_the_papers_exactly():
    args = parse_args(BASE)
    assert (args.recipe, args.alpha, args.beta, args.batch_size, args.color_jitter) == ("effloc", 0.0, -3.0, 32, None)
    # Dropout 0.1 (measured on the full EffLoc); the paper's two smaller models share its head.
    assert [parse_args([*BASE, "--variant", v]).dropout for v in ("effloc", "small", "xs")] == [0.1, 0.1, 0.1]
    # tiny's own start (measured: its position learns faster); everything else as for the full EffLoc.
    tiny = parse_args([*BASE, "--variant", "tiny"])
    assert (tiny.alpha, tiny.beta, tiny.batch_size, tiny.lr, tiny.dropout) == (-3.0, -3.0, 32, 1e-3, 0.5)
    assert parse_args([*BASE, "--variant", "tiny", "--alpha", "0"]).alpha == 0.0
    assert parse_args([*BASE, "--variant", "tiny", "--recipe", "paper"]).alpha == -5.0
    paper = parse_args([*BASE, "--recipe", "paper"])
    assert {k: getattr(paper, k) for k in PAPER} == PAPER
    assert (paper.alpha, paper.beta, paper.batch_size, paper.epochs) == (-5.0, -1.0, 64, 340)
    # A flag given wins over the recipe.
    mixed = parse_args([*BASE, "--recipe", "paper", "--alpha", "0", "--no-color-jitter", "--epochs", "50"])
    assert (mixed.alpha, mixed.beta, mixed.color_jitter, mixed.epochs) == (0.0, -1.0, None, 50)
    assert parse_args([*BASE, "--color-jitter", "0.1", "0.2", "0.3", "0.1"]).color_jitter == [0.1, 0.2, 0.3, 0.1]
    assert (args.crop_shift, paper.crop_shift) == ("any", "any")
    assert parse_args([*BASE, "--crop-shift", "0"]).crop_shift == 0
    assert parse_args([*BASE, "--crop-shift", "any"]).crop_shift == "any"


@pytest.mark.parametrize("bad", ["-1", "left", "2.5"])
def test_a_crop_shift_that_is_not_pixels_or_any_is_refused_by_the_parser(bad, capsys):
    with pytest.raises(SystemExit):
        parse_args([*BASE, "--crop-shift", bad])
    assert "expected a number of pixels >= 0 or 'any'" in capsys.readouterr().err


@pytest.mark.parametrize("bad", ["0", "-525", "inf", "nan", "f"])
def test_a_focal_length_that_is_not_positive_is_refused_by_the_parser(bad, capsys):
    assert parse_args([*BASE, "--focal-length", "525"]).focal_length == 525.0
    with pytest.raises(SystemExit):
        parse_args([*BASE, "--focal-length", bad])
    assert "expected a positive number" in capsys.readouterr().err


def test_the_per_epoch_schedule_is_the_papers_cosine_annealing():
    net = torch.nn.Linear(1, 1)
    opt = torch.optim.SGD(net.parameters(), lr=1.0)
    reference = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=10)
    for epoch in range(10):
        expected = opt.param_groups[0]["lr"]
        for step in range(epoch * 7, epoch * 7 + 7):
            assert lr_factor(step, 10, 7, "epoch", 0) == pytest.approx(expected, abs=1e-12)
        opt.step()
        reference.step()


def test_warm_up_rises_linearly_and_the_per_step_cosine_is_smooth():
    assert [lr_factor(s, 10, 4, "step", 1) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert lr_factor(4, 10, 4, "step", 1) == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.1)))
    assert lr_factor(21, 10, 4, "step", 0) == pytest.approx(0.5 * (1 + math.cos(math.pi * 21 / 40)))
    assert lr_factor(40, 10, 4, "step", 0) == pytest.approx(0.0)


def test_init_backbone_loads_imagenet_weights_through_timm(tmp_path):
    """`--init-backbone FILE` takes the same timm call as `--pretrained` (timm's
    pretrained_cfg_overlay), so a checkpoint fetched elsewhere loads offline."""
    torch.manual_seed(3)
    imagenet = timm.create_model("efficientvit_m3")  # with its 1000-class head, like timm's file
    state = {k: v + 0.5 if v.is_floating_point() else v for k, v in imagenet.state_dict().items()}
    torch.save(state, tmp_path / "m3-imagenet.pth")
    model = EffLoc("xs")
    args = parse_args([*BASE, "--variant", "xs", "--init-backbone", str(tmp_path / "m3-imagenet.pth")])
    assert "ImageNet-1K backbone" in initialise_backbone(model, args)
    for k, v in model.backbone.state_dict().items():
        assert torch.equal(v, state[k]), k
    # Another variant's weights: a clear refusal.
    torch.save(timm.create_model("efficientvit_m4").state_dict(), tmp_path / "m4.pth")
    with pytest.raises(InitError, match="not a timm checkpoint of efficientvit_m3"):
        initialise_backbone(EffLoc("xs"), parse_args([*BASE, "--variant", "xs", "--init-backbone",
                                                      str(tmp_path / "m4.pth")]))


def test_without_a_network_the_default_says_what_to_do(tmp_path, monkeypatch):
    import huggingface_hub.constants

    monkeypatch.setattr(backbone, "hub_reachable", lambda: False)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "empty-cache"))
    with pytest.raises(InitError, match=r"--init-backbone FILE, or train --from-scratch"):
        initialise_backbone(EffLoc("xs"), parse_args([*BASE, "--variant", "xs"]))
    assert initialise_backbone(EffLoc("xs"), parse_args([*BASE, "--variant", "xs", "--from-scratch"])) == \
        "from scratch"
    # `tiny` has no ImageNet weights: from scratch by default, a refusal if asked for them.
    assert initialise_backbone(EffLoc("tiny"), parse_args([*BASE, "--variant", "tiny"])) == "from scratch"
    with pytest.raises(InitError, match="no ImageNet weights for the 'tiny' variant"):
        initialise_backbone(EffLoc("tiny"), parse_args([*BASE, "--variant", "tiny", "--pretrained"]))


def test_a_missing_backbone_file_is_one_clear_line_before_any_data_is_read(tmp_path):
    run = subprocess.run([sys.executable, "-m", "effloc.train", "--format", "7scenes", "--data", str(tmp_path / "nope"),
                          "--out", str(tmp_path / "run"), "--variant", "xs", "--init-backbone",
                          str(tmp_path / "missing.pth")], cwd=MODELS, capture_output=True, text=True)
    assert run.returncode == 2
    assert "Traceback" not in run.stderr and run.stderr.count("\n") == 1 and "missing.pth: no such file" in run.stderr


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
    with pytest.raises(InitError, match="does not match"):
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
