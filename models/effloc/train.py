"""Train EffLoc on one scene with the paper's recipe.

    python -m effloc.train --format 7scenes --data DIR --out runs/room [--variant effloc]
                           [--epochs 340] [--batch-size 64] [--resume]

Defaults are the paper's (Implementation details): from scratch, 340 epochs, AdamW,
cosine schedule from lr 1e-3, weight decay 3.5e-2, batch 64, dropout 0.5, the eq. 7
loss with learnable alpha = -5, beta = -1 (optimised with the network, without weight
decay, which would pull them towards 0), ColorJitter(0.7, 0.7, 0.7, 0.5) (the paper
uses it for RobotCar; --no-color-jitter turns it off), random 256 crops of the
Resize(256) image for training, centre crops for validation.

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
import hashlib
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
from torch import nn

from .data.cache import ImageCache, PoseDataset
from .data.frame import DatasetError
from .data.layouts import FORMATS, add_dataset_options, dataset_options, read_dataset
from .data.targets import PoseStats, poses_from_output, targets
from .evaluate import pose_errors, predict, summarize
from .loss import EffLocLoss
from .model import VARIANTS, EffLoc

LOG_COLUMNS = ["epoch", "lr", "loss", "alpha", "beta", "val_median_m", "val_median_deg", "val_mean_m",
               "val_mean_deg", "images_per_s", "epoch_seconds"]


@dataclass
class Distributed:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()


def setup_distributed() -> Distributed:
    """torchrun sets WORLD_SIZE / RANK / LOCAL_RANK; without them, one process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Distributed()
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend)
    d = Distributed(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))
    if torch.cuda.is_available():
        torch.cuda.set_device(d.local_rank)
    return d


class Objective(nn.Module):
    """The network and its loss as one module, so that DistributedDataParallel also
    averages the gradients of the learnable alpha and beta across ranks."""

    def __init__(self, model: EffLoc, criterion: EffLocLoss):
        super().__init__()
        self.model, self.criterion = model, criterion

    def forward(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return self.criterion(self.model(x).float(), target)


def cpu_has_bf16_matmul() -> bool:
    """AMX-BF16 / AVX512-BF16: bf16 autocast then trains EffLoc ~1.7x faster on CPU
    (measured here: 28 vs 16 images/s at batch 64, Sapphire Rapids, 2 cores)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def weights_digest(model: nn.Module) -> str:
    h = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m effloc.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--format", choices=sorted(FORMATS), required=True, help="dataset layout")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--out", required=True, type=Path, help="run folder: log, checkpoints, pose_stats.txt")
    p.add_argument("--scene", help="scene name for the export (default: the dataset folder's name)")
    p.add_argument("--variant", choices=sorted(VARIANTS), default="effloc")
    p.add_argument("--epochs", type=int, default=340)
    p.add_argument("--batch-size", type=int, default=64, help="per step, over all ranks")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=3.5e-2)
    p.add_argument("--dropout", type=float, default=0.5)
    p.add_argument("--alpha", type=float, default=-5.0, help="initial position weight of eq. 7")
    p.add_argument("--beta", type=float, default=-1.0, help="initial rotation weight of eq. 7")
    p.add_argument("--no-learn-weights", action="store_true", help="keep alpha and beta fixed")
    p.add_argument("--color-jitter", type=float, nargs=4, default=[0.7, 0.7, 0.7, 0.5],
                   metavar=("BRIGHTNESS", "CONTRAST", "SATURATION", "HUE"))
    p.add_argument("--no-color-jitter", action="store_true")
    p.add_argument("--img-size", type=int, default=256, help="crop size (the network's input)")
    p.add_argument("--resize", type=int, help="shorter side before cropping (default: img-size)")
    p.add_argument("--val-every", type=int, default=1, help="validate every N epochs (0: never)")
    p.add_argument("--save-every", type=int, default=20, help="keep epoch_NNN.pth every N epochs (0: never)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pth (same schedule, same result "
                   "as an uninterrupted run)")
    p.add_argument("--stop-after", type=int, metavar="EPOCH",
                   help="end this run after EPOCH (the schedule still spans --epochs; --resume continues)")
    p.add_argument("--init-backbone", help="local timm checkpoint for the backbone (e.g. ImageNet weights)")
    p.add_argument("--workers", type=int, default=None, help="data-loader workers (default: min(4, cores - 1))")
    p.add_argument("--cache", type=Path, help="image cache folder (default: DATA/.effloc-cache)")
    p.add_argument("--device", help="cpu, cuda, cuda:1 (default: cuda when available)")
    p.add_argument("--amp", choices=["auto", "on", "off"], default="auto",
                   help="mixed precision: auto = on CUDA, and on CPUs with bf16 matrix units (AMX / AVX512-BF16)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    add_dataset_options(p)
    return p.parse_args(argv)


def load_backbone(model: EffLoc, path: str) -> str:
    """timm weights into the backbone; the classifier head is ignored."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("state_dict", "model", "model_state_dict"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    state = {k.removeprefix("module.").removeprefix("backbone."): v for k, v in state.items()
             if not k.removeprefix("module.").startswith("head.")}
    try:
        missing, unexpected = model.backbone.load_state_dict(state, strict=False)
    except RuntimeError as e:  # shapes of another configuration
        first = next((line.strip() for line in str(e).splitlines()[1:] if line.strip()), str(e))
        raise SystemExit(f"{path}: does not match EffLoc '{model.variant}''s backbone: {first}") from None
    # The attention bias index tables are buffers built from the configuration.
    missing = [k for k in missing if "attention_bias_idxs" not in k]
    if missing or len(unexpected) > 0:
        raise SystemExit(f"{path}: does not match EffLoc '{model.variant}''s backbone: missing {missing[:4]}, "
                         f"unexpected {unexpected[:4]}")
    return f"backbone from {path} ({len(state)} tensors)"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    d = setup_distributed()
    try:
        return train(args, d)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        if d.enabled:
            dist.destroy_process_group()


