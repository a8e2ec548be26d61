"""What the tests share: the bundled samples, the read-only ../shared data, and the ``dsmc`` command."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ROOT / "data" / "samples"
_shared_env = os.environ.get("DSMC_SHARED_DATA")
SHARED = Path(_shared_env) if _shared_env else (ROOT.parent / "shared" / "data")


def shared_file(rel: str) -> Path:
    """A file under ../shared/data, or skip the test cleanly where that folder is absent."""
    p = SHARED / rel
    if not p.exists():
        pytest.skip(f"shared data not available: {p}")
    return p


def shared_files(pattern: str) -> list[Path]:
    """Files under ../shared/data matching a glob; [] where the folder is absent (the test is skipped)."""
    if not SHARED.is_dir():
        return []
    return sorted(SHARED.glob(pattern))


def ids(paths: list[Path]) -> list[str]:
    return [p.name for p in paths]


def dsmc_command(*args: str) -> list[str]:
    """The ``dsmc`` command line, run from this checkout: ``python -m pipeline ARGS``."""
    return [sys.executable, "-m", "pipeline", *args]


def dsmc_env(**extra: str) -> dict[str, str]:
    """The environment a ``dsmc`` child runs in: this checkout's package first on the path."""
    return dict(os.environ, PYTHONPATH=str(ROOT), **extra)


def dsmc(*args: str, cwd: Path | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``dsmc ARGS`` from this checkout (in ``cwd``, default the checkout) and capture its output."""
    return subprocess.run(dsmc_command(*args), capture_output=True, text=True, cwd=cwd or ROOT, env=dsmc_env(),
                          timeout=timeout)
