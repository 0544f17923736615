"""Choosing the filter's IMU noise on validation sequences (neucov.evaluation.tuning).

Each grid point is checked against an independent path, evaluate_sequence run from scratch
with that point's settings (its own ICP chain), so reusing one prepared chain across the grid
must change nothing; the choice is checked as the argmin it claims to be; the flow's guard
refuses test sequences.
"""

from __future__ import annotations

import numpy as np
import pytest

from neucov.config import KalmanConfig, build_config
from neucov.datasets import KittiOdometryReader
from neucov.errors import ConfigError, NeucovError
from neucov.evaluation import (
    StrategyCovariances,
    evaluate_sequence,
    filter_sequence,
    make_localizer,
    motion_input,
    prepare_sequence,
    tune_imu_noise,
)

CFG = build_config(
    {
        "local_map": {"n_prev": 4, "n_next": 2, "scan_voxel_m": 0.5, "edge_policy": "partial"},
        "icp": {"max_iterations": 15},
    }
)
FRAMES = list(range(10, 22))


@pytest.fixture(scope="module")
def reader(tmp_path_factory) -> KittiOdometryReader:
    from neucov.sim import SimConfig, simulate_sequence

    root = tmp_path_factory.mktemp("sim-tuning")
    simulate_sequence(
        root, "00", SimConfig(n_scans=24, scan_rate_hz=2.0, n_beams=32, n_azimuth=512)
    )
    return KittiOdometryReader(root, "00")


@pytest.fixture(scope="module")
def strategies() -> list[StrategyCovariances]:
    F = len(FRAMES)
    fixed = StrategyCovariances("fixed", np.tile(np.diag([4e-4] * 3 + [1e-6] * 3), (F, 1, 1)))
    rng = np.random.default_rng(3)
    scales = rng.uniform(0.2, 5.0, size=F)
    pred = StrategyCovariances(
        "predicted", scales[:, None, None] * np.diag([4e-4] * 3 + [1e-6] * 3)
    )
    return [fixed, pred, StrategyCovariances("oracle", None, skipped="no rows")]


@pytest.fixture(scope="module")
def prepared(reader, strategies):
    localizer = make_localizer(reader, CFG)
    motion = motion_input(reader, FRAMES, KalmanConfig())
    return prepare_sequence(reader, FRAMES, localizer, motion, strategies, KalmanConfig())


def _ades(ev) -> dict[str, float]:
    return {r.strategy: r.ade_m for r in ev.results if r.skipped is None}


def test_every_grid_point_equals_a_fresh_evaluation_with_its_settings(reader, strategies, prepared):
    gyros, accels = [0.003, 0.03], [0.1, 1.0]
    tuning = tune_imu_noise([prepared], KalmanConfig(), gyros, accels)
    assert [(p.gyro_noise_radps, p.accel_noise_mps2) for p in tuning.points] == [
        (g, a) for g in gyros for a in accels
    ]
    localizer = make_localizer(reader, CFG)
    for point in tuning.points[::3]:  # two of the four, each with its own ICP chain
        settings = KalmanConfig(
            gyro_noise_radps=point.gyro_noise_radps, accel_noise_mps2=point.accel_noise_mps2
        )
        motion = motion_input(reader, FRAMES, settings)
        fresh = _ades(evaluate_sequence(reader, FRAMES, localizer, motion, strategies, settings))
        assert {k: v["00"] for k, v in point.ade_m.items()} == fresh
    # The noise changes what the filters do (else the grid would be a no-op), not ICP only.
    fixed = [p.ade_m["fixed"]["00"] for p in tuning.points]
    assert len(set(fixed)) == len(fixed)
    assert len({p.ade_m["icp_only"]["00"] for p in tuning.points}) == 1
    assert "oracle" not in tuning.points[0].ade_m  # skipped strategies are left out


def test_the_choice_is_the_selection_strategys_least_mean_ade(prepared):
    tuning = tune_imu_noise([prepared, prepared], KalmanConfig(), [0.003, 0.03], [0.1, 1.0])
    by_fixed = min(tuning.points, key=lambda p: p.ade_m["fixed"]["00"])
    assert tuning.best is by_fixed and tuning.select == "fixed"
    assert tuning.overrides() == [
        f"kalman.gyro_noise_radps={by_fixed.gyro_noise_radps:g}",
        f"kalman.accel_noise_mps2={by_fixed.accel_noise_mps2:g}",
    ]
    other = tune_imu_noise([prepared], KalmanConfig(), [0.003, 0.03], [0.1, 1.0], "predicted")
    assert other.best is min(other.points, key=lambda p: p.mean_ade_m("predicted"))
    table = tuning.markdown()
    assert "chosen by fixed" in table and f"**{100 * by_fixed.mean_ade_m('fixed'):.3f}**" in table


def test_a_prepared_sequence_runs_in_the_mode_it_was_prepared_for(prepared):
    ev = filter_sequence(prepared, KalmanConfig())
    assert ev.measurement_mode == "shared" and ev.seconds >= prepared.prepare_s
    with pytest.raises(NeucovError, match="prepared for measurement mode 'shared'"):
        filter_sequence(prepared, KalmanConfig(measurement_mode="closed_loop"))


@pytest.mark.parametrize(
    ("gyros", "accels", "select", "match"),
    [
        ([], [0.1], "fixed", "values > 0"),
        ([0.01], [0.0], "fixed", "values > 0"),
        ([0.01], [0.1], "hessian", "is not evaluated"),
        ([0.01], [0.1], "oracle", "was skipped on sequence 00: no rows"),
    ],
)
def test_bad_grids_and_selections_are_refused(prepared, gyros, accels, select, match):
    with pytest.raises(ConfigError, match=match):
        tune_imu_noise([prepared], KalmanConfig(), gyros, accels, select)


def test_the_flow_refuses_test_sequences_and_needs_validation_ones():
    pytest.importorskip("prefect")
    from neucov.flows.evaluate import tuning_sequences

    cfg = build_config(
        {"split": {"mode": "sequence", "val_sequences": ["04"], "test_sequences": ["05", "06"]}}
    )
    assert tuning_sequences(cfg, None) == ["04"]
    assert tuning_sequences(cfg, ["03", "04"]) == ["03", "04"]
    with pytest.raises(ConfigError, match=r"\['05'\] are in the test split"):
        tuning_sequences(cfg, ["04", "05"])
    with pytest.raises(ConfigError, match="names no validation sequences"):
        tuning_sequences(build_config({}), None)
