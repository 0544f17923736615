"""Choosing the filter's IMU noise on validation sequences.

The filter's gyro and accelerometer noise are filter settings, not properties of the sensor
alone: the zero-order hold between records and ICP errors that are correlated from scan to scan
make the best values several times the IMU's own. They are chosen like any other setting, on
validation data, never on the test split: a grid of (gyro, accel) values, each run on the same
prepared sequences (one ICP chain per sequence, neucov.evaluation.sequence.prepare_sequence),
and the value whose selection strategy has the lowest mean ADE over the sequences wins.

The default selection strategy is "fixed", the baseline, so that the choice cannot favour a
learned covariance over the ones it is compared with. Because "fixed" uses no learned model,
training sequences may be tuned on as well as validation ones (the edge refuses test sequences):
one short validation sequence makes a noisy choice (the demo's 60-scan sequence 04 alone picks
gyro 0.01 / accel 0.1; its five non-test sequences 00-04 pick 0.1 / 0.3).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from neucov.errors import ConfigError
from neucov.evaluation.sequence import PreparedSequence, filter_sequence
from neucov.kalman.kalman_config import KalmanConfig


@dataclass(frozen=True)
class NoisePoint:
    """One grid point: the IMU noise and what every strategy scored with it.

    gyro_noise_radps, accel_noise_mps2 : the filter's per-record noise.
    ade_m : strategy -> sequence -> ADE, metres (icp_only included, the same at every point).
    nees_mean : strategy -> sequence -> mean NEES (strategies that claim a covariance).
    """

    gyro_noise_radps: float
    accel_noise_mps2: float
    ade_m: dict[str, dict[str, float]]
    nees_mean: dict[str, dict[str, float]]

    def mean_ade_m(self, strategy: str) -> float:
        """Mean ADE of a strategy over the sequences (NaN when it was skipped)."""
        values = list(self.ade_m.get(strategy, {}).values())
        return float(np.mean(values)) if values else float("nan")


@dataclass(frozen=True)
class NoiseTuning:
    """The grid and its winner.

    sequences : the validation sequences; select : the strategy whose mean ADE decides.
    points : every grid point, gyro-major; best : the winner.
    """

    sequences: tuple[str, ...]
    select: str
    points: tuple[NoisePoint, ...]
    best: NoisePoint

    @property
    def strategies(self) -> list[str]:
        return list(self.points[0].ade_m)

    def overrides(self) -> list[str]:
        """The chosen values as command-line overrides."""
        return [
            f"kalman.gyro_noise_radps={self.best.gyro_noise_radps:g}",
            f"kalman.accel_noise_mps2={self.best.accel_noise_mps2:g}",
        ]

    def markdown(self) -> str:
        """The grid as a table: mean ADE (cm) per strategy over the validation sequences."""
        names = self.strategies
        head = "| gyro (rad/s) | accel (m/s^2) | " + " | ".join(names) + " |"
        lines = [head, "|" + "---|" * (len(names) + 2)]
        for p in self.points:
            cells = []
            for name in names:
                cell = f"{100 * p.mean_ade_m(name):.3f}"
                cells.append(f"**{cell}**" if p is self.best and name == self.select else cell)
            lines.append(
                f"| {p.gyro_noise_radps:g} | {p.accel_noise_mps2:g} | " + " | ".join(cells) + " |"
            )
        return (
            f"Mean ADE (cm) over sequence(s) {', '.join(self.sequences)} (none of the test "
            f"split); chosen by "
            f"{self.select}: gyro {self.best.gyro_noise_radps:g} rad/s, accel "
            f"{self.best.accel_noise_mps2:g} m/s^2\n\n" + "\n".join(lines)
        )


def tune_imu_noise(
    prepared: Sequence[PreparedSequence],
    settings: KalmanConfig,
    gyro_noise_radps: Sequence[float],
    accel_noise_mps2: Sequence[float],
    select: str = "fixed",
) -> NoiseTuning:
    """Run every (gyro, accel) pair of the grid on the prepared validation sequences.

    Parameters
    ----------
    prepared : one per validation sequence (neucov.evaluation.stage.prepare).
    settings : the kalman section the grid varies (everything but the two noises stays).
    gyro_noise_radps, accel_noise_mps2 : the grid's values, > 0.
    select : the strategy whose mean ADE over the sequences chooses ("fixed" by default).

    Raises
    ------
    ConfigError : an empty grid, a value <= 0, or a selection strategy that is not evaluated
        or was skipped on a sequence.
    """
    gyros, accels = [float(v) for v in gyro_noise_radps], [float(v) for v in accel_noise_mps2]
    if not prepared or not gyros or not accels or min(gyros + accels) <= 0:
        raise ConfigError(
            f"IMU noise grid: need sequences and values > 0, got {len(prepared)} sequence(s), "
            f"gyro {gyros}, accel {accels}"
        )
    names = {s.name for p in prepared for s in p.strategies}
    if select not in names:
        raise ConfigError(f"selection strategy {select!r} is not evaluated; have {sorted(names)}")
    points = []
    for gyro in gyros:
        for accel in accels:
            varied = KalmanConfig.model_validate(
                {**settings.model_dump(), "gyro_noise_radps": gyro, "accel_noise_mps2": accel}
            )
            ade: dict[str, dict[str, float]] = {}
            nees: dict[str, dict[str, float]] = {}
            for p in prepared:
                for r in filter_sequence(p, varied).results:
                    if r.skipped is not None:
                        if r.strategy == select:
                            raise ConfigError(
                                f"selection strategy {select!r} was skipped on sequence "
                                f"{p.reader.sequence}: {r.skipped}"
                            )
                        continue
                    ade.setdefault(r.strategy, {})[p.reader.sequence] = r.ade_m
                    if r.nees is not None:
                        nees.setdefault(r.strategy, {})[p.reader.sequence] = r.nees.mean_nees
            points.append(NoisePoint(gyro, accel, ade, nees))
    best = min(points, key=lambda p: p.mean_ade_m(select))
    return NoiseTuning(tuple(p.reader.sequence for p in prepared), select, tuple(points), best)
