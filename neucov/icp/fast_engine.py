"""Fast engine: all n trials of one scan against one map, exactly Open3D's point-to-plane ICP.

The algorithm is Open3D 0.20's legacy RegistrationICP with TransformationEstimationPointToPlane,
step for step: correspondences at the current pose (nearest map point, kept when d^2 < r^2),
fitness = inliers / scan points and inlier_rmse = sqrt(sum d^2 / inliers), then the update
x = LDLT(JTJ)^-1 (-JTr) in Open3D's order [omega; t] (Eigen's pivoting and its pseudo-inverse of D),
turned into a matrix by Open3D's Euler composition Rz Ry Rx (not exp) and left-multiplied; the
loop stops after max_iterations updates or when fitness and rmse both change by less than the
relative criteria; with no correspondence the update is the identity. Only the search differs:
the exact uniform grid of neucov.icp.nn_grid instead of a KD-tree (same neighbours, ties aside).

What all trials share (the grid, the map arrays, the scan) is built once per problem. Backends:
- "native": a C++/OpenMP kernel, one trial per thread, with the exact neighbour-reuse rule (a point
  that moved less than its distance to every bisector plane between its nearest map point and
  the others keeps its neighbour, across a thread's trials too, and the previous trial's last
  searches certify where it converged, where most trials end; a point that moved more than
  0.1 m since its last search searches for the nearest point only, with a cheaper bound),
  memory O(threads x scan points).
- torch ("cuda", "cpu", any torch device): trials batched into tensors, chunked so that at most
  ``max_batch_queries`` point queries are live at once.
``device="auto"`` takes CUDA when torch sees a GPU, else "native", else torch on the CPU (logged).
"""

from __future__ import annotations

import logging
import os
import warnings
import weakref

import numpy as np
import torch

from neucov.errors import NeucovError
from neucov.icp.engine import IcpBatchResult, IcpConfig, IcpProblem
from neucov.icp.nn_grid import DEFAULT_CELL_M, DEFAULT_EXTRA_M, NnGrid, TorchGrid, build_grid

log = logging.getLogger(__name__)


