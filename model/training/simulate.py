"""Training-data simulation: noisy ground-truth growth trajectories written as shards.

Spec: docs ALGORITHM.md section 4. For every augmented copy of an instance-labelled scan,
seeds are taken in random order; each grows towards its ground-truth instance with the
step geometry of `model.geometry.region` (the same rule inference uses), with decisions taken from
ground truth and flipped with a per-region mistake probability that decays by 0.01 per step
and drops to 0 once the region's box stops growing. Every step with a non-empty neighbour
set is one training sample; its labels are always exact ground truth.

`regiontx simulate --dataset scannet --split train --out runs/shards/train --augment 8`
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from model.data.scene import Scene
from model.geometry.features import compute_features
from model.geometry.region import (
    FAST_RULE,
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
from model.growth.units import UNIT_OPTION_PREFIX
from model.training.samples import FEATURES, augment_xyz, empty_samples

MISTAKE_PROBABILITIES = (0.2, 0.3, 0.4)
MISTAKE_DECAY = 0.01
STEP_CAP = 500
DEFAULT_POINTS = 128
DEFAULT_VOXEL = 0.1
SHARD_SAMPLES = 4096
# Generated datasets: name -> (scene kind, sensor); "-laser" scenes are laser scans of the
# same layouts (no colour, density falling with range, shadows).
SYNTHETIC_DATASETS = {
    "synthetic-room": ("room", "uniform"),
    "synthetic-industrial": ("industrial", "uniform"),
    "synthetic-room-laser": ("room", "laser"),
    "synthetic-industrial-laser": ("industrial", "laser"),
}
# Rules drawn per simulated region: LRGNet's one-voxel rule and the fast inference rule,
# so a network trained on the shards has seen the inputs of both growth loops.
SIMULATION_RULES = (REFERENCE_RULE, StepRule(margin=2), FAST_RULE)
_ACTIVE = -2


class SimulationError(ValueError):
    """Raised for simulation inputs that cannot be used; str(e) is a user message."""


@dataclass
class Trajectories:
    """Samples of one simulated scene: working-point indices of every step and its target."""

    inlier_index: np.ndarray  # (S, Ni) int32
    neighbour_index: np.ndarray  # (S, Nn) int32
    target: np.ndarray  # (S,) int64 ground-truth instance the region grew towards
    regions: int = 0


@dataclass
class ShardWriter:
    """Accumulates samples and writes `shard-XXXXX.npz` files plus `meta.json` into `out`."""

    out: Path
    inlier_points: int
    neighbour_points: int
    voxel_size: float
    settings: dict
    shard_samples: int = SHARD_SAMPLES
    seed: int = 0
    append: bool = False
    meta: dict = field(default_factory=dict)
    _buffer: dict[str, list[np.ndarray]] = field(default_factory=dict)
    _buffered: int = 0

    def __post_init__(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        meta_path = self.out / "meta.json"
        existing = sorted(self.out.glob("shard-*.npz"))
        if existing and not self.append:
            raise SimulationError(
                f"{self.out} already holds {len(existing)} shards; "
                "pass --append to add to them or choose an empty directory"
            )
        if self.append and meta_path.exists():
            self.meta = json.loads(meta_path.read_text())
            if (self.meta["inlier_points"], self.meta["neighbour_points"]) != (
                self.inlier_points,
                self.neighbour_points,
            ):
                raise SimulationError(
                    f"{self.out} holds shards of {self.meta['inlier_points']}+"
                    f"{self.meta['neighbour_points']} points; cannot append "
                    f"{self.inlier_points}+{self.neighbour_points}"
                )
        else:
            self.meta = {
                "format_version": 1,
                "inlier_points": self.inlier_points,
                "neighbour_points": self.neighbour_points,
                "voxel_size": self.voxel_size,
                "features": FEATURES,
                "samples": 0,
                "shards": 0,
                "sources": [],
                **self.settings,
            }
        self._next = len(existing)
        self._rng = np.random.default_rng(self.seed + 7919 * self._next)
        self._buffer = {"inliers": [], "neighbours": [], "remove": [], "add": []}

    def start_source(self, description: dict) -> None:
        """Record a new source (dataset, scenes, voxel size) in the metadata."""
        self.meta["sources"].append({**description, "samples": 0})

    def add(self, inliers: np.ndarray, neighbours: np.ndarray, remove: np.ndarray, add: np.ndarray):
        """Buffer samples; writes full shards as they fill."""
        self._buffer["inliers"].append(inliers.astype(np.float16))
        self._buffer["neighbours"].append(neighbours.astype(np.float16))
        self._buffer["remove"].append(remove.astype(np.uint8))
        self._buffer["add"].append(add.astype(np.uint8))
        self._buffered += len(inliers)
        self.meta["sources"][-1]["samples"] += len(inliers)
        while self._buffered >= self.shard_samples:
            self._write(self.shard_samples)

    def close(self) -> None:
        """Write the remaining buffered samples and the final metadata."""
        if self._buffered:
            self._write(self._buffered)
        self._write_meta()

    def _write(self, count: int) -> None:
        arrays = {k: np.concatenate(v) for k, v in self._buffer.items()}
        order = self._rng.permutation(len(arrays["inliers"]))
        take, rest = order[:count], order[count:]
        path = self.out / f"shard-{self._next:05d}.npz"
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **{k: a[take] for k, a in arrays.items()})
        tmp.rename(path)
        self._next += 1
        self._buffer = {k: [a[rest]] for k, a in arrays.items()}
        self._buffered = len(rest)
        self.meta["samples"] += count
        self.meta["shards"] = self._next
        self._write_meta()

    def _write_meta(self) -> None:
        tmp = self.out / "meta.json.tmp"
        tmp.write_text(json.dumps(self.meta, indent=2))
        tmp.rename(self.out / "meta.json")


def simulate_trajectories(
    keys: np.ndarray,
    xyz: np.ndarray,
    gt: np.ndarray,
    rng: np.random.Generator,
    *,
    inlier_points: int = DEFAULT_POINTS,
    neighbour_points: int = DEFAULT_POINTS,
    rules: tuple[StepRule, ...] = SIMULATION_RULES,
    step_cap: int = STEP_CAP,
) -> Trajectories:
    """Return the training samples of noisy ground-truth growth over one working set.

    `keys` (M,3) are the working points' voxel keys, `xyz` their coordinates, `gt` (M,)
    their instance ids (0 = unannotated: never a seed, never a target).
    """
    m = len(keys)
    grid = VoxelGrid(keys)
    owner = np.full(m, FREE, dtype=np.int64)
    inl_rows: list[np.ndarray] = []
    nb_rows: list[np.ndarray] = []
    targets: list[int] = []
    regions = 0
    for seed in rng.permutation(m):
        if owner[seed] != FREE or gt[seed] == 0:
            continue
        target = gt[seed]
        available = int(np.count_nonzero((gt == target) & (owner == FREE)))
        rule = rules[int(rng.integers(len(rules)))]
        p_add, p_remove = rng.choice(MISTAKE_PROBABILITIES, size=2)
        region = np.array([seed], dtype=np.int64)
        owner[seed] = _ACTIVE
        prev_box: tuple[np.ndarray, np.ndarray] | None = None
        exact = False
        stalled = 0
        for step in range(step_cap):
            in_target = gt[region] == target
            if in_target.all() and len(region) == available:
                break
            box = (keys[region].min(axis=0), keys[region].max(axis=0))
            if prev_box is not None and all(
                np.array_equal(a, b) for a, b in zip(box, prev_box, strict=True)
            ):
                exact = True
            prev_box = box
            nb = neighbour_set(grid, owner, region, rule)
            if len(nb) == 0:
                break
            in_pos = sample_fixed(len(region), inlier_points, rng)
            nb_pos = sample_fixed(len(nb), neighbour_points, rng)
            inl_rows.append(region[in_pos].astype(np.int32))
            nb_rows.append(nb[nb_pos].astype(np.int32))
            targets.append(int(target))
            nb_target = gt[nb] == target
            if not nb_target.any() and in_target.all():
                break
            decay = 0.0 if exact else MISTAKE_DECAY * step
            flip_add = max(0.0, p_add - decay) if not exact else 0.0
            flip_remove = max(0.0, p_remove - decay) if not exact else 0.0
            add_dec = nb_target[nb_pos] ^ (rng.random(neighbour_points) < flip_add)
            rem_dec = ~in_target[in_pos] ^ (rng.random(inlier_points) < flip_remove)
            add_all = spread_decisions(xyz[nb], nb_pos, add_dec)
            rem_all = spread_decisions(xyz[region], in_pos, rem_dec)
            new_region = apply_step(region, nb, rem_all, add_all)
            # Inference's third termination rule: no growth for two consecutive steps.
            stalled = stalled + 1 if len(new_region) <= len(region) else 0
            if exact and (stalled >= 2 or np.array_equal(new_region, region)):
                break
            owner[region] = FREE
            owner[new_region] = _ACTIVE
            region = new_region
        owner[region] = regions
        regions += 1
    if not inl_rows:
        return Trajectories(
            np.empty((0, inlier_points), np.int32),
            np.empty((0, neighbour_points), np.int32),
            np.empty(0, np.int64),
            regions,
        )
    return Trajectories(
        np.stack(inl_rows), np.stack(nb_rows), np.asarray(targets, dtype=np.int64), regions
    )


def simulate_scene(
    scene: Scene,
    voxel_size: float,
    copies: int,
    rng: np.random.Generator,
    *,
    rotate: bool = True,
    inlier_points: int = DEFAULT_POINTS,
    neighbour_points: int = DEFAULT_POINTS,
    rules: tuple[StepRule, ...] = SIMULATION_RULES,
    step_cap: int = STEP_CAP,
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]]:
    """Yield, per augmented copy of `scene`, the normalized samples of its trajectories.

    Each item is (inliers (S,Ni,13) f32, neighbours (S,Nn,13) f32, remove (S,Ni) u8,
    add (S,Nn) u8, regions). Copy c uses flip/swap code c % 8 and, if `rotate`, a random
    rotation about z.
    """
    for copy in range(copies):
        angle = float(rng.uniform(0, 2 * np.pi)) if rotate else 0.0
        xyz = augment_xyz(scene.xyz, copy % 8, angle)
        features, vox = compute_features(xyz, scene.rgb, voxel_size)
        gt = scene.instances[vox.representative]
        traj = simulate_trajectories(
            vox.keys,
            features[:, :3].astype(np.float64),
            gt,
            rng,
            inlier_points=inlier_points,
            neighbour_points=neighbour_points,
            rules=rules,
            step_cap=step_cap,
        )
        if len(traj.target) == 0:
            yield (*empty_samples(inlier_points, neighbour_points), traj.regions)
            continue
        inl, nb = normalized_batch(features, traj.inlier_index, traj.neighbour_index)
        remove = gt[traj.inlier_index] != traj.target[:, None]
        add = gt[traj.neighbour_index] == traj.target[:, None]
        yield inl, nb, remove.astype(np.uint8), add.astype(np.uint8), traj.regions


def _scene_sources(args: argparse.Namespace) -> tuple[list[str], callable]:
    """Return the scene names to simulate and a function that loads one by name."""
    if args.dataset in SYNTHETIC_DATASETS:
        from model.data.synthetic import generate_scene

        kind, sensor = SYNTHETIC_DATASETS[args.dataset]
        base = {"train": 0, "val": 100_000, "all": 0}[args.split]
        seeds = [base + i for i in range(args.scenes)]
        tag = "" if sensor == "uniform" else f"-{sensor}"
        names = [f"{kind}{tag}-{args.scene_points}-seed{s}" for s in seeds]
        by_name = dict(zip(names, seeds, strict=True))
        return names, lambda name: generate_scene(
            kind, args.scene_points, seed=by_name[name], sensor=sensor
        )
    try:
        from model.data import datasets
    except ImportError as exc:
        raise SimulationError(
            f"unknown dataset {args.dataset!r}: the dataset loaders are not installed ({exc})"
        ) from exc
    if args.dataset not in datasets.DATASETS:
        raise SimulationError(
            f"unknown dataset {args.dataset!r}; choose one of: "
            f"{', '.join((*datasets.DATASETS, *SYNTHETIC_DATASETS))}"
        )
    data_dir = Path(args.data_dir) if args.data_dir else datasets.shared_data_dir(args.dataset)
    if args.names:
        names = [n.strip() for n in args.names.split(",") if n.strip()]
    elif args.split == "all":
        names = datasets.list_scenes(args.dataset, data_dir)
    else:
        names = list(datasets.SPLITS.get(args.dataset, {}).get(args.split, []))
        if not names:
            raise SimulationError(f"dataset {args.dataset!r} has no {args.split!r} split")
    if args.scenes:
        names = names[: args.scenes]
    return names, lambda name: datasets.load_scene(args.dataset, data_dir, name)


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Add the `regiontx simulate` options to `parser`."""
    parser.add_argument(
        "--dataset",
        required=True,
        help="dataset loader name or synthetic-room / synthetic-industrial (uniform "
        "coloured samples) / synthetic-room-laser / synthetic-industrial-laser (laser scans "
        "of the same layouts: no colour, shadows, density falling with range)",
    )
    parser.add_argument("--data-dir", help="dataset directory (default: ../shared/data/raw/...)")
    parser.add_argument("--split", choices=("train", "val", "all"), default="train")
    parser.add_argument("--names", help="comma-separated scene names (overrides --split)")
    parser.add_argument(
        "--scenes",
        type=int,
        default=0,
        help="number of scenes (synthetic: how many to generate; else a cap)",
    )
    parser.add_argument(
        "--scene-points",
        type=int,
        default=100_000,
        help="points per generated scene (synthetic datasets)",
    )
    parser.add_argument("--out", required=True, help="output directory for shards + meta.json")
    parser.add_argument("--append", action="store_true", help="add shards to an existing dir")
    parser.add_argument(
        "--augment", type=int, default=8, help="augmented copies per scene (flip/swap code c %% 8)"
    )
    parser.add_argument(
        "--rotate",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="random rotation about z per copy",
    )
    parser.add_argument(
        "--voxel-size",
        type=float,
        default=DEFAULT_VOXEL,
        help="working voxel size in metres (rooms 0.1; tabletops ~0.025)",
    )
    parser.add_argument(
        "--points", type=int, default=DEFAULT_POINTS, help="inlier and neighbour set size"
    )
    parser.add_argument("--step-cap", type=int, default=STEP_CAP)
    parser.add_argument(
        "--policy",
        choices=("ground-truth", "region-transformer", "lrgnet"),
        default="ground-truth",
        help="who decides the trajectories: noisy ground truth (spec section 4) or a trained "
        "network growing with the batched loop, its states labelled from ground truth",
    )
    parser.add_argument("--weights", help="network weights for --policy (default: shipped)")
    parser.add_argument("--device", default="cpu", help="device of the --policy network")
    parser.add_argument(
        "--units",
        choices=("auto", "none", "region-growing", "smoothness", "fpfh"),
        default="auto",
        help="surface units the --policy network's growth votes over, as in inference "
        "(auto: region-growing segments)",
    )
    parser.add_argument(
        "--unit-option",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="option of the unit method, as inference's --option unit.NAME=VALUE (repeatable)",
    )
    parser.add_argument(
        "--grow-option",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="growth option of the --policy network, as inference's --option NAME=VALUE, "
        "e.g. unit_seeds=true (repeatable)",
    )
    parser.add_argument(
        "--no-colour",
        action="store_true",
        help="drop the scans' colour before simulating, as a laser scan without RGB arrives "
        "(a --policy network then grows on geometry only)",
    )
    parser.add_argument("--shard-samples", type=int, default=SHARD_SAMPLES)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _pair_options(flag: str, pairs: list[str]) -> dict[str, str]:
    """Return the `flag` NAME=VALUE pairs as a dict; SimulationError if malformed."""
    options = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or not name.strip() or not value.strip():
            raise SimulationError(f"{flag} must look like NAME=VALUE, got {pair!r}")
        options[name.strip()] = value.strip()
    return options


