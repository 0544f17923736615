"""Rulebooks of sparse convolutions: which input site each output site reads at each offset.

Sites are integer coordinates [batch, i, j, k] of a grid of spatial shape (D0, D1, D2); they are
matched through linear keys ((b * D0 + i) * D1 + j) * D2 + k, sorted once and searched with
``torch.searchsorted`` for every kernel offset at once (no Python loop over sites). Kernel
offsets d run over ``range(k0) x range(k1) x range(k2)`` in lexicographic order (K of them).

A rulebook is stored as two neighbour maps, both with one column per offset:
``out_map`` (M, K), the input row that output m reads at offset d (N where there is none), and
``in_map`` (N, K), the output row that input n feeds at offset d (M where there is none). In a
submanifold or strided conv every (output, offset) has at most one input and every
(input, offset) at most one output, so the maps hold the pairs exactly; the convolution is then
a gather and one matmul in both the forward and the backward pass.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import torch
from torch import Tensor

Triple = tuple[int, int, int]


def linear_keys(coords: Tensor, spatial_shape: Triple) -> Tensor:
    """(...,) int64 keys of (..., 4) in-range sites [b, i, j, k]."""
    d0, d1, d2 = spatial_shape
    return ((coords[..., 0] * d0 + coords[..., 1]) * d1 + coords[..., 2]) * d2 + coords[..., 3]


def keys_to_coords(keys: Tensor, spatial_shape: Triple) -> Tensor:
    """Inverse of `linear_keys`: (N,) int64 keys to (N, 4) sites."""
    d0, d1, d2 = spatial_shape
    k = keys % d2
    j = (keys // d2) % d1
    i = (keys // (d2 * d1)) % d0
    b = keys // (d2 * d1 * d0)
    return torch.stack((b, i, j, k), dim=1)


def kernel_offsets(kernel: Triple, device: torch.device | None = None) -> Tensor:
    """(K, 3) int64 offsets of a kernel, lexicographic (the weight's first axis)."""
    return torch.tensor(list(itertools.product(*(range(k) for k in kernel))), device=device)


@dataclass(frozen=True, eq=False)
class Rulebook:
    """Neighbour maps of one sparse convolution (see the module docstring).

    Attributes
    ----------
    out_map : (M, K) int64 input row per (output, offset), N where absent.
    in_map : (N, K) int64 output row per (input, offset), M where absent.
    out_coords : (M, 4) int64 output sites.
    out_shape : spatial shape of the output grid.
    """

    out_map: Tensor
    in_map: Tensor
    out_coords: Tensor
    out_shape: Triple

    @property
    def n_pairs(self) -> int:
        return int((self.out_map < self.in_map.shape[0]).sum())

    def inverse(self, fine_coords: Tensor, fine_shape: Triple) -> Rulebook:
        """The same pairs read backwards: from this rulebook's outputs to its inputs' sites."""
        return Rulebook(self.in_map, self.out_map, fine_coords, fine_shape)


@dataclass(eq=False)
class RulebookCache:
    """Rulebooks of one forward pass, shared by every tensor derived from its input.

    Entries built from a coordinate tensor keep a reference to it and match only that very
    tensor (identity, not equality), so an entry is never served for other sites.
    """

    by_geometry: dict[tuple, tuple[Tensor, Rulebook]] = field(default_factory=dict)
    # indice_key -> (input sites, input spatial shape, rulebook) of a strided conv
    by_key: dict[str, tuple[Tensor, Triple, Rulebook]] = field(default_factory=dict)

    def get(self, key: tuple, coords: Tensor, build) -> Rulebook:
        entry = self.by_geometry.get((*key, id(coords)))
        if entry is None or entry[0] is not coords:
            entry = (coords, build())
            self.by_geometry[(*key, id(coords))] = entry
        return entry[1]


def submanifold_rulebook(coords: Tensor, spatial_shape: Triple, kernel: Triple) -> Rulebook:
    """Output n (= input site n) reads site n + d - c, c = (k - 1) // 2, when it is active."""
    if any(k % 2 == 0 for k in kernel):
        raise ValueError(f"submanifold kernels must be odd, got {kernel}")
    n = coords.shape[0]
    device = coords.device
    centre = torch.tensor([(k - 1) // 2 for k in kernel], device=device)
    offsets = kernel_offsets(kernel, device) - centre  # (K, 3)
    out_map = torch.full((n, len(offsets)), n, dtype=torch.int64, device=device)
    if n:
        sorted_keys, order = torch.sort(linear_keys(coords, spatial_shape))
        neighbour = coords[None, :, 1:] + offsets[:, None, :]  # (K, N, 3)
        inside = ((neighbour >= 0) & (neighbour < torch.tensor(spatial_shape, device=device))).all(
            -1
        )
        batch = coords[None, :, :1].expand(len(offsets), n, 1)
        keys = linear_keys(torch.cat((batch, neighbour), dim=-1), spatial_shape)
        pos = torch.searchsorted(sorted_keys, keys.reshape(-1)).clamp_(max=n - 1).view_as(keys)
        found = inside & (sorted_keys[pos] == keys)
        out_map = torch.where(found, order[pos], n).T.contiguous()
    # offset d of input i feeds output i - (d - c): the mirrored offset, index K - 1 - d
    return Rulebook(out_map, out_map.flip(1).contiguous(), coords, spatial_shape)


def strided_output_shape(
    spatial_shape: Triple, kernel: Triple, stride: Triple, padding: Triple
) -> Triple:
    """Output grid of a strided conv: (D + 2p - k) // s + 1 per axis, as conv3d."""
    axes = zip(spatial_shape, kernel, stride, padding, strict=True)
    return tuple((d + 2 * p - k) // s + 1 for d, k, s, p in axes)  # type: ignore[return-value]


def strided_rulebook(
    coords: Tensor, spatial_shape: Triple, kernel: Triple, stride: Triple, padding: Triple
) -> Rulebook:
    """Output o reads input i = o * s - p + d; output sites are those some input reaches."""
    out_shape = strided_output_shape(spatial_shape, kernel, stride, padding)
    if any(d <= 0 for d in out_shape):
        raise ValueError(f"grid {spatial_shape} smaller than kernel {kernel} (padding {padding})")
    device = coords.device
    n = coords.shape[0]
    offsets = kernel_offsets(kernel, device)
    s = torch.tensor(stride, device=device)
    num = coords[None, :, 1:] + torch.tensor(padding, device=device) - offsets[:, None, :]
    out = torch.div(num, s, rounding_mode="floor")  # (K, N, 3)
    upper = torch.tensor(out_shape, device=device)
    valid = ((num % s == 0) & (num >= 0) & (out < upper)).all(-1)
    d_idx, n_idx = valid.nonzero(as_tuple=True)
    sites = torch.cat((coords[n_idx, :1], out[d_idx, n_idx]), dim=1)
    unique_keys, o_idx = torch.unique(linear_keys(sites, out_shape), return_inverse=True)
    m = len(unique_keys)
    out_map = torch.full((m, len(offsets)), n, dtype=torch.int64, device=device)
    out_map[o_idx, d_idx] = n_idx
    in_map = torch.full((n, len(offsets)), m, dtype=torch.int64, device=device)
    in_map[n_idx, d_idx] = o_idx
    return Rulebook(out_map, in_map, keys_to_coords(unique_keys, out_shape), out_shape)
