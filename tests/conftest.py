"""Shared pytest fixtures.

- ``rng``: a seeded numpy Generator (no hidden globals: seeds are explicit).
- ``mitsuba_variant``: sets Mitsuba's variant once per session through solve.variant.
- ``slow`` tests (marker) are deselected by configuration (pyproject's ``-m 'not slow'``);
  ``-m slow`` runs only them, ``UNLIGHT_SLOW=1`` runs everything.
- ``shared_fixtures``: ../shared/fixtures/real (skips when absent).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_REAL = ROOT.parent / "shared" / "fixtures" / "real"


def pytest_configure(config):
    # UNLIGHT_SLOW=1 lifts the configured "-m 'not slow'" (an explicit -m still wins)
    if os.environ.get("UNLIGHT_SLOW") == "1" and config.option.markexpr == "not slow":
        config.option.markexpr = ""


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20040801)


@pytest.fixture(scope="session")
def mitsuba_variant() -> str:
    from solve.variant import use_variant

    return use_variant()


@pytest.fixture(scope="session")
def shared_fixtures() -> Path:
    if not SHARED_REAL.is_dir():
        pytest.skip(f"{SHARED_REAL} not present")
    return SHARED_REAL


@pytest.fixture
def repo_root() -> Path:
    return ROOT
