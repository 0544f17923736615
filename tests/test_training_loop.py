"""Training loop: a resumed run ends identical to an uninterrupted one, early stopping returns
the best epoch's weights, the head's scale is fitted on the training targets, warm starts load
only the backbone, and the pyfunc wrapper predicts for any batch size."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from reference_kl import kl_reference

from neucov.config import ModelConfig, TrainConfig
from neucov.datasets import KittiOdometryReader
from neucov.errors import DataError
from neucov.flows.mlflow_model_code import CovariancePyfunc
from neucov.flows.tracking import scans_frame
from neucov.learning import checkpoint as ckpt
from neucov.learning.checkpoint import save_weights
from neucov.learning.data import ScanPreparer, SplitData
from neucov.learning.inference import predict_covariances
from neucov.learning.loop import evaluate_split, fit
from neucov.learning.loss import RESOLUTION_VAR
from neucov.learning.model import build_model
from neucov.learning.trainset import ScanStore, Target
from neucov.learning.warmstart import checkpoint_state_dict, load_backbone

SETTINGS = TrainConfig(
    epochs=3, batch_size=4, samples_per_epoch=8, lr=3e-3, weight_decay=0.0, alpha=0.1,
    beta=0.9, huber_delta=1.0, patience=5, seed=0, augment=True, max_translation_m=2.0,
    max_yaw_deg=180.0,
)  # fmt: skip
TINY = ModelConfig(size="tiny", covariance_from="bottleneck", scan_voxel_m=0.8)


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _cov(rng, scale):
    A = rng.standard_normal((6, 6))
    return scale * (A @ A.T / 6 + 0.1 * np.eye(6)) * np.outer(*(2 * [[1, 1, 0.1, 0.01, 0.01, 0.1]]))


@pytest.fixture(scope="module")
def splits(sim_root):
    rng = np.random.default_rng(0)
    store = ScanStore(lambda s: KittiOdometryReader(sim_root, s), ScanPreparer(0.8).reduce)

    def split(name, frames):
        targets = [Target("00", f, name, _cov(rng, 10 ** rng.uniform(-4, -1))) for f in frames]
        return SplitData(name, targets, store)

    return split("train", range(2, 12)), split("val", range(14, 18))


def _model(seed=0, cfg=TINY):
    torch.manual_seed(seed)
    return build_model(cfg)


def test_resumed_run_ends_identical_to_uninterrupted(splits, tmp_path):
    train, val = splits
    prep = ScanPreparer(0.8)
    full = fit(_model(), train, val, prep, SETTINGS, tmp_path / "full")
    fit(_model(), train, val, prep, SETTINGS.model_copy(update=dict(epochs=2)), tmp_path / "cut")
    state = ckpt.load_checkpoint(tmp_path / "cut")
    assert state["epoch"] == 1 and {"optimiser", "rng", "best_val_kl", "history"} <= set(state)
    resumed = fit(_model(seed=99), train, val, prep, SETTINGS, tmp_path / "cut", resume=True)
    assert resumed.resumed_from_epoch == 2
    a, b = full.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert [h.val.kl for h in full.history] == [h.val.kl for h in resumed.history]
    last_a = ckpt.load_checkpoint(tmp_path / "full")["model"]
    last_b = ckpt.load_checkpoint(tmp_path / "cut")["model"]
    assert all(torch.equal(last_a[k], last_b[k]) for k in last_a)


def test_early_stopping_returns_the_best_epoch_and_the_fitted_scale(splits, tmp_path, caplog):
    train, val = splits
    prep = ScanPreparer(0.8)
    s = SETTINGS.model_copy(update=dict(epochs=6, patience=1, lr=0.05))
    with caplog.at_level("INFO", logger="neucov.learning.loop"):
        result = fit(_model(), train, val, prep, s, tmp_path)
    kls = [h.val.kl for h in result.history]
    # One progress line per epoch, with its number of the total, its val KL and the time left.
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("epoch ")]
    assert [line.split(":")[0] for line in lines] == [f"epoch {e + 1}/6" for e in range(len(kls))]
    assert all(f"val KL {kl:.4g}" in line for line, kl in zip(lines, kls, strict=True))
    assert all(" ETA " in line for line in lines)
    # With patience 1 the run goes on while every epoch improves on the best trained epoch so
    # far and stops at the first that does not; the initialisation is no candidate.
    stop = next((e for e in range(1, len(kls)) if kls[e] >= min(kls[:e])), None)
    assert len(kls) == (stop + 1 if stop is not None else s.epochs)
    assert result.stopped_early == (stop is not None and stop + 1 < s.epochs)
    assert result.best_epoch == int(np.argmin(kls)) and result.best_val_kl == min(kls)
    assert result.improved_over_init == (min(kls) < result.initial_val.kl)
    _, metrics, _ = evaluate_split(result.model, val, prep, s)
    assert metrics.kl == pytest.approx(result.best_val_kl, rel=1e-9)
    geo = np.exp(0.5 * np.log(np.diagonal(train.Y, axis1=1, axis2=2)).mean(axis=0))
    np.testing.assert_allclose(result.model.head.axis_scale.numpy(), geo, rtol=1e-6)


def test_early_stopping_on_the_median_kl_keeps_the_epoch_of_the_lowest_median(splits, tmp_path):
    train, val = splits
    prep = ScanPreparer(0.8)
    s = SETTINGS.model_copy(update=dict(epochs=5, patience=2, lr=0.05, early_stopping="median_kl"))
    result = fit(_model(), train, val, prep, s, tmp_path)
    medians = [h.val.kl_median for h in result.history]
    best = int(np.argmin(medians))
    assert result.best_epoch == best
    assert result.best_val_kl == result.history[best].val.kl  # reported: that epoch's mean KL
    assert result.initial_val_score == result.initial_val.kl_median
    _, metrics, Y_hat = evaluate_split(result.model, val, prep, s)
    # The median is the per-scan KL's, against an independent KL (torch.distributions).
    floor = np.diag(RESOLUTION_VAR)
    per_scan = kl_reference(Y_hat.astype(np.float64) + floor, val.Y + floor)
    assert metrics.kl_median == pytest.approx(np.median(per_scan), rel=1e-4)
    assert metrics.kl_median == pytest.approx(medians[best], rel=1e-9)


def test_a_run_that_only_gets_worse_says_so_and_keeps_its_best_trained_epoch(
    splits, tmp_path, caplog
):
    """A learning rate that makes every epoch worse than the start (0.5 here, where 0.05
    improves): the best epoch is still a trained one (never the initialisation), the run warns
    and flags it, and the initialisation's state and score are kept beside it."""
    train, val = splits
    prep = ScanPreparer(0.8)
    s = SETTINGS.model_copy(update=dict(epochs=2, patience=2, lr=0.5))
    model = _model()
    with caplog.at_level("WARNING", logger="neucov.learning.loop"):
        result = fit(model, train, val, prep, s, tmp_path)
    kls = [h.val.kl for h in result.history]
    assert all(kl > result.initial_val.kl for kl in kls)
    assert result.best_epoch == int(np.argmin(kls)) >= 0
    assert result.best_val_kl == min(kls) and not result.improved_over_init
    assert any("NO TRAINED EPOCH BEAT THE INITIALISATION" in r.getMessage() for r in caplog.records)
    _, metrics, _ = evaluate_split(result.model, val, prep, s)
    assert metrics.kl == pytest.approx(min(kls), rel=1e-9)
    # The initial state scores what the run measured before its first epoch.
    start = _model()
    start.load_state_dict(result.initial_state)
    _, initial, _ = evaluate_split(start, val, prep, s)
    assert initial.kl == pytest.approx(result.initial_val.kl, rel=1e-9)
    assert ckpt.load_checkpoint(tmp_path / "init.pt")["epoch"] == -1


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    (tmp_path / ckpt.LAST).write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="cannot read the checkpoint") as err:
        ckpt.load_checkpoint(tmp_path)
    assert "last.pt" in str(err.value)


