"""`regiontx train`: fit a region-growing network on simulated shards.

Adam; loss = BCE on the add decisions (neighbours) + balanced BCE on the remove decisions
(inliers: mean over positives + mean over negatives, as LRGNet). Every epoch: validation
(loss, add/remove accuracy and F1), `RUN_DIR/last.pt` (full state for `--resume`),
`RUN_DIR/history.csv` and `RUN_DIR/loss.png`, and the inference weights at `--out` whenever
the validation loss improves. Seeded per epoch, so a resumed run continues exactly as an
uninterrupted one would. Progress is a tqdm bar on a terminal and one timestamped line per
`--log-every` seconds otherwise, so `nohup regiontx train ... > log &` logs sensibly.

    regiontx train --data runs/shards/train --val runs/shards/val --arch region-transformer \\
        --config small --out model/weights/region-transformer.pt --epochs 20
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import math
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from model.nn.network import (
    ARCHS,
    DEFAULT_CONFIG,
    WeightsError,
    build_network,
    config_for,
    load_weights,
    parameter_count,
    resolve_device,
    save_weights,
)
from model.training.shard_reader import Batch, SampleSource, ShardError, ShardSet, open_shard_dirs

CHECKPOINT_VERSION = 1
HISTORY_FIELDS = (
    "epoch",
    "samples_seen",
    "wall_s",
    "lr",
    "train_loss",
    "train_add_loss",
    "train_remove_loss",
    "val_loss",
    "val_add_loss",
    "val_remove_loss",
    "val_add_acc",
    "val_add_f1",
    "val_remove_acc",
    "val_remove_f1",
)


class TrainError(ValueError):
    """Training cannot start or continue; the message says why."""


# ---------------------------------------------------------------------------------- losses


def region_loss(
    remove_logits: Tensor, add_logits: Tensor, remove: Tensor, add: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Return (total, add term, remove term): BCE on add + balanced BCE on remove.

    The remove term is the mean BCE over inliers labelled "remove" plus the mean over those
    labelled "keep" (a term is 0 when the batch has no such points), so the rare removals
    are not drowned by the many kept inliers.
    """
    add_loss = nn.functional.binary_cross_entropy_with_logits(add_logits, add)
    per_point = nn.functional.binary_cross_entropy_with_logits(
        remove_logits, remove, reduction="none"
    )
    positive = remove > 0.5
    n_pos = positive.sum()
    n_neg = positive.numel() - n_pos
    pos_term = (per_point * positive).sum() / n_pos.clamp(min=1)
    neg_term = (per_point * ~positive).sum() / n_neg.clamp(min=1)
    remove_loss = pos_term + neg_term
    return add_loss + remove_loss, add_loss, remove_loss


