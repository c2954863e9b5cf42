"""The paper's comparisons, run on your scene: EffLoc against PoseNet+, MapNet and AtLoc,
trained the same way, measured the same way, in one report.

    python -m effloc.tools.compare --format 7scenes --data data/room --out runs/compare \\
        [--networks effloc,posenet,mapnet,atloc] [--epochs 50] [--recipe own|effloc] \\
        [--seeds 1] [--seeds-of first|all|NETWORKS] [--quick] [--no-serve] [--binary ../target/release/effloc]
    python -m effloc.tools.compare --format 7scenes --data data/room --out runs/compare --report-only

For each network (effloc/baselines.py for the baselines): train from scratch (no
ImageNet weights can be had offline; `--train-arg=--init-backbone=FILE` where they
can) with its own recipe (`--recipe own`: each baseline its public code's, EffLoc the
measured default) or all with EffLoc's measured one (`--recipe effloc`), validating
every epoch; evaluate the last checkpoint on the test split; export it. Then, with
nothing else training:

- Table I: median and mean errors on the test split, and the run-to-run spread of
  EffLoc's errors over `--seeds` training seeds (the noise a difference is read against;
  `--seeds-of all`: every network's, each seed a row; `--seeds-of effloc,atloc`: those);
- Fig. 1: parameters and multiply-accumulates per image (PyTorch's FLOP counter / 2:
  torchstat's "FLOPs", which the paper quotes, are multiply-accumulates too), beside the
  paper's numbers;
- Fig. 4: saliency maps (the input gradient of the position output, as AtLoc shows
  them) on test frames;
- Fig. 5: validation median errors per epoch (convergence);
- Fig. 6: memory: fp32 weights, peak resident memory training at batch 32, and peak
  resident memory of ONNX Runtime running one image (each in its own process);
- speed: training images/s, ONNX Runtime CPU ms per image (one thread, batch 1 and 4),
  and, where wrk and the service binary are here, `effloc serve` p50 latency at one
  client, requests/s at 16 (a 1280x960 JPEG) and the service's peak resident memory
  serving that one scene; `--int8` the same for each export quantized;
- the paper's claims against AtLoc, each beside what this run measured (a network trained
  with several seeds read by its seeds' mean errors, against the seed spreads).

Writes compare.md, compare.json and the figures (fig1_cost.png, fig4_saliency.png,
fig5_convergence.png, fig6_memory.png) into --out. A network already trained there is
not trained again, and one stopped part-way goes on from its last finished epoch (its
training time is its epochs' own, summed from the log: validation and pauses between
the parts not counted). `--quick` is the CI's: 2 epochs at 128-pixel crops, no serving.
`--untrained` measures the costs alone, on seeded random exports (they do not depend on
the weights), in minutes. `--report-only` writes compare.md and the figures (but Fig. 4,
which needs the networks) again from --out's compare.json, measuring nothing: an earlier
comparison read by this version's rules.
"""

from __future__ import annotations

import argparse
import functools
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ..baselines import LABELS

ROOT = Path(__file__).resolve().parents[3]
FRAME = ROOT / "tests/fixtures/plaza_1280x960_q90.jpg"
POST_LUA = ROOT / "bench/post.lua"
NETWORKS = ("effloc", "posenet", "mapnet", "atloc")
ERROR_KEYS = ("median_m", "mean_m", "median_deg", "mean_deg")
TRAINING_MEMORY_BATCH = 32

# Fig. 1 of shared/paper/effloc.tex (torchstat): (parameters M, FLOPs M).
PAPER_COST = {"effloc": (14.99, 710.95), "small": (11.32, 397.68), "xs": (8.66, 227.68), "atloc": (29.82, 5380.0)}
# Its claims against AtLoc (Sec. IV-C): what each says, and how this run measures it.
# (claim, as the paper words it, the measured key, "less" or "more" is better, the claimed
# change as a fraction: the smallest of the paper's numbers for it).
PAPER_CLAIMS = [
    ("fewer FLOPs than AtLoc", "49.7 % (text) / 86.8 % (contributions; Fig. 1: 710.95 M vs 5380 M)", "macs", "less",
     0.497),
    ("lower position error than AtLoc", "9.6 %", "median_m", "less", 0.096),
    ("lower rotation error than AtLoc", "9.6 %", "median_deg", "less", 0.096),
    ("faster than AtLoc", "32.9 %", "train_images_per_s", "more", 0.329),
    ("less memory than AtLoc", "2.7 x (Fig. 6: EffLoc 18.15 MB); 49.7 % (contributions)", "ort_peak_mb", "less",
     0.497),
]


