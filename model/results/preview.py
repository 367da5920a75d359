"""Preview pictures of a labelled cloud: top-down and perspective PNGs with a small legend.

Points are drawn in their instance colours (`model.io.instance_colors`, the colours of the
result files) with matplotlib's Agg canvas (no display, no GPU, no pyplot state), from a
`model.results.display.DisplaySample` cut to `PREVIEW_POINTS`: large clouds are subsampled for the
picture, never for the labels. Flat instances at the top (a ceiling, a roof:
`overhead_mask`) are left out of the picture so the inside shows; the legend says so, and
gives the instance count, the points and the largest instances. Torch-free: the API may
render a size that was not pre-rendered.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from model.io import instance_colors
from model.results.display import DisplaySample, sample_cloud

VIEWS = ("top", "perspective")
DEFAULT_VIEW = "top"
DEFAULT_WIDTH = 960
DEFAULT_HEIGHT = 720
MIN_SIZE = 64
MAX_SIZE = 2048
PREVIEW_POINTS = 250_000
LEGEND_INSTANCES = 8
BACKGROUND = "#f4f4f2"
_DPI = 100
_PLOT_SHARE = 0.74  # of the width; the legend takes the rest
OVERHEAD_BAND = 0.1  # of the height range: where a ceiling's mean height lies
OVERHEAD_FLAT = 0.05  # of the height range: a ceiling's height spread is under this
OVERHEAD_SHARE = 0.02  # of the drawn points: smaller high flat things (lamps) stay
_AZIMUTH = np.deg2rad(-55.0)
_ELEVATION = np.deg2rad(32.0)


class PreviewError(ValueError):
    """A preview that cannot be drawn as asked (unknown view, size out of range)."""


def check_request(view: str, width: int, height: int) -> None:
    """Raise PreviewError unless `view` is one of VIEWS and both sizes are in range."""
    if view not in VIEWS:
        raise PreviewError(f"view must be one of {', '.join(VIEWS)}, got {view!r}")
    for name, value in (("width", width), ("height", height)):
        if not MIN_SIZE <= value <= MAX_SIZE:
            raise PreviewError(f"{name} must be {MIN_SIZE}..{MAX_SIZE} pixels, got {value}")


def _top(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (u, v) image coordinates of a top-down view and the draw order (low first)."""
    return xyz[:, :2], np.argsort(xyz[:, 2], kind="stable")


