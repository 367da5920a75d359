"""Text point files (.xyz .txt .csv .pts .asc .xyzrgb .xyzn): one point per line, separated
by whitespace, tabs, commas or semicolons.

Columns are x y z [r g b] [more]. An optional header line names the columns (e.g.
`x,y,z,r,g,b,label`, CloudCompare's `//X,Y,Z,R,G,B`, PDAL's `"X","Y","Z"`); names are
matched case-insensitively without quotes or unit suffixes (`X[m]`), a units row may follow
the names, and every column other than x/y/z and r/g/b|red/green/blue becomes a field.
Without names the layout is guessed from the first point lines, colours being 0-255
integers (see `_default_names`): a .pts file's 7 columns are Leica's `x y z intensity r g b`
or CloudCompare's `x y z r g b scalar`. A line holding a single integer before the points is
a point count (PTS); it is checked against the body. Lines starting with # or // are comments.
"""

from __future__ import annotations

import io
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from itertools import islice
from pathlib import Path

import numpy as np

from model.io.cloud import CloudInfo, PathLike, PointCloud
from model.io.common import checked_file, field_name, find_color_names, to_uint8_colors
from model.io.errors import CorruptFileError, EmptyCloudError
from model.io.textfmt import format_rows

CSV_DECIMALS = 6
_SNIFF_BYTES = 1 << 16
_COUNT_CHUNK = 1 << 24
_SAMPLE_ROWS = 2000
_UTF8_BOM = "\xef\xbb\xbf"  # as latin-1 decodes it (spreadsheet CSV exports start with it)
# Extensions that name their columns (open3d writes these; .xyzrgb colours are 0..1 floats).
_NAMED_BY_SUFFIX = {
    ".xyzrgb": ("x", "y", "z", "r", "g", "b"),
    ".xyzn": ("x", "y", "z", "nx", "ny", "nz"),
}
_UNIT_SUFFIX = re.compile(r"\s*[\[(][^\])]*[\])]$")
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$|^[+-]?(nan|inf|infinity)$", re.I)


@dataclass
class TextLayout:
    """How a text point file is laid out: delimiter, lines before data, column names."""

    delimiter: str | None  # None = any whitespace
    skip_lines: int
    names: list[str]
    declared_points: int | None  # from a PTS count line
    is_pts: bool
    nonblank_before: int  # header, comment and count lines before the first point


def _is_number(word: str) -> bool:
    return bool(_NUMBER.match(word))


def _split(line: str, delimiter: str | None) -> list[str]:
    return [w.strip() for w in line.split(delimiter)] if delimiter else line.split()


def column_name(word: str) -> str:
    """Return a header word as a column name: unquoted, lowercased, without a unit suffix.

    `"X"` -> `x`, `//X` -> `x`, `Red` -> `red`, `X[m]` / `X (m)` -> `x`, inner blanks -> `_`.
    """
    name = word.strip().removeprefix(_UTF8_BOM).strip().strip("\"'").lstrip("/#").strip()
    name = name.strip("\"'").lower()
    bare = _UNIT_SUFFIX.sub("", name).strip()
    return "_".join((bare or name).split())  # "Scalar field" -> scalar_field


def _header_names(text: str, delimiter: str | None, columns: int) -> list[str] | None:
    """Return the column names of a header line with `columns` words, or None if it has not."""
    for split in (delimiter, ",", ";", "\t", None):
        words = _split(text.lstrip("/#").strip(), split)
        if len(words) == columns and all(words):
            return [column_name(w) for w in words]
    return None


def _is_color_column(values: np.ndarray) -> bool:
    """Return True if every value is an integer 0..255 (how text files store colour)."""
    return bool(
        values.size
        and np.all(np.isfinite(values))
        and np.all(values == np.round(values))
        and values.min() >= 0
        and values.max() <= 255
    )


def _default_names(sample: np.ndarray, is_pts: bool, suffix: str = "") -> list[str]:
    """Return column names for a header-less file, guessed from its first point lines.

    Colours are 0-255 integers. 4 columns: xyz + `intensity` (.pts) or `label`. 6: xyz rgb
    when columns 4-6 look like colours. 7: PTS files are `x y z intensity r g b` (Leica) or
    `x y z r g b scalar` (CloudCompare): whichever triple looks like colours wins, Leica when
    both do; other files `x y z r g b label`. Columns that do not look like colours are
    `field_<k>`, never read as colours.
    """
    columns = sample.shape[1]
    names = ["x", "y", "z"]
    if suffix in _NAMED_BY_SUFFIX and columns == len(_NAMED_BY_SUFFIX[suffix]):
        return list(_NAMED_BY_SUFFIX[suffix])
    if columns == 4:
        return [*names, "intensity" if is_pts else "label"]
    leica = columns == 7 and _is_color_column(sample[:, 4:7])
    cc = columns >= 6 and _is_color_column(sample[:, 3:6])
    if leica and (is_pts or not cc):
        return [*names, "intensity", "r", "g", "b"]
    if cc:
        names += ["r", "g", "b"]
    extra = columns - len(names)
    if extra == 1 and columns == 7 and is_pts:
        return [*names, "scalar"]
    return names + (["label"] if extra == 1 else [f"field_{k}" for k in range(extra)])


