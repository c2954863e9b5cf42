"""Train EffLoc, or a baseline of the paper's comparison, on one scene.

    python -m effloc.train --format 7scenes --data DIR --out runs/room [--variant effloc|posenet|mapnet|atloc]
                           [--recipe effloc|paper|posenet|mapnet|atloc] [--epochs N] [--from-scratch] [--resume]

The baselines (effloc/baselines.py) train through the same readers, crops, validation
and checkpoints; each defaults to its public code's recipe (effloc/recipes.py), and
`mapnet` trains on tuples of frames of a walk with MapNet's relative-pose terms.

Recipes (effloc/recipes.py; any flag given wins over the recipe):
- `effloc` (default; `python -m effloc.ablation` measures it, models/RESULTS.md "Training defaults"):
  AdamW, lr 1e-3 cosine per epoch, weight decay 3.5e-2, dropout 0.1 (0.5 for `tiny`),
  340 epochs, batch 32, the eq. 7 loss with learnable weights starting at AtLoc's alpha =
  0, beta = -3, no ColorJitter.
- `paper`: shared/paper/effloc.tex's Implementation details exactly: batch 64, dropout
  0.5, alpha = -5, beta = -1, ColorJitter(0.7, 0.7, 0.7, 0.5), the rest as above.
- `posenet`, `mapnet`, `atloc`: the baselines' public code's (Adam, constant lr; each
  baseline's default).
Both: random 256 crops of the Resize(256) image for training (`--crop-shift` bounds how far
off the centre, `--focal-length` turns each crop's rotation label with it), centre crops for
validation; alpha and beta are optimised with the network, without weight decay (it would
pull them towards 0).

Initialisation, as in the paper: the backbone starts from timm's ImageNet-1K weights of
the variant (`--pretrained`, the default where timm has weights for the variant and they
can be had: downloaded once into the Hugging Face cache). Without a network, say where
they are (`--init-backbone FILE`, a timm checkpoint, loaded through the same timm call)
or train `--from-scratch`. `tiny` has no ImageNet weights and always starts from scratch.

Validation, and the choice of best.pth, use the validation split (7-Scenes'
ValSplit.txt, --val-sequences, or else the last --val-fraction of every training
sequence, held out from training), never the test split unless `--validate-on test`.

Writes to --out: pose_stats.txt (AtLoc's, from the training split), config.json,
train_log.csv (one row per epoch: loss, alpha, beta, learning rate, validation median
and mean errors, images/s), last.pth (every epoch, what --resume continues from),
epoch_NNN.pth every --save-every epochs, best.pth (lowest validation median position
error) and summary.json. Images are decoded and resized once into --cache.

On a GPU it uses CUDA and mixed precision (bf16 where supported, else fp16 with a
gradient scaler); on a CPU with bf16 matrix units (AMX, AVX512-BF16) bf16 autocast.
Validation always runs in float32. Under torchrun it trains data-parallel (DistributedDataParallel;
NCCL on GPUs, gloo on CPUs): each rank reads its shard, rank 0 alone validates and
writes the log and checkpoints.

    torchrun --nproc-per-node 2 -m effloc.train ...
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from PIL import Image
from torch import nn

from .backbone import InitError, initialise_backbone
from .baselines import BASELINES
from .data.cache import ImageCache, PoseDataset, TupleDataset
from .data.frame import DatasetError
from .data.layouts import dataset_options, read_dataset
from .data.targets import PoseStats, poses_from_output, targets
from .distributed import Distributed, Objective, log, setup_distributed, weights_digest
from .loss import EffLocLoss, MapNetLoss
from .model import build_model, network_label
from .recipes import describe
from .runtime import pose_errors, predict, summarize
from .train_options import apply_recipe, build_parser

LOG_COLUMNS = ["epoch", "lr", "loss", "alpha", "beta", "val_median_m", "val_median_deg", "val_mean_m",
               "val_mean_deg", "images_per_s", "epoch_seconds"]


def cpu_has_bf16_matmul() -> bool:
    """AMX-BF16 / AVX512-BF16: bf16 autocast then trains EffLoc ~1.7x faster on CPU
    (measured here: 28 vs 16 images/s at batch 64, Sapphire Rapids, 2 cores)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line, with the recipe's values where it left them out."""
    return apply_recipe(build_parser(__doc__).parse_args(argv))


