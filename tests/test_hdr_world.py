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
