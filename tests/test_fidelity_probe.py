"""Probe spheres without pixel hints (issue 15, item 3): the board's layout (spheres in a row,
equally spaced, one diameter) checks every circle fit; a fit it contradicts is refit where the
neighbours put it, or refused with one clear line — never used. Done when: lighting recovery
without hints gives the same sun and sky as with hints on the virtual probes (0.1°, 1 %)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibrate.exr import write_exr
from calibrate.lighting import recover_lighting
from calibrate.spheres import find_spheres, layout_ratios
from calibrate.sun import angle_deg
from rigs.atomic import atomic_write_json
from rigs.lighting import env_directions
from rigs.model import load_rig

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "rigs" / "virtual.toml"
ENV_W = 512


@pytest.fixture(scope="module")
def world():
    from sim.world import VirtualWorld

    return VirtualWorld("quick", rig=load_rig(RIG), seed=0)


def _board(rig, camera, offsets, mirror_scale=1.0):
    """The rig's board with pixel hints ``offsets`` (dx, dy, dr) off the truth."""
    from sim.probe import probe_layout

    lay = probe_layout(camera, rig.probe)
    sp = []
    for i, (s, t, o) in enumerate(zip(rig.probe.spheres, lay.spheres, offsets)):
        r = (t.radius_px + o[2]) * (mirror_scale if s.kind == "mirror" else 1.0)
        sp.append(dataclasses.replace(s, center_px=(float(t.centre_px[0] + o[0]), float(t.centre_px[1] + o[1])),
                                      radius_px=float(r)))
    return dataclasses.replace(rig.probe, spheres=tuple(sp))


HINT_OFFSETS = [(2.5, -1.5, 2.0), (-2.0, 2.0, -1.5), (1.5, 2.5, 1.0)]  # "a few pixels off at best"


