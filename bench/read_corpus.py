"""Run `regiontx segment` over every file in a folder and count how each one ended.

Each file is segmented in a fresh process (`python -m service.cli segment FILE -o out.ply
--quiet`, what the `regiontx` command runs) with a wall-clock limit, and is counted as
`segmented` (exit 0 and an output written), `refused` (non-zero exit with a message and no
traceback; `empty` when the message says the file holds no points), `traceback` (a Python
traceback or a Rust panic on stderr, whatever the exit code) or `hang` (still running at
`--timeout` seconds, then killed). Counts are given per first-level subfolder, so a corpus
laid out as valid/ and malformed/ (what `python -m tests.fixture_corpus DIR` writes) shows
both targets at once:

    .venv/bin/python -m tests.fixture_corpus runs/corpus
    .venv/bin/python bench/read_corpus.py runs/corpus --timeout 10 --markdown

`--json PATH` writes every file's outcome, seconds and message. `--in-process` instead times
`model.io.read_point_cloud` on every file in this process (twice; the second pass, with the
readers' libraries imported, is reported) and prints the slowest read and refusal.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
import warnings
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUTCOMES = ("segmented", "refused", "empty", "traceback", "hang")
_TRACEBACK_MARKS = ("Traceback (most recent call last)", "panicked at")
# What model.io's EmptyCloudError messages say.
_EMPTY = re.compile(
    r"holds no points|declares 0 (points|vertices)|is empty \(0 bytes\)|no point lines|"
    r"have NaN or infinite coordinates"
)


@dataclass
class Outcome:
    """How `regiontx segment` ended on one file."""

    file: str
    group: str
    outcome: str
    seconds: float
    message: str


def classify(returncode: int | None, stderr: str, wrote_output: bool) -> str:
    """Return the outcome name for a finished (or, with returncode None, killed) run."""
    if returncode is None:
        return "hang"
    if any(mark in stderr for mark in _TRACEBACK_MARKS):
        return "traceback"
    if returncode == 0 and wrote_output:
        return "segmented"
    if _EMPTY.search(stderr):
        return "empty"
    return "refused"


def run_one(path: Path, root: Path, timeout: float, method: str, workdir: Path) -> Outcome:
    """Return the outcome of segmenting `path` (relative names are taken from `root`)."""
    output = workdir / "out.ply"
    output.unlink(missing_ok=True)
    command = [sys.executable, "-m", "service.cli", "segment", str(path), "-o", str(output)]
    command += ["--quiet", "--method", method]
    started = time.monotonic()
    try:
        done = subprocess.run(
            command, cwd=ROOT, capture_output=True, text=True, timeout=timeout, check=False
        )
        returncode, stderr = done.returncode, done.stderr
    except subprocess.TimeoutExpired as err:
        returncode = None
        stderr = (err.stderr or b"").decode("utf-8", "replace") if err.stderr else ""
    seconds = time.monotonic() - started
    relative = path.relative_to(root)
    group = relative.parts[0] if len(relative.parts) > 1 else "."
    outcome = classify(returncode, stderr, output.exists())
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    message = lines[-1][:300] if lines and outcome != "segmented" else ""
    return Outcome(str(relative), group, outcome, round(seconds, 2), message)


def summarize(outcomes: list[Outcome]) -> dict[str, dict[str, int]]:
    """Return {group: {outcome: count, "files": n}} over the outcomes, plus an "all" group."""
    table: dict[str, Counter] = {}
    for item in outcomes:
        for group in (item.group, "all"):
            table.setdefault(group, Counter())[item.outcome] += 1
            table[group]["files"] += 1
    return {
        group: {k: int(counts[k]) for k in ("files", *OUTCOMES)} for group, counts in table.items()
    }


def markdown(summary: dict[str, dict[str, int]], slowest: float) -> str:
    """Return the summary as a markdown table."""
    lines = ["| files | " + " | ".join(("count", *OUTCOMES)) + " |"]
    lines.append("|---" * (len(OUTCOMES) + 2) + "|")
    for group, counts in sorted(summary.items(), key=lambda kv: (kv[0] == "all", kv[0])):
        lines.append(
            f"| {group} | {counts['files']} | "
            + " | ".join(str(counts[o]) for o in OUTCOMES)
            + " |"
        )
    lines.append("")
    lines.append(f"slowest file: {slowest:.2f} s")
    return "\n".join(lines)


def time_in_process(files: list[Path]) -> dict[str, float]:
    """Return the slowest in-process read and refusal (seconds) over `files`, second pass."""
    sys.path.insert(0, str(ROOT))
    from model.io import PointCloudError, ReadWarning, read_point_cloud

    warnings.simplefilter("ignore", ReadWarning)  # a dropped E57 colour still counts as read

    slowest = {"read": 0.0, "refused": 0.0}
    for _ in range(2):
        slowest = {"read": 0.0, "refused": 0.0}
        for path in files:
            started = time.perf_counter()
            kind = "read"
            try:
                read_point_cloud(path)
            except PointCloudError:
                kind = "refused"
            slowest[kind] = max(slowest[kind], time.perf_counter() - started)
    return {kind: round(seconds, 4) for kind, seconds in slowest.items()}


def main(argv: list[str] | None = None) -> int:
    """Segment every file under the folder; print the counts; return 0."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds per file")
    parser.add_argument("--method", default="region-growing")
    parser.add_argument("--json", type=Path, help="write every file's outcome here")
    parser.add_argument("--markdown", action="store_true", help="print a markdown table")
    parser.add_argument("--in-process", action="store_true", help="time reads in this process")
    args = parser.parse_args(argv)
    root = args.folder.resolve()
    files = sorted(p for p in root.rglob("*") if p.is_file())
    if args.in_process:
        print(json.dumps({"files": len(files), "slowest_seconds": time_in_process(files)}))
        return 0
    outcomes = []
    with tempfile.TemporaryDirectory(prefix="read-corpus-") as tmp:
        for path in files:
            item = run_one(path, root, args.timeout, args.method, Path(tmp))
            outcomes.append(item)
            if item.outcome in ("traceback", "hang"):
                print(f"{item.outcome}: {item.file}: {item.message}", file=sys.stderr)
    summary = summarize(outcomes)
    slowest = max((o.seconds for o in outcomes), default=0.0)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = {"summary": summary, "files": [asdict(o) for o in outcomes]}
        args.json.write_text(json.dumps(payload, indent=1))
    print(markdown(summary, slowest) if args.markdown else json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
