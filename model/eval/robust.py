"""The robustness suite: every method on every real labelled scan under the variants a user's
scans come in (no colour, grey intensity, georeferenced offsets, rotation, density, noise,
units), plus generated rooms and halls (and laser-scanned halls) with seeds never used in
training.

`regiontx eval --suite robust --method M` runs it (`model/eval/evaluate.py`). One row per
(source, scan, variant, seed); `summarize` reports each variant family and each source with
the mean, the standard error over scans (seeds averaged first) and the number of scans.
Translated variants also report how far their labels agree with the untranslated run of the
same scan and seed (ARI between the two label sets, and whether they are identical).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model.data.datasets import SPLITS, list_scenes, load_scene, shared_data_dir
from model.data.scene import Scene
from model.eval.metrics import evaluate

UTM_OFFSET = np.array([500_000.0, 5_200_000.0, 300.0])
ECEF_OFFSET = np.array([4_201_234.567, 1_012_345.678, 4_765_432.109])
NOISE_SIGMA_M = 0.005
LOW_DENSITY = 0.25
HIGH_DENSITY_COPIES = 4
HIGH_DENSITY_JITTER_M = 0.002
# Generated scenes: seeds far from the ones simulation and training use (0..99).
GENERATED_SEEDS = (9001, 9002)
LASER_SEEDS = (9003, 9004)  # laser-scanned halls (`generate_scene(..., sensor="laser")`)
GENERATED_POINTS = {"room": 100_000, "industrial": 200_000}
# Generated scenes are stored on a grid of 2^-16 m (15 um), as a fixed-point scan file stores
# its points. A float32 coordinate within 1.6 cm of zero has bits below the 2^-30 m that
# float64 keeps next to a 5,000,000 m offset, so without the grid the translated variants
# would not be the same cloud; on it both offsets are added exactly.
GENERATED_GRID_M = 2.0**-16


class SuiteError(ValueError):
    """Raised for a suite request that cannot run (unknown variant or source, no scans)."""


# --- variants: (scene, rng) -> scene --------------------------------------------------------


def _with(scene: Scene, **changes: Any) -> Scene:
    fields = {"name": scene.name, "xyz": scene.xyz, "rgb": scene.rgb}
    fields |= {"instances": scene.instances} | changes
    return Scene(**fields)


def _grey(rgb: np.ndarray | None) -> np.ndarray | None:
    if rgb is None:
        return None
    luma = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    return np.repeat(np.clip(np.round(luma), 0, 255).astype(np.uint8)[:, None], 3, axis=1)


def _rotated(scene: Scene, rng: np.random.Generator) -> Scene:
    angle = rng.uniform(0.0, 2.0 * np.pi)
    c, s = np.cos(angle), np.sin(angle)
    centre = scene.xyz.mean(axis=0)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return _with(scene, xyz=(scene.xyz - centre) @ rot.T + centre)


def _subsampled(scene: Scene, rng: np.random.Generator) -> Scene:
    keep = np.sort(
        rng.choice(len(scene), size=max(1, int(len(scene) * LOW_DENSITY)), replace=False)
    )
    rgb = None if scene.rgb is None else scene.rgb[keep]
    return _with(scene, xyz=scene.xyz[keep], rgb=rgb, instances=scene.instances[keep])


def _densified(scene: Scene, rng: np.random.Generator) -> Scene:
    copies = HIGH_DENSITY_COPIES
    xyz = np.repeat(scene.xyz, copies, axis=0)
    jitter = rng.normal(0.0, HIGH_DENSITY_JITTER_M, size=xyz.shape)
    jitter[::copies] = 0.0  # the measured points themselves stay where they were
    rgb = None if scene.rgb is None else np.repeat(scene.rgb, copies, axis=0)
    return _with(scene, xyz=xyz + jitter, rgb=rgb, instances=np.repeat(scene.instances, copies))


def _noisy(scene: Scene, rng: np.random.Generator) -> Scene:
    return _with(scene, xyz=scene.xyz + rng.normal(0.0, NOISE_SIGMA_M, size=scene.xyz.shape))


VariantFn = Callable[[Scene, np.random.Generator], Scene]


@dataclass(frozen=True)
class Variant:
    """One way a scan can come in: `apply` makes it from the scan as it is; `translated`
    variants are compared label for label with the untranslated run; `full_resolution_only`
    variants run only on sources whose scans are not subsamples."""

    name: str
    apply: VariantFn
    description: str
    translated: bool = False
    full_resolution_only: bool = False


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("as-is", lambda s, r: s, "the scan as stored"),
        Variant("no-colour", lambda s, r: _with(s, rgb=None), "colour removed (xyz only)"),
        Variant("grey", lambda s, r: _with(s, rgb=_grey(s.rgb)), "colour replaced by grey"),
        Variant(
            "utm",
            lambda s, r: _with(s, xyz=s.xyz + UTM_OFFSET),
            "moved by a UTM offset (500000, 5200000, 300) m",
            translated=True,
        ),
        Variant(
            "ecef",
            lambda s, r: _with(s, xyz=s.xyz + ECEF_OFFSET),
            "moved by an ECEF offset (4201234.567, 1012345.678, 4765432.109) m",
            translated=True,
        ),
        Variant("rotated", _rotated, "rotated about the vertical by a random angle"),
        Variant("density-0.25", _subsampled, "a random quarter of the points"),
        Variant(
            "density-4",
            _densified,
            "four points for every point (three jittered by 2 mm)",
            full_resolution_only=True,
        ),
        Variant("noise-5mm", _noisy, "5 mm Gaussian noise on every coordinate"),
        Variant("mm-units", lambda s, r: _with(s, xyz=s.xyz * 1000.0), "coordinates in mm"),
    )
}


# --- sources: where the scans come from -------------------------------------------------------


@dataclass(frozen=True)
class Source:
    """A family of labelled scans: a dataset folder, or generated scenes of one kind."""

    name: str
    dataset: str  # a model.data.datasets name, or "generated"
    folder: str | None = None  # under ../shared/data/raw; None: the dataset's own folder
    kind: str | None = None  # generated scenes: "room" | "industrial"
    full_resolution: bool = True
    sensor: str = "uniform"  # generated scenes: "uniform" | "laser"
    seeds: tuple[int, ...] = GENERATED_SEEDS  # generated scenes

    def directory(self) -> Path:
        """Return the folder of this source's scans (generated sources have none)."""
        if self.folder is None:
            return shared_data_dir(self.dataset)
        return shared_data_dir(self.dataset).parents[2] / self.folder

    def scans(self, split: str = "all") -> list[str]:
        """Return the names of this source's scans ([] when its folder is absent); `split`
        "train"/"val" keeps the scans of that side of `model.data.datasets.SPLITS` (generated
        scenes, never trained on, are always kept)."""
        if self.dataset == "generated":
            tag = "" if self.sensor == "uniform" else f"-{self.sensor}"
            return [f"{self.kind}{tag}-{seed}" for seed in self.seeds]
        folder = self.directory()
        names = list_scenes(self.dataset, folder) if folder.is_dir() else []
        if split != "all":
            side = set(SPLITS.get(self.dataset, {}).get(split, []))
            names = [n for n in names if n in side]
        return names

    def load(self, name: str) -> Scene:
        """Return scan `name` of this source."""
        if self.dataset == "generated":
            from model.data.synthetic import generate_scene

            seed = int(name.rsplit("-", 1)[1])
            kind = str(self.kind)
            scene = generate_scene(kind, GENERATED_POINTS[kind], seed, sensor=self.sensor)
            return _with(scene, xyz=on_scan_grid(scene.xyz))
        return load_scene(self.dataset, self.directory(), name)


