"""The paper's baselines (PoseNet+, MapNet, AtLoc) as variants of the same pipeline: each
is the network its authors published, exports to ONNX that matches PyTorch, trains
(MapNet on tuples of a walk with its relative terms), is served by the real service,
and `effloc.tools.compare`'s quick mode runs the whole comparison."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import timm
import torch

from effloc.baselines import BASELINES, AttentionBlock
from effloc.data.cache import TupleDataset
from effloc.export import export
from effloc.index import with_descriptor_output
from effloc.loss import EffLocLoss, MapNetLoss
from effloc.model import build_model, calibration_images, count_parameters, random_model
from effloc.synth import Camera, render_dataset
from effloc.backbone import initialise_backbone
from effloc.train import parse_args

ROOT = Path(__file__).resolve().parents[2]
BINARY = ROOT / "target/release/effloc"
SIZE = 128  # the networks take any crop; a small one keeps ResNet-34 quick
TOLERANCE = 1e-5
BASE = ["--format", "7scenes", "--data", "d", "--out", "o"]


def test_the_networks_are_their_papers():
    posenet, atloc = build_model("posenet"), build_model("atloc")
    resnet34 = timm.create_model("resnet34", num_classes=0)
    # PoseNet+ (geomapnet's PoseNet): the trunk, fc 512 -> 2048 and the two heads.
    assert count_parameters(posenet) == count_parameters(resnet34) + (512 * 2048 + 2048) + 2 * (2048 * 3 + 3)
    # AtLoc: the same plus g, theta, phi (2048 -> 256) and W (256 -> 2048).
    assert count_parameters(atloc) - count_parameters(posenet) == 3 * (2048 * 256 + 256) + 256 * 2048 + 2048
    assert count_parameters(build_model("mapnet")) == count_parameters(posenet), "MapNet is PoseNet+'s network"
    # The attention block adds its input back: with W zero it passes the features through.
    block = AttentionBlock(64)
    torch.nn.init.zeros_(block.W.weight)
    torch.nn.init.zeros_(block.W.bias)
    x = torch.randn(3, 64)
    assert torch.equal(block(x), x)


@pytest.mark.parametrize("variant", ["posenet", "atloc"])
def test_onnx_matches_pytorch_and_the_index_finds_the_trunks_stage(variant, tmp_path):
    out = tmp_path / f"{variant}.onnx"
    meta = export(variant=variant, out=out, seed=7, scene="unit-test", img_size=SIZE)
    assert meta["effloc.variant"] == variant
    model = random_model(variant, seed=7, img_size=SIZE)
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    x = calibration_images(4, SIZE, torch.Generator().manual_seed(3))
    with torch.no_grad():
        expected = model(x).numpy()
    got = session.run(["pose"], {"image": x.numpy()})[0]
    diff = float(np.abs(got - expected).max())
    print(f"{variant}: max |onnxruntime - torch| = {diff:.2e}")
    assert diff <= TOLERANCE
    # Not vacuous: unrelated images give different poses.
    assert min(float(np.abs(got[i] - got[j]).max()) for i in range(4) for j in range(i + 1, 4)) >= 0.05
    # The scene index's descriptor: layer3's 256 channels, the ResNet's last-but-one stage.
    _, width = with_descriptor_output(onnx.load(str(out)))
    assert width == 256


def test_tuples_are_frames_skip_apart_within_their_walk():
    frames = [(torch.full((1,), float(i)), torch.full((6,), float(i))) for i in range(30)]
    walks = ["a"] * 12 + ["b"] * 18
    tuples = TupleDataset(frames, walks, steps=3, skip=5)
    assert tuples.members(6) == [1, 6, 11]
    assert tuples.members(1) == [0, 1, 6], "clipped at the walk's first frame"
    assert tuples.members(10) == [5, 10, 11], "clipped at the walk's last frame, not into the next walk"
    assert tuples.members(12) == [12, 12, 17]
    images, targets = tuples[6]
    assert images.shape == (3, 1) and targets[:, 0].tolist() == [1.0, 6.0, 11.0]


def test_mapnet_loss_adds_the_relative_terms():
    target = torch.randn(4, 3, 6)
    loss = MapNetLoss(alpha=0.0, beta=-3.0, gamma=-3.0)
    absolute = EffLocLoss(0.0, -3.0)
    weights = float((loss.gamma_t + loss.gamma_q).detach())
    # A shift shared by a tuple's frames moves no relative pose: only the absolute terms see it.
    shifted = target + 0.3
    assert float(loss(shifted, target)) == pytest.approx(float(absolute(shifted.view(-1, 6), target.view(-1, 6)))
                                                         + weights, abs=1e-5)
    # Moving one frame changes the relative poses to both its neighbours.
    moved = target.clone()
    moved[:, 1, :3] += 0.3
    relative = float(loss(moved, target)) - float(absolute(moved.view(-1, 6), target.view(-1, 6))) - weights
    # Both pairs of every tuple differ by 0.3 on all three axes: the mean |Δt| is 0.3,
    # weighed by exp(-gamma_t) = 1.
    assert relative == pytest.approx(0.3, rel=1e-4)
    with pytest.raises(ValueError, match="T >= 2"):
        loss(target[:, :1], target[:, :1])


def test_each_baseline_defaults_to_its_public_codes_recipe():
    posenet, mapnet, atloc = (parse_args([*BASE, "--variant", v]) for v in ("posenet", "mapnet", "atloc"))
    assert (posenet.recipe, posenet.optimizer, posenet.lr, posenet.schedule, posenet.batch_size) == \
        ("posenet", "adam", 1e-4, "constant", 64)
    assert (mapnet.recipe, mapnet.batch_size, mapnet.tuple_steps, mapnet.tuple_skip, mapnet.gamma,
            mapnet.max_grad_norm) == ("mapnet", 20, 3, 10, -3.0, 5.0)
    assert (atloc.recipe, atloc.lr, atloc.epochs, atloc.color_jitter) == ("atloc", 5e-5, 100, [0.7, 0.7, 0.7, 0.5])
    # This project's measured defaults apply to a baseline when asked for.
    measured = parse_args([*BASE, "--variant", "atloc", "--recipe", "effloc"])
    assert (measured.optimizer, measured.lr, measured.schedule) == ("adamw", 1e-3, "epoch")
    assert parse_args(BASE).recipe == "effloc"


def test_init_backbone_loads_resnet34_weights_through_timm(tmp_path):
    torch.manual_seed(4)
    imagenet = timm.create_model("resnet34")  # with its classifier, as timm's file has it
    state = {k: v + 0.25 if v.is_floating_point() else v for k, v in imagenet.state_dict().items()}
    torch.save(state, tmp_path / "resnet34.pth")
    model = build_model("atloc")
    args = parse_args([*BASE, "--variant", "atloc", "--init-backbone", str(tmp_path / "resnet34.pth")])
    assert "ImageNet-1K backbone" in initialise_backbone(model, args)
    for k, v in model.backbone.state_dict().items():
        assert torch.equal(v, state[k]), k


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    """`python -m effloc.tools.compare --quick` on a small room: every baseline and the test
    variant of EffLoc trained one epoch, exported, measured."""
    from effloc.tools.compare import main

    base = tmp_path_factory.mktemp("compare")
    data, out = base / "room", base / "compare"
    render_dataset(data, "7scenes", train_frames=36, test_frames=6, train_walks=3, test_walks=1, val_frames=6,
                   camera=Camera(171, 128, 140.0, 140.0), seed=2, progress=False)
    assert main(["--format", "7scenes", "--data", str(data), "--out", str(out), "--networks",
                 "tiny,posenet,mapnet,atloc", "--quick", "--epochs", "1", "--train-arg=--workers=0"]) == 0
    return data, out


def test_the_quick_comparison_writes_its_tables_and_figures(compared):
    _, out = compared
    report = json.loads((out / "compare.json").read_text())
    rows = report["rows"]
    assert list(rows) == ["tiny", "posenet", "mapnet", "atloc"]
    for name, r in rows.items():
        assert np.isfinite([r["median_m"], r["median_deg"], r["cpu_ms_batch1"]]).all(), name
        assert r["train_peak_mb"] > 0 and r["ort_peak_mb"] > 0, name
        assert len(r["val_median_m"]) == 1, "validated every epoch (Fig. 5)"
    assert rows["atloc"]["parameters"] > rows["posenet"]["parameters"] > 50 * rows["tiny"]["parameters"]
    assert rows["posenet"]["macs"] > 100 * rows["tiny"]["macs"]
    text = (out / "compare.md").read_text()
    for needle in ("## Table I", "| AtLoc |", "| MapNet |", "| PoseNet+ |", "29.82 M, 5380 M"):
        assert needle in text, needle
    for figure in ("fig1_cost.png", "fig4_saliency.png", "fig5_convergence.png", "fig6_memory.png"):
        assert (out / figure).stat().st_size > 10_000, figure
    # MapNet trained on tuples of 3 frames: its log counts three images per sample.
    config = json.loads((out / "mapnet/config.json").read_text())
    assert (config["variant"], config["recipe"], config["tuple_steps"]) == ("mapnet", "mapnet", 3)


def test_a_claim_inside_effloc_seed_spread_is_not_called_either_way():
    """The paper's accuracy claims against AtLoc: a difference smaller than EffLoc's own
    spread over seeds is reported as not measurable, not as holding or failing."""
    from effloc.tools.compare import claims, seed_spread

    effloc = {"network": "effloc", "median_m": 1.10, "mean_m": 1.2, "median_deg": 19.4, "mean_deg": 35.0}
    second_seed = {**effloc, "seed": 1, "median_m": 1.16, "median_deg": 20.7}
    atloc = {"network": "atloc", "median_m": 1.17, "mean_m": 1.2, "median_deg": 12.0, "mean_deg": 30.0}
    spread = seed_spread({"effloc": effloc}, [second_seed])
    assert spread["median_m"] == pytest.approx(0.06) and spread["median_deg"] == pytest.approx(1.3)

    def verdicts(against, spread=None):
        return {line.split(" | ")[0].lstrip("| "): line.split(" | ")[-1]
                for line in claims({"effloc": effloc, "atloc": against}, spread)[2:]}

    far = verdicts(atloc, spread)
    assert far["lower position error than AtLoc"].startswith("in direction")  # 0.07 apart, 0.06 of noise
    assert far["lower rotation error than AtLoc"] == "**no** |"  # 7.4 degrees worse, 1.3 of noise
    near = {**atloc, "median_m": 1.13, "median_deg": 18.9}
    close = verdicts(near, spread)
    assert close["lower position error than AtLoc"] == "not measurable: 0.03 apart, inside EffLoc's seed spread (0.06) |"
    assert close["lower rotation error than AtLoc"].startswith("not measurable: 0.5 apart")
    assert seed_spread({"effloc": effloc}, []) == {}
    # Without seeds, the verdicts as before.
    assert verdicts(near)["lower position error than AtLoc"].startswith("in direction")


def test_with_atloc_seeded_too_a_claim_inside_either_spread_is_not_called():
    """`--seeds-of all`: AtLoc's own spread reads the claims beside EffLoc's, and each
    network's seeds are found in the one list of extra runs."""
    from effloc.tools.compare import claims, seed_runs, seed_spread, seeded_networks

    effloc = {"network": "effloc", "seed": 0, "median_m": 1.10, "mean_m": 1.2, "median_deg": 19.4, "mean_deg": 35.0}
    atloc = {"network": "atloc", "seed": 0, "median_m": 1.17, "mean_m": 1.2, "median_deg": 18.5, "mean_deg": 32.0}
    posenet = {"network": "posenet", "seed": 0, "median_m": 1.17, "mean_m": 1.2, "median_deg": 19.9, "mean_deg": 35.6}
    rows = {"effloc": effloc, "posenet": posenet, "atloc": atloc}
    noise = [{**effloc, "seed": 1, "median_m": 1.06, "median_deg": 18.1},
             {**atloc, "seed": 1, "median_m": 1.10, "median_deg": 16.2}]
    assert seeded_networks(rows, noise) == ["effloc", "atloc"]
    assert [r["seed"] for r in seed_runs(rows, noise, "atloc")] == [0, 1]
    assert seed_runs(rows, noise, "posenet") == []
    effloc_spread, atloc_spread = seed_spread(rows, noise, "effloc"), seed_spread(rows, noise, "atloc")
    assert effloc_spread["median_m"] == pytest.approx(0.04) and atloc_spread["median_m"] == pytest.approx(0.07)

    def verdicts(*spreads):
        return {line.split(" | ")[0].lstrip("| "): line.split(" | ")[-1] for line in claims(rows, *spreads)[2:]}

    # 0.07 m apart: outside EffLoc's 0.04, inside AtLoc's 0.07.
    assert verdicts(effloc_spread)["lower position error than AtLoc"].startswith("in direction")
    both = verdicts(effloc_spread, atloc_spread)
    assert both["lower position error than AtLoc"] == (
        "not measurable: 0.07 apart, inside the seed spreads (EffLoc's 0.04, AtLoc's 0.07) |")
    # 0.9 degrees apart, inside EffLoc's 1.3 already.
    assert both["lower rotation error than AtLoc"].startswith("not measurable: 0.9 apart")
    assert verdicts(None, atloc_spread)["lower position error than AtLoc"].endswith("inside AtLoc's seed spread (0.07) |")