def _grow_options(pairs: list[str]) -> dict[str, str]:
    """Return the --grow-option pairs as a dict; SimulationError for a malformed pair or a
    name that is not a growth option (or that simulate sets itself)."""
    from model.growth.options import method_options

    options = _pair_options("--grow-option", pairs)
    # Recording runs the prepare and grow steps of the batched loop (in tiles where inference
    # would): options simulate sets itself, and those of the post rules or of a run (threads),
    # would be accepted and then do nothing.
    learned = method_options("region-transformer")
    allowed = {o.name for o in learned.options if o.stage in ("prepare", "seed", "grow")} - {
        "units",
        "reference",
        "local_search",
        "step_cap",
        "unit_votes",
    }
    allowed.add("tile_extent")
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise SimulationError(
            f"--grow-option: unknown growth option(s) {', '.join(unknown)}; "
            f"known: {', '.join(sorted(allowed))}"
        )
    return options


@dataclass
class _Recorder:
    """Who decides a simulate run's trajectories (`policy_name`; `network` is None for noisy
    ground truth, else (policy, weights metadata, weights path)) and the options it grows with."""

    policy_name: str
    network: tuple[object, dict, str] | None
    unit_options: dict[str, str]
    grow_options: dict[str, str]


def _check_sizes(args: argparse.Namespace) -> None:
    """Raise a SimulationError for a count or voxel size that cannot be used."""
    for name in ("augment", "points", "step_cap", "shard_samples"):
        if getattr(args, name) < 1:
            raise SimulationError(f"--{name.replace('_', '-')} must be at least 1")
    if not args.voxel_size > 0:
        raise SimulationError("--voxel-size must be a positive number of metres")


