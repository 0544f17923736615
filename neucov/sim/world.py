"""The procedural world: streets, a tunnel, a turn and an open field along a route.

Streets are well constrained for ICP: raised sidewalks, parking lanes with parked cars, poles
with traffic signs, trees, and building facades with recessed windows and doors and gaps between
buildings. Two stretches are degenerate on purpose: a straight tunnel with smooth walls and
ceiling (nothing constrains motion along it) and an open field that is flat ground only (nothing
constrains x, y and yaw). Every triangle carries a SemanticKITTI class and an instance id.

Frames: the map frame is ENU (x east, y north, z up); the road surface is z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from neucov.sim import meshes as m
from neucov.sim.buildings import buildings
from neucov.sim.meshes import MeshBuilder
from neucov.sim.route import Piece, Route

ROAD_HALF_M = 3.5
PARKING_M = 2.0
CURB_M = 0.15
SIDEWALK_M = 3.0
TUNNEL_HALF_M = 5.5
TUNNEL_HEIGHT_M = 5.5
FIELD_HALF_M = 150.0


@dataclass(frozen=True)
class World:
    """A triangle mesh world ready for ray casting.

    scene : open3d.t.geometry.RaycastingScene holding one geometry (the whole world).
    semantic : (T,) uint16 SemanticKITTI class per triangle.
    instance : (T,) uint16 instance id per triangle (cars, poles, signs, trees numbered; else 0).
    route : the road centreline the world was built along.
    """

    scene: o3d.t.geometry.RaycastingScene
    semantic: np.ndarray
    instance: np.ndarray
    route: Route

    @property
    def n_triangles(self) -> int:
        return len(self.semantic)


def build_world(route: Route, rng: np.random.Generator) -> World:
    """Build the world along ``route``; ``rng`` draws every object, so a seed fixes the world."""
    builder = MeshBuilder()
    lo = np.min(route.point(np.linspace(route.start_m, route.end_m, 200)), axis=0) - 250.0
    hi = np.max(route.point(np.linspace(route.start_m, route.end_m, 200)), axis=0) + 250.0
    # Slightly below the road so road, sidewalk and field strips always win against it.
    builder.plane((lo[0], hi[0]), (lo[1], hi[1]), -0.03, m.TERRAIN)
    for piece in route.pieces:
        if piece.name == "tunnel":
            _tunnel(builder, route, piece)
        elif piece.name == "field":
            _field(builder, route, piece)
        else:
            _street(builder, route, piece, rng, inner_side_open=piece.name == "turn")
    vertices, triangles, semantic, instance = builder.build()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(vertices.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(triangles.astype(np.int32))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return World(scene=scene, semantic=semantic, instance=instance, route=route)


def _street(
    b: MeshBuilder, route: Route, p: Piece, rng: np.random.Generator, inner_side_open: bool
):
    step = 0.5 if p.turn_rad else 1.0
    parking = ROAD_HALF_M + PARKING_M
    walk = parking + SIDEWALK_M
    b.strip(route, p.start_m, p.end_m, (-ROAD_HALF_M, 0.0), (ROAD_HALF_M, 0.0), m.ROAD, step)
    for side in (1, -1):
        b.strip(
            route,
            p.start_m,
            p.end_m,
            (side * ROAD_HALF_M, 0.0),
            (side * parking, 0.0),
            m.PARKING,
            step,
        )
        b.strip(
            route,
            p.start_m,
            p.end_m,
            (side * parking, 0.0),
            (side * parking, CURB_M),
            m.SIDEWALK,
            step,
        )
        # A left turn's inner side (left) has too small a radius for buildings: an open corner.
        open_corner = inner_side_open and side == np.sign(p.turn_rad)
        outer = walk if open_corner else walk + 3.0
        b.strip(
            route,
            p.start_m,
            p.end_m,
            (side * parking, CURB_M),
            (side * outer, CURB_M),
            m.SIDEWALK,
            step,
        )
        _parked_cars(b, route, p, side, rng)
        _poles_and_trees(b, route, p, side, rng)
        if not open_corner:
            buildings(b, route, p, side, walk, rng, max_width_m=8.0 if p.turn_rad else 25.0)


def _parked_cars(b: MeshBuilder, route: Route, p: Piece, side: int, rng: np.random.Generator):
    s = p.start_m + rng.uniform(0.0, 6.0)
    while s + 4.5 < p.end_m:
        if rng.random() < 0.6:
            T = route.frame(s + 2.2)
            lateral = side * (ROAD_HALF_M + 0.5 * PARKING_M + rng.uniform(-0.15, 0.15))
            length, width = rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.9)
            instance = b.new_instance(m.CAR)
            y0, y1 = lateral - width / 2, lateral + width / 2
            b.box(T, (-length / 2, y0, 0.3), (length / 2, y1, 1.0), m.CAR, instance)
            b.box(T, (-length / 4, y0 + 0.1, 1.0), (length / 4, y1 - 0.1, 1.5), m.CAR, instance)
        s += rng.uniform(5.0, 9.0)


def _poles_and_trees(b: MeshBuilder, route: Route, p: Piece, side: int, rng: np.random.Generator):
    curb = ROAD_HALF_M + PARKING_M
    s = p.start_m + rng.uniform(2.0, 10.0)
    while s < p.end_m - 1.0:
        T = route.frame(s)
        if rng.random() < 0.5:
            instance = b.new_instance(m.POLE)
            y = side * (curb + 0.5)
            b.cylinder(
                T,
                (0.0, y),
                rng.uniform(0.08, 0.14),
                (CURB_M, rng.uniform(4.5, 8.0)),
                m.POLE,
                instance,
            )
            if rng.random() < 0.5:
                sign = b.new_instance(m.TRAFFIC_SIGN)
                half = rng.uniform(0.3, 0.45)
                # Faces the traffic: its normal is along the road, which pins motion along it.
                b.box(
                    T,
                    (-0.15, y - half, 2.2),
                    (-0.12, y + half, 2.2 + 2 * half),
                    m.TRAFFIC_SIGN,
                    sign,
                )
        else:
            instance = b.new_instance(m.TRUNK)
            y = side * (curb + 1.8)
            height = rng.uniform(2.0, 3.5)
            b.cylinder(
                T, (0.0, y), rng.uniform(0.12, 0.25), (CURB_M, height + 0.5), m.TRUNK, instance
            )
            r = rng.uniform(1.5, 2.8)
            b.ellipsoid(
                T, (0.0, y, height + r), (r, r, r * rng.uniform(0.8, 1.2)), m.VEGETATION, instance
            )
        s += rng.uniform(8.0, 16.0)


def _tunnel(b: MeshBuilder, route: Route, p: Piece):
    """Straight tunnel: road, raised walkways, smooth walls and ceiling, portals at both ends."""
    half, walkway = TUNNEL_HALF_M, TUNNEL_HALF_M - 1.0
    b.strip(route, p.start_m, p.end_m, (-walkway, 0.0), (walkway, 0.0), m.ROAD, 2.0)
    for side in (1, -1):
        b.strip(
            route,
            p.start_m,
            p.end_m,
            (side * walkway, 0.0),
            (side * walkway, 0.2),
            m.OTHER_GROUND,
            2.0,
        )
        b.strip(
            route,
            p.start_m,
            p.end_m,
            (side * walkway, 0.2),
            (side * half, 0.2),
            m.OTHER_GROUND,
            2.0,
        )
        b.strip(
            route,
            p.start_m,
            p.end_m,
            (side * half, 0.0),
            (side * half, TUNNEL_HEIGHT_M),
            m.OTHER_STRUCTURE,
            2.0,
        )
    b.strip(
        route,
        p.start_m,
        p.end_m,
        (-half, TUNNEL_HEIGHT_M),
        (half, TUNNEL_HEIGHT_M),
        m.OTHER_STRUCTURE,
        2.0,
    )
    # Portal walls: the hillside the tunnel goes through, with the opening cut out.
    for s, x0, x1 in ((p.start_m, -1.0, 0.0), (p.end_m, 0.0, 1.0)):
        T = route.frame(s)
        b.box(T, (x0, half, 0.0), (x1, 40.0, 14.0), m.OTHER_STRUCTURE)
        b.box(T, (x0, -40.0, 0.0), (x1, -half, 14.0), m.OTHER_STRUCTURE)
        b.box(T, (x0, -half, TUNNEL_HEIGHT_M), (x1, half, 14.0), m.OTHER_STRUCTURE)
    T = route.frame(p.start_m)  # the hill itself, above and beside the tube
    b.box(T, (0.0, half + 0.01, 0.0), (p.length_m, 40.0, 14.0), m.TERRAIN)
    b.box(T, (0.0, -40.0, 0.0), (p.length_m, -half - 0.01, 14.0), m.TERRAIN)
    b.box(T, (0.0, -half, TUNNEL_HEIGHT_M + 0.01), (p.length_m, half, 14.0), m.TERRAIN)


def _field(b: MeshBuilder, route: Route, p: Piece):
    """Open field: a straight road through flat terrain level with it, nothing standing."""
    b.strip(route, p.start_m, p.end_m, (-ROAD_HALF_M, 0.0), (ROAD_HALF_M, 0.0), m.ROAD, 2.0)
    for side in (1, -1):
        b.strip(
            route,
            p.start_m,
            p.end_m,
            (side * ROAD_HALF_M, 0.0),
            (side * FIELD_HALF_M, 0.0),
            m.TERRAIN,
            2.0,
        )
