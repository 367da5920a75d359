"""Tests of model.nn.network and model.nn.layers: shapes, attention, equivariance, weights files."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from model.nn.layers import PointTransformerLayer, knn_graph, relative_positions
from model.nn.network import (
    CONFIGS,
    DEFAULT_WEIGHTS,
    LrgNet,
    NetConfig,
    RegionTransformer,
    WeightsError,
    build_network,
    load_weights,
    parameter_count,
    resolve_device,
    save_weights,
)

torch.set_num_threads(1)


def _sets(b: int = 2, ni: int = 40, nn_: int = 24, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, ni, 13, generator=g), torch.randn(b, nn_, 13, generator=g)


@pytest.mark.parametrize("arch", ["region-transformer", "lrgnet"])
def test_output_shapes_for_any_set_sizes(arch: str) -> None:
    net = build_network(arch, "tiny").eval()
    for ni, nn_ in [(40, 24), (1, 5), (9, 1), (64, 64)]:
        inliers, neighbours = _sets(3, ni, nn_)
        remove, add = net(inliers, neighbours)
        assert remove.shape == (3, ni)
        assert add.shape == (3, nn_)
        assert torch.isfinite(remove).all() and torch.isfinite(add).all()


def test_bad_input_shape_is_a_clear_value_error() -> None:
    net = build_network("region-transformer", "tiny")
    with pytest.raises(ValueError, match="inliers must be"):
        net(torch.randn(2, 10, 12), torch.randn(2, 10, 13))
    with pytest.raises(ValueError, match="batch sizes differ"):
        net(torch.randn(2, 10, 13), torch.randn(3, 10, 13))


def test_knn_includes_self_and_is_geometric() -> None:
    pos = torch.randn(2, 30, 3)
    idx = knn_graph(pos, 16)
    assert idx.shape == (2, 30, 16)
    assert (idx[..., 0] == torch.arange(30)).all()
    brute = torch.cdist(pos, pos).argsort(dim=-1)[..., :16]
    assert torch.equal(idx.sort(dim=-1).values, brute.sort(dim=-1).values)
    assert knn_graph(pos[:, :5], 16).shape == (2, 5, 16)  # fewer points than k


def test_attention_weights_sum_to_one_over_neighbours() -> None:
    layer = PointTransformerLayer(13, 32, share=8).eval()
    x = torch.randn(2, 50, 13)
    idx = knn_graph(x[..., :3], 16)
    y, w = layer(x, idx, relative_positions(x[..., :3], idx), return_weights=True)
    assert y.shape == (2, 50, 32)
    assert w.shape == (2, 50, 16, 4)
    torch.testing.assert_close(w.sum(dim=2), torch.ones(2, 50, 4))
    assert (w >= 0).all()


def test_knn_is_computed_once_per_branch_on_xyz(monkeypatch: pytest.MonkeyPatch) -> None:
    import model.nn.network as network

    calls: list[torch.Tensor] = []

    def counting_knn(pos: torch.Tensor, k: int) -> torch.Tensor:
        calls.append(pos)
        return knn_graph(pos, k)

    monkeypatch.setattr(network, "knn_graph", counting_knn)
    net = build_network("region-transformer", "tiny")
    inliers, neighbours = _sets()
    net(inliers, neighbours)
    assert len(calls) == 2  # one graph per branch, shared by B1, B2 and B3
    assert torch.equal(calls[0], inliers[..., :3])
    assert torch.equal(calls[1], neighbours[..., :3])


@pytest.mark.parametrize("arch", ["region-transformer", "lrgnet"])
def test_per_point_outputs_are_permutation_equivariant(arch: str) -> None:
    torch.manual_seed(0)
    net = build_network(arch, "tiny")
    net.train()  # populate BN running statistics with something other than the defaults
    with torch.no_grad():
        net(*_sets(4, 40, 24, seed=1))
    net.eval()
    inliers, neighbours = _sets(2, 40, 24)
    p_in, p_nb = torch.randperm(40), torch.randperm(24)
    with torch.no_grad():
        remove, add = net(inliers, neighbours)
        remove_p, add_p = net(inliers[:, p_in], neighbours[:, p_nb])
    torch.testing.assert_close(remove_p, remove[:, p_in], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(add_p, add[:, p_nb], atol=1e-5, rtol=1e-4)
    # and the inlier outputs depend on the neighbours (the bottleneck joins the branches)
    with torch.no_grad():
        remove_other, _ = net(inliers, neighbours * 3)
    assert not torch.allclose(remove_other, remove)


def test_paper_config_has_the_papers_widths_and_size() -> None:
    cfg = CONFIGS["paper"]
    assert (cfg.b1, cfg.b2, cfg.b3, cfg.k) == (
        (128, 128),
        (128, 256, 512, 1024),
        (512, 256, 128),
        16,
    )
    n = parameter_count(RegionTransformer(cfg))
    assert 1e7 < n < 5e7  # ~22.8M
    small = parameter_count(build_network("region-transformer", "small"))
    assert 1e5 < small < 1e6


def test_lrgnet_paper_config_matches_lrgnet_layout() -> None:
    net = build_network("lrgnet", "paper")
    assert isinstance(net, LrgNet)
    first_head = net.inlier_branch.head[0]
    assert first_head.in_features == 1088  # 64 per-point + 2 x 512 pooled
    assert 5e5 < parameter_count(net) < 1.5e6


def test_gradients_reach_every_parameter() -> None:
    net = build_network("region-transformer", "tiny")
    remove, add = net(*_sets())
    (remove.mean() + add.mean()).backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None]
    assert not missing


@pytest.mark.parametrize("arch", ["region-transformer", "lrgnet"])
def test_weights_round_trip(tmp_path: Path, arch: str) -> None:
    net = build_network(arch, "tiny").eval()
    path = tmp_path / "w.pt"
    save_weights(path, net, {"config": "tiny", "inlier_points": 64, "neighbour_points": 64})
    loaded, meta = load_weights(path, arch=arch)
    assert meta["arch"] == arch and meta["config"] == "tiny" and meta["format_version"] == 1
    assert not loaded.training
    inliers, neighbours = _sets()
    with torch.no_grad():
        for a, b in zip(net(inliers, neighbours), loaded(inliers, neighbours), strict=True):
            torch.testing.assert_close(a, b)


def test_load_weights_rejects_mismatches_clearly(tmp_path: Path) -> None:
    net = build_network("lrgnet", "tiny")
    path = tmp_path / "w.pt"
    save_weights(path, net, {"config": "tiny"})
    with pytest.raises(WeightsError, match="holds lrgnet weights, expected region-transformer"):
        load_weights(path, arch="region-transformer")

    blob = torch.load(path, weights_only=True)
    blob["meta"]["format_version"] = 99
    torch.save(blob, tmp_path / "v99.pt")
    with pytest.raises(WeightsError, match="format version 99"):
        load_weights(tmp_path / "v99.pt")

    blob["meta"]["format_version"] = 1
    blob["meta"]["net_config"]["b2"] = [16, 64]  # widths that differ from today's "tiny"
    torch.save(blob, tmp_path / "changed.pt")
    with pytest.raises(WeightsError, match="config 'tiny' widths that differ"):
        load_weights(tmp_path / "changed.pt")

    (tmp_path / "junk.pt").write_bytes(b"not a torch file at all")
    with pytest.raises(WeightsError, match="not a regiontx weights file"):
        load_weights(tmp_path / "junk.pt")
    with pytest.raises(WeightsError, match="not found"):
        load_weights(tmp_path / "absent.pt")


def test_custom_config_round_trips_without_a_name(tmp_path: Path) -> None:
    cfg = NetConfig(b1=(8,), b2=(8, 16), b3=(8,), share=4, head=8)
    path = tmp_path / "custom.pt"
    save_weights(path, RegionTransformer(cfg), {"config": "custom"})
    net, _ = load_weights(path)
    assert net.cfg == cfg


def test_resolve_device() -> None:
    assert resolve_device("cpu").type == "cpu"
    assert resolve_device("auto").type in ("cpu", "cuda")
    with pytest.raises(ValueError, match="unknown device"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA GPU"):
            resolve_device("cuda")


def test_shipped_weights_load_when_present() -> None:
    for arch, path in DEFAULT_WEIGHTS.items():
        if not path.exists():
            pytest.skip(f"{path} not trained yet")
        net, meta = load_weights(path, arch=arch)
        assert meta["inlier_points"] >= 1 and meta["neighbour_points"] >= 1
        remove, _add = net(*_sets(1, meta["inlier_points"], meta["neighbour_points"]))
        assert remove.shape == (1, meta["inlier_points"])
        assert path.stat().st_size < 10 * 2**20


@pytest.mark.parametrize("config", ["tiny", "small"])
def test_inference_path_equals_the_autograd_path(config: str) -> None:
    """The folded inference arithmetic of the attention layer (BatchNorms folded into the
    Linears, delta summed through its 3-channel hidden) gives the same outputs as the autograd
    path used for training, with BatchNorm statistics far from the identity, and leaves its
    inputs untouched."""
    torch.manual_seed(1)
    net = build_network("region-transformer", config)
    for module in net.modules():
        if isinstance(module, nn.BatchNorm1d):
            module.running_mean.normal_()
            module.running_var.uniform_(0.3, 3.0)
            module.weight.data.normal_()
            module.bias.data.normal_()
    net.eval()
    inl, nb = torch.randn(3, 40, 13), torch.randn(3, 24, 13)
    inl_copy, nb_copy = inl.clone(), nb.clone()
    with torch.no_grad():
        remove_fast, add_fast = net(inl, nb)
    with torch.enable_grad():
        remove_ref, add_ref = net(inl, nb)
    torch.testing.assert_close(remove_fast, remove_ref.detach(), rtol=0, atol=1e-6)
    torch.testing.assert_close(add_fast, add_ref.detach(), rtol=0, atol=1e-6)
    assert torch.equal(inl, inl_copy) and torch.equal(nb, nb_copy)
