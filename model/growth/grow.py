"""Growth inference: the faithful one-region loop and batched multi-region growing.

Spec: docs ALGORITHM.md sections 2 and 5. Both loops share the step geometry of
`model.geometry.region` with the training simulation (`model.training.simulate`):

- `grow_reference`: one region at a time, one network call per step, seeds by lowest
  curvature, LRGNet's one-voxel margin, the three termination rules.
- `grow_batched`: K regions grow at once, their sets stacked into one forward pass. A new
  seed is never taken inside another growing region's neighbour box, a point claimed by
  several regions in the same step goes to the one that predicted it with the highest
  probability (ties: the lower slot), and finished slots are refilled at once. A region
  whose neighbour set is empty finishes without a network call.

The growth policy is any callable `(inliers, neighbours, inlier_index, neighbour_index) ->
(p_remove, p_add)`; `NetworkPolicy` wraps a trained network, tests can pass an oracle.
The methods `region-transformer` and `lrgnet` are registered at the bottom.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.geometry.features import (
    AutoVoxel,
    Voxelization,
    auto_voxel_size,
    compute_features,
    has_colour,
)
from model.geometry.region import (
    FREE,
    REFERENCE_RULE,
    StepRule,
    VoxelGrid,
    apply_step,
    neighbour_set,
    normalized_batch,
    sample_fixed,
    spread_decisions,
)
from model.growth.options import (
    DEFAULT_BATCH_CPU,
    DEFAULT_BATCH_GPU,
    LEARNED_METHODS,
    NOISY_UNIT_METHOD,
    OptionError,
    carry_fraction,
    method_options,
    parse_options,
)
from model.growth.threads import ThreadTuner, process_tuner, thread_choices
from model.growth.units import (
    SMALL_GUEST_RATIO,
    SurfaceUnits,
    follow_surfaces,
    join_detached_pieces,
    majority_per_group,
    snap_to_units,
    surface_units,
    unit_vote,
)
from model.methods import ProgressFn, SegmentationCancelled, SegmentResult, own_frame, register

# (inliers (B,Ni,13), neighbours (B,Nn,13), inlier_index (B,Ni), neighbour_index (B,Nn))
#   -> (p_remove (B,Ni), p_add (B,Nn)), probabilities in [0, 1]
Policy = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]

SAMPLING_MODES = ("threshold", "bernoulli")
# One intra-op thread where no ThreadTuner times the choices (one core, tile processes, a
# policy that is not a NetworkPolicy, simulation): two were 3.7-11x slower than one with
# the other core busy (docs/benchmarks.md).
DEFAULT_CPU_THREADS = 1
# "auto" voxel of the learned methods: the shipped weights were trained on rooms of 4.5-9 m
# at 0.1 m and tabletops of ~1 m at 0.025 m, both about 40 voxels across the largest
# extent; the rule keeps that ratio inside the trained range (model/weights/README.md).
LEARNED_AUTO_VOXEL = AutoVoxel(fraction=1 / 40, low=0.025, high=0.1)
TILE_ABOVE_FACTOR = 1.5  # clouds wider than this many tiles in x or y are tiled
TILE_OVERLAP = 1.0
_ACTIVE = -2
_SEED_CANDIDATES = 4096
_REPORT_INTERVAL = 0.05  # seconds between progress callbacks


class GrowthError(ValueError):
    """Raised for growth options that cannot be used; str(e) is a user message."""


@dataclass(frozen=True)
class GrowthConfig:
    """Options of one growth run (the step rule, set sizes, decisions, termination)."""

    inlier_points: int = 128
    neighbour_points: int = 128
    rule: StepRule = REFERENCE_RULE
    threshold: float = 0.5
    sampling: str = "threshold"
    patience: int = 2  # finish after this many consecutive steps without expansion
    step_cap: int = 500
    batch_regions: int = 1
    local_search: int = 0  # LRGNet's random restarts per seed (reference loop only)
    # Batched loop: a fresh seed whose neighbour set holds fewer than this many points, the
    # seed included, is a crumb that cannot reach a kept region size: finished, no call.
    fragment_points: int = 0
    # Decisions made on the sampled points spread to the others by nearest sampled point in
    # (xyz, spread_normal * |normal|): metres per unit of normal difference; 0 = xyz only.
    # Without it a floor point next to a sampled wall point takes the wall's decision.
    spread_normal: float = 0.0
    # With surface units, a unit is settled once one finished region holds more than half of
    # its working points, or once the network, asked at least once, left a region of the unit
    # under `small_region` points: the final snap gives each unit one label whatever grows
    # from its other points, and seeds next to a refused one are refused alike. Free points
    # of settled units are not seeds; they end with the majority label of their unit.
    unit_settle: bool = True
    small_region: int = 8  # regions under this many points are merged after growth
    # Regions of one point (fresh seeds) are evaluated in their own call with a one-point
    # inlier set instead of `inlier_points` copies of it: the same outputs (kNN, attention
    # and pooling over copies of one point do not depend on how many there are) at a
    # fraction of the CPU cost. Off on GPUs, where the extra call costs more than it saves.
    single_seed_inliers: bool = True
    # Batched loop with surface units: a region whose next neighbour set holds only units it
    # declined (added none of) in its last step finishes without an evaluation, the spec's
    # rule 2 applied to the units it has already been asked about.
    skip_declined: bool = True
    # Batched loop with surface units: a fresh seed starts as every free point of its unit
    # (within `unit_seed_radius` voxels of the seed in each axis when that is positive).
    unit_seeds: bool = False
    unit_seed_radius: int = 0
    # With unit seeds and smooth surfaces given to `grow`: the seed region also takes the
    # points of units of at most this many working points on the seed's smooth surface
    # (within `unit_seed_radius` too); 0 = only the seed's own unit.
    seed_fragments: int = 0
    # Batched loop: a step expands the region only when it grows past its largest size so
    # far, so a region that adds and removes the same points in turn stalls too.
    stall_on_best: bool = False
    # Batched loop with surface units: two growing regions merge only when they also hold
    # points of one unit (two seeds on one table do; a table and a box on it do not).
    join_shared_units: bool = False

    def __post_init__(self) -> None:
        if self.sampling not in SAMPLING_MODES:
            raise GrowthError(
                f"sampling must be one of {', '.join(SAMPLING_MODES)}, got {self.sampling!r}"
            )
        if not 0.0 < self.threshold < 1.0:
            raise GrowthError(f"threshold must be between 0 and 1, got {self.threshold}")
        for name in ("inlier_points", "neighbour_points", "patience", "step_cap", "batch_regions"):
            if getattr(self, name) < 1:
                raise GrowthError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.local_search < 0:
            raise GrowthError(f"local_search must be >= 0, got {self.local_search}")
        if self.unit_seed_radius < 0:
            raise GrowthError(f"unit_seed_radius must be >= 0, got {self.unit_seed_radius}")
        if self.seed_fragments < 0:
            raise GrowthError(f"seed_fragments must be >= 0, got {self.seed_fragments}")
        if not np.isfinite(self.spread_normal) or self.spread_normal < 0:
            raise GrowthError(f"spread_normal must be >= 0, got {self.spread_normal}")


@dataclass
class GrowthResult:
    """Working-set labels (int64, 0..R-1 before small-segment merging) and counters."""

    labels: np.ndarray
    regions: int = 0
    network_calls: int = 0
    steps: int = 0
    evaluations: int = 0  # region-steps evaluated (sum of batch sizes)
    extra: dict[str, Any] = field(default_factory=dict)


class NetworkPolicy:
    """Growth policy of a trained network: sigmoid of its remove and add logits."""

    def __init__(
        self, net: torch.nn.Module, device: torch.device, tuner: ThreadTuner | None = None
    ) -> None:
        self.net = net.eval()
        self.device = device
        self.tuner = tuner  # CPU: times 1 thread against every core, call by call
        self.thread_calls: dict[str, int] = {}  # this policy's calls per thread count

    def __call__(
        self,
        inliers: np.ndarray,
        neighbours: np.ndarray,
        inlier_index: np.ndarray,
        neighbour_index: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return (p_remove (B,Ni), p_add (B,Nn)) as float32 numpy arrays."""
        if self.tuner is None:
            return self._forward(inliers, neighbours)
        threads = self.tuner.next_threads(len(inliers))
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        started = time.perf_counter()
        out = self._forward(inliers, neighbours)
        self.tuner.record(threads, time.perf_counter() - started, len(inliers))
        self.thread_calls[str(threads)] = self.thread_calls.get(str(threads), 0) + 1
        return out

    def _forward(
        self, inliers: np.ndarray, neighbours: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        with torch.inference_mode():
            inl = torch.from_numpy(np.ascontiguousarray(inliers, dtype=np.float32))
            nb = torch.from_numpy(np.ascontiguousarray(neighbours, dtype=np.float32))
            remove_logits, add_logits = self.net(inl.to(self.device), nb.to(self.device))
            return (
                torch.sigmoid(remove_logits).float().cpu().numpy(),
                torch.sigmoid(add_logits).float().cpu().numpy(),
            )


@dataclass
class _Growth:
    """State shared by both loops: working set, owners, seed order, counters."""

    features: np.ndarray
    grid: VoxelGrid
    xyz: np.ndarray
    policy: Policy
    config: GrowthConfig
    rng: np.random.Generator
    progress: ProgressFn | None
    units: np.ndarray | None = None
    surfaces: np.ndarray | None = None  # smooth surface of every working point (seed_fragments)
    owner: np.ndarray = field(init=False)
    order: np.ndarray = field(init=False)
    unit_size: np.ndarray | None = field(init=False, default=None)
    settled: np.ndarray | None = field(init=False, default=None)  # per unit
    # working points grouped by unit: unit u's points are by_unit[unit_start[u]:unit_start[u+1]]
    by_unit: np.ndarray | None = field(init=False, default=None)
    unit_start: np.ndarray | None = field(init=False, default=None)
    # the same by smooth surface, and which units are small enough to join a seed
    by_surface: np.ndarray | None = field(init=False, default=None)
    surface_start: np.ndarray | None = field(init=False, default=None)
    fragment_unit: np.ndarray | None = field(init=False, default=None)
    ptr: int = 0
    regions: int = 0
    calls: int = 0
    steps: int = 0
    evaluations: int = 0
    labelled: int = 0
    last_report: float = -1.0
    region_steps: list[tuple[int, int]] = field(default_factory=list)  # (size, steps)

    def __post_init__(self) -> None:
        m = len(self.features)
        self.owner = np.full(m, FREE, dtype=np.int64)
        # Seeds by lowest curvature; ties by index, so the order is deterministic.
        self.order = np.lexsort((np.arange(m), self.features[:, 12]))
        if self.units is None:
            return
        counts = np.bincount(self.units)
        if self.config.unit_settle:
            self.unit_size = counts
            self.settled = np.zeros(len(counts), dtype=bool)
        if self.config.unit_seeds:
            self.by_unit = np.argsort(self.units, kind="stable")
            self.unit_start = np.concatenate([[0], np.cumsum(counts)])
            if self.surfaces is not None and self.config.seed_fragments > 0:
                self.by_surface = np.argsort(self.surfaces, kind="stable")
                self.surface_start = np.concatenate([[0], np.cumsum(np.bincount(self.surfaces))])
                self.fragment_unit = counts <= self.config.seed_fragments

    def unit_seed_region(self, seed: int) -> np.ndarray:
        """Return the free points (ascending) of `seed`'s unit within `unit_seed_radius`
        voxels of it in each axis (the whole unit when the radius is 0).

        With `seed_fragments` these are the points of the seed's smooth surface that belong
        to its unit or to a unit of at most `seed_fragments` working points.
        """
        unit = self.units[seed]
        if self.fragment_unit is None:
            members = self.by_unit[self.unit_start[unit] : self.unit_start[unit + 1]]
        else:
            surface = self.surfaces[seed]
            members = self.by_surface[self.surface_start[surface] : self.surface_start[surface + 1]]
            unit_of = self.units[members]
            members = members[(unit_of == unit) | self.fragment_unit[unit_of]]
        members = members[self.owner[members] == FREE]
        radius = self.config.unit_seed_radius
        if radius > 0:
            near = np.abs(self.grid.keys[members] - self.grid.keys[seed]) <= radius
            members = members[near.all(axis=1)]
        return members

    def free_candidates(self, limit: int) -> np.ndarray:
        """Return up to `limit` free points in seed order.

        The scan starts after the leading points that belong to finished regions (those
        never become free again; points of growing regions can). Points of settled units
        are not candidates.
        """
        m = len(self.order)
        found: list[np.ndarray] = []
        count = 0
        pos = self.ptr
        chunk = max(limit, 1024)
        leading = True
        while pos < m and count < limit:
            part = self.order[pos : pos + chunk]
            own = self.owner[part].copy()
            if self.settled is not None:
                own[(own == FREE) & self.settled[self.units[part]]] = 0
            if leading:
                done = own >= 0
                if done.all():
                    self.ptr = pos + len(part)
                else:
                    self.ptr = pos + int(np.argmin(done))
                    leading = False
            is_free = own == FREE
            found.append(part[is_free])
            count += int(is_free.sum())
            pos += len(part)
        if count == 0:
            return np.empty(0, dtype=np.int64)
        return np.concatenate(found)[:limit]

    def spread(
        self, members: np.ndarray, positions: np.ndarray, probs: np.ndarray, keep: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Return (decisions, probabilities) for every point of the set `members` from the
        policy's `probs` on its sampled `positions`.

        Without units the sampled decisions are spread (probabilities too when `keep`, else
        None); with units the spread probabilities are averaged over each unit first and
        decided after, so a unit is decided as a whole.
        """
        xyz = self.xyz[members]
        if self.units is None:
            decided = spread_decisions(xyz, positions, self.decide(probs))
            return decided, spread_decisions(xyz, positions, probs) if keep else None
        voted = unit_vote(self.units[members], spread_decisions(xyz, positions, probs))
        return self.decide(voted), voted

    def decide(self, p: np.ndarray) -> np.ndarray:
        """Return the boolean decisions for probabilities `p` (threshold or Bernoulli)."""
        if self.config.sampling == "bernoulli":
            return self.rng.random(p.shape) < p
        return p > self.config.threshold

    def evaluate(
        self, regions: list[np.ndarray], neighbours: list[np.ndarray]
    ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
        """Run the policy once on a batch of regions; returns per region
        (inlier positions, neighbour positions, p_remove, p_add)."""
        cfg = self.config
        in_pos = [sample_fixed(len(r), cfg.inlier_points, self.rng) for r in regions]
        nb_pos = [sample_fixed(len(n), cfg.neighbour_points, self.rng) for n in neighbours]
        p_remove: list[np.ndarray] = [np.empty(0)] * len(regions)
        p_add: list[np.ndarray] = [np.empty(0)] * len(regions)
        single = np.array([cfg.single_seed_inliers and len(r) == 1 for r in regions])
        for i in np.flatnonzero(single):
            in_pos[i] = in_pos[i][:1]
        for group in (np.flatnonzero(single), np.flatnonzero(~single)):
            if len(group) == 0:
                continue
            inl_index = np.stack([regions[i][in_pos[i]] for i in group])
            nb_index = np.stack([neighbours[i][nb_pos[i]] for i in group])
            inl, nb = normalized_batch(self.features, inl_index, nb_index)
            removes, adds = self.policy(inl, nb, inl_index, nb_index)
            for j, i in enumerate(group):
                p_remove[i], p_add[i] = removes[j], adds[j]
            self.calls += 1
        self.steps += 1
        self.evaluations += len(regions)
        self.report()  # also between region ends, so a long growth stays cancellable
        return in_pos, nb_pos, p_remove, p_add

    def finish(self, region: np.ndarray, steps: int = 0) -> None:
        """Give `region` the next instance label and report progress (may cancel)."""
        self.region_steps.append((len(region), steps))
        self.owner[region] = self.regions
        if self.settled is not None:
            unit, count = np.unique(self.units[region], return_counts=True)
            self.settled[unit[2 * count > self.unit_size[unit]]] = True
            if steps > 0 and len(region) < self.config.small_region:
                self.settled[unit] = True
        self.regions += 1
        self.labelled += len(region)
        self.report()

    def report(self) -> None:
        """Call the progress callback; raises SegmentationCancelled when it asks to stop."""
        if self.progress is None:
            return
        now = time.perf_counter()
        if self.last_report >= 0 and now - self.last_report < _REPORT_INTERVAL:
            return
        self.last_report = now
        info = {"regions": self.regions, "network_calls": self.calls, "steps": self.steps}
        if self.progress(min(1.0, self.labelled / len(self.owner)), info):
            raise SegmentationCancelled("growth cancelled by the progress callback")


def _grow_one(g: _Growth, seed: int) -> tuple[np.ndarray, int]:
    """Grow one region from `seed` with one policy call per step; returns (region, steps).

    The region's points are left owned as _ACTIVE; the caller finishes or releases them.
    """
    cfg = g.config
    region = np.array([seed], dtype=np.int64)
    g.owner[seed] = _ACTIVE
    stalled = 0
    steps = 0
    for _ in range(cfg.step_cap):
        nb = neighbour_set(g.grid, g.owner, region, cfg.rule)
        if len(nb) == 0:  # rule 1: no neighbours left
            break
        [in_pos], [nb_pos], [p_remove], [p_add] = g.evaluate([region], [nb])
        steps += 1
        add, _ = g.spread(nb, nb_pos, p_add)
        remove, _ = g.spread(region, in_pos, p_remove)
        new_region = apply_step(region, nb, remove, add)
        stalled = stalled + 1 if len(new_region) <= len(region) else 0
        g.owner[region] = FREE
        g.owner[new_region] = _ACTIVE
        region = new_region
        if not add.any() or stalled >= cfg.patience:  # rules 2 and 3
            break
    return region, steps


def grow_reference(g: _Growth) -> None:
    """The faithful loop: one region at a time from the lowest-curvature free point.

    With `local_search` restarts, every seed is grown 1 + restarts times (each with its
    own random sampling) and the largest region is kept.
    """
    restarts = g.config.local_search
    while True:
        cand = g.free_candidates(1)
        if len(cand) == 0:
            return
        seed = int(cand[0])
        best, best_steps = _grow_one(g, seed)
        for _ in range(restarts):
            g.owner[best] = FREE
            region, steps = _grow_one(g, seed)
            if len(region) > len(best):
                best, best_steps = region, steps
            g.owner[region] = FREE
            g.owner[best] = _ACTIVE
        g.finish(best, best_steps)


@dataclass
class _Slot:
    region: np.ndarray
    code: int  # owner code of this growing region's points (<= -2, unique per region)
    stalled: int = 0
    steps: int = 0
    best: int = 0  # the largest size it has had
    declined: np.ndarray | None = None  # units of its last neighbour set it did not add


def _expanded_boxes(g: _Growth, slots: list[_Slot]) -> tuple[np.ndarray, np.ndarray]:
    """Return (lo, hi) (S,3) of every slot's neighbour box (its box plus its margin)."""
    if not slots:
        return np.empty((0, 3), np.int64), np.empty((0, 3), np.int64)
    lo = np.stack([g.grid.keys[s.region].min(axis=0) for s in slots])
    hi = np.stack([g.grid.keys[s.region].max(axis=0) for s in slots])
    margin = g.config.rule.margin_for((hi - lo + 1).max(axis=1))[:, None]
    return lo - margin, hi + margin


def _refill(g: _Growth, slots: list[_Slot], next_code: int) -> int:
    """Add seeds until K slots grow: lowest curvature first, never inside another slot's
    neighbour box (so seeds do not compete); with no slot left, the next free point.
    Returns the next unused owner code."""
    want = g.config.batch_regions - len(slots)
    if want <= 0:
        return next_code
    cand = g.free_candidates(_SEED_CANDIDATES)
    if len(cand) == 0:
        return next_code
    keys = g.grid.keys[cand]
    lo, hi = _expanded_boxes(g, slots)
    blocked = np.zeros(len(cand), dtype=bool)
    if len(lo):
        blocked = np.any(
            np.all((keys[:, None, :] >= lo[None]) & (keys[:, None, :] <= hi[None]), axis=2),
            axis=1,
        )
    seed_margin = g.config.rule.margin_for(1)
    for _ in range(want):
        open_ = np.flatnonzero(~blocked)
        if len(open_) == 0:
            if slots:
                break
            open_ = np.array([0])
        pick = int(open_[0])
        seed = int(cand[pick])
        region = np.array([seed], dtype=np.int64)
        if g.by_unit is not None:
            region = g.unit_seed_region(seed)
        slots.append(_Slot(region=region, code=next_code, best=len(region)))
        g.owner[region] = next_code
        next_code -= 1
        # The new region's own neighbour box blocks later seeds of this refill.
        blocked |= np.all(np.abs(keys - keys[pick]) <= 2 * seed_margin, axis=1)
        blocked[pick] = True
        if len(region) > 1:
            blocked |= g.owner[cand] != FREE
    return next_code


def _merge_groups(
    live: list[_Slot],
    owner: np.ndarray,
    neighbours: list[np.ndarray],
    adds: list[np.ndarray],
    units: np.ndarray | None = None,
) -> list[int]:
    """Return for every live slot the slot it merges into (itself if none).

    Slot i asks to merge with growing region j when it adds at least half of j's points in
    its neighbour set (and, when `units` is given, the two regions hold points of one unit);
    requests are symmetric, groups are connected components, and every group merges into its
    lowest slot index.
    """
    index = {s.code: i for i, s in enumerate(live)}
    parent = list(range(len(live)))
    held: dict[int, np.ndarray] = {}  # units of a slot's region, found when first needed

    def units_of(k: int) -> np.ndarray:
        if k not in held:
            held[k] = np.unique(units[live[k].region])
        return held[k]

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, nb in enumerate(neighbours):
        codes = owner[nb]
        other = codes <= -2
        if not other.any():
            continue
        seen, seen_count = np.unique(codes[other], return_counts=True)
        added = codes[other & adds[i]]
        if len(added) == 0:
            continue
        added_codes, added_count = np.unique(added, return_counts=True)
        total = dict(zip(seen.tolist(), seen_count.tolist(), strict=True))
        for code, count in zip(added_codes.tolist(), added_count.tolist(), strict=True):
            j = index.get(code)
            if j is None or 2 * count < total[code]:
                continue
            if units is not None and not np.intersect1d(units_of(i), units_of(j)).size:
                continue
            a, b = root(i), root(j)
            if a != b:
                parent[max(a, b)] = min(a, b)
    return [root(i) for i in range(len(live))]


def grow_batched(g: _Growth) -> None:
    """Grow K regions per policy call until every working point is labelled.

    A region may claim points of other growing regions; when it takes at least half of
    another region's points in its neighbour set, the two regions merge (so two seeds on one
    large object do not split it).
    """
    cfg = g.config
    slots: list[_Slot] = []
    next_code = -2
    while True:
        next_code = _refill(g, slots, next_code)
        if not slots:
            return
        live: list[_Slot] = []
        neighbours: list[np.ndarray] = []
        for slot in slots:
            nb = neighbour_set(g.grid, g.owner, slot.region, cfg.rule, self_code=slot.code)
            crumb = slot.steps == 0 and len(nb) + 1 < cfg.fragment_points
            declined = (
                cfg.skip_declined
                and slot.declined is not None
                and len(nb) > 0
                and np.isin(g.units[nb], slot.declined).all()
            )
            # rule 1 (or the step cap, a crumb, or nothing but units it just declined)
            if len(nb) == 0 or slot.steps >= cfg.step_cap or crumb or declined:
                g.finish(slot.region, slot.steps)
            else:
                live.append(slot)
                neighbours.append(nb)
        # Slots finished above may have been in the neighbour sets of later ones.
        keep = [i for i, nb in enumerate(neighbours) if (g.owner[nb] < 0).any()]
        neighbours = [nb[g.owner[nb] < 0] for nb in (neighbours[i] for i in keep)]
        for i in sorted(set(range(len(live))) - set(keep)):
            g.finish(live[i].region, live[i].steps)
        live = [live[i] for i in keep]
        if not live:
            slots = []
            continue
        in_pos, nb_pos, p_remove, p_add = g.evaluate([s.region for s in live], neighbours)
        adds: list[np.ndarray] = []
        add_probs: list[np.ndarray] = []
        removes: list[np.ndarray] = []
        for i, slot in enumerate(live):
            add, probs = g.spread(neighbours[i], nb_pos[i], p_add[i], keep=True)
            adds.append(add)
            add_probs.append(probs)
            removes.append(g.spread(slot.region, in_pos[i], p_remove[i])[0])
        shared = g.units if cfg.join_shared_units else None
        groups = _merge_groups(live, g.owner, neighbours, adds, shared)
        free_adds = [a & (g.owner[nb] == FREE) for a, nb in zip(adds, neighbours, strict=True)]
        won = _resolve_claims(neighbours, free_adds, add_probs)
        grown = [
            apply_step(s.region, neighbours[i], removes[i], won[i]) for i, s in enumerate(live)
        ]
        for slot in live:
            g.owner[slot.region] = FREE
        slots = []
        for i, slot in enumerate(live):
            if groups[i] != i:
                continue
            members = [j for j, r in enumerate(groups) if r == i]
            new_region = (
                grown[i]
                if len(members) == 1
                else np.sort(np.concatenate([grown[j] for j in members]))
            )
            previous = slot.best if cfg.stall_on_best else len(slot.region)
            slot.stalled = slot.stalled + 1 if len(new_region) <= previous else 0
            slot.best = max(slot.best, len(new_region))
            # A merged region carries the evaluations spent on all of its parts.
            slot.steps = sum(live[j].steps for j in members) + len(members)
            slot.region = new_region
            g.owner[new_region] = slot.code
            if cfg.skip_declined and g.units is not None and len(members) == 1:
                slot.declined = np.unique(g.units[neighbours[i][~adds[i]]])
            else:
                slot.declined = None
            if len(members) == 1 and (not adds[i].any() or slot.stalled >= cfg.patience):
                g.finish(slot.region, slot.steps)  # rules 2 and 3
            else:
                slots.append(slot)


def _resolve_claims(
    neighbours: list[np.ndarray], adds: list[np.ndarray], probs: list[np.ndarray]
) -> list[np.ndarray]:
    """Return per slot the additions it keeps: a point several slots want goes to the slot
    with the highest add probability (ties: the lowest slot index)."""
    points = np.concatenate([n[a] for n, a in zip(neighbours, adds, strict=True)])
    if len(points) == 0:
        return adds
    prob = np.concatenate([p[a] for p, a in zip(probs, adds, strict=True)])
    slot = np.concatenate([np.full(int(a.sum()), i) for i, a in enumerate(adds)])
    order = np.lexsort((slot, -prob, points))
    first = np.r_[True, points[order][1:] != points[order][:-1]]
    keep = np.zeros(len(points), dtype=bool)
    keep[order[first]] = True
    out: list[np.ndarray] = []
    start = 0
    for a in adds:
        n_add = int(a.sum())
        kept = a.copy()
        kept[np.flatnonzero(a)] = keep[start : start + n_add]
        out.append(kept)
        start += n_add
    return out


def grow(
    features: np.ndarray,
    keys: np.ndarray,
    policy: Policy,
    config: GrowthConfig,
    *,
    reference: bool = False,
    seed: int = 0,
    progress: ProgressFn | None = None,
    units: np.ndarray | None = None,
    surfaces: np.ndarray | None = None,
) -> GrowthResult:
    """Return the working-set labels of growing regions over `features` (M,13).

    `keys` are the working points' voxel keys. `reference=True` (or local search) runs the
    faithful one-region loop; otherwise `config.batch_regions` regions grow per call.
    Every working point ends with a region label 0..R-1 (small regions not yet merged; free
    points of settled units take their unit's majority region). `units` are the working
    points' surface units, `surfaces` their smooth surfaces (used by `seed_fragments`).
    """
    if len(features) == 0:
        raise GrowthError("the working set is empty")
    g = _Growth(
        features=features,
        grid=VoxelGrid(keys),
        xyz=_spread_coordinates(features, config.spread_normal),
        policy=policy,
        config=config,
        rng=np.random.default_rng(seed),
        progress=progress,
        units=None if units is None else np.asarray(units, dtype=np.int64),
        surfaces=None if surfaces is None else np.asarray(surfaces, dtype=np.int64),
    )
    g.report()
    if reference or config.local_search > 0:
        grow_reference(g)
    else:
        grow_batched(g)
    if g.settled is not None:
        _label_settled(g)
    return GrowthResult(
        labels=g.owner.copy(),
        regions=g.regions,
        network_calls=g.calls,
        steps=g.steps,
        evaluations=g.evaluations,
        extra={"region_steps": np.array(g.region_steps, dtype=np.int64).reshape(-1, 2)},
    )


def _label_settled(g: _Growth) -> None:
    """Give the free points of settled units the majority region label of their unit."""
    free = g.owner == FREE
    if not free.any():
        return
    done = g.owner >= 0
    majority = majority_per_group(g.units[done], g.owner[done], len(g.unit_size))
    free &= g.settled[g.units]
    g.owner[free] = majority[g.units[free]]


def _spread_coordinates(features: np.ndarray, normal_weight: float) -> np.ndarray:
    """Return the (M,3) or (M,6) float64 coordinates decisions are spread in: xyz, then the
    |normal| columns scaled by `normal_weight` metres when it is positive."""
    xyz = features[:, :3].astype(np.float64)
    if normal_weight <= 0:
        return xyz
    return np.hstack([xyz, normal_weight * features[:, 9:12].astype(np.float64)])


def merge_small_regions(xyz: np.ndarray, labels: np.ndarray, min_points: int) -> np.ndarray:
    """Return labels 0..K-1 where regions under `min_points` points took the label of the
    nearest point of a kept region (all kept if none is large enough)."""
    from model.geometry.postprocess import merge_small_segments

    return merge_small_segments(xyz, labels, min_points=min_points).astype(np.int64)


# ---- the learned methods' pipeline ------------------------------------------------------

# What a learned method does, in order (`_segment_in_frame` runs these steps; on-policy
# recording, `model.training.onpolicy`, runs the first two with a recording policy):
PIPELINE = (
    ("options", "resolve the options (model.growth.options) and the GrowthConfig"),
    ("prepare", "working voxels, per-voxel features, surface units (and smooth surfaces)"),
    ("grow", "seed and grow regions with the network (seeds are taken as slots free up)"),
    ("post", "merge small regions, label every point, unit snap, surface snap, detached snap"),
)


def learned_options(arch: str, options: dict) -> dict[str, Any]:
    """Return every option of the learned method `arch` resolved from `options` (defaults
    filled; model.growth.options); GrowthError for an unknown option, a bad value, or an option
    whose prerequisite is off."""
    try:
        return parse_options(arch if arch in LEARNED_METHODS else "lrgnet", options)
    except OptionError as e:
        raise GrowthError(str(e)) from None


def growth_config(
    meta: dict,
    net_cfg: Any,
    opts: dict,
    on_gpu: bool,
    min_region_points: int,
    voxel_size: float = 0.1,
) -> GrowthConfig:
    """Return the GrowthConfig of the resolved learned-method options `opts`
    (`learned_options`), with set sizes from the weights' `meta` (or the network config
    `net_cfg`) when the options leave them to the weights, and spread in metres."""
    trained_inliers = int(meta.get("inlier_points") or getattr(net_cfg, "inlier_points", 128))
    trained_neighbours = int(
        meta.get("neighbour_points") or getattr(net_cfg, "neighbour_points", 128)
    )
    batch = opts["batch_regions"]
    if batch is None:
        batch = DEFAULT_BATCH_GPU if on_gpu else DEFAULT_BATCH_CPU
    return GrowthConfig(
        inlier_points=opts["inlier_points"] or trained_inliers,
        neighbour_points=opts["neighbour_points"] or trained_neighbours,
        rule=StepRule(
            margin=opts["margin"], margin_ratio=opts["margin_ratio"], max_margin=opts["max_margin"]
        ),
        threshold=opts["threshold"],
        sampling=opts["sampling"],
        patience=opts["patience"],
        step_cap=opts["step_cap"],
        batch_regions=batch,
        local_search=opts["local_search"],
        fragment_points=min_region_points if opts["skip_fragments"] else 0,
        spread_normal=opts["spread_normal"] * voxel_size,
        unit_settle=opts["unit_settle"],
        small_region=min_region_points,
        single_seed_inliers=opts["single_seed_inliers"] and not on_gpu,
        skip_declined=opts["skip_declined"],
        unit_seeds=opts["unit_seeds"],
        unit_seed_radius=opts["unit_seed_radius"],
        seed_fragments=opts["seed_fragments"],
        stall_on_best=opts["stall_on_best"],
        join_shared_units=opts["join_shared_units"],
    )


def wants_surfaces(config: GrowthConfig) -> bool:
    """Return whether growth under `config` uses the units' smooth surfaces."""
    return config.unit_seeds and config.seed_fragments > 0


def _working_voxel(xyz: np.ndarray, voxel_size: float | str | None) -> float:
    """Return the working voxel in metres: `voxel_size`, or LEARNED_AUTO_VOXEL of the cloud
    when it is None or "auto"; GrowthError for anything else that is not a positive size."""
    if voxel_size is None or (isinstance(voxel_size, str) and voxel_size.lower() == "auto"):
        return auto_voxel_size(xyz, LEARNED_AUTO_VOXEL)
    try:
        size = float(voxel_size)
    except (TypeError, ValueError):
        raise GrowthError(
            f"voxel size must be a number of metres or 'auto', got {voxel_size!r}"
        ) from None
    if not np.isfinite(size) or size <= 0:
        raise GrowthError(f"voxel size must be a positive number of metres, got {size}")
    return size


@dataclass
class Prepared:
    """The `prepare` step's output: features and voxels of the working set, surface units."""

    features: np.ndarray  # (M,13) float32
    vox: Voxelization
    units: SurfaceUnits | None
    feature_seconds: float
    unit_seconds: float


def prepare(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    voxel_size: float,
    opts: dict,
    config: GrowthConfig,
    *,
    for_labels: bool = True,
) -> Prepared:
    """Return the working set of `xyz` at `voxel_size` with its features and, when the
    options use them, its surface units; the smooth surfaces come along when growth or (with
    `for_labels`) the post rules need them."""
    t0 = time.perf_counter()
    features, vox = compute_features(xyz, rgb, voxel_size)
    t1 = time.perf_counter()
    units = None
    source = opts["unit_source"]
    if source is not None:
        snaps = for_labels and (opts["surface_snap"] or opts["detached_snap"])
        surfaces = wants_surfaces(config) or snaps
        # "auto" units (region growing's) fall back to smoothness's on a cloud too noisy for
        # them; units the caller named, or tuned with unit.NAME options, are kept as they are.
        fallback = opts["units"] == "auto" and not opts["unit_options"]
        units = surface_units(
            xyz, rgb, vox, source, opts["unit_options"], surfaces=surfaces,
            noisy_units=NOISY_UNIT_METHOD if fallback else None,
        )  # fmt: skip
    return Prepared(features, vox, units, t1 - t0, time.perf_counter() - t1)


def grow_prepared(
    prepared: Prepared,
    policy: Policy,
    config: GrowthConfig,
    opts: dict,
    *,
    seed: int = 0,
    progress: ProgressFn | None = None,
) -> GrowthResult:
    """Return the `grow` step on a prepared working set: regions seeded and grown by
    `policy` (decisions voted over the surface units when `unit_votes` is on)."""
    units = prepared.units
    return grow(
        prepared.features,
        prepared.vox.keys,
        policy,
        config,
        reference=bool(opts["reference"]),
        seed=seed,
        progress=progress,
        units=units.working if units is not None and opts["unit_votes"] else None,
        surfaces=None if units is None else units.surfaces,
    )


def post_rules(
    xyz: np.ndarray, prepared: Prepared, grown: np.ndarray, opts: dict, min_region_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """Return (working labels, point labels int32) of the `post` step: regions under
    `min_region_points` merged into their nearest neighbour, labels carried to every point,
    then the unit snap, the surface snap and the detached snap where the options ask."""
    features, units = prepared.features, prepared.units
    working = merge_small_regions(features[:, :3].astype(np.float64), grown, min_region_points)
    labels = working[prepared.vox.inverse].astype(np.int32)
    if units is None:
        return working, labels
    if opts["unit_snap"]:
        labels = snap_to_units(units.points, labels).astype(np.int32)
    if opts["surface_snap"]:
        labels = follow_surfaces(
            labels, units.point_surfaces, guests_to_smallest=opts["guest_surfaces"]
        ).astype(np.int32)
    if opts["detached_snap"]:
        labels = join_detached_pieces(
            labels,
            units.point_surfaces,
            xyz,
            auto_voxel_size(xyz),
            small_guest_ratio=SMALL_GUEST_RATIO if opts["small_guests"] else None,
        ).astype(np.int32)
    return working, labels


def segment_with_network(
    arch: str, xyz: np.ndarray, rgb: np.ndarray | None, **options: Any
) -> SegmentResult:
    """Return labels for every point of `xyz` grown with the `arch` network (or `policy`).

    Runs PIPELINE in the cloud's own frame (`methods.own_frame`), as the registered methods
    do; the keyword arguments are those of `_segment_in_frame` (voxel_size,
    min_region_points, device, progress, seed, policy and the method options).
    """
    return _segment_in_frame(arch, own_frame(xyz), rgb, **options)


def weights_path(arch: str, opts: dict, coloured: bool) -> Path:
    """Return the weights file the `arch` network uses under the resolved options `opts` for
    a cloud with (`coloured`) or without colour: `colourless_weights` for a cloud without
    colour when given; else `weights` when given; else the shipped geometry-only file for a
    cloud without colour when there is one; else the shipped file."""
    from model.nn.network import DEFAULT_WEIGHTS, GEOMETRY_WEIGHTS

    if not coloured and opts["colourless_weights"]:
        return Path(opts["colourless_weights"])
    if opts["weights"]:
        return Path(opts["weights"])
    if not coloured and GEOMETRY_WEIGHTS[arch].is_file():
        return GEOMETRY_WEIGHTS[arch]
    return DEFAULT_WEIGHTS[arch]


def _network_policy(arch: str, path: Path, device: str) -> tuple[Policy, dict, Any, bool]:
    """Return (policy, weights metadata, network config, on_gpu) of the `arch` network in
    the file `path` (loaded once per process)."""
    from model.nn.network import load_weights_cached, resolve_device

    dev = resolve_device(device)
    net, meta = load_weights_cached(path, device=dev, arch=arch)
    return NetworkPolicy(net, dev), meta, getattr(net, "cfg", None), dev.type == "cuda"


def _set_threads(opts: dict, on_gpu: bool, policy: Policy) -> int | None:
    """Set torch's threads for this run: the `threads` option, else on CPU one thread, or
    a ThreadTuner on `policy` (a NetworkPolicy) where more cores are usable; returns the
    fixed count, None where the tuner or CUDA decides."""
    threads = opts["threads"]
    if threads is None and on_gpu:
        return None
    if threads is None:
        choices = thread_choices()
        if len(choices) > 1 and isinstance(policy, NetworkPolicy):
            policy.tuner = process_tuner(choices)
            return None
        threads = DEFAULT_CPU_THREADS
    torch.set_num_threads(int(threads))
    return int(threads)


def _segment_in_frame(
    arch: str,
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    *,
    voxel_size: float | str | None = None,
    min_region_points: int = 8,
    device: str = "auto",
    progress: ProgressFn | None = None,
    seed: int = 0,
    policy: Policy | None = None,
    **options: Any,
) -> SegmentResult:
    """`segment_with_network` on `xyz` where it lies (tiles of one cloud share its frame)."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise GrowthError(f"seed must be a non-negative integer, got {seed!r}")
    opts = learned_options(arch, options)
    tile = growth_tile_extent(opts, xyz)
    if tile > 0:
        return _grow_in_tiles(
            arch, xyz, rgb, tile, voxel_size=voxel_size, min_region_points=min_region_points,
            device=device, progress=progress, seed=seed, policy=policy, **options,
        )  # fmt: skip
    started = time.perf_counter()
    meta: dict = {}
    net_cfg = None
    on_gpu = False
    path = None
    if policy is None:
        path = weights_path(arch, opts, has_colour(rgb))
        policy, meta, net_cfg, on_gpu = _network_policy(arch, path, device)
        if not meta.get("colour", True):
            rgb = None  # a geometry-only file: its colour columns were always 0 in training
    threads = _set_threads(opts, on_gpu, policy)
    vs = _working_voxel(xyz, voxel_size)
    config = growth_config(meta, net_cfg, opts, on_gpu, min_region_points, vs)
    prepared = prepare(xyz, rgb, vs, opts, config)
    t1 = time.perf_counter()
    result = grow_prepared(prepared, policy, config, opts, seed=seed, progress=progress)
    t2 = time.perf_counter()
    working, labels = post_rules(xyz, prepared, result.labels, opts, min_region_points)
    if progress is not None:
        progress(1.0, {"regions": int(working.max()) + 1, "network_calls": result.network_calls})
    units = prepared.units
    stats = {
        "working_points": len(prepared.features),
        "voxel_size": vs,
        **({"weights": path.name} if path is not None else {}),
        "regions": result.regions,
        "instances": int(labels.max()) + 1,
        "network_calls": result.network_calls,
        "steps": result.steps,
        "evaluations": result.evaluations,
        "batch_regions": 1 if opts["reference"] else config.batch_regions,
        "feature_seconds": prepared.feature_seconds,
        "unit_seconds": prepared.unit_seconds,
        "surface_units": 0 if units is None else int(units.points.max()) + 1,
        **({} if units is None else {"unit_method": units.method}),
        **_thread_stats(policy, threads, result.network_calls),
        "growth_seconds": t2 - t1,
        "seconds": time.perf_counter() - started,
    }
    return SegmentResult(labels=labels, stats=stats)


def _thread_stats(policy: Policy, threads: int | None, calls: int) -> dict:
    """Return {"threads": {thread count: network calls}} of a CPU run, {} of a CUDA one."""
    tuner = getattr(policy, "tuner", None)
    if tuner is not None:
        return {"threads": dict(sorted(policy.thread_calls.items(), key=lambda kv: int(kv[0])))}
    return {} if threads is None or not calls else {"threads": {str(threads): calls}}


def growth_tile_extent(opts: dict, xyz: np.ndarray) -> float:
    """Return the xy tile size in metres that learned growth of `xyz` uses under the resolved
    options `opts` (`tile_extent`, for clouds wider than TILE_ABOVE_FACTOR tiles), or 0 when
    it grows the cloud whole."""
    tile = float(opts["tile_extent"])
    return tile if tile > 0 and _xy_extent(xyz) > TILE_ABOVE_FACTOR * tile else 0.0


def _xy_extent(xyz: np.ndarray) -> float:
    """Return the larger of the cloud's x and y ranges in metres (0 for an empty cloud)."""
    return float(np.ptp(xyz[:, :2], axis=0).max()) if len(xyz) else 0.0


def _grow_in_tiles(
    arch: str,
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    tile: float,
    *,
    voxel_size: float | str | None,
    progress: ProgressFn | None,
    **kwargs: Any,
) -> SegmentResult:
    """Return the labels of `segment_with_network` run on xy tiles of `tile` metres
    (`tile_workers` processes at once, stitched by model/large/tiling.py); stats sum the tiles'
    counters.

    The cloud is reduced to its working set once (`segment_large`), so every tile sees the
    voxel representatives the untiled growth would, and overlaps agree point for point.
    """
    from functools import partial

    from model.large.tiling import TileMethod, segment_large

    started = time.perf_counter()
    vs = _working_voxel(xyz, voxel_size)  # one working voxel for all tiles
    workers = _tile_workers(kwargs)
    kwargs.pop("tile_workers", None)  # the engine's executor runs the tiles
    # The engine cuts tiles of `tile` metres and grows each with tile_extent=0: the tiles
    # themselves are not tiled again.
    method = TileMethod(
        run=partial(_segment_in_frame, arch), tile_extent=tile, carry=partial(carry_fraction, arch)
    )
    result = segment_large(
        xyz,
        rgb,
        method,
        voxel_size=vs,
        tile_size=tile,
        overlap=TILE_OVERLAP,
        workers=workers,
        progress=progress,
        **{**kwargs, "tile_extent": tile},
    )
    per_tile = result.stats.pop("per_tile")
    counters = ("regions", "network_calls", "steps", "evaluations", "surface_units")
    stats = {key: sum(int(t.get(key, 0)) for t in per_tile) for key in counters}
    stats["working_points"] = result.stats["working_points"]  # each counted once
    stats |= {
        key: float(sum(t.get(key, 0.0) for t in per_tile))
        for key in ("feature_seconds", "unit_seconds", "growth_seconds")
    }
    stats |= {
        "voxel_size": vs,
        "instances": int(result.labels.max()) + 1 if len(result.labels) else 0,
        "batch_regions": per_tile[0].get("batch_regions") if per_tile else None,
        "tiles": result.stats["tiles"],
        "tile_workers": result.stats["workers"],
        "tile_seconds": result.stats["tile_seconds"],
        "tile_size": tile,
        "joined_instances": result.stats["joined_instances"],
        "threads": _summed_counts(t.get("threads", {}) for t in per_tile),
        "seconds": time.perf_counter() - started,
    }
    return SegmentResult(labels=result.labels, stats=stats)


def _summed_counts(counts: Iterable[dict[str, int]]) -> dict[str, int]:
    """Return the key-wise sum of the count dictionaries `counts`, keys sorted."""
    total: dict[str, int] = {}
    for one in counts:
        for key, n in one.items():
            total[key] = total.get(key, 0) + int(n)
    return dict(sorted(total.items(), key=lambda kv: int(kv[0])))


def _tile_workers(options: dict) -> int:
    """Return how many tile processes `_grow_in_tiles` runs: option tile_workers, or (None)
    the local cores for a network and 1 for a given `policy` (an oracle is cheaper than a
    process start); 1 for a policy that cannot be sent to another process."""
    from model.large.tiling import local_workers

    value = options.get("tile_workers")
    if value is None and options.get("policy") is not None:
        return 1
    workers = local_workers(None if value is None else int(value))
    if workers > 1 and options.get("policy") is not None:
        import pickle

        try:
            pickle.dumps(options["policy"])
        except Exception:  # a closure, a lambda, an open handle...
            return 1
    return workers


@register(
    "region-transformer",
    defaults=method_options("region-transformer").registry_defaults(),
    auto_voxel=LEARNED_AUTO_VOXEL,
)
def region_transformer(xyz: np.ndarray, rgb: np.ndarray | None, **kwargs: Any) -> SegmentResult:
    """Return Region-Transformer labels for `xyz` (see `segment_with_network`)."""
    return _segment_in_frame("region-transformer", xyz, rgb, **kwargs)


@register(
    "lrgnet", defaults=method_options("lrgnet").registry_defaults(), auto_voxel=LEARNED_AUTO_VOXEL
)
def lrgnet(xyz: np.ndarray, rgb: np.ndarray | None, **kwargs: Any) -> SegmentResult:
    """Return LRGNet labels for `xyz` (see `segment_with_network`)."""
    return _segment_in_frame("lrgnet", xyz, rgb, **kwargs)


__all__ = [
    "PIPELINE",
    "GrowthConfig",
    "GrowthResult",
    "NetworkPolicy",
    "Policy",
    "grow",
    "grow_prepared",
    "growth_config",
    "learned_options",
    "post_rules",
    "prepare",
    "segment_with_network",
]