def _perspective(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (u, v) of a perspective view from a raised corner and the draw order (far first)."""
    centre = 0.5 * (np.percentile(xyz, 1, axis=0) + np.percentile(xyz, 99, axis=0))
    radius = max(float(np.percentile(np.linalg.norm(xyz - centre, axis=1), 99)), 1e-6)
    ca, sa, ce, se = np.cos(_AZIMUTH), np.sin(_AZIMUTH), np.cos(_ELEVATION), np.sin(_ELEVATION)
    back = np.array([ce * ca, ce * sa, se])  # from the centre towards the camera
    right = np.array([-sa, ca, 0.0])
    up = np.cross(back, right)
    rel = xyz - (centre + 2.6 * radius * back)
    depth = -(rel @ back)
    depth = np.maximum(depth, 1e-3 * radius)
    uv = np.stack([rel @ right, rel @ up], axis=1) / depth[:, None]
    return uv, np.argsort(-depth, kind="stable")


def overhead_mask(xyz: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Return a bool mask of the points of flat instances at the top (ceilings, roofs).

    An instance is overhead when its mean height is in the top `OVERHEAD_BAND` of the
    cloud's 1-99 % height range, its height spread is under `OVERHEAD_FLAT` of that range,
    and it holds at least `OVERHEAD_SHARE` of the points: the pictures leave it out so the
    room or hall under it shows. Tree tops and other uneven high instances stay.
    """
    valid = labels >= 0
    if not valid.any():
        return np.zeros(len(labels), dtype=bool)
    z = xyz[:, 2]
    low, high = np.percentile(z, 1), np.percentile(z, 99)
    extent = max(float(high - low), 1e-9)
    ids = np.where(valid, labels, 0).astype(np.int64)
    counts = np.bincount(ids, weights=valid, minlength=1)
    sums = np.bincount(ids, weights=np.where(valid, z, 0.0), minlength=1)
    squares = np.bincount(ids, weights=np.where(valid, z * z, 0.0), minlength=1)
    mean = sums / np.maximum(counts, 1)
    spread = np.sqrt(np.maximum(squares / np.maximum(counts, 1) - mean**2, 0.0))
    overhead = (
        (mean > low + (1.0 - OVERHEAD_BAND) * extent)
        & (spread < OVERHEAD_FLAT * extent)
        & (counts >= OVERHEAD_SHARE * len(labels))
    )
    return valid & overhead[ids]


def _legend_lines(
    sample: DisplaySample, drawn: int, hidden: int
) -> tuple[str, list[tuple[int, int]]]:
    sizes = np.asarray(sample.instance_sizes)
    count = int(np.count_nonzero(sizes))
    title = f"{count:,} instances\n{sample.total_points:,} points"
    if drawn < sample.total_points:
        title += f"\n({drawn:,} drawn)"
    if hidden:
        title += f"\nceiling hidden ({hidden} instance{'s' if hidden > 1 else ''})"
    largest = np.argsort(-sizes, kind="stable")[: min(LEGEND_INSTANCES, count)]
    return title, [(int(i), int(sizes[i])) for i in largest]


def render_preview(
    sample: DisplaySample,
    view: str = DEFAULT_VIEW,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    max_points: int = PREVIEW_POINTS,
) -> bytes:
    """Return PNG bytes (width x height) of the sample in instance colours with a legend."""
    from matplotlib.figure import Figure  # Agg canvas below: no GUI backend is touched

    check_request(view, width, height)
    shown = sample.head(min(len(sample), max_points))
    xyz = shown.xyz.astype(np.float64)
    labels = shown.labels
    overhead = overhead_mask(xyz, labels)
    hidden = int(np.unique(labels[overhead]).size)
    if overhead.any() and not overhead.all():
        xyz, labels = xyz[~overhead], labels[~overhead]
    else:
        hidden = 0
    uv, order = _top(xyz) if view == "top" else _perspective(xyz)
    colours = instance_colors(labels)[order] / 255.0
    uv = uv[order]

    figure = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI, facecolor=BACKGROUND)
    axes = figure.add_axes((0.01, 0.01, _PLOT_SHARE - 0.02, 0.98))
    axes.set_facecolor(BACKGROUND)
    axes.set_axis_off()
    axes.set_aspect("equal", adjustable="box")
    plot_pixels = width * _PLOT_SHARE * height
    pixel = float(np.clip(np.sqrt(plot_pixels / max(len(uv), 1)) * 0.9, 1.0, 6.0))
    marker_area = (pixel * 72.0 / _DPI) ** 2
    axes.scatter(uv[:, 0], uv[:, 1], s=marker_area, c=colours, marker="s", linewidths=0)
    if len(uv):
        low, high = np.percentile(uv, 0.5, axis=0), np.percentile(uv, 99.5, axis=0)
        pad = 0.03 * max(float((high - low).max()), 1e-6)
        axes.set_xlim(low[0] - pad, high[0] + pad)
        axes.set_ylim(low[1] - pad, high[1] + pad)

    title, largest = _legend_lines(sample, len(shown), hidden)
    scale = min(width, 1.4 * height) / DEFAULT_WIDTH
    font = max(6.0, 11.0 * scale)
    left = _PLOT_SHARE + 0.01
    figure.text(left, 0.97, f"{view} view", fontsize=font * 1.1, weight="bold", va="top")
    figure.text(left, 0.91, title, fontsize=font, va="top", linespacing=1.4)
    label_colours = instance_colors(np.array([i for i, _ in largest], dtype=np.int64)) / 255.0
    row_px = max(12.0, 24.0 * scale)
    row, square = row_px / height, 0.65 * row_px
    top = 0.70
    if largest:
        figure.text(left, top + row, "largest instances", fontsize=font, va="top")
    for k, ((ident, size), colour) in enumerate(zip(largest, label_colours, strict=True)):
        y = top - k * row
        if y - row < 0.0:
            break
        figure.patches.append(
            _square(figure, left, y - square / height, square / width, square / height, colour)
        )
        text = f"#{ident}  {size:,} pts"
        figure.text(left + 0.03, y, text, fontsize=font * 0.9, va="top")

    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(figure)
    buffer = io.BytesIO()
    canvas.print_png(buffer)
    return buffer.getvalue()


def _square(figure: Any, x: float, y: float, w: float, h: float, colour: np.ndarray) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle((x, y), w, h, transform=figure.transFigure, facecolor=colour, linewidth=0)


def write_preview(
    path: str | Path,
    xyz: np.ndarray,
    labels: np.ndarray,
    view: str = DEFAULT_VIEW,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
) -> Path:
    """Render a labelled cloud (subsampled for the picture only) to a PNG; returns its path."""
    check_request(view, width, height)
    sample = sample_cloud(xyz, None, labels, budget=PREVIEW_POINTS)
    target = Path(path)
    target.write_bytes(render_preview(sample, view, width, height))
    return target
