"""On-policy training states: grow with a trained network, label what it saw from ground truth.

The simulated trajectories of `model.training.simulate` follow ground truth with injected
noise, so a network trained only on them never sees the states its own mistakes lead to: a
region that has already swallowed part of the floor, a chair cut in two by an early removal.
Here the
network drives the real batched growth loop on an instance-labelled scan, and every state it
evaluates becomes a training sample with exact labels for the instance the region holds most
of (the DAgger recipe: aggregate the learner's states, label them with the expert).

`regiontx simulate --dataset scannet --split train --policy region-transformer --out DIR`
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from model.data.scene import Scene
from model.geometry.features import voxelize
from model.growth.grow import (
    TILE_OVERLAP,
    Policy,
    grow_prepared,
    growth_config,
    growth_tile_extent,
    learned_options,
    prepare,
)
from model.growth.options import carry_of
from model.growth.units import majority_per_group
from model.methods import own_frame
from model.training.samples import augment_xyz, empty_samples

NETWORK_POLICIES = ("region-transformer", "lrgnet")
MIN_REGION_POINTS = 8  # the learned methods' default: smaller seeds finish without a call


def voxel_majority(inverse: np.ndarray, instances: np.ndarray, voxels: int) -> np.ndarray:
    """Return (voxels,) int64: the most frequent instance id among each voxel's points
    (ties go to the smaller id; a voxel without points gets 0)."""
    return np.maximum(majority_per_group(inverse, instances, voxels), 0)


def row_majority(values: np.ndarray) -> np.ndarray:
    """Return (B,) the most frequent value of each row of `values` (B,N); ties go to the
    smaller value."""
    ordered = np.sort(values, axis=1)
    equal = ordered[:, :, None] == ordered[:, None, :]
    counts = equal.sum(axis=2)
    # Sorted rows: the first position of the largest count is the smallest most-frequent value.
    return ordered[np.arange(len(values)), counts.argmax(axis=1)]


@dataclass
class RecordingPolicy:
    """A policy that answers with `policy` and keeps each evaluated state with exact labels.

    `truth` (M,) is the ground-truth instance of every working point (0 = unannotated). A
    state's target is its sampled inliers' majority instance; states whose majority is
    unannotated have no right answer and are not kept.
    """

    policy: Policy
    truth: np.ndarray
    inliers: list[np.ndarray] = field(default_factory=list)
    neighbours: list[np.ndarray] = field(default_factory=list)
    remove: list[np.ndarray] = field(default_factory=list)
    add: list[np.ndarray] = field(default_factory=list)
    skipped: int = 0

    def __call__(
        self,
        inliers: np.ndarray,
        neighbours: np.ndarray,
        inlier_index: np.ndarray,
        neighbour_index: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return the wrapped policy's (p_remove, p_add) after recording the labelled state."""
        g_in, g_nb = self.truth[inlier_index], self.truth[neighbour_index]
        target = row_majority(g_in)
        keep = target != 0
        self.skipped += int(np.count_nonzero(~keep))
        if keep.any():
            t = target[keep, None]
            self.inliers.append(np.asarray(inliers[keep], dtype=np.float32))
            self.neighbours.append(np.asarray(neighbours[keep], dtype=np.float32))
            self.remove.append((g_in[keep] != t).astype(np.uint8))
            self.add.append((g_nb[keep] == t).astype(np.uint8))
        return self.policy(inliers, neighbours, inlier_index, neighbour_index)

    def samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Return the recorded (inliers, neighbours, remove, add) stacked over all calls."""
        if not self.inliers:
            raise ValueError("no labelled state was recorded")
        return (
            np.concatenate(self.inliers),
            np.concatenate(self.neighbours),
            np.concatenate(self.remove),
            np.concatenate(self.add),
        )


def load_network_policy(arch: str, weights: str | None, device: str = "cpu") -> tuple[Any, dict]:
    """Return (NetworkPolicy, weights metadata plus `network_config`, the network's config) for
    `arch` from `weights` (default: the shipped file)."""
    from model.growth.grow import NetworkPolicy
    from model.nn.network import DEFAULT_WEIGHTS, load_weights_cached, resolve_device

    if arch not in NETWORK_POLICIES:
        raise ValueError(f"unknown policy network {arch!r}; choose one of {NETWORK_POLICIES}")
    dev = resolve_device(device)
    net, meta = load_weights_cached(Path(weights or DEFAULT_WEIGHTS[arch]), device=dev, arch=arch)
    return NetworkPolicy(net, dev), {**meta, "network_config": getattr(net, "cfg", None)}


def onpolicy_scene(
    scene: Scene,
    voxel_size: float,
    copies: int,
    rng: np.random.Generator,
    policy: Policy,
    meta: dict,
    *,
    rotate: bool = True,
    options: dict | None = None,
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]]:
    """Yield, per augmented copy of `scene`, the labelled states `policy` visits while it
    grows the copy with the batched loop (`options` as for the learned methods).

    Items have the layout of `model.training.simulate.simulate_scene`: (inliers (S,Ni,13) f32,
    neighbours (S,Nn,13) f32, remove (S,Ni) u8, add (S,Nn) u8, regions grown). Growth
    votes over surface units as inference does (`units` option, default "auto"), and a
    cloud wider than the network's tiles is grown tile by tile as inference grows it
    (`tile_extent`), so the states are those the shipped inference visits.
    """
    opts = learned_options(str(meta.get("arch", "")), dict(options or {}))
    config = growth_config(
        meta, meta.get("network_config"), opts, False, MIN_REGION_POINTS, voxel_size
    )
    # Shards hold sets of the trained sizes, so seeds are recorded as inlier_points copies.
    config = replace(config, single_seed_inliers=False)
    for copy in range(copies):
        angle = float(rng.uniform(0, 2 * np.pi)) if rotate else 0.0
        # In the frame inference grows it in (`methods.own_frame`), so the voxel grid is the same.
        xyz = own_frame(augment_xyz(scene.xyz, copy % 8, angle))
        states: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        regions = 0
        carry = voxel_size * carry_of(opts, scene.rgb is not None)
        for part_xyz, part_rgb, part_instances in _growth_parts(
            xyz, scene, carry, growth_tile_extent(opts, xyz)
        ):
            # The pipeline's prepare and grow steps (model.growth.grow.PIPELINE), with a recorder.
            prepared = prepare(part_xyz, part_rgb, voxel_size, opts, config, for_labels=False)
            truth = voxel_majority(prepared.vox.inverse, part_instances, len(prepared.features))
            recorder = RecordingPolicy(policy, truth)
            seed = int(rng.integers(2**31))
            result = grow_prepared(prepared, recorder, config, opts, seed=seed)
            regions += result.regions
            if recorder.inliers:
                states.append(recorder.samples())
        if not states:
            empty = empty_samples(config.inlier_points, config.neighbour_points)
            yield (*empty, regions)
            continue
        yield (*(np.concatenate(arrays) for arrays in zip(*states, strict=True)), regions)


def _growth_parts(
    xyz: np.ndarray, scene: Scene, carry: float, tile: float
) -> Iterator[tuple[np.ndarray, np.ndarray | None, np.ndarray]]:
    """Yield (xyz, rgb, instances) of every growth inference would run on `xyz` (one copy of
    `scene`): the cloud itself, or with `tile` > 0 the xy tiles of it voxel-equalized at
    `carry` metres, as `model.growth.grow._grow_in_tiles` cuts them (1 m overlap; each
    carried representative has its voxel's majority instance)."""
    if tile <= 0:
        yield xyz, scene.rgb, scene.instances
        return
    from model.large.tiling import plan_tiles

    vox = voxelize(xyz, carry)
    rep = vox.representative
    instances = voxel_majority(vox.inverse, scene.instances, len(rep))
    for part in plan_tiles(xyz[rep], tile, TILE_OVERLAP):
        points = rep[part.points]
        rgb = None if scene.rgb is None else scene.rgb[points]
        yield xyz[points], rgb, instances[part.points]
