"""Time the networks: train and inference milliseconds per sample for given configs and sizes.

    .venv/bin/python bench/network.py --arch region-transformer --config small --points 128 256
    .venv/bin/python bench/network.py --arch lrgnet --config paper --device cuda --batch 256

Random inputs (timing does not depend on values). Prints one line per (config, size); on a
shared CPU the numbers are as noisy as the machine's load.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.nn.network import build_network, parameter_count, resolve_device


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def time_network(
    arch: str, config: str, points: int, batch: int, device: torch.device, reps: int, amp: bool
) -> tuple[int, float, float]:
    """Return (parameters, train ms/sample, inference ms/sample) of one configuration."""
    torch.manual_seed(0)
    net = build_network(arch, config).to(device)
    optimizer = torch.optim.Adam(net.parameters())
    inliers = torch.randn(batch, points, 13, device=device)
    neighbours = torch.randn(batch, points, 13, device=device)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp)

    def train_step() -> None:
        with autocast:
            remove, add = net(inliers, neighbours)
        loss = remove.float().mean() + add.float().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    def infer_step() -> None:
        with torch.no_grad(), autocast:
            net(inliers, neighbours)

    timings = []
    for mode, step in (("train", train_step), ("eval", infer_step)):
        net.train(mode == "train")
        step()  # warm-up
        _sync(device)
        start = time.perf_counter()
        for _ in range(reps):
            step()
        _sync(device)
        timings.append((time.perf_counter() - start) / reps / batch * 1000)
    return parameter_count(net), timings[0], timings[1]


def main() -> int:
    """Parse arguments, time every requested configuration; returns the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--arch", default="region-transformer")
    parser.add_argument("--config", nargs="+", default=["small"])
    parser.add_argument("--points", nargs="+", type=int, default=[128])
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--amp", action="store_true", help="bf16 autocast")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    print(f"device {device}, torch threads {torch.get_num_threads()}, batch {args.batch}")
    for config in args.config:
        for points in args.points:
            params, train_ms, infer_ms = time_network(
                args.arch, config, points, args.batch, device, args.reps, args.amp
            )
            print(
                f"{args.arch:<18} {config:<6} {params:>11,} params  {points}+{points} points: "
                f"train {train_ms:8.1f} ms/sample, inference {infer_ms:8.1f} ms/sample"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
