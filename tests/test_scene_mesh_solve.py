"""Field meshes solve end to end (issue 13: "a mesh with no UVs, and one with per-face UVs,
solve end to end").

The virtual world photographs its temple (sim ground truth: the 0.53° disk sun, the truth
mesh and albedo, nearest-filtered); the solver never sees the truth mesh:

(a) the temple exported as a scan without UVs (PLY) → ``unlight scene unwrap`` (xatlas,
    uniform texel size) → scene.json with the world's photos and lighting → ``unlight solve``;
(b) the temple exported as an OBJ with per-face UVs (separate ``vt`` indices), in
    millimetres, Z-up → :func:`scene.mesh.load_mesh` (mm, Z-up; UVs split per vertex) →
    :func:`scene.mesh.write_mesh_ply` (what ``scene build`` does) → ``unlight solve``.

The recovered albedo is compared with the truth at surface points the photos see: each
photo's sub-pixel rays are cast into the truth mesh and into the solved mesh (the same rays,
the same points), and each texture is sampled through its own UVs there (nearest texel,
docs/conventions.md "Textures"), where the solve's confidence is > 0. Two numbers:

- ``point``: recovered vs truth texel — includes what the atlas's coarser texels cannot hold;
- ``solver``: recovered vs the truth averaged over each texel of the solved atlas (4×4
  samples per texel through :func:`sim.building.rasterize_atlas`) — the solve's own error,
  the number comparable with tests/test_solve_temple.py (whose solver texels are the truth's);
- ``interior``: the same on texels wholly inside their chart. A chart's border texels are
  shared with the padding and see only part of a pixel's worth of surface: with xatlas's
  479 charts at a 0.4 m texel, 45 % of the points seen fall on them, and their error
  (≈ 9 %) is what separates (a) from (b), whose atlas is the truth's own.

The truth albedo is the world's texture at 64 texels (as in test_solve_temple), so (b)'s
solve texels are the truth's texels.

Default: 3 views × 1 sunny lighting, 160×106 photos, truth 36 spp, 4 iterations at 16 spp
(≈ 45 s on 2 cores). Slow: 3 views × 3 lightings, 240×160 photos, truth 64 spp, 8
iterations at 32 spp (≈ 18 min on 2 shared cores).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from unlight_cli import main

pytest.importorskip("trimesh")
pytest.importorskip("xatlas")


def write_world_photos(tmp: Path, *, size=(160, 106), spp=36, lightings=("sunny-afternoon",), views=3,
                       texture=64) -> dict:
    """The world's photos and lighting under ``tmp`` (as tests/test_solve_temple.py does);
    returns {"world", "photos": scene.json photo entries (paths relative to tmp), "truth"}."""
    from calibrate.exr import write_exr
    from sim.render import RenderSettings
    from sim.world import VirtualWorld

    st = RenderSettings(tuple(size), spp, (96, 72), 4, 16, 16, texture, (128, 64), "low")
    world = VirtualWorld(st, cache_dir=tmp / "cache", views=views, lightings=lightings)
    gt = world.write_ground_truth(tmp / "truth")
    (tmp / "photos").mkdir(exist_ok=True)
    photos = []
    for s in world.shots:
        rel = f"photos/{s.index:03d}.exr"
        write_exr(tmp / rel, world.radiance("structure", s.index))
        L = gt["lighting"][s.lighting]
        photos.append({"image": rel, "mask": None, "camera": world.camera("structure", s.index).to_dict(),
                       "lighting": {"env": str(Path(L["env"]).relative_to(tmp)),
                                    "sun": str(Path(L["sun"]).relative_to(tmp)) if L["sun"] else None}})
    return {"world": world, "photos": photos, "truth": gt}


def write_scene(tmp: Path, mesh_rel: str, width: int, height: int, photos: list) -> Path:
    doc = {"mesh": mesh_rel, "texture": {"width": width, "height": height}, "bsdf": {"type": "diffuse"},
           "photos": photos}
    p = tmp / f"scene-{Path(mesh_rel).stem}.json"
    p.write_text(json.dumps(doc))
    return p


def compare_albedo(truth_mesh_path: Path, truth_albedo: np.ndarray, solved_mesh_path: Path, out: Path,
                   cameras, *, rays_per_axis: int = 2) -> dict:
    """Recovered vs truth albedo at the surface points the cameras see (module docstring)."""
    from calibrate.exr import read_exr
    from scene.mesh import load_mesh
    from sim.building import Mesh as SimMesh
    from sim.building import rasterize_atlas, read_ply
    from solve.raycast import cast_photo_rays

    rec, _ = read_exr(out / "albedo.exr")
    conf, _ = read_exr(out / "confidence.exr")
    conf = conf[..., 0] if conf.ndim == 3 else conf
    H, W = rec.shape[:2]
    Ht, Wt = truth_albedo.shape[:2]
    tm = read_ply(truth_mesh_path)
    um = load_mesh(solved_mesh_path)
    # the truth averaged over each texel of the solved atlas: 4×4 samples per texel, each
    # mapped to its surface point (same face: the face order survives export and unwrap)
    assert um.n_faces == len(tm.faces)
    assert np.abs(um.vertices[um.faces] - tm.vertices[tm.faces]).max() < 1e-5
    S = 4
    sm = SimMesh(um.vertices, np.zeros_like(um.vertices), um.uv, um.faces.astype(np.int32),
                 np.zeros(um.n_faces, np.uint8), np.zeros(um.n_faces, np.int32))
    tri, bary = rasterize_atlas(sm, W * S, H * S)
    ok = tri >= 0
    tuv = np.einsum("hwk,hwkc->hwc", bary, tm.uvs[tm.faces[np.maximum(tri, 0)]])
    ti = np.clip(((1 - tuv[..., 1]) * Ht).astype(int), 0, Ht - 1)
    tj = np.clip((tuv[..., 0] * Wt).astype(int), 0, Wt - 1)
    val = np.where(ok[..., None], truth_albedo[ti, tj], 0.0)
    cnt = ok.reshape(H, S, W, S).sum(axis=(1, 3))
    baked = val.reshape(H, S, W, S, 3).sum(axis=(1, 3)) / np.maximum(cnt, 1)[..., None]
    point, solver, interior, n_rays, n_used = [], [], [], 0, 0
    for cam in cameras:
        a = cast_photo_rays(truth_mesh_path, cam, None, rays_per_axis=rays_per_axis, seed=7)
        b = cast_photo_rays(solved_mesh_path, cam, None, rays_per_axis=rays_per_axis, seed=7)
        same = a.front & b.front & (np.linalg.norm(a.position - b.position, axis=-1) < 1e-3)
        n_rays += int(a.front.sum())
        # si.uv is (u, 1 − v): row i = ⌊(1 − v)·H⌋ = ⌊si.v·H⌋
        ua, ub = a.uv[same], b.uv[same]
        i0 = np.clip((ua[:, 1] * Ht).astype(int), 0, Ht - 1)
        j0 = np.clip((ua[:, 0] * Wt).astype(int), 0, Wt - 1)
        i1 = np.clip((ub[:, 1] * H).astype(int), 0, H - 1)
        j1 = np.clip((ub[:, 0] * W).astype(int), 0, W - 1)
        seen = conf[i1, j1] > 0
        n_used += int(seen.sum())
        t, r = truth_albedo[i0, j0][seen], rec[i1, j1][seen]
        # the held-out chart has a patch channel of 0 (cyan's red): a floor under the
        # building's darkest albedo (0.04) keeps the relative error finite
        point.append((np.abs(r - t) / np.maximum(t, 0.02)).ravel())
        has = cnt[i1, j1][seen] > 0
        bk = baked[i1, j1][seen][has]
        e = np.abs(r[has] - bk) / np.maximum(bk, 0.02)
        solver.append(e.ravel())
        # texels wholly inside their chart (all S² samples on it): no chart border shares them
        interior.append(e[cnt[i1, j1][seen][has] == S * S].ravel())
    point_e, solver_e, inner_e = np.concatenate(point), np.concatenate(solver), np.concatenate(interior)
    return {"point_median": float(np.median(point_e)), "point_p90": float(np.percentile(point_e, 90)),
            "solver_median": float(np.median(solver_e)), "solver_p90": float(np.percentile(solver_e, 90)),
            "interior_median": float(np.median(inner_e)), "interior_fraction": inner_e.size / max(solver_e.size, 1),
            "seen_fraction": n_used / max(n_rays, 1), "texture": [W, H]}


def _solve(scene: Path, out: Path, *, iterations: int, spp: int) -> float:
    t0 = time.perf_counter()
    assert main(["solve", str(scene), "-o", str(out), "--iterations", str(iterations), "--spp", str(spp),
                 "--json"]) == 0
    return time.perf_counter() - t0


def _no_uv_case(tmp: Path, world_photos: dict, texel: str, iterations: int, spp: int, capsys) -> dict:
    from sim.mesh_export import export_temple

    world = world_photos["world"]
    src = export_temple(world.mesh, tmp / "scan-nouv.ply")
    t0 = time.perf_counter()
    assert main(["scene", "unwrap", str(src), "-o", str(tmp / "mesh-unwrapped.ply"), "--texel-size", texel,
                 "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    t_unwrap = time.perf_counter() - t0
    scene = write_scene(tmp, "mesh-unwrapped.ply", rep["width"], rep["height"], world_photos["photos"])
    t_solve = _solve(scene, tmp / "out-nouv", iterations=iterations, spp=spp)
    capsys.readouterr()
    cams = [world.camera("structure", s.index) for s in world.shots if s.lighting == world.shots[0].lighting]
    res = compare_albedo(tmp / "truth" / "mesh.ply", world.albedo, tmp / "mesh-unwrapped.ply", tmp / "out-nouv",
                         cams)
    res.update(atlas=[rep["width"], rep["height"]], charts=rep["charts"], unwrap_s=t_unwrap, solve_s=t_solve)
    return res


def _face_uv_case(tmp: Path, world_photos: dict, texture: int, iterations: int, spp: int, capsys) -> dict:
    from scene.mesh import load_mesh, write_mesh_ply
    from sim.mesh_export import export_temple

    world = world_photos["world"]
    src = export_temple(world.mesh, tmp / "scan-faceuv-mm-zup.obj", uv=True, units="mm", up="z")
    m = load_mesh(src, units="mm", up="z")
    assert m.uv is not None and m.info["format"] == "obj"
    write_mesh_ply(m, tmp / "mesh-faceuv.ply")
    scene = write_scene(tmp, "mesh-faceuv.ply", texture, texture, world_photos["photos"])
    t_solve = _solve(scene, tmp / "out-faceuv", iterations=iterations, spp=spp)
    capsys.readouterr()
    cams = [world.camera("structure", s.index) for s in world.shots if s.lighting == world.shots[0].lighting]
    res = compare_albedo(tmp / "truth" / "mesh.ply", world.albedo, tmp / "mesh-faceuv.ply", tmp / "out-faceuv",
                         cams)
    res.update(solve_s=t_solve)
    return res


@pytest.fixture(scope="module")
def small_world(tmp_path_factory, mitsuba_variant):
    tmp = tmp_path_factory.mktemp("mesh-solve")
    return tmp, write_world_photos(tmp)


def test_mesh_without_uvs_unwrapped_and_solved(small_world, capsys):
    tmp, wp = small_world
    r = _no_uv_case(tmp, wp, "0.4", 4, 16, capsys)
    print(f"no-UV scan → unwrap → solve: {r}")
    assert r["seen_fraction"] > 0.9
    assert r["point_median"] < 0.08 and r["solver_median"] < 0.07 and r["interior_median"] < 0.045, r


def test_mesh_with_per_face_uvs_mm_z_up_solved(small_world, capsys):
    tmp, wp = small_world
    r = _face_uv_case(tmp, wp, 64, 4, 16, capsys)
    print(f"per-face-UV OBJ (mm, Z-up) → solve: {r}")
    assert r["seen_fraction"] > 0.9
    # the truth's own atlas: as good as the solve on the truth mesh (tests/test_solve_temple.py)
    assert r["point_median"] < 0.03 and r["solver_median"] < 0.03 and r["interior_median"] < 0.03, r


@pytest.mark.slow
def test_field_meshes_solve_slow(tmp_path, mitsuba_variant, capsys):
    wp = write_world_photos(tmp_path, size=(240, 160), spp=64,
                            lightings=("sunny-morning", "sunny-afternoon", "overcast"))
    a = _no_uv_case(tmp_path, wp, "0.3", 8, 32, capsys)
    b = _face_uv_case(tmp_path, wp, 64, 8, 32, capsys)
    print(f"slow: no-UV {a}\nslow: per-face UV {b}")
    for r in (a, b):
        assert r["seen_fraction"] > 0.9
    # measured: (a) 2.3 %, 1.8 %, 1.5 %; (b) 0.44 % (a 323 × 323 atlas at 0.3 m; 18 min on 2 shared cores)
    assert a["point_median"] < 0.04 and a["solver_median"] < 0.03 and a["interior_median"] < 0.025, a
    assert b["point_median"] < 0.012 and b["solver_median"] < 0.012, b