def label(network: str) -> str:
    return LABELS.get(network, "EffLoc" if network == "effloc" else f"EffLoc-{network}")


# --- training and evaluation ------------------------------------------------------------

def train_and_evaluate(args, network: str, seed: int) -> dict:
    """Train `network` once (unless its run is there), evaluate and export it."""
    from ..evaluate import evaluate
    from ..export import export
    from ..train import main as train_main

    run = args.out / (network if seed == args.seed else f"{network}-seed{seed}")
    done = run / "eval-test/results.json"
    if not done.is_file():
        recipe = [] if args.recipe == "own" else ["--recipe", args.recipe]
        # From scratch unless the user gave the trunk's weights (--train-arg=--init-backbone=FILE).
        given = any(a.startswith(("--init-backbone", "--pretrained")) for a in args.train_arg)
        start = [] if given else ["--from-scratch"]
        # A run stopped part-way (a session's end, a killed job) goes on from its last epoch:
        # 50 epochs of a ResNet-34 take hours on a CPU, more than one sitting may have.
        resumed = (run / "last.pth").is_file()
        print(f"[compare] {'resuming' if resumed else 'training'} {label(network)} ({network}), seed {seed}, "
              f"{args.epochs} epochs", file=sys.stderr, flush=True)
        code = train_main(["--format", args.format, "--data", str(args.data), "--out", str(run), "--variant", network,
                           "--epochs", str(args.epochs), "--seed", str(seed), "--val-every", "1", "--save-every", "0",
                           *start, "--img-size", str(args.img_size), "--no-progress", *recipe,
                           *(["--resume"] if resumed else []), *args.train_arg])
        if code != 0:
            raise SystemExit(f"training {network} failed ({code})")
        # The epochs' own training time, summed from the log (validation not counted): the
        # same for a run made in one part or several.
        (run / "train_seconds.txt").write_text(f"{read_log(run / 'train_log.csv')['epoch_seconds'].sum():.0f}\n")
        evaluate(run / "last.pth", args.format, args.data, out=run / "eval-test", progress=False, photos=False)
    if not (run / "model.onnx").is_file():
        export(variant=None, out=run / "model.onnx", checkpoint=str(run / "last.pth"))
    results = json.loads(done.read_text())["overall"]
    overall = results["effloc"]
    log = read_log(run / "train_log.csv")
    return {"network": network, "run": str(run), "seed": seed,
            "train_seconds": float((run / "train_seconds.txt").read_text()),
            "train_images_per_s": float(np.median(log["images_per_s"])),
            "val_median_m": log["val_median_m"].tolist(), "val_median_deg": log["val_median_deg"].tolist(),
            **{k: overall[k] for k in ERROR_KEYS},
            # The test split's floor: a network no better than this has learnt nothing there.
            "mean_pose": {k: results["mean_pose"][k] for k in ERROR_KEYS}}


def seeded_of(networks: list[str], seeds_of: str) -> list[str]:
    """The networks `--seeds-of` trains several seeds of: `first`, `all`, or a comma-separated
    list of --networks (a comparison where one network's second seed costs more than a sitting
    has, and the others' seeds are measured)."""
    if seeds_of == "first":
        return networks[:1]
    if seeds_of == "all":
        return list(networks)
    listed = [n.strip() for n in seeds_of.split(",") if n.strip()]
    strangers = [n for n in listed if n not in networks]
    if not listed or strangers:
        raise SystemExit(f"--seeds-of: {', '.join(strangers) or repr(seeds_of)} is not one of --networks "
                         f"({', '.join(networks)}); give first, all or some of those")
    # In the comparison's order, whatever the list's.
    return [n for n in networks if n in listed]


def untrained(args, network: str) -> dict:
    """`--untrained`: the seeded random export of `network`, for what costs the same
    whatever the weights (everything but Table I, Fig. 4 and Fig. 5)."""
    from ..export import export

    run = args.out / f"{network}-untrained"
    if not (run / "model.onnx").is_file():
        export(variant=network, out=run / "model.onnx", seed=args.seed, scene="untrained", img_size=args.img_size)
    return {"network": network, "run": str(run), "seed": args.seed}


