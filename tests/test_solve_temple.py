"""The solve on the virtual world's temple (sim.world): 3 viewpoints × (2 sunny lightings +
1 overcast), ground truth rendered by sim (0.53° disk sun, 144 spp, 15 bounces,
nearest-filtered true albedo, max depth 16); the solver uses a directional sun and 32 spp.

Slow (several minutes on 2 cores: the ground-truth photos dominate): run with ``-m slow``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

PHOTO = (384, 256)
TEXTURE = 64


def write_temple_scene(tmp: Path, size=PHOTO, texture=TEXTURE, spp=144) -> Path:
    from calibrate.exr import write_exr
    from sim.render import RenderSettings
    from sim.world import VirtualWorld

    st = RenderSettings(tuple(size), spp, (96, 72), 4, 16, 16, texture, (128, 64), "low")
    world = VirtualWorld(st, cache_dir=tmp / "cache")
    gt = world.write_ground_truth(tmp)
    (tmp / "photos").mkdir(exist_ok=True)
    photos = []
    for s in world.shots:
        rel = f"photos/{s.index:03d}.exr"
        write_exr(tmp / rel, world.radiance("structure", s.index))
        L = gt["lighting"][s.lighting]
        photos.append({"image": rel, "mask": None, "camera": world.camera("structure", s.index).to_dict(),
                       "lighting": {"env": str(Path(L["env"]).relative_to(tmp)),
                                    "sun": str(Path(L["sun"]).relative_to(tmp)) if L["sun"] else None}})
    assert {s.lighting for s in world.shots} >= {"sunny-morning", "sunny-afternoon", "overcast"}
    doc = {"mesh": "mesh.ply", "texture": {"width": texture, "height": texture},
           "bsdf": {"type": "diffuse"}, "photos": photos}
    (tmp / "scene.json").write_text(json.dumps(doc))
    return tmp / "scene.json"


@pytest.mark.slow
def test_temple_albedo_matches_truth(tmp_path, mitsuba_variant):
    from calibrate.exr import read_exr
    from solve.io import load_scene_json
    from solve.iterate import SolveSettings, solve_albedo
    from solve.raycast import cast_photo_rays
    from solve.splat import texel_kernel

    inp = load_scene_json(write_temple_scene(tmp_path))
    truth, _ = read_exr(tmp_path / "albedo.exr")
    r = solve_albedo(inp, SolveSettings(iterations=8, spp=32))
    seen = r.confidence > 0
    err = (np.abs(r.albedo - truth) / truth)[seen].ravel()
    med, p90 = float(np.median(err)), float(np.percentile(err, 90))
    # texels resolved by at least one pixel's worth of evidence
    firm = r.confidence >= 1.0
    err_firm = (np.abs(r.albedo - truth) / truth)[firm].ravel()
    vis = np.zeros(TEXTURE * TEXTURE, dtype=bool)
    for ph in inp.photos[:3]:  # the 3 viewpoints
        hits = cast_photo_rays(inp.mesh_path, ph.camera, None, rays_per_axis=4, seed=1)
        idx, _ = texel_kernel(hits.uv[hits.front], TEXTURE, TEXTURE)
        vis[idx.ravel()] = True
    coverage = float((seen.ravel() & vis).sum() / vis.sum())
    print(f"temple: median {med:.4f} p90 {p90:.4f} (confidence >= 1: median "
          f"{np.median(err_firm):.4f} p90 {np.percentile(err_firm, 90):.4f}), coverage {coverage:.3f}")
    assert coverage >= 0.90
    assert med < 0.02 and p90 < 0.08, (med, p90)
    assert np.median(err_firm) < 0.02 and np.percentile(err_firm, 90) < 0.05