def on_scan_grid(xyz: np.ndarray) -> np.ndarray:
    """Return float64 `xyz` rounded to the GENERATED_GRID_M grid: values a float32 file
    holds exactly (below 256 m) and that the suite's offsets keep exactly."""
    return np.round(np.asarray(xyz, dtype=np.float64) / GENERATED_GRID_M) * GENERATED_GRID_M


SOURCES: dict[str, Source] = {
    s.name: s
    for s in (
        Source("scannet-50k", "scannet", full_resolution=False),
        Source(
            "scannet-full",
            "scannet",
            folder="open-mmlab__mmdetection3d/tests/data/scannet/scannet_train_instance_data",
        ),
        Source("scannet-raw", "scannet-raw"),
        Source("mosd", "mosd"),
        Source("generated-room", "generated", kind="room", full_resolution=False),
        Source("generated-hall", "generated", kind="industrial", full_resolution=False),
        Source(
            "generated-hall-laser",
            "generated",
            kind="industrial",
            full_resolution=False,
            sensor="laser",
            seeds=LASER_SEEDS,
        ),
    )
}


def pick(names: str | None, known: dict[str, Any], what: str) -> list[str]:
    """Return the comma-separated `names` (all of `known` when None); SuiteError if unknown."""
    if not names:
        return list(known)
    wanted = [n.strip() for n in names.split(",") if n.strip()]
    unknown = [n for n in wanted if n not in known]
    if unknown or not wanted:
        raise SuiteError(f"unknown {what}(s) {', '.join(unknown)}; choose from {', '.join(known)}")
    return wanted