def int8_export(args, row: dict) -> Path:
    """The export quantized as `effloc.export --precision int8` does, calibrated on 32
    training frames of --data."""
    from ..data.layouts import read_dataset
    from ..runtime import PAPER_MEAN, PAPER_STD
    from ..quantize import calibration_batches, quantize_int8

    fp32, out = Path(row["run"]) / "model.onnx", Path(row["run"]) / "model-int8.onnx"
    if not out.is_file():
        frames = read_dataset(args.format, args.data).train
        batches = calibration_batches(frames, args.img_size, args.img_size, Path(args.data) / ".effloc-cache", 32,
                                      tuple(PAPER_MEAN), tuple(PAPER_STD))
        quantize_int8(fp32, out, batches)
    return out


def read_log(path: Path) -> dict[str, np.ndarray]:
    from ..plots import read_log as read

    return read(path)


# --- costs --------------------------------------------------------------------------------

def parameters_and_macs(network: str, img_size: int) -> tuple[int, int]:
    from ..model import build_model, count_macs, count_parameters

    model = build_model(network, img_size=img_size)
    return count_parameters(model), count_macs(model, img_size)


def cpu_ms_per_image(onnx_path: Path, batch: int, img_size: int, repeats: int = 15) -> float:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = 1, 1
    session = ort.InferenceSession(str(onnx_path), options, providers=["CPUExecutionProvider"])
    x = np.zeros((batch, 3, img_size, img_size), np.float32)
    for _ in range(3):
        session.run(None, {"image": x})
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        session.run(None, {"image": x})
        times.append(time.perf_counter() - started)
    return float(np.median(times)) * 1e3 / batch


# Each measured in a fresh interpreter: its peak resident memory (VmHWM: getrusage's
# ru_maxrss would carry the forking parent's over exec), less that of the same
# interpreter having imported what it needs and done nothing (the libraries' own cost).
_PEAK = "print(next(l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM:')))"
_ORT_CHILD = """
import sys, numpy as np, onnxruntime as ort
if sys.argv[1] != "-":
    o = ort.SessionOptions(); o.intra_op_num_threads = 1
    s = ort.InferenceSession(sys.argv[1], o, providers=["CPUExecutionProvider"])
    s.run(None, {"image": np.zeros((1, 3, int(sys.argv[2]), int(sys.argv[2])), np.float32)})
""" + _PEAK
_TRAIN_CHILD = """
import sys, torch
torch.set_num_threads(1)
from effloc.model import build_model
from effloc.loss import EffLocLoss
if sys.argv[1] != "-":
    size, batch = int(sys.argv[2]), int(sys.argv[3])
    model, loss = build_model(sys.argv[1], img_size=size), EffLocLoss(0.0, -3.0)
    opt = torch.optim.Adam(list(model.parameters()) + list(loss.parameters()))
    model.train()
    for _ in range(2):
        opt.zero_grad(); loss(model(torch.randn(batch, 3, size, size)), torch.randn(batch, 6)).backward(); opt.step()
""" + _PEAK


@functools.cache
def _child_peak_mb(script: str, *argv: str) -> float:
    out = subprocess.run([sys.executable, "-c", script, *argv], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[2])
    return int(out.stdout.split()[-1]) / 1024.0  # VmHWM is in KiB


def peak_memory_mb(network: str, onnx_path: Path, img_size: int) -> dict[str, float]:
    ort_base = _child_peak_mb(_ORT_CHILD, "-", "0")
    train_base = _child_peak_mb(_TRAIN_CHILD, "-", "0", "0")
    # ONNX Runtime's arena makes one process's peak vary by tens of MB: the median of 3
    # (uncached: a fourth argument tells the runs apart; the baselines above are
    # measured once per comparison).
    ort = float(np.median([_child_peak_mb(_ORT_CHILD, str(onnx_path), str(img_size), str(k)) for k in range(3)]))
    return {"ort_peak_mb": ort - ort_base,
            "train_peak_mb": _child_peak_mb(_TRAIN_CHILD, network, str(img_size), str(TRAINING_MEMORY_BATCH))
            - train_base}


