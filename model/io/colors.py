"""Deterministic display colours for instance labels."""

from __future__ import annotations

import numpy as np

GREY = np.array([128, 128, 128], dtype=np.uint8)
_GOLDEN = 0.618033988749895


def instance_colors(labels: np.ndarray) -> np.ndarray:
    """Return (N, 3) uint8 colours: the same label always gets the same colour, -1 gets grey.

    Hues step by the golden ratio so consecutive labels get clearly different colours;
    saturation and value vary a little with the label to separate labels of similar hue.
    Colours are computed once per distinct label and gathered, so N can be large.
    """
    labels = np.asarray(labels).astype(np.int64, copy=False)
    if labels.size == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    low, high = int(labels.min()), int(labels.max())
    if high - low <= 2 * labels.size + 1024:
        return _colors_of(np.arange(low, high + 1))[labels - low]
    distinct, inverse = np.unique(labels, return_inverse=True)
    return _colors_of(distinct)[inverse.reshape(-1)]


def _colors_of(labels: np.ndarray) -> np.ndarray:
    """Return the colour of each label in `labels` (int64), computed directly."""
    hue = np.mod(labels * _GOLDEN, 1.0)
    sat = 0.55 + 0.35 * np.mod(labels * 0.37, 1.0)
    val = 0.75 + 0.25 * np.mod(labels * 0.71, 1.0)
    sector = np.floor(hue * 6.0).astype(np.int64) % 6
    frac = hue * 6.0 - np.floor(hue * 6.0)
    p = val * (1.0 - sat)
    q = val * (1.0 - sat * frac)
    t = val * (1.0 - sat * (1.0 - frac))
    # Standard HSV -> RGB table: for each sector, which of (v, t, p, q) goes to r, g, b.
    choices = np.stack([val, t, p, q], axis=-1)
    table = np.array([[0, 1, 2], [3, 0, 2], [2, 0, 1], [2, 3, 0], [1, 2, 0], [0, 2, 3]])
    rgb = np.take_along_axis(choices, table[sector], axis=-1)
    colors = np.round(rgb * 255.0).astype(np.uint8)
    colors[labels < 0] = GREY
    return colors
