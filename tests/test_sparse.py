"""Sparse convolutions against dense torch.nn.functional.conv3d / conv_transpose3d.

Each sparse tensor is scattered into a dense grid (zeros at inactive sites), the dense conv runs
with the same weights, and outputs and gradients are compared at the active sites, in float64.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from neucov.models.sparse import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseTensor,
    SubMConv3d,
    keys_to_coords,
    linear_keys,
    submanifold_rulebook,
)


def random_sparse(shape, batch_size, density, channels, seed) -> SparseTensor:
    gen = torch.Generator().manual_seed(seed)
    occupied = torch.rand((batch_size, *shape), generator=gen) < density
    coords = occupied.nonzero()
    coords = coords[torch.randperm(len(coords), generator=gen)]  # sites in no particular order
    features = torch.randn(len(coords), channels, generator=gen, dtype=torch.float64)
    return SparseTensor(features.requires_grad_(), coords, tuple(shape), batch_size)


def dense_weight(weight: torch.Tensor, kernel) -> torch.Tensor:
    """(K, C_in, C_out) -> conv3d's (C_out, C_in, k0, k1, k2)."""
    return weight.reshape(*kernel, *weight.shape[1:]).permute(4, 3, 0, 1, 2)


def at_sites(dense: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    b, i, j, k = coords.unbind(1)
    return dense.permute(0, 2, 3, 4, 1)[b, i, j, k]


def compare_with_grads(sparse_out, dense_out, x, conv):
    """Outputs equal at the sites; gradients of a random linear loss equal for x and weight."""
    expected = at_sites(dense_out, sparse_out.coords)
    torch.testing.assert_close(sparse_out.features, expected, rtol=1e-10, atol=1e-10)
    probe = torch.randn_like(expected)
    g_sparse = torch.autograd.grad((sparse_out.features * probe).sum(), (x.features, conv.weight))
    g_dense = torch.autograd.grad((expected * probe).sum(), (x.features, conv.weight))
    for a, b in zip(g_sparse, g_dense, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


KERNELS = [(3, 3, 3), (1, 3, 3), (3, 1, 3), (3, 3, 1), (3, 1, 1), (5, 3, 1)]


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("density", [0.05, 0.4])
def test_submanifold_equals_dense_conv_at_input_sites(kernel, density):
    x = random_sparse((7, 6, 5), 2, density, 3, seed=hash((kernel, density)) % 1000)
    conv = SubMConv3d(3, 4, kernel, bias=True).double()
    out = conv(x)
    assert out.coords is x.coords
    padding = tuple((k - 1) // 2 for k in kernel)
    dense = F.conv3d(x.dense(), dense_weight(conv.weight, kernel), conv.bias, padding=padding)
    compare_with_grads(out, dense, x, conv)


@pytest.mark.parametrize(
    "kernel, stride, padding",
    [
        ((3, 3, 3), (2, 2, 2), (1, 1, 1)),
        ((3, 3, 3), (2, 2, 1), (1, 1, 1)),
        ((2, 2, 2), 2, 0),
        ((3, 1, 3), (1, 2, 3), (1, 0, 0)),
    ],
)
def test_strided_equals_dense_conv_at_reached_sites(kernel, stride, padding):
    x = random_sparse((9, 8, 7), 2, 0.1, 3, seed=3)
    conv = SparseConv3d(3, 5, kernel, stride, padding).double()
    out = conv(x)
    dense = F.conv3d(x.dense(), dense_weight(conv.weight, kernel), stride=stride, padding=padding)
    assert tuple(dense.shape[2:]) == out.spatial_shape
    # output sites: exactly the dense positions whose receptive field holds an active input
    occupancy = (x.dense().abs().sum(1, keepdim=True) > 0).double()
    reached = (
        F.conv3d(
            occupancy,
            torch.ones(1, 1, *kernel, dtype=torch.float64),
            stride=stride,
            padding=padding,
        )[:, 0]
        > 0
    )
    assert torch.equal(reached.nonzero(), out.coords)
    compare_with_grads(out, dense, x, conv)


@pytest.mark.parametrize("stride", [(2, 2, 2), (2, 2, 1)])
def test_inverse_conv_equals_dense_transpose_at_fine_sites(stride):
    fine = random_sparse((9, 8, 6), 2, 0.15, 3, seed=5)
    down = SparseConv3d(3, 4, 3, stride, 1, indice_key="down").double()
    coarse = down(fine)
    coarse = coarse.replace_features(
        torch.randn(coarse.features.shape, dtype=torch.float64, requires_grad=True)
    )
    up = SparseInverseConv3d(4, 2, 3, indice_key="down").double()
    out = up(coarse)
    assert out.coords is fine.coords and out.spatial_shape == fine.spatial_shape
    weight = up.weight.reshape(3, 3, 3, 4, 2).permute(3, 4, 0, 1, 2)  # (C_in, C_out, k, k, k)
    natural = [(c - 1) * s - 2 + 3 for c, s in zip(coarse.spatial_shape, stride, strict=True)]
    output_padding = [f - n for f, n in zip(fine.spatial_shape, natural, strict=True)]
    dense = F.conv_transpose3d(
        coarse.dense(), weight, stride=stride, padding=1, output_padding=output_padding
    )
    compare_with_grads(out, dense, coarse, up)


def test_rulebook_handles_empty_offsets_and_isolated_sites():
    # two sites far apart: only the centre offset has pairs, so the conv is a 1x1 matmul
    coords = torch.tensor([[0, 0, 0, 0], [0, 4, 4, 4]])
    rb = submanifold_rulebook(coords, (5, 5, 5), (3, 3, 3))
    assert rb.n_pairs == 2
    x = SparseTensor(torch.randn(2, 3, dtype=torch.float64), coords, (5, 5, 5), 1)
    conv = SubMConv3d(3, 2, 3).double()
    torch.testing.assert_close(conv(x).features, x.features @ conv.weight[13])
    # no site at all
    empty = SparseTensor(torch.zeros(0, 3, dtype=torch.float64), coords[:0], (5, 5, 5), 1)
    assert conv(empty).features.shape == (0, 2)


def test_batches_do_not_mix():
    x = random_sparse((6, 6, 6), 3, 0.3, 2, seed=9)
    conv = SubMConv3d(2, 2, 3).double()
    out = conv(x)
    b = 1
    mask = x.coords[:, 0] == b
    alone = SparseTensor(
        x.features[mask], x.coords[mask] * torch.tensor([0, 1, 1, 1]), x.spatial_shape, 1
    )
    torch.testing.assert_close(conv(alone).features, out.features[mask])


def test_rulebook_is_built_once_per_geometry():
    x = random_sparse((6, 6, 6), 1, 0.3, 2, seed=1)
    a, b = SubMConv3d(2, 2, (1, 3, 3)).double(), SubMConv3d(2, 2, (1, 3, 3)).double()
    b(a(x))
    assert len(x.cache.by_geometry) == 1
    SubMConv3d(2, 2, (3, 1, 3)).double()(x)
    assert len(x.cache.by_geometry) == 2


def test_inverse_conv_rejects_other_sites():
    x = random_sparse((6, 6, 6), 1, 0.3, 2, seed=2)
    SparseConv3d(2, 2, 3, 2, 1, indice_key="k").double()(x)
    with pytest.raises(ValueError):
        SparseInverseConv3d(2, 2, 3, indice_key="k").double()(x)


def test_linear_keys_round_trip():
    shape = (7, 5, 3)
    coords = torch.stack([torch.randint(0, n, (50,)) for n in (4, *shape)], dim=1)
    assert torch.equal(keys_to_coords(linear_keys(coords, shape), shape), coords)
