"""Fingerprint every method's labels on the real scans, to show a refactor changed nothing.

    python scripts/label_fingerprints.py --out before.json [--methods a,b] [--sources s,t]
    python scripts/label_fingerprints.py --out after.json --compare before.json

Writes one SHA-256 of the int32 labels per (method, source, scan) and, with --compare, lists
every entry whose labels differ (exit 1 when any does). Learned methods run with seed 0 and
one thread, so the fingerprints are reproducible on one machine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from model.eval.robust import SOURCES
from model.methods import get_method, method_names


def fingerprint(labels: np.ndarray) -> str:
    """Return the SHA-256 hex digest of `labels` as contiguous int32."""
    return hashlib.sha256(np.ascontiguousarray(labels, dtype=np.int32).tobytes()).hexdigest()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--methods", default=",".join(method_names()))
    parser.add_argument("--sources", default="scannet-50k,scannet-full,scannet-raw,mosd")
    parser.add_argument("--compare", type=Path)
    args = parser.parse_args()
    prints: dict[str, str] = {}
    for source_name in args.sources.split(","):
        source = SOURCES[source_name]
        for scan in source.scans():
            scene = source.load(scan)
            for method in args.methods.split(","):
                fn = get_method(method)
                learned = method in ("region-transformer", "lrgnet")
                options = {"seed": 0, "threads": 1} if learned else {}
                labels = fn(scene.xyz, scene.rgb, **options).labels
                key = f"{method}/{source_name}/{scan}"
                prints[key] = fingerprint(labels)
                print(key, prints[key][:12], flush=True)
    args.out.write_text(json.dumps(prints, indent=1, sort_keys=True))
    if args.compare is None:
        return 0
    before = json.loads(args.compare.read_text())
    differ = sorted(k for k in prints if k in before and before[k] != prints[k])
    missing = sorted(set(before) - set(prints))
    for key in differ:
        print("DIFFERS", key)
    for key in missing:
        print("MISSING", key)
    print(f"{len(prints)} compared, {len(differ)} differ, {len(missing)} missing")
    return 1 if differ or missing else 0


if __name__ == "__main__":
    sys.exit(main())
