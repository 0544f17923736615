"""The simulated route: a planar road centreline made of named pieces, with smooth curvature.

The centreline lives in the simulator's map frame (ENU: x east, y north, z up; the road surface is
the plane z = 0). A station s (metres along the centreline) gives a point, a heading (radians, 0 =
east, counter-clockwise positive) and a curvature (1/m, positive = turning left). Curvature is
smooth (smoothstep ramps into and out of each turn, with continuous slope) so the yaw rate and
the lateral acceleration of a vehicle that follows the route never jump or kink.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Station step (m) of the sampled centreline; positions between samples are interpolated.
_STEP_M = 0.02


@dataclass(frozen=True)
class Piece:
    """One piece of the route.

    name : the segment it belongs to ("street", "tunnel", "turn", "field").
    start_m, end_m : stations (m) where it begins and ends.
    turn_rad : total heading change across the piece (0 for straight pieces).
    """

    name: str
    start_m: float
    end_m: float
    turn_rad: float = 0.0

    @property
    def length_m(self) -> float:
        return self.end_m - self.start_m


class Route:
    """A centreline sampled every 2 cm from the first piece's start station.

    Parameters
    ----------
    pieces : consecutive pieces (each starts where the previous one ends).
    """

    def __init__(self, pieces: list[Piece]):
        for a, b in zip(pieces[:-1], pieces[1:], strict=True):
            if abs(a.end_m - b.start_m) > 1e-9:
                raise ValueError(f"pieces must be consecutive: {a} then {b}")
        self.pieces = tuple(pieces)
        self.start_m = pieces[0].start_m
        self.end_m = pieces[-1].end_m
        n = int(np.ceil((self.end_m - self.start_m) / _STEP_M)) + 1
        self._s = np.linspace(self.start_m, self.end_m, n)
        self._kappa = np.zeros(n)
        for piece in pieces:
            if piece.turn_rad:
                self._kappa += _turn_curvature(self._s, piece)
        ds = np.diff(self._s)
        # Trapezoid on kappa, midpoint heading per step: second-order accurate in the 2 cm step.
        self._heading = np.concatenate(
            [[0.0], np.cumsum(0.5 * (self._kappa[1:] + self._kappa[:-1]) * ds)]
        )
        mid = (
            self._heading[:-1]
            + 0.5 * ds * self._kappa[:-1]
            + ds * (self._kappa[1:] - self._kappa[:-1]) / 8
        )
        self._x = np.concatenate([[0.0], np.cumsum(np.cos(mid) * ds)])
        self._y = np.concatenate([[0.0], np.cumsum(np.sin(mid) * ds)])

    def piece_at(self, s_m: float) -> Piece:
        """The piece that contains station ``s_m`` (the last one past the end)."""
        for piece in self.pieces:
            if s_m < piece.end_m:
                return piece
        return self.pieces[-1]

    def curvature(self, s_m: np.ndarray) -> np.ndarray:
        """(N,) curvature (1/m) at stations (N,)."""
        return np.interp(s_m, self._s, self._kappa)

    def heading(self, s_m: np.ndarray) -> np.ndarray:
        """(N,) heading (rad, 0 = east, counter-clockwise) at stations (N,)."""
        return np.interp(s_m, self._s, self._heading)

    def point(self, s_m: np.ndarray, lateral_m: np.ndarray | float = 0.0) -> np.ndarray:
        """(N, 2) map-frame x, y of the point ``lateral_m`` left of the centreline at ``s_m``.

        Parameters
        ----------
        s_m : (N,) stations, metres.
        lateral_m : (N,) or scalar, metres, positive = left of the driving direction.
        """
        s_m = np.atleast_1d(np.asarray(s_m, dtype=np.float64))
        h = self.heading(s_m)
        x = np.interp(s_m, self._s, self._x) - np.sin(h) * lateral_m
        y = np.interp(s_m, self._s, self._y) + np.cos(h) * lateral_m
        return np.column_stack([x, y])

    def frame(self, s_m: float) -> np.ndarray:
        """(4, 4) T_map_local at station ``s_m``: x along the road, y left, z up, on z = 0."""
        h = float(self.heading(np.array([s_m]))[0])
        T = np.eye(4)
        T[:2, :2] = [[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]]
        T[:2, 3] = self.point(np.array([s_m]))[0]
        return T


def _turn_curvature(s: np.ndarray, piece: Piece) -> np.ndarray:
    """Curvature of a turn piece: smoothstep ramps over its first and last quarter, flat between.

    The plateau is chosen so that the heading change over the piece is ``piece.turn_rad``.
    """
    ramp = piece.length_m / 4
    kappa_max = piece.turn_rad / (piece.length_m - ramp)
    u = s - piece.start_m
    x = np.clip(np.minimum(u, piece.length_m - u) / ramp, 0.0, 1.0)
    shape = x * x * (3.0 - 2.0 * x)  # integrates to ramp / 2 like a linear ramp
    inside = (u >= 0) & (u <= piece.length_m)
    return np.where(inside, kappa_max * shape, 0.0)


def build_route(
    drive_m: float,
    lead_in_m: float = 60.0,
    lead_out_m: float = 60.0,
    rng: np.random.Generator | None = None,
) -> Route:
    """The route, scaled to a drive of ``drive_m`` metres starting at station 0.

    Default (``rng`` None): street -> tunnel -> street, 90 deg left turn, street -> open field ->
    street. With ``rng`` a varied layout is drawn: the tunnel, the turn and the field in a random
    order between streets, the turn to a random side by 60-120 deg, and the tunnel's and the
    field's lengths scaled by 0.75-1.25 (the streets share what is left). The turn keeps a
    length of at least 20 m (a radius of about 10 m); the other pieces share the rest of the drive.
    The first and last streets extend ``lead_in_m`` before the start and ``lead_out_m`` past the
    end so the first and last scans see a street too.
    """
    if drive_m <= 0:
        raise ValueError(f"drive length must be positive, got {drive_m} m")
    turn_m = max(0.12 * drive_m, 20.0)
    rest = max(drive_m - turn_m, 1.0)
    features: list[tuple[str, float | None]] = [("tunnel", 0.28), ("turn", None), ("field", 0.32)]
    turn_rad = np.pi / 2
    if rng is not None:
        order = rng.permutation(len(features))
        features = [
            (name, None if share is None else share * rng.uniform(0.75, 1.25))
            for name, share in (features[i] for i in order)
        ]
        turn_rad = float(rng.choice([-1.0, 1.0]) * np.deg2rad(rng.uniform(60.0, 120.0)))
    # Streets before, between and after the features, in the default's proportions 12:8:8:12.
    scale = 1.0 if rng is None else (1.0 - sum(v for _, v in features if v is not None)) / 0.40
    street_shares = iter([share * scale for share in (0.12, 0.08, 0.08, 0.12)])
    shares: list[tuple[str, float | None]] = [("street", next(street_shares))]
    for feature in features:
        shares += [feature, ("street", next(street_shares))]
    pieces: list[Piece] = []
    s = -lead_in_m
    for index, (name, share) in enumerate(shares):
        length = turn_m if share is None else share * rest
        if index == 0:
            length += lead_in_m
        if index == len(shares) - 1:
            length += lead_out_m
        pieces.append(Piece(name, s, s + length, turn_rad if name == "turn" else 0.0))
        s += length
    return Route(pieces)