def _sample(lines: list[str], delimiter: str | None, columns: int) -> np.ndarray:
    """Return the values of the point lines among `lines` that have `columns` numbers."""
    rows = []
    for line in lines:
        words = _split(line.strip(), delimiter)
        if len(words) == columns and all(_is_number(w) for w in words):
            rows.append([float(w) for w in words])
            if len(rows) >= _SAMPLE_ROWS:
                break
    return np.array(rows, dtype=np.float64).reshape(-1, columns)


def sniff(path: PathLike) -> TextLayout:
    """Return the layout of a text point file from its first lines; CorruptFileError if garbled.

    Before the first point line there may be comment lines (`#`, `//`), one header line
    naming the columns (optionally followed by a units row with as many words), and one
    point count line (PTS), in any order.
    """
    checked_file(path)
    with open(path, "rb") as f:
        head = f.read(_SNIFF_BYTES)
    if b"\x00" in head:
        raise CorruptFileError(f"{path}: binary data in a text point file")
    lines = head.decode("latin-1").splitlines()
    if len(head) == _SNIFF_BYTES and len(lines) > 1:
        lines = lines[:-1]  # the last line may be cut by the sniff window
    is_pts = Path(path).suffix.lower() == ".pts"
    declared = None
    before: list[tuple[int, str]] = []  # non-numeric lines before the data
    nonblank = 0
    for number, line in enumerate(lines):
        stripped = line.strip()
        if not stripped:
            continue
        delimiter = "," if "," in stripped else (";" if ";" in stripped else None)
        words = _split(stripped, delimiter)
        if not all(_is_number(w) for w in words):
            before.append((number, stripped))
            nonblank += 1
            if len(before) > 16:
                break
            continue
        if len(words) == 1 and declared is None:
            declared = int(float(words[0]))
            nonblank += 1
            continue
        if len(words) < 3:
            raise CorruptFileError(
                f"{path}: line {number + 1} has {len(words)} value(s); a point needs x y z"
            )
        names = _header(path, before, delimiter, len(words))
        if names is None:
            sample = _sample(lines[number:], delimiter, len(words))
            names = _default_names(sample, is_pts, Path(path).suffix.lower())
        return TextLayout(delimiter, number, names, declared, is_pts, nonblank)
    if not before and declared is None:
        raise EmptyCloudError(f"{path}: no point lines found")
    if before:
        where, text = before[0]
        raise CorruptFileError(f"{path}: line {where + 1} is not a line of numbers: {text[:80]!r}")
    raise EmptyCloudError(f"{path}: the file declares {declared} points but has no point lines")


def _header(
    path: PathLike, before: list[tuple[int, str]], delimiter: str | None, columns: int
) -> list[str] | None:
    """Return the names of the header among the non-numeric lines `before` the data, or None.

    The header is the last line naming x, y and z (else the last line with `columns` words);
    a units row may follow it. Any other line must be a comment, or the file is refused.
    """
    candidates = []
    for k, (_, text) in enumerate(before):
        names = _header_names(text, delimiter, columns)
        comment = text.startswith(("#", "//"))
        if names is not None and (not comment or {"x", "y", "z"} <= set(names)):
            candidates.append((k, names))
    named = [(k, names) for k, names in candidates if {"x", "y", "z"} <= set(names)]
    chosen = named[-1] if named else (candidates[-1] if candidates else None)
    allowed = set()
    if chosen is not None:
        allowed.add(chosen[0])
        if any(k == chosen[0] + 1 for k, _ in candidates):
            allowed.add(chosen[0] + 1)  # a units row under the names
    for k, (where, text) in enumerate(before):
        if k not in allowed and not text.startswith(("#", "//")):
            raise CorruptFileError(
                f"{path}: line {where + 1} is not a line of numbers: {text[:80]!r}"
            )
    return chosen[1] if chosen is not None else None


def _count_lines(path: PathLike) -> int:
    """Return the number of non-blank lines, scanning the file in 16 MiB blocks."""
    total = 0
    previous_end = -1  # offset of the last newline seen
    offset = 0
    last = b"\n"
    with open(path, "rb") as f:
        while block := f.read(_COUNT_CHUNK):
            raw = np.frombuffer(block, dtype=np.uint8)
            newlines = np.flatnonzero(raw == 10) + offset
            if len(newlines):
                starts = np.concatenate(([previous_end + 1], newlines[:-1] + 1))
                lengths = newlines - starts
                carriage = np.zeros(len(newlines), dtype=bool)
                local = newlines - offset - 1
                inside = local >= 0
                carriage[inside] = raw[local[inside]] == 13
                total += int(np.count_nonzero(lengths - carriage > 0))
                previous_end = int(newlines[-1])
            offset += len(block)
            last = block[-1:]
    if last != b"\n" and offset - previous_end > 1:
        total += 1
    return total