def crop_focal_lengths(frames, resize: int, focal_length: float | None) -> list[float] | None:
    """`--focal-length` in each cached image's pixels (the cache resizes the shorter side to
    `resize`); None without one."""
    if focal_length is None:
        return None
    scales = []
    for frame in frames:
        with Image.open(frame.image) as img:  # the header only
            scales.append(resize / min(img.size))
    return [focal_length * s for s in scales]


def lr_factor(step: int, epochs: int, steps_per_epoch: int, schedule: str, warmup_epochs: float) -> float:
    """The learning rate at optimiser step `step` over the peak: a linear warm-up over
    `warmup_epochs`, then cosine decay to 0 at the end, evaluated once per epoch (the
    paper's CosineAnnealingLR(T_max=epochs), stepped after each epoch) or per step."""
    warmup = warmup_epochs * steps_per_epoch
    if step < warmup:
        return (step + 1) / warmup
    if schedule == "constant":
        return 1.0
    position = step // steps_per_epoch if schedule == "epoch" else step / steps_per_epoch
    return 0.5 * (1.0 + math.cos(math.pi * min(position, epochs) / epochs))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    d = setup_distributed()
    try:
        return train(args, d)
    except (DatasetError, InitError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        if d.enabled:
            dist.destroy_process_group()


@dataclass
class Run:
    """Everything one training run holds: made once by `setup`, then advanced by
    `train_one_epoch`, judged by `validate` and kept by `save_checkpoints`."""

    args: argparse.Namespace
    d: Distributed
    device: torch.device
    amp_dtype: torch.dtype | None  # None: float32
    out: Path
    stats: PoseStats
    held_out: list
    train_set: PoseDataset
    val_set: PoseDataset
    loader: torch.utils.data.DataLoader
    sampler: torch.utils.data.DistributedSampler | None
    generator: torch.Generator
    model: nn.Module
    criterion: nn.Module
    wrapped: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    scaler: torch.amp.GradScaler
    info: dict
    config: dict
    start_epoch: int = 1
    best: float = math.inf

    @property
    def progress(self) -> bool:
        return not self.args.no_progress and self.d.main

    @property
    def last(self) -> Path:
        return self.out / "last.pth"

    def checkpoint(self, epoch: int) -> dict:
        return {"model_state_dict": self.model.state_dict(), "criterion": self.criterion.state_dict(),
                "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "scaler": self.scaler.state_dict(), "best_val_median_m": self.best, "config": self.config,
                "effloc": {**self.info, "epoch": epoch}}


def choose_device(args: argparse.Namespace, d: Distributed) -> tuple[torch.device, torch.dtype | None]:
    if args.device:
        device = torch.device(args.device)
    elif torch.cuda.is_available():
        device = torch.device("cuda", d.local_rank)
    else:
        device = torch.device("cpu")
    use_amp = args.amp == "on" or (args.amp == "auto" and (device.type == "cuda" or cpu_has_bf16_matmul()))
    amp_dtype = torch.bfloat16 if (device.type != "cuda" or torch.cuda.is_bf16_supported()) else torch.float16
    return device, amp_dtype if use_amp else None


def setup(args: argparse.Namespace, d: Distributed) -> Run:
    """The data, the network and its optimiser, resumed from last.pth with --resume;
    config.json and the log's header for a new run."""
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    device, amp_dtype = choose_device(args, d)
    if args.batch_size % d.world:
        raise SystemExit(f"--batch-size {args.batch_size} is not divisible by the {d.world} ranks")
    resize = args.resize or args.img_size
    progress = not args.no_progress and d.main

    model = build_model(args.variant, img_size=args.img_size, dropout=args.dropout)
    init = initialise_backbone(model, args) if not args.resume else "resumed"  # before any slow work
    scene = read_dataset(args.format, args.data, **dataset_options(args))
    for note in scene.notes:
        log(d, f"note: {note}")
    held_out = scene.split(args.validate_on)
    if args.val_every > 0 and not held_out:
        raise DatasetError(f"{args.data}: the {args.validate_on} split is empty: nothing to validate on "
                           f"(--val-sequences SEQ, --val-fraction F, or --val-every 0)")
    stats = PoseStats.of(scene.train)
    out: Path = args.out
    cache_dir = args.cache or Path(args.data) / ".effloc-cache"
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
        stats.save(out / "pose_stats.txt")
        # Rank 0 decodes; the others wait and then read the finished cache.
        ImageCache(scene.train, resize, cache_dir, progress)
        ImageCache(held_out, resize, cache_dir, progress)
    d.barrier()
    jitter = tuple(args.color_jitter) if args.color_jitter else None
    train_set = PoseDataset(ImageCache(scene.train, resize, cache_dir, False), targets(scene.train, stats),
                            crop=args.img_size, train=True, color_jitter=jitter,
                            max_shift=None if args.crop_shift == "any" else args.crop_shift,
                            focal_px=crop_focal_lengths(scene.train, resize, args.focal_length))
    val_set = PoseDataset(ImageCache(held_out, resize, cache_dir, False), targets(held_out, stats), crop=args.img_size)
    tuples = args.variant in BASELINES and BASELINES[args.variant].samples == "tuples"
    if tuples:
        train_set = TupleDataset(train_set, [f.sequence for f in scene.train], args.tuple_steps, args.tuple_skip)

    workers = args.workers if args.workers is not None else max(0, min(4, (os.cpu_count() or 1) - 1))
    per_rank_batch = args.batch_size // d.world
    sampler = torch.utils.data.DistributedSampler(train_set, d.world, d.rank, shuffle=True, seed=args.seed) \
        if d.enabled else None
    generator = torch.Generator().manual_seed(args.seed)
    loader = torch.utils.data.DataLoader(
        train_set, batch_size=per_rank_batch, shuffle=sampler is None, sampler=sampler, generator=generator,
        # Not persistent: workers are re-seeded from `generator` every epoch, which is
        # what makes a resumed run repeat an uninterrupted one exactly.
        num_workers=workers, pin_memory=device.type == "cuda",
        # A last batch of one image would break BatchNorm's batch statistics.
        drop_last=len(train_set) // d.world % per_rank_batch == 1)

    criterion = (MapNetLoss(args.alpha, args.beta, args.gamma, learn_weights=not args.no_learn_weights) if tuples
                 else EffLocLoss(args.alpha, args.beta, learn_weights=not args.no_learn_weights))
    objective = Objective(model, criterion).to(device)
    optimizer = {"adamw": torch.optim.AdamW, "adam": torch.optim.Adam}[args.optimizer]([
        {"params": model.parameters()},
        {"params": criterion.parameters(), "weight_decay": 0.0},
    ], lr=args.lr, weight_decay=args.weight_decay)
    steps_per_epoch = len(loader)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_factor(step, args.epochs, steps_per_epoch, args.schedule, args.warmup_epochs))
    scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)
    wrapped = nn.parallel.DistributedDataParallel(objective, device_ids=[device.index] if device.type == "cuda"
                                                  else None) if d.enabled else objective

    scene_name = args.scene or "-".join(filter(None, [Path(args.data).resolve().name, args.robotcar_split]))
    info = {"variant": args.variant, "img_size": args.img_size, "resize": resize, "scene": scene_name,
            "pose_stats": {"mean": stats.as_lists()[0], "std": stats.as_lists()[1]}, "format": args.format,
            "data": str(args.data)}
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    run = Run(args, d, device, amp_dtype, out, stats, held_out, train_set, val_set, loader, sampler, generator,
              model, criterion, wrapped, optimizer, scheduler, scaler, info, config)
    if args.resume:
        init = resume(run)
    elif d.main:
        (out / "config.json").write_text(json.dumps({**config, "world_size": d.world, "device": str(device),
                                                     "amp": str(amp_dtype) if amp_dtype else "off",
                                                     "init": init}, indent=2) + "\n")
    log_path = out / "train_log.csv"
    if d.main and (not args.resume or not log_path.is_file()):
        with open(log_path, "w", newline="") as f:
            csv.writer(f, lineterminator="\n").writerow(LOG_COLUMNS)
    elif d.main:
        keep_logged_epochs_before(log_path, run.start_epoch)
    log(d, f"recipe {describe(args.recipe, args.variant)}; as run: alpha {args.alpha:g} / beta {args.beta:g}, lr {args.lr:g} "
           f"({'constant' if args.schedule == 'constant' else args.schedule + ' cosine'}), dropout {args.dropout:g}")
    log(d, f"{network_label(args.variant)} ({args.variant}) {init} on {device}{' x' + str(d.world) if d.enabled else ''}"
           f"{', ' + str(amp_dtype).removeprefix('torch.') + ' autocast' if amp_dtype else ''}: "
           f"{len(train_set)} training / {len(val_set)} validation images ({args.validate_on} split), "
           f"batch {args.batch_size}, epochs {run.start_epoch}..{args.epochs}, color jitter {jitter or 'off'}, "
           f"crops {'anywhere' if args.crop_shift == 'any' else f'within {args.crop_shift} px of the centre'}"
           f"{f', rotation labels turned with the crop (f = {args.focal_length:g} px)' if args.focal_length else ''}")
    return run


