"""The region-growing networks: Region-Transformer and the LRGNet baseline, and their weights.

Both map an inlier set `(B, Ni, 13)` and a neighbour set `(B, Nn, 13)` of region-normalized
13-D features (model.geometry.features.FEATURE_NAMES) to per-inlier remove logits `(B, Ni)` and
per-neighbour add logits `(B, Nn)`. Positions for kNN and positional encoding are the first
three feature columns. Any Ni, Nn >= 1 is accepted; the set sizes a network was trained
with travel in its weights file's meta.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from model.nn.layers import BlockStack, knn_graph, pointwise_mlp, relative_positions

FEATURES = 13
FORMAT_VERSION = 1
ARCHS = ("region-transformer", "lrgnet")
WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
DEFAULT_WEIGHTS: dict[str, Path] = {arch: WEIGHTS_DIR / f"{arch}.pt" for arch in ARCHS}
# Files trained with every sample's colour dropped (`regiontx train --colour-dropout 1`),
# used by default for clouds without colour when they are shipped.
GEOMETRY_WEIGHTS: dict[str, Path] = {arch: WEIGHTS_DIR / f"{arch}-geometry.pt" for arch in ARCHS}


class WeightsError(ValueError):
    """A weights file that cannot be used: missing, corrupt, another arch, config or version."""


@dataclass(frozen=True)
class NetConfig:
    """Widths of one network.

    Region-Transformer: b1 / b2 are the encoder Point Transformer blocks, b3 the decoder
    blocks, `head` the hidden width of the add/remove heads. LRGNet: b1 + b2 are its per-point
    MLP (b1's output is the per-point feature joined with the pooled code), b3 the head MLP.
    `inlier_points` / `neighbour_points` are the set sizes the config is meant to be fed.
    """

    b1: tuple[int, ...]
    b2: tuple[int, ...]
    b3: tuple[int, ...]
    k: int = 16
    share: int = 8
    head: int = 256
    inlier_points: int = 512
    neighbour_points: int = 512


CONFIGS: dict[str, NetConfig] = {
    # the widths of the paper (Fig. 1): ~23M parameters, a GPU network
    "paper": NetConfig(b1=(128, 128), b2=(128, 256, 512, 1024), b3=(512, 256, 128)),
    # a GPU burst size between paper and small
    "mid": NetConfig(
        b1=(64, 64),
        b2=(64, 128, 256),
        b3=(128, 64),
        head=128,
        inlier_points=256,
        neighbour_points=256,
    ),
    # the CPU default: ~0.3M parameters, fed 128 + 128 points
    "small": NetConfig(
        b1=(32, 32),
        b2=(32, 64, 128),
        b3=(64, 32),
        head=64,
        inlier_points=128,
        neighbour_points=128,
    ),
    # for tests and smoke runs
    "tiny": NetConfig(
        b1=(16,), b2=(16, 32), b3=(16,), share=4, head=16, inlier_points=64, neighbour_points=64
    ),
}

# The small widths with 8 attention neighbours instead of 16: the same parameters, half the
# (batch, points, k, channels) work of every attention layer (tried for speed and not shipped:
# model/weights/README.md, "Tried and not kept").
CONFIGS["small-k8"] = replace(CONFIGS["small"], k=8)

LRGNET_CONFIGS: dict[str, NetConfig] = {
    # LRGNet's own widths: MLP (64, 64 | 64, 128, 512), heads 1088-256-128
    "paper": NetConfig(b1=(64, 64), b2=(64, 128, 512), b3=(256, 128), head=0),
    "small": NetConfig(
        b1=(32, 32),
        b2=(32, 64, 256),
        b3=(128, 64),
        head=0,
        inlier_points=128,
        neighbour_points=128,
    ),
    "tiny": NetConfig(
        b1=(16,), b2=(16, 32), b3=(16,), head=0, inlier_points=64, neighbour_points=64
    ),
}

ARCH_CONFIGS: dict[str, dict[str, NetConfig]] = {
    "region-transformer": CONFIGS,
    "lrgnet": LRGNET_CONFIGS,
}
DEFAULT_CONFIG: dict[str, str] = {"region-transformer": "small", "lrgnet": "paper"}


def _check_inputs(inliers: Tensor, neighbours: Tensor) -> None:
    for name, t in (("inliers", inliers), ("neighbours", neighbours)):
        if t.dim() != 3 or t.shape[-1] != FEATURES or t.shape[1] < 1:
            raise ValueError(f"{name} must be (B, N>=1, {FEATURES}), got {tuple(t.shape)}")
    if inliers.shape[0] != neighbours.shape[0]:
        raise ValueError(f"batch sizes differ: {inliers.shape[0]} vs {neighbours.shape[0]}")


def _head(in_channels: int, hidden: tuple[int, ...]) -> nn.Sequential:
    """Per-point Linear-BN-ReLU layers over `hidden` then Linear(->1): one logit per point."""
    mlp, width = pointwise_mlp(in_channels, hidden)
    return nn.Sequential(*mlp, nn.Linear(width, 1))


class _TransformerBranch(nn.Module):
    """One set's encoder (B1, B2) and decoder (B3) with its own kNN graph."""

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.k = cfg.k
        self.b1 = BlockStack(FEATURES, cfg.b1, cfg.share)
        self.b2 = BlockStack(self.b1.out_channels, cfg.b2, cfg.share)
        self.b3 = BlockStack(self.b1.out_channels + 2 * self.b2.out_channels, cfg.b3, cfg.share)
        self.head = _head(self.b3.out_channels, (cfg.head,))

    def encode(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Return (B1 features, pooled B2 code, kNN indices, relative positions)."""
        pos = x[..., :3]
        idx = knn_graph(pos, self.k)
        rel = relative_positions(pos, idx)
        f1 = self.b1(x, idx, rel)
        return f1, self.b2(f1, idx, rel).mean(dim=1), idx, rel

    def decode(self, f1: Tensor, code: Tensor, idx: Tensor, rel: Tensor) -> Tensor:
        """Return `(B, N)` logits from B1 features joined with the broadcast bottleneck."""
        joined = torch.cat((f1, code.unsqueeze(1).expand(-1, f1.shape[1], -1)), dim=-1)
        return self.head(self.b3(joined, idx, rel)).squeeze(-1)


class RegionTransformer(nn.Module):
    """Region-Transformer (paper Fig. 1): two unshared Point Transformer branches."""

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.inlier_branch = _TransformerBranch(cfg)
        self.neighbour_branch = _TransformerBranch(cfg)

    def forward(self, inliers: Tensor, neighbours: Tensor) -> tuple[Tensor, Tensor]:
        """Return (remove_logits (B, Ni), add_logits (B, Nn))."""
        _check_inputs(inliers, neighbours)
        f_in, code_in, idx_in, rel_in = self.inlier_branch.encode(inliers)
        f_nb, code_nb, idx_nb, rel_nb = self.neighbour_branch.encode(neighbours)
        code = torch.cat((code_in, code_nb), dim=-1)
        remove = self.inlier_branch.decode(f_in, code, idx_in, rel_in)
        add = self.neighbour_branch.decode(f_nb, code, idx_nb, rel_nb)
        return remove, add


class _MlpBranch(nn.Module):
    """One LRGNet set branch: per-point MLP, max-pool, head on [point feature, code]."""

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.early, early_width = pointwise_mlp(FEATURES, cfg.b1)
        self.late, late_width = pointwise_mlp(early_width, cfg.b2)
        self.head = _head(early_width + 2 * late_width, cfg.b3)

    def encode(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Return (early per-point features, max-pooled code)."""
        early = self.early(x)
        return early, self.late(early).amax(dim=1)

    def decode(self, early: Tensor, code: Tensor) -> Tensor:
        """Return `(B, N)` logits."""
        joined = torch.cat((early, code.unsqueeze(1).expand(-1, early.shape[1], -1)), dim=-1)
        return self.head(joined).squeeze(-1)


class LrgNet(nn.Module):
    """LRGNet's network (Chen et al. 2021): per-point MLPs, max-pool, concat, per-point heads.

    One logit per point instead of LRGNet's two-way softmax (equivalent, and the same
    outputs as RegionTransformer).
    """

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.inlier_branch = _MlpBranch(cfg)
        self.neighbour_branch = _MlpBranch(cfg)

    def forward(self, inliers: Tensor, neighbours: Tensor) -> tuple[Tensor, Tensor]:
        """Return (remove_logits (B, Ni), add_logits (B, Nn))."""
        _check_inputs(inliers, neighbours)
        e_in, code_in = self.inlier_branch.encode(inliers)
        e_nb, code_nb = self.neighbour_branch.encode(neighbours)
        code = torch.cat((code_in, code_nb), dim=-1)
        return self.inlier_branch.decode(e_in, code), self.neighbour_branch.decode(e_nb, code)


def config_for(arch: str, config: str) -> NetConfig:
    """Return the named NetConfig of `arch`; ValueError listing the choices otherwise."""
    if arch not in ARCH_CONFIGS:
        raise ValueError(f"unknown arch {arch!r}; choose one of: {', '.join(ARCHS)}")
    table = ARCH_CONFIGS[arch]
    if config not in table:
        raise ValueError(f"unknown {arch} config {config!r}; choose one of: {', '.join(table)}")
    return table[config]


def _build(arch: str, cfg: NetConfig) -> nn.Module:
    return RegionTransformer(cfg) if arch == "region-transformer" else LrgNet(cfg)


def build_network(arch: str, config: str) -> nn.Module:
    """Return a freshly initialised network of `arch` with the widths of config `config`."""
    return _build(arch, config_for(arch, config))


def parameter_count(net: nn.Module) -> int:
    """Return the number of trainable parameters of `net`."""
    return sum(p.numel() for p in net.parameters() if p.requires_grad)


def _config_dict(cfg: NetConfig) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cfg).items()}