def _recorder(args: argparse.Namespace) -> _Recorder:
    """Return the run's recorder: its policy, the loaded `--policy` network if any, and its
    unit and growth options; a SimulationError for options the policy cannot use."""
    policy_name = getattr(args, "policy", "ground-truth")
    unit_options = _pair_options("--unit-option", getattr(args, "unit_option", []))
    if unit_options and (policy_name == "ground-truth" or args.units == "none"):
        raise SimulationError("--unit-option needs a --policy network growing with --units")
    grow_options = _grow_options(getattr(args, "grow_option", []))
    if grow_options and policy_name == "ground-truth":
        raise SimulationError("--grow-option needs a --policy network")
    network = None if policy_name == "ground-truth" else _network_policy(args, policy_name)
    return _Recorder(policy_name, network, unit_options, grow_options)


def _shard_settings(args: argparse.Namespace, recorder: _Recorder) -> dict:
    """Return the recording settings a new shard directory's meta.json starts with."""
    settings = {"step_cap": args.step_cap, "decision_spread": "nearest sampled point"}
    if recorder.network is None:
        settings |= {
            "mistake_probabilities": list(MISTAKE_PROBABILITIES),
            "mistake_decay": MISTAKE_DECAY,
            "step_rules": [r.describe() for r in SIMULATION_RULES],
        }
    else:
        settings["growth"] = "batched loop, default options of the learned methods"
    return settings