@dataclass
class DecisionCounts:
    """Confusion counts of thresholded (p > 0.5) decisions."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    tn: int = 0

    def update(self, logits: Tensor, labels: Tensor) -> None:
        """Add the counts of one batch."""
        pred = logits > 0
        truth = labels > 0.5
        self.tp += int((pred & truth).sum())
        self.fp += int((pred & ~truth).sum())
        self.fn += int((~pred & truth).sum())
        self.tn += int((~pred & ~truth).sum())

    def accuracy(self) -> float:
        """Return the fraction of correct decisions."""
        total = self.tp + self.fp + self.fn + self.tn
        return (self.tp + self.tn) / total if total else float("nan")

    def f1(self) -> float:
        """Return the F1 score of the positive class (0 when there are no positives at all)."""
        denominator = 2 * self.tp + self.fp + self.fn
        return 2 * self.tp / denominator if denominator else 0.0


# ---------------------------------------------------------------------------- batches


# the 8 symmetries of the xy square: column 0 flip, column 1 flip, x/y swap
_SWAP = [1, 0, 2, 4, 3, 5, 6, 7, 8, 10, 9, 11, 12]


def augment(x: Tensor, flip_x: Tensor, flip_y: Tensor, swap: Tensor) -> Tensor:
    """Return x (B, N, 13) with per-sample x/y flips and x/y swaps applied.

    Flipping x negates column 0 and mirrors room_x (1 - room_x); normals are absolute
    values, so only the swap touches them.
    """
    x = x.clone()
    fx = flip_x.view(-1, 1)
    fy = flip_y.view(-1, 1)
    x[..., 0] = torch.where(fx, -x[..., 0], x[..., 0])
    x[..., 3] = torch.where(fx, 1 - x[..., 3], x[..., 3])
    x[..., 1] = torch.where(fy, -x[..., 1], x[..., 1])
    x[..., 4] = torch.where(fy, 1 - x[..., 4], x[..., 4])
    return torch.where(swap.view(-1, 1, 1), x[..., _SWAP], x)


COLOUR_COLUMNS = slice(6, 9)  # r g b of the 13 features (region-normalized: inlier median 0)


def drop_colour(x: Tensor, dropped: Tensor) -> Tensor:
    """Return x (B, N, 13) with the colour columns of the samples where `dropped` (B,) is
    true set to 0: exactly what the region normalization makes of a cloud without colour
    (one constant colour minus its inlier median)."""
    keep = (~dropped).view(-1, 1, 1).to(x.dtype)
    x = x.clone()
    x[..., COLOUR_COLUMNS] = x[..., COLOUR_COLUMNS] * keep
    return x


def to_tensors(batch: Batch, device: torch.device) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Return the batch as float32 tensors on `device` (inliers, neighbours, remove, add)."""

    def move(a: np.ndarray) -> Tensor:
        return torch.from_numpy(a).to(device, non_blocking=True).float()

    return move(batch.inliers), move(batch.neighbours), move(batch.remove), move(batch.add)


def holdout_split(shards: ShardSet, fraction: float) -> tuple[ShardSet, ShardSet]:
    """Return (train, val) ShardSets, the last `fraction` of shard files held out."""
    n_val = max(1, round(len(shards.files) * fraction))
    if n_val >= len(shards.files):
        raise TrainError(
            f"{shards.directory} has {len(shards.files)} shard file(s): too few to hold out "
            "validation shards; pass --val DIR"
        )

    def part(sl: slice) -> ShardSet:
        return ShardSet(
            shards.directory,
            shards.files[sl],
            shards.counts[sl],
            shards.inlier_points,
            shards.neighbour_points,
            shards.meta,
        )

    return part(slice(None, -n_val)), part(slice(-n_val, None))


# ---------------------------------------------------------------------------- progress


class Progress:
    """A tqdm bar on a terminal; otherwise a timestamped log line every `every` seconds."""

    def __init__(self, total: int, desc: str, every: float, tty: bool) -> None:
        self.total = total
        self.desc = desc
        self.every = every
        self.done = 0
        self.started = time.perf_counter()
        self.last = self.started
        self.bar = None
        if tty:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="sample", leave=False)

    def update(self, n: int, loss: float) -> None:
        """Record n more samples at the current running loss."""
        self.done += n
        if self.bar is not None:
            self.bar.update(n)
            self.bar.set_postfix(loss=f"{loss:.4f}")
            return
        now = time.perf_counter()
        if now - self.last >= self.every:
            self.last = now
            rate = self.done / max(now - self.started, 1e-9)
            eta = (self.total - self.done) / max(rate, 1e-9)
            log(
                f"{self.desc} {self.done}/{self.total} samples, loss {loss:.4f}, "
                f"{rate:.1f} samples/s, epoch eta {eta / 60:.1f} min"
            )

    def close(self) -> None:
        """Close the bar, if any."""
        if self.bar is not None:
            self.bar.close()


def log(message: str) -> None:
    """Print a timestamped line to stdout and flush it (nohup-friendly)."""
    print(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}", flush=True)


