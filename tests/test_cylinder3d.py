"""Cylinder3D: partition against a numpy transcription of the official formulas, pooling against
loops, forward/backward of a tiny model, a segmentation overfit, and a real KITTI scan."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from neucov.models.cylinder3d import Cylinder3D, Cylinder3DConfig, global_pool
from neucov.models.cylinder_partition import (
    CylinderGrid,
    collate_scans,
    cylinder_partition,
    scatter_max,
)
from neucov.models.sparse import SparseTensor

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def official_features(xyz: np.ndarray, sig: np.ndarray, grid: CylinderGrid):
    """The official cylinder_dataset.__getitem__ arithmetic (fixed volume), in numpy."""
    rho = np.sqrt(xyz[:, 0] ** 2 + xyz[:, 1] ** 2)
    phi = np.arctan2(xyz[:, 1], xyz[:, 0])
    xyz_pol = np.stack((rho, phi, xyz[:, 2]), axis=1)
    lo, hi = np.asarray(grid.min_bound), np.asarray(grid.max_bound)
    intervals = (hi - lo) / (np.asarray(grid.grid_size) - 1)
    grid_ind = np.floor((np.clip(xyz_pol, lo, hi) - lo) / intervals).astype(np.int64)
    centres = (grid_ind + 0.5) * intervals + lo
    fea = np.concatenate((xyz_pol - centres, xyz_pol, xyz[:, :2], sig[:, None]), axis=1)
    return grid_ind, fea


def random_scan(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    xy = torch.randn(n, 2, generator=gen, dtype=torch.float64) * 20  # some beyond 50 m
    z = torch.rand(n, 1, generator=gen, dtype=torch.float64) * 8 - 5  # some outside -4..2 m
    return torch.cat((xy, z), 1), torch.rand(n, generator=gen, dtype=torch.float64)


def test_partition_matches_official_formulas():
    grid = CylinderGrid()
    scans = [random_scan(3000, 0), random_scan(2000, 1)]
    points, refl, batch = collate_scans(scans)
    part = cylinder_partition(points, refl, batch, grid)
    cells, fea = official_features(points.numpy(), refl.numpy(), grid)
    np.testing.assert_array_equal(part.point_cells[:, 1:].numpy(), cells)
    np.testing.assert_allclose(part.point_features.numpy(), fea, rtol=0, atol=1e-12)
    assert part.point_cells[:, 0].tolist() == [0] * 3000 + [1] * 2000
    assert torch.equal(part.voxel_coords[part.point_to_voxel], part.point_cells)
    assert len(torch.unique(part.voxel_coords, dim=0)) == len(part.voxel_coords)
    assert bool((part.point_cells[:, 1:] < torch.tensor(grid.grid_size)).all())


def test_scatter_max_and_global_pool_against_loops():
    gen = torch.Generator().manual_seed(3)
    values = torch.randn(50, 4, generator=gen, requires_grad=True)
    index = torch.randint(0, 7, (50,), generator=gen)
    out = scatter_max(values, index, 8)
    for v in range(8):
        expected = values[index == v].amax(0) if (index == v).any() else torch.zeros(4)
        torch.testing.assert_close(out[v], expected)
    # gradients equal torch's own scatter_reduce("amax") (no ties among random floats)
    probe = torch.randn(8, 4, generator=gen)
    (grad,) = torch.autograd.grad((out * probe).sum(), values)
    reference = torch.zeros(8, 4).scatter_reduce(
        0, index[:, None].expand(-1, 4), values, "amax", include_self=False
    )
    (expected_grad,) = torch.autograd.grad((reference * probe).sum(), values)
    torch.testing.assert_close(grad, expected_grad)
    values = values.detach()
    coords = torch.cat((index[:, None] % 3, torch.arange(50)[:, None].expand(50, 3)), 1)
    pooled = global_pool(SparseTensor(values, coords, (50, 50, 50), 3))
    for b in range(3):
        rows = values[coords[:, 0] == b]
        torch.testing.assert_close(pooled[b], torch.cat((rows.mean(0), rows.amax(0))))


def tiny_config(**kw) -> Cylinder3DConfig:
    return Cylinder3DConfig.small(
        grid=CylinderGrid(grid_size=(32, 32, 8)),
        init_size=4,
        point_hidden=(16, 16),
        point_pooled=16,
        backbone_in=8,
        num_classes=4,
        head_hidden=(16,),
        **kw,
    )


@pytest.mark.parametrize("source", ["decoder", "bottleneck"])
def test_tiny_model_forward_backward(source):
    torch.manual_seed(0)
    model = Cylinder3D(tiny_config(covariance_from=source))
    points, refl, batch = collate_scans([random_scan(2500, 4), random_scan(1500, 5)])
    out = model(points.float(), refl.float(), batch)
    n_vox = len(out.partition.voxel_coords)
    assert out.voxel_logits.shape == (n_vox, 4) and out.point_logits.shape == (4000, 4)
    assert out.chol.shape == (2, 6, 6) and out.pooled.shape[0] == 2
    assert bool((torch.linalg.eigvalsh(out.covariance) > 0).all())
    (out.point_logits.square().mean() + out.covariance.sum()).backward()
    first = model.point_net.point_mlp[1].weight
    assert first.grad is not None and first.grad.abs().sum() > 0
    assert model.covariance_head.out.weight.grad.abs().sum() > 0
    # covariance only, from the bottleneck: the decoder is skipped
    y = model(points.float(), refl.float(), batch, segmentation=False).chol
    assert y.shape == (2, 6, 6)


def test_segmentation_head_overfits_a_tiny_labelled_cloud():
    torch.manual_seed(1)
    model = Cylinder3D(tiny_config())
    points, refl, batch = collate_scans([random_scan(1500, 6), random_scan(1500, 7)])
    points, refl = points.float(), refl.float()
    # classes by geometry: left / right of the sensor, above / below z = -1 m
    labels = (points[:, 1] > 0).long() + 2 * (points[:, 2] > -1).long()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(50):
        out = model(points, refl, batch, covariance=False)
        loss = torch.nn.functional.cross_entropy(out.point_logits, labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.1 * losses[0], losses[::10]


@pytest.mark.kitti
def test_real_kitti_scan(kitti_root):
    scan = np.fromfile(kitti_root / "sequences/00/velodyne/000000.bin", dtype=np.float32)
    scan = torch.from_numpy(scan.reshape(-1, 4))
    grid = CylinderGrid()
    part = cylinder_partition(
        scan[:, :3], scan[:, 3], torch.zeros(len(scan), dtype=torch.long), grid
    )
    cells, fea = official_features(scan[:, :3].double().numpy(), scan[:, 3].double().numpy(), grid)
    agree = (part.point_cells[:, 1:].numpy() == cells).all(1).mean()
    assert agree > 0.999  # float32 against float64 may flip points on cell borders
    assert 20_000 < len(part.voxel_coords) < len(scan)
    # the offsets to the cell centre are within half a cell (points inside the volume)
    half = torch.tensor(grid.intervals()) / 2 + 1e-4
    inside = (part.point_features[:, 3] < grid.max_bound[0]) & (
        part.point_features[:, 5].abs() < 1.9
    )
    assert bool((part.point_features[inside, :3].abs() <= half).all())
    model = Cylinder3D(Cylinder3DConfig.small()).eval()
    sub = scan[:: max(1, len(scan) // 20_000)]
    with torch.no_grad():
        out = model(sub[:, :3], sub[:, 3], torch.zeros(len(sub), dtype=torch.long))
    assert out.chol.shape == (1, 6, 6) and torch.isfinite(out.voxel_logits).all()
    assert math.isfinite(float(out.covariance.sum()))
