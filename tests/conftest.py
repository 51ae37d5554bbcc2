"""Shared pytest fixtures.

- ``rng``: a seeded numpy Generator (STYLE.md: no hidden globals, seeds explicit).
- ``mitsuba_variant``: sets Mitsuba's variant once per session through solve.variant.
- ``slow`` tests (marker) run only with ``-m slow`` or ``UNLIGHT_SLOW=1``.
- ``shared_fixtures``: ../shared/fixtures/real (skips when absent).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_REAL = ROOT.parent / "shared" / "fixtures" / "real"


def pytest_collection_modifyitems(config, items):
    markexpr = config.getoption("-m") or ""
    if "slow" in markexpr or os.environ.get("UNLIGHT_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow end-to-end test: run with -m slow or UNLIGHT_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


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
