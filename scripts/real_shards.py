"""Link the real-scan shards of a simulated shard directory into a new directory.

The fine-tuning runs of model/weights/README.md ("Lineage") trained on the ScanNet and
mOSD shards only, with the mOSD ones linked `--repeat` times to balance ScanNet's 10x more
samples. `regiontx simulate --append` starts every source on a new shard file, so the
shards of each source are found by walking the files in order against the per-source sample
counts of meta.json.

    .venv/bin/python scripts/real_shards.py runs/shards/train runs/shards/real-train \
        --sources scannet mosd --repeat mosd=4
    .venv/bin/python scripts/real_shards.py runs/shards/val runs/shards/real-val \
        --sources scannet mosd
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np


def source_shards(directory: Path) -> list[tuple[dict, list[Path]]]:
    """Return every source of `directory`'s meta.json with the shard files holding it."""
    meta = json.loads((directory / "meta.json").read_text())
    files = sorted(directory.glob("shard-*.npz"))
    out: list[tuple[dict, list[Path]]] = []
    pos = 0
    for source in meta["sources"]:
        left, mine = int(source["samples"]), []
        while left > 0:
            if pos >= len(files):
                raise SystemExit(f"{directory}: meta.json counts more samples than the shards")
            with np.load(files[pos]) as shard:
                n = len(shard["add"])
            if n > left:
                raise SystemExit(f"{files[pos]}: a shard holds samples of two sources")
            mine.append(files[pos])
            left -= n
            pos += 1
        out.append((source, mine))
    return out


def main(argv: list[str] | None = None) -> int:
    """Create the linked directory; returns the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("src", type=Path)
    parser.add_argument("dst", type=Path)
    parser.add_argument("--sources", nargs="+", required=True, help="dataset names to keep")
    parser.add_argument("--repeat", nargs="*", default=[], help="DATASET=N: link N times")
    args = parser.parse_args(argv)
    repeat = {k: int(v) for k, v in (r.split("=", 1) for r in args.repeat)}
    args.dst.mkdir(parents=True, exist_ok=False)
    meta = json.loads((args.src / "meta.json").read_text())
    kept, count = [], 0
    for source, files in source_shards(args.src):
        if source["dataset"] not in args.sources:
            continue
        kept.append(source)
        for copy in range(repeat.get(source["dataset"], 1)):
            for f in files:
                name = f.name if copy == 0 else f"shard-{copy}{f.stem[len('shard-') :]}.npz"
                os.symlink(os.path.relpath(f.resolve(), args.dst.resolve()), args.dst / name)
                count += 1
    meta["sources"] = kept
    meta.pop("samples", None)
    meta["note"] = f"linked from {args.src}: sources {args.sources}, repeats {repeat}"
    (args.dst / "meta.json").write_text(json.dumps(meta, indent=1))
    print(f"{args.dst}: {count} shard links from {len(kept)} source(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
