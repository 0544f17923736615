"""assign_splits: disjoint, exact counts, seeded, independent of key order, scaled when short."""

from __future__ import annotations

import random
from collections import Counter

import numpy as np
import pytest

from neucov.errors import NeucovError
from neucov.generation.splits import assign_splits, scaled_counts


def _keys(n_per_seq: int = 40) -> list[tuple[str, int]]:
    return [(seq, f) for seq in ("00", "05", "07") for f in range(0, 3 * n_per_seq, 3)]


def test_exact_counts_disjoint_and_subset():
    keys = _keys()
    plan = assign_splits(keys, n_train=50, n_val=20, n_test=30, seed=3)
    counts = Counter(plan.assignment.values())
    assert counts == {"train": 50, "val": 20, "test": 30}
    assert (plan.n_train, plan.n_val, plan.n_test) == (50, 20, 30) and not plan.scaled
    # A dict gives each key one split; every assigned key must come from the input.
    assert set(plan.assignment) <= set(keys)
    assert len(plan.assignment) == 100 and plan.n_keys == 120


def test_same_seed_same_plan_any_key_order_other_seed_differs():
    keys = _keys()
    shuffled = keys[:]
    random.Random(1).shuffle(shuffled)
    a = assign_splits(keys, 50, 20, 30, seed=11)
    b = assign_splits(shuffled, 50, 20, 30, seed=11)
    c = assign_splits(keys, 50, 20, 30, seed=12)
    assert a.assignment == b.assignment
    assert a.assignment != c.assignment


def test_selection_is_uniform_over_seeds():
    # Every key should be train with probability n_train / n_keys = 0.25 over many seeds.
    keys = [("00", f) for f in range(20)]
    n_seeds = 400
    hits = Counter()
    for seed in range(n_seeds):
        plan = assign_splits(keys, n_train=5, n_val=5, n_test=5, seed=seed)
        hits.update(k for k, s in plan.assignment.items() if s == "train")
    freq = np.array([hits[k] / n_seeds for k in keys])
    # Binomial(400, 0.25): sd 0.0217; 4.5 sd bounds on each of the 20 keys.
    assert np.all(np.abs(freq - 0.25) < 0.1), freq


def test_counts_scaled_down_proportionally_when_short():
    keys = [("00", f) for f in range(35)]
    plan = assign_splits(keys, n_train=10_000, n_val=2_500, n_test=5_000, seed=0)
    assert plan.scaled and plan.n_requested == (10_000, 2_500, 5_000)
    assert plan.n_train + plan.n_val + plan.n_test == 35 == len(plan.assignment)
    # 35 * (4/7, 1/7, 2/7) = (20, 5, 10) exactly.
    assert (plan.n_train, plan.n_val, plan.n_test) == (20, 5, 10)
    assert plan.counts == {"train": 20, "val": 5, "test": 10}
    assert Counter(plan.assignment.values()) == {"train": 20, "val": 5, "test": 10}


def test_scaled_counts_largest_remainder():
    # 10 * (1/3, 1/3, 1/3) = 3.33 each: floor gives 9, the one left goes to the first tie.
    assert scaled_counts((1, 1, 1), 10) == (1, 1, 1)
    assert scaled_counts((30, 30, 30), 10) == (4, 3, 3)
    # 7 * (0.6, 0.25, 0.15) = (4.2, 1.75, 1.05): floors (4, 1, 1), the spare goes to val (0.75).
    assert scaled_counts((60, 25, 15), 7) == (4, 2, 1)
    for n in range(1, 40):
        assert sum(scaled_counts((100, 37, 50), n)) == n


def test_duplicate_keys_and_negative_counts_raise():
    with pytest.raises(NeucovError, match="duplicate"):
        assign_splits([("00", 1), ("00", 2), ("00", 1)], 1, 1, 1, seed=0)
    with pytest.raises(NeucovError, match=">= 0"):
        assign_splits([("00", 1)], -1, 0, 0, seed=0)
