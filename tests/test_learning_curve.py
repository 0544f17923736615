"""The learning curve: nested training subsets, one run per size and seed, each scored on the
whole test split with the same KL as Table 2 (checked against torch.distributions)."""

from __future__ import annotations

import numpy as np
import pytest
from reference_kl import kl_reference

from neucov.config import build_config
from neucov.datasets import KittiOdometryReader
from neucov.errors import NeucovError
from neucov.learning.curve import curve_markdown, learning_curve, nested_subset, plot_curve
from neucov.learning.data import ScanPreparer, SplitData, TrainingData
from neucov.learning.fit import train_model
from neucov.learning.loss import RESOLUTION_VAR
from neucov.learning.trainset import ScanStore, Target

pytestmark = pytest.mark.usefixtures("torch_one_thread")

CFG = build_config(
    {
        "model": {"size": "tiny", "covariance_from": "bottleneck", "scan_voxel_m": 0.8},
        "train": {"epochs": 2, "batch_size": 4, "samples_per_epoch": 8, "lr": 3e-3,
                  "patience": 2, "early_stopping": "median_kl", "n_plot_scans": 0},
    }
)  # fmt: skip


@pytest.fixture(scope="module")
def data(sim_root):
    rng = np.random.default_rng(1)
    store = ScanStore(lambda s: KittiOdometryReader(sim_root, s), ScanPreparer(0.8).reduce)

    def split(name, frames):
        targets = []
        for f in frames:
            A = rng.standard_normal((6, 6))
            Y = 10 ** rng.uniform(-4, -2) * (A @ A.T / 6 + 0.1 * np.eye(6))
            targets.append(Target("00", f, name, Y))
        return SplitData(name, targets, store)

    splits = {"train": split("train", range(2, 14)), "val": split("val", range(16, 19)),
              "test": split("test", range(21, 25))}  # fmt: skip
    return TrainingData(splits, {}, None)


def test_subsets_are_nested_and_seeded():
    small, large = nested_subset(50, 10, seed=3), nested_subset(50, 30, seed=3)
    assert set(small) <= set(large) and len(set(large)) == 30
    assert not np.array_equal(small, nested_subset(50, 10, seed=4))
    with pytest.raises(NeucovError, match="subset of 51 from 50"):
        nested_subset(50, 51, seed=0)


def test_learning_curve_scores_every_size_and_seed_on_the_test_split(data, tmp_path):
    seen = []
    points = learning_curve(data, CFG, [12, 4], tmp_path / "curve", seeds=(0, 1),
                            on_point=seen.append)  # fmt: skip
    assert [(p.n_train, p.seed) for p in points] == [(4, 0), (12, 0), (4, 1), (12, 1)]
    assert seen == points
    # One point again by hand: the same subset and seed, its test KL by torch.distributions.
    index = nested_subset(12, 4, seed=1)
    train = data["train"]
    subset = SplitData("train", [train.targets[i] for i in index], train.store)
    cfg = CFG.model_copy(update={"train": CFG.train.model_copy(update={"seed": 1})})
    trained = train_model(
        TrainingData({**data.splits, "train": subset}, {}, None), cfg, tmp_path / "again",
        resume=False,
    )  # fmt: skip
    floor = np.diag(RESOLUTION_VAR)
    kl = kl_reference(trained.Y_test.astype(np.float64) + floor, data["test"].Y + floor)
    assert points[2].test_kl_median == pytest.approx(float(np.median(kl)), rel=1e-4)
    assert points[2].test_kl_mean == pytest.approx(float(np.mean(kl)), rel=1e-4)
    text = curve_markdown(points)
    assert "| 4 | 2 |" in text and "| 12 | 2 |" in text
    assert plot_curve(points, tmp_path / "curve.png").stat().st_size > 1000