def _positions(layout: TextLayout, where: str) -> tuple[list[int], list[int] | None]:
    names = layout.names
    index = {name: k for k, name in enumerate(names)}
    xyz = [index[a] for a in "xyz"] if all(a in index for a in "xyz") else [0, 1, 2]
    colors = find_color_names(names)
    rgb = [index[c] for c in colors] if colors else None
    if len(set(xyz)) != 3:
        raise CorruptFileError(f"{where}: cannot tell which columns are x, y, z")
    return xyz, rgb


def inspect(path: PathLike) -> CloudInfo:
    """Return the summary of a text point file (sniffs the head, counts lines in one scan)."""
    layout = sniff(path)
    points = _count_lines(path) - layout.nonblank_before
    if points <= 0:
        raise EmptyCloudError(f"{path}: no point lines found")
    if layout.declared_points is not None and layout.declared_points != points:
        raise CorruptFileError(
            f"{path}: the count line declares {layout.declared_points:,} points but the file "
            f"has {points:,} point lines (truncated or lying header)"
        )
    xyz, rgb = _positions(layout, str(path))
    used = set(xyz) | set(rgb or ())
    fields = [field_name(n) for k, n in enumerate(layout.names) if k not in used]
    return CloudInfo("xyz", points, rgb is not None, fields)


def _parse(lines: Iterable[str], layout: TextLayout, where: str) -> np.ndarray:
    """Return the (rows, columns) float64 values of point lines; CorruptFileError if garbled."""
    try:
        values = np.loadtxt(
            lines, dtype=np.float64, delimiter=layout.delimiter, comments=("#", "//"), ndmin=2
        )
    except ValueError as err:
        raise CorruptFileError(f"{where}: malformed point line: {err}") from err
    if values.size and values.shape[1] != len(layout.names):
        raise CorruptFileError(
            f"{where}: lines have {values.shape[1]} values, expected {len(layout.names)}"
        )
    return values


def _cloud(values: np.ndarray, layout: TextLayout, where: str) -> PointCloud:
    xyz_cols, rgb_cols = _positions(layout, where)
    rgb = to_uint8_colors(values[:, rgb_cols]) if rgb_cols else None
    used = set(xyz_cols) | set(rgb_cols or ())
    fields: dict[str, np.ndarray] = {}
    for k, name in enumerate(layout.names):
        if k in used:
            continue
        column = values[:, k]
        finite = np.isfinite(column)
        if finite.all() and np.all(column == np.round(column)):
            column = column.astype(np.int64)
        fields[field_name(name)] = column
    return PointCloud(xyz=values[:, xyz_cols], rgb=rgb, fields=fields)


def read(path: PathLike) -> PointCloud:
    """Return the points of a text point file as a PointCloud (layout in the module docstring)."""
    inspect(path)
    layout = sniff(path)
    with open(path, "rb") as raw:
        text = io.TextIOWrapper(raw, encoding="latin-1")
        values = _parse(islice(text, layout.skip_lines, None), layout, str(path))
    if len(values) == 0:
        raise EmptyCloudError(f"{path}: no point lines found")
    return _cloud(values, layout, str(path))


def iter_chunks(path: PathLike, chunk_points: int) -> Iterator[PointCloud]:
    """Yield the points of a text file in PointClouds of at most chunk_points lines each."""
    inspect(path)
    layout = sniff(path)
    with open(path, "rb") as raw:
        text = io.TextIOWrapper(raw, encoding="latin-1")
        lines = islice(text, layout.skip_lines, None)
        while block := list(islice(lines, chunk_points)):
            values = _parse(block, layout, str(path))
            if len(values):
                yield _cloud(values, layout, str(path))


def write_csv(path: PathLike, cloud: PointCloud, labels: np.ndarray | None) -> None:
    """Write `x,y,z[,r,g,b][,label][,fields...]` with a header line.

    Comma separated for .csv, space separated otherwise. Coordinates and float fields are
    written in fixed point with `CSV_DECIMALS` decimals (1 micrometre for metres), trailing
    zeros trimmed; non-finite values as nan/inf. Numeric fields follow the label.
    """
    columns: list[np.ndarray] = [cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]]
    names = ["x", "y", "z"]
    decimals: list[int | None] = [CSV_DECIMALS] * 3
    if cloud.rgb is not None:
        columns += [cloud.rgb[:, 0], cloud.rgb[:, 1], cloud.rgb[:, 2]]
        names += ["r", "g", "b"]
        decimals += [None] * 3
    if labels is not None:
        columns.append(np.asarray(labels))
        names.append("label")
        decimals.append(None)
    for name, values in cloud.fields.items():
        if name in names or values.dtype.kind not in "biuf" or not name.isidentifier():
            continue
        columns.append(values)
        names.append(name)
        decimals.append(CSV_DECIMALS if values.dtype.kind == "f" else None)
    delimiter = "," if Path(path).suffix.lower() == ".csv" else " "
    with open(path, "wb") as f:
        f.write((delimiter.join(names) + "\n").encode("ascii"))
        for block in format_rows(columns, decimals, delimiter):
            f.write(block)
