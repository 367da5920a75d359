"""Point Transformer building blocks on batched `(B, N, C)` tensors, in pure PyTorch.

The kNN graph is computed once per point set from xyz (`knn_graph`) and handed to every
block, so attention neighbourhoods stay geometric all the way through the network (the
authors' code recomputes them from learned channels, which we deliberately do not copy).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class PointNorm(nn.BatchNorm1d):
    """BatchNorm over the channel (last) axis of a `(..., C)` tensor; returns the same shape."""

    def forward(self, x: Tensor) -> Tensor:
        """Return x normalized per channel, statistics taken over every leading axis."""
        shape = x.shape
        return super().forward(x.reshape(-1, shape[-1])).reshape(shape)


def knn_graph(pos: Tensor, k: int) -> Tensor:
    """Return `(B, N, k)` int64 indices of each point's k nearest points (itself included).

    `pos` is `(B, N, 3)`. When a set has fewer than k points, indices repeat the nearest
    ones so every point still has k entries.
    """
    n = pos.shape[1]
    dist = torch.cdist(pos, pos)  # (B, N, N)
    idx = dist.topk(min(k, n), dim=-1, largest=False).indices
    if idx.shape[-1] < k:
        reps = -(-k // idx.shape[-1])
        idx = idx.repeat(1, 1, reps)[..., :k]
    return idx


def gather_neighbours(x: Tensor, idx: Tensor) -> Tensor:
    """Return `(B, N, k, C)`: for every point the rows of `x` (B, N, C) named by `idx` (B, N, k)."""
    b, n, c = x.shape
    offset = torch.arange(b, device=x.device).view(b, 1, 1) * n
    flat = (idx + offset).reshape(-1)
    return x.reshape(b * n, c).index_select(0, flat).view(b, n, idx.shape[-1], c)


def relative_positions(pos: Tensor, idx: Tensor) -> Tensor:
    """Return `(B, N, k, 3)` offsets p_i - p_j from each point to its kNN neighbours."""
    return pos.unsqueeze(2) - gather_neighbours(pos, idx)


class PointTransformerLayer(nn.Module):
    """Vector self-attention over kNN neighbourhoods (Zhao et al. 2021, Eq. 2 of the paper).

    y_i = sum_j softmax_j(gamma(q_i - k_j + delta_ij)) * (v_j + delta_ij), with the attention
    weights shared by groups of `share` channels and delta = MLP(p_i - p_j).
    """

    def __init__(self, in_channels: int, out_channels: int, share: int = 8) -> None:
        super().__init__()
        if out_channels % share:
            raise ValueError(f"width {out_channels} is not divisible by share={share}")
        self.out_channels = out_channels
        self.share = share
        self.qkv = nn.Linear(in_channels, 3 * out_channels)
        self.pos_mlp = nn.Sequential(
            nn.Linear(3, 3), PointNorm(3), nn.ReLU(inplace=True), nn.Linear(3, out_channels)
        )
        groups = out_channels // share
        self.weight_mlp = nn.Sequential(
            PointNorm(out_channels),
            nn.ReLU(inplace=True),
            nn.Linear(out_channels, groups),
            PointNorm(groups),
            nn.ReLU(inplace=True),
            nn.Linear(groups, groups),
        )

    def forward(
        self, x: Tensor, idx: Tensor, rel: Tensor, return_weights: bool = False
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Return `(B, N, out)` features; with return_weights also the `(B, N, k, out/share)`
        attention weights (they sum to 1 over the k neighbours)."""
        if not self.training and not torch.is_grad_enabled() and not return_weights:
            return self._folded_forward(x, idx, rel)
        b, n, _ = x.shape
        k = idx.shape[-1]
        c = self.out_channels
        q, kv = self.qkv(x).split((c, 2 * c), dim=-1)
        kv_j = gather_neighbours(kv.contiguous(), idx)  # (B, N, k, 2C)
        key_j, val_j = kv_j.split((c, c), dim=-1)
        delta = self.pos_mlp(rel)  # (B, N, k, C)
        relation = q.unsqueeze(2) - key_j + delta
        weights = self.weight_mlp(relation).softmax(dim=2)
        # channel g*(C/s)+j of v is scaled by weight j: groups of C/s channels share weights
        shape = (b, n, k, self.share, c // self.share)
        values = (val_j + delta).view(shape) * weights.unsqueeze(3)
        y = values.sum(dim=2).reshape(b, n, c)
        return (y, weights) if return_weights else y

    def _folded_forward(self, x: Tensor, idx: Tensor, rel: Tensor) -> Tensor:
        """Return the eval-mode output of `forward` with fewer passes over `(B, N, k, C)`.

        The same function, rearranged (it agrees to float rounding, tests/test_network.py):
        - the BatchNorm that opens `weight_mlp` is affine in eval mode, so it is folded into
          q, k and the last Linear of `pos_mlp`, and delta is written once, straight into the
          relation tensor by `addmm_`;
        - the BatchNorm after the first Linear of `weight_mlp` is folded into that Linear;
        - sum_j w_j * delta_j is W2 (sum_j w_j h_j) + b2, because delta_j = W2 h_j + b2 is
          linear in the 3-channel hidden h_j and the weights sum to 1 over j, so delta never
          has to be added to the values.
        On the 2-core CPU a batch of 16 regions takes 15-20% less time than with the
        autograd arithmetic (docs/benchmarks.md, "Folded attention").
        """
        b, n, _ = x.shape
        k = idx.shape[-1]
        c = self.out_channels
        groups = c // self.share
        norm1, lin1, norm2, lin2 = (self.weight_mlp[i] for i in (0, 2, 3, 5))
        scale1, shift1 = _affine(norm1)
        hidden_lin, hidden_norm, _, out_lin = self.pos_mlp
        q, key, val = self.qkv(x).split((c, c, c), dim=-1)
        # relation after norm1 = scale1*(q_i - k_j + W2 h_ij + b2) + shift1
        q_folded = q * scale1 + (shift1 + scale1 * out_lin.bias)
        kv_j = gather_neighbours(torch.cat((key * scale1, val), dim=-1), idx)
        key_j, val_j = kv_j.split((c, c), dim=-1)
        h = torch.relu_(hidden_norm(hidden_lin(rel)))  # (B, N, k, 3)
        relation = torch.sub(q_folded.unsqueeze(2), key_j)
        relation.view(-1, c).addmm_(h.reshape(-1, 3), (out_lin.weight * scale1[:, None]).t())
        scale2, shift2 = _affine(norm2)
        logits = torch.addmm(
            shift2 + scale2 * lin1.bias,
            torch.relu_(relation).view(-1, c),
            (lin1.weight * scale2[:, None]).t(),
        )
        weights = lin2(torch.relu_(logits)).view(b, n, k, groups).softmax(dim=2)
        shape = (b, n, k, self.share, groups)
        y = val_j.reshape(shape).mul_(weights.unsqueeze(3)).sum(dim=2).reshape(b, n, c)
        # channel ch takes weight group ch % groups; W2 (sum_j w_j h_j) + b2 per channel
        mixed_h = torch.einsum("bnkg,bnkt->bngt", weights, h)  # (B, N, groups, 3)
        w2 = out_lin.weight.view(self.share, groups, 3)
        y += torch.einsum("bngt,sgt->bnsg", mixed_h, w2).reshape(b, n, c) + out_lin.bias
        return y


def _affine(norm: nn.BatchNorm1d) -> tuple[Tensor, Tensor]:
    """Return (scale, shift): eval-mode BatchNorm as y = scale * x + shift per channel."""
    scale = torch.rsqrt(norm.running_var + norm.eps)
    if norm.weight is not None:
        scale = scale * norm.weight
    shift = -norm.running_mean * scale
    if norm.bias is not None:
        shift = shift + norm.bias
    return scale, shift


class PointTransformerBlock(nn.Module):
    """Linear-BN-ReLU -> PT layer -> BN-ReLU -> Linear-BN -> + shortcut -> ReLU.

    The shortcut is the identity when widths match, else a Linear(no bias)-BN projection.
    """

    def __init__(self, in_channels: int, out_channels: int, share: int = 8) -> None:
        super().__init__()
        self.enter = nn.Sequential(
            nn.Linear(in_channels, out_channels, bias=False),
            PointNorm(out_channels),
            nn.ReLU(inplace=True),
        )
        self.attention = PointTransformerLayer(out_channels, out_channels, share)
        self.norm = PointNorm(out_channels)
        self.leave = nn.Sequential(
            nn.Linear(out_channels, out_channels, bias=False), PointNorm(out_channels)
        )
        self.shortcut: nn.Module = (
            nn.Identity()
            if in_channels == out_channels
            else nn.Sequential(
                nn.Linear(in_channels, out_channels, bias=False), PointNorm(out_channels)
            )
        )

    def forward(self, x: Tensor, idx: Tensor, rel: Tensor) -> Tensor:
        """Return the `(B, N, out)` block output for features x `(B, N, in)`."""
        y = self.attention(self.enter(x), idx, rel)
        y = self.leave(torch.relu(self.norm(y)))
        return torch.relu(y + self.shortcut(x))


class BlockStack(nn.Module):
    """A sequence of Point Transformer blocks sharing one kNN graph."""

    def __init__(self, in_channels: int, widths: tuple[int, ...], share: int) -> None:
        super().__init__()
        blocks = []
        for width in widths:
            blocks.append(PointTransformerBlock(in_channels, width, share))
            in_channels = width
        self.blocks = nn.ModuleList(blocks)
        self.out_channels = in_channels

    def forward(self, x: Tensor, idx: Tensor, rel: Tensor) -> Tensor:
        """Return the features after the last block (the input when the stack is empty)."""
        for block in self.blocks:
            x = block(x, idx, rel)
        return x


def pointwise_mlp(in_channels: int, widths: tuple[int, ...]) -> tuple[nn.Sequential, int]:
    """Return a per-point Linear-BN-ReLU stack over the given widths and its output width."""
    layers: list[nn.Module] = []
    for width in widths:
        layers += [nn.Linear(in_channels, width, bias=False), PointNorm(width), nn.ReLU(True)]
        in_channels = width
    return nn.Sequential(*layers), in_channels
