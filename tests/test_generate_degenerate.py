"""Acceptance: on the simulator's degenerate stretches the Monte Carlo covariance is large exactly
along the unobservable directions, as the physics says, and small on a street."""

import numpy as np
import pytest

from neucov.config import build_config
from neucov.datasets import KittiOdometryReader
from neucov.generation import ProblemBuilder
from neucov.generation import job as generate
from neucov.icp.factory import make_engine
from neucov.sim import SimConfig, simulate_sequence

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def long_drive(tmp_path_factory):
    # 2 Hz at 10 m/s: 120 scans cover 600 m, so the tunnel and the field are long enough that the
    # sensor (120 m range) does not see past their ends.
    root = tmp_path_factory.mktemp("long")
    settings = SimConfig(
        n_scans=120, seed=0, scan_rate_hz=2.0, speed_mps=10.0, n_beams=32, n_azimuth=512
    )
    result = simulate_sequence(root, "00", settings)
    return root, result.segments


def _middle(frames):
    runs, run = [], [frames[0]]
    for f in frames[1:]:
        if f == run[-1] + 1:
            run.append(f)
        else:
            runs.append(run)
            run = [f]
    runs.append(run)
    longest = max(runs, key=len)
    return longest[len(longest) // 2]


def test_tunnel_and_field_are_uncertain_along_their_free_axes(long_drive):
    root, segments = long_drive
    cfg = build_config(
        {
            "local_map": {"n_prev": 10, "n_next": 5, "scan_voxel_m": 0.4, "edge_policy": "partial"},
            "perturbation": {"n_trials": 24},
        }
    )
    reader = KittiOdometryReader(root, "00")
    builder = ProblemBuilder(reader, cfg.local_map, cfg.seed)
    engine = make_engine(cfg.icp, cfg.generation.icp_threads)
    std = {}
    for name in ("street", "tunnel", "field"):
        row, _ = generate.process_frame(_middle(segments[name]), builder, cfg, engine)
        std[name] = np.sqrt(np.diag(np.array(row["cov"]).reshape(6, 6)))
    var = {k: v**2 for k, v in std.items()}
    x, y, z, yaw = 0, 1, 2, 5
    # Tunnel: smooth walls constrain everything but the driving direction (LiDAR x).
    assert var["tunnel"][x] > 50 * var["street"][x], std
    assert std["tunnel"].argmax() == x, std
    assert var["tunnel"][x] > 100 * max(var["tunnel"][y], var["tunnel"][z]), std
    # Open field: ground only fixes z, roll and pitch; x, y and yaw are free.
    assert var["field"][x] > 50 * var["street"][x], std
    assert var["field"][y] > 50 * var["street"][y], std
    assert var["field"][yaw] > 50 * var["street"][yaw], std
    assert var["field"][x] > 100 * var["field"][z], std


def test_fast_engine_matches_open3d_on_the_degenerate_stretches(long_drive):
    """The fidelity bar on the simulator's tunnel and field: from identical initial poses, at
    least 99% of trials end within 1 cm and 0.05 deg of Open3D's result."""
    from neucov.generation import localmap, perturb
    from neucov.icp.engine import IcpConfig, IcpProblem
    from neucov.icp.fast_engine import FastEngine
    from neucov.icp.open3d_engine import Open3dEngine
    from neucov.lie import se3_exp, se3_inv, se3_log

    root, segments = long_drive
    reader = KittiOdometryReader(root, "00")
    params = IcpConfig()
    for name in ("tunnel", "field"):
        k = _middle(segments[name])
        frames = localmap.local_map_frames(k, list(reader.frames), 10, 5, "partial")
        scans = {f: reader.scan(f).points_velo for f in frames}
        poses = {f: reader.pose(f) for f in [k, *frames]}
        lmap = localmap.build_local_map(k, scans, poses, frames, localmap.LocalMapConfig())
        problem = IcpProblem(
            localmap.voxel_down_sample(reader.scan(k).points_velo, 0.4), lmap.points, lmap.normals
        )
        T0 = se3_exp(perturb.sample_perturbations(0, "00", k, 20, (1, 1, 1), (5, 5, 5)))
        ref = Open3dEngine(params).register(problem, T0).T_map_scan
        fast = FastEngine(params, device="native").register(problem, T0).T_map_scan
        gap = se3_log(se3_inv(ref) @ fast)
        close = (np.linalg.norm(gap[:, :3], axis=1) < 0.01) & (
            np.linalg.norm(gap[:, 3:], axis=1) < np.deg2rad(0.05)
        )
        assert close.mean() >= 0.99, (name, k, close.mean())
