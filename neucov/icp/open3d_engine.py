"""The reference engine: Open3D's legacy point-to-plane registration_icp, one trial at a time.

Iteration counts. Open3D 0.20's RegistrationResult has only transformation, fitness,
inlier_rmse and correspondence_set: no iteration count and no convergence flag. Its ICP loop
(cpp/open3d/pipelines/registration/Registration.cpp, RegistrationICP) logs
"ICP Iteration #i: Fitness ..., RMSE ..." at Debug level once at the top of every iteration, and
Open3D's Python module routes its logger through Python's print. The engine therefore raises the
verbosity to Debug for the call, captures sys.stdout, and counts those lines: the count is the
number of transformation updates the loop made (from 1 to max_iteration), read from Open3D
itself rather than re-derived. A count equal to max_iteration means the loop hit the limit (it
may also have converged on that last step; Open3D does not tell the two apart). sys.stdout is
process-wide: whatever another thread prints during a call lands in the capture and is dropped,
so run the engine where nothing else prints (a worker process), or pass count_iterations=False.
Calls that count iterations take a process-wide lock, so threads of one process run their
trials one at a time.

Cost. registration_icp builds a KD-tree of the target and copies the source on every call; the
legacy API gives no way to keep them between calls, so the engine only avoids rebuilding the
Open3D point clouds.
"""

from __future__ import annotations

import contextlib
import io
import re
import threading
from collections.abc import Iterator

import numpy as np

from neucov.errors import NeucovError
from neucov.icp.engine import IcpBatchResult, IcpConfig, IcpProblem

_ITERATION_LINE = re.compile(r"ICP Iteration #(\d+):")


def _open3d():
    try:
        import open3d as o3d
    except ImportError as exc:  # libusb-1.0 missing is the usual cause on bare Debian images
        raise NeucovError(
            f"Open3D could not be imported ({exc}); install open3d and the system library "
            "libusb-1.0-0"
        ) from exc
    return o3d


#: One capture at a time per process: the verbosity and sys.stdout are process-wide, so two
#: interleaved blocks (two threads, or a frame abandoned at its time limit that is still
#: running beside the next) would restore each other's state and leave Open3D at Debug level
#: and sys.stdout redirected after both ended.
_CAPTURE = threading.Lock()


@contextlib.contextmanager
def _debug_log_into(o3d, log: io.StringIO) -> Iterator[None]:
    """Open3D's log, at Debug level, into `log` for the duration of the block."""
    with (
        _CAPTURE,
        contextlib.redirect_stdout(log),
        o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Debug),
    ):
        yield


def set_open3d_threads(n_threads: int) -> int:
    """Limit Open3D to n_threads CPU threads in the current process; returns the previous limit.

    Open3D 0.20 parallelises with oneAPI TBB, not OpenMP, so OMP_NUM_THREADS has no effect on
    it; open3d.utility.set_max_threads(n) bounds TBB's arena for the whole process (every later
    call, from every thread) until changed. 0 removes the limit. The returned value is the limit
    in force before (the hardware concurrency when none was set), for undoing the change.
    """
    if n_threads < 0:
        raise ValueError(f"set_open3d_threads: n_threads must be >= 0, got {n_threads}")
    o3d = _open3d()
    previous = int(o3d.utility.get_max_threads())
    o3d.utility.set_max_threads(int(n_threads))
    return previous


def set_single_thread() -> int:
    """One Open3D thread in this process (see :func:`set_open3d_threads`); returns the old limit.

    On a small machine Open3D's registration_icp was faster with one thread than with two
    (DESIGN.md), so Monte Carlo trials are parallelised across processes instead: call this at
    the start of each worker process.
    """
    return set_open3d_threads(1)


def point_clouds(problem: IcpProblem):
    """Open3D (source, target) point clouds of a problem: the scan, and the map with normals."""
    o3d = _open3d()
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(problem.scan_points))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(problem.map_points))
    target.normals = o3d.utility.Vector3dVector(problem.map_normals)
    return source, target


class Open3dEngine:
    """Point-to-plane ICP with Open3D's registration_icp, implementing IcpEngine.

    Parameters
    ----------
    params : correspondence distance and convergence criteria (ICPConvergenceCriteria).
    name : recorded with every covariance row.
    count_iterations : capture Open3D's debug log to count iterations (see the module
        docstring); when False, iterations are reported as -1.
    """

    def __init__(self, params: IcpConfig, name: str = "open3d", count_iterations: bool = True):
        self.params = params
        self.name = name
        self.backend_name = "open3d"
        self.count_iterations = count_iterations

    def register(self, problem: IcpProblem, T_map_scan_init: np.ndarray) -> IcpBatchResult:
        """Register the scan from each initial pose.

        Parameters
        ----------
        problem : scan (scan frame) and map with normals (map frame).
        T_map_scan_init : (n, 4, 4) initial poses.

        Returns
        -------
        IcpBatchResult with the n final T_map_scan, fitness, inlier_rmse and iterations.
        """
        o3d = _open3d()
        reg = o3d.pipelines.registration
        T_init = np.asarray(T_map_scan_init, dtype=np.float64)
        if T_init.ndim != 3 or T_init.shape[1:] != (4, 4):
            raise ValueError(f"Open3dEngine.register: expected (n, 4, 4) poses, got {T_init.shape}")
        p = self.params
        source, target = point_clouds(problem)
        estimation = reg.TransformationEstimationPointToPlane()
        criteria = reg.ICPConvergenceCriteria(
            relative_fitness=p.relative_fitness,
            relative_rmse=p.relative_rmse,
            max_iteration=p.max_iterations,
        )
        n = len(T_init)
        T_out = np.empty((n, 4, 4))
        fitness = np.empty(n)
        rmse = np.empty(n)
        iterations = np.full(n, -1, dtype=np.int64)
        for i in range(n):
            log = io.StringIO()
            with _debug_log_into(o3d, log) if self.count_iterations else contextlib.nullcontext():
                result = reg.registration_icp(
                    source, target, p.max_correspondence_m, T_init[i], estimation, criteria
                )
            if self.count_iterations:
                iterations[i] = len(_ITERATION_LINE.findall(log.getvalue()))
            T_out[i] = np.asarray(result.transformation)
            fitness[i] = result.fitness
            rmse[i] = result.inlier_rmse
        return IcpBatchResult(
            T_map_scan=T_out, fitness=fitness, inlier_rmse=rmse, iterations=iterations
        )