def served(binary: str, onnx_path: Path, seconds: int = 8) -> dict[str, float]:
    """`effloc serve` on the export: p50 latency at one client, requests/s at 16 (wrk)."""
    from .servecheck import Service

    def wrk(service, concurrency: int, duration: int) -> dict:
        out = subprocess.run(["wrk", "-t1" if concurrency == 1 else "-t2", f"-c{concurrency}", f"-d{duration}s",
                              "--timeout", "10s", "-s", str(POST_LUA), f"{service.url}/v1/relocalize"],
                             env={"WRK_BODY": str(FRAME)}, capture_output=True, text=True, check=True).stdout
        return json.loads(next(l for l in out.splitlines() if l.startswith("WRKJSON ")).removeprefix("WRKJSON "))

    with Service(binary, onnx_path) as service:
        wrk(service, 4, 2)  # warm the caches
        one = wrk(service, 1, seconds)
        many = wrk(service, 16, seconds)
        status = Path(f"/proc/{service.process.pid}/status").read_text()
    good = many["requests"] - many["non2xx"] - many["socket_errors"]
    # The whole service's peak resident memory serving this one scene, under load.
    peak = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmHWM:")) / 1024
    return {"served_p50_ms_c1": one["p50_us"] / 1e3, "served_rps_c16": good / (many["duration_us"] / 1e6),
            "served_peak_mb": peak}


# --- figures --------------------------------------------------------------------------------

COLOURS = {"effloc": "tab:red", "small": "tab:orange", "xs": "gold", "tiny": "tab:pink", "posenet": "tab:blue",
           "mapnet": "tab:green", "atloc": "tab:purple"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, axes, out: Path) -> None:
    """A light grid and a legend on each of `axes`, then the figure to `out`."""
    plt = _plt()
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def cost_figure(rows: dict, out: Path) -> None:
    """Fig. 1: multiply-accumulates against parameters, measured (filled) and the paper's (hollow)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    for n, r in rows.items():
        ax.scatter(r["parameters"] / 1e6, r["macs"] / 1e9, s=70, color=COLOURS.get(n, "black"), label=label(n))
        if n in PAPER_COST:
            p, f = PAPER_COST[n]
            ax.scatter(p, f / 1e3, s=70, facecolors="none", edgecolors=COLOURS.get(n, "black"),
                       label=f"{label(n)} (paper)")
    ax.set_xlabel("parameters (M)")
    ax.set_ylabel("multiply-accumulates per image (G)")
    _save(fig, [ax], out)


def convergence_figure(rows: dict, out: Path) -> None:
    """Fig. 5: validation median errors per epoch, every network."""
    plt = _plt()
    fig, (pos, rot) = plt.subplots(1, 2, figsize=(11, 4.2))
    for n, r in rows.items():
        epochs = np.arange(1, len(r["val_median_m"]) + 1)
        pos.plot(epochs, r["val_median_m"], marker=".", color=COLOURS.get(n, "black"), label=label(n))
        rot.plot(epochs, r["val_median_deg"], marker=".", color=COLOURS.get(n, "black"), label=label(n))
    pos.set_ylabel("validation median position error (m)")
    rot.set_ylabel("validation median rotation error (deg)")
    for ax in (pos, rot):
        ax.set_xlabel("epoch")
        ax.set_ylim(bottom=0)
    _save(fig, [pos, rot], out)


def memory_figure(rows: dict, out: Path) -> None:
    """Fig. 6: the weights, peak training memory and peak ONNX Runtime memory, per network."""
    plt = _plt()
    names = list(rows)
    measures = [("weights_mb", "fp32 weights"), ("train_peak_mb", f"training, batch {TRAINING_MEMORY_BATCH}"),
                ("ort_peak_mb", "ONNX Runtime, one image")]
    fig, ax = plt.subplots(figsize=(7.5, 4.4))
    width = 0.8 / len(measures)
    for k, (key, text) in enumerate(measures):
        ax.bar(np.arange(len(names)) + k * width, [rows[n][key] for n in names], width, label=text)
    ax.set_xticks(np.arange(len(names)) + width, [label(n) for n in names])
    ax.set_ylabel("MB (peak resident memory above the interpreter's own)")
    _save(fig, [ax], out)


def saliency_figure(args, rows: dict, out: Path, frames: int = 3) -> None:
    """Fig. 4: |d(sum of the position output) / d(input)|, the largest over colour
    channels, over each test frame, one row per network."""
    import torch

    from ..data.cache import ImageCache, PoseDataset
    from ..data.layouts import read_dataset
    from ..data.targets import targets
    from ..runtime import CheckpointModel

    plt = _plt()
    scene = read_dataset(args.format, args.data)
    test = scene.test[:: max(1, len(scene.test) // frames)][:frames]
    fig, panels = plt.subplots(len(rows), len(test), figsize=(3.2 * len(test), 3.0 * len(rows)), squeeze=False)
    for row, (n, r) in zip(panels, rows.items()):
        model = CheckpointModel(Path(r["run"]) / "last.pth", device=torch.device("cpu"))
        # Gradients of the input only (EfficientViT caches its attention biases in
        # eval mode: with their own gradients, a second frame would reuse a freed graph).
        model.model.requires_grad_(False)
        pre = model.preprocessing
        dataset = PoseDataset(ImageCache(test, pre.resize, Path(args.data) / ".effloc-cache", False),
                              targets(test, model.stats), crop=pre.crop, mean=pre.mean, std=pre.std)
        for panel, i in zip(row, range(len(test))):
            x = dataset[i][0].unsqueeze(0).requires_grad_(True)
            model.model(x)[0, :3].sum().backward()
            saliency = x.grad.abs().amax(dim=1)[0].numpy()
            image = (dataset[i][0].permute(1, 2, 0).numpy() * np.array(pre.std) + np.array(pre.mean)).clip(0, 1)
            panel.imshow(image)
            panel.imshow(saliency / (saliency.max() + 1e-12), cmap="jet", alpha=0.5)
            panel.set_xticks([])
            panel.set_yticks([])
            panel.set_title(f"{label(n)}: {test[i].name}", fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


# --- the report ---------------------------------------------------------------------------------

def seed_runs(rows: dict, noise: list[dict], network: str | None = None) -> list[dict]:
    """`network`'s runs, one per seed (none where it trained with one seed). `noise` holds the
    runs of every seed but the first, of any network; `network` defaults to the first in `rows`."""
    network = network or next(iter(rows), None)
    extra = [r for r in noise if r["network"] == network]
    return [rows[network], *extra] if extra else []


def seed_spread(rows: dict, noise: list[dict], network: str | None = None) -> dict[str, float]:
    """`network`'s errors over its seeds, max - min, per error (empty for one seed)."""
    runs = seed_runs(rows, noise, network)
    return {k: float(np.ptp([r[k] for r in runs])) for k in ERROR_KEYS} if runs else {}


