"""Slow: the virtual world's rendered brackets (building and probe board under sun and sky),
written by ``sim.bracket_cli.write_bracket``, merged back to their ground-truth radiance."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibrate.color import rec709_to_camera
from calibrate.exr import read_exr
from calibrate.hdr import hdr_from_files


@pytest.mark.slow
@pytest.mark.parametrize("role", ["structure", "probe"])
def test_world_bracket_recovers_rendered_radiance(tmp_path, role, mitsuba_variant):
    from sim.bracket_cli import write_bracket
    from sim.world import VirtualWorld

    world = VirtualWorld("quick", seed=3, cache_dir=tmp_path / "cache")
    out = tmp_path / role
    manifest = write_bracket(world, role, 0, out)
    frames = manifest["frames"]
    paths = [out / f["file"] for f in frames]
    gain = float(world._rig_camera(role).gain)
    ov = [{"nd_transmittance": f["nd_transmittance"], "gain": gain} for f in frames]
    res = hdr_from_files(paths, tmp_path / "hdr.exr", overrides=ov)
    img, meta = read_exr(tmp_path / "hdr.exr")
    truth, _ = read_exr(out / "radiance.exr")
    s = world.sensor(role)
    cam = truth @ rec709_to_camera(s.color_matrix).T
    ok = np.zeros(truth.shape[:2], bool)
    for f in frames:
        k = s.exposure_factor(f["exposure_s"], f["f_number"], f["iso"], f["nd_transmittance"], gain)
        e = cam * k
        ok |= (e.min(-1) >= 0.05) & (e.max(-1) <= 0.9)
    # the demosaic cannot be right across silhouette edges of a few-pixel render: compare
    # where the truth (a Monte Carlo render: per-pixel noise the demosaic cannot know) is
    # locally smooth in every channel (3×3 max/min within 15 %)
    import cv2

    k3 = np.ones((3, 3), np.uint8)
    smooth = np.all([cv2.dilate(truth[..., c], k3) <= 1.15 * np.maximum(cv2.erode(truth[..., c], k3), 1e-12)
                     for c in range(3)], axis=0)
    mask = ok & smooth & (meta["channels"]["clipped"] == 0)
    mask[:3] = mask[-3:] = False
    mask[:, :3] = mask[:, -3:] = False
    assert mask.mean() > 0.2, mask.mean()
    rel = np.abs(img - truth) / np.maximum(np.abs(truth), 1e-12)
    med, p95 = float(np.median(rel[mask])), float(np.percentile(rel[mask], 95))
    print(json.dumps({"role": role, "median": med, "p95": p95, "pixels": int(mask.sum()),
                      "clipped_fraction": res["clipped_fraction"]}))
    assert med < 0.01 and p95 < 0.04, (med, p95)
    assert meta["exposures"] == [f["exposure_s"] for f in frames]


@pytest.mark.slow
def test_world_session_to_lighting(tmp_path, mitsuba_variant):
    """A session journal of one virtual-world shot → HDR per camera → the probe code's
    lighting recovery: the sun comes back in direction and irradiance."""
    import hashlib
    import math

    from calibrate.session import calibrate_session
    from rigs.exposure import format_exposure
    from rigs.session import Journal, raw_path
    from sim.world import VirtualWorld

    world = VirtualWorld("quick", seed=3, cache_dir=tmp_path / "cache")
    s = tmp_path / "S"
    s.mkdir()
    j = Journal(s / "journal.jsonl")
    j.append({"type": "session", "version": 1, "rig": world.rig.to_dict(), "plan": "sunny", "shots": 1})
    j.append({"type": "shot", "shot": 0,
              "cameras": {r: world.camera(r, 0).to_dict() for r in ("structure", "probe")}})
    for role in ("structure", "probe"):
        for k, (st, blob) in enumerate(world.bracket(role, shot=0)):
            nd = -math.log10(st["nd_transmittance"])
            req = {"exposure_s": format_exposure(st["exposure_s"]), "f_number": st["f_number"],
                   "iso": st["iso"], "nd": nd}
            base = {"shot": 0, "frame": k, "camera": role}
            j.append({"type": "planned", **base, "requested": req})
            j.append({"type": "exposure_set", **base, "reported": req})
            j.append({"type": "fired", **base})
            j.append({"type": "matched", **base, "handle": k})
            rel = raw_path(role, 0, k, "dng")
            (s / rel).parent.mkdir(parents=True, exist_ok=True)
            (s / rel).write_bytes(blob)
            j.append({"type": "saved", **base, "file": rel, "sha256": hashlib.sha256(blob).hexdigest(),
                      "size": len(blob)})
    j.close()
    res = calibrate_session(s)
    assert not res["failures"], res["failures"]
    lit = res["lighting"]["0000"]
    assert lit["ok"] and (s / "calibrated" / "lighting" / "0000" / "env.exr").is_file()
    true_sun = world.lighting(0).sun
    got = np.array(lit["sun"]["to_sun"])
    ang = np.degrees(np.arccos(np.clip(got @ np.array(true_sun.to_sun), -1, 1)))
    assert ang < 2.0, ang
    np.testing.assert_allclose(lit["sun"]["irradiance"], true_sun.irradiance, rtol=0.1)
    summary = json.loads((s / "calibrated" / "calibration.json").read_text())
    assert summary["shots"]["0000"]["probe"]["ok"] and summary["shots"]["0000"]["structure"]["ok"]
