"""Shared fixtures; the path helpers live in dsmc_testutil (tests/ is on pytest's pythonpath)."""

from __future__ import annotations

import pytest

from pipeline.config import IngestConfig
from pipeline.sim.character import Character


@pytest.fixture
def cfg() -> IngestConfig:
    return IngestConfig()


@pytest.fixture(scope="module")
def default() -> Character:
    """The built-in default character (7-DoF arms), built once per test module; clone it to change its state."""
    return Character.load("default")


@pytest.fixture(scope="module")
def paper() -> Character:
    """The paper's 6-DoF-arm character, built once per test module."""
    return Character.load("paper6dof")
