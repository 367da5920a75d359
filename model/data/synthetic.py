"""Procedural, seeded, instance-labelled scenes (rooms, industrial halls); `regiontx generate`.

A scene is a list of primitive surfaces (rectangles, open cylinders, discs, torus sections
for pipe elbows), each owned by one instance. Points are drawn in chunks: surfaces are
picked by area-weighted multinomial allocation, points are placed on them uniformly, then
thinned by a scanner-distance density (points far from one or two virtual scanner
positions are kept less often) and dropped inside random occluder spheres and slabs
(occlusion gaps). Gaussian sensor noise is added and every point gets its instance's colour
with per-point jitter. The layout depends on the seed only, so the same seed at different
point counts gives the same scene at different densities.

No torch here: training-data simulation, tests, benchmarks and the demo all import this.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from model.data.scene import Scene

SCENE_KINDS = ("room", "industrial")

# Most candidates drawn per sampling round: bounds the temporaries at ~100 MB.
_CHUNK_POINTS = 2_000_000
MIN_POINTS = 100
MAX_POINTS = 200_000_000


class SceneParameterError(ValueError):
    """Raised for an unknown scene kind or an unusable point count; str(e) is for a user."""


@dataclass
class _Surfaces:
    """Primitive surfaces of a scene being built; every surface belongs to one instance."""

    # rectangles: origin + u*e1 + v*e2, u, v in [0, 1]
    rect: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = field(default_factory=list)
    # open cylinders: base centre, unit axis, radius, height
    cyl: list[tuple[np.ndarray, np.ndarray, float, float, int]] = field(default_factory=list)
    # discs: centre, unit normal, radius
    disc: list[tuple[np.ndarray, np.ndarray, float, int]] = field(default_factory=list)
    # torus sections (elbows): centre, unit b1 (phi = 0), unit b2 (phi = 90 deg), major R,
    # minor r, swept angle
    torus: list[tuple[np.ndarray, np.ndarray, np.ndarray, float, float, float, int]] = field(
        default_factory=list
    )
    colors: list[np.ndarray] = field(default_factory=list)  # base colour per instance id - 1

    def new_instance(self, color: np.ndarray) -> int:
        """Register a new instance with its base colour; returns its id (>= 1)."""
        self.colors.append(np.clip(np.asarray(color, dtype=np.float64), 0, 255))
        return len(self.colors)

    def add_rect(self, origin: ArrayLike, e1: ArrayLike, e2: ArrayLike, inst: int) -> None:
        self.rect.append((_v(origin), _v(e1), _v(e2), inst))

    def add_box(
        self,
        center: ArrayLike,
        half: ArrayLike,
        yaw: float,
        inst: int,
        bottom: bool = False,
        top: bool = True,
    ) -> None:
        """Add the faces of a yaw-rotated box (centre, half extents); bottom/top optional."""
        c, s = np.cos(yaw), np.sin(yaw)
        axes = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        center = _v(center)
        half = _v(half)
        for a in range(3):
            b, d = [i for i in range(3) if i != a]
            for sign in (-1.0, 1.0):
                if a == 2 and ((sign < 0 and not bottom) or (sign > 0 and not top)):
                    continue
                origin = center + sign * half[a] * axes[a] - half[b] * axes[b] - half[d] * axes[d]
                self.add_rect(origin, 2 * half[b] * axes[b], 2 * half[d] * axes[d], inst)

    def add_cylinder(
        self, base: ArrayLike, axis: ArrayLike, radius: float, height: float, inst: int
    ) -> None:
        axis = _v(axis)
        self.cyl.append((_v(base), axis / np.linalg.norm(axis), float(radius), float(height), inst))

    def add_disc(self, center: ArrayLike, normal: ArrayLike, radius: float, inst: int) -> None:
        normal = _v(normal)
        self.disc.append((_v(center), normal / np.linalg.norm(normal), float(radius), inst))

    def add_torus(
        self,
        center: ArrayLike,
        b1: ArrayLike,
        b2: ArrayLike,
        major: float,
        minor: float,
        sweep: float,
        inst: int,
    ) -> None:
        self.torus.append((_v(center), _v(b1), _v(b2), float(major), float(minor), sweep, inst))


def _v(x: ArrayLike) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def _perpendicular_basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return two unit vectors (M,3) each perpendicular to the unit axes (M,3) and each other."""
    helper = np.where(np.abs(axis[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    b1 = np.cross(axis, helper)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    return b1, np.cross(axis, b1)


@dataclass
class _Layout:
    """A scene's surfaces plus its scanner positions and occluders."""

    name: str
    surfaces: _Surfaces
    scanners: np.ndarray  # (S,3)
    density_ref: float  # distance (m) under which a scanner samples at full density
    density_min: float  # density floor far from every scanner
    spheres: np.ndarray  # (K,4) centre, radius
    slabs: np.ndarray  # (L,7) centre(3), half extents(3), yaw
    noise_sigma: float


# ----------------------------------------------------------------------------- layouts


class _Footprints:
    """Axis-aligned xy footprints of placed objects, to keep new objects from overlapping."""

    def __init__(self) -> None:
        self.boxes: list[tuple[float, float, float, float]] = []

    def free(self, xmin: float, ymin: float, xmax: float, ymax: float, margin: float) -> bool:
        return all(
            xmin - margin >= b[2]
            or xmax + margin <= b[0]
            or ymin - margin >= b[3]
            or ymax + margin <= b[1]
            for b in self.boxes
        )

    def add(self, xmin: float, ymin: float, xmax: float, ymax: float) -> None:
        self.boxes.append((xmin, ymin, xmax, ymax))


def _yaw_aabb(
    cx: float, cy: float, hx: float, hy: float, yaw: float
) -> tuple[float, float, float, float]:
    ex = abs(hx * np.cos(yaw)) + abs(hy * np.sin(yaw))
    ey = abs(hx * np.sin(yaw)) + abs(hy * np.cos(yaw))
    return cx - ex, cy - ey, cx + ex, cy + ey


def _jitter_color(rng: np.random.Generator, base: ArrayLike, spread: float = 18.0) -> np.ndarray:
    return np.clip(np.asarray(base, dtype=np.float64) + rng.normal(0, spread, 3), 0, 255)


_ROOM_COLORS = {
    "floor": [(150, 120, 90), (120, 120, 125), (180, 160, 130), (90, 70, 55)],
    "wall": [(225, 220, 205), (200, 210, 215), (230, 215, 190), (210, 200, 200)],
    "ceiling": [(240, 240, 235)],
    "wood": [(160, 110, 60), (120, 80, 45), (190, 150, 100), (230, 230, 225)],
    "chair": [(40, 40, 45), (180, 40, 40), (40, 80, 160), (200, 170, 60), (90, 140, 80)],
    "box": [(190, 150, 100), (170, 130, 80), (220, 220, 220), (60, 110, 170)],
    "bin": [(60, 60, 60), (30, 120, 60), (200, 200, 200), (180, 60, 30)],
}


def _pick(rng: np.random.Generator, palette: list) -> np.ndarray:
    return _jitter_color(rng, palette[int(rng.integers(len(palette)))])


def _add_table(
    s: _Surfaces,
    rng: np.random.Generator,
    cx: float,
    cy: float,
    yaw: float,
    hx: float,
    hy: float,
    height: float,
) -> None:
    """Add a table (top and four legs) as one instance."""
    inst = s.new_instance(_pick(rng, _ROOM_COLORS["wood"]))
    top_t = 0.02
    s.add_box((cx, cy, height - top_t), (hx, hy, top_t), yaw, inst, bottom=True)
    leg = 0.025
    leg_h = (height - 2 * top_t) / 2
    c, si = np.cos(yaw), np.sin(yaw)
    for lx, ly in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        ox, oy = lx * (hx - 0.06), ly * (hy - 0.06)
        s.add_box(
            (cx + c * ox - si * oy, cy + si * ox + c * oy, leg_h),
            (leg, leg, leg_h),
            yaw,
            inst,
            top=False,
        )


def _add_chair(s: _Surfaces, rng: np.random.Generator, cx: float, cy: float, yaw: float) -> None:
    """Add a chair (seat, four legs, backrest on its local -x side) as one instance."""
    inst = s.new_instance(_pick(rng, _ROOM_COLORS["chair"]))
    seat_z = float(rng.uniform(0.42, 0.48))
    half = float(rng.uniform(0.2, 0.25))
    s.add_box((cx, cy, seat_z), (half, half, 0.025), yaw, inst, bottom=True)
    c, si = np.cos(yaw), np.sin(yaw)
    leg_h = (seat_z - 0.025) / 2
    for lx, ly in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        ox, oy = lx * (half - 0.03), ly * (half - 0.03)
        s.add_box(
            (cx + c * ox - si * oy, cy + si * ox + c * oy, leg_h),
            (0.018, 0.018, leg_h),
            yaw,
            inst,
            top=False,
        )
    back_h = float(rng.uniform(0.18, 0.25))
    ox = -(half - 0.02)  # backrest on the chair's local -x side
    s.add_box(
        (cx + c * ox, cy + si * ox, seat_z + 0.025 + back_h),
        (0.02, half, back_h),
        yaw,
        inst,
        bottom=True,
    )


def _add_shelf(
    s: _Surfaces,
    rng: np.random.Generator,
    cx: float,
    cy: float,
    yaw: float,
    width: float,
    depth: float,
    height: float,
) -> None:
    """Add a shelf (sides, back on its local -x side, boards) as one instance."""
    inst = s.new_instance(_pick(rng, _ROOM_COLORS["wood"]))
    c, si = np.cos(yaw), np.sin(yaw)
    t = 0.015
    hw, hd = width / 2, depth / 2

    def at(ox: float, oy: float) -> tuple[float, float]:
        return cx + c * ox - si * oy, cy + si * ox + c * oy

    for side in (-1, 1):  # side panels at local y = +-hw
        x, y = at(0.0, side * (hw - t))
        s.add_box((x, y, height / 2), (hd, t, height / 2), yaw, inst)
    x, y = at(-(hd - t), 0.0)  # back panel
    s.add_box((x, y, height / 2), (t, hw - 2 * t, height / 2), yaw, inst)
    n_boards = int(rng.integers(3, 6))
    for z in np.linspace(0.05, height - t, n_boards):
        s.add_box((cx, cy, z), (hd - 2 * t, hw - 2 * t, t), yaw, inst, bottom=True)


_ROOM_GAP = 0.05  # least distance (m) between the footprints of floor objects in a room


def _add_shell(
    s: _Surfaces,
    rng: np.random.Generator,
    size: tuple[float, float, float],
    palette: dict[str, list],
    top: str,
    top_chance: float,
    ceiling: bool | None,
) -> None:
    """Add the floor, the four walls and (with probability `top_chance`, or as `ceiling`
    says) the `top` surface (ceiling or roof) of a box-shaped space of `size` (lx, ly, hz)."""
    lx, ly, hz = size
    floor = s.new_instance(_pick(rng, palette["floor"]))
    s.add_rect((0, 0, 0), (lx, 0, 0), (0, ly, 0), floor)
    wall_color = _pick(rng, palette["wall"])
    for origin, edge in (
        ((0, 0, 0), (lx, 0, 0)),
        ((lx, 0, 0), (0, ly, 0)),
        ((lx, ly, 0), (-lx, 0, 0)),
        ((0, ly, 0), (0, -ly, 0)),
    ):
        s.add_rect(origin, edge, (0, 0, hz), s.new_instance(_jitter_color(rng, wall_color, 6)))
    has_top = bool(rng.random() < top_chance) if ceiling is None else ceiling
    if has_top:
        s.add_rect((0, 0, hz), (lx, 0, 0), (0, ly, 0), s.new_instance(palette[top][0]))


def _place_shelves(
    s: _Surfaces, rng: np.random.Generator, feet: _Footprints, lx: float, ly: float
) -> None:
    """Add 1-3 shelves standing against the walls, backs to the wall."""
    for _ in range(int(rng.integers(1, 4))):
        width, depth, height = rng.uniform(0.7, 1.4), rng.uniform(0.3, 0.45), rng.uniform(1.2, 2.2)
        for _try in range(20):
            wall = int(rng.integers(4))
            yaw = (0.0, np.pi / 2, np.pi, -np.pi / 2)[wall]
            along = rng.uniform(width / 2 + 0.1, (ly if wall % 2 == 0 else lx) - width / 2 - 0.1)
            d = depth / 2 + 0.01
            cx, cy = ((d, along), (along, d), (lx - d, along), (along, ly - d))[wall]
            box = _yaw_aabb(cx, cy, depth / 2, width / 2, yaw)
            if feet.free(*box, _ROOM_GAP):
                feet.add(*box)
                _add_shelf(s, rng, cx, cy, yaw, width, depth, height)
                break


def _place_table_chairs(
    s: _Surfaces,
    rng: np.random.Generator,
    feet: _Footprints,
    room: tuple[float, float],
    table: tuple[float, float, float, float, float],
) -> None:
    """Add chairs on the long sides of `table` (cx, cy, yaw, hx, hy), facing it, seats reaching
    a little under the top: they are checked against everything but their own table."""
    lx, ly = room
    cx, cy, yaw, hx, hy = table
    c, si = np.cos(yaw), np.sin(yaw)
    for side in (-1.0, 1.0):
        for off in rng.uniform(-hx * 0.6, hx * 0.6, int(rng.integers(1, 3))):
            dist = hy + float(rng.uniform(0.15, 0.35))
            ox, oy = off, side * dist
            px, py = cx + c * ox - si * oy, cy + si * ox + c * oy
            # the backrest (local -x) points away from the table
            chair_yaw = yaw - side * np.pi / 2 + float(rng.normal(0, 0.15))
            cb = _yaw_aabb(px, py, 0.25, 0.25, chair_yaw)
            inside = cb[0] > 0.05 and cb[1] > 0.05 and cb[2] < lx - 0.05
            if inside and cb[3] < ly - 0.05 and feet.free(*cb, _ROOM_GAP):
                feet.add(*cb)
                _add_chair(s, rng, px, py, chair_yaw)


def _place_tables(
    s: _Surfaces, rng: np.random.Generator, feet: _Footprints, lx: float, ly: float
) -> list[tuple[float, float, float, float, float, float]]:
    """Add 1-2 tables with chairs around them; returns each placed table's
    (cx, cy, yaw, hx, hy, height)."""
    table_tops: list[tuple[float, float, float, float, float, float]] = []
    for _ in range(int(rng.integers(1, 3))):
        hx, hy = rng.uniform(0.5, 0.9), rng.uniform(0.35, 0.5)
        height = float(rng.uniform(0.72, 0.76))
        for _try in range(30):
            yaw = float(rng.choice([0.0, np.pi / 2]) + rng.normal(0, 0.1))
            cx, cy = rng.uniform(1.0, lx - 1.0), rng.uniform(1.0, ly - 1.0)
            box = _yaw_aabb(cx, cy, hx, hy, yaw)
            if feet.free(*box, 0.15):
                _add_table(s, rng, cx, cy, yaw, hx, hy, height)
                table_tops.append((cx, cy, yaw, hx, hy, height))
                _place_table_chairs(s, rng, feet, (lx, ly), (cx, cy, yaw, hx, hy))
                feet.add(*box)
                break
    return table_tops


def _place_loose_objects(
    s: _Surfaces, rng: np.random.Generator, feet: _Footprints, lx: float, ly: float
) -> None:
    """Add loose chairs, boxes and bins on the free floor."""

    def place(hx: float, hy: float, yaw: float) -> tuple[float, float] | None:
        for _try in range(30):
            cx, cy = rng.uniform(hx + 0.1, lx - hx - 0.1), rng.uniform(hy + 0.1, ly - hy - 0.1)
            box = _yaw_aabb(cx, cy, hx, hy, yaw)
            if feet.free(*box, _ROOM_GAP):
                feet.add(*box)
                return cx, cy
        return None

    for _ in range(int(rng.integers(0, 3))):
        yaw = float(rng.uniform(-np.pi, np.pi))
        if (p := place(0.25, 0.25, yaw)) is not None:
            _add_chair(s, rng, p[0], p[1], yaw)
    for _ in range(int(rng.integers(2, 7))):
        half = rng.uniform(0.1, 0.35, 3)
        yaw = float(rng.uniform(-np.pi, np.pi))
        if (p := place(half[0], half[1], yaw)) is not None:
            inst = s.new_instance(_pick(rng, _ROOM_COLORS["box"]))
            s.add_box((p[0], p[1], half[2]), half, yaw, inst)
    for _ in range(int(rng.integers(1, 4))):
        radius, height = float(rng.uniform(0.12, 0.3)), float(rng.uniform(0.35, 1.0))
        if (p := place(radius, radius, 0.0)) is not None:
            inst = s.new_instance(_pick(rng, _ROOM_COLORS["bin"]))
            s.add_cylinder((p[0], p[1], 0.0), (0, 0, 1), radius, height, inst)
            s.add_disc((p[0], p[1], height), (0, 0, 1), radius, inst)


def _place_table_top_boxes(
    s: _Surfaces,
    rng: np.random.Generator,
    table_tops: list[tuple[float, float, float, float, float, float]],
) -> None:
    """Add small boxes resting on the table tops, apart from each other (footprints in the
    table's axes)."""
    for cx, cy, yaw, hx, hy, height in table_tops:
        on_top = _Footprints()
        for _ in range(int(rng.integers(0, 3))):
            half = rng.uniform(0.05, 0.15, 3)
            ox, oy = (
                rng.uniform(-hx + half[0], hx - half[0]),
                rng.uniform(-hy + half[1], hy - half[1]),
            )
            if not on_top.free(ox - half[0], oy - half[1], ox + half[0], oy + half[1], 0.03):
                continue
            on_top.add(ox - half[0], oy - half[1], ox + half[0], oy + half[1])
            c, si = np.cos(yaw), np.sin(yaw)
            inst = s.new_instance(_pick(rng, _ROOM_COLORS["box"]))
            s.add_box(
                (cx + c * ox - si * oy, cy + si * ox + c * oy, height + half[2]), half, yaw, inst
            )


def _room_scanners_and_occluders(
    rng: np.random.Generator, lx: float, ly: float, hz: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return a room's (scanners (S,3), occluder spheres (6,4), occluder slabs (3,7))."""
    n_scanners = int(rng.integers(1, 3))
    scanners = np.column_stack(
        [
            rng.uniform(1.0, lx - 1.0, n_scanners),
            rng.uniform(1.0, ly - 1.0, n_scanners),
            np.full(n_scanners, 1.5),
        ]
    )
    spheres = np.column_stack(
        [
            rng.uniform(0, lx, 6),
            rng.uniform(0, ly, 6),
            rng.uniform(0, hz, 6),
            rng.uniform(0.1, 0.35, 6),
        ]
    )
    n_slabs = 3
    slabs = np.column_stack(
        [
            rng.uniform(0, lx, n_slabs),
            rng.uniform(0, ly, n_slabs),
            rng.uniform(0.3, hz, n_slabs),
            rng.uniform(0.03, 0.08, n_slabs),
            rng.uniform(0.3, 1.0, n_slabs),
            rng.uniform(0.3, 1.0, n_slabs),
            rng.uniform(-np.pi, np.pi, n_slabs),
        ]
    )
    return scanners, spheres, slabs


def _room_layout(rng: np.random.Generator, seed: int, ceiling: bool | None) -> _Layout:
    """Return a 4-8 m room: shell, shelves, tables with chairs, loose objects, boxes on the
    tables, then the scanners and occluders (each step draws from `rng` in this order)."""
    s = _Surfaces()
    lx, ly = rng.uniform(4.0, 8.0, 2)
    hz = float(rng.uniform(2.5, 3.1))
    _add_shell(s, rng, (lx, ly, hz), _ROOM_COLORS, "ceiling", 0.6, ceiling)
    feet = _Footprints()
    _place_shelves(s, rng, feet, lx, ly)
    table_tops = _place_tables(s, rng, feet, lx, ly)
    _place_loose_objects(s, rng, feet, lx, ly)
    _place_table_top_boxes(s, rng, table_tops)
    scanners, spheres, slabs = _room_scanners_and_occluders(rng, lx, ly, hz)
    return _Layout(
        name=f"room-{seed}",
        surfaces=s,
        scanners=scanners,
        density_ref=1.5,
        density_min=0.12,
        spheres=spheres,
        slabs=slabs,
        noise_sigma=float(rng.uniform(0.003, 0.005)),
    )


_IND_COLORS = {
    "floor": [(130, 130, 125), (150, 145, 135), (110, 115, 110)],
    "wall": [(190, 195, 200), (170, 175, 165), (200, 190, 175)],
    "roof": [(160, 165, 170)],
    "column": [(230, 190, 40), (140, 140, 145), (60, 90, 150)],
    "beam": [(60, 90, 150), (180, 50, 40), (140, 140, 145)],
    "pipe": [(40, 140, 70), (200, 60, 40), (220, 220, 215), (230, 190, 40), (120, 120, 125)],
    "tank": [(225, 225, 220), (180, 185, 190), (70, 110, 170)],
    "tray": [(175, 178, 182)],
    "machine": [(40, 120, 80), (60, 100, 170), (230, 120, 30), (120, 120, 120)],
}


def _add_pipe(s: _Surfaces, rng: np.random.Generator, points: np.ndarray, radius: float) -> None:
    """Add one pipe run through the corner `points` (right-angle turns) with torus elbows."""
    inst = s.new_instance(_pick(rng, _IND_COLORS["pipe"]))
    bend = 2.5 * radius
    dirs = np.diff(points, axis=0)
    lengths = np.linalg.norm(dirs, axis=1)
    units = dirs / lengths[:, None]
    for i in range(len(units)):
        start = points[i] + (bend * units[i] if i > 0 else 0.0)
        end = points[i + 1] - (bend * units[i] if i < len(units) - 1 else 0.0)
        length = float(np.linalg.norm(end - start))
        if length > 1e-3:
            s.add_cylinder(start, units[i], radius, length, inst)
        if i < len(units) - 1:
            # quarter torus centred at corner - bend*u_in + bend*u_out
            u_in, u_out = units[i], units[i + 1]
            center = points[i + 1] - bend * u_in + bend * u_out
            s.add_torus(center, -u_out, u_in, bend, radius, np.pi / 2, inst)


@dataclass
class _Hall:
    """An industrial hall being furnished: its size, the floor footprints taken, and the
    lanes half-way between column lines that carry pipes and trays."""

    lx: float
    ly: float
    hz: float
    feet: _Footprints
    lane_x: np.ndarray
    lane_y: np.ndarray
    beam_z: float  # centre height of the beams
    beam_half: tuple[float, float]  # half width, half height of a beam


def _place_columns_and_beams(
    s: _Surfaces, rng: np.random.Generator, lx: float, ly: float, hz: float
) -> _Hall:
    """Add a column grid with beams along x between neighbouring columns under the roof;
    returns the hall with the columns' footprints and the lanes between column lines."""
    feet = _Footprints()
    spacing = float(rng.uniform(6.0, 10.0))
    xs = np.linspace(0.0, lx, max(2, round(lx / spacing)) + 1)[1:-1]
    ys = np.linspace(0.0, ly, max(2, round(ly / spacing)) + 1)[1:-1]
    col_half = float(rng.uniform(0.15, 0.3))
    col_color = _pick(rng, _IND_COLORS["column"])
    beam_color = _pick(rng, _IND_COLORS["beam"])
    beam_z = hz - 0.6
    beam_half = (0.15, 0.3)
    for y in ys:
        for x in xs:
            inst = s.new_instance(_jitter_color(rng, col_color, 5))
            s.add_box(
                (x, y, (beam_z - beam_half[1]) / 2),
                (col_half, col_half, (beam_z - beam_half[1]) / 2),
                0.0,
                inst,
                top=False,
            )
            feet.add(x - col_half, y - col_half, x + col_half, y + col_half)
        for x0, x1 in itertools.pairwise(xs):
            inst = s.new_instance(_jitter_color(rng, beam_color, 5))
            length = x1 - x0 - 2 * col_half
            s.add_box(
                ((x0 + x1) / 2, y, beam_z),
                (length / 2, beam_half[0], beam_half[1]),
                0.0,
                inst,
                bottom=True,
            )
    edges_x, edges_y = np.concatenate([[0.0], xs, [lx]]), np.concatenate([[0.0], ys, [ly]])
    lane_x, lane_y = (edges_x[:-1] + edges_x[1:]) / 2, (edges_y[:-1] + edges_y[1:]) / 2
    return _Hall(lx, ly, hz, feet, lane_x, lane_y, beam_z, beam_half)


def _place_floor_equipment(s: _Surfaces, rng: np.random.Generator, hall: _Hall) -> float:
    """Add tanks and machinery on the floor, away from the columns and each other; returns
    the top of the highest of them (pipes run above it)."""
    lx, ly, feet = hall.lx, hall.ly, hall.feet

    def place(hx: float, hy: float, margin: float) -> tuple[float, float] | None:
        for _try in range(40):
            cx, cy = rng.uniform(hx + 0.5, lx - hx - 0.5), rng.uniform(hy + 0.5, ly - hy - 0.5)
            if feet.free(cx - hx, cy - hy, cx + hx, cy + hy, margin):
                feet.add(cx - hx, cy - hy, cx + hx, cy + hy)
                return cx, cy
        return None

    area_scale = lx * ly / 900.0
    tallest = 0.0
    for _ in range(int(rng.integers(2, 4 + int(3 * area_scale)))):
        radius, height = float(rng.uniform(0.8, 2.2)), float(rng.uniform(2.0, 0.45 * hall.hz))
        if (p := place(radius, radius, 0.6)) is not None:
            tallest = max(tallest, height)
            inst = s.new_instance(_pick(rng, _IND_COLORS["tank"]))
            s.add_cylinder((p[0], p[1], 0.0), (0, 0, 1), radius, height, inst)
            s.add_disc((p[0], p[1], height), (0, 0, 1), radius, inst)
    for _ in range(int(rng.integers(3, 6 + int(5 * area_scale)))):
        base = np.array([rng.uniform(0.6, 2.0), rng.uniform(0.5, 1.5), rng.uniform(0.4, 1.0)])
        if (p := place(base[0], base[1], 0.5)) is not None:
            inst = s.new_instance(_pick(rng, _IND_COLORS["machine"]))
            s.add_box((p[0], p[1], base[2]), base, 0.0, inst)
            upper = base * np.array(
                [rng.uniform(0.3, 0.8), rng.uniform(0.3, 0.8), rng.uniform(0.3, 0.7)]
            )
            ox = rng.uniform(-(base[0] - upper[0]), base[0] - upper[0])
            tallest = max(tallest, float(2 * base[2] + 2 * upper[2]))
            s.add_box((p[0] + ox, p[1], 2 * base[2] + upper[2]), upper, 0.0, inst, bottom=False)
            if rng.random() < 0.5:  # a motor: horizontal cylinder lying on the base
                r = float(min(base[1], base[2]) * rng.uniform(0.3, 0.5))
                s.add_cylinder(
                    (p[0] - base[0] * 0.9, p[1], 2 * base[2] + r), (1, 0, 0), r, base[0] * 0.6, inst
                )
    return tallest


def _place_pipes(s: _Surfaces, rng: np.random.Generator, hall: _Hall, tallest: float) -> None:
    """Add pipe runs: a riser from the floor at a lane crossing, elbow, along x, elbow, along
    y, elbow, down; each pipe at its own height above `tallest` so runs do not cross."""
    lx, feet, lane_x, lane_y = hall.lx, hall.feet, hall.lane_x, hall.lane_y
    area_scale = hall.lx * hall.ly / 900.0
    low, high = tallest + 0.5, hall.hz - 1.5  # trays and beams are above `high`
    n_pipes = int(rng.integers(3, 6 + int(4 * area_scale)))
    n_pipes = max(1, min(n_pipes, int((high - low) / 0.45) + 1))  # levels >= 2 radii apart
    levels = np.linspace(low, high, n_pipes)
    rng.shuffle(levels)

    def floor_free(x: float, y: float, r: float) -> bool:
        return feet.free(x - r, y - r, x + r, y + r, 0.2)

    for i in range(n_pipes):
        radius = float(rng.uniform(0.05, 0.2))
        for _try in range(10):  # a riser must not stand inside a tank or machine
            x0 = float(rng.choice(lane_x)) + float(rng.uniform(-0.8, 0.8))
            y0 = float(rng.choice(lane_y)) + float(rng.uniform(-0.8, 0.8))
            if floor_free(x0, y0, radius):
                break
        else:
            continue
        x1 = float(rng.uniform(1.0, lx - 1.0))
        y1 = float(rng.choice(lane_y)) + float(rng.uniform(-0.8, 0.8))
        x1 = float(rng.choice(lane_x)) + float(rng.uniform(-0.8, 0.8)) if abs(x1 - x0) < 3 else x1
        z = float(levels[i])
        corners = [(x0, y0, 0.0), (x0, y0, z), (x1, y0, z)]
        if abs(y1 - y0) > 3:
            corners.append((x1, y1, z))
            if rng.random() < 0.5 and floor_free(x1, y1, radius):
                corners.append((x1, y1, 0.0))
        elif rng.random() < 0.5 and floor_free(x1, y0, radius):
            corners.append((x1, y0, 0.0))
        feet.add(x0 - radius, y0 - radius, x0 + radius, y0 + radius)
        _add_pipe(s, rng, np.array(corners), radius)


def _place_cable_trays(s: _Surfaces, rng: np.random.Generator, hall: _Hall) -> None:
    """Add cable trays: U channels along x in 1-3 lanes, just under the beams."""
    lane_y = hall.lane_y
    tray_color = _pick(rng, _IND_COLORS["tray"])
    for y in rng.choice(lane_y, size=min(len(lane_y), int(rng.integers(1, 4))), replace=False):
        inst = s.new_instance(_jitter_color(rng, tray_color, 4))
        width, side = float(rng.uniform(0.3, 0.6)), float(rng.uniform(0.08, 0.15))
        x0, x1 = 0.5, hall.lx - 0.5
        z = hall.beam_z - hall.beam_half[1] - 0.3
        y = float(y) + float(rng.uniform(-1.0, 1.0))
        s.add_rect((x0, y - width / 2, z), (x1 - x0, 0, 0), (0, width, 0), inst)
        s.add_rect((x0, y - width / 2, z), (x1 - x0, 0, 0), (0, 0, side), inst)
        s.add_rect((x0, y + width / 2, z), (x1 - x0, 0, 0), (0, 0, side), inst)


def _hall_scanners_and_occluders(
    rng: np.random.Generator, lx: float, ly: float, hz: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return a hall's (scanners (S,3), occluder spheres (12,4), occluder slabs (6,7))."""
    n_scanners = int(rng.integers(1, 3))
    scanners = np.column_stack(
        [
            rng.uniform(0.2 * lx, 0.8 * lx, n_scanners),
            rng.uniform(0.2 * ly, 0.8 * ly, n_scanners),
            np.full(n_scanners, 1.8),
        ]
    )
    n_spheres, n_slabs = 12, 6
    spheres = np.column_stack(
        [
            rng.uniform(0, lx, n_spheres),
            rng.uniform(0, ly, n_spheres),
            rng.uniform(0, hz, n_spheres),
            rng.uniform(0.3, 1.2, n_spheres),
        ]
    )
    slabs = np.column_stack(
        [
            rng.uniform(0, lx, n_slabs),
            rng.uniform(0, ly, n_slabs),
            rng.uniform(0.5, hz, n_slabs),
            rng.uniform(0.05, 0.2, n_slabs),
            rng.uniform(0.5, 3.0, n_slabs),
            rng.uniform(0.5, 3.0, n_slabs),
            rng.uniform(-np.pi, np.pi, n_slabs),
        ]
    )
    return scanners, spheres, slabs


def _industrial_layout(rng: np.random.Generator, seed: int, ceiling: bool | None) -> _Layout:
    """Return a 20-60 m hall: shell, columns and beams, tanks and machinery, pipe runs,
    cable trays, then the scanners and occluders (each step draws from `rng` in this order)."""
    s = _Surfaces()
    lx, ly = rng.uniform(20.0, 60.0), rng.uniform(20.0, 45.0)
    hz = float(rng.uniform(7.0, 12.0))
    _add_shell(s, rng, (lx, ly, hz), _IND_COLORS, "roof", 0.4, ceiling)
    hall = _place_columns_and_beams(s, rng, lx, ly, hz)
    tallest = _place_floor_equipment(s, rng, hall)
    _place_pipes(s, rng, hall, tallest)
    _place_cable_trays(s, rng, hall)
    scanners, spheres, slabs = _hall_scanners_and_occluders(rng, lx, ly, hz)
    return _Layout(
        name=f"industrial-{seed}",
        surfaces=s,
        scanners=scanners,
        density_ref=6.0,
        density_min=0.08,
        spheres=spheres,
        slabs=slabs,
        noise_sigma=float(rng.uniform(0.003, 0.005)),
    )


# ----------------------------------------------------------------------------- sampling


@dataclass
class _SurfaceArrays:
    """All surfaces of a layout as stacked float arrays, one group per primitive type."""

    kinds: list[str]
    areas: np.ndarray  # (S,) every surface, groups in `kinds` order
    group_start: dict[str, int]
    params: dict[str, dict[str, np.ndarray]]


def _stack(s: _Surfaces) -> _SurfaceArrays:
    params: dict[str, dict[str, np.ndarray]] = {}
    areas: list[np.ndarray] = []
    group_start: dict[str, int] = {}
    offset = 0
    if s.rect:
        o, e1, e2, inst = (np.array(c) for c in zip(*s.rect, strict=True))
        params["rect"] = {"o": o, "e1": e1, "e2": e2, "inst": inst}
        areas.append(np.linalg.norm(np.cross(e1, e2), axis=1))
    if s.cyl:
        base, axis, r, h, inst = (np.array(c) for c in zip(*s.cyl, strict=True))
        b1, b2 = _perpendicular_basis(axis)
        params["cyl"] = {
            "base": base,
            "axis": axis,
            "b1": b1,
            "b2": b2,
            "r": r,
            "h": h,
            "inst": inst,
        }
        areas.append(2 * np.pi * r * h)
    if s.disc:
        c, n, r, inst = (np.array(col) for col in zip(*s.disc, strict=True))
        b1, b2 = _perpendicular_basis(n)
        params["disc"] = {"c": c, "b1": b1, "b2": b2, "r": r, "inst": inst}
        areas.append(np.pi * r**2)
    if s.torus:
        c, b1, b2, big, small, sweep, inst = (np.array(col) for col in zip(*s.torus, strict=True))
        normal = np.cross(b1, b2)
        params["torus"] = {
            "c": c,
            "b1": b1,
            "b2": b2,
            "n": normal,
            "R": big,
            "r": small,
            "sweep": sweep,
            "inst": inst,
        }
        areas.append(2 * np.pi * small * big * sweep)
    kinds = list(params)
    for group in params.values():  # float32 for sampling speed; mm accuracy is plenty
        for key, value in group.items():
            group[key] = value.astype(np.int32 if key == "inst" else np.float32)
    for kind, a in zip(kinds, areas, strict=True):
        group_start[kind] = offset
        offset += len(a)
    return _SurfaceArrays(kinds, np.concatenate(areas), group_start, params)


def _sample_surfaces(
    arrays: _SurfaceArrays, counts: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Place counts[i] uniform points on surface i; returns xyz float32 (M,3), instance (M,)."""
    xyz, inst, _ = _surface_points(arrays, counts, rng, with_normals=False)
    return xyz, inst


def _surface_points(
    arrays: _SurfaceArrays, counts: np.ndarray, rng: np.random.Generator, with_normals: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Place counts[i] uniform points on surface i; returns xyz float32 (M,3), instance (M,)
    and, `with_normals`, the unit surface normals float32 (M,3) (else None). The normals
    draw no random numbers, so both modes give the same points."""
    xyz_parts, inst_parts, normal_parts = [], [], []
    for kind in arrays.kinds:
        p = arrays.params[kind]
        start = arrays.group_start[kind]
        k = len(p["inst"])
        idx = np.repeat(np.arange(k), counts[start : start + k])
        if len(idx) == 0:
            continue
        pts, normals = _POINTS_ON[kind](p, idx, rng, with_normals)
        xyz_parts.append(pts)
        inst_parts.append(p["inst"][idx])
        normal_parts.append(normals)
    normals = np.concatenate(normal_parts) if with_normals else None
    return np.concatenate(xyz_parts), np.concatenate(inst_parts), normals


_Points = tuple[np.ndarray, np.ndarray | None]


def _rect_points(p: dict, idx: np.ndarray, rng: np.random.Generator, normals: bool) -> _Points:
    f32 = np.float32
    u = rng.random((len(idx), 1), dtype=f32)
    v = rng.random((len(idx), 1), dtype=f32)
    pts = p["o"][idx] + u * p["e1"][idx] + v * p["e2"][idx]
    if not normals:
        return pts, None
    n = np.cross(p["e1"], p["e2"])
    return pts, (n / np.linalg.norm(n, axis=1, keepdims=True))[idx]


def _cyl_points(p: dict, idx: np.ndarray, rng: np.random.Generator, normals: bool) -> _Points:
    f32 = np.float32
    theta = rng.random(len(idx), dtype=f32) * f32(2 * np.pi)
    t = rng.random(len(idx), dtype=f32)
    r = p["r"][idx]
    cos, sin = np.cos(theta), np.sin(theta)
    pts = (
        p["base"][idx]
        + (r * cos)[:, None] * p["b1"][idx]
        + (r * sin)[:, None] * p["b2"][idx]
        + (t * p["h"][idx])[:, None] * p["axis"][idx]
    )
    if not normals:
        return pts, None
    return pts, cos[:, None] * p["b1"][idx] + sin[:, None] * p["b2"][idx]


def _disc_points(p: dict, idx: np.ndarray, rng: np.random.Generator, normals: bool) -> _Points:
    f32 = np.float32
    theta = rng.random(len(idx), dtype=f32) * f32(2 * np.pi)
    rad = np.sqrt(rng.random(len(idx), dtype=f32)) * p["r"][idx]
    pts = (
        p["c"][idx]
        + (rad * np.cos(theta))[:, None] * p["b1"][idx]
        + (rad * np.sin(theta))[:, None] * p["b2"][idx]
    )
    if not normals:
        return pts, None
    return pts, np.cross(p["b1"], p["b2"])[idx]


def _torus_points(p: dict, idx: np.ndarray, rng: np.random.Generator, normals: bool) -> _Points:
    """Torus section points; theta around the tube drawn with density ~ (R + r cos theta)."""
    big, small = p["R"][idx], p["r"][idx]
    theta = _torus_tube_angles(rng, big / small)
    phi = rng.random(len(idx), dtype=np.float32) * p["sweep"][idx]
    ring = big + small * np.cos(theta)
    cos_phi, sin_phi = np.cos(phi), np.sin(phi)
    pts = (
        p["c"][idx]
        + (ring * cos_phi)[:, None] * p["b1"][idx]
        + (ring * sin_phi)[:, None] * p["b2"][idx]
        + (small * np.sin(theta))[:, None] * p["n"][idx]
    )
    if not normals:
        return pts, None
    radial = cos_phi[:, None] * p["b1"][idx] + sin_phi[:, None] * p["b2"][idx]
    return pts, np.cos(theta)[:, None] * radial + np.sin(theta)[:, None] * p["n"][idx]


_POINTS_ON = {
    "rect": _rect_points,
    "cyl": _cyl_points,
    "disc": _disc_points,
    "torus": _torus_points,
}


def _torus_tube_angles(rng: np.random.Generator, ratio: np.ndarray) -> np.ndarray:
    """Tube angles, area-uniform on a torus of major/minor `ratio` (vectorized rejection)."""
    m = len(ratio)
    out = np.empty(m, dtype=np.float32)
    todo = np.arange(m)
    while len(todo):
        theta = rng.random(len(todo), dtype=np.float32) * np.float32(2 * np.pi)
        accept = rng.random(len(todo), dtype=np.float32) * (ratio[todo] + 1) <= ratio[
            todo
        ] + np.cos(theta)
        out[todo[accept]] = theta[accept]
        todo = todo[~accept]
    return out


def _keep_mask(layout: _Layout, xyz: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Return a bool mask of the candidates that survive density thinning and occlusion gaps.

    Density: a point at distance d from its nearest scanner is kept with probability
    (density_ref / d)^2, at least density_min. Gaps: points inside an occluder sphere or
    slab are dropped. The occluder tests run only on the thinning's survivors.
    """
    f32 = np.float32
    x, y, z = (np.ascontiguousarray(xyz[:, i]) for i in range(3))
    d2 = np.full(len(xyz), np.inf, dtype=f32)
    for sx, sy, sz in layout.scanners:
        np.minimum(d2, (x - f32(sx)) ** 2 + (y - f32(sy)) ** 2 + (z - f32(sz)) ** 2, out=d2)
    ref2 = f32(layout.density_ref**2)
    density = np.maximum(ref2 / np.maximum(d2, ref2), f32(layout.density_min))
    idx = np.flatnonzero(rng.random(len(xyz), dtype=f32) < density)
    x, y, z = x[idx], y[idx], z[idx]
    ok = np.ones(len(idx), dtype=bool)
    for cx, cy, cz, r in layout.spheres:
        ok &= (x - f32(cx)) ** 2 + (y - f32(cy)) ** 2 + (z - f32(cz)) ** 2 > f32(r * r)
    for cx, cy, cz, hx, hy, hz, yaw in layout.slabs:
        dx, dy = x - f32(cx), y - f32(cy)
        c, s = f32(np.cos(yaw)), f32(np.sin(yaw))
        ok &= ~(
            (np.abs(c * dx + s * dy) < hx)
            & (np.abs(c * dy - s * dx) < hy)
            & (np.abs(z - f32(cz)) < hz)
        )
    keep = np.zeros(len(xyz), dtype=bool)
    keep[idx[ok]] = True
    return keep


def _color_points(colors: np.ndarray, inst: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-point colour: the instance colour with brightness and channel jitter; uint8 (M,3)."""
    base = colors[inst - 1].astype(np.float32)
    shade = np.float32(1.0) + np.float32(0.06) * rng.standard_normal(
        (len(inst), 1), dtype=np.float32
    )
    noisy = base * shade + np.float32(5.0) * rng.standard_normal((len(inst), 3), dtype=np.float32)
    return np.clip(noisy, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- laser sensor

SENSORS = ("uniform", "laser")


@dataclass(frozen=True)
class _LaserSpec:
    """How a kind of scene is scanned: how many stations (least, most), the range (m) inside
    which a station samples at full candidate density, how many reference candidates build
    each station's range images, and the range (m) at which the return intensity halves."""

    stations: tuple[int, int]
    full_range: float
    reference: int
    intensity_range: float


_LASER_SPECS = {
    "room": _LaserSpec((1, 2), 1.5, 1_000_000, 15.0),
    "industrial": _LaserSpec((2, 4), 6.0, 2_000_000, 40.0),
}
_STATION_HEIGHT = (1.4, 1.7)  # tripod height range (m)
_STATION_CLEARANCE = 0.4  # least xy distance (m) from a station to what stands under its head
_STATION_TRIES = 256
# Range bands (m) of a station's range images; a band's angular step is cell / its near edge,
# so every band resolves about one cell on the surfaces it holds.
_BAND_EDGES = np.array([0.0, *(2.0**k for k in range(11))])
_STEP_LIMITS = (1e-3, 0.3)  # radians
_CELL_CANDIDATES = 6.0  # reference candidates per cell on a surface facing the station
_OCCLUSION_TOLERANCE = 0.01  # m in front of a point before a surface hides it


@dataclass
class _Scan:
    """A laser scan of a layout: stations (S,3), per-instance reflectance (by id - 1), the
    range noise and the spec of the scene kind."""

    stations: np.ndarray
    reflectance: np.ndarray
    noise_sigma: float
    spec: _LaserSpec


@dataclass
class _RangeImage:
    """One range band of a station's view: for each cell of an angular grid of about `step`
    radians (fewer azimuth cells per row towards the poles), the reference candidate nearest
    to the station among those in the band, -1 where none is."""

    near: float
    step: float
    row_start: np.ndarray  # (rows + 1,) first cell of each elevation row
    nearest: np.ndarray  # (cells,) index into the reference candidates


@dataclass
class _StationView:
    """A station with the reference candidates (xyz, unit normals, ranges) and its images."""

    station: np.ndarray
    ref_xyz: np.ndarray
    ref_normals: np.ndarray
    ref_range: np.ndarray
    images: list[_RangeImage]


def _primitive_boxes(arrays: _SurfaceArrays) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return every primitive's axis-aligned box (lo (P,3), hi (P,3)) and instance id (P,)."""
    lo, hi, inst = [], [], []
    for kind in arrays.kinds:
        p = arrays.params[kind]
        if kind == "rect":
            corners = np.stack([p["o"], p["o"] + p["e1"], p["o"] + p["e2"]])
            corners = np.concatenate([corners, (p["o"] + p["e1"] + p["e2"])[None]])
            low, high = corners.min(0), corners.max(0)
        elif kind == "cyl":
            ends = np.stack([p["base"], p["base"] + p["h"][:, None] * p["axis"]])
            low, high = ends.min(0) - p["r"][:, None], ends.max(0) + p["r"][:, None]
        else:
            reach = p["r"] if kind == "disc" else p["R"] + p["r"]
            low, high = p["c"] - reach[:, None], p["c"] + reach[:, None]
        lo.append(low)
        hi.append(high)
        inst.append(p["inst"])
    return np.concatenate(lo), np.concatenate(hi), np.concatenate(inst)


def _laser_stations(
    arrays: _SurfaceArrays, spec: _LaserSpec, rng: np.random.Generator
) -> np.ndarray:
    """Return (S,3) station positions at tripod height in the inner 70 % of the scene, clear
    of everything that stands under a station's head (the floor, instance 1, excepted), and
    spread apart; the first candidate is taken when no candidate is clear."""
    lo, hi, inst = _primitive_boxes(arrays)
    scene_lo, scene_hi = lo.min(0), hi.max(0)
    count = int(rng.integers(spec.stations[0], spec.stations[1] + 1))
    xy = scene_lo[:2] + rng.uniform(0.15, 0.85, (_STATION_TRIES, 2)) * (scene_hi - scene_lo)[:2]
    z = rng.uniform(*_STATION_HEIGHT, _STATION_TRIES)
    c = _STATION_CLEARANCE
    blocked = (
        (xy[:, None, 0] > lo[None, :, 0] - c)
        & (xy[:, None, 0] < hi[None, :, 0] + c)
        & (xy[:, None, 1] > lo[None, :, 1] - c)
        & (xy[:, None, 1] < hi[None, :, 1] + c)
        & (lo[None, :, 2] < z[:, None])
        & (inst[None, :] != 1)
    ).any(axis=1)
    free = np.flatnonzero(~blocked) if (~blocked).any() else np.arange(1)
    separation = 0.3 * float(np.min(scene_hi[:2] - scene_lo[:2]))
    chosen = [int(free[0])]
    for i in free[1:]:  # at most _STATION_TRIES candidates, not points
        if len(chosen) == count:
            break
        if np.linalg.norm(xy[chosen] - xy[i], axis=1).min() >= separation:
            chosen.append(int(i))
    return np.column_stack([xy[chosen], z[chosen]])


def _row_starts(step: float) -> np.ndarray:
    """Return the first cell of each elevation row (and the cell count last) of a grid of
    about `step` radians whose rows hold about 2 pi cos(elevation) / step azimuth cells."""
    rows = max(1, int(np.ceil(np.pi / step)))
    centre = -np.pi / 2 + (np.arange(rows) + 0.5) * np.pi / rows
    width = np.maximum(1, np.ceil(2 * np.pi * np.cos(centre) / step)).astype(np.int64)
    return np.concatenate([[0], np.cumsum(width)])


def _angles(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the elevation and azimuth (radians, float32) of unit directions (M,3)."""
    elevation = np.arcsin(np.clip(direction[:, 2], -1.0, 1.0))
    return elevation, np.arctan2(direction[:, 1], direction[:, 0])


def _cells(elevation: np.ndarray, azimuth: np.ndarray, row_start: np.ndarray) -> np.ndarray:
    """Return the grid cell (M,) of each direction on the grid of `row_start`."""
    rows = len(row_start) - 1
    row = np.minimum(((elevation + np.pi / 2) * (rows / np.pi)).astype(np.int64), rows - 1)
    width = row_start[row + 1] - row_start[row]
    col = np.minimum(((azimuth + np.pi) * (width / (2 * np.pi))).astype(np.int64), width - 1)
    return row_start[row] + col


def _station_view(
    ref_xyz: np.ndarray, ref_normals: np.ndarray, station: np.ndarray, cell: float
) -> _StationView:
    """Return the station's view: per range band, the nearest reference candidate per cell."""
    offset = ref_xyz - station.astype(np.float32)
    ranges = np.linalg.norm(offset, axis=1)
    elevation, azimuth = _angles(offset / np.maximum(ranges, 1e-6)[:, None])
    band = np.searchsorted(_BAND_EDGES, ranges, side="right") - 1
    images = []
    for k in np.unique(band):  # range bands, not points
        members = np.flatnonzero(band == k)
        near = float(_BAND_EDGES[k])
        step = float(np.clip(cell / max(near, 0.5), *_STEP_LIMITS))
        row_start = _row_starts(step)
        cell_of = _cells(elevation[members], azimuth[members], row_start)
        best = np.full(row_start[-1], np.inf, dtype=np.float32)
        np.minimum.at(best, cell_of, ranges[members])
        is_min = ranges[members] == best[cell_of]
        nearest = np.full(row_start[-1], -1, dtype=np.int64)
        nearest[cell_of[is_min]] = members[is_min]
        images.append(_RangeImage(near, step, row_start, nearest))
    return _StationView(station, ref_xyz, ref_normals, ranges, images)


def _visible(
    view: _StationView, xyz: np.ndarray, ranges: np.ndarray, direction: np.ndarray
) -> np.ndarray:
    """Return a bool mask (M,): candidates no nearer reference surface hides from the station.

    In each band up to the candidate's range, the cell's nearest reference candidate q stands
    for a small patch of its tangent plane (about the cell's footprint). The candidate is
    hidden when its ray meets that patch clearly before it: a point on q's own plane, or on
    a convex surface behind q's tangent plane by less than half their distance, stays visible.
    """
    hidden = np.zeros(len(xyz), dtype=bool)
    station = view.station.astype(np.float32)
    elevation, azimuth = _angles(direction)
    for image in view.images:  # range bands, not points
        sel = np.flatnonzero(ranges >= image.near)
        q = image.nearest[_cells(elevation[sel], azimuth[sel], image.row_start)]
        sel, q = sel[q >= 0], q[q >= 0]
        q_xyz, normal, ray = view.ref_xyz[q], view.ref_normals[q], direction[sel]
        along = np.einsum("ij,ij->i", ray, normal)
        safe = np.where(np.abs(along) < 1e-3, np.float32(1e-3), along)
        hit = np.einsum("ij,ij->i", q_xyz - station, normal) / safe
        footprint = 2.0 * view.ref_range[q] * image.step / np.maximum(np.abs(along), 0.2)
        near_q = np.linalg.norm(station + hit[:, None] * ray - q_xyz, axis=1)
        apart = np.linalg.norm(xyz[sel] - q_xyz, axis=1)
        hidden[sel] |= (
            (near_q < footprint)
            & (hit > 0)
            & (ranges[sel] - hit > _OCCLUSION_TOLERANCE + 0.5 * apart)
        )
    return ~hidden


def _laser_keep(
    candidates: tuple[np.ndarray, np.ndarray, np.ndarray],
    views: list[_StationView],
    full_range: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Thin uniform candidates (xyz, instance, normals) to what the stations measure.

    A station measures a visible candidate at range r and incidence cosine c with probability
    c * min(1, (full_range / r)^2): the density a fixed angular step gives. The stations'
    probabilities add (at most 1). Returns the kept xyz, instance, the station that saw each
    best (its index), the incidence cosine and the range from that station.
    """
    xyz, inst, normals = candidates
    m, n_views = len(xyz), len(views)
    weight = np.zeros((n_views, m), dtype=np.float32)
    cosines = np.zeros((n_views, m), dtype=np.float32)
    ranges = np.zeros((n_views, m), dtype=np.float32)
    for s, view in enumerate(views):  # stations, not points
        offset = xyz - view.station.astype(np.float32)
        ranges[s] = np.linalg.norm(offset, axis=1)
        direction = offset / np.maximum(ranges[s], 1e-6)[:, None]
        cosines[s] = np.abs(np.einsum("ij,ij->i", direction, normals))
        falloff = np.minimum(np.float32(1.0), np.float32(full_range**2) / ranges[s] ** 2)
        weight[s] = _visible(view, xyz, ranges[s], direction) * cosines[s] * falloff
    keep = np.flatnonzero(rng.random(m, dtype=np.float32) < weight.sum(axis=0))
    best = weight[:, keep].argmax(axis=0)
    return xyz[keep], inst[keep], best, cosines[best, keep], ranges[best, keep]


def _laser_points(
    arrays: _SurfaceArrays, scan: _Scan, n_points: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scan the surfaces from the stations; returns exactly `n_points` points: xyz float64
    (with range noise along each ray), instance ids, intensity uint16.

    The first candidates (a fixed count per kind, independent of `n_points`) build every
    station's range images and are thinned like all later candidates, which are drawn until
    enough survive; a random subset of the survivors is returned in random order.
    """
    spec = scan.spec
    weights = arrays.areas / arrays.areas.sum()
    cell = float(np.sqrt(_CELL_CANDIDATES * arrays.areas.sum() / spec.reference))
    candidates = _surface_points(arrays, rng.multinomial(spec.reference, weights), rng, True)
    views = [_station_view(candidates[0], candidates[2], s, cell) for s in scan.stations]
    parts, kept, drawn = [], 0, 0
    while True:
        parts.append(_laser_keep(candidates, views, spec.full_range, rng))
        kept, drawn = kept + len(parts[-1][0]), drawn + len(candidates[0])
        if kept >= n_points:
            break
        if kept == 0:
            raise SceneParameterError("the laser stations see none of the scene's surfaces")
        rate = kept / drawn
        m = min(_CHUNK_POINTS, int(np.ceil((n_points - kept) / rate * 1.1)) + 64)
        candidates = _surface_points(arrays, rng.multinomial(m, weights), rng, True)
    xyz, inst, best, cosine, ranges = (np.concatenate(c) for c in zip(*parts, strict=True))
    pick = rng.permutation(len(xyz))[:n_points]
    xyz, inst, best, cosine, ranges = xyz[pick], inst[pick], best[pick], cosine[pick], ranges[pick]
    xyz = xyz.astype(np.float64)
    ray = xyz - scan.stations[best]
    ray /= np.maximum(np.linalg.norm(ray, axis=1), 1e-9)[:, None]
    xyz += rng.normal(0.0, scan.noise_sigma, (len(xyz), 1)) * ray
    return xyz, inst, _intensity(scan, inst, cosine, ranges, rng)


def _intensity(
    scan: _Scan, inst: np.ndarray, cosine: np.ndarray, ranges: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Return uint16 return intensities: the instance's reflectance, brighter at normal
    incidence, halved at the kind's intensity range, with 3 % speckle."""
    falloff = 1.0 / (1.0 + (ranges.astype(np.float64) / scan.spec.intensity_range) ** 2)
    value = scan.reflectance[inst - 1] * (0.25 + 0.75 * cosine) * falloff
    value *= 1.0 + 0.03 * rng.standard_normal(len(inst))
    return np.round(np.clip(value, 0.0, 1.0) * 65535).astype(np.uint16)


def _laser_scan(kind: str, layout: _Layout, arrays: _SurfaceArrays, seed: int) -> _Scan:
    """Return the seeded laser scan set-up (stations, reflectances) of a built layout."""
    rng = np.random.default_rng([int(seed), 2, SCENE_KINDS.index(kind)])
    spec = _LASER_SPECS[kind]
    stations = _laser_stations(arrays, spec, rng)
    reflectance = rng.uniform(0.15, 0.9, len(layout.surfaces.colors))
    return _Scan(stations, reflectance, layout.noise_sigma, spec)


def laser_stations(kind: str, seed: int = 0, *, ceiling: bool | None = None) -> np.ndarray:
    """Return the (S,3) scanner stations of `generate_scene(kind, ..., seed, ceiling=...,
    sensor="laser")` (they depend on the layout, so on the seed and ceiling only)."""
    _check_request(kind, MIN_POINTS)
    layout = _build_layout(kind, seed, ceiling)
    return _laser_scan(kind, layout, _stack(layout.surfaces), seed).stations


def _check_request(kind: str, n_points: int, sensor: str = "uniform") -> None:
    if kind not in SCENE_KINDS:
        raise SceneParameterError(
            f"unknown scene kind {kind!r}; choose one of: {', '.join(SCENE_KINDS)}"
        )
    if sensor not in SENSORS:
        raise SceneParameterError(f"unknown sensor {sensor!r}; choose one of: {', '.join(SENSORS)}")
    if isinstance(n_points, bool) or not isinstance(n_points, int | np.integer):
        raise SceneParameterError(f"the point count must be an integer, got {n_points!r}")
    if not MIN_POINTS <= n_points <= MAX_POINTS:
        raise SceneParameterError(
            f"the point count must be between {MIN_POINTS} and {MAX_POINTS:,}, got {n_points:,}"
        )


def _build_layout(kind: str, seed: int, ceiling: bool | None) -> _Layout:
    """Return the seeded layout of a scene kind (the same for every sensor and point count)."""
    layout_rng = np.random.default_rng([int(seed), 0, SCENE_KINDS.index(kind)])
    build = _room_layout if kind == "room" else _industrial_layout
    return build(layout_rng, int(seed), ceiling)


def _consecutive_ids(inst: np.ndarray, n_instances: int) -> np.ndarray:
    """Return int64 ids 1..K over the ids present in `inst`, in creation order (an instance
    can vanish in an occlusion gap or a scanner shadow)."""
    present = np.bincount(inst, minlength=n_instances + 1) > 0
    new_id = np.cumsum(present).astype(np.int64)  # old id -> 1..K over the present ids
    return new_id[inst]


def generate_scene(
    kind: str,
    n_points: int,
    seed: int = 0,
    *,
    ceiling: bool | None = None,
    sensor: str = "uniform",
) -> Scene:
    """Return a seeded synthetic scene of exactly `n_points` points with instance ids 1..K.

    `kind` is "room" (4-8 m room: floor, walls, optional ceiling, tables, chairs, shelves,
    boxes, bins) or "industrial" (20-60 m hall: floor, walls, optional roof, columns,
    beams, pipe runs with elbows, tanks, cable trays, machinery). `ceiling` forces the
    ceiling/roof on or off; by default the seed decides. Every point has an instance id
    >= 1 (ids are consecutive in creation order: floor first) and the same arguments always
    give the same scene.

    `sensor` "uniform" samples the surfaces with colour (uint8), thinned by distance to
    virtual scanners and cut by occluder gaps. "laser" scans the same layout from 1-2 (room)
    or 2-4 (hall) tripod stations: density falls with range and incidence as a fixed
    angular step gives, only what a station sees is kept (shadows behind objects), range
    noise lies along each ray, there is no colour (rgb None) and `fields["intensity"]`
    (uint16) comes from each instance's reflectance, the incidence and the range.
    """
    _check_request(kind, n_points, sensor)
    layout = _build_layout(kind, seed, ceiling)
    arrays = _stack(layout.surfaces)
    n_instances = len(layout.surfaces.colors)
    if sensor == "laser":
        scan = _laser_scan(kind, layout, arrays, seed)
        point_rng = np.random.default_rng([int(seed), 3, SCENE_KINDS.index(kind)])
        xyz, inst, intensity = _laser_points(arrays, scan, n_points, point_rng)
        ids = _consecutive_ids(inst, n_instances)
        fields = {"intensity": intensity}
        return Scene(f"{layout.name}-laser", xyz, None, ids, fields)
    point_rng = np.random.default_rng([int(seed), 1, SCENE_KINDS.index(kind)])
    weights = arrays.areas / arrays.areas.sum()
    colors = np.array(layout.surfaces.colors)

    xyz_parts: list[np.ndarray] = []
    inst_parts: list[np.ndarray] = []
    kept = 0
    rate = 0.5  # running estimate of the fraction of candidates that survive
    while kept < n_points:
        want = int(np.ceil((n_points - kept) / rate * 1.1)) + 64
        m = min(_CHUNK_POINTS, want)
        counts = point_rng.multinomial(m, weights)
        xyz, inst = _sample_surfaces(arrays, counts, point_rng)
        keep = _keep_mask(layout, xyz, point_rng)
        xyz_parts.append(xyz[keep])
        inst_parts.append(inst[keep])
        kept += int(keep.sum())
        rate = max(0.01, 0.5 * rate + 0.5 * float(keep.mean()))

    xyz = np.concatenate(xyz_parts)
    inst = np.concatenate(inst_parts)
    del xyz_parts, inst_parts
    pick = point_rng.permutation(len(xyz))[:n_points]  # random subset, random order
    xyz = xyz[pick]
    inst = inst[pick]
    rgb = _color_points(colors, inst, point_rng)
    xyz = xyz.astype(np.float64)
    xyz += point_rng.normal(0.0, layout.noise_sigma, xyz.shape)
    return Scene(name=layout.name, xyz=xyz, rgb=rgb, instances=_consecutive_ids(inst, n_instances))


# ----------------------------------------------------------------------------- CLI


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Add the `regiontx generate` options to `parser`."""
    parser.add_argument("--kind", choices=SCENE_KINDS, default="room", help="scene kind")
    parser.add_argument("--points", type=int, default=100_000, help="number of points")
    parser.add_argument("--seed", type=int, default=0, help="random seed (same seed, same scene)")
    parser.add_argument(
        "--sensor",
        choices=SENSORS,
        default="uniform",
        help="uniform: coloured surface samples; laser: tripod stations, density falling "
        "with range, shadows, no colour, an intensity field (same layout for a seed)",
    )
    parser.add_argument(
        "-o",
        "--output",
        required=True,
        type=Path,
        help="point cloud to write (.ply, .las, .laz, .npy, .csv); its instance field "
        "carries the ground truth ids (1..K)",
    )
    parser.add_argument(
        "--labels",
        type=Path,
        default=None,
        help="also write the ground truth instance ids here as an int64 .npy (1..K)",
    )
    ceiling = parser.add_mutually_exclusive_group()
    ceiling.add_argument(
        "--ceiling",
        dest="ceiling",
        action="store_true",
        default=None,
        help="always include the ceiling / roof",
    )
    ceiling.add_argument(
        "--no-ceiling",
        dest="ceiling",
        action="store_false",
        help="never include the ceiling / roof",
    )


def main(args: argparse.Namespace) -> int:
    """Generate a scene and write it (and optionally its ground truth); returns the exit code.

    The point cloud keeps the scene's own colours (none for `--sensor laser`, which writes
    its `intensity` field instead: PLY `scalar_intensity`, LAS intensity) and carries the
    ground truth (1..K) as its `instance` field (PLY `scalar_instance`, LAS extra dimension,
    ...), so a viewer can show the objects; `--labels` writes the same ids as an int64 .npy
    for evaluation.
    """
    started = time.perf_counter()
    try:
        if args.labels is not None and args.labels.suffix.lower() != ".npy":
            raise SceneParameterError(f"--labels must name a .npy file, got {args.labels}")
        scene = generate_scene(
            args.kind, args.points, args.seed, ceiling=args.ceiling, sensor=args.sensor
        )
        from model.io import PointCloud, write_point_cloud

        # Ground truth travels as the `instance` field, not as `labels`: labelled writers
        # replace rgb by per-instance colours, which would hand the answer to any method
        # that reads colour.
        fields = {**scene.fields, "instance": scene.instances}
        cloud = PointCloud(xyz=scene.xyz, rgb=scene.rgb, fields=fields)
        write_point_cloud(args.output, cloud, labels=None)
        if args.labels is not None:
            np.save(args.labels, scene.instances.astype(np.int64))
    except (ValueError, OSError) as exc:  # PointCloudError is a ValueError
        print(f"regiontx generate: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {args.output}: {len(scene):,} points, {int(scene.instances.max())} instances "
        f"({scene.name}) in {time.perf_counter() - started:.1f} s"
        + (f"; ground truth {args.labels}" if args.labels is not None else "")
    )
    return 0