def _config_from_dict(data: dict[str, Any]) -> NetConfig:
    names = {f.name for f in fields(NetConfig)}
    return NetConfig(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k in names}
    )


def save_weights(path: str | Path, net: nn.Module, meta: dict[str, Any]) -> None:
    """Write `net`'s inference weights (float32 state dict) and meta to `path`.

    `meta` needs at least `config` (the config name); format_version, arch and the config's
    widths are filled in here. Writes to a temporary file first, so a crash never leaves a
    half-written weights file.
    """
    if not isinstance(net, RegionTransformer | LrgNet):
        raise TypeError(f"not a regiontx network: {type(net).__name__}")
    arch = "region-transformer" if isinstance(net, RegionTransformer) else "lrgnet"
    # plain JSON types only, so the file loads with torch.load(weights_only=True)
    full_meta = {
        **json.loads(json.dumps(meta, default=str)),
        "format_version": FORMAT_VERSION,
        "arch": arch,
        "net_config": _config_dict(net.cfg),
        "parameters": parameter_count(net),
    }
    state = {
        k: v.detach().cpu().float() if v.is_floating_point() else v.detach().cpu()
        for k, v in net.state_dict().items()
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"meta": full_meta, "state_dict": state}, tmp)
    tmp.replace(path)


def load_weights(
    path: str | Path, device: str | torch.device = "cpu", arch: str | None = None
) -> tuple[nn.Module, dict[str, Any]]:
    """Return (network in eval mode on `device`, meta) read from a weights file.

    Raises WeightsError with a plain message for a missing or unreadable file, another
    format version, an arch other than `arch` (when given), or stored widths that no longer
    match the config of the same name.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"weights file not found: {path}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a non-torch or truncated file
        raise WeightsError(f"{path} is not a regiontx weights file ({exc})") from None
    if not isinstance(blob, dict) or "meta" not in blob or "state_dict" not in blob:
        raise WeightsError(f"{path} is not a regiontx weights file (no meta/state_dict)")
    meta = blob["meta"]
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise WeightsError(
            f"{path} has weights format version {version}, this regiontx reads version "
            f"{FORMAT_VERSION}; retrain or use a matching release"
        )
    stored_arch = meta.get("arch")
    if stored_arch not in ARCHS:
        raise WeightsError(f"{path} holds an unknown arch {stored_arch!r}")
    if arch is not None and stored_arch != arch:
        raise WeightsError(f"{path} holds {stored_arch} weights, expected {arch}")
    try:
        cfg = _config_from_dict(meta["net_config"])
    except (KeyError, TypeError) as exc:
        raise WeightsError(f"{path} has no valid network config ({exc})") from None
    named = ARCH_CONFIGS[stored_arch].get(meta.get("config", ""))
    if named is not None and named != cfg:
        raise WeightsError(
            f"{path} was trained with {stored_arch} config {meta['config']!r} widths that "
            f"differ from this version's {meta['config']!r}; retrain or use a matching release"
        )
    net = _build(stored_arch, cfg)
    try:
        net.load_state_dict(blob["state_dict"])
    except RuntimeError as exc:
        raise WeightsError(f"{path} does not match the {stored_arch} network: {exc}") from None
    return net.to(resolve_device(device)).eval(), meta


# (resolved path, size, mtime_ns, device, arch) -> loaded network and meta, per process.
_LOADED: dict[tuple[str, int, int, str, str | None], tuple[nn.Module, dict[str, Any]]] = {}


def load_weights_cached(
    path: str | Path, device: str | torch.device = "cpu", arch: str | None = None
) -> tuple[nn.Module, dict[str, Any]]:
    """Return `load_weights(path, device, arch)`, reading each file once per process.

    A worker process runs many jobs with the same weights; this keeps the network in memory
    between them. The key includes the file's size and modification time, so a retrained
    file is loaded afresh. The network is shared: callers must only run inference with it.
    """
    resolved = Path(path).resolve()
    try:
        stat = resolved.stat()
    except OSError:
        return load_weights(path, device, arch)  # load_weights words the error
    key = (str(resolved), stat.st_size, stat.st_mtime_ns, str(resolve_device(device)), arch)
    if key not in _LOADED:
        for old in [k for k in _LOADED if k[0] == key[0]]:
            del _LOADED[old]  # an older version of the same file
        _LOADED[key] = load_weights(resolved, device, arch)
    net, meta = _LOADED[key]
    return net, dict(meta)


def resolve_device(name: str | torch.device) -> torch.device:
    """Return the torch device for "auto" (CUDA when available), "cpu" or "cuda[:i]"."""
    if isinstance(name, torch.device):
        return name
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError("device 'cuda' was asked for but no CUDA GPU is available")
        return torch.device(name)
    raise ValueError(f"unknown device {name!r}; use auto, cpu or cuda")
