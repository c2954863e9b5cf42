"""The ablation's rows are valid `effloc.train` command lines that mean what they say, and
its table computes the means and ratios it prints."""

import pytest

from effloc.ablation import ABLATION, ROWS, table
from effloc.train import parse_args


def trained_with(row, variant):
    return parse_args(["--format", "7scenes", "--data", "d", "--out", "o", "--variant", variant, *ROWS[row].flags])


@pytest.mark.parametrize("row", [r.name for r in ABLATION])
@pytest.mark.parametrize("variant", ["tiny", "effloc"])
def test_every_row_is_a_train_command_line(row, variant):
    args = trained_with(row, variant)
    assert args.alpha is not None and args.beta is not None and args.lr > 0


@pytest.mark.parametrize("variant", ["tiny", "effloc"])
def test_the_rows_start_from_the_weights_they_name(variant):
    starts = {name: (trained_with(name, variant).alpha, trained_with(name, variant).beta)
              for name in ("paper", "effloc", "equal-start", "position-start", "position-start-mild", "rotation-start")}
    # `effloc` pins AtLoc's start, so the row means the same for every variant (tiny's
    # default is the equal start).
    assert starts == {"paper": (-5, -1), "effloc": (0, -3), "equal-start": (-3, -3), "position-start": (-5, -3),
                      "position-start-mild": (-4, -3), "rotation-start": (0, -4)}
    assert trained_with("paper", variant).color_jitter and not trained_with("effloc", variant).color_jitter


@pytest.mark.parametrize("variant", ["tiny", "effloc"])
def test_the_rows_keep_the_dropout_they_were_measured_with(variant):
    # The full EffLoc's default became 0.1 after the rows had run with the paper's 0.5:
    # a row that does not name 0.1 must still train with 0.5, for either variant.
    with_01 = {"dropout-0.1", "dropout-crop-labels", "dropout-batch-16", "dropout-lr-3e-3",
               "equal-dropout-0.1", "ci-recipe"}
    assert {r.name: trained_with(r.name, variant).dropout for r in ABLATION} == {
        r.name: 0.1 if r.name in with_01 else 0.5 for r in ABLATION}


@pytest.mark.parametrize("variant", ["tiny", "effloc"])
def test_the_crop_rows_change_the_crop_and_nothing_else(variant):
    def crop(name):
        args = trained_with(name, variant)
        return args.crop_shift, args.focal_length, args.dropout, (args.alpha, args.beta)

    assert crop("effloc") == ("any", None, 0.5, (0, -3))
    assert crop("centre-crop") == (0, None, 0.5, (0, -3))
    assert crop("crop-shift-8") == (8, None, 0.5, (0, -3))
    assert crop("crop-labels") == ("any", 525, 0.5, (0, -3))
    assert crop("dropout-crop-labels") == ("any", 525, 0.1, (0, -3))
    assert crop("equal-crop-labels") == ("any", 525, 0.5, (-3, -3))
    assert crop("equal-centre-crop") == (0, None, 0.5, (-3, -3))


@pytest.mark.parametrize("variant", ["tiny", "effloc"])
def test_the_schedule_rows_change_the_schedule_and_nothing_else(variant):
    def schedule(name):
        args = trained_with(name, variant)
        return args.schedule, args.warmup_epochs, args.lr, args.dropout, (args.alpha, args.beta)

    assert schedule("effloc") == ("epoch", 0, 1e-3, 0.5, (0, -3))
    assert schedule("warmup") == ("step", 2, 1e-3, 0.5, (0, -3))
    assert schedule("equal-start") == ("epoch", 0, 1e-3, 0.5, (-3, -3))
    assert schedule("equal-warmup") == ("step", 2, 1e-3, 0.5, (-3, -3))


@pytest.mark.parametrize("variant", ["tiny", "effloc"])
def test_the_batch_and_lr_rows_change_those_and_nothing_else(variant):
    def batch(name):
        args = trained_with(name, variant)
        return args.batch_size, args.lr, args.schedule, args.dropout, (args.alpha, args.beta)

    assert batch("effloc") == (32, 1e-3, "epoch", 0.5, (0, -3))
    assert batch("batch-16") == (16, 1e-3, "epoch", 0.5, (0, -3))
    assert batch("dropout-0.1") == (32, 1e-3, "epoch", 0.1, (0, -3))
    assert batch("dropout-batch-16") == (16, 1e-3, "epoch", 0.1, (0, -3))
    assert batch("lr-3e-3") == (32, 3e-3, "epoch", 0.5, (0, -3))
    assert batch("dropout-lr-3e-3") == (32, 3e-3, "epoch", 0.1, (0, -3))


def test_the_table_gives_each_rows_mean_over_seeds_and_its_ratios():
    def run(row, seed, m, deg):
        return {"row": row, "scene": "room", "seed": seed, "effloc": {"median_m": m, "median_deg": deg},
                "mean_pose": {"median_m": 2.0, "median_deg": 80.0}, "retrieval": {"median_m": 1.0, "median_deg": 10.0}}

    runs = [run("effloc", 1, 1.2, 20.0), run("effloc", 0, 1.0, 10.0)]
    text = table(runs, [ROWS["effloc"], ROWS["paper"]], ["room"], [0, 1])
    effloc_line = next(line for line in text.splitlines() if line.startswith("| `effloc`"))
    # seeds in order 0 / 1 whatever order they came in; means 1.10 m / 15.0 deg
    assert "1.10 m (1.00 / 1.20)" in effloc_line and "15.0° (10.0 / 20.0)" in effloc_line
    assert "0.55 / 0.19" in effloc_line  # x mean pose: 1.1 / 2.0, 15 / 80
    assert "1.10 / 1.50" in effloc_line  # x retrieval
    assert "not run" in next(line for line in text.splitlines() if line.startswith("| `paper`"))
    assert "mean training pose 2.00 m / 80.0°, thumbnail retrieval 1.00 m / 10.0°" in text
