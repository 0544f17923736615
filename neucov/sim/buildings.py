"""Street-side buildings: blocks with piers, floor bands, window sills and gaps between them.

The facade detail matters for ICP: pier sides, sills and the end walls at the gaps are the
surfaces whose normals point along the street, which is what pins motion along it.
"""

from __future__ import annotations

import numpy as np

from neucov.sim import meshes as m
from neucov.sim.meshes import MeshBuilder
from neucov.sim.route import Piece, Route


def buildings(
    b: MeshBuilder,
    route: Route,
    p: Piece,
    side: int,
    facade_m: float,
    rng: np.random.Generator,
    max_width_m: float,
) -> None:
    """Line one side of piece ``p`` with buildings whose facades stand ``facade_m`` (+0-1.5 m)
    from the centreline; ``side`` is +1 (left) or -1 (right); gaps of 1.5-6 m between them.
    """
    s = p.start_m + rng.uniform(0.0, 3.0)
    while s < p.end_m - 2.0:
        width = min(rng.uniform(min(6.0, max_width_m), max_width_m), p.end_m - s)
        T = route.frame(s + width / 2)
        front = facade_m + rng.uniform(0.0, 1.5)
        _building(b, T, side, front, width, rng)
        gap = rng.uniform(1.5, 6.0)
        if rng.random() < 0.4:  # a fence closes some of the gaps
            y0, y1 = sorted((side * front, side * (front + 0.05)))
            b.box(
                route.frame(s + width + gap / 2), (-gap / 2, y0, 0.0), (gap / 2, y1, 1.6), m.FENCE
            )
        s += width + gap


def _building(
    b: MeshBuilder, T: np.ndarray, side: int, front: float, width: float, rng: np.random.Generator
):
    """A block whose facade (at lateral ``front``) has piers, floor bands and recessed openings."""
    floors = int(rng.integers(2, 7))
    floor_m = rng.uniform(2.8, 3.4)
    height = floors * floor_m + rng.uniform(0.5, 1.5)
    recess = rng.uniform(0.25, 0.45)
    depth = rng.uniform(10.0, 16.0)

    def span(a: float, c: float) -> tuple[float, float]:  # lateral distances -> ordered y
        return tuple(sorted((side * a, side * c)))

    x0, x1 = -width / 2, width / 2
    ya, yb = span(front + recess, front + depth)
    b.box(T, (x0, ya, 0.0), (x1, yb, height), m.BUILDING)
    ya, yb = span(front, front + recess)
    n_bays = max(int(width // rng.uniform(2.5, 3.5)), 1)
    edges = np.linspace(x0, x1, n_bays + 1)
    pier = 0.5
    for x in edges:  # piers between the bays, protruding by the recess depth
        b.box(T, (max(x - pier / 2, x0), ya, 0.0), (min(x + pier / 2, x1), yb, height), m.BUILDING)
    door_bay = int(rng.integers(0, n_bays))
    for k in range(floors + 1):  # floor bands, a parapet on top
        z = k * floor_m
        b.box(T, (x0, ya, z), (x1, yb, min(z + 0.4, height)), m.BUILDING)
        if k == floors:
            b.box(T, (x0, ya, z), (x1, yb, height), m.BUILDING)
            continue
        for bay in range(n_bays):  # window sills; the door bay of the ground floor has none
            if k == 0 and bay == door_bay:
                continue
            b.box(T, (edges[bay], ya, z + 0.4), (edges[bay + 1], yb, z + 1.0), m.BUILDING)
