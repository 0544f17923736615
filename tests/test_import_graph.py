"""The library never reaches the edge: no neucov module (outside neucov.flows, which is the
checkout's flows/) imports MLflow, Prefect, typer, rich or the flows, at file level or lazily
inside a function, and no stage imports another stage's internals."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import neucov

LIBRARY = Path(neucov.__file__).resolve().parent
EDGE_PACKAGES = ("mlflow", "prefect", "prefect_dask", "prefect_ray", "typer", "rich")
STAGES = ("generation", "learning", "evaluation")


def library_modules() -> dict[str, Path]:
    out = {}
    for path in sorted(LIBRARY.rglob("*.py")):
        rel = path.relative_to(LIBRARY).with_suffix("")
        parts = ["neucov", *rel.parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def imported_names(path: Path, module: str) -> list[tuple[int, str]]:
    """(line, dotted name) of every import in the file, wherever it sits."""
    tree = ast.parse(path.read_text(), str(path))
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the module's package
                base = module.split(".")[: -node.level or None]
                if path.name == "__init__.py":
                    base = module.split(".")[: len(module.split(".")) - node.level + 1]
                prefix = ".".join(base)
                mod = f"{prefix}.{node.module}" if node.module else prefix
            else:
                mod = node.module or ""
            names.append((node.lineno, mod))
            names += [(node.lineno, f"{mod}.{a.name}") for a in node.names]
    return names


def test_library_modules_found():
    modules = library_modules()
    assert "neucov.generation.job" in modules and "neucov.learning.fit" in modules
    assert not any(m.startswith("neucov.flows") for m in modules), "flows/ is not in neucov/"


def test_no_edge_import_anywhere_in_the_library():
    bad = []
    for module, path in library_modules().items():
        for line, name in imported_names(path, module):
            top = name.split(".")[0]
            if top in EDGE_PACKAGES or name.startswith("neucov.flows") or top == "flows":
                bad.append(f"{path.relative_to(LIBRARY.parent)}:{line} imports {name}")
    assert not bad, "\n".join(bad)


def test_stages_use_each_other_only_through_their_entry():
    """A stage may use another stage's package (its __init__ exports), never its modules.
    (neucov.config, the composition root of the settings, may name every section's module.)"""
    bad = []
    for module, path in library_modules().items():
        parts = module.split(".")
        own = parts[1] if len(parts) > 1 else None
        if own not in STAGES:
            continue
        for line, name in imported_names(path, module):
            p = name.split(".")
            # `from neucov.learning import X` shows up as neucov.learning.X: allowed when X is
            # exported by the stage package, not a submodule
            other_stage = len(p) >= 3 and p[0] == "neucov" and p[1] in STAGES and p[1] != own
            if other_stage and (LIBRARY / p[1] / f"{p[2]}.py").is_file():
                bad.append(f"{path.relative_to(LIBRARY.parent)}:{line} imports {name}")
    assert not bad, "\n".join(bad)


BLOCKER = """
import importlib.abc, sys
BLOCKED = {blocked!r}
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED or name.startswith("neucov.flows"):
            raise ImportError(f"blocked edge import: {{name}}")
        return None
sys.meta_path.insert(0, Block())
import importlib
for name in {modules!r}:
    importlib.import_module(name)
print("imported", len({modules!r}))
"""


def test_every_library_module_imports_with_the_edge_blocked():
    modules = [m for m in library_modules() if not m.endswith("__main__")]
    code = BLOCKER.format(blocked=EDGE_PACKAGES, modules=modules)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"imported {len(modules)}" in done.stdout


def test_the_blocker_can_fail():
    """The same harness reports an edge import when a module makes one."""
    code = BLOCKER.format(blocked=EDGE_PACKAGES, modules=["neucov.flows.tracking"])
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode != 0 and "blocked edge import" in done.stderr
