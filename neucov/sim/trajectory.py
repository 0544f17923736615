"""The drive: a vehicle following the route with a smooth speed profile and small roll and pitch.

Everything is a closed-form function of time, with exact first derivatives (and the second
derivative of position), so the IMU is computed from the same motion rather than by
differencing the poses. The LiDAR (and the simulated IMU, which sits at the LiDAR origin with
its axes aligned) is mounted ``mount_height_m`` above the road, on the centreline.

Attitude: R_map_velo = Rz(yaw) @ Ry(pitch) @ Rx(roll) (x forward, y left, z up; OXTS signs:
roll positive = left side up, pitch positive = front down, yaw 0 = east, counter-clockwise).
Roll and pitch come from road unevenness (slow sinusoids of a few tenths of a degree) and pitch
also from braking and accelerating (the nose dips when braking).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from neucov.sim.route import Route, build_route

MOUNT_HEIGHT_M = 1.73
_PITCH_PER_ACCEL = 0.004  # rad per m/s^2 of longitudinal acceleration (suspension squat/dive)


@dataclass(frozen=True)
class Motion:
    """Smooth time functions of the drive, drawn once from a seed.

    speed_mps : the mean speed; the speed is speed_mps * (1 + sum a_i sin(w_i t + p_i)).
    """

    speed_mps: float
    speed_amp: tuple[float, float]
    speed_w: tuple[float, float]
    speed_phase: tuple[float, float]
    roll_amp_rad: float
    roll_w: float
    roll_phase: float
    pitch_amp_rad: float
    pitch_w: float
    pitch_phase: float

    @classmethod
    def draw(cls, speed_mps: float, rng: np.random.Generator) -> Motion:
        return cls(
            speed_mps=speed_mps,
            speed_amp=(0.2, 0.1),
            speed_w=(2 * np.pi / rng.uniform(15.0, 25.0), 2 * np.pi / rng.uniform(5.0, 9.0)),
            speed_phase=(rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi)),
            roll_amp_rad=np.deg2rad(rng.uniform(0.2, 0.4)),
            roll_w=2 * np.pi / rng.uniform(2.0, 4.0),
            roll_phase=rng.uniform(0, 2 * np.pi),
            pitch_amp_rad=np.deg2rad(rng.uniform(0.2, 0.4)),
            pitch_w=2 * np.pi / rng.uniform(1.5, 3.0),
            pitch_phase=rng.uniform(0, 2 * np.pi),
        )

    def _speed_terms(self):
        return zip(self.speed_amp, self.speed_w, self.speed_phase, strict=True)

    def station(self, t: np.ndarray) -> np.ndarray:
        """(N,) distance driven (m) at times t (N,) seconds."""
        s = np.asarray(t, dtype=np.float64).copy()
        for a, w, p in self._speed_terms():
            s -= a / w * (np.cos(w * t + p) - np.cos(p))
        return self.speed_mps * s

    def speed(self, t: np.ndarray) -> np.ndarray:
        """(N,) speed (m/s)."""
        v = np.ones_like(np.asarray(t, dtype=np.float64))
        for a, w, p in self._speed_terms():
            v = v + a * np.sin(w * t + p)
        return self.speed_mps * v

    def accel(self, t: np.ndarray) -> np.ndarray:
        """(N,) longitudinal acceleration dv/dt (m/s^2)."""
        return self.speed_mps * sum(a * w * np.cos(w * t + p) for a, w, p in self._speed_terms())

    def jerk(self, t: np.ndarray) -> np.ndarray:
        """(N,) d^2v/dt^2 (m/s^3)."""
        return -self.speed_mps * sum(
            a * w * w * np.sin(w * t + p) for a, w, p in self._speed_terms()
        )

    def roll_pitch(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        """(roll, pitch, roll rate, pitch rate), each (N,), radians and rad/s."""
        roll = self.roll_amp_rad * np.sin(self.roll_w * t + self.roll_phase)
        droll = self.roll_amp_rad * self.roll_w * np.cos(self.roll_w * t + self.roll_phase)
        pitch = self.pitch_amp_rad * np.sin(self.pitch_w * t + self.pitch_phase)
        dpitch = self.pitch_amp_rad * self.pitch_w * np.cos(self.pitch_w * t + self.pitch_phase)
        pitch = pitch - _PITCH_PER_ACCEL * self.accel(t)
        dpitch = dpitch - _PITCH_PER_ACCEL * self.jerk(t)
        return roll, pitch, droll, dpitch


@dataclass(frozen=True)
class Drive:
    """The ground-truth motion sampled at a set of times (the scan times unless resampled).

    times_s : (F,) seconds from the first scan.
    station_m : (F,) distance along the route.
    T_map_velo : (F, 4, 4) LiDAR poses in the map frame (ENU).
    velocity_map : (F, 3) m/s; accel_map : (F, 3) m/s^2 (kinematic, without gravity).
    rpy_rad : (F, 3) roll, pitch, yaw.
    omega_velo : (F, 3) body angular rate (rad/s) in the LiDAR/vehicle frame.
    segment : the route segment of every frame ("street", "tunnel", "turn", "field").
    """

    times_s: np.ndarray
    station_m: np.ndarray
    T_map_velo: np.ndarray
    velocity_map: np.ndarray
    accel_map: np.ndarray
    rpy_rad: np.ndarray
    omega_velo: np.ndarray
    segment: tuple[str, ...]
    route: Route
    motion: Motion

    def at(self, times_s: np.ndarray) -> Drive:
        """The same drive sampled at other times (seconds from the first scan)."""
        return sample_drive(self.motion, self.route, times_s)

    @property
    def T_world_velo(self) -> np.ndarray:
        """(F, 4, 4) LiDAR poses relative to the first LiDAR frame (the KITTI convention)."""
        return np.linalg.inv(self.T_map_velo[0]) @ self.T_map_velo


def rotation_zyx(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N, 3, 3) Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (
        np.cos(roll),
        np.sin(roll),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(yaw),
        np.sin(yaw),
    )
    R = np.empty(np.shape(roll) + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 0, 2] = (
        cy * cp,
        cy * sp * sr - sy * cr,
        cy * sp * cr + sy * sr,
    )
    R[..., 1, 0], R[..., 1, 1], R[..., 1, 2] = (
        sy * cp,
        sy * sp * sr + cy * cr,
        sy * sp * cr - cy * sr,
    )
    R[..., 2, 0], R[..., 2, 1], R[..., 2, 2] = -sp, cp * sr, cp * cr
    return R


def plan_drive(
    n_scans: int,
    scan_rate_hz: float,
    speed_mps: float,
    rng: np.random.Generator,
    route_rng: np.random.Generator | None = None,
) -> Drive:
    """Draw the motion, lay the route out for the distance it covers, and sample every scan time.

    route_rng : None lays out the default route (neucov.sim.route.build_route); a generator
        draws a varied one (the order of the degenerate stretches, the turn's side and angle).
    """
    motion = Motion.draw(speed_mps, rng)
    t = np.arange(n_scans) / scan_rate_hz
    route = build_route(float(motion.station(t)[-1]), rng=route_rng)
    return sample_drive(motion, route, t)


def sample_drive(motion: Motion, route: Route, times_s: np.ndarray) -> Drive:
    """The drive of ``motion`` along ``route`` sampled at ``times_s`` (N,) seconds (the scan
    times, or the IMU's, which the same closed forms give at any rate)."""
    t = np.asarray(times_s, dtype=np.float64)
    s = motion.station(t)
    v, dv = motion.speed(t), motion.accel(t)
    yaw, kappa = route.heading(s), route.curvature(s)
    roll, pitch, droll, dpitch = motion.roll_pitch(t)
    dyaw = v * kappa
    tangent = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)])
    normal = np.column_stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)])
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = rotation_zyx(roll, pitch, yaw)
    T[:, :2, 3] = route.point(s)
    T[:, 2, 3] = MOUNT_HEIGHT_M
    # Euler rates -> body rates for the ZYX convention.
    omega = np.column_stack(
        [
            droll - dyaw * np.sin(pitch),
            dpitch * np.cos(roll) + dyaw * np.sin(roll) * np.cos(pitch),
            -dpitch * np.sin(roll) + dyaw * np.cos(roll) * np.cos(pitch),
        ]
    )
    return Drive(
        times_s=t,
        station_m=s,
        T_map_velo=T,
        velocity_map=v[:, None] * tangent,
        accel_map=dv[:, None] * tangent + (v * v * kappa)[:, None] * normal,
        rpy_rad=np.column_stack([roll, pitch, yaw]),
        omega_velo=omega,
        segment=tuple(route.piece_at(float(x)).name for x in s),
        route=route,
        motion=motion,
    )