def _source_description(args: argparse.Namespace, names: list[str], recorder: _Recorder) -> dict:
    """Return the meta.json record of this run's source: dataset, scenes, augmentation, policy
    and, for a network policy, its weights, units and options."""
    network = recorder.network
    return {
        "dataset": args.dataset,
        "scenes": names,
        "voxel_size": args.voxel_size,
        "augment": args.augment,
        "rotate": bool(args.rotate),
        "seed": args.seed,
        "colour": not getattr(args, "no_colour", False),
        "policy": recorder.policy_name,
        **(
            {
                "weights": network[2],
                "units": args.units,
                "unit_options": recorder.unit_options,
                **({"grow_options": recorder.grow_options} if recorder.grow_options else {}),
            }
            if network
            else {}
        ),
    }


def _scene_copies(
    args: argparse.Namespace, scene: Scene, rng: np.random.Generator, recorder: _Recorder
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]]:
    """Return the iterator of `scene`'s augmented copies' samples (in `simulate_scene`'s
    layout), recorded by noisy ground truth or by the `--policy` network."""
    if recorder.network is None:
        return simulate_scene(
            scene,
            args.voxel_size,
            args.augment,
            rng,
            rotate=args.rotate,
            inlier_points=args.points,
            neighbour_points=args.points,
            step_cap=args.step_cap,
        )
    from model.training.onpolicy import onpolicy_scene

    return onpolicy_scene(
        scene,
        args.voxel_size,
        args.augment,
        rng,
        recorder.network[0],
        recorder.network[1],
        rotate=args.rotate,
        options={
            **recorder.grow_options,
            "step_cap": args.step_cap,
            "units": args.units,
            **{UNIT_OPTION_PREFIX + k: v for k, v in recorder.unit_options.items()},
        },
    )