def test_seeded_networks_are_read_by_their_seeds_means():
    """Two draws of each network can sit inside a spread where the means do not: the
    shipped room's runs (EffLoc 1.00 / 1.07 m, AtLoc 0.95 / 0.91 m) are 0.05 m apart seed 0
    against seed 0, inside EffLoc's spread of 0.07, and 0.11 m apart on the means."""
    from effloc.tools.compare import claims, seed_means, seeded_claims, seed_spread

    effloc = {"network": "effloc", "seed": 0, "median_m": 1.00, "mean_m": 1.12, "median_deg": 14.10, "mean_deg": 26.0}
    atloc = {"network": "atloc", "seed": 0, "median_m": 0.95, "mean_m": 0.98, "median_deg": 12.83, "mean_deg": 22.6}
    rows = {"effloc": effloc, "atloc": atloc}
    noise = [{**effloc, "seed": 1, "median_m": 1.07, "median_deg": 14.27},
             {**atloc, "seed": 1, "median_m": 0.91, "median_deg": 12.86}]
    assert seed_means(rows, noise, "atloc")["median_m"] == pytest.approx(0.93)
    assert seed_means(rows, [], "atloc") == {}

    def verdicts(lines):
        return {line.split(" | ")[0].lstrip("| "): line.split(" | ")[-1] for line in lines[2:]}

    first_seeds = verdicts(claims(rows, seed_spread(rows, noise, "effloc"), seed_spread(rows, noise, "atloc")))
    assert first_seeds["lower position error than AtLoc"].startswith("not measurable: 0.05 apart")
    means = seeded_claims(rows, noise)
    assert verdicts(means)["lower position error than AtLoc"] == "**no** |"
    assert "(1.035 vs 0.93)" in next(line for line in means if line.startswith("| lower position"))
    # One seed each: the first seeds, as before.
    assert seeded_claims(rows, []) == claims(rows)