def keep_logged_epochs_before(log_path: Path, start_epoch: int) -> None:
    """A run stopped between writing an epoch's log row and its checkpoint repeats that
    epoch when resumed: its first row goes, so each epoch is logged once."""
    with open(log_path, newline="") as f:
        rows = list(csv.reader(f))
    kept = [rows[0]] + [r for r in rows[1:] if r and int(r[0]) < start_epoch]
    if len(kept) != len(rows):
        with open(log_path, "w", newline="") as f:
            csv.writer(f, lineterminator="\n").writerows(kept)


def resume(run: Run) -> str:
    """Continues from last.pth: weights, loss weights, optimiser, schedule and the best so far."""
    if not run.last.is_file():
        raise SystemExit(f"{run.last}: nothing to resume from")
    ckpt = torch.load(run.last, map_location="cpu", weights_only=True)
    planned = ckpt["config"]["epochs"]
    if planned != run.args.epochs:
        # The cosine schedule is fixed by the epoch count the run started with.
        raise SystemExit(f"{run.last}: this run's schedule spans {planned} epochs; resume with --epochs {planned}")
    run.model.load_state_dict(ckpt["model_state_dict"])
    run.criterion.load_state_dict(ckpt["criterion"])
    run.optimizer.load_state_dict(ckpt["optimizer"])
    run.scheduler.load_state_dict(ckpt["scheduler"])
    run.scaler.load_state_dict(ckpt["scaler"])
    run.start_epoch, run.best = ckpt["effloc"]["epoch"] + 1, ckpt["best_val_median_m"]
    return f"resumed from {run.last} (epoch {run.start_epoch - 1})"


