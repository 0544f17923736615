"""Train / val / test selection of reference scans: the paper's random frame split and two
leak-free ones.

The paper draws 10,000 / 2,500 / 5,000 reference scans at random. Neighbouring scans share their
geometry (a local map is made of the n_prev previous and n_next next scans), so a random frame
split leaks: at the paper's counts a training frame sits at +-1 of most test frames. Two modes
avoid it: whole held-out sequences, and for a single sequence contiguous blocks with a buffer of
at least the local-map window between blocks of different splits (:func:`plan_splits`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field

from neucov.errors import ConfigError, NeucovError
from neucov.sections import _Section

SPLITS = ("train", "val", "test")


class SplitConfig(_Section):
    """Disjoint train/validation/test selection of reference scans (`neucov.generation.splits`).

    ``mode``: "random" is the paper's random frame split (leaks: neighbours share geometry);
    "sequence" holds out whole sequences (``val_sequences``, ``test_sequences``, or a seeded
    choice in proportion to the counts); "block" cuts every sequence into contiguous blocks of
    ``block_frames`` frames, assigned to splits at random in proportion to the counts, with a
    buffer of at least the local-map window (``buffer_frames``, default n_prev + n_next) left
    out between blocks of different splits; "leak_free" is "sequence" when the dataset has
    several sequences and "block" otherwise. The counts are caps (scaled down to what exists).
    """

    mode: Literal["random", "sequence", "block", "leak_free"] = "random"
    seed: int = 0
    n_train: int = Field(10_000, ge=0)
    n_val: int = Field(2_500, ge=0)
    n_test: int = Field(5_000, ge=0)
    val_sequences: tuple[str, ...] = ()
    test_sequences: tuple[str, ...] = ()
    block_frames: int = Field(20, ge=1)
    buffer_frames: int | None = Field(None, ge=0)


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
    return SplitPlan(
        assignment=_deal(unique, counts, seed),
        n_train=counts[0],
        n_val=counts[1],
        n_test=counts[2],
        n_requested=requested,
        n_keys=len(unique),
        scaled=counts != requested,
    )


MODES = ("random", "sequence", "block", "leak_free")
#: Which split gives up its frames at a boundary: the lower priority (train, then val).
_PRIORITY = {"test": 2, "val": 1, "train": 0}


def plan_splits(
    candidates: Mapping[str, Sequence[int]], split: SplitConfig, n_prev: int, n_next: int
) -> SplitPlan:
    """The split plan of a dataset: a pure function of its candidate frames, the split section
    and the local-map window, so it is the same whatever frames or sequences a run processes.

    Parameters
    ----------
    candidates : sequence -> every candidate reference frame of the dataset (all sequences).
    split : the `split` section (:class:`SplitConfig`): mode, seed, counts, val_sequences,
        test_sequences, block_frames, buffer_frames.
    n_prev, n_next : the local-map window (scans before and after a reference scan).

    Modes (SplitConfig explains them): "random" is :func:`assign_splits` over all keys;
    "sequence" assigns whole sequences; "block" assigns contiguous blocks of every sequence with
    a buffer; "leak_free" is "sequence" with several sequences and "block" with one. In the
    leak-free modes the counts are caps on each split (a seeded subset is kept when a split has
    more frames) and their ratio sets how many sequences or blocks each split gets.

    Guarantee of "block": two kept frames of different splits are more than `buffer_frames`
    (default n_prev + n_next) frames apart, so no local-map window of one split holds a frame of
    another, and the windows of a training and a test frame share no scan.
    """
    mode = split.mode
    if mode not in MODES:
        raise NeucovError(f"plan_splits: unknown split mode {mode!r}; known {list(MODES)}")
    cands = {str(s): sorted({int(f) for f in frames}) for s, frames in candidates.items()}
    requested = (int(split.n_train), int(split.n_val), int(split.n_test))
    if mode == "random":
        keys = [(s, f) for s, frames in cands.items() for f in frames]
        return assign_splits(keys, *requested, split.seed)
    if mode == "leak_free":
        mode = "sequence" if len([s for s in cands if cands[s]]) > 1 else "block"
    if mode == "sequence":
        by_split = _sequence_assignment(cands, split, requested)
    else:
        buffer = n_prev + n_next if split.buffer_frames is None else int(split.buffer_frames)
        by_split = _block_assignment(cands, split, requested, buffer)
    return _capped(by_split, requested, split.seed, sum(len(v) for v in cands.values()))


def _shares(requested: tuple[int, int, int], n_units: int) -> tuple[int, int, int]:
    """Units (sequences or blocks) per split in proportion to the counts; every split asked
    for gets at least one when there are enough units, train gets the rest."""
    total = sum(requested)
    if total == 0:
        return 0, 0, 0
    wanted = [c > 0 for c in requested]
    if n_units < sum(wanted):
        raise NeucovError(
            f"plan_splits: {n_units} sequences/blocks cannot hold the {sum(wanted)} splits "
            f"asked for (counts {requested}); use more sequences, smaller blocks or mode random"
        )
    exact = [c * n_units / total for c in requested]
    counts = [int(np.floor(e)) for e in exact]
    order = sorted(range(3), key=lambda i: (-(exact[i] - counts[i]), i))
    for i in order[: n_units - sum(counts)]:
        counts[i] += 1
    for i in (2, 1):  # a requested split with no unit takes one from the largest
        if wanted[i] and counts[i] == 0:
            donor = max(range(3), key=lambda j: counts[j])
            counts[donor] -= 1
            counts[i] += 1
    return counts[0], counts[1], counts[2]


def _sequence_assignment(
    cands: dict[str, list[int]], split: SplitConfig, requested: tuple[int, int, int]
) -> dict[str, list[tuple[str, int]]]:
    seqs = sorted(s for s in cands if cands[s])
    val, test = [str(s) for s in split.val_sequences], [str(s) for s in split.test_sequences]
    # Named held-out sequences that a run does not offer simply hold no frames here: a run over
    # some sequences must give them the same split as the plan over all of them.
    if set(val) & set(test):
        raise NeucovError(f"plan_splits: sequences {sorted(set(val) & set(test))} in val and test")
    if not val and not test:
        if len(seqs) < 2:
            raise NeucovError(
                f"plan_splits: mode 'sequence' needs at least 2 sequences, got {seqs}"
            )
        n_tr, n_va, n_te = _shares(requested, len(seqs))
        order = [seqs[i] for i in np.random.default_rng(split.seed).permutation(len(seqs))]
        test, val = order[:n_te], order[n_te : n_te + n_va]
    train = [s for s in seqs if s not in val and s not in test]
    return {
        name: [(s, f) for s in group if s in cands for f in cands[s]]
        for name, group in (("train", train), ("val", val), ("test", test))
    }


def _deal(items: list, counts, seed: int) -> dict:
    """item -> split: a seeded permutation of ``items``, its first counts[0] train, the next
    counts[1] val, the next counts[2] test (the rest unassigned)."""
    order = np.random.default_rng(seed).permutation(len(items))
    out = {}
    start = 0
    for name, count in zip(SPLITS, counts, strict=True):
        for i in order[start : start + count]:
            out[items[i]] = name
        start += count
    return out


def _block_assignment(
    cands: dict[str, list[int]], split: SplitConfig, requested: tuple[int, int, int], buffer: int
) -> dict[str, list[tuple[str, int]]]:
    size = int(split.block_frames)
    blocks: list[tuple[str, int]] = []  # (sequence, block index)
    for s in sorted(cands):
        if cands[s]:
            first = cands[s][0]
            blocks += sorted({(s, (f - first) // size) for f in cands[s]})
    counts = _shares(requested, len(blocks))
    block_split = _deal(blocks, counts, split.seed)
    out: dict[str, list[tuple[str, int]]] = {name: [] for name in SPLITS}
    for s in sorted(cands):
        if not cands[s]:
            continue
        first = cands[s][0]
        assigned = {f: block_split.get((s, (f - first) // size)) for f in cands[s]}
        assigned = {f: name for f, name in assigned.items() if name is not None}
        frames = sorted(assigned)
        for f in frames:
            name = assigned[f]
            lo, hi = np.searchsorted(frames, [f - buffer, f + buffer + 1])
            near = {assigned[g] for g in frames[lo:hi]} - {name}
            # The lower-priority side of a boundary gives up its frames (the buffer).
            if not any(_PRIORITY[n] > _PRIORITY[name] for n in near):
                out[name].append((s, f))
    return out


def _capped(
    by_split: dict[str, list[tuple[str, int]]],
    requested: tuple[int, int, int],
    seed: int,
    n_keys: int,
) -> SplitPlan:
    assignment: dict[tuple[str, int], str] = {}
    used = []
    for i, (name, cap) in enumerate(zip(SPLITS, requested, strict=True)):
        keys = sorted(by_split.get(name, []))
        if len(keys) > cap:
            rng = np.random.default_rng([int(seed), i])
            keys = sorted(keys[j] for j in rng.choice(len(keys), size=cap, replace=False))
        assignment.update({k: name for k in keys})
        used.append(len(keys))
    return SplitPlan(
        assignment=assignment,
        n_train=used[0],
        n_val=used[1],
        n_test=used[2],
        n_requested=requested,
        n_keys=n_keys,
        scaled=tuple(used) != requested,
    )


def window_leaks(
    assignment: Mapping[tuple[str, int], str], n_prev: int, n_next: int, split: str = "test"
) -> list[tuple[tuple[str, int], tuple[str, int]]]:
    """(frame of `split`, training frame inside its local-map window) pairs: the leaks of a plan.

    The window of frame k is k - n_prev .. k + n_next of the same sequence
    (neucov.generation.localmap).
    """
    train = {k for k, v in assignment.items() if v == "train"}
    return [
        ((s, k), (s, j))
        for (s, k), v in sorted(assignment.items())
        if v == split
        for j in range(k - n_prev, k + n_next + 1)
        if j != k and (s, j) in train
    ]


# -- the stored plan of a dataset, and its growth -------------------------------------------------


class SplitPlanError(ConfigError):
    """A run whose frames the dataset's stored split plan cannot place, or whose held-out test
    drives differ from those the existing rows were made with.

    replan : the ``--set`` override that draws a new plan (a new config hash), when there is one.
    """

    def __init__(self, message: str, replan: str | None = None):
        super().__init__(message)
        self.replan = replan


def encode_candidates(candidates: Mapping[str, Sequence[int]]) -> str:
    """The keys a plan was drawn over, as JSON: sequence -> inclusive runs [first, last]."""
    import json

    out = {}
    for seq, frames in sorted(candidates.items()):
        runs: list[list[int]] = []
        for f in sorted({int(f) for f in frames}):
            if runs and f == runs[-1][1] + 1:
                runs[-1][1] = f
            else:
                runs.append([f, f])
        out[str(seq)] = runs
    return json.dumps({"candidates": out}, sort_keys=True, separators=(",", ":"))


def decode_candidates(text: str) -> dict[str, list[int]]:
    """The inverse of :func:`encode_candidates`."""
    import json

    runs = json.loads(text)["candidates"]
    return {s: [f for lo, hi in r for f in range(lo, hi + 1)] for s, r in runs.items()}


def grows_by_listing(split: SplitConfig, stored: Mapping[str, Sequence[int]]) -> bool:
    """Whether a plan drawn over `stored` takes new frames by a rule that moves none of its own:
    whole sequences held out by name (mode "sequence", or "leak_free" over several sequences,
    with val_sequences or test_sequences given), where a frame's split is its sequence's."""
    named = bool(split.val_sequences or split.test_sequences)
    several = len([s for s in stored if stored[s]]) > 1
    return named and (split.mode == "sequence" or (split.mode == "leak_free" and several))


def listed_split(split: SplitConfig, sequence: str) -> str:
    """The split a sequence is listed under: val, test, or train when it is named in neither."""
    if sequence in {str(s) for s in split.test_sequences}:
        return "test"
    if sequence in {str(s) for s in split.val_sequences}:
        return "val"
    return "train"


def stored_plan(
    stored: Mapping[str, Sequence[int]],
    current: Mapping[str, Sequence[int]],
    split: SplitConfig,
    n_prev: int,
    n_next: int,
) -> tuple[SplitPlan, dict[str, list[int]]]:
    """The plan of a dataset whose plan was first drawn over `stored` and which now has the
    candidate frames `current`.

    The frames of `stored` keep the split the first draw gave them (:func:`plan_splits` over
    `stored`, recomputed: it is a pure function). A frame that joined since takes the split of
    its sequence's listing when the plan grows by listing (:func:`grows_by_listing`; every such
    frame is kept: the counts cap the first draw only). Frames no longer candidates drop out.
    Returns the plan over the current frames and the frames that joined (sequence -> frames)
    which no rule places (empty when the plan grows by listing).
    """
    base = plan_splits(stored, split, n_prev, n_next)
    old = {(str(s), int(f)) for s, frames in stored.items() for f in frames}
    now = {(str(s), int(f)) for s, frames in current.items() for f in frames}
    assignment = {k: v for k, v in base.assignment.items() if k in now}
    unplaced: dict[str, list[int]] = {}
    for s, f in sorted(now - old):
        if grows_by_listing(split, stored):
            assignment[(s, f)] = listed_split(split, s)
        else:
            unplaced.setdefault(s, []).append(f)
    used = Counter(assignment.values())
    plan = SplitPlan(
        assignment=assignment,
        n_train=used["train"],
        n_val=used["val"],
        n_test=used["test"],
        n_requested=base.n_requested,
        n_keys=len(now),
        scaled=(used["train"], used["val"], used["test"]) != base.n_requested,
    )
    return plan, unplaced