def run(args: argparse.Namespace) -> dict:
    """Simulate the scenes the arguments name into shards; returns the final metadata."""
    _check_sizes(args)
    names, load = _scene_sources(args)
    if not names:
        raise SimulationError(f"no scenes selected from {args.dataset!r}")
    recorder = _recorder(args)
    writer = ShardWriter(
        Path(args.out),
        args.points,
        args.points,
        args.voxel_size,
        _shard_settings(args, recorder),
        shard_samples=args.shard_samples,
        seed=args.seed,
        append=args.append,
    )
    writer.start_source(_source_description(args, names, recorder))
    from tqdm import tqdm

    started = time.perf_counter()
    bar = tqdm(
        total=len(names) * args.augment, disable=args.no_progress, unit="copy", file=sys.stderr
    )
    for i, name in enumerate(names):
        scene = load(name)
        if getattr(args, "no_colour", False):
            scene = replace(scene, rgb=None)
        rng = np.random.default_rng([args.seed, i, len(writer.meta["sources"])])
        for inl, nb, remove, add, _regions in _scene_copies(args, scene, rng, recorder):
            if len(inl):
                writer.add(inl, nb, remove, add)
            bar.update(1)
            bar.set_postfix(scene=name, samples=writer.meta["sources"][-1]["samples"])
    bar.close()
    writer.meta["sources"][-1]["seconds"] = round(time.perf_counter() - started, 1)
    writer.close()
    return writer.meta