# ------------------------------------------------------------------------- the run


@dataclass
class RunState:
    """What a checkpoint restores: epoch count, history, best validation, time and samples."""

    epoch: int = 0
    samples_seen: int = 0
    wall_s: float = 0.0
    best_val: float = math.inf
    history: list[dict[str, float]] = field(default_factory=list)
    val_signature: str = ""  # which validation samples best_val was measured on


def validation_signature(val: ShardSet, limit: int) -> str:
    """Return a short digest of the validation shard files, counts and cap."""
    text = "|".join(f"{f.resolve()}:{c}" for f, c in zip(val.files, val.counts, strict=True))
    return hashlib.sha1(f"{text}|{limit}".encode()).hexdigest()[:16]


def _epoch_rng(seed: int, epoch: int) -> np.random.Generator:
    return np.random.default_rng([seed, epoch])


def train_epoch(
    net: nn.Module,
    optimizer: torch.optim.Optimizer,
    source: SampleSource,
    *,
    epoch: int,
    seed: int,
    batch_size: int,
    limit: int,
    device: torch.device,
    augment_data: bool,
    amp: bool,
    deadline: float,
    progress: Progress,
    colour_dropout: float = 0.0,
) -> tuple[dict[str, float], int]:
    """Run one epoch; returns (mean losses, samples seen). Stops early past `deadline`."""
    net.train()
    torch.manual_seed(seed * 100_003 + epoch)
    rng = _epoch_rng(seed, epoch)
    sums = np.zeros(3)
    seen = 0
    for batch in source.batches(batch_size, rng, limit):
        if len(batch) < 2:  # BatchNorm needs more than one sample's worth of statistics
            continue
        inliers, neighbours, remove, add = to_tensors(batch, device)
        if augment_data:
            flips = torch.from_numpy(rng.random((3, len(batch))) < 0.5).to(device)
            inliers = augment(inliers, *flips)
            neighbours = augment(neighbours, *flips)
        if colour_dropout > 0:
            dropped = torch.from_numpy(rng.random(len(batch)) < colour_dropout).to(device)
            inliers, neighbours = drop_colour(inliers, dropped), drop_colour(neighbours, dropped)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            remove_logits, add_logits = net(inliers, neighbours)
        total, add_loss, remove_loss = region_loss(
            remove_logits.float(), add_logits.float(), remove, add
        )
        if not torch.isfinite(total):
            raise TrainError(f"the loss became {float(total)} in epoch {epoch}; lower --lr")
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        n = len(batch)
        sums += n * np.array([float(t.detach()) for t in (total, add_loss, remove_loss)])
        seen += n
        progress.update(n, sums[0] / seen)
        if time.perf_counter() > deadline:
            log(f"time budget reached in epoch {epoch} after {seen} samples")
            break
    mean = sums / max(seen, 1)
    return {"train_loss": mean[0], "train_add_loss": mean[1], "train_remove_loss": mean[2]}, seen


@torch.no_grad()
def validate(
    net: nn.Module,
    source: SampleSource,
    batch_size: int,
    device: torch.device,
    limit: int = 0,
    colour_dropout: float = 0.0,
) -> dict[str, float]:
    """Return validation loss terms and add/remove accuracy and F1 (no augmentation; the
    colour of the first `colour_dropout` fraction of every batch dropped, so the number
    is the same every epoch)."""
    net.eval()
    sums = np.zeros(3)
    seen = 0
    add_counts, remove_counts = DecisionCounts(), DecisionCounts()
    for batch in source.batches(batch_size, None, limit):
        inliers, neighbours, remove, add = to_tensors(batch, device)
        if colour_dropout > 0:
            dropped = torch.arange(len(batch), device=device) < round(colour_dropout * len(batch))
            inliers, neighbours = drop_colour(inliers, dropped), drop_colour(neighbours, dropped)
        remove_logits, add_logits = net(inliers, neighbours)
        total, add_loss, remove_loss = region_loss(remove_logits, add_logits, remove, add)
        n = len(batch)
        sums += n * np.array([float(total), float(add_loss), float(remove_loss)])
        seen += n
        add_counts.update(add_logits, add)
        remove_counts.update(remove_logits, remove)
    mean = sums / max(seen, 1)
    return {
        "val_loss": mean[0],
        "val_add_loss": mean[1],
        "val_remove_loss": mean[2],
        "val_add_acc": add_counts.accuracy(),
        "val_add_f1": add_counts.f1(),
        "val_remove_acc": remove_counts.accuracy(),
        "val_remove_f1": remove_counts.f1(),
    }


