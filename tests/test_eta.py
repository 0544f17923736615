"""The plan's ETA on a fresh data root: timed on real scans of the run, or a labelled range."""

import pytest
from test_generate import TEST_CFG

from neucov import tables
from neucov.config import build_config, deep_update
from neucov.datasets import KittiOdometryReader
from neucov.generation import eta
from neucov.generation import job as generate

# The generation tests' small config, with enough trials to time the per-trial cost.
CFG = deep_update(TEST_CFG, {"perturbation": {"n_trials": 24}})


def _roots(tmp_path):
    return {n: str(tmp_path / "tables" / n) for n in generate.TABLES}


def _plan(reader, cfg, frames=(5, 12)):
    return generate.plan({"00": reader}, cfg, ["00"], {"00": frames})[0]


def test_fresh_root_eta_is_timed_on_a_scan_and_agrees_with_the_run(sim_root, tmp_path):
    cfg = build_config(CFG)
    reader = KittiOdometryReader(sim_root, "00")
    roots = _roots(tmp_path)
    shards = _plan(reader, cfg)
    plan = eta.dry_run({"00": reader}, shards, cfg, roots)
    fixed_guess = generate.dry_run(shards, cfg, roots)  # per-trial and per-map constants
    assert "timed on 1 scan(s)" in plan.rate_source and plan.parallel == 1
    # The probe wrote nothing: the run starts from an empty root.
    assert tables.read(roots["covariances"], "covariances").num_rows == 0
    assert plan.eta_s == pytest.approx(plan.todo * plan.seconds_per_scan)
    # What the scans then take, measured by the generation itself (its frame_seconds).
    for shard in shards:
        generate.process_shard(reader, shard, cfg, roots)
    rows = tables.read(roots["covariances"], "covariances").to_pylist()
    measured = sum(r["frame_seconds"] for r in rows)
    assert len(rows) == plan.todo == 8
    assert measured / 2.5 < plan.eta_s < measured * 2.5, (plan.eta_s, measured)
    # The band can fail: the constants for paper-size KITTI scans miss it on these small scans.
    assert not measured / 2.5 < fixed_guess.eta_s < measured * 2.5, fixed_guess.eta_s
    # Once rows of the configuration are there, the plan is timed from them, not probed.
    again = eta.dry_run({"00": reader}, shards, cfg, roots)
    assert again.todo == 0


def test_probe_tells_the_cost_per_scan_from_the_cost_per_trial(sim_root):
    cfg = build_config(deep_update(CFG, {"local_map": {"pose_noise_m": 0.01, "map_draws": 3}}))
    reader = KittiOdometryReader(sim_root, "00")
    t = eta.time_one_scan(reader, 10, cfg, n_probe=8)
    assert t.n_probe == 3 + 8 and t.trial_s > 0 and t.fixed_s > 0
    assert t.seconds_per_scan(300) == pytest.approx(t.fixed_s + 300 * t.trial_s)
    # Against the trials' own clock at another count: the frame's trial time at 24 trials.
    _, trials_24 = eta._process(reader, 10, cfg, 24, generate.make_engine(cfg.icp))
    assert trials_24 / 2.5 < 24 * t.trial_s < trials_24 * 2.5, (trials_24, t.trial_s)


def test_no_scan_to_time_gives_a_labelled_range(sim_copy, tmp_path):
    cfg = build_config(CFG)
    reader = KittiOdometryReader(sim_copy, "00")
    shards = _plan(reader, cfg)
    for path in (sim_copy / "sequences" / "00" / "velodyne").glob("*.bin"):
        path.write_bytes(b"\0" * 7)  # not a whole point: every scan is unreadable
    plan = eta.dry_run({"00": reader}, shards, cfg, _roots(tmp_path))
    lo, hi = plan.eta_range_s
    n = cfg.perturbation.n_trials
    low_trial, high_trial = eta.TRIAL_S_RANGE["open3d"]
    assert lo == pytest.approx(8 * (n * low_trial + eta.MAP_S_RANGE[0]))
    assert hi == pytest.approx(8 * (n * high_trial + eta.MAP_S_RANGE[1]))
    text = plan.markdown()
    assert "between" in text and "no scan could be read" in text and "about" not in text


def test_parallel_scans_are_bounded_by_the_cores_here_only():
    def cfg(**gen):
        return build_config(deep_update(CFG, {"generation": gen}))

    assert eta.parallel_scans(cfg(task_runner="threads", max_workers=8), cpus=2) == 2
    assert eta.parallel_scans(cfg(task_runner="processes", max_workers=8, icp_threads=2), 8) == 4
    assert eta.parallel_scans(cfg(task_runner="sequential", max_workers=8), cpus=8) == 1
    remote = cfg(task_runner="dask", max_workers=16, dask_address="tcp://x:8786")
    assert eta.parallel_scans(remote, cpus=2) == 16
