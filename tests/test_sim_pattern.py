"""sim.pattern: the virtual cameras' procedural test pattern where Mitsuba is not installed.

The pattern must be physically what its docstring says (sky along the rays, a Lambertian
checkered ground under sky + sun), expose into real DNG frames, and the automatic fallback
must say so once on stderr and record it — never silently.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

import sim.render
from rigs.lighting import sample_env
from sim.pattern import CHECKER_ALBEDO, pattern_radiance
from sim.sky import sky_illuminance
from sim.world import VirtualWorld, WorldError


@pytest.fixture()
def pattern_world(tmp_path):
    return VirtualWorld("test", cache_dir=tmp_path, renderer="pattern")


def test_pattern_is_sky_above_and_lambertian_checkers_below(pattern_world):
    w = pattern_world
    L = w.lighting(0)
    assert L.sun is not None
    cam = w.camera("structure", 0)
    img = w.radiance("structure", 0)
    assert img.shape == (cam.height, cam.width, 3) and img.dtype == np.float32
    assert np.isfinite(img).all() and img.min() >= 0
    _, d = cam.rays()
    d = d.reshape(cam.height, cam.width, 3)
    sky = d[..., 1] > 0
    ground = d[..., 1] < 0
    assert sky.sum() > 50 and ground.sum() > 50
    np.testing.assert_allclose(img[sky], sample_env(L.env, d[sky]), rtol=1e-4)
    e = sky_illuminance(L.env) + np.asarray(L.sun.irradiance) * L.sun.direction[1]
    expect = np.asarray(CHECKER_ALBEDO) * e / math.pi  # (2, 3): dark and light squares
    rel = np.abs(img[ground][:, None, :] - expect[None]) / expect[None]  # (N, 2, 3)
    square = rel.max(axis=2).argmin(axis=1)
    assert rel.max(axis=2).min(axis=1).max() < 1e-5  # every ground pixel is ρ·E/π of a square
    assert set(square) == {0, 1}  # both squares seen


def test_pattern_frames_are_real_dngs(pattern_world, tmp_path):
    rawpy = pytest.importorskip("rawpy")
    w = pattern_world
    settings = {"exposure_s": Fraction(1, 125), "f_number": 8, "iso": 100}
    blob = w.expose("structure", settings, shot=0, frame=0)
    assert blob == w.expose("structure", settings, shot=0, frame=0)  # seeded
    p = tmp_path / "f.dng"
    p.write_bytes(blob)
    with rawpy.imread(str(p)) as r:
        m = r.raw_image_visible.astype(np.float64)
        assert m.shape == (w.camera("structure").height, w.camera("structure").width)
        assert m.max() > m.min() + 100  # the checkers and the sky show, not a flat frame
    assert w.radiance_source == "test pattern"


def test_fallback_says_so_once_and_is_recorded(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sim.render, "renderer_missing", lambda: "Mitsuba")
    w = VirtualWorld("test", cache_dir=tmp_path)
    assert w.radiance_source == "test pattern"
    a = w.radiance("structure", 0)
    b = w.radiance("probe", 3)
    err = capsys.readouterr().err
    assert err.count("warning") == 1
    assert "Mitsuba is not installed" in err and "procedural test pattern" in err
    np.testing.assert_array_equal(a, pattern_radiance(w.camera("structure", 0), w.lighting(0)))
    assert b.shape[:2] == (w.camera("probe").height, w.camera("probe").width)
    with pytest.raises(WorldError, match="needs Mitsuba, which is not installed"):
        VirtualWorld("test", cache_dir=tmp_path, renderer="mitsuba")
    with pytest.raises(WorldError, match="renderer must be one of"):
        VirtualWorld("test", cache_dir=tmp_path, renderer="povray")