def test_warm_start_loads_the_backbone_only(tmp_path):
    source = _model(seed=1)
    torch.save({"model": source.state_dict()}, tmp_path / "best.pt")
    target = _model(seed=2)
    head_before = {k: v.clone() for k, v in target.head.state_dict().items()}
    warm = load_backbone(target, checkpoint_state_dict(tmp_path), str(tmp_path))
    assert warm.missing == () and warm.unexpected == ()
    src, dst = source.state_dict(), target.state_dict()
    assert set(warm.loaded) == {k for k in src if not k.startswith("net.covariance_head.")}
    assert all(torch.equal(src[k], dst[k]) for k in warm.loaded)
    assert all(torch.equal(head_before[k], v) for k, v in target.head.state_dict().items())
    bigger = _model(cfg=TINY.model_copy(update={"size": "small"}))
    with pytest.raises(DataError, match="has shape"):
        load_backbone(bigger, checkpoint_state_dict(tmp_path), str(tmp_path))
    with pytest.raises(DataError, match="no checkpoint file"):
        checkpoint_state_dict(tmp_path / "nothing")


@pytest.mark.parametrize("backbone", ["cylinder3d", "pointnet2"])
def test_pyfunc_predicts_for_any_batch_size(backbone, sim_root, tmp_path):
    cfg = TINY.model_copy(update={"backbone": backbone})
    model = _model(cfg=cfg)
    model.head.set_axis_scale(torch.tensor([0.1, 0.1, 0.01, 0.001, 0.001, 0.01]))
    prep = ScanPreparer(0.8, 256 if backbone == "pointnet2" else None)
    path = save_weights(model, prep, tmp_path / "weights.pt")
    wrapper = CovariancePyfunc()
    wrapper.load_context(SimpleNamespace(artifacts={"weights": str(path)}))
    reader = KittiOdometryReader(sim_root, "00")
    raw = [(s.points_velo, s.reflectance) for s in (reader.scan(f) for f in (3, 9, 20))]
    together = wrapper.predict(None, scans_frame(raw))
    alone = np.concatenate([wrapper.predict(None, scans_frame([r])) for r in raw])
    assert together.shape == (3, 36)
    direct = predict_covariances(model, [prep(*r) for r in raw])
    # Batched float32 convolutions differ from single ones in the last bits: compare entries
    # relative to sqrt(Y_ii Y_jj).
    d = np.sqrt(np.diagonal(direct, axis1=1, axis2=2))
    scale = (d[:, :, None] * d[:, None, :]).reshape(3, 36)
    assert np.all(np.abs(together - alone) <= 1e-5 * scale)
    assert np.all(np.abs(together - direct.reshape(3, 36)) <= 1e-5 * scale)
    assert np.all(np.linalg.eigvalsh(direct) > 0)
    with pytest.raises(DataError, match="not N x 3"):
        wrapper.predict(None, {"points": [np.zeros(7)]})