def seed_means(rows: dict, noise: list[dict], network: str | None = None) -> dict[str, float]:
    """`network`'s errors averaged over its seeds, per error (empty for one seed)."""
    runs = seed_runs(rows, noise, network)
    return {k: float(np.mean([r[k] for r in runs])) for k in ERROR_KEYS} if runs else {}


def seeded_networks(rows: dict, noise: list[dict]) -> list[str]:
    """The networks trained with more than one seed, in the report's order."""
    return [n for n in rows if any(r["network"] == n for r in noise)]


def claims(rows: dict, spread: dict[str, float] | None = None,
           atloc_spread: dict[str, float] | None = None) -> list[str]:
    """Each of the paper's claims against AtLoc beside this run's ratio. `spread`: EffLoc's
    errors' run-to-run spread over seeds, `atloc_spread` AtLoc's where it has seeds too; an
    error difference inside either is not a finding, whichever way it points."""
    if "effloc" not in rows or "atloc" not in rows:
        return []
    e, a = rows["effloc"], rows["atloc"]
    lines = ["| the paper says EffLoc has | by | measured here | holds here? |", "| --- | --- | --- | --- |"]
    for text, paper, key, better, claimed in PAPER_CLAIMS:
        if key not in e or key not in a:
            continue
        if better == "less":
            change = 1.0 - e[key] / a[key]
            measured = f"{100 * abs(change):.1f} % {'less' if change >= 0 else 'more'} ({e[key]:.4g} vs {a[key]:.4g})"
        else:
            change = e[key] / a[key] - 1.0
            measured = f"{100 * change:+.1f} % ({e[key]:.4g} vs {a[key]:.4g})"
        verdict = ("yes" if change >= claimed else f"in direction, by less than {100 * claimed:.1f} %" if change > 0
                   else "**no**")
        noise, atloc_noise = (spread or {}).get(key), (atloc_spread or {}).get(key)
        widest = max((n for n in (noise, atloc_noise) if n is not None), default=None)
        if widest is not None and abs(e[key] - a[key]) <= widest:
            inside = (f"EffLoc's seed spread ({noise:.3g})" if atloc_noise is None
                      else f"AtLoc's seed spread ({atloc_noise:.3g})" if noise is None
                      else f"the seed spreads (EffLoc's {noise:.3g}, AtLoc's {atloc_noise:.3g})")
            verdict = f"not measurable: {abs(e[key] - a[key]):.3g} apart, inside {inside}"
        lines.append(f"| {text} | {paper} | {measured} | {verdict} |")
    return lines