def train_one_epoch(run: Run, epoch: int) -> dict:
    """One pass over the training set; the log row's training columns."""
    from tqdm import tqdm

    args = run.args
    # Every random choice of an epoch (order, crops, jitter, dropout) follows from
    # (seed, epoch) alone, so --resume continues exactly where the run stopped.
    torch.manual_seed(args.seed * 100_003 + epoch)
    run.generator.manual_seed(args.seed * 100_003 + epoch)
    if run.sampler is not None:
        run.sampler.set_epoch(epoch)
    run.wrapped.train()
    lr = run.optimizer.param_groups[0]["lr"]  # this epoch's first step's (the whole epoch's, per epoch)
    started = time.perf_counter()
    total, seen = 0.0, 0
    bar = tqdm(run.loader, desc=f"epoch {epoch}/{args.epochs}", unit="batch", leave=False, disable=not run.progress,
               file=sys.stderr)
    for x, target in bar:
        x, target = x.to(run.device, non_blocking=True), target.to(run.device, non_blocking=True)
        autocast = torch.autocast(run.device.type, dtype=run.amp_dtype) if run.amp_dtype else nullcontext()
        with autocast:
            loss = run.wrapped(x, target)
        run.optimizer.zero_grad(set_to_none=True)
        run.scaler.scale(loss).backward()
        if args.max_grad_norm:
            run.scaler.unscale_(run.optimizer)
            nn.utils.clip_grad_norm_(run.model.parameters(), args.max_grad_norm)
        run.scaler.step(run.optimizer)
        run.scaler.update()
        run.scheduler.step()
        images = len(x) * (x.shape[1] if x.dim() == 5 else 1)  # a tuple is several images
        total += loss.item() * images
        seen += images
        bar.set_postfix(loss=f"{total / seen:.3f}")
    bar.close()
    seconds = time.perf_counter() - started
    loss_sum = torch.tensor([total, seen], dtype=torch.float64)
    if run.d.enabled:
        dist.all_reduce(loss_sum)
    return {"epoch": epoch, "lr": f"{lr:.6g}", "loss": f"{loss_sum[0] / loss_sum[1]:.5f}",
            "alpha": f"{run.criterion.alpha.item():.4f}", "beta": f"{run.criterion.beta.item():.4f}",
            "images_per_s": f"{float(loss_sum[1]) / seconds:.1f}", "epoch_seconds": f"{seconds:.1f}"}