def log(d: Distributed, message: str) -> None:
    if d.main:
        print(f"[train] {message}", file=sys.stderr, flush=True)


def train(args: argparse.Namespace, d: Distributed) -> int:
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    if args.device:
        device = torch.device(args.device)
    elif torch.cuda.is_available():
        device = torch.device("cuda", d.local_rank)
    else:
        device = torch.device("cpu")
    use_amp = args.amp == "on" or (args.amp == "auto" and (device.type == "cuda" or cpu_has_bf16_matmul()))
    amp_dtype = torch.bfloat16 if (device.type != "cuda" or torch.cuda.is_bf16_supported()) else torch.float16
    if args.batch_size % d.world:
        raise SystemExit(f"--batch-size {args.batch_size} is not divisible by the {d.world} ranks")
    resize = args.resize or args.img_size
    progress = not args.no_progress and d.main

    scene = read_dataset(args.format, args.data, **dataset_options(args))
    for note in scene.notes:
        log(d, f"note: {note}")
    stats = PoseStats.of(scene.train)
    out: Path = args.out
    cache_dir = args.cache or Path(args.data) / ".effloc-cache"
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
        stats.save(out / "pose_stats.txt")
        # Rank 0 decodes; the others wait and then read the finished cache.
        ImageCache(scene.train, resize, cache_dir, progress)
        ImageCache(scene.test, resize, cache_dir, progress)
    d.barrier()
    train_cache = ImageCache(scene.train, resize, cache_dir, False)
    val_cache = ImageCache(scene.test, resize, cache_dir, False)
    jitter = None if args.no_color_jitter else tuple(args.color_jitter)
    train_set = PoseDataset(train_cache, targets(scene.train, stats), crop=args.img_size, train=True,
                            color_jitter=jitter)
    val_set = PoseDataset(val_cache, targets(scene.test, stats), crop=args.img_size)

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

    model = EffLoc(args.variant, img_size=args.img_size, dropout=args.dropout)
    init = "from scratch"
    if args.init_backbone:
        init = load_backbone(model, args.init_backbone)
    criterion = EffLocLoss(args.alpha, args.beta, learn_weights=not args.no_learn_weights)
    objective = Objective(model, criterion).to(device)
    optimizer = torch.optim.AdamW([
        {"params": model.parameters()},
        {"params": criterion.parameters(), "weight_decay": 0.0},
    ], lr=args.lr, weight_decay=args.weight_decay)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=args.epochs)
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp and amp_dtype == torch.float16)

    start_epoch, best = 1, math.inf
    last = out / "last.pth"
    if args.resume:
        if not last.is_file():
            raise SystemExit(f"{last}: nothing to resume from")
        ckpt = torch.load(last, map_location="cpu", weights_only=True)
        planned = ckpt["config"]["epochs"]
        if planned != args.epochs:
            # The cosine schedule is fixed by the epoch count the run started with.
            raise SystemExit(f"{last}: this run's schedule spans {planned} epochs; resume with --epochs {planned}")
        model.load_state_dict(ckpt["model_state_dict"])
        criterion.load_state_dict(ckpt["criterion"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        scaler.load_state_dict(ckpt["scaler"])
        start_epoch, best = ckpt["effloc"]["epoch"] + 1, ckpt["best_val_median_m"]
        init = f"resumed from {last} (epoch {start_epoch - 1})"
    wrapped = nn.parallel.DistributedDataParallel(objective, device_ids=[device.index] if device.type == "cuda"
                                                  else None) if d.enabled else objective

    scene_name = args.scene or "-".join(filter(None, [Path(args.data).resolve().name, args.robotcar_split]))
    info = {"variant": args.variant, "img_size": args.img_size, "resize": resize, "scene": scene_name,
            "pose_stats": {"mean": stats.as_lists()[0], "std": stats.as_lists()[1]}, "format": args.format,
            "data": str(args.data)}
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    if d.main and not args.resume:
        (out / "config.json").write_text(json.dumps({**config, "world_size": d.world, "device": str(device),
                                                     "amp": str(amp_dtype) if use_amp else "off",
                                                     "init": init}, indent=2) + "\n")
    log_path = out / "train_log.csv"
    if d.main and (not args.resume or not log_path.is_file()):
        with open(log_path, "w", newline="") as f:
            csv.writer(f, lineterminator="\n").writerow(LOG_COLUMNS)
    log(d, f"EffLoc {args.variant} {init} on {device}{' x' + str(d.world) if d.enabled else ''}"
           f"{', ' + str(amp_dtype).removeprefix('torch.') + ' autocast' if use_amp else ''}: "
           f"{len(train_set)} training / {len(val_set)} validation images, batch {args.batch_size}, "
           f"epochs {start_epoch}..{args.epochs}, color jitter {jitter or 'off'}")

    def checkpoint(epoch: int) -> dict:
        return {"model_state_dict": model.state_dict(), "criterion": criterion.state_dict(),
                "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                "scaler": scaler.state_dict(), "best_val_median_m": best, "config": config,
                "effloc": {**info, "epoch": epoch}}

    from tqdm import tqdm

    final_epoch = min(args.epochs, args.stop_after or args.epochs)
    for epoch in range(start_epoch, final_epoch + 1):
        # Every random choice of an epoch (order, crops, jitter, dropout) follows from
        # (seed, epoch) alone, so --resume continues exactly where the run stopped.
        torch.manual_seed(args.seed * 100_003 + epoch)
        generator.manual_seed(args.seed * 100_003 + epoch)
        if sampler is not None:
            sampler.set_epoch(epoch)
        wrapped.train()
        started = time.perf_counter()
        total, seen = 0.0, 0
        bar = tqdm(loader, desc=f"epoch {epoch}/{args.epochs}", unit="batch", leave=False, disable=not progress,
                   file=sys.stderr)
        for x, target in bar:
            x, target = x.to(device, non_blocking=True), target.to(device, non_blocking=True)
            autocast = torch.autocast(device.type, dtype=amp_dtype) if use_amp else nullcontext()
            with autocast:
                loss = wrapped(x, target)
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(optimizer)
            scaler.update()
            total += loss.item() * len(x)
            seen += len(x)
            bar.set_postfix(loss=f"{total / seen:.3f}")
        bar.close()
        seconds = time.perf_counter() - started
        lr = optimizer.param_groups[0]["lr"]
        scheduler.step()
        loss_mean = torch.tensor([total, seen], dtype=torch.float64)
        if d.enabled:
            dist.all_reduce(loss_mean)
        row = {"epoch": epoch, "lr": f"{lr:.6g}", "loss": f"{loss_mean[0] / loss_mean[1]:.5f}",
               "alpha": f"{criterion.alpha.item():.4f}", "beta": f"{criterion.beta.item():.4f}",
               "images_per_s": f"{float(loss_mean[1]) / seconds:.1f}", "epoch_seconds": f"{seconds:.1f}"}
        validate = args.val_every > 0 and (epoch % args.val_every == 0 or epoch == args.epochs)
        if d.main:
            message = f"epoch {epoch}: loss {row['loss']}, {row['images_per_s']} img/s"
            if validate:
                model.eval()
                raw = predict(lambda b: model(b.to(device)).float().detach().cpu().numpy(), val_set, per_rank_batch)
                s = summarize(*pose_errors(*poses_from_output(torch.from_numpy(raw), stats), scene.test))
                row.update({k: f"{s[k.removeprefix('val_')]:.4f}" for k in LOG_COLUMNS if k.startswith("val_")})
                message += f", validation median {s['median_m']:.3f} m / {s['median_deg']:.2f} deg"
                if s["median_m"] < best:
                    best = s["median_m"]
                    torch.save(checkpoint(epoch), out / "best.pth")
            with open(log_path, "a", newline="") as f:
                csv.writer(f, lineterminator="\n").writerow([row.get(k, "") for k in LOG_COLUMNS])
            torch.save(checkpoint(epoch), out / "last.pth.partial")
            os.replace(out / "last.pth.partial", last)  # never a half-written last.pth
            if args.save_every and epoch % args.save_every == 0:
                torch.save(checkpoint(epoch), out / f"epoch_{epoch:03d}.pth")
            log(d, message)
        d.barrier()

    digests = [None] * d.world
    if d.enabled:
        # Parameters agree by construction (averaged gradients); BatchNorm statistics
        # are rank 0's broadcast at each forward, then updated locally by it, so take
        # rank 0's, as DDP would at the next step, and as every checkpoint holds.
        for buffer in model.buffers():
            dist.broadcast(buffer.data, 0)
        digest = weights_digest(model)
        dist.all_gather_object(digests, digest)
    else:
        digest = weights_digest(model)
        digests = [digest]
    if d.main:
        summary = {"epochs": args.epochs, "last_epoch": final_epoch, "best_val_median_m": best,
                   "final_weights_digest": digest, "rank_weight_digests": digests, "world_size": d.world,
                   "last": str(last)}
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        log(d, f"done: {out} (best validation median {best:.3f} m)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
