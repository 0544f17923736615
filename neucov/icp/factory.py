"""The ICP engine factory, and the engine's identity in the tables.

`engine_name` is the single source of the `engine` column: the factory names every engine it
builds with it, so the writers that stamp ``engine.name`` and the readers that select rows of a
configuration agree by construction.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from neucov.icp.engine import IcpConfig, IcpEngine

#: The engines `make_engine` builds (the values `icp.engine` accepts).
ENGINES = ("open3d", "fast")


def engine_name(settings: IcpConfig) -> str:
    """The `engine` column of the rows that ``settings`` produce."""
    return str(settings.engine)


def make_engine(settings: IcpConfig, threads: int = 1) -> IcpEngine:
    """The ICP engine ``settings.engine`` names, on ``threads`` threads."""
    name = engine_name(settings)
    if name == "open3d":
        from neucov.icp.open3d_engine import Open3dEngine, set_open3d_threads

        set_open3d_threads(threads)
        return Open3dEngine(settings, name=name)
    if name == "fast":
        from neucov.icp.fast_engine import FastEngine

        return FastEngine(settings, n_threads=threads, name=name)
    raise ValueError(f"unknown ICP engine {name!r}; expected one of {ENGINES}")