def test_model_sizes_are_one_setting_apart():
    counts = {}
    for backbone in ("cylinder3d", "pointnet2"):
        for size in ("tiny", "small", "paper"):
            m = build_model(ModelConfig(backbone=backbone, size=size))
            counts[backbone, size] = sum(p.numel() for p in m.parameters())
        assert counts[backbone, "tiny"] < counts[backbone, "small"] < counts[backbone, "paper"]
    # The official cylinder_asym has about 56 M parameters; ours adds the covariance head.
    assert 50e6 < counts["cylinder3d", "paper"] < 70e6, counts


def test_step_progress_reports_step_loss_and_time_left(caplog, monkeypatch):
    import logging

    from neucov.learning import progress

    clock = iter([0.0, 5.0, 20.0, 21.0, 40.0])
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    log = logging.getLogger("neucov.test_progress")
    with caplog.at_level("INFO", logger=log.name):
        p = progress.StepProgress(log, "train", 3, n_steps=10, every_s=15.0)
        for step, loss in [(1, 1.0), (2, 0.5), (3, 0.25), (4, 0.125)]:
            p.tick(step, loss)
    # Only the ticks 15 s apart print: at t=20 s after 2 steps 8 are left (80 s), at t=40 s 6.
    assert [r.getMessage() for r in caplog.records] == [
        "train epoch 3 step 2/10 loss 0.5, epoch ETA 80 s",
        "train epoch 3 step 4/10 loss 0.125, epoch ETA 60 s",
    ]
