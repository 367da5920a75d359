"""Tests of model.training.train and model.training.shard_reader on small shards written here."""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from model.nn.network import build_network, load_weights, save_weights
from model.training.shard_reader import SampleSource, ShardError, open_shard_dirs, open_shards
from model.training.train import (
    COLOUR_COLUMNS,
    DecisionCounts,
    TrainError,
    _initial_network,
    augment,
    configure_parser,
    drop_colour,
    region_loss,
    run_training,
)

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "service.cli", "train"]
torch.set_num_threads(1)


def write_shards(out: Path, shards: int, per_shard: int, points: int = 32, seed: int = 0) -> Path:
    """Write learnable shards: add = neighbour red channel > 0, remove = inlier green > 0.4."""
    rng = np.random.default_rng(seed)
    out.mkdir(parents=True)
    for i in range(shards):
        inliers = rng.normal(0, 0.5, (per_shard, points, 13)).astype(np.float16)
        neighbours = rng.normal(0, 0.5, (per_shard, points, 13)).astype(np.float16)
        np.savez_compressed(
            out / f"shard-{i:05d}.npz",
            inliers=inliers,
            neighbours=neighbours,
            remove=(inliers[..., 7] > 0.4).astype(np.uint8),
            add=(neighbours[..., 6] > 0).astype(np.uint8),
        )
    meta = {
        "inlier_points": points,
        "neighbour_points": points,
        "voxel_size": 0.1,
        "sources": [f"test-{seed}"],
        "samples": shards * per_shard,
    }
    (out / "meta.json").write_text(json.dumps(meta))
    return out


@pytest.fixture
def shard_dirs(tmp_path: Path) -> tuple[Path, Path]:
    return (
        write_shards(tmp_path / "train", shards=3, per_shard=64, seed=0),
        write_shards(tmp_path / "val", shards=1, per_shard=48, seed=1),
    )


def train_args(train: Path, val: Path, tmp: Path, **overrides: object) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    configure_parser(parser)
    argv = ["--data", str(train), "--val", str(val), "--out", str(tmp / "w.pt")]
    argv += ["--run-dir", str(tmp / "run"), "--config", "tiny", "--batch-size", "16"]
    argv += ["--epochs", "3", "--lr", "3e-3", "--threads", "1", "--no-bar", "--device", "cpu"]
    args = parser.parse_args(argv)
    for key, value in overrides.items():
        setattr(args, key, value)
    return args