def _same_lighting(a, b):
    """(sun angle °, worst irradiance channel, sky median) between two recoveries."""
    d = env_directions(ENV_W, ENV_W // 2)
    m = ~a.env_filled & ~b.env_filled & (d[..., 1] > 0)
    sky = float(np.median(np.abs(a.env[m] / np.maximum(b.env[m], 1e-12) - 1)))
    if a.sun is None or b.sun is None:
        assert a.sun is None and b.sun is None
        return None, None, sky
    irr = max(abs(x / y - 1) for x, y in zip(a.sun.irradiance, b.sun.irradiance))
    return angle_deg(a.sun.to_sun, b.sun.to_sun), irr, sky


def _shots(world):
    seen, out = set(), []
    for s, shot in enumerate(world.shots):
        if shot.lighting not in seen:
            seen.add(shot.lighting)
            out.append(s)
    return out


def test_layout_ratios_from_the_true_geometry(world):
    from sim.probe import probe_layout

    cam = world.camera("probe", 0)
    lay = probe_layout(cam, world.rig.probe)
    M = np.linalg.inv(cam.world_from_camera)
    c = np.array([M[:3, :3] @ t.centre_world + M[:3, 3] for t in lay.spheres])
    d = np.linalg.norm(c, axis=1)
    rho = layout_ratios(c / d[:, None])
    assert np.allclose(rho, d / d.mean(), rtol=1e-9)
    assert layout_ratios(c[:2] / d[:2, None]) is None  # two spheres: no row to check


def test_without_hints_same_sun_and_sky_as_with_hints(world):
    rig = world.rig
    for s in _shots(world):
        img, cam = world.radiance("probe", s), world.camera("probe", s)
        free = recover_lighting(img, board=rig.probe, camera=cam, env_width=ENV_W)
        hinted = recover_lighting(img, board=_board(rig, cam, HINT_OFFSETS), camera=cam, env_width=ENV_W)
        assert all(f.source == "hough" for f in free.fits) and all(f.source == "hint" for f in hinted.fits)
        assert free.report["layout"]["checked"] and not free.report["layout"]["refit"]
        ang, irr, sky = _same_lighting(free, hinted)
        assert sky < 0.01, (world.shots[s].lighting, sky)
        if ang is not None:
            assert ang < 0.1 and irr < 0.01, (world.shots[s].lighting, ang, irr)


def test_a_shrunk_fit_is_refit_from_the_layout(world):
    """A mirror hint 20 % small used to give a 27.5 px mirror 0.87 m away (0.61 m in truth),
    silently, or to fail; now the layout says where it is and the refit agrees with the others."""
    rig = world.rig
    img, cam = world.radiance("probe", 0), world.camera("probe", 0)
    good = recover_lighting(img, board=_board(rig, cam, HINT_OFFSETS), camera=cam, env_width=ENV_W)
    bad_hint = _board(rig, cam, HINT_OFFSETS, mirror_scale=0.8)
    rep: dict = {}
    fits = find_spheres(img, bad_hint, cam, layout_report=rep)
    assert fits[0].source == "hint+layout" and list(rep["refit"]) == ["0"]
    assert rep["refit"]["0"] is None or rep["refit"]["0"] > 0.3  # failed, or far too far away
    assert max(abs(v) for v in rep["deviation"]) < 0.01
    assert abs(fits[0].distance_m / good.fits[0].distance_m - 1) < 0.002
    res = recover_lighting(img, board=bad_hint, camera=cam, env_width=ENV_W)
    ang, irr, sky = _same_lighting(res, good)
    assert ang < 0.1 and irr < 0.01 and sky < 0.01, (ang, irr, sky)
    assert any("refit where the board's layout puts it" in w for w in res.report["warnings"])


def test_a_rim_that_contradicts_the_layout_is_refused(world, tmp_path):
    """The mirror's rim erased (its outer 14 % painted with the board behind it): its circle
    fit shrinks, the refit finds no rim where the layout says: one clear line, nothing written."""
    from sim.probe import probe_layout

    rig = world.rig
    img, cam = world.radiance("probe", 0).copy(), world.camera("probe", 0)
    t = probe_layout(cam, rig.probe).spheres[0]
    yy, xx = np.mgrid[:img.shape[0], :img.shape[1]]
    rr = np.hypot(xx - t.centre_px[0], yy - t.centre_px[1])
    img[(rr > 0.86 * t.radius_px) & (rr < 1.25 * t.radius_px)] = np.median(
        img[(rr > 1.3 * t.radius_px) & (rr < 1.5 * t.radius_px)], axis=0)
    write_exr(tmp_path / "probe.exr", img)
    atomic_write_json(tmp_path / "cam.json", cam.to_dict())
    r = subprocess.run([sys.executable, "-m", "unlight_cli", "calibrate", "lighting", str(tmp_path / "probe.exr"),
                        "--rig", str(RIG), "--camera", str(tmp_path / "cam.json"), "-o", str(tmp_path / "out")],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "probe sphere 0" in lines[0] and "neighbours on the board put it 0.6" in lines[0], lines[0]
    assert not (tmp_path / "out" / "env.exr").exists()


def test_lighting_json_reports_the_layout(world, tmp_path):
    img, cam = world.radiance("probe", 0), world.camera("probe", 0)
    recover_lighting(img, board=world.rig.probe, camera=cam, env_width=64, out_dir=tmp_path)
    lay = json.loads((tmp_path / "lighting.json").read_text())["layout"]
    assert lay["checked"] and len(lay["predicted_distance_m"]) == 3 and lay["tolerance"] == 0.02


def _probe_hdr(world, s, tmp_path):
    """The probe bracket of shot ``s`` through the sensor model → DNG files → the HDR merge."""
    from calibrate.exr import read_exr
    from calibrate.hdr import hdr_from_files

    gain = float(world._rig_camera("probe").gain)
    paths, ov = [], []
    for k, (st, blob) in enumerate(world.bracket("probe", shot=s)):
        p = tmp_path / f"{s}_{k}.dng"
        p.write_bytes(blob)
        paths.append(p)
        ov.append({"nd_transmittance": st["nd_transmittance"], "gain": gain})
    hdr_from_files(paths, tmp_path / f"{s}.exr", overrides=ov)
    return read_exr(tmp_path / f"{s}.exr")


def test_sun_through_the_sensor_is_not_moved_by_demosaicing(world, tmp_path):
    """Sensor → DNG → merge → lighting, sunny shot: the black sphere's highlight fitted on the
    merged mosaic's photosites lands where it is on the rendered radiance (< 0.03 px; the
    demosaiced pixels put it 0.1–0.2 px away, 0.3–0.7° of sun), and the sun is within 0.3°
    of the truth (the quick render's own Monte Carlo noise in the highlight is ~0.1°)."""
    s = _shots(world)[0]
    cam, sun = world.camera("probe", s), world.lighting(s).sun
    img, meta = _probe_hdr(world, s, tmp_path)
    clipped = meta["channels"]["clipped"] > 0
    rad = recover_lighting(world.radiance("probe", s), board=world.rig.probe, camera=cam, env_width=64)
    res = recover_lighting(img, board=world.rig.probe, camera=cam, env_width=64, clipped_mask=clipped,
                           hdr_attributes=meta)
    lum = recover_lighting(img, board=world.rig.probe, camera=cam, env_width=64, clipped_mask=clipped)
    ob, ol, orad = (r.observations["black"] for r in (res, lum, rad))
    assert ob.extra["method"] == "gaussian fit on the photosites" and abs(ob.extra["spot_sigma_px"] - 0.5) < 0.05
    assert "no HDR header" in ol.extra["photosites"]
    # the two images differ by the sensor's noise and the sphere fits: compare relative to the sphere
    rel = (ob.centroid_px - res.fits[1].centre_px) - (orad.centroid_px - rad.fits[1].centre_px)
    rel_lum = (ol.centroid_px - lum.fits[1].centre_px) - (orad.centroid_px - rad.fits[1].centre_px)
    assert np.linalg.norm(rel) < 0.03 + np.linalg.norm(res.fits[1].centre_px - rad.fits[1].centre_px), rel
    assert np.linalg.norm(rel_lum) > 3 * np.linalg.norm(rel), (rel, rel_lum)
    assert angle_deg(res.sun.to_sun, sun.to_sun) < 0.3
    assert max(abs(a / b - 1) for a, b in zip(res.sun.irradiance, sun.irradiance)) < 0.03
    assert res.report["sun_hole_fill"]["applied"]
