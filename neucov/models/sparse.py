"""Sparse 3-D convolution in plain torch: submanifold, strided and inverse convolutions.

spconv's CPU build has no backward pass (DESIGN.md), so the three convolutions Cylinder3D needs
are written here with gathers and matmuls in a small autograd function (forward and backward);
the same code runs on CUDA (every tensor is created on the input's device).

Semantics (those of spconv). A site is an integer coordinate [batch, i, j, k] of a grid of
spatial shape (D0, D1, D2); kernel offsets d = (d0, d1, d2) run over ``range(k0) x range(k1) x
range(k2)`` in lexicographic order, and a weight has shape (K, C_in, C_out), K = k0 * k1 * k2.

- Submanifold conv (odd kernels): output sites = input sites,
  ``out[o] = sum_d W_d^T x[o + d - c]``, c = (k - 1) // 2, inactive inputs read as zero. This is a
  dense ``conv3d`` with padding c evaluated at the input sites.
- Strided conv: an output site o is active when some input site i = o * s - p + d exists;
  ``out[o] = sum_d W_d^T x[o * s - p + d]``: a dense ``conv3d`` (stride s, padding p) evaluated at
  the sites it can reach.
- Inverse conv: the pairs of a strided conv read backwards; output sites = that conv's input
  sites, ``out[i] += W_d^T x[o]`` for each pair (i, o, d): a dense ``conv_transpose3d``
  evaluated at the finer level's sites.

The site pairs come from a `Rulebook` (neucov.models.sparse_rulebook) cached in the tensor's
`RulebookCache`, which every tensor derived from the network input shares, so the several
convolutions of a block build it once. The convolution gathers, for every output site, the K
input rows it reads (a zero row where a site is absent) and multiplies the (M, K * C_in) block by
the (K * C_in, C_out) weight; the backward pass does the same through the reverse map, so no
scatter-add is needed. Rows are processed in chunks of at most `CHUNK_ELEMENTS` gathered values
to bound memory. Measured on a real KITTI scan (38,576 cells of the 480 x 360 x 32 grid, 3x3x3
kernel, 28% of the K slots filled, 2-core CPU): with one thread, per-offset
gather-matmul-``index_add_`` took 24 / 64 ms (forward / backward, 16 channels) against 58 /
123 ms here, since the zero rows are multiplied too; with two threads ``index_add_`` turned
erratic (1089 / 548 ms against 71 / 181 ms here), so this form is the robust default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from neucov.models.sparse_rulebook import (
    Rulebook,
    RulebookCache,
    Triple,
    keys_to_coords,
    linear_keys,
    strided_rulebook,
    submanifold_rulebook,
)

__all__ = [
    "CHUNK_ELEMENTS",
    "Rulebook",
    "RulebookCache",
    "SparseConv3d",
    "SparseInverseConv3d",
    "SparseTensor",
    "SubMConv3d",
    "keys_to_coords",
    "linear_keys",
    "sparse_conv",
    "strided_rulebook",
    "submanifold_rulebook",
]

CHUNK_ELEMENTS = 1 << 24


def _triple(value: int | tuple[int, ...], name: str) -> Triple:
    values = (value,) * 3 if isinstance(value, int) else tuple(int(v) for v in value)
    if len(values) != 3 or any(v < 0 for v in values):
        raise ValueError(f"{name} must be an int or 3 non-negative ints, got {value!r}")
    return values  # type: ignore[return-value]


@dataclass(frozen=True, eq=False)
class SparseTensor:
    """Features on the active sites of a batch of 3-D grids.

    Attributes
    ----------
    features : (N, C) float features, one row per site.
    coords : (N, 4) int64 sites [batch, i, j, k], unique, 0 <= i < D0 and so on.
    spatial_shape : (D0, D1, D2) grid size.
    batch_size : number of grids in the batch (B); batch indices lie in [0, B).
    cache : rulebooks shared along the network (see `RulebookCache`).
    """

    features: Tensor
    coords: Tensor
    spatial_shape: Triple
    batch_size: int
    cache: RulebookCache = field(default_factory=RulebookCache)

    def replace_features(self, features: Tensor) -> SparseTensor:
        """The same sites (and cache) with new (N, C') features."""
        if features.shape[0] != self.features.shape[0]:
            raise ValueError(f"expected {self.features.shape[0]} rows, got {tuple(features.shape)}")
        return replace(self, features=features)

    def dense(self) -> Tensor:
        """(B, C, D0, D1, D2) dense grid, zero at inactive sites (differentiable)."""
        out = self.features.new_zeros(
            (self.batch_size, *self.spatial_shape, self.features.shape[1])
        )
        b, i, j, k = self.coords.unbind(1)
        out = out.index_put((b, i, j, k), self.features)
        return out.permute(0, 4, 1, 2, 3).contiguous()


def _gather_rows(padded: Tensor, rows: Tensor) -> Tensor:
    """(R, K * C) rows of padded (N + 1, C) picked by (R, K) indices (flat index_select is
    several times faster on the CPU than advanced indexing with a 2-D index)."""
    return padded.index_select(0, rows.reshape(-1)).view(len(rows), -1)


def _gather_matmul(x: Tensor, neighbours: Tensor, weight_2d: Tensor) -> Tensor:
    """(M, C_out) = [x; 0][neighbours] (M, K * C) @ weight_2d (K * C, C_out)."""
    m, k = neighbours.shape
    padded = torch.cat((x, x.new_zeros((1, x.shape[1]))))
    out = x.new_empty((m, weight_2d.shape[1]))
    step = max(1, CHUNK_ELEMENTS // max(1, k * x.shape[1]))
    for start in range(0, m, step):
        rows = neighbours[start : start + step]
        out[start : start + step] = _gather_rows(padded, rows) @ weight_2d
    return out


def _gather_outer(x: Tensor, neighbours: Tensor, grad_out: Tensor) -> Tensor:
    """(K * C, C_out) = [x; 0][neighbours]^T @ grad_out, the weight gradient."""
    m, k = neighbours.shape
    padded = torch.cat((x, x.new_zeros((1, x.shape[1]))))
    out = x.new_zeros((k * x.shape[1], grad_out.shape[1]))
    step = max(1, CHUNK_ELEMENTS // max(1, k * x.shape[1]))
    for start in range(0, m, step):
        rows = neighbours[start : start + step]
        out += _gather_rows(padded, rows).T @ grad_out[start : start + step]
    return out


class _SparseConvFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, out_map: Tensor, in_map: Tensor) -> Tensor:
        ctx.save_for_backward(x, weight, out_map, in_map)
        return _gather_matmul(x, out_map, weight.reshape(-1, weight.shape[2]))

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        x, weight, out_map, in_map = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        grad_x = grad_w = None
        if ctx.needs_input_grad[0]:
            # input n fed output in_map[n, d] through W_d: grad_x[n] = sum_d W_d grad_out[...]
            weight_t = weight.transpose(1, 2).reshape(-1, weight.shape[1])
            grad_x = _gather_matmul(grad_out, in_map, weight_t)
        if ctx.needs_input_grad[1]:
            grad_w = _gather_outer(x, out_map, grad_out).view_as(weight)
        return grad_x, grad_w, None, None


def sparse_conv(features: Tensor, weight: Tensor, rulebook: Rulebook) -> Tensor:
    """(M, C_out) outputs of (N, C_in) features through a (K, C_in, C_out) weight."""
    if rulebook.out_map.shape[1] != weight.shape[0] or rulebook.in_map.shape[0] != len(features):
        raise ValueError(
            f"rulebook for {rulebook.in_map.shape[0]} sites and {rulebook.out_map.shape[1]} "
            f"offsets, got {len(features)} sites and weight {tuple(weight.shape)}"
        )
    return _SparseConvFunction.apply(features, weight, rulebook.out_map, rulebook.in_map)


class _SparseConvBase(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_size, bias: bool):
        super().__init__()
        self.kernel_size = _triple(kernel_size, "kernel_size")
        k = math.prod(self.kernel_size)
        self.weight = nn.Parameter(torch.empty(k, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        # the default of nn.Conv3d: uniform(-1/sqrt(fan_in), 1/sqrt(fan_in))
        bound = 1.0 / math.sqrt(in_channels * k)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def _run(self, x: SparseTensor, rulebook: Rulebook) -> SparseTensor:
        if x.features.shape[1] != self.weight.shape[1]:
            raise ValueError(f"expected {self.weight.shape[1]} channels, got {x.features.shape[1]}")
        out = sparse_conv(x.features, self.weight, rulebook)
        if self.bias is not None:
            out = out + self.bias
        return SparseTensor(out, rulebook.out_coords, rulebook.out_shape, x.batch_size, x.cache)

    def extra_repr(self) -> str:
        return f"{self.weight.shape[1]}, {self.weight.shape[2]}, kernel_size={self.kernel_size}"


class SubMConv3d(_SparseConvBase):
    """Submanifold conv (output sites = input sites); odd kernel per axis, e.g. (1, 3, 3)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size=3, bias: bool = False):
        super().__init__(in_channels, out_channels, kernel_size, bias)
        if any(k % 2 == 0 for k in self.kernel_size):
            raise ValueError(f"submanifold kernels must be odd, got {self.kernel_size}")

    def forward(self, x: SparseTensor) -> SparseTensor:
        rulebook = x.cache.get(
            ("subm", self.kernel_size, x.spatial_shape),
            x.coords,
            lambda: submanifold_rulebook(x.coords, x.spatial_shape, self.kernel_size),
        )
        return self._run(x, rulebook)


class SparseConv3d(_SparseConvBase):
    """Strided sparse conv (down-sampling), e.g. kernel 3, stride (2, 2, 1), padding 1.

    With ``indice_key`` the rulebook is stored under that name for a `SparseInverseConv3d`.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size=3,
        stride=1,
        padding=0,
        bias: bool = False,
        indice_key: str | None = None,
    ):
        super().__init__(in_channels, out_channels, kernel_size, bias)
        self.stride = _triple(stride, "stride")
        self.padding = _triple(padding, "padding")
        if any(s == 0 for s in self.stride):
            raise ValueError(f"stride must be positive, got {self.stride}")
        self.indice_key = indice_key

    def forward(self, x: SparseTensor) -> SparseTensor:
        geometry = (self.kernel_size, self.stride, self.padding)
        rulebook = x.cache.get(
            ("strided", *geometry, x.spatial_shape),
            x.coords,
            lambda: strided_rulebook(x.coords, x.spatial_shape, *geometry),
        )
        out = self._run(x, rulebook)
        if self.indice_key is not None:
            x.cache.by_key[self.indice_key] = (x.coords, x.spatial_shape, rulebook)
        return out


class SparseInverseConv3d(_SparseConvBase):
    """Inverse of the `SparseConv3d` stored under ``indice_key``: back to its input's sites."""

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size, indice_key: str, bias: bool = False
    ):
        super().__init__(in_channels, out_channels, kernel_size, bias)
        self.indice_key = indice_key

    def forward(self, x: SparseTensor) -> SparseTensor:
        if self.indice_key not in x.cache.by_key:
            raise KeyError(f"no strided conv stored rulebook {self.indice_key!r} in this pass")
        fine_coords, fine_shape, rulebook = x.cache.by_key[self.indice_key]
        if x.coords is not rulebook.out_coords or rulebook.out_map.shape[1] != len(self.weight):
            raise ValueError(
                f"input sites or kernel {self.kernel_size} do not match conv {self.indice_key!r}"
            )
        return self._run(x, rulebook.inverse(fine_coords, fine_shape))