# --- running and summarizing -------------------------------------------------------------------

Segmenter = Callable[[np.ndarray, np.ndarray | None, int], np.ndarray]


def run_suite(
    segment: Segmenter,
    sources: list[str],
    variants: list[str],
    seeds: list[int],
    max_scans: int | None = None,
    on_row: Callable[[dict[str, Any]], None] | None = None,
    split: str = "all",
) -> list[dict[str, Any]]:
    """Return one row per (source, scan, variant, seed): metrics of `segment(xyz, rgb, seed)`.

    Translated variants add `agreement` (ARI against the labels of the same scan and seed as
    it is) and `identical`. `split` picks scans as `Source.scans` does. Sources whose folder
    is absent are skipped; SuiteError when no scan is found at all.
    """
    rows: list[dict[str, Any]] = []
    for source_name in sources:
        source = SOURCES[source_name]
        names = source.scans(split)[: max_scans or None]
        for name in names:
            scene = source.load(name)
            for seed in seeds:
                rows += list(_scan_rows(segment, source, scene, variants, seed, on_row))
    if not rows:
        raise SuiteError("no scan found for the chosen sources (is ../shared/data there?)")
    return rows


def _scan_rows(
    segment: Segmenter,
    source: Source,
    scene: Scene,
    variants: list[str],
    seed: int,
    on_row: Callable[[dict[str, Any]], None] | None,
) -> Iterator[dict[str, Any]]:
    from sklearn.metrics import adjusted_rand_score

    base_labels: np.ndarray | None = None
    for index, variant_name in enumerate(VARIANTS):
        variant = VARIANTS[variant_name]
        needed = variant_name in variants or (variant_name == "as-is" and _needs_base(variants))
        if not needed or (variant.full_resolution_only and not source.full_resolution):
            continue
        rng = np.random.default_rng([seed, index, len(scene)])
        moved = variant.apply(scene, rng)
        row: dict[str, Any] = {
            "source": source.name,
            "scan": scene.name,
            "variant": variant_name,
            "seed": seed,
            "points": len(moved),
        }
        try:
            labels = segment(moved.xyz, moved.rgb, seed)
        except ValueError as err:  # the method refused the cloud: the user gets no labels
            labels = np.full(len(moved), -1, dtype=np.int32)
            row["error"] = str(err)
        if variant_name == "as-is":
            base_labels = labels
            if "as-is" not in variants:
                continue
        metrics = evaluate(labels, moved.instances)
        row |= {k: float(metrics[k]) for k in ("ari", "ami", "miou", "precision", "recall")}
        if variant.translated and base_labels is not None:
            row["agreement"] = float(adjusted_rand_score(base_labels, labels))
            row["identical"] = bool(np.array_equal(base_labels, labels))
        if on_row is not None:
            on_row(row)
        yield row