def test_report_only_writes_the_report_again_from_its_measurements(compared, tmp_path):
    """`--report-only` reads compare.json and measures nothing: the same measurements give
    the same report, and the figures but Fig. 4 (which needs the networks) are drawn again."""
    from effloc.tools.compare import main

    data, first = compared
    out = tmp_path / "again"
    out.mkdir()
    (out / "compare.json").write_text((first / "compare.json").read_text())
    assert main(["--format", "7scenes", "--data", str(data), "--out", str(out), "--report-only"]) == 0
    assert (out / "compare.md").read_text() == (first / "compare.md").read_text()
    assert sorted(p.name for p in out.glob("*.png")) == ["fig1_cost.png", "fig5_convergence.png", "fig6_memory.png"]
    with pytest.raises(SystemExit, match="compare.json is not there"):
        main(["--format", "7scenes", "--data", str(data), "--out", str(tmp_path / "empty"), "--report-only"])


def test_every_network_seeded_gives_each_seed_a_row(compared, tmp_path):
    """`--seeds 2 --seeds-of all` trains a second seed of every network (the first seeds'
    runs, linked in, are not trained again) and reports each seed and each spread."""
    from effloc.tools.compare import main

    data, first = compared
    out = tmp_path / "compare"
    out.mkdir()
    for network in ("tiny", "posenet"):
        (out / network).symlink_to(first / network)
    logged = (first / "posenet/train_log.csv").read_text()
    assert main(["--format", "7scenes", "--data", str(data), "--out", str(out), "--networks", "tiny,posenet",
                 "--quick", "--epochs", "1", "--seeds", "2", "--seeds-of", "all", "--train-arg=--workers=0"]) == 0
    assert (first / "posenet/train_log.csv").read_text() == logged, "the linked first seed was not retrained"
    report = json.loads((out / "compare.json").read_text())
    assert [(r["network"], r["seed"]) for r in report["noise_runs"]] == [("tiny", 1), ("posenet", 1)]
    text = (out / "compare.md").read_text()
    for needle in ("| PoseNet+, seed 0 |", "| PoseNet+, seed 1 |", "Run-to-run noise (PoseNet+, seeds 0, 1",
                   "Run-to-run noise (EffLoc-tiny, seeds 0, 1"):
        assert needle in text, needle