def seed_spreads(rows: dict, noise: list[dict]) -> dict[str, dict[str, float]]:
    """Each seeded network's spread (`seed_spread`), by network, in the report's order."""
    return {n: seed_spread(rows, noise, n) for n in seeded_networks(rows, noise)}


def seeded_claims(rows: dict, noise: list[dict], spreads: dict[str, dict[str, float]] | None = None) -> list[str]:
    """The claims with every seeded network read by its seeds' mean errors, against EffLoc's
    and AtLoc's spreads (`seed_spreads`, computed where not given): a first seed against a
    first seed is one draw of each, and two draws can sit inside a spread where the means do
    not (or the other way round)."""
    spreads = seed_spreads(rows, noise) if spreads is None else spreads
    means = {n: {**r, **seed_means(rows, noise, n)} for n, r in rows.items()}
    return claims(means, spreads.get("effloc"), spreads.get("atloc"))


def report(args, rows: dict, noise: list[dict], has_served: bool) -> str:
    recipe = "each network's own recipe" if args.recipe == "own" else f"the `{args.recipe}` recipe for every network"
    if args.untrained:
        lines = [f"# The paper's comparisons: costs ({args.img_size}-pixel crops, seeded random weights)\n",
                 "What does not depend on the weights (`python -m effloc.tools.compare --untrained`); no Table I.\n"]
        claim_lines = claims(rows)
        if claim_lines:
            claim_lines = ["\n## The paper's cost claims against AtLoc\n", *claim_lines]
        return "\n".join(lines + cost_lines(args, rows, has_served) + claim_lines) + "\n"
    lines = [f"# The paper's comparisons on {args.data}\n",
             f"{args.epochs} epochs from scratch, {recipe}, {args.img_size}-pixel crops (`python -m effloc.tools.compare`); "
             f"errors on the test split, last checkpoint. Extra training flags: {' '.join(args.train_arg) or 'none'}.\n",
             "## Table I\n", "| network | median | mean | training img/s | training |", "| --- | --- | --- | --- | --- |"]
    floor = next((r["mean_pose"] for r in rows.values() if "mean_pose" in r), None)
    if floor:
        lines.append(f"| mean training pose | {floor['median_m']:.2f} m, {floor['median_deg']:.2f}° | "
                     f"{floor['mean_m']:.2f} m, {floor['mean_deg']:.2f}° | — | — |")
    seeded = seeded_networks(rows, noise)
    for n, r in rows.items():
        # Each seed a row, the first seed's named as such where the network has others.
        for run in seed_runs(rows, noise, n) or [r]:
            name = f"{label(n)}, seed {run['seed']}" if n in seeded else label(n)
            lines.append(f"| {name} | {run['median_m']:.2f} m, {run['median_deg']:.2f}° | {run['mean_m']:.2f} m, "
                         f"{run['mean_deg']:.2f}° | {run['train_images_per_s']:.1f} | "
                         f"{run['train_seconds'] / 60:.1f} min |")
    spreads = seed_spreads(rows, noise)
    for n, spread in spreads.items():
        lines.append(f"\nRun-to-run noise ({label(n)}, seeds "
                     f"{', '.join(str(r['seed']) for r in seed_runs(rows, noise, n))}, max - min): median "
                     f"{spread['median_m']:.2f} m, {spread['median_deg']:.2f}°; mean {spread['mean_m']:.2f} m, "
                     f"{spread['mean_deg']:.2f}°. A difference smaller than this is not a finding.")
    if not spreads:
        lines.append("\nOne seed per network: no run-to-run noise measured (`--seeds 2` or more).")
    lines += cost_lines(args, rows, has_served)
    claim_lines = seeded_claims(rows, noise, spreads)
    if claim_lines:
        means = [label(n) for n in ("effloc", "atloc") if n in seeded]
        lines += ["\n## The paper's claims against AtLoc\n", *claim_lines,
                  "\nSpeed is training images/s here (the paper does not say which speed it measured)."
                  + (f" Errors: {' and '.join(means)} read by the mean over {'their' if len(means) > 1 else 'its'}"
                     " seeds." if means else "")]
    lines += ["\n## Figures\n", "fig1_cost.png (Fig. 1), fig4_saliency.png (Fig. 4), fig5_convergence.png (Fig. 5), "
              "fig6_memory.png (Fig. 6)."]
    return "\n".join(lines) + "\n"