def _needs_base(variants: list[str]) -> bool:
    return any(VARIANTS[v].translated for v in variants)


def _mean_se(rows: list[dict[str, Any]], key: str) -> tuple[float, float, int]:
    """Return (mean, standard error over scans, scans) of `key`, seeds averaged per scan."""
    per_scan: dict[tuple[str, str], list[float]] = {}
    for row in rows:
        if key in row:
            per_scan.setdefault((row["source"], row["scan"]), []).append(float(row[key]))
    values = np.array([np.mean(v) for v in per_scan.values()])
    if len(values) == 0:
        return float("nan"), float("nan"), 0
    se = float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else float("nan")
    return float(values.mean()), se, len(values)


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Return {"variants": {name: stats}, "sources": {name: stats}, "mean": stats}.

    stats hold `ari`, `miou` (and `agreement`, `identical` for translated variants) as
    [mean, standard error over scans, scans], and `refused`: runs the method refused with an
    error (scored as no labels: every point -1). "mean" is the mean over the variant families.
    """

    def stats(subset: list[dict[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {k: list(_mean_se(subset, k)) for k in ("ari", "miou")}
        out["refused"] = sum("error" in r for r in subset)
        if any("agreement" in r for r in subset):
            out["agreement"] = list(_mean_se(subset, "agreement"))
            flags = [r["identical"] for r in subset if "identical" in r]
            out["identical"] = [int(sum(flags)), len(flags)]
        return out

    by_variant = {
        v: stats([r for r in rows if r["variant"] == v]) for v in _ordered(rows, "variant")
    }
    by_source = {s: stats([r for r in rows if r["source"] == s]) for s in _ordered(rows, "source")}
    families = [s for s in by_variant.values() if s["ari"][2]]
    mean = {k: float(np.mean([s[k][0] for s in families])) for k in ("ari", "miou")}
    return {"variants": by_variant, "sources": by_source, "mean": mean}


def _ordered(rows: list[dict[str, Any]], key: str) -> list[str]:
    return list(dict.fromkeys(r[key] for r in rows))


def format_summary(method: str, summary: dict[str, Any]) -> str:
    """Return the suite's summary as aligned text: one line per variant, then per source."""
    lines = [f"robustness suite: {method}", ""]

    def cell(values: list[float]) -> str:
        mean, se, _ = values
        return f"{mean:.3f}" + ("" if np.isnan(se) else f" ± {se:.3f}")

    header = f"{'family':<16}{'scans':>6}  {'ARI':>14}  {'mIoU':>14}  notes"
    for title, table in (("variant", summary["variants"]), ("source", summary["sources"])):
        lines += [header.replace("family", title, 1), "-" * len(header)]
        for name, stats in table.items():
            extra = f"{stats['refused']} refused  " if stats["refused"] else ""
            if "agreement" in stats:
                same, total = stats["identical"]
                extra += f"{cell(stats['agreement'])} ({same}/{total} identical)"
            lines.append(
                f"{name:<16}{stats['ari'][2]:>6}  {cell(stats['ari']):>14}  "
                f"{cell(stats['miou']):>14}  {extra}"
            )
        lines.append("")
    lines.append(f"mean over variant families: ARI {summary['mean']['ari']:.3f}, "
                 f"mIoU {summary['mean']['miou']:.3f}")  # fmt: skip
    return "\n".join(lines)
