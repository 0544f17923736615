"""Progress lines for long loops: step, loss and time left, at most every `every_s` seconds."""

from __future__ import annotations

import logging
import time


class StepProgress:
    """Log `what epoch e step i/n loss x, epoch ETA ...` while an epoch runs (e counts from 1,
    as the epoch lines do).

    The first line comes after `every_s` seconds, so short epochs print only their epoch line.
    """

    def __init__(self, log: logging.Logger, what: str, epoch: int, n_steps: int, every_s=15.0):
        self.log, self.what, self.epoch, self.n_steps = log, what, epoch, max(n_steps, 1)
        self.every_s = every_s
        self.t0 = self.last = time.perf_counter()

    def tick(self, step: int, loss: float) -> None:
        now = time.perf_counter()
        if now - self.last < self.every_s:
            return
        self.last = now
        left_s = (now - self.t0) / step * max(self.n_steps - step, 0)
        self.log.info(
            "%s epoch %d step %d/%d loss %.4g, epoch ETA %.0f s",
            self.what,
            self.epoch,
            step,
            self.n_steps,
            loss,
            left_s,
        )


def eta_s(epoch_seconds: list[float], epochs_left: int) -> float:
    """Time left at the mean epoch time so far."""
    return sum(epoch_seconds) / len(epoch_seconds) * epochs_left if epoch_seconds else 0.0