def cost_lines(args, rows: dict, has_served: bool) -> list[str]:
    """The cost table (Fig. 1, Fig. 6, speed), with INT8's columns where measured."""
    int8 = all("int8_cpu_ms_batch1" in r for r in rows.values())
    lines = ["\n## Cost (Fig. 1, Fig. 6, speed)\n",
              "| network | parameters | MACs / image | paper: parameters, FLOPs | fp32 weights | training peak, batch "
              f"{TRAINING_MEMORY_BATCH} | ONNX Runtime peak | CPU ms / image (batch 1, 4; 1 thread)"
              + (" | served p50 c=1 | served req/s c=16 | service peak RSS |" if has_served else " |"),
              "| --- | --- | --- | --- | --- | --- | --- | ---" + (" | --- | --- | --- |" if has_served else " |")]
    for n, r in rows.items():
        paper = f"{PAPER_COST[n][0]:.2f} M, {PAPER_COST[n][1]:.0f} M" if n in PAPER_COST else "—"
        cells = [label(n), f"{r['parameters'] / 1e6:.2f} M", f"{r['macs'] / 1e6:.0f} M", paper,
                 f"{r['weights_mb']:.1f} MB", f"{r['train_peak_mb']:.0f} MB", f"{r['ort_peak_mb']:.0f} MB",
                 f"{r['cpu_ms_batch1']:.1f}, {r['cpu_ms_batch4']:.1f}"]
        if has_served:
            cells += [f"{r['served_p50_ms_c1']:.1f} ms", f"{r['served_rps_c16']:.1f}", f"{r['served_peak_mb']:.0f} MB"]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append(f"\nMACs at {args.img_size} x {args.img_size} (PyTorch's FLOP counter / 2; torchstat's \"FLOPs\", "
                 "which the paper quotes, count multiply-accumulates). Memory: peak resident memory of a fresh process "
                 "above the same process without the model (ONNX Runtime: median of 3 processes).")
    if int8:
        lines += ["\nINT8 (ONNX Runtime static quantization, `effloc.export --precision int8`'s, calibrated on 32 "
                  "training frames):\n", "| network | CPU ms / image (batch 1, 4; 1 thread)"
                  + (" | served p50 c=1 | served req/s c=16 |" if has_served else " |"),
                  "| --- | ---" + (" | --- | --- |" if has_served else " |")]
        for n, r in rows.items():
            cells = [label(n), f"{r['int8_cpu_ms_batch1']:.1f}, {r['int8_cpu_ms_batch4']:.1f}"]
            if has_served:
                cells += [f"{r['int8_served_p50_ms_c1']:.1f} ms", f"{r['int8_served_rps_c16']:.1f}"]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def main(argv: list[str] | None = None) -> int:
    from ..data.layouts import FORMATS

    parser = argparse.ArgumentParser(prog="python -m effloc.tools.compare", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--format", choices=sorted(FORMATS), required=True)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--networks", default=",".join(NETWORKS),
                        help="comma-separated variants (default: effloc,posenet,mapnet,atloc)")
    parser.add_argument("--epochs", type=int, help="the same for every network (default: 50, the paper's Fig. 5)")
    parser.add_argument("--recipe", default="own", choices=["own", "effloc", "paper"],
                        help="own: each network's (a baseline's public code's, EffLoc's measured default); "
                             "effloc / paper: that recipe for every network")
    parser.add_argument("--seeds", type=int, default=1, help="training seeds of the first network (its noise; every network's with --seeds-of all)")
    parser.add_argument("--seeds-of", default="first",
                        help="which networks train --seeds seeds: the first (default; its spread is the noise) "
                             "or all (each network's spread measured, at --seeds times the training) or a "
                             "comma-separated list of --networks (a network left out keeps one seed, its row unseeded)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--img-size", type=int, help="crop size (default 256; --quick 128)")
    parser.add_argument("--quick", action="store_true", help="the CI's: 2 epochs, 128-pixel crops, no serving")
    parser.add_argument("--no-serve", action="store_true", help="skip the served latency and throughput")
    parser.add_argument("--untrained", action="store_true",
                        help="costs only (Fig. 1, Fig. 6, speed), of seeded random exports: no training, no Table I")
    parser.add_argument("--int8", action="store_true",
                        help="also quantize each export (calibrated on --data) and measure its speed")
    parser.add_argument("--train-arg", action="append", default=[], help="passed to effloc.train (repeatable)")
    parser.add_argument("--binary", default=str(ROOT / "target/release/effloc"))
    parser.add_argument("--report-only", action="store_true",
                        help="write compare.md and the figures (not Fig. 4) again from --out's compare.json, "
                             "measuring nothing")
    args = parser.parse_args(argv)
    if args.report_only:
        return rewrite_report(args)
    args.epochs = args.epochs or (2 if args.quick else 50)
    args.img_size = args.img_size or (128 if args.quick else 256)
    networks = [n.strip() for n in args.networks.split(",") if n.strip()]
    from ..model import all_variants

    unknown = [n for n in networks if n not in all_variants()]
    if unknown:
        raise SystemExit(f"--networks: unknown {', '.join(unknown)}; choose from {', '.join(all_variants())}")
    # Before any training: a misspelt list must not cost hours first.
    seeded = seeded_of(networks, args.seeds_of)
    args.out.mkdir(parents=True, exist_ok=True)

    if args.untrained:
        rows, noise = {n: untrained(args, n) for n in networks}, []
    else:
        rows = {n: train_and_evaluate(args, n, args.seed) for n in networks}
        noise = [train_and_evaluate(args, n, args.seed + k) for n in seeded for k in range(1, args.seeds)]
    serve = not (args.quick or args.no_serve)
    if serve and not (shutil.which("wrk") and Path(args.binary).is_file()):
        print("[compare] no wrk or no service binary here: served latency and throughput left out", file=sys.stderr)
        serve = False
    print("[compare] trained; measuring costs (nothing else should run now)", file=sys.stderr, flush=True)
    for n, r in rows.items():
        onnx_path = Path(r["run"]) / "model.onnx"
        r["parameters"], r["macs"] = parameters_and_macs(n, args.img_size)
        r["weights_mb"] = r["parameters"] * 4 / 1e6
        r["onnx_mb"] = onnx_path.stat().st_size / 1e6
        r["cpu_ms_batch1"] = cpu_ms_per_image(onnx_path, 1, args.img_size)
        r["cpu_ms_batch4"] = cpu_ms_per_image(onnx_path, 4, args.img_size)
        r.update(peak_memory_mb(n, onnx_path, args.img_size))
        if serve:
            r.update(served(args.binary, onnx_path))
        if args.int8:
            quantized = int8_export(args, r)
            r["int8_cpu_ms_batch1"] = cpu_ms_per_image(quantized, 1, args.img_size)
            r["int8_cpu_ms_batch4"] = cpu_ms_per_image(quantized, 4, args.img_size)
            if serve:
                r.update({f"int8_{k}": v for k, v in served(args.binary, quantized).items()})
        print(f"[compare] {label(n)}: {r['parameters'] / 1e6:.2f} M parameters, {r['macs'] / 1e6:.0f} M MACs, "
              f"{r['cpu_ms_batch1']:.1f} ms/image, ONNX Runtime peak {r['ort_peak_mb']:.0f} MB", file=sys.stderr,
              flush=True)
    (args.out / "compare.json").write_text(json.dumps({"epochs": args.epochs, "recipe": args.recipe,
                                                       "img_size": args.img_size, "train_arg": args.train_arg, "rows": rows,
                                                       "noise_runs": noise},
                                                      indent=2) + "\n")
    write_report(args, rows, noise, serve, saliency=True)
    return 0