def _network_policy(args: argparse.Namespace, arch: str) -> tuple[object, dict, str]:
    """Return (policy, weights metadata, weights path) of the `--policy` network; a
    SimulationError when its set sizes differ from `--points`."""
    from model.growth.grow import DEFAULT_CPU_THREADS, growth_config, learned_options
    from model.nn.network import DEFAULT_WEIGHTS
    from model.training.onpolicy import MIN_REGION_POINTS, load_network_policy

    path = str(args.weights or DEFAULT_WEIGHTS[arch])
    policy, meta = load_network_policy(arch, path, args.device)
    if not str(args.device).startswith("cuda"):
        import torch

        torch.set_num_threads(DEFAULT_CPU_THREADS)  # as the learned methods run on CPU
    opts = learned_options(arch, {})
    config = growth_config(meta, meta["network_config"], opts, False, MIN_REGION_POINTS)
    sizes = {config.inlier_points, config.neighbour_points}
    if sizes != {args.points}:
        raise SimulationError(
            f"{path} takes sets of {sorted(sizes)} points; pass --points to match it"
        )
    return policy, meta, path


def main(args: argparse.Namespace) -> int:
    """Run `regiontx simulate`; returns the exit code (2 on bad input)."""
    try:
        meta = run(args)
    except (ValueError, FileNotFoundError, OSError) as exc:
        print(f"regiontx simulate: {exc}", file=sys.stderr)
        return 2
    src = meta["sources"][-1]
    print(
        f"wrote {src['samples']} samples from {len(src['scenes'])} scenes to {args.out} "
        f"({meta['samples']} in total, {meta['shards']} shards)"
    )
    return 0
