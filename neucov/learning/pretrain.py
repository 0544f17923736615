"""Segmentation pre-training of the Cylinder3D backbone on SemanticKITTI labels.

The labels the simulator (or SemanticKITTI) writes are mapped to 19 contiguous train ids plus 0
(ignored) by the official learning map (semantic-kitti.yaml, ``learning_map``), moving classes
folded into their static ones. Frames in the covariance table's validation or test split are
left out, and so are the scans of their local-map windows (k - n_prev .. k + n_next), so
pre-training never sees a scan the covariance metrics are computed on or that their maps hold. The
edge (`neucov.flows.tracking.track_pretraining`) writes the weights to the checkpoints folder and
logs them to MLflow (experiment "neucov-pretrain") as a model whose URI `train.init_from` accepts.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from neucov.config import NeucovConfig
from neucov.errors import DataError
from neucov.learning.data import voxel_indices
from neucov.learning.inference import choose_device
from neucov.learning.model import CovarianceNet, build_model
from neucov.learning.progress import StepProgress, eta_s
from neucov.models.backbones import BACKBONES, backbone
from neucov.store import CovarianceStore

log = logging.getLogger(__name__)

#: semantic-kitti.yaml learning_map: SemanticKITTI id -> train id (0 = ignored).
LEARNING_MAP = {
    0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7, 32: 8,
    40: 9, 44: 10, 48: 11, 49: 12, 50: 13, 51: 14, 52: 0, 60: 9, 70: 15, 71: 16, 72: 17,
    80: 18, 81: 19, 99: 0, 252: 1, 253: 7, 254: 6, 255: 8, 256: 5, 257: 5, 258: 4, 259: 5,
}  # fmt: skip
N_CLASSES = 20


def learning_lut() -> np.ndarray:
    """(65536,) uint8 lookup table: semantic id -> train id (unknown ids -> 0)."""
    lut = np.zeros(1 << 16, dtype=np.uint8)
    for k, v in LEARNING_MAP.items():
        lut[k] = v
    return lut


@dataclass(frozen=True)
class Pretrained:
    """A pre-trained backbone (inside a covariance model, on the CPU) and its epochs."""

    model: CovarianceNet
    history: list[dict[str, float]]
    n_train: int
    n_val: int


def _frames(
    store: CovarianceStore, reader_for, sequences: Sequence[str], cfg: NeucovConfig
) -> list[tuple[str, int]]:
    from neucov.icp.factory import engine_name
    from neucov.learning.trainset import load_targets

    held_out: set[tuple[str, int]] = set()
    for split in ("val", "test"):
        try:
            targets, _ = load_targets(store, split, cfg.result_hash(), engine_name(cfg.icp))
        except DataError:
            targets = []
        held_out |= {
            (t.sequence, t.frame + d)
            for t in targets
            for d in range(-cfg.local_map.n_prev, cfg.local_map.n_next + 1)
        }
    keys = []
    for seq in sequences:
        reader = reader_for(seq)
        keys += [(seq, f) for f in reader.frames if reader.has_scan(f) and (seq, f) not in held_out]
    return keys


def _load(reader_for, key, voxel_m, lut):
    reader = reader_for(key[0])
    labels = reader.labels(key[1])
    if labels is None:
        return None
    scan = reader.scan(key[1])
    idx = voxel_indices(scan.points_velo, voxel_m)
    target = lut[labels.semantic[idx]].astype(np.int64)
    return (
        torch.as_tensor(scan.points_velo[idx], dtype=torch.float32),
        torch.as_tensor(scan.reflectance[idx], dtype=torch.float32),
        torch.as_tensor(target),
    )


def _step(net, batch, device):
    scans = [(p.to(device), r.to(device)) for p, r, _ in batch]
    from neucov.models import collate_scans

    points, refl, index = collate_scans(scans)
    out = net(points, refl, index, len(batch), segmentation=True, covariance=False)
    labels = torch.cat([y for _, _, y in batch]).to(device)
    return out.point_logits, labels


def miou(pred: np.ndarray, labels: np.ndarray) -> float:
    """Mean IoU over the train ids 1..19 present in ``labels`` (0 ignored)."""
    keep = labels > 0
    pred, labels = pred[keep], labels[keep]
    ious = []
    for c in np.unique(labels):
        inter = np.sum((pred == c) & (labels == c))
        union = np.sum((pred == c) | (labels == c))
        ious.append(inter / union)
    return float(np.mean(ious)) if ious else float("nan")


def pretrain_segmentation(
    store: CovarianceStore,
    reader_for: Callable[[str], object],
    sequences: Sequence[str],
    cfg: NeucovConfig,
    on_epoch: Callable[[int, dict[str, float]], None] | None = None,
) -> Pretrained:
    """Train the configured Cylinder3D on segmentation over the labelled scans of
    ``sequences``, leaving out the validation and test frames of the covariance store and their
    local-map windows; ``on_epoch(epoch, record)`` sees every epoch's numbers."""
    if not backbone(cfg.model.backbone).segmentation:
        with_head = [b for b, v in BACKBONES.items() if v.segmentation]
        raise DataError(
            f"segmentation pre-training needs a backbone with a segmentation head ({with_head}), "
            f"not {cfg.model.backbone}"
        )
    if cfg.train.num_threads:
        torch.set_num_threads(cfg.train.num_threads)
    t = cfg.train
    device = choose_device(t.device)
    lut = learning_lut()
    keys = _frames(store, reader_for, sequences, cfg)
    samples = [s for k in keys if (s := _load(reader_for, k, cfg.model.scan_voxel_m, lut))]
    if len(samples) < 2:
        raise DataError(f"sequences {list(sequences)}: {len(samples)} labelled scans, need >= 2")
    rng = np.random.default_rng(t.seed)
    order = rng.permutation(len(samples))
    n_val = max(1, int(round(t.pretrain_val_frac * len(samples))))
    val = [samples[i] for i in order[:n_val]]
    train = [samples[i] for i in order[n_val:]]
    torch.manual_seed(t.seed)
    model = build_model(cfg.model).to(device)
    net = model.net
    optimiser = torch.optim.Adam(net.parameters(), lr=t.pretrain_lr)
    history = []
    for epoch in range(t.pretrain_epochs):
        t0 = time.perf_counter()
        net.train()
        losses = []
        perm = rng.permutation(len(train))
        progress = StepProgress(log, "pretrain", epoch + 1, -(-len(train) // t.batch_size))
        for start in range(0, len(train), t.batch_size):
            batch = [train[i] for i in perm[start : start + t.batch_size]]
            logits, labels = _step(net, batch, device)
            loss = F.cross_entropy(logits, labels, ignore_index=0)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            losses.append(float(loss.detach()))
            progress.tick(len(losses), losses[-1])
        net.eval()
        with torch.no_grad():
            preds, gts, val_losses = [], [], []
            for start in range(0, len(val), t.batch_size):
                logits, labels = _step(net, val[start : start + t.batch_size], device)
                val_losses.append(float(F.cross_entropy(logits, labels, ignore_index=0)))
                preds.append(logits.argmax(1).cpu().numpy())
                gts.append(labels.cpu().numpy())
        pred, gt = np.concatenate(preds), np.concatenate(gts)
        record = {
            "pretrain_train_loss": float(np.mean(losses)),
            "pretrain_val_loss": float(np.mean(val_losses)),
            "pretrain_val_miou": miou(pred, gt),
            "pretrain_val_acc": float(np.mean(pred[gt > 0] == gt[gt > 0])),
            "epoch_seconds": time.perf_counter() - t0,
        }
        history.append(record)
        if on_epoch is not None:
            on_epoch(epoch, record)
        log.info(
            "pretrain epoch %d/%d: train loss %.4g, val loss %.4g, val mIoU %.3f, %.1f s, "
            "ETA %.0f s",
            epoch + 1,
            t.pretrain_epochs,
            record["pretrain_train_loss"],
            record["pretrain_val_loss"],
            record["pretrain_val_miou"],
            record["epoch_seconds"],
            eta_s([h["epoch_seconds"] for h in history], t.pretrain_epochs - epoch - 1),
        )
    return Pretrained(model.cpu(), history, len(train), len(val))