def test_seeds_of_names_the_networks_that_train_several_seeds(tmp_path):
    """`--seeds-of` takes first, all, or some of --networks (in the comparison's order); a
    name that is not one of them is refused before anything trains."""
    from effloc.tools.compare import main, seeded_of

    networks = ["effloc", "posenet", "mapnet", "atloc"]
    assert seeded_of(networks, "first") == ["effloc"]
    assert seeded_of(networks, "all") == networks
    assert seeded_of(networks, "atloc, effloc,posenet") == ["effloc", "posenet", "atloc"]
    with pytest.raises(SystemExit, match="--seeds-of: atlok is not one of --networks"):
        seeded_of(networks, "effloc,atlok")
    with pytest.raises(SystemExit, match="--seeds-of: ',' is not one of"):
        seeded_of(networks, ",")
    out = tmp_path / "compare"
    with pytest.raises(SystemExit, match="--seeds-of: mapnet is not one of --networks"):
        main(["--format", "7scenes", "--data", str(tmp_path / "nowhere"), "--out", str(out), "--networks", "tiny",
              "--seeds", "2", "--seeds-of", "mapnet"])
    assert not out.exists(), "refused before anything was made"


def test_a_comparison_stopped_part_way_goes_on_from_its_last_epoch(compared, tmp_path):
    """50 epochs of a ResNet-34 outlast a sitting on a CPU: a network's run stopped after an
    epoch (here between its log row and its checkpoint, the worst moment) is resumed, not
    restarted, and each epoch is logged once."""
    from effloc.tools.compare import main
    from effloc.train import main as train_main

    data, _ = compared
    out = tmp_path / "compare"
    run = out / "tiny"
    assert train_main(["--format", "7scenes", "--data", str(data), "--out", str(run), "--variant", "tiny",
                       "--epochs", "2", "--seed", "0", "--val-every", "1", "--save-every", "0", "--from-scratch",
                       "--img-size", "128", "--no-progress", "--workers", "0", "--stop-after", "1"]) == 0
    first = (run / "train_log.csv").read_text().splitlines()
    assert len(first) == 2
    # A mark on the first part's row (its epoch time) that a restart would overwrite.
    first[1] = ",".join(first[1].split(",")[:-1] + ["1234.5"])
    (run / "train_log.csv").write_text("\n".join(first) + "\n")
    # The log row of epoch 2 written, its checkpoint not: resuming repeats epoch 2.
    with open(run / "train_log.csv", "a") as f:
        f.write(first[1].replace("1,", "2,", 1) + "\n")
    assert main(["--format", "7scenes", "--data", str(data), "--out", str(out), "--networks", "tiny", "--quick",
                 "--epochs", "2", "--train-arg=--workers=0"]) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["init"] != "resumed", "the first part's config stays"
    assert json.loads((run / "summary.json").read_text())["last_epoch"] == 2
    log = (run / "train_log.csv").read_text().splitlines()
    assert [line.split(",")[0] for line in log[1:]] == ["1", "2"]
    assert log[1] == first[1], "the first part's epoch is kept as it was"
    seconds = sum(float(line.split(",")[-1]) for line in log[1:])
    assert seconds > 1234 and float((run / "train_seconds.txt").read_text()) == pytest.approx(seconds, abs=1)
    assert len(json.loads((out / "compare.json").read_text())["rows"]["tiny"]["val_median_m"]) == 2


