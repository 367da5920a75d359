"""Vectorized number-to-text formatting for CSV/TXT writers (no per-row Python loop).

Numbers are laid out as digit bytes in an (rows, width) uint8 matrix, with 0 marking
bytes to drop; joining the columns and deleting the markers gives the text. Floats are
written in fixed point with `decimals` digits and trailing zeros trimmed (`1.5`, `-0.25`,
`3`); NaN/Inf as `nan`, `inf`, `-inf`. Integers are written exactly.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

BLOCK_ROWS = 1 << 18
_MAX_SCALED = 2**62  # beyond this a fixed-point float does not fit int64 digit arithmetic
_DIGIT = 48


# The four zero-padded digits of every number 0..9999, gathered four digits at a time
# (integer division is slow in numpy; one division per four digits instead of per digit).
_GROUPS = np.frombuffer(
    "".join(f"{k:04d}" for k in range(10_000)).encode(), dtype=np.uint8
).reshape(10_000, 4)


def _digits(magnitude: np.ndarray, keep_leading: bool = False, width: int | None = None):
    """Return (rows, width) digit bytes of non-negative int64 values, leading zeros marked 0."""
    if width is None:
        top = int(magnitude.max()) if magnitude.size else 0
        width = max(1, len(str(top)))
    groups = -(-width // 4)
    out = np.empty((len(magnitude), groups * 4), dtype=np.uint8)
    rest = magnitude.copy()
    for group in range(groups - 1, -1, -1):  # least significant group last in the row
        out[:, group * 4 : group * 4 + 4] = _GROUPS[rest % 10_000]
        rest //= 10_000
    out = out[:, groups * 4 - width :]
    if not keep_leading:
        powers = 10 ** np.arange(width - 1, -1, -1, dtype=np.int64)
        leading = magnitude[:, None] < powers[None, :]
        leading[:, -1] = False  # always keep the units digit
        np.multiply(out, ~leading, out=out)
    return out


def _special(values: np.ndarray, finite: np.ndarray) -> np.ndarray:
    """Return (rows, 4) bytes spelling nan / inf / -inf where not finite, markers elsewhere."""
    out = np.zeros((len(values), 4), dtype=np.uint8)
    words = {"nan": np.isnan(values), "inf": np.isposinf(values), "-inf": np.isneginf(values)}
    for word, rows in words.items():
        out[rows, : len(word)] = np.frombuffer(word.encode(), dtype=np.uint8)
    out[finite] = 0
    return out


def _format_int(values: np.ndarray) -> np.ndarray:
    values = values.astype(np.int64)
    sign = np.where(values < 0, ord("-"), 0).astype(np.uint8)[:, None]
    return np.hstack([sign, _digits(np.abs(values))])


def _format_float(values: np.ndarray, decimals: int) -> np.ndarray | None:
    values = values.astype(np.float64)
    finite = np.isfinite(values)
    scale = 10**decimals
    scaled = np.zeros(len(values), dtype=np.int64)
    magnitude = np.abs(values[finite]) * scale
    if magnitude.size and magnitude.max() >= _MAX_SCALED:
        return None
    scaled[finite] = np.round(magnitude).astype(np.int64)
    negative = finite & (values < 0) & (scaled > 0)
    sign = np.where(negative, ord("-"), 0).astype(np.uint8)[:, None]
    whole = _digits(scaled // scale)
    fraction = scaled % scale
    parts = [sign, whole]
    if decimals:
        frac = _digits(fraction, keep_leading=True, width=decimals)
        # A digit is trailing when it and every digit after it are zeros.
        trailing = np.logical_and.accumulate(frac[:, ::-1] == _DIGIT, axis=1)[:, ::-1]
        np.multiply(frac, ~trailing, out=frac)
        point = np.where(fraction > 0, ord("."), 0).astype(np.uint8)[:, None]
        parts += [point, frac]
    body = np.hstack(parts)
    np.multiply(body, finite[:, None], out=body)
    return np.hstack([body, _special(values, finite)])


def format_rows(
    columns: list[np.ndarray], decimals: list[int | None], delimiter: str = ","
) -> Iterator[bytes]:
    """Yield the text of the table, one block of rows at a time, each row ending in a newline.

    `decimals[k]` is None for an integer column, else the fixed-point digits of a float one.
    A float column too large for fixed point is written with `%.17g` for that block.
    """
    n = len(columns[0]) if columns else 0
    sep = np.frombuffer(delimiter.encode(), dtype=np.uint8)
    for start in range(0, n, BLOCK_ROWS):
        stop = min(n, start + BLOCK_ROWS)
        pieces: list[np.ndarray] = []
        for k, (column, digits) in enumerate(zip(columns, decimals, strict=True)):
            block = column[start:stop]
            if digits is None:
                text = _format_int(block)
            else:
                text = _format_float(block, digits)
                if text is None:
                    words = np.char.mod("%.17g", block.astype(np.float64)).astype("S")
                    text = np.frombuffer(words.tobytes(), dtype=np.uint8).reshape(len(block), -1)
                    text = text.copy()
            pieces.append(text)
            if k < len(columns) - 1:
                pieces.append(np.broadcast_to(sep, (stop - start, len(sep))))
        pieces.append(np.full((stop - start, 1), 10, dtype=np.uint8))
        table = np.hstack(pieces)
        yield table[table != 0].tobytes()