def write_history(run_dir: Path, history: list[dict[str, float]]) -> None:
    """Write `history.csv` and the `loss.png` plot of the loss curves into run_dir."""
    with open(run_dir / "history.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=HISTORY_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(history)
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    epochs = [row["epoch"] for row in history]
    fig, (ax_loss, ax_f1) = plt.subplots(1, 2, figsize=(10, 4))
    for key, style in (
        ("train_loss", "-"),
        ("val_loss", "-"),
        ("val_add_loss", ":"),
        ("val_remove_loss", ":"),
    ):
        ax_loss.plot(epochs, [row[key] for row in history], style, marker=".", label=key)
    ax_loss.set_xlabel("epoch")
    ax_loss.set_ylabel("loss")
    ax_loss.legend()
    for key in ("val_add_f1", "val_remove_f1", "val_add_acc", "val_remove_acc"):
        ax_f1.plot(epochs, [row[key] for row in history], marker=".", label=key)
    ax_f1.set_xlabel("epoch")
    ax_f1.set_ylim(0, 1)
    ax_f1.legend()
    fig.tight_layout()
    fig.savefig(run_dir / "loss.png", dpi=100)
    plt.close(fig)


def _checkpoint(
    path: Path, net: nn.Module, optimizer: torch.optim.Optimizer, state: RunState, setup: dict
) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(
        {
            "checkpoint_version": CHECKPOINT_VERSION,
            "setup": setup,
            "model": net.state_dict(),
            "optimizer": optimizer.state_dict(),
            "state": state.__dict__,
        },
        tmp,
    )
    tmp.replace(path)


def _restore(path: Path, net: nn.Module, optimizer: torch.optim.Optimizer, setup: dict) -> RunState:
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or foreign file
        raise TrainError(f"cannot resume from {path}: {exc}") from None
    if blob.get("checkpoint_version") != CHECKPOINT_VERSION:
        raise TrainError(f"{path} is a checkpoint of another version; start a new --run-dir")
    for key in ("arch", "config", "seed"):
        if blob["setup"].get(key) != setup[key]:
            raise TrainError(
                f"{path} was trained with {key}={blob['setup'].get(key)!r}, this run asks for "
                f"{setup[key]!r}; use another --run-dir or the same {key}"
            )
    net.load_state_dict(blob["model"])
    optimizer.load_state_dict(blob["optimizer"])
    return RunState(**blob["state"])


def _weights_meta(
    args: argparse.Namespace,
    train: ShardSet,
    val: ShardSet,
    state: RunState,
    extra: dict,
    row: dict | None = None,
) -> dict[str, Any]:
    """Return the metadata stored with weights after `state.epoch`; `validation` holds the
    epoch `row`'s numbers (default: the best epoch's)."""
    best = min(state.history, key=lambda r: r["val_loss"]) if state.history else {}
    row = best if row is None else row
    return {
        "config": args.config,
        "inlier_points": train.inlier_points,
        "neighbour_points": train.neighbour_points,
        "voxel_size": train.meta.get("voxel_size"),
        # a file trained with every sample's colour dropped reads geometry only
        "colour": getattr(args, "colour_dropout", 0.0) < 1.0,
        "training": {
            **extra,
            "epochs": state.epoch,
            "best_epoch": best.get("epoch"),
            "samples_seen": state.samples_seen,
            "wall_s": round(state.wall_s, 1),
            "batch_size": args.batch_size,
            "lr": args.lr,
            "seed": args.seed,
            "colour_dropout": getattr(args, "colour_dropout", 0.0),
            "train_samples": train.samples,
            "val_samples": val.samples,
            "train_sources": train.meta.get("sources"),
            "val_sources": val.meta.get("sources"),
            "validation": {k: float(v) for k, v in row.items() if k.startswith("val_")},
            "device": extra.get("device"),
            "torch": str(torch.__version__),
            "machine": platform.node(),
        },
    }


@dataclass
class _Data:
    """The training and validation shards of a run and the sample sources reading them."""

    train: ShardSet
    val: ShardSet
    train_source: SampleSource
    val_source: SampleSource


def _open_data(args: argparse.Namespace) -> _Data:
    """Return the run's shards (`--val`, else the last 10% of `--data`'s shard files held out)
    with their RAM-cached sample sources."""
    shards = open_shard_dirs(args.data)
    if args.val:
        train_set, val_set = shards, open_shard_dirs(args.val)
    else:
        log("no --val given: holding out the last 10% of shard files (not scene-disjoint)")
        train_set, val_set = holdout_split(shards, 0.1)
    cache = int(args.cache_gb * (1 << 30))
    return _Data(
        train_set,
        val_set,
        SampleSource(train_set, cache_bytes=cache),
        SampleSource(val_set, cache_bytes=cache),
    )


def _initial_network(args: argparse.Namespace, device: torch.device) -> tuple[nn.Module, dict]:
    """Return (the seeded network, or `--init`'s weights in it, on `device`; the `extra`
    training metadata its weights files carry)."""
    torch.manual_seed(args.seed)
    net = build_network(args.arch, args.config)
    extra: dict[str, Any] = {"device": str(device), "data": args.data, "val": args.val}
    if args.init:
        try:
            init_net, init_meta = load_weights(args.init, arch=args.arch)
        except WeightsError as exc:
            raise TrainError(str(exc)) from None
        # Another config of the same parameter shapes is fine (`small` into `small-k8`:
        # only the attention neighbourhood differs); other widths are refused.
        try:
            net.load_state_dict(init_net.state_dict())
        except RuntimeError:
            raise TrainError(
                f"--init {args.init} holds config {init_meta.get('config')!r}, whose widths "
                f"differ from --config {args.config!r}"
            ) from None
        extra["initialized_from"] = {
            "path": str(args.init),
            "training": init_meta.get("training", {}),
        }
    net.to(device)
    return net, extra


def _start_state(
    args: argparse.Namespace,
    last: Path,
    net: nn.Module,
    optimizer: torch.optim.Optimizer,
    setup: dict,
    val: ShardSet,
) -> RunState:
    """Return a fresh RunState, or with `--resume` the one `last` restores (net and optimizer
    included, at this run's --lr); the best validation loss restarts when `val` changed."""
    state = RunState()
    if args.resume:
        if not last.exists():
            raise TrainError(f"--resume: no checkpoint at {last}")
        state = _restore(last, net, optimizer, setup)
        for group in optimizer.param_groups:
            group["lr"] = args.lr
        log(f"resumed from {last} after epoch {state.epoch} ({state.samples_seen} samples)")
    signature = validation_signature(val, args.val_samples)
    if state.val_signature != signature:
        if state.history:
            log("the validation set changed: the best validation loss starts afresh")
        state.best_val = math.inf
        state.val_signature = signature
    return state


def _record_epoch(
    args: argparse.Namespace,
    state: RunState,
    epoch: int,
    seen: int,
    seconds: float,
    rows: tuple[dict[str, float], dict[str, float]],
) -> dict[str, float]:
    """Count the finished `epoch` into `state` and append its history row (train and
    validation `rows`); returns that row."""
    state.epoch = epoch
    state.samples_seen += seen
    state.wall_s += seconds
    row = {
        "epoch": epoch,
        "samples_seen": state.samples_seen,
        "wall_s": round(state.wall_s, 1),
        "lr": args.lr,
        **rows[0],
        **rows[1],
    }
    # plain Python numbers, so last.pt loads with torch.load(weights_only=True)
    row = {k: int(v) if k in ("epoch", "samples_seen") else float(v) for k, v in row.items()}
    state.history.append(row)
    return row


def _save_epoch(
    args: argparse.Namespace,
    run_dir: Path,
    net: nn.Module,
    optimizer: torch.optim.Optimizer,
    state: RunState,
    setup: dict,
    data: _Data,
    extra: dict,
) -> bool:
    """Write the last epoch's files: `--out` if the validation loss improved (returns whether
    it did), `epoch-NNN.pt` with `--keep-epochs`, `last.pt`, the history and its plot."""
    row = state.history[-1]
    improved = row["val_loss"] < state.best_val
    if improved:
        state.best_val = row["val_loss"]
        save_weights(args.out, net, _weights_meta(args, data.train, data.val, state, extra))
    if args.keep_epochs:
        # Every epoch's network, so the one to ship can be chosen by segmentation metrics
        # (the validation loss measures single steps, not whole growths).
        save_weights(
            run_dir / f"epoch-{row['epoch']:03d}.pt",
            net,
            _weights_meta(args, data.train, data.val, state, extra, row),
        )
    _checkpoint(run_dir / "last.pt", net, optimizer, state, setup)
    write_history(run_dir, state.history)
    return improved


def run_training(args: argparse.Namespace) -> RunState:
    """Train as `args` says; returns the final RunState. Raises TrainError/ShardError."""
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    config_for(args.arch, args.config)  # a clear error for an unknown name before any I/O
    if args.batch_size < 2:
        raise TrainError("--batch-size must be at least 2 (BatchNorm)")
    args.colour_dropout = getattr(args, "colour_dropout", 0.0)
    if not 0.0 <= args.colour_dropout <= 1.0:
        raise TrainError(f"--colour-dropout must be in 0..1, got {args.colour_dropout}")
    data = _open_data(args)
    train_set, val_set = data.train, data.val
    net, extra = _initial_network(args, device)
    optimizer = torch.optim.Adam(net.parameters(), lr=args.lr)
    setup = {"arch": args.arch, "config": args.config, "seed": args.seed}
    run_dir = Path(args.run_dir) if args.run_dir else Path("runs") / "train" / Path(args.out).stem
    run_dir.mkdir(parents=True, exist_ok=True)
    state = _start_state(args, run_dir / "last.pt", net, optimizer, setup, val_set)
    amp = bool(args.amp) and device.type == "cuda"
    log(
        f"training {args.arch}/{args.config} ({parameter_count(net):,} parameters) on {device}: "
        f"{train_set.samples} train samples in {len(train_set.files)} shards, "
        f"{val_set.samples} val samples, sets {train_set.inlier_points}+"
        f"{train_set.neighbour_points}, run dir {run_dir}"
    )
    started = time.perf_counter()
    deadline = started + args.max_minutes * 60 if args.max_minutes else math.inf
    tty = sys.stderr.isatty() and not args.no_bar
    per_epoch = min(args.epoch_samples or train_set.samples, train_set.samples)
    while state.epoch < args.epochs and time.perf_counter() < deadline:
        epoch = state.epoch + 1
        epoch_start = time.perf_counter()
        progress = Progress(per_epoch, f"epoch {epoch}/{args.epochs}", args.log_every, tty)
        train_row, seen = train_epoch(
            net,
            optimizer,
            data.train_source,
            epoch=epoch,
            seed=args.seed,
            batch_size=args.batch_size,
            limit=args.epoch_samples,
            device=device,
            augment_data=not args.no_augment,
            amp=amp,
            deadline=deadline,
            progress=progress,
            colour_dropout=args.colour_dropout,
        )
        progress.close()
        val_row = validate(
            net, data.val_source, args.batch_size * 2, device, args.val_samples, args.colour_dropout
        )
        seconds = time.perf_counter() - epoch_start
        _record_epoch(args, state, epoch, seen, seconds, (train_row, val_row))
        improved = _save_epoch(args, run_dir, net, optimizer, state, setup, data, extra)
        log(
            f"epoch {epoch}: train {train_row['train_loss']:.4f}, val {val_row['val_loss']:.4f} "
            f"(add acc {val_row['val_add_acc']:.3f} f1 {val_row['val_add_f1']:.3f}, remove acc "
            f"{val_row['val_remove_acc']:.3f} f1 {val_row['val_remove_f1']:.3f}), "
            f"{seen} samples in {time.perf_counter() - epoch_start:.0f} s"
            + (f", saved {args.out}" if improved else "")
        )
    return state


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Add the `regiontx train` options to parser."""
    parser.add_argument("--data", required=True, nargs="+", help="training shard directories")
    parser.add_argument(
        "--val",
        nargs="+",
        help="validation shard directories (default: hold out 10%% of --data's shards)",
    )
    parser.add_argument("--arch", choices=ARCHS, default="region-transformer")
    parser.add_argument("--config", help="network config name (default: small / lrgnet paper)")
    parser.add_argument("--out", required=True, help="inference weights file to write (.pt)")
    parser.add_argument("--run-dir", help="checkpoint/history dir (default runs/train/OUT_STEM)")
    parser.add_argument("--epochs", type=int, default=10, help="total epochs (with --resume too)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda")
    parser.add_argument("--resume", action="store_true", help="continue RUN_DIR/last.pt")
    parser.add_argument("--init", help="start from the weights of this .pt (fresh optimizer)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--keep-epochs", action="store_true", help="also write RUN_DIR/epoch-NNN.pt each epoch"
    )
    parser.add_argument("--epoch-samples", type=int, default=0, help="samples/epoch (0 = all)")
    parser.add_argument("--val-samples", type=int, default=0, help="cap on val samples (0 = all)")
    parser.add_argument("--max-minutes", type=float, default=0, help="stop after this long")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = default)")
    parser.add_argument("--cache-gb", type=float, default=4.0, help="RAM cache for shards")
    parser.add_argument("--amp", action="store_true", help="bf16 autocast (CUDA only)")
    parser.add_argument("--no-augment", action="store_true", help="no x/y flips and swaps")
    parser.add_argument(
        "--colour-dropout",
        type=float,
        default=0.0,
        metavar="P",
        help="drop the colour of each training sample with probability P (1: a geometry-only "
        "file, used for clouds without colour)",
    )
    parser.add_argument("--no-bar", action="store_true", help="log lines instead of a bar")
    parser.add_argument("--log-every", type=float, default=60.0, help="seconds between lines")


def main(args: argparse.Namespace) -> int:
    """Run `regiontx train`; returns the exit code (2 with a message on bad input)."""
    if args.config is None:
        args.config = DEFAULT_CONFIG[args.arch]
    if args.epochs < 1:
        print("regiontx train: --epochs must be at least 1", file=sys.stderr)
        return 2
    try:
        state = run_training(args)
    except (TrainError, ShardError, ValueError) as exc:
        print(f"regiontx train: {exc}", file=sys.stderr)
        return 2
    if not state.history:
        print("regiontx train: no epoch finished (time budget too small?)", file=sys.stderr)
        return 1
    log(f"done: {state.epoch} epochs, {state.samples_seen} samples, best val {state.best_val:.4f}")
    return 0