def validate(run: Run) -> dict:
    """Median and mean errors on the held-out split, in float32."""
    run.model.eval()
    raw = predict(lambda b: run.model(b.to(run.device)).float().detach().cpu().numpy(), run.val_set,
                  run.args.batch_size // run.d.world)
    return summarize(*pose_errors(*poses_from_output(torch.from_numpy(raw), run.stats), run.held_out))


def save_checkpoints(run: Run, epoch: int, improved: bool) -> None:
    """last.pth every epoch (atomically), best.pth when validation improved, epoch_NNN.pth
    every --save-every."""
    state = run.checkpoint(epoch)
    if improved:
        torch.save(state, run.out / "best.pth")
    torch.save(state, run.out / "last.pth.partial")
    os.replace(run.out / "last.pth.partial", run.last)  # never a half-written last.pth
    if run.args.save_every and epoch % run.args.save_every == 0:
        torch.save(state, run.out / f"epoch_{epoch:03d}.pth")


def finish(run: Run, final_epoch: int) -> None:
    """summary.json, with every rank's digest of the final weights."""
    d = run.d
    digests = [None] * d.world
    if d.enabled:
        # Parameters agree by construction (averaged gradients); BatchNorm statistics
        # are rank 0's broadcast at each forward, then updated locally by it, so take
        # rank 0's, as DDP would at the next step, and as every checkpoint holds.
        for buffer in run.model.buffers():
            dist.broadcast(buffer.data, 0)
        digest = weights_digest(run.model)
        dist.all_gather_object(digests, digest)
    else:
        digest = weights_digest(run.model)
        digests = [digest]
    if d.main:
        summary = {"epochs": run.args.epochs, "last_epoch": final_epoch, "best_val_median_m": run.best,
                   "final_weights_digest": digest, "rank_weight_digests": digests, "world_size": d.world,
                   "last": str(run.last)}
        (run.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        log(d, f"done: {run.out} (best validation median {run.best:.3f} m)")


def train(args: argparse.Namespace, d: Distributed) -> int:
    run = setup(args, d)
    final_epoch = min(args.epochs, args.stop_after or args.epochs)
    for epoch in range(run.start_epoch, final_epoch + 1):
        row = train_one_epoch(run, epoch)
        if d.main:
            message = f"epoch {epoch}: loss {row['loss']}, {row['images_per_s']} img/s"
            improved = False
            if args.val_every > 0 and (epoch % args.val_every == 0 or epoch == args.epochs):
                s = validate(run)
                row.update({k: f"{s[k.removeprefix('val_')]:.4f}" for k in LOG_COLUMNS if k.startswith("val_")})
                message += f", validation median {s['median_m']:.3f} m / {s['median_deg']:.2f} deg"
                improved = s["median_m"] < run.best
                run.best = min(run.best, s["median_m"])
            with open(run.out / "train_log.csv", "a", newline="") as f:
                csv.writer(f, lineterminator="\n").writerow([row.get(k, "") for k in LOG_COLUMNS])
            save_checkpoints(run, epoch, improved)
            log(d, message)
        d.barrier()
    finish(run, final_epoch)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