def test_a_trained_baseline_is_served_as_evaluated(compared):
    from effloc.evaluate import evaluate
    from effloc.tools.servecheck import compare

    data, out = compared
    if not BINARY.is_file():
        pytest.fail(f"{BINARY} is missing: scripts/setup.sh builds it")
    model = out / "atloc/model.onnx"
    evaluate(model, "7scenes", data, out=out / "atloc/eval-onnx", progress=False, photos=False)
    result = compare(BINARY, model, out / "atloc/eval-onnx/predictions.csv", data, frames=4)
    print(result)
    assert result.max_position_diff_m < 1e-4 and result.max_quaternion_diff < 1e-4
    assert result.model["variant"] == "atloc" and result.model["trained"] is True


def test_one_service_serves_an_effloc_scene_and_a_baseline_scene(tmp_path):
    """A model repository holding EffLoc and AtLoc exports: each scene answers with its
    own network, which its model description names."""
    import socket
    import subprocess
    import time
    import urllib.request

    if not BINARY.is_file():
        pytest.fail(f"{BINARY} is missing: scripts/setup.sh builds it")
    folder = tmp_path / "scenes"
    export(variant="tiny", out=folder / "lab.onnx", seed=1, scene="lab")
    export(variant="atloc", out=folder / "hall.onnx", seed=2, scene="hall", img_size=SIZE)
    for extra in folder.glob("*.safetensors"):
        extra.unlink()

    def free_port() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    port = free_port()
    command = [str(BINARY), "serve", "--models", str(folder), "--addr", f"127.0.0.1:{port}", "--grpc-addr",
               f"127.0.0.1:{free_port()}", "--onnxruntime-lib", str(ROOT / ".cache/onnxruntime/libonnxruntime.so")]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        url = f"http://127.0.0.1:{port}"
        for _ in range(600):
            try:
                with urllib.request.urlopen(f"{url}/readyz", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                time.sleep(0.2)
        image = (ROOT / "tests/fixtures/plaza_1280x960_q90.jpg").read_bytes()
        for scene, variant in (("lab", "tiny"), ("hall", "atloc")):
            request = urllib.request.Request(f"{url}/v1/scenes/{scene}/relocalize", data=image, method="POST",
                                             headers={"Content-Type": "image/jpeg"})
            with urllib.request.urlopen(request, timeout=60) as r:
                answer = json.loads(r.read())
            assert answer["model"]["scene"] == scene and answer["model"]["variant"] == variant, answer["model"]
            assert np.isfinite(answer["position"]).all()
    finally:
        process.terminate()
        process.wait(timeout=30)
