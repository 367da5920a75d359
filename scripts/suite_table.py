"""Print a markdown table of robustness-suite results side by side, one column per method.

    python scripts/suite_table.py runs/suite/rt-val.json runs/suite/rg-val.json [--split val]

Each JSON file is what `regiontx eval --suite robust --json` writes. Rows are the variant
families, then the sources; cells are ARI mean ± standard error over scans (seeds averaged
per scan first) / mIoU mean. `--split val` keeps only the validation scans of a run over
all scans (and the generated scenes), so runs of different splits can be compared.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model.data.datasets import SPLITS  # noqa: E402
from model.eval.robust import SOURCES, summarize  # noqa: E402


def keep(row: dict, split: str) -> bool:
    """Return True when `row` belongs to `split` ("all" keeps everything)."""
    dataset = SOURCES[row["source"]].dataset
    if split == "all" or dataset == "generated":
        return True
    return row["scan"] in SPLITS.get(dataset, {}).get(split, [])


def cell(stats: dict) -> str:
    """Return "ARI ± se / mIoU" for one family's stats."""
    mean, se, _ = stats["ari"]
    text = f"{mean:.3f}" + ("" if se != se else f" ± {se:.3f}")
    text += f" / {stats['miou'][0]:.3f}"
    if "identical" in stats:
        text += f" ({stats['identical'][0]}/{stats['identical'][1]} identical)"
    return text


def main() -> int:
    """Print the table; returns the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", type=Path)
    parser.add_argument("--split", default="all", choices=("all", "train", "val"))
    args = parser.parse_args()
    columns = []
    for path in args.files:
        result = json.loads(path.read_text())
        rows = [r for r in result["rows"] if keep(r, args.split)]
        seeds = sorted({r["seed"] for r in rows})
        columns.append((f"{result['method']} (seeds {','.join(map(str, seeds))})", summarize(rows)))
    print("| family | scans | " + " | ".join(name for name, _ in columns) + " |")
    print("|---|---|" + "---|" * len(columns))
    for table in ("variants", "sources"):
        names = list(dict.fromkeys(n for _, s in columns for n in s[table]))
        for name in names:
            present = [s[table][name] for _, s in columns if name in s[table]]
            scans = present[0]["ari"][2]
            cells = [cell(s[table][name]) if name in s[table] else "-" for _, s in columns]
            print(f"| {name} | {scans} | " + " | ".join(cells) + " |")
    means = [f"{s['mean']['ari']:.3f} / {s['mean']['miou']:.3f}" for _, s in columns]
    print("| mean over variant families | | " + " | ".join(means) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
