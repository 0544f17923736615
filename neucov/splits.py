"""Random train / val / test selection of reference scans (the paper: 10,000 / 2,500 / 5,000)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from neucov.errors import NeucovError

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class SplitPlan:
    """The split of each selected reference scan.

    assignment : (sequence, frame) -> "train" | "val" | "test"; keys not selected are absent.
    n_train, n_val, n_test : the counts used (after scaling, see :func:`assign_splits`).
    n_requested : the counts asked for, (n_train, n_val, n_test).
    n_keys : number of distinct keys offered.
    scaled : True when the requested counts were scaled down to fit n_keys.
    """

    assignment: dict[tuple[str, int], str]
    n_train: int
    n_val: int
    n_test: int
    n_requested: tuple[int, int, int]
    n_keys: int
    scaled: bool

    @property
    def counts(self) -> dict[str, int]:
        """The counts used, {"train": n_train, "val": n_val, "test": n_test}."""
        return {"train": self.n_train, "val": self.n_val, "test": self.n_test}


def scaled_counts(requested: tuple[int, int, int], n_keys: int) -> tuple[int, int, int]:
    """Scale counts whose sum exceeds n_keys down to sum exactly n_keys, keeping proportions.

    Largest-remainder rounding: each count becomes floor(c * n_keys / total), then the keys left
    over go one each to the splits with the largest fractional parts (ties: train, val, test).
    """
    total = sum(requested)
    if total <= n_keys:
        return requested
    exact = [c * n_keys / total for c in requested]
    counts = [int(np.floor(e)) for e in exact]
    order = sorted(range(3), key=lambda i: (-(exact[i] - counts[i]), i))
    for i in order[: n_keys - sum(counts)]:
        counts[i] += 1
    return counts[0], counts[1], counts[2]


def assign_splits(
    keys: Iterable[tuple[str, int]], n_train: int, n_val: int, n_test: int, seed: int
) -> SplitPlan:
    """Draw disjoint random train, val and test sets of reference scans.

    The keys are sorted before a seeded permutation, so the result depends only on the set of
    keys and the seed, not on their order. The first n_train of the permutation are train, the
    next n_val val, the next n_test test. When n_train + n_val + n_test exceeds the number of
    keys, all keys are used and the counts are scaled down proportionally
    (:func:`scaled_counts`); the plan records the counts used and sets `scaled`.

    Parameters
    ----------
    keys : (sequence, frame) of every usable reference scan; duplicates are an error.
    n_train, n_val, n_test : requested counts, >= 0.
    seed : seed of the permutation.
    """
    requested = (int(n_train), int(n_val), int(n_test))
    if min(requested) < 0:
        raise NeucovError(f"assign_splits: counts must be >= 0, got {requested}")
    key_list = [(str(s), int(f)) for s, f in keys]
    unique = sorted(set(key_list))
    if len(unique) != len(key_list):
        dup = next(k for k, c in Counter(key_list).items() if c > 1)
        raise NeucovError(f"assign_splits: duplicate key {dup}")
    counts = scaled_counts(requested, len(unique))
    order = np.random.default_rng(seed).permutation(len(unique))
    assignment: dict[tuple[str, int], str] = {}
    start = 0
    for split, count in zip(SPLITS, counts, strict=True):
        for i in order[start : start + count]:
            assignment[unique[i]] = split
        start += count
    return SplitPlan(
        assignment=assignment,
        n_train=counts[0],
        n_val=counts[1],
        n_test=counts[2],
        n_requested=requested,
        n_keys=len(unique),
        scaled=counts != requested,
    )
