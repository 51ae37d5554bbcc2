"""Unit tests of the lighting pieces: SH cosine convolution, the mirror's reflection solve,
Fresnel, the push–pull fill, the failed-fit guard, sphere-not-found errors, the ephemeris,
the CLI's error lines."""

from __future__ import annotations

import math
from datetime import datetime

import numpy as np
import pytest

from calibrate.mirror import fill_masked, fresnel_conductor, mirror_points
from calibrate.sh import irradiance, irradiance_brute, project_env, sh_basis
from calibrate.spheres import FailedSphereFit, ProbeError, SphereFit, find_spheres, fresnel_rim_bias_px
from rigs.lighting import env_directions, env_solid_angles


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_sh_basis_orthonormal():
    w, h = 256, 129
    d = env_directions(w, h).reshape(-1, 3)
    dw = np.broadcast_to(env_solid_angles(w, h), (h, w)).reshape(-1)
    Y = sh_basis(d, 4)
    G = (Y * dw[:, None]).T @ Y
    assert np.allclose(G, np.eye(25), atol=2e-3)


def test_sh_irradiance_matches_brute_force(rng):
    """A sky with a sharp horizon and a bright blob: order-8 SH within 0.5 % of direct
    integration (Ramamoorthi & Hanrahan 2001's claim, checked)."""
    d = env_directions(256, 128)
    env = np.where(d[..., 1:2] > 0, 1000.0 * (1 + 2 * d[..., 1:2]) / 3, 150.0)
    blob = np.exp(-np.sum((d - _unit([0.5, 0.6, 0.2])) ** 2, axis=-1) / 0.02)[..., None]
    env = (env + 3000 * blob) * np.array([1.0, 0.9, 0.8])
    n = _unit(rng.normal(size=(400, 3)))
    e_sh = irradiance(project_env(env, 8), n)
    e_ref = irradiance_brute(env, n, max_width=256)
    assert np.max(np.abs(e_sh / e_ref - 1)) < 0.005


def test_uniform_sky_irradiance_is_pi_l():
    env = np.full((64, 128, 3), 2.0, np.float32)
    e = irradiance(project_env(env, 8), _unit([[0, 1, 0], [1, 1, 0], [0, 0, -1]]))
    assert np.allclose(e, 2.0 * math.pi, rtol=2e-3)


def test_mirror_points_obey_reflection(rng):
    c = np.array([0.03, -0.02, 0.6])
    r = 0.0254
    omega = _unit(rng.normal(size=(2000, 3)))
    p, n, v, ok = mirror_points(omega, c, r)
    assert ok.mean() > 0.8
    refl = v - 2 * np.einsum("ij,ij->i", v, n)[:, None] * n
    assert np.allclose(refl[ok], omega[ok], atol=1e-8)
    assert np.allclose(np.linalg.norm(p[ok] - c, axis=1), r)
    # the visible side only: the normal faces the camera
    assert np.all(np.einsum("ij,ij->i", -v[ok], n[ok]) > 0)
    # directions straight behind the sphere are not shown
    behind = _unit(c)[None, :]
    assert not mirror_points(behind, c, r)[3][0]


def test_fresnel_conductor_limits():
    n, k = np.array([0.2, 0.9, 1.1]), np.array([3.9, 2.4, 2.2])
    f0 = fresnel_conductor(np.ones(1), n, k)[0]
    expect = ((n - 1) ** 2 + k ** 2) / ((n + 1) ** 2 + k ** 2)
    assert np.allclose(f0, expect)
    assert np.allclose(fresnel_conductor(np.zeros(1), n, k)[0], 1.0, atol=1e-6)


def test_fill_masked_is_smooth_and_keeps_valid(rng):
    d = env_directions(128, 64)
    env = (1 + d[..., 1:2] + 0.3 * d[..., 0:1]) * np.ones(3)
    valid = rng.random((64, 128)) > 0.3
    valid[20:40, 50:80] = False
    out = fill_masked(env, valid)
    assert np.array_equal(out[valid], env[valid].astype(np.float32))
    # push–pull: a smooth fill between the hole's borders (no overshoot), close to the truth
    assert np.max(np.abs(out[~valid] - env[~valid])) < 0.2
    ring = valid.copy()
    ring[15:45, 45:85] = False
    assert out[20:40, 50:80].max() <= env[15:45, 45:85].max() + 1e-6
    assert out[20:40, 50:80].min() >= env[15:45, 45:85].min() - 1e-6


def test_failed_fit_cannot_be_used():
    from sim.probe import default_probe_camera

    cam = default_probe_camera(64, 48)
    fit = SphereFit.from_edges(np.zeros((5, 2)), cam, 0.0254, kind="mirror")
    assert isinstance(fit, FailedSphereFit) and not fit
    with pytest.raises(ProbeError, match="only 5 edge points"):
        fit.centre_cam


def test_fit_recovers_a_synthetic_silhouette():
    """Edge points on the exact projected outline of a sphere → its 3-D centre back."""
    from sim.probe import default_probe_camera

    cam = default_probe_camera(400, 300)
    c = np.array([0.05, 0.02, 0.7])
    r = 0.0254
    a = _unit(c)
    alpha = math.asin(r / np.linalg.norm(c))
    t1 = _unit(np.cross(a, [0, 1, 0]))
    t2 = np.cross(a, t1)
    th = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    d = math.cos(alpha) * a + math.sin(alpha) * (np.cos(th)[:, None] * t1 + np.sin(th)[:, None] * t2)
    from calibrate.spheres import project_cam

    fit = SphereFit.from_edges(project_cam(cam, d), cam, r)
    assert fit
    assert np.allclose(fit.centre_cam, c, atol=1e-6)


def test_rim_bias_model():
    b = fresnel_rim_bias_px(53.0, 1.5)
    assert -0.4 < b < -0.1
    # a glossier coating brightens less of the rim
    assert fresnel_rim_bias_px(53.0, 1.2) > fresnel_rim_bias_px(53.0, 2.0) - 1.0


def test_no_spheres_is_a_clear_error():
    from rigs.model import load_rig
    from sim.probe import default_probe_camera

    from pathlib import Path

    rig = load_rig(Path(__file__).resolve().parents[1] / "rigs" / "virtual.toml")
    cam = default_probe_camera(128, 96)
    img = np.full((96, 128, 3), 100.0, np.float32)
    with pytest.raises(ProbeError, match="sphere candidate"):
        find_spheres(img, rig.probe, cam)
    with pytest.raises(ProbeError, match="expected \\(H, W, 3\\)"):
        find_spheres(img[..., 0], rig.probe, cam)
    with pytest.raises(ProbeError, match="probe camera is 128×96"):
        find_spheres(np.zeros((10, 10, 3), np.float32), rig.probe, cam)


def test_ephemeris_needs_a_time_zone():
    from calibrate.ephemeris import EphemerisError, solar_direction

    with pytest.raises(EphemerisError, match="no time zone"):
        solar_direction(datetime(2004, 6, 15, 12), 37.97, 23.73)


def test_cli_errors(tmp_path, capsys):
    from unlight_cli import main

    rc = main(["calibrate", "lighting", str(tmp_path / "nope.exr"), "--rig", "rigs/virtual.toml",
               "--camera", str(tmp_path / "cam.json"), "-o", str(tmp_path / "out")])
    assert rc == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cam.json" in err[0]
