"""Float32 albedo state (issue 19: bytes per texel): the solve keeps ρ, its update and the
averaged iterates in float32 (solve.iterate.STATE_DTYPE) — the least-squares system and its
conjugate gradients stay float64 — and gives the float64 state's albedo within float32
rounding carried through the renders (same seeds: the same Monte Carlo samples).

The corner scene of tests/test_solve_support.py, three 64×48 photos.
"""

from __future__ import annotations

import numpy as np
import pytest

from test_solve_support import build_corner, corner_cameras, corner_lightings, write_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory, mitsuba_variant):
    from solve.io import load_scene_json

    tmp = tmp_path_factory.mktemp("f32")
    corner = build_corner(tmp)
    path = write_scene(tmp, corner, corner_cameras(64, 48), corner_lightings()[:1], spp=16)
    return corner, load_scene_json(path)


def test_float32_state_equals_float64(scene, monkeypatch):
    from solve import iterate
    from solve.iterate import SolveSettings, prepare_photos, solve_albedo

    corner, inp = scene
    s = SolveSettings(iterations=4, spp=8, tile=None, average_last=3, min_iterations=2)
    prepared, _ = prepare_photos(inp, s)
    assert iterate.STATE_DTYPE == np.float32
    r32 = solve_albedo(inp, s, prepared=prepared)
    monkeypatch.setattr(iterate, "STATE_DTYPE", np.float64)
    r64 = solve_albedo(inp, s, prepared=prepared)
    assert len(r32.history) == len(r64.history)
    firm = r64.confidence > 0.5
    assert firm.sum() > 150
    d = np.abs(r32.albedo - r64.albedo)[firm]
    # float32 rounding (≈ 1e-7 relative) amplified by the renders' dependence on ρ: a real
    # precision loss (float16, a truncated update) gives ≥ 1e-3
    assert np.median(d) < 1e-5 and d.max() < 2e-4, (np.median(d), d.max())
    for a, b in zip(r32.history, r64.history):
        assert abs(a["residual"] - b["residual"]) <= 1e-4 * abs(b["residual"]) + 1e-9
    # both are solutions: the same error against the virtual truth
    e32 = np.median((np.abs(r32.albedo - corner.albedo) / corner.albedo)[firm])
    e64 = np.median((np.abs(r64.albedo - corner.albedo) / corner.albedo)[firm])
    assert abs(e32 - e64) < 1e-3
