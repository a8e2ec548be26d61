"""The code version follows the code, and the package works installed from a wheel, outside the tree."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
from dsmc_testutil import ROOT, SAMPLES

from pipeline.provenance import PACKAGE_DIR, code_version, versions

TRC = SAMPLES / "pyomeca_markers.trc"
RUN = ["--set", "learn.samples=1500", "--set", "video.enabled=false", "--no-progress", "--quiet"]


def test_the_code_version_hashes_every_package_file_but_bytecode(tmp_path):
    v = code_version()
    assert len(v) == 16 and int(v, 16) >= 0 and versions() == {"release": versions()["release"], "code": v}
    assert code_version(["learn.py"]) != code_version(["grnn.py"]) != v
    with pytest.raises(FileNotFoundError):
        code_version(["no_such_module.py"])


def _run(pkg_root: Path, out: Path, models: Path, cwd: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(pkg_root))
    proc = subprocess.run([sys.executable, "-m", "pipeline", "run", str(TRC), "--out", str(out), "--models",
                           str(models), *RUN], capture_output=True, text=True, cwd=cwd, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return json.loads((out / "run.json").read_text())


def test_a_rerun_redoes_what_changed_code_made(tmp_path):
    """A copy of the package: an unchanged rerun skips the capture; an edited source file makes the rerun
    redo it (the map is reused, as metrics.py does not shape it); an edit to the map's own code relearns it."""
    pkg = tmp_path / "pkg"
    shutil.copytree(PACKAGE_DIR, pkg / "pipeline", ignore=shutil.ignore_patterns("__pycache__"))
    out, models = tmp_path / "out", tmp_path / "models"
    first = _run(pkg, out, models, tmp_path)
    assert first["captures"][0]["status"] == "ok" and not first["captures"][0].get("skipped")
    assert first["code_version"] == code_version() and first["model"]["cached"] is False

    again = _run(pkg, out, models, tmp_path)
    assert again["captures"][0]["skipped"] is True and again["code_version"] == first["code_version"]

    with open(pkg / "pipeline" / "metrics.py", "a") as fh:
        fh.write("\n# an edit that changes no result is still other code\n")
    edited = _run(pkg, out, models, tmp_path)
    assert not edited["captures"][0].get("skipped") and edited["captures"][0]["status"] == "ok"
    assert edited["code_version"] != first["code_version"]
    assert edited["captures"][0]["provenance"]["code_version"] == edited["code_version"]
    assert edited["model"]["cached"] is True  # metrics.py is not one of the map's sources

    with open(pkg / "pipeline" / "grnn.py", "a") as fh:
        fh.write("\n# the map's own code\n")
    relearned = _run(pkg, out, models, tmp_path)
    assert relearned["model"]["cached"] is False and not relearned["captures"][0].get("skipped")


def test_an_installed_wheel_runs_outside_the_tree(tmp_path):
    """Build a wheel, install it with --no-deps into a fresh venv that sees the project's dependencies,
    and run `dsmc run` on a bundled sample from a folder outside the tree (characters are package data)."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(PACKAGE_DIR, src / "pipeline", ignore=shutil.ignore_patterns("__pycache__"))
    wheels = tmp_path / "wheels"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                            "-q", "-w", str(wheels), str(src)], capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stderr
    (wheel,) = wheels.glob("dsmc_pipeline-*.whl")

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    # The project's dependencies, from this environment (a .pth's own .pth files are not run, so this
    # environment's editable install of the package stays out).
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    inst = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index", "-q",
                           str(wheel)], capture_output=True, text=True, timeout=600)
    assert inst.returncode == 0, inst.stderr

    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    where = subprocess.run([str(py), "-c", "import pipeline; print(pipeline.__file__)"], capture_output=True,
                           text=True, cwd=work, env=env, check=True).stdout
    assert str(site) in where and str(ROOT) not in where
    proc = subprocess.run([str(venv / "bin" / "dsmc"), "run", str(TRC), "--out", str(work / "out"), "--models",
                           str(work / "models"), *RUN], capture_output=True, text=True, cwd=work, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    run = json.loads((work / "out" / "run.json").read_text())
    assert run["captures"][0]["status"] == "ok" and run["character"] == "default"
    # The wheel holds every file of the package: the installed code is the same code.
    assert run["code_version"] == code_version()
