"""Triangle soup with per-triangle SemanticKITTI labels, and the primitives the world is built of.

Every primitive is placed with a (4, 4) T_map_local: the local frame of the road at a station
(x along the road, y to the left, z up), so objects line up with the road on curves too.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from neucov.sim.route import Route

# SemanticKITTI class ids (the real ones).
UNLABELED, CAR, ROAD, PARKING, SIDEWALK, OTHER_GROUND = 0, 10, 40, 44, 48, 49
BUILDING, FENCE, OTHER_STRUCTURE = 50, 51, 52
VEGETATION, TRUNK, TERRAIN, POLE, TRAFFIC_SIGN = 70, 71, 72, 80, 81

_BOX_TRIANGLES = np.array(
    [
        [0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
        [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7],
    ]
)  # fmt: skip


class MeshBuilder:
    """Collects triangles with a semantic class and an instance id per triangle."""

    def __init__(self) -> None:
        self._vertices: list[np.ndarray] = []
        self._triangles: list[np.ndarray] = []
        self._semantic: list[np.ndarray] = []
        self._instance: list[np.ndarray] = []
        self._n_vertices = 0
        self._next_instance: dict[int, int] = {}

    def new_instance(self, semantic: int) -> int:
        """The next instance id (1, 2, ...) of class ``semantic``."""
        self._next_instance[semantic] = self._next_instance.get(semantic, 0) + 1
        return self._next_instance[semantic]

    def add(self, vertices: np.ndarray, triangles: np.ndarray, semantic: int, instance: int = 0):
        """Add (V, 3) map-frame vertices and (T, 3) vertex indices (local to ``vertices``)."""
        self._vertices.append(np.asarray(vertices, dtype=np.float64))
        self._triangles.append(np.asarray(triangles, dtype=np.int64) + self._n_vertices)
        self._semantic.append(np.full(len(triangles), semantic, dtype=np.uint16))
        self._instance.append(np.full(len(triangles), instance, dtype=np.uint16))
        self._n_vertices += len(vertices)

    def box(self, T_map_local: np.ndarray, lo: tuple, hi: tuple, semantic: int, instance: int = 0):
        """An axis-aligned box [lo, hi] (local metres) placed by T_map_local."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        unit = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
        corners = np.vstack([unit, unit + [0, 0, 1]]) * (hi - lo) + lo
        self.add(_apply(T_map_local, corners), _BOX_TRIANGLES, semantic, instance)

    def cylinder(
        self,
        T_map_local: np.ndarray,
        xy: tuple,
        radius: float,
        z: tuple,
        semantic: int,
        instance: int = 0,
    ):
        """A vertical cylinder of ``radius`` at local (x, y), from z[0] to z[1]."""
        mesh = o3d.geometry.TriangleMesh.create_cylinder(radius, z[1] - z[0], resolution=12)
        v = np.asarray(mesh.vertices) + [xy[0], xy[1], 0.5 * (z[0] + z[1])]
        self.add(_apply(T_map_local, v), np.asarray(mesh.triangles), semantic, instance)

    def ellipsoid(
        self, T_map_local: np.ndarray, centre: tuple, radii: tuple, semantic: int, instance: int = 0
    ):
        """An ellipsoid with semi-axes ``radii`` (local metres) around local ``centre``."""
        mesh = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=8)
        v = np.asarray(mesh.vertices) * radii + centre
        self.add(_apply(T_map_local, v), np.asarray(mesh.triangles), semantic, instance)

    def strip(
        self,
        route: Route,
        s0: float,
        s1: float,
        rail_a: tuple,
        rail_b: tuple,
        semantic: int,
        step_m: float = 1.0,
    ):
        """A surface that follows the road from station s0 to s1 between two rails.

        Each rail is (lateral_m, z_m): equal z gives a horizontal band (road, sidewalk), equal
        lateral a vertical one (curb, wall).
        """
        n = max(int(np.ceil((s1 - s0) / step_m)), 1) + 1
        s = np.linspace(s0, s1, n)
        rails = []
        for lateral, z in (rail_a, rail_b):
            xy = route.point(s, lateral)
            rails.append(np.column_stack([xy, np.full(n, z)]))
        vertices = np.vstack(rails)
        i = np.arange(n - 1)
        triangles = np.vstack(
            [np.column_stack([i, i + 1, n + i]), np.column_stack([i + 1, n + i + 1, n + i])]
        )
        self.add(vertices, triangles, semantic)

    def plane(self, x: tuple, y: tuple, z: float, semantic: int):
        """A horizontal map-frame rectangle x[0]..x[1], y[0]..y[1] at height z."""
        v = np.array([[x[0], y[0], z], [x[1], y[0], z], [x[1], y[1], z], [x[0], y[1], z]])
        self.add(v, np.array([[0, 1, 2], [0, 2, 3]]), semantic)

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(V, 3) vertices, (T, 3) triangles, (T,) semantic ids, (T,) instance ids."""
        return (
            np.vstack(self._vertices),
            np.vstack(self._triangles),
            np.concatenate(self._semantic),
            np.concatenate(self._instance),
        )


def _apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]
