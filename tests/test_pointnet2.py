"""PointNet++ operators against brute-force references; the model's shapes and batching."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from neucov.models import pointnet2
from neucov.models.pointnet2 import (
    PointNet2,
    PointNet2Config,
    ball_query,
    farthest_point_sample,
)


def fps_reference(points: np.ndarray, n_samples: int, start: int) -> list[int]:
    """Plain loop: keep each point's distance to the chosen set, add the farthest."""
    chosen = [start]
    nearest = np.full(len(points), np.inf)
    for _ in range(n_samples - 1):
        last = points[chosen[-1]]
        for i, p in enumerate(points):
            nearest[i] = min(nearest[i], float(((p - last) ** 2).sum()))
        chosen.append(int(np.argmax(nearest)))
    return chosen


def ball_query_reference(points: np.ndarray, centre: np.ndarray, radius: float, k: int):
    """First k indices within radius in index order, padded with the first (0 if none)."""
    found = [i for i, p in enumerate(points) if ((p - centre) ** 2).sum() < radius**2][:k]
    first = found[0] if found else 0
    return found + [first] * (k - len(found))


def test_farthest_point_sampling_matches_loop_reference():
    gen = torch.Generator().manual_seed(0)
    points = torch.randn(3, 300, 3, generator=gen, dtype=torch.float64) * 5
    starts = torch.tensor([0, 17, 299])
    idx = farthest_point_sample(points, 40, starts)
    for b in range(3):
        assert idx[b].tolist() == fps_reference(points[b].numpy(), 40, int(starts[b]))
    assert len(set(idx[0].tolist())) == 40  # distinct points


@pytest.mark.parametrize("radius, k", [(0.5, 8), (1.5, 16), (10.0, 4)])
def test_ball_query_matches_brute_force(radius, k, monkeypatch):
    monkeypatch.setattr(pointnet2, "QUERY_CHUNK", 1000)  # several chunks
    gen = torch.Generator().manual_seed(1)
    points = torch.rand(2, 200, 3, generator=gen, dtype=torch.float64) * 4
    centres = torch.cat((points[:, :20], torch.full((2, 3, 3), 100.0, dtype=torch.float64)), 1)
    idx = ball_query(points, centres, radius, k)
    for b in range(2):
        for m in range(centres.shape[1]):
            expected = ball_query_reference(points[b].numpy(), centres[b, m].numpy(), radius, k)
            assert idx[b, m].tolist() == expected


def test_ball_query_with_fewer_points_than_samples():
    points = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [5.0, 0, 0]]])
    idx = ball_query(points, points[:, :1], 1.0, 5)
    assert idx[0, 0].tolist() == [0, 1, 0, 0, 0]


def small_config(**kw) -> PointNet2Config:
    values = dict(
        n_centres=(64, 16),
        radii=(1.0, 3.0),
        n_samples=(8, 8),
        widths=((16, 16), (32, 32)),
        global_widths=(32, 64),
        head_hidden=(32,),
    )
    values.update(kw)
    return PointNet2Config(**values)


def test_model_shapes_gradients_and_batch_independence():
    torch.manual_seed(0)
    model = PointNet2(small_config())
    points = torch.randn(3, 256, 3) * torch.tensor([10.0, 10.0, 1.0])
    refl = torch.rand(3, 256, 1)
    out = model(points, refl)
    assert out.pooled.shape == (3, 64) and out.chol.shape == (3, 6, 6)
    eig = torch.linalg.eigvalsh(out.covariance)
    assert bool((eig > 0).all())
    out.covariance.sum().backward()
    assert model.levels[0].mlp[0].weight.grad.abs().sum() > 0
    # in eval mode (BatchNorm frozen) a scan's output does not depend on the others in its batch
    model.eval()
    with torch.no_grad():
        together = model(points, refl).chol
        alone = model(points[1:2], refl[1:2]).chol
    torch.testing.assert_close(together[1:2], alone, rtol=1e-5, atol=1e-7)


def test_model_without_point_features():
    model = PointNet2(small_config(in_features=0))
    assert model(torch.randn(2, 128, 3)).chol.shape == (2, 6, 6)
    with pytest.raises(ValueError):
        model(torch.randn(2, 128, 3), torch.rand(2, 128, 1))
