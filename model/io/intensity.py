"""Intensity as a grey value: the colour a laser scan without colour can be given.

The `intensity` common parameter (`regiontx segment --intensity`, the API's
`params.intensity`) is `ignore` (the default) or `grey`. With `grey`, a cloud that has an
`intensity` field and no colour gets rgb = `intensity_grey(intensity)` before the method runs;
a cloud with colour, or without intensity, is left alone. It is opt-in because it has not
been measured on labelled scans with an intensity channel.
"""

from __future__ import annotations

import numpy as np

INTENSITY_MODES = ("ignore", "grey")
DEFAULT_INTENSITY = "ignore"
# The robust range: intensities below the 1st percentile are black, above the 99th white.
LOW_PERCENTILE = 1.0
HIGH_PERCENTILE = 99.0
_MID_GREY = 128


def check_intensity_mode(mode: str | None) -> str:
    """Return `mode` (None: the default "ignore"); ValueError naming the choices otherwise."""
    if mode is None:
        return DEFAULT_INTENSITY
    if mode not in INTENSITY_MODES:
        raise ValueError(f"intensity must be one of {', '.join(INTENSITY_MODES)}, got {mode!r}")
    return mode


def intensity_grey(intensity: np.ndarray) -> np.ndarray:
    """Return (N, 3) uint8 grey colours (r = g = b) for an (N,) intensity array.

    The 1st..99th percentile of the finite intensities is stretched to 0..255 and clipped,
    so a few very bright returns do not darken the rest. When that range is empty (a
    constant intensity) the value at it is mid grey, values below black and above white.
    Non-finite intensities are black; none finite: every point mid grey.
    """
    values = np.asarray(intensity, dtype=np.float64).reshape(-1)
    finite = np.isfinite(values)
    if not finite.any():
        return np.full((len(values), 3), _MID_GREY, dtype=np.uint8)
    low, high = np.percentile(values[finite], [LOW_PERCENTILE, HIGH_PERCENTILE])
    clean = np.where(finite, values, -np.inf)  # non-finite -> below the range -> black
    if high > low:
        grey = np.clip(np.round((clean - low) * (255.0 / (high - low))), 0, 255)
    else:
        grey = np.where(clean > low, 255, np.where(clean < low, 0, _MID_GREY))
    return np.repeat(grey.astype(np.uint8)[:, None], 3, axis=1)


def grey_from_intensity(
    rgb: np.ndarray | None, fields: dict[str, np.ndarray], mode: str | None
) -> np.ndarray | None:
    """Return the rgb a method gets: `intensity_grey(fields["intensity"])` when `mode` is
    "grey", `rgb` is None and there is an intensity field; otherwise `rgb` unchanged.
    ValueError for an unknown mode."""
    if check_intensity_mode(mode) != "grey" or rgb is not None or "intensity" not in fields:
        return rgb
    return intensity_grey(fields["intensity"])
