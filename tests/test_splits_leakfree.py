"""Leak-free splits: held-out sequences, contiguous blocks with a buffer, the random split beside.

The leak check is brute force over the plan (every pair of frames of different splits), not the
planner's own bookkeeping, and the random split is shown to fail it.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from neucov.config import SplitConfig
from neucov.errors import NeucovError
from neucov.generation.splits import plan_splits, window_leaks


def _min_gap_between_splits(assignment) -> int:
    """The smallest frame distance between two frames of one sequence in different splits."""
    by_seq: dict[str, list[tuple[int, str]]] = {}
    for (s, f), name in assignment.items():
        by_seq.setdefault(s, []).append((f, name))
    gap = 10**9
    for items in by_seq.values():
        for f, a in items:
            for g, b in items:
                if a != b:
                    gap = min(gap, abs(f - g))
    return gap


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize(("n_prev", "n_next", "block"), [(20, 10, 50), (4, 2, 10), (10, 5, 7)])
def test_block_split_no_test_window_holds_a_training_frame(seed, n_prev, n_next, block):
    frames = list(range(5, 900))
    cfg = SplitConfig(mode="block", seed=seed, n_train=600, n_val=100, n_test=200,
                      block_frames=block)  # fmt: skip
    plan = plan_splits({"00": frames}, cfg, n_prev, n_next)
    counts = Counter(plan.assignment.values())
    assert counts["train"] > 0 and counts["val"] > 0 and counts["test"] > 0
    assert window_leaks(plan.assignment, n_prev, n_next, "test") == []
    assert window_leaks(plan.assignment, n_prev, n_next, "val") == []
    # Stronger: the windows of frames of different splits share no scan.
    assert _min_gap_between_splits(plan.assignment) > n_prev + n_next


def test_the_papers_random_split_leaks_and_stays_available():
    frames = list(range(0, 400))
    cfg = SplitConfig(mode="random", seed=0, n_train=200, n_val=50, n_test=100)
    plan = plan_splits({"00": frames}, cfg, 20, 10)
    assert Counter(plan.assignment.values()) == {"train": 200, "val": 50, "test": 100}
    leaks = window_leaks(plan.assignment, 20, 10, "test")
    assert len({k for k, _ in leaks}) == 100  # every test frame has training scans in its map


def test_sequence_split_holds_out_whole_sequences():
    cands = {s: list(range(10, 60)) for s in ("00", "01", "02", "03", "04", "05")}
    cfg = SplitConfig(mode="leak_free", seed=4, n_train=10_000, n_val=2_500, n_test=2_500)
    plan = plan_splits(cands, cfg, 4, 2)
    seq_splits: dict[str, set[str]] = {}
    for (s, _), name in plan.assignment.items():
        seq_splits.setdefault(s, set()).add(name)
    assert all(len(v) == 1 for v in seq_splits.values())
    assert Counter(next(iter(v)) for v in seq_splits.values()) == {"train": 4, "val": 1, "test": 1}
    assert len(plan.assignment) == 300  # caps above what exists: every frame is used
    explicit = plan_splits(
        cands, SplitConfig(mode="sequence", val_sequences=("01",), test_sequences=("04", "05")),
        4, 2,
    )  # fmt: skip
    assert {s for (s, _), n in explicit.assignment.items() if n == "test"} == {"04", "05"}
    assert {s for (s, _), n in explicit.assignment.items() if n == "val"} == {"01"}
    # A run over a subset of the sequences gives each the split of the full plan.
    subset = plan_splits({"04": cands["04"], "02": cands["02"]}, SplitConfig(
        mode="sequence", val_sequences=("01",), test_sequences=("04", "05")), 4, 2)  # fmt: skip
    assert {explicit.assignment[k] for k in subset.assignment} == {"test", "train"}
    assert all(subset.assignment[k] == explicit.assignment[k] for k in subset.assignment)


def test_leak_free_with_one_sequence_is_blocks_and_caps_hold():
    cfg = SplitConfig(mode="leak_free", seed=0, n_train=30, n_val=10, n_test=10, block_frames=12)
    plan = plan_splits({"00": list(range(200))}, cfg, 4, 2)
    counts = Counter(plan.assignment.values())
    assert counts["train"] <= 30 and counts["val"] <= 10 and counts["test"] <= 10
    assert min(counts.values()) > 0
    assert _min_gap_between_splits(plan.assignment) > 6


def test_plan_is_a_pure_function_of_candidates_config_and_window():
    cands = {"00": list(range(300))}
    cfg = SplitConfig(mode="block", seed=7, n_train=200, n_val=40, n_test=60, block_frames=25)
    a = plan_splits(cands, cfg, 4, 2)
    b = plan_splits({"00": list(reversed(range(300)))}, cfg, 4, 2)
    assert a.assignment == b.assignment
    c = plan_splits(cands, cfg.model_copy(update={"seed": 8}), 4, 2)
    assert a.assignment != c.assignment
    # A wider window only ever widens the buffer.
    d = plan_splits(cands, cfg, 20, 10)
    assert _min_gap_between_splits(d.assignment) > 30
    assert np.all([k in a.assignment for k in d.assignment if d.assignment[k] == "test"])


def test_too_few_units_for_the_splits_is_an_error():
    with pytest.raises(NeucovError, match="cannot hold"):
        cfg = SplitConfig(mode="block", block_frames=10, n_train=5, n_val=2, n_test=2)
        plan_splits({"00": list(range(10))}, cfg, 1, 1)