class FastEngine:
    """Batched exact point-to-plane ICP, implementing IcpEngine.

    Parameters
    ----------
    params : correspondence distance and convergence criteria, as for Open3D.
    device : "auto", "native" (C++/OpenMP) or a torch device ("cuda", "cuda:1", "cpu").
    n_threads : OpenMP threads of the native backend (default: all cores).
    name : recorded with every covariance row.
    cell_m, extra_m : grid cell side and list widening, metres (see nn_grid).
    reuse : native backend only; the exact neighbour-reuse rule (results are unchanged by it).
    max_batch_queries : torch backend only; trials x scan points processed at once.
    """

    def __init__(
        self,
        params: IcpConfig,
        device: str = "auto",
        n_threads: int | None = None,
        name: str = "fast",
        *,
        cell_m: float = DEFAULT_CELL_M,
        extra_m: float = DEFAULT_EXTRA_M,
        reuse: bool = True,
        max_batch_queries: int | None = None,
    ):
        self.params = params
        self.name = name
        self.n_threads = n_threads or os.cpu_count() or 1
        self.cell_m, self.extra_m, self.reuse = cell_m, extra_m, reuse
        self.backend = self._resolve(device)
        if params.coarse_stride and self.backend != "native":
            raise NeucovError(
                f"FastEngine: icp.coarse_stride={params.coarse_stride} needs the native kernel, "
                f"and this engine runs on {self.backend!r}; set icp.coarse_stride=0"
            )
        on_gpu = self.backend != "native" and torch.device(self.backend).type == "cuda"
        self.max_batch_queries = max_batch_queries or (40_000_000 if on_gpu else 2_000_000)
        self._cache: tuple[weakref.ref, NnGrid, TorchGrid | None] | None = None
        self.last_stats: dict[str, float] = {}

    @staticmethod
    def _resolve(device: str) -> str:
        if device == "auto":
            if torch.cuda.is_available():
                return "cuda"
            device = "native"
        if device == "native":
            from neucov.icp._native.build import NativeBuildError, load

            try:
                load()
                return "native"
            except NativeBuildError as exc:
                msg = (
                    f"fast ICP: the native kernel is unavailable ({exc}); falling back to torch "
                    "on the CPU, several times SLOWER. Install a C++ compiler (g++) or a wheel "
                    "with the prebuilt kernel. Rows record engine_backend='torch:cpu'."
                )
                log.error(msg)
                warnings.warn(msg, RuntimeWarning, stacklevel=3)
                return "cpu"
        try:
            torch.device(device)
        except RuntimeError as exc:
            raise NeucovError(f"FastEngine: unknown device {device!r}") from exc
        return device

    @property
    def backend_name(self) -> str:
        """What runs the trials, as the tables record it: "native", "torch:cpu", "torch:cuda"."""
        return "native" if self.backend == "native" else f"torch:{self.backend}"

    def grid(self, problem: IcpProblem) -> NnGrid:
        """The problem's search structure, built once and kept for repeated calls.

        The cache holds a weak reference to the problem and compares identity (an id() alone
        would be reused by the next problem once this one is freed, silently pairing a new scan
        with an old map); it is dropped when the problem is freed, so a generation job never
        holds the last frame's grid while it builds the next frame's local map.
        """
        if self._cache is None or self._cache[0]() is not problem:
            self._cache = None  # free the previous map's grid before building this one
            g = build_grid(
                problem.map_points, problem.map_normals, self.params.max_correspondence_m,
                self.cell_m, self.extra_m, backend="native" if self.backend == "native" else "auto",
            )  # fmt: skip
            tg = None if self.backend == "native" else g.to_torch(self.backend)
            self._cache = (weakref.ref(problem, self._forget), g, tg)
        return self._cache[1]

    def _forget(self, ref: weakref.ref) -> None:
        if self._cache is not None and self._cache[0] is ref:
            self._cache = None

    def register(self, problem: IcpProblem, T_map_scan_init: np.ndarray) -> IcpBatchResult:
        """Run one ICP per initial pose.

        problem : scan (N, 3) in the scan frame, map points and normals (M, 3) in the map frame.
        T_map_scan_init : (n, 4, 4) initial poses.
        Returns the n results in the same order.
        """
        T0 = np.asarray(T_map_scan_init, dtype=np.float64)
        if T0.ndim != 3 or T0.shape[1:] != (4, 4):
            raise NeucovError(f"FastEngine.register: expected (n, 4, 4) poses, got {T0.shape}")
        r = self.params.max_correspondence_m
        if r <= 0:
            raise NeucovError(f"FastEngine: max_correspondence_m must be > 0, got {r}")
        grid = self.grid(problem)
        if self.backend == "native":
            return self._register_native(grid, problem, T0)
        return self._register_torch(self._cache[2], problem, T0)

    def _register_native(self, grid: NnGrid, problem: IcpProblem, T0: np.ndarray):
        from neucov.icp._native.build import load

        lib = load()
        p = self.params
        S = spatial_order(problem.scan_points)
        T0 = np.ascontiguousarray(T0)
        n = len(T0)
        T = np.empty_like(T0)
        fitness, rmse = np.empty(n), np.empty(n)
        iters = np.empty(n, dtype=np.int32)
        stats = np.zeros(4, dtype=np.int64)
        lib.ncg_icp(
            grid.native_struct, S.ctypes.data, len(S), T0.ctypes.data, n,
            p.max_correspondence_m, p.max_iterations, p.relative_fitness, p.relative_rmse,
            int(self.reuse), self.n_threads, p.coarse_stride,
            T.ctypes.data, fitness.ctypes.data, rmse.ctypes.data, iters.ctypes.data,
            stats.ctypes.data,
        )  # fmt: skip
        self.last_stats = {
            "passes": int(stats[0]),
            "searches": int(stats[1]),
            "point_visits": int(stats[2]),
            "reuse_fraction": 1.0 - stats[1] / max(int(stats[2]), 1),
            "coarse_restarts": int(stats[3]),
        }
        return IcpBatchResult(T, fitness, rmse, iters.astype(np.int64))

    def _register_torch(self, tg: TorchGrid, problem: IcpProblem, T0: np.ndarray):
        S = torch.as_tensor(problem.scan_points, dtype=torch.float64, device=tg.device)
        chunk = max(1, self.max_batch_queries // max(len(S), 1))
        outs = [
            _icp_torch(tg, S, torch.as_tensor(T0[s : s + chunk], device=tg.device), self.params)
            for s in range(0, len(T0), chunk)
        ]
        T, fit, rmse, it = (torch.cat([o[k] for o in outs]).cpu().numpy() for k in range(4))
        self.last_stats = {"passes": float("nan"), "reuse_fraction": 0.0}
        return IcpBatchResult(T, fit, rmse, it)


def spatial_order(points: np.ndarray, cell_m: float = 1.0) -> np.ndarray:
    """The points (N, 3) reordered along a Morton curve of ``cell_m`` cells (a C-contiguous copy).

    Consecutive queries then fall in neighbouring grid cells, so the grid stays in cache; the
    order changes only the rounding of the sums (Open3D sums in scan order).
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        return np.ascontiguousarray(p)
    cells = np.floor((p - p.min(axis=0)) / cell_m).astype(np.int64)
    code = np.zeros(len(p), dtype=np.int64)
    for bit in range(20):
        for a in range(3):
            code |= ((cells[:, a] >> bit) & 1) << (3 * bit + a)
    return np.ascontiguousarray(p[np.argsort(code, kind="stable")])


def _pass(tg: TorchGrid, S: torch.Tensor, T: torch.Tensor):
    """Correspondences, fitness, rmse and the Gauss-Newton system of B poses at once.

    S : (N, 3) scan frame; T : (B, 4, 4). Returns fitness (B,), rmse (B,), count (B,),
    JTJ (B, 6, 6) and JTr (B, 6) in Open3D's order [omega; t].
    """
    B, N = T.shape[0], S.shape[0]
    q = (S @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]).reshape(-1, 3)
    j, d2 = tg.nearest(q)
    ok = j >= 0
    jj = torch.where(ok, j, torch.zeros_like(j))
    p, nrm = tg.map_points[jj], tg.map_normals[jj]
    w = ok.to(torch.float64)
    res = ((q - p) * nrm).sum(dim=1) * w
    J = torch.cat([torch.linalg.cross(q, nrm, dim=1), nrm], dim=1) * w[:, None]
    J, res = J.reshape(B, N, 6), res.reshape(B, N)
    count = ok.reshape(B, N).sum(dim=1)
    err2 = torch.where(ok, d2, torch.zeros_like(d2)).reshape(B, N).sum(dim=1)
    JTJ = torch.einsum("bni,bnj->bij", J, J)
    JTr = torch.einsum("bni,bn->bi", J, res)
    fitness = count.to(torch.float64) / N
    rmse = torch.where(count > 0, torch.sqrt(err2 / count.clamp(min=1)), torch.zeros_like(err2))
    return fitness, rmse, count, JTJ, JTr


def _icp_torch(tg: TorchGrid, S: torch.Tensor, T0: torch.Tensor, params: IcpConfig):
    """Open3D's ICP loop for a batch of B initial poses (B, 4, 4); returns T, fitness, rmse, it."""
    T = T0.clone()
    B = T.shape[0]
    fitness, rmse, count, JTJ, JTr = _pass(tg, S, T)
    iters = torch.zeros(B, dtype=torch.int64, device=T.device)
    live = torch.arange(B, device=T.device)
    for i in range(params.max_iterations):
        x = ldlt_solve_batched(JTJ, -JTr)
        U = open3d_vec6_to_matrix(x)
        eye = torch.eye(4, dtype=torch.float64, device=T.device).expand_as(U)
        U = torch.where((count > 0)[:, None, None], U, eye)
        T[live] = U @ T[live]
        iters[live] = i + 1
        f0, e0 = fitness[live], rmse[live]
        f1, e1, count, JTJ, JTr = _pass(tg, S, T[live])
        fitness[live], rmse[live] = f1, e1
        going = ~(
            ((f0 - f1).abs() < params.relative_fitness) & ((e0 - e1).abs() < params.relative_rmse)
        )
        live, count, JTJ, JTr = live[going], count[going], JTJ[going], JTr[going]
        if live.numel() == 0:
            break
    return T, fitness, rmse, iters


def ldlt_solve_batched(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """x = A^-1 b for (B, 6, 6) symmetric A, as Eigen's LDLT solves it (Open3D's solver).

    Diagonal pivoting on the largest remaining original diagonal entry, left-looking updates, and
    a pseudo-inverse of D (a zero pivot gives a zero component), so an exactly degenerate direction
    (a corridor's axis) gets no motion, as in Open3D. b : (B, 6); returns (B, 6).
    """
    A = A.clone()
    Bn, n = A.shape[0], A.shape[1]
    rows = torch.arange(Bn, device=A.device)
    transp = torch.empty((Bn, n), dtype=torch.int64, device=A.device)
    zero_all = torch.zeros(Bn, dtype=torch.bool, device=A.device)
    for k in range(n):
        diag = A.diagonal(dim1=1, dim2=2)[:, k:].abs()
        big = k + torch.argmax(diag, dim=1)  # first maximum, as Eigen's maxCoeff
        transp[:, k] = big
        perm = torch.arange(n, device=A.device).repeat(Bn, 1)
        perm[rows, k], perm[rows, big] = big, k
        A = A.gather(1, perm[:, :, None].expand(-1, n, n)).gather(
            2, perm[:, None, :].expand(-1, n, n)
        )
        if k > 0:
            temp = A.diagonal(dim1=1, dim2=2)[:, :k] * A[:, k, :k]
            A[:, k, k] -= (A[:, k, :k] * temp).sum(dim=1)
            A[:, k + 1 :, k] -= (A[:, k + 1 :, :k] @ temp[:, :, None])[:, :, 0]
        akk = A[:, k, k]
        valid = akk.abs() > 0
        if k == 0:
            zero_all = ~valid
        A[:, k + 1 :, k] = torch.where(
            valid[:, None],
            A[:, k + 1 :, k] / torch.where(valid, akk, 1.0)[:, None],
            A[:, k + 1 :, k],
        )
    y = b.clone()
    for k in range(n):
        yk, yt = y[:, k].clone(), y[rows, transp[:, k]].clone()
        y[:, k], y[rows, transp[:, k]] = yt, yk
    L = torch.tril(A, diagonal=-1)
    for i in range(n):
        y[:, i] -= (L[:, i, :i] * y[:, :i]).sum(dim=1)
    d = A.diagonal(dim1=1, dim2=2)
    tiny = torch.finfo(torch.float64).tiny
    y = torch.where(d.abs() > tiny, y / torch.where(d.abs() > tiny, d, 1.0), torch.zeros_like(y))
    for i in range(n - 1, -1, -1):
        y[:, i] -= (L[:, i + 1 :, i] * y[:, i + 1 :]).sum(dim=1)
    for k in range(n - 1, -1, -1):
        yk, yt = y[:, k].clone(), y[rows, transp[:, k]].clone()
        y[:, k], y[rows, transp[:, k]] = yt, yk
    return torch.where(zero_all[:, None], torch.zeros_like(y), y)


def open3d_vec6_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """Open3D's TransformVector6dToMatrix4d for (B, 6) x = [omega; t]: R = Rz(x2) Ry(x1) Rx(x0).

    Computed as Eigen does it, through the quaternion product qz qy qx. Returns (B, 4, 4).
    """
    h = 0.5 * x[:, :3]
    c, s = torch.cos(h), torch.sin(h)
    z = torch.zeros_like(c[:, 0])
    qz = torch.stack([c[:, 2], z, z, s[:, 2]], dim=1)
    qy = torch.stack([c[:, 1], z, s[:, 1], z], dim=1)
    qx = torch.stack([c[:, 0], s[:, 0], z, z], dim=1)
    q = _qmul(_qmul(qz, qy), qx)
    w, qx_, qy_, qz_ = q.unbind(dim=1)
    tx, ty, tz = 2 * qx_, 2 * qy_, 2 * qz_
    R = torch.stack(
        [
            1 - (ty * qy_ + tz * qz_), ty * qx_ - tz * w, tz * qx_ + ty * w,
            ty * qx_ + tz * w, 1 - (tx * qx_ + tz * qz_), tz * qy_ - tx * w,
            tz * qx_ - ty * w, tz * qy_ + tx * w, 1 - (tx * qx_ + ty * qy_),
        ],
        dim=1,
    ).reshape(-1, 3, 3)  # fmt: skip
    U = torch.zeros((x.shape[0], 4, 4), dtype=x.dtype, device=x.device)
    U[:, :3, :3], U[:, :3, 3], U[:, 3, 3] = R, x[:, 3:], 1.0
    return U


def _qmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    aw, ax, ay, az = a.unbind(dim=1)
    bw, bx, by, bz = b.unbind(dim=1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by + ay * bw + az * bx - ax * bz,
            aw * bz + az * bw + ax * by - ay * bx,
        ],
        dim=1,
    )