def test_training_learns_and_writes_history_plot_and_weights(
    shard_dirs: tuple[Path, Path], tmp_path: Path
) -> None:
    state = run_training(train_args(*shard_dirs, tmp_path, epochs=4, keep_epochs=True))
    assert state.epoch == 4 and state.samples_seen == 4 * 192
    losses = [row["val_loss"] for row in state.history]
    assert losses[-1] < losses[0] * 0.9, losses
    assert state.history[-1]["val_add_acc"] > 0.7

    with open(tmp_path / "run" / "history.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4]
    assert float(rows[-1]["val_loss"]) == pytest.approx(losses[-1])
    assert (tmp_path / "run" / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    _net, meta = load_weights(tmp_path / "w.pt", arch="region-transformer")
    assert meta["config"] == "tiny" and meta["inlier_points"] == 32
    assert meta["voxel_size"] == 0.1
    assert meta["training"]["train_sources"] == ["test-0"]
    assert meta["training"]["validation"]["val_loss"] == pytest.approx(min(losses))
    # --keep-epochs: each epoch's network as a loadable weights file of its own.
    kept = sorted((tmp_path / "run").glob("epoch-*.pt"))
    assert [p.name for p in kept] == [f"epoch-00{i}.pt" for i in range(1, 5)]
    _net4, meta4 = load_weights(kept[-1], arch="region-transformer")
    assert meta4["training"]["epochs"] == 4
    assert meta4["training"]["validation"]["val_loss"] == pytest.approx(losses[-1])


def test_resume_reproduces_an_uninterrupted_run(
    shard_dirs: tuple[Path, Path], tmp_path: Path
) -> None:
    straight = tmp_path / "straight"
    split = tmp_path / "split"
    straight.mkdir()
    split.mkdir()
    run_training(train_args(*shard_dirs, straight, epochs=2, arch="lrgnet"))
    run_training(train_args(*shard_dirs, split, epochs=1, arch="lrgnet"))
    resumed = run_training(train_args(*shard_dirs, split, epochs=2, arch="lrgnet", resume=True))
    assert resumed.epoch == 2
    a = torch.load(straight / "run" / "last.pt", weights_only=True)
    b = torch.load(split / "run" / "last.pt", weights_only=True)
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key
    assert a["state"]["history"][-1]["val_loss"] == b["state"]["history"][-1]["val_loss"]


def test_resume_refuses_another_config(shard_dirs: tuple[Path, Path], tmp_path: Path) -> None:
    run_training(train_args(*shard_dirs, tmp_path, epochs=1, arch="lrgnet"))
    with pytest.raises(ValueError, match="config="):
        run_training(
            train_args(*shard_dirs, tmp_path, epochs=2, arch="lrgnet", config="small", resume=True)
        )


def test_streamed_source_yields_every_sample_once(shard_dirs: tuple[Path, Path]) -> None:
    shards = open_shards(shard_dirs[0])
    assert shards.samples == 192 and shards.inlier_points == 32
    cached = SampleSource(shards)
    streamed = SampleSource(shards, cache_bytes=0, buffer_shards=2)
    assert cached.cached is not None and streamed.cached is None
    for source in (cached, streamed):
        rng = np.random.default_rng(0)
        batches = list(source.batches(50, rng))
        assert sum(len(b) for b in batches) == 192
        firsts = np.concatenate([b.inliers[:, 0, 0] for b in batches])
        reference = np.concatenate([shards.load(i).inliers[:, 0, 0] for i in range(3)])
        assert np.array_equal(np.sort(firsts), np.sort(reference))
        assert sum(len(b) for b in source.batches(50, rng, limit=70)) == 70


def test_bad_shards_give_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ShardError, match="not found"):
        open_shards(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ShardError, match="no shard"):
        open_shards(tmp_path / "empty")
    broken = write_shards(tmp_path / "broken", shards=1, per_shard=4)
    (broken / "shard-00001.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(ShardError, match=r"shard-00001\.npz"):
        open_shards(broken)
    wrong = tmp_path / "wrong"
    wrong.mkdir()
    np.savez(
        wrong / "shard-00000.npz",
        inliers=np.zeros((2, 8, 12), np.float16),
        neighbours=np.zeros((2, 8, 12), np.float16),
        remove=np.zeros((2, 8), np.uint8),
        add=np.zeros((2, 8), np.uint8),
    )
    with pytest.raises(ShardError, match="expected 13"):
        open_shards(wrong)


def test_cli_reports_bad_input_without_traceback(tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [*CLI, "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "w.pt")],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=120,
    )
    assert result.returncode == 2
    assert "shard directory not found" in result.stderr
    assert "Traceback" not in result.stderr


def test_cli_trains_in_a_real_process(shard_dirs: tuple[Path, Path], tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    train, val = shard_dirs
    out = tmp_path / "lrg.pt"
    argv = f"--data {train} --val {val} --arch lrgnet --config tiny --epochs 2 --out {out}"
    argv += f" --run-dir {tmp_path / 'run'} --threads 1 --device cpu"
    result = subprocess.run(
        [*CLI, *argv.split()],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "epoch 2:" in result.stdout and "done: 2 epochs" in result.stdout
    assert load_weights(out, arch="lrgnet")[1]["training"]["epochs"] >= 1


def test_balanced_remove_loss_weighs_classes_equally() -> None:
    remove_logits = torch.tensor([[2.0, -1.0, -3.0, 0.5]])
    remove = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    add_logits = torch.zeros(1, 2)
    add = torch.tensor([[1.0, 0.0]])
    total, add_loss, remove_loss = region_loss(remove_logits, add_logits, remove, add)
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    expected = bce(remove_logits[:, :1], remove[:, :1]) + bce(remove_logits[:, 1:], remove[:, 1:])
    torch.testing.assert_close(remove_loss, expected)
    torch.testing.assert_close(add_loss, torch.tensor(np.log(2.0), dtype=torch.float32))
    torch.testing.assert_close(total, add_loss + remove_loss)
    # no positives in the batch: only the negative term remains
    _, _, only_neg = region_loss(remove_logits, add_logits, torch.zeros(1, 4), add)
    torch.testing.assert_close(only_neg, bce(remove_logits, torch.zeros(1, 4)))


def test_decision_counts() -> None:
    counts = DecisionCounts()
    counts.update(torch.tensor([1.0, -1.0, 2.0, -2.0]), torch.tensor([1.0, 1.0, 0.0, 0.0]))
    assert (counts.tp, counts.fn, counts.fp, counts.tn) == (1, 1, 1, 1)
    assert counts.accuracy() == 0.5 and counts.f1() == 0.5


def test_augment_is_a_symmetry_of_the_square() -> None:
    x = torch.rand(4, 10, 13)
    yes = torch.ones(4, dtype=torch.bool)
    no = torch.zeros(4, dtype=torch.bool)
    flipped = augment(x, yes, no, no)
    torch.testing.assert_close(flipped[..., 0], -x[..., 0])
    torch.testing.assert_close(flipped[..., 3], 1 - x[..., 3])
    torch.testing.assert_close(flipped[..., 1:3], x[..., 1:3])
    swapped = augment(x, no, no, yes)
    torch.testing.assert_close(swapped[..., [0, 1, 3, 4, 9, 10]], x[..., [1, 0, 4, 3, 10, 9]])
    torch.testing.assert_close(augment(swapped, no, no, yes), x)
    mixed = augment(x, torch.tensor([True, False, True, False]), no, no)
    torch.testing.assert_close(mixed[1], x[1])


def test_unshuffled_limited_batches_spread_over_every_shard(shard_dirs: tuple[Path, Path]) -> None:
    shards = open_shards(shard_dirs[0])
    source = SampleSource(shards)
    picked = np.concatenate([b.inliers[:, 0, 0] for b in source.batches(8, None, limit=12)])
    assert len(picked) == 12
    last_shard = shards.load(2).inliers[:, 0, 0]
    assert np.isin(picked, last_shard).any()


def test_several_shard_dirs_train_as_one(tmp_path: Path) -> None:
    a = write_shards(tmp_path / "a", shards=1, per_shard=20, seed=3)
    b = write_shards(tmp_path / "b", shards=2, per_shard=10, seed=4)
    merged = open_shard_dirs([a, b])
    assert merged.samples == 40 and len(merged.files) == 3
    assert merged.meta["sources"] == ["test-3", "test-4"]
    c = write_shards(tmp_path / "c", shards=1, per_shard=4, points=16)
    with pytest.raises(ShardError, match="16\\+16-point"):
        open_shard_dirs([a, c])


def test_resume_with_another_validation_set_restarts_the_best_loss(
    shard_dirs: tuple[Path, Path], tmp_path: Path
) -> None:
    train, val = shard_dirs
    run_training(train_args(train, val, tmp_path, epochs=1, arch="lrgnet"))
    first = (tmp_path / "w.pt").stat().st_mtime_ns
    other_val = write_shards(tmp_path / "val2", shards=1, per_shard=32, seed=9)
    state = run_training(
        train_args(train, other_val, tmp_path, epochs=2, arch="lrgnet", resume=True)
    )
    assert state.best_val == state.history[-1]["val_loss"]  # measured on the new set only
    assert (tmp_path / "w.pt").stat().st_mtime_ns != first  # so epoch 2 was saved


def test_drop_colour_zeroes_only_the_colour_columns_of_dropped_samples() -> None:
    x = torch.randn(3, 5, 13)
    out = drop_colour(x, torch.tensor([True, False, True]))
    assert torch.equal(out[1], x[1])
    for i in (0, 2):
        assert not out[i, :, COLOUR_COLUMNS].any()
        keep = [c for c in range(13) if c not in (6, 7, 8)]
        assert torch.equal(out[i][:, keep], x[i][:, keep])
    assert x[0, :, 6:9].any()  # the input is not changed in place


def test_colour_dropout_hides_colour_from_the_network_and_marks_the_file(
    shard_dirs: tuple[Path, Path], tmp_path: Path
) -> None:
    # The shards' labels are read from colour columns (add: red, remove: green), so a network
    # that never sees colour cannot learn them while one that sees it does.
    seen = run_training(train_args(*shard_dirs, tmp_path / "a", epochs=4))
    blind = run_training(train_args(*shard_dirs, tmp_path / "b", epochs=4, colour_dropout=1.0))
    assert seen.history[-1]["val_add_acc"] > 0.7
    assert blind.history[-1]["val_add_acc"] < seen.history[-1]["val_add_acc"] - 0.1
    _net, meta = load_weights(tmp_path / "b" / "w.pt", arch="region-transformer")
    assert meta["colour"] is False and meta["training"]["colour_dropout"] == 1.0
    _net, meta = load_weights(tmp_path / "a" / "w.pt", arch="region-transformer")
    assert meta["colour"] is True


def test_colour_dropout_out_of_range_is_refused(
    shard_dirs: tuple[Path, Path], tmp_path: Path
) -> None:
    with pytest.raises(TrainError, match="colour-dropout"):
        run_training(train_args(*shard_dirs, tmp_path, colour_dropout=1.5))


def test_init_takes_a_file_of_another_config_with_the_same_widths(
    shard_dirs: tuple[Path, Path], tmp_path: Path
) -> None:
    # A `small` file starts a `small-k8` run (only the attention's k differs) ...
    small_file = tmp_path / "small.pt"
    save_weights(small_file, build_network("region-transformer", "small"), {"config": "small"})
    args = train_args(*shard_dirs, tmp_path, config="small-k8", init=str(small_file))
    net, extra = _initial_network(args, torch.device("cpu"))
    reference, _meta = load_weights(small_file, arch="region-transformer")
    assert net.cfg.k == 8 and reference.cfg.k == 16
    for key, value in reference.state_dict().items():
        assert torch.equal(net.state_dict()[key], value), key
    assert extra["initialized_from"]["path"] == str(small_file)
    # ... while a file of other widths is refused with a plain message.
    args = train_args(*shard_dirs, tmp_path, config="tiny", init=str(small_file))
    with pytest.raises(TrainError, match="widths differ"):
        _initial_network(args, torch.device("cpu"))
