"""A dataset's split plan survives growth: it is stored with the config's rows, frames that join
later are placed by the plan's rule or refused with the override that re-plans, and a profile's
test drives cannot change once it has rows (pre-registration)."""

import shutil

import pytest

from neucov.config import build_config, deep_update
from neucov.datasets import KittiOdometryReader
from neucov.generation import job as generate
from neucov.generation.splits import (
    SplitConfig,
    SplitPlanError,
    decode_candidates,
    encode_candidates,
    plan_splits,
    stored_plan,
)


def test_candidates_round_trip_through_their_runs():
    cands = {"00": [0, 1, 2, 5, 7, 8, 9], "01": [], "02": [4]}
    assert decode_candidates(encode_candidates(cands)) == cands


def test_named_held_out_sequences_grow_by_their_listing():
    split = SplitConfig(mode="sequence", n_train=15, n_val=100, n_test=100, seed=3,
                        val_sequences=("04",), test_sequences=("05", "08"))  # fmt: skip
    first = {s: list(range(20)) for s in ("00", "02", "04", "05")}
    grown = {**first, "01": list(range(10)), "08": list(range(12)), "00": list(range(25))}
    base = plan_splits(first, split, 4, 2)
    plan, unplaced = stored_plan(first, grown, split, 4, 2)
    assert unplaced == {}
    # Every frame of the first draw keeps its split (or its absence: the train cap left some out).
    old = {(s, f) for s, fr in first.items() for f in fr}
    assert {k: v for k, v in plan.assignment.items() if k in old} == base.assignment
    assert all(plan.assignment[("01", f)] == "train" for f in range(10))
    assert all(plan.assignment[("08", f)] == "test" for f in range(12))
    assert all(plan.assignment[("00", f)] == "train" for f in range(20, 25))
    # A full re-plan over the grown dataset would have moved frames: what the stored plan avoids.
    full = plan_splits(grown, split, 4, 2).assignment
    assert any(full.get(k) != v for k, v in base.assignment.items())


def test_a_random_plan_refuses_new_sequences_and_names_the_override():
    cfg = build_config({"split": {"n_train": 12, "n_val": 4, "n_test": 6}})
    first = {"00": list(range(4, 28))}
    grown = {**first, "01": list(range(4, 28))}
    with pytest.raises(SplitPlanError, match=r"sequence 01 frames 4\.\.27 joined") as err:
        generate.plan_generation(grown, cfg, None, first)
    assert err.value.replan == "split.seed=1" and "-s 00" in str(err.value)
    # The planned sequence alone runs, with the splits of the first draw.
    shards, counts = generate.plan_generation(grown, cfg, {"00": None}, first)
    want = generate.plan_generation(first, cfg)[0]
    assert [(s.frames, s.splits) for s in shards] == [(s.frames, s.splits) for s in want]
    assert counts == {"train": 12, "val": 4, "test": 6}


@pytest.fixture
def two_drives(sim_root, tmp_path):
    """The simulated drive as sequences 00 and 01 (01 added later by the tests)."""
    root = tmp_path / "sim"
    shutil.copytree(sim_root, root)
    return root


def _add_drive(root, name):
    shutil.copytree(root / "sequences" / "00", root / "sequences" / name)
    shutil.copy(root / "poses" / "00.txt", root / "poses" / f"{name}.txt")


def _readers(root):
    names = sorted(p.name for p in (root / "sequences").iterdir())
    return {s: KittiOdometryReader(root, s) for s in names}


CFG = {
    "profile": "test",
    "local_map": {"n_prev": 4, "n_next": 2, "scan_voxel_m": 0.5, "edge_policy": "partial"},
    "perturbation": {"n_trials": 4},
    "icp": {"max_iterations": 10},
    "split": {"n_train": 12, "n_val": 4, "n_test": 6},
    "generation": {"task_runner": "sequential", "shard_size": 2},
}


def _generate(root, roots, cfg, sequences, frames):
    """What the flow does, shard by shard in this process: plan against the tables, store the
    plan, run the shards."""
    readers = _readers(root)
    ranges = {sequences[0]: frames} if frames else None
    shards, counts = generate.plan(readers, cfg, sequences, ranges, table_roots=roots)
    generate.record_split_plan(roots, cfg, generate.dataset_candidates(readers, cfg))
    for shard in shards:
        generate.process_shard(readers[shard.sequence], shard, cfg, roots)
    return shards, counts


@pytest.mark.slow
def test_a_grown_dataset_keeps_its_plan_or_is_refused(two_drives, tmp_path):
    roots = {n: tmp_path / "tables" / n for n in generate.TABLES}
    cfg = build_config(CFG)
    first, counts = _generate(two_drives, roots, cfg, ["00"], (10, 13))
    assert counts == {"train": 12, "val": 4, "test": 6}
    _add_drive(two_drives, "01")
    readers = _readers(two_drives)
    with pytest.raises(SplitPlanError, match="sequence 01 frames") as err:
        generate.plan(readers, cfg, None, None, table_roots=roots)
    assert err.value.replan == "split.seed=1"
    # The planned sequence still runs, with the rows' splits (no traceback, no mixed plans).
    again, counts = generate.plan(readers, cfg, ["00"], {"00": (10, 13)}, table_roots=roots)
    assert [(s.frames, s.splits) for s in again] == [(s.frames, s.splits) for s in first]
    assert counts == {"train": 12, "val": 4, "test": 6}
    # The override the message names draws a new plan over both drives, its own hash.
    replanned = build_config(deep_update(CFG, {"split": {"seed": 1}}))
    shards, counts = generate.plan(readers, replanned, None, None, table_roots=roots)
    assert sum(counts.values()) == 22 and {s.sequence for s in shards} == {"00", "01"}


@pytest.mark.slow
def test_test_drives_are_fixed_once_a_profile_has_rows(two_drives, tmp_path):
    _add_drive(two_drives, "01")
    roots = {n: tmp_path / "tables" / n for n in generate.TABLES}
    held_out = deep_update(CFG, {"split": {"mode": "sequence", "test_sequences": ["01"]}})
    cfg = build_config(held_out)
    # A plan stored, but no row yet: the test drives may still change.
    readers = _readers(two_drives)
    generate.record_split_plan(roots, cfg, generate.dataset_candidates(readers, cfg))
    other = build_config(deep_update(held_out, {"split": {"test_sequences": ["00"]}}))
    generate.plan(readers, other, None, None, table_roots=roots)
    _generate(two_drives, roots, cfg, ["01"], (10, 10))
    with pytest.raises(SplitPlanError) as err:
        generate.plan(readers, other, None, None, table_roots=roots)
    text = str(err.value)
    assert "['01']" in text and "['00']" in text and "--data-root" in text
    assert "NEUCOV_TABLES_ROOT" in text
    # Other settings of the same profile keep the same drives: allowed.
    more = build_config(deep_update(held_out, {"perturbation": {"n_trials": 5}}))
    generate.plan(readers, more, None, None, table_roots=roots)
    # Another profile, or a new tables root, is another dataset.
    demo = build_config(deep_update(held_out, {"profile": "demo", "split": {"test_sequences":
                        ["00"]}}))  # fmt: skip
    generate.plan(readers, demo, None, None, table_roots=roots)
    fresh = {n: tmp_path / "fresh" / n for n in generate.TABLES}
    generate.plan(readers, other, None, None, table_roots=fresh)
    assert not (tmp_path / "fresh").exists()  # planning reads only
