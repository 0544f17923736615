"""PointNet++ with single-scale grouping (Qi et al., NeurIPS 2017) in plain torch, batched.

The operators follow the reference CUDA implementation (charlesq34/pointnet2, tf_ops):

- farthest point sampling starts from a given index (the reference: 0) and adds, at each step,
  the point farthest from those chosen (the first such point on ties);
- ball query returns, for every centre, the first ``nsample`` point indices in index order whose
  squared distance is below radius^2, padded by repeating the first one found;
- grouping gathers those neighbours, expresses their coordinates relative to the centre and
  divides them by the radius (so every level sees unit-scale inputs; the reference leaves them
  in metres, a choice that matters little but conditions LiDAR-scale radii better), and
  concatenates the neighbours' features.

A set-abstraction level applies a shared MLP (1x1 Conv2d, BatchNorm2d, ReLU) to each group and
max-pools over the group; the global level groups all points (absolute coordinates). The model
returns the global feature and the covariance head's Cholesky factor.

Input convention: a batch of B scans with the same number N of points, points (B, N, 3) in the
sensor frame [m], optional per-point features (B, N, C) (e.g. reflectance); the data loader
down-samples every scan to N points.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from neucov.learning.map_features import N_MAP_FEATURES
from neucov.models.head import DEFAULT_DIAG_FLOOR, covariance_from_cholesky, make_head

QUERY_CHUNK = 1 << 22  # distance-matrix entries per ball-query chunk


def farthest_point_sample(points: Tensor, n_samples: int, start: int | Tensor = 0) -> Tensor:
    """(B, S) int64 indices of S farthest-point samples of (B, N, 3) points.

    ``start`` is the first index, an int or (B,) tensor. The loop runs over the S samples (each
    step vectorised over batch and points), as the reference kernel does.
    """
    b, n, _ = points.shape
    if not 0 < n_samples <= n:
        raise ValueError(f"cannot sample {n_samples} of {n} points")
    idx = points.new_zeros((b, n_samples), dtype=torch.int64)
    current = torch.as_tensor(start, device=points.device).expand(b).clone()
    nearest = torch.full((b, n), torch.inf, dtype=points.dtype, device=points.device)
    rows = torch.arange(b, device=points.device)
    for s in range(n_samples):
        idx[:, s] = current
        d2 = (points - points[rows, current][:, None, :]).square().sum(-1)
        nearest = torch.minimum(nearest, d2)
        current = nearest.argmax(dim=1)  # argmax returns the first maximum, as the reference
    return idx


def ball_query(points: Tensor, centres: Tensor, radius: float, n_samples: int) -> Tensor:
    """(B, M, K) indices: the first K points (index order) within ``radius`` of each centre.

    points (B, N, 3), centres (B, M, 3); a centre with fewer than K neighbours repeats its first
    one; a centre with none gets index 0 (as the reference, whose output starts zeroed).
    """
    b, n, _ = points.shape
    m = centres.shape[1]
    out = torch.empty((b, m, n_samples), dtype=torch.int64, device=points.device)
    step = max(1, QUERY_CHUNK // max(1, b * n))
    order = torch.arange(n, device=points.device)
    for start in range(0, m, step):
        c = centres[:, start : start + step]
        d2 = (c[:, :, None, :] - points[:, None, :, :]).square().sum(-1)  # (B, m', N)
        # inside points keep their index, others get n; the K smallest are the first K inside
        keyed = torch.where(d2 < radius * radius, order, n)
        first = torch.topk(keyed, min(n_samples, n), dim=-1, largest=False, sorted=True).values
        if n_samples > n:
            first = torch.cat((first, first.new_full((*first.shape[:2], n_samples - n), n)), -1)
        head = first[..., :1]
        head = torch.where(head == n, 0, head)
        out[:, start : start + step] = torch.where(first == n, head, first)
    return out


def gather_points(values: Tensor, idx: Tensor) -> Tensor:
    """values (B, N, C) at idx (B, ...) -> (B, ..., C)."""
    b = values.shape[0]
    flat = idx.reshape(b, -1)
    picked = torch.gather(values, 1, flat[..., None].expand(-1, -1, values.shape[-1]))
    return picked.reshape(*idx.shape, values.shape[-1])


class SetAbstraction(nn.Module):
    """Sample ``n_centres`` by FPS, group ``n_samples`` within ``radius``, shared MLP, max-pool.

    ``n_centres=None`` is the global level: one group of all points, absolute coordinates.
    """

    def __init__(
        self,
        n_centres: int | None,
        radius: float,
        n_samples: int,
        in_channels: int,
        widths: Sequence[int],
    ):
        super().__init__()
        self.n_centres, self.radius, self.n_samples = n_centres, radius, n_samples
        layers: list[nn.Module] = []
        width = in_channels + 3
        for w in widths:
            layers += [nn.Conv2d(width, w, 1), nn.BatchNorm2d(w), nn.ReLU()]
            width = w
        self.mlp = nn.Sequential(*layers)
        self.out_channels = width

    def forward(self, points: Tensor, features: Tensor | None) -> tuple[Tensor, Tensor]:
        """points (B, N, 3), features (B, N, C) or None -> centres (B, M, 3), (B, M, C')."""
        if self.n_centres is None:
            centres = points.new_zeros((points.shape[0], 1, 3))
            grouped = points[:, None]  # (B, 1, N, 3)
            grouped_features = None if features is None else features[:, None]
        else:
            centres = gather_points(points, farthest_point_sample(points, self.n_centres))
            idx = ball_query(points, centres, self.radius, self.n_samples)
            grouped = (gather_points(points, idx) - centres[:, :, None]) / self.radius
            grouped_features = None if features is None else gather_points(features, idx)
        if grouped_features is not None:
            grouped = torch.cat((grouped, grouped_features), dim=-1)
        pooled = self.mlp(grouped.permute(0, 3, 1, 2)).amax(dim=-1)  # (B, C', M)
        return centres, pooled.transpose(1, 2)


@dataclass(frozen=True)
class PointNet2Config:
    """Single-scale-grouping levels for LiDAR scans of about ``n_points`` points (metres).

    Attributes
    ----------
    n_centres, radii, n_samples, widths : one entry per local level.
    global_widths : MLP of the global level (its last width is the feature size F).
    in_features : per-point input features (1 for reflectance, 0 for none).
    head_hidden, diag_floor : covariance head (see `neucov.models.head`).
    map_features : each point also carries its 6 prior-map features at the ICP result
        (`neucov.learning.map_features`) after its ``in_features``.
    """

    n_centres: tuple[int, ...] = (1024, 256, 64)
    radii: tuple[float, ...] = (1.0, 3.0, 8.0)
    n_samples: tuple[int, ...] = (32, 32, 32)
    widths: tuple[tuple[int, ...], ...] = ((32, 32, 64), (64, 64, 128), (128, 128, 256))
    global_widths: tuple[int, ...] = (256, 512, 1024)
    in_features: int = 1
    head_hidden: tuple[int, ...] = (256, 128)
    diag_floor: float = DEFAULT_DIAG_FLOOR
    closed_form_input: bool = False
    map_features: bool = False

    @property
    def point_channels(self) -> int:
        """Channels of each point's input features: ``in_features`` plus the map features."""
        return self.in_features + (N_MAP_FEATURES if self.map_features else 0)


@dataclass(frozen=True, eq=False)
class PointNet2Output:
    """pooled (B, F) global features; chol (B, 6, 6) factor L of Y_hat = L L^T."""

    pooled: Tensor
    chol: Tensor

    @property
    def covariance(self) -> Tensor:
        """(B, 6, 6) float64 Y_hat in [m^2, rad^2], twist order [u; omega]."""
        return covariance_from_cholesky(self.chol)


class PointNet2(nn.Module):
    """PointNet++ SSG backbone with the covariance head: (B, N, 3) points -> Y_hat factor."""

    def __init__(self, config: PointNet2Config | None = None):
        super().__init__()
        self.config = config = config or PointNet2Config()
        levels = zip(config.n_centres, config.radii, config.n_samples, config.widths, strict=True)
        self.levels = nn.ModuleList()
        channels = config.point_channels
        for n_centres, radius, n_samples, widths in levels:
            self.levels.append(SetAbstraction(n_centres, radius, n_samples, channels, widths))
            channels = self.levels[-1].out_channels
        self.levels.append(SetAbstraction(None, 1.0, 0, channels, config.global_widths))
        self.covariance_head = make_head(
            self.levels[-1].out_channels,
            config.head_hidden,
            config.diag_floor,
            config.closed_form_input,
        )

    def forward(
        self, points: Tensor, features: Tensor | None = None, closed_form: Tensor | None = None
    ) -> PointNet2Output:
        """points (B, N, 3) [m], features (B, N, in_features) or None; ``closed_form``
        (B, 6, 6) for the hybrid head (``config.closed_form_input``)."""
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
        want = self.config.point_channels
        if (features is None) != (want == 0) or (
            features is not None and features.shape[-1] != want
        ):
            got = None if features is None else tuple(features.shape)
            raise ValueError(f"expected {want} point features, got {got}")
        for level in self.levels:
            points, features = level(points, features)
        pooled = features[:, 0]
        return PointNet2Output(pooled, self.covariance_head(pooled, closed_form))