def write_report(args, rows: dict, noise: list[dict], has_served: bool, saliency: bool) -> None:
    """The figures and compare.md into --out, and the report on stdout. `saliency`: draw
    Fig. 4 too (it runs the networks; a report written again from compare.json cannot)."""
    cost_figure(rows, args.out / "fig1_cost.png")
    if not args.untrained:
        if saliency:
            saliency_figure(args, rows, args.out / "fig4_saliency.png")
        convergence_figure(rows, args.out / "fig5_convergence.png")
    memory_figure(rows, args.out / "fig6_memory.png")
    text = report(args, rows, noise, has_served)
    (args.out / "compare.md").write_text(text)
    print(text)


def rewrite_report(args) -> int:
    """`--report-only`: the report of the measurements in `--out`, by this version's rules."""
    saved = args.out / "compare.json"
    if not saved.is_file():
        raise SystemExit(f"--report-only: {saved} is not there (run the comparison first)")
    measured = json.loads(saved.read_text())
    rows, noise = measured["rows"], measured["noise_runs"]
    args.epochs, args.recipe, args.img_size = measured["epochs"], measured["recipe"], measured["img_size"]
    # Older reports did not record the training flags: then the command line's.
    args.train_arg = measured.get("train_arg", args.train_arg)
    args.untrained = not any("median_m" in r for r in rows.values())
    served_here = all("served_rps_c16" in r for r in rows.values())
    write_report(args, rows, noise, served_here, saliency=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
