"""The package's layering, read from its own imports (every import, at any depth of a function).

The layers, bottom up (README, "Architecture"):

* base: ``errors``, ``canonical``, ``provenance``, ``config``, ``neighbours``, ``grnn``, ``mcap_common``,
  ``anatomy`` and the signal helpers: each imports only the base modules below it;
* libraries: ``formats/`` (the readers), ``sim/`` (the only importer of dartpy), ``viz/`` (the only importer
  of cv2 and matplotlib), ``export/`` (the exporters), ``landmarks``, ``metrics``;
* stages: ``ingest``, ``retarget``, ``subsample``, ``learn``, ``track``, ``report``: side by side, never
  importing each other;
* orchestration: ``run``, ``batch`` (the only importer of dask), ``worker``, ``bench``, ``fuzz``, ``cli``.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

import pipeline

ROOT = Path(pipeline.__file__).resolve().parent

BASE = {"errors", "canonical", "provenance", "config", "neighbours", "grnn", "mcap_common", "signal_filters", "anatomy"}
STAGES = {"ingest", "retarget", "subsample", "learn", "track", "report"}
ORCHESTRATION = {"run", "batch", "worker", "bench", "ablation", "fuzz", "cli", "__main__"}
LIBRARY_PACKAGES = {"formats", "sim", "viz", "export"}

#: What each base module may import of the package (besides itself).
BASE_ALLOWED = {
    "errors": set(),
    "provenance": {"pipeline"},
    "canonical": {"errors", "provenance"},
    "config": {"errors", "canonical"},
    "neighbours": set(),
    "grnn": {"errors", "canonical", "neighbours"},
    "mcap_common": {"pipeline"},
    "signal_filters": set(),
    "anatomy": set(),
}

#: Third-party packages that only one part of the package may import.
OWNERS = {
    "dartpy": "sim",
    "cv2": "viz",
    "av": "viz",
    "matplotlib": "viz",
    "PIL": "viz",
    "dask": "batch",
    "distributed": "batch",
    "ezc3d": "formats",
    "c3d": "formats",
}


def _modules() -> dict[str, Path]:
    """Dotted name within the package (``sim.control``, ``run``) -> file."""
    out = {}
    for f in sorted(ROOT.rglob("*.py")):
        rel = f.relative_to(ROOT).with_suffix("")
        parts = [p for p in rel.parts if p != "__init__"]
        out[".".join(parts) or "pipeline"] = f
    return out


def _imports(path: Path) -> set[str]:
    """Every module an import statement in ``path`` names (absolute, dotted; relative ones resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    pkg = path.relative_to(ROOT.parent).with_suffix("").parts
    pkg = pkg[:-1] if pkg[-1] != "__init__" else pkg[:-1]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(pkg[: len(pkg) - node.level + 1])
                mod = f"{base}.{node.module}" if node.module else base
            else:
                mod = node.module or ""
            found.add(mod)
            # ``from pipeline import landmarks`` imports the module pipeline.landmarks.
            if mod == "pipeline":
                found |= {f"pipeline.{a.name}" for a in node.names if (ROOT / f"{a.name}.py").exists()
                          or (ROOT / a.name).is_dir()}
    return found


def _top(name: str) -> str:
    """A module of ours by its first part below ``pipeline`` (``sim``, ``run``), or '' for another package."""
    parts = name.split(".")
    if parts[0] != "pipeline":
        return ""
    return parts[1] if len(parts) > 1 else "pipeline"


MODULES = _modules()
IMPORTS = {name: _imports(path) for name, path in MODULES.items()}


def _ours(name: str) -> set[str]:
    """The parts of the package that module ``name`` imports (its own part left out)."""
    own = name.split(".")[0]
    return {_top(m) for m in IMPORTS[name] if _top(m) and _top(m) != own}


def test_every_module_is_in_a_layer():
    tops = {name.split(".")[0] for name in MODULES} - {"pipeline"}
    known = BASE | STAGES | ORCHESTRATION | LIBRARY_PACKAGES | {"landmarks", "metrics"}
    assert tops <= known, f"place these in a layer (tests/test_layering.py): {sorted(tops - known)}"


@pytest.mark.parametrize("dep, owner", sorted(OWNERS.items()))
def test_one_part_of_the_package_imports_each_heavy_dependency(dep, owner):
    users = {name for name, imps in IMPORTS.items() if any(m == dep or m.startswith(dep + ".") for m in imps)}
    assert {u.split(".")[0] for u in users} <= {owner}, sorted(users)


#: Heavy dependencies that one module (not only one part of the package) may import.
MODULE_OWNERS = {"numba": "sim.kernels"}


@pytest.mark.parametrize("dep, owner", sorted(MODULE_OWNERS.items()))
def test_one_module_imports_each_compiler(dep, owner):
    users = {name for name, imps in IMPORTS.items() if any(m == dep or m.startswith(dep + ".") for m in imps)}
    assert users == {owner}, sorted(users)


@pytest.mark.parametrize("name", sorted(n for n in MODULES if n.split(".")[0] in BASE))
def test_base_modules_import_nothing_above_them(name):
    allowed = BASE_ALLOWED[name.split(".")[0]]
    assert _ours(name) <= allowed, sorted(_ours(name) - allowed)


@pytest.mark.parametrize("name", sorted(n for n in MODULES if n.split(".")[0] in LIBRARY_PACKAGES | {"landmarks", "metrics"}))
def test_libraries_import_no_stage_orchestration_or_other_library(name):
    bad = _ours(name) - BASE - {"pipeline"}
    assert not bad, f"{name} imports {sorted(bad)}"


@pytest.mark.parametrize("name", sorted(n for n in MODULES if n.split(".")[0] in STAGES))
def test_stages_never_import_each_other(name):
    bad = _ours(name) & (STAGES | ORCHESTRATION)
    assert not bad, f"{name} imports {sorted(bad)}"


def test_no_module_shadows_the_standard_library_or_a_dependency():
    import importlib.metadata as md

    # Top-level import names of every installed distribution but ours (the package itself is "pipeline").
    deps = {name for name, dists in md.packages_distributions().items() if "dsmc-pipeline" not in dists}
    names = {n.split(".")[-1] for n in MODULES if n != "pipeline"}
    shadows = sorted(n for n in names if n in sys.stdlib_module_names or n in deps)
    assert not shadows, shadows
