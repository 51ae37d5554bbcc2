"""Texel size per chart (scene/texel.py, ``scene build --texel-density``) and the demo's
truth reference through a repacked atlas (demo/accuracy.py).

Ground truth: synthetic quads whose surface, UV scale and distance to a pinhole camera are
known, so the texel sizes a repack must give are known in closed form; a linear albedo ramp,
whose mean over any texel is its value at the texel's centroid."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rigs.camera import Camera, intrinsics, look_at
from scene.mesh import Mesh


def _quad(origin, eu, ev, n=4):
    """An n×n grid of a parallelogram: vertices (n+1)², faces, local (s, t) in [0, 1]²."""
    s, t = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1))
    st = np.stack([s.ravel(), t.ravel()], axis=1)
    V = np.asarray(origin) + st[:, :1] * np.asarray(eu) + st[:, 1:] * np.asarray(ev)
    F = []
    for i in range(n):
        for j in range(n):
            a = i * (n + 1) + j
            F += [[a, a + 1, a + n + 2], [a, a + n + 2, a + n + 1]]
    return V, np.array(F), st


def _mesh(quads, uv_boxes):
    """Quads (origin, eu, ev) with their (s, t) mapped into the uv boxes (u0, v0, du, dv)."""
    Vs, Fs, UVs, base = [], [], [], 0
    for (o, eu, ev), (u0, v0, du, dv) in zip(quads, uv_boxes):
        V, F, st = _quad(o, eu, ev)
        Vs.append(V)
        Fs.append(F + base)
        UVs.append(np.stack([u0 + st[:, 0] * du, v0 + st[:, 1] * dv], axis=1))
        base += len(V)
    V = np.concatenate(Vs)
    return Mesh(V, np.concatenate(Fs), np.concatenate(UVs), None, "test.ply", {})


def _texel_edges(mesh, size):
    """Per chart (vertex-joined island): √(surface area / texel count) in metres."""
    from scene.texel import _areas, uv_charts

    n, fc = uv_charts(mesh.faces, len(mesh.vertices))
    a3 = np.bincount(fc, _areas(mesh.vertices[mesh.faces]), n)
    a2 = np.bincount(fc, _areas(mesh.uv[mesh.faces]) * size * size, n)
    return np.sqrt(a3 / a2)


def _owners(mesh, size, s=4):
    """(size, size) number of charts with a sample point in each texel (s×s samples)."""
    from scene.texel import uv_charts
    from sim.building import Mesh as SimMesh, chart_coverage

    _, fc = uv_charts(mesh.faces, len(mesh.vertices))
    sm = SimMesh(mesh.vertices, np.zeros_like(mesh.vertices), mesh.uv, mesh.faces.astype(np.int32),
                 np.zeros(len(mesh.faces), np.uint8), fc.astype(np.int32))
    return chart_coverage(sm, size, size, samples=s)


# two 2×2 m walls facing +z, side by side, and a 1×1 m board; UVs packed edge to edge (no gutter)
WALLS = [((0, 0, 0), (2, 0, 0), (0, 2, 0)), ((3, 0, 0), (2, 0, 0), (0, 2, 0))]


def test_uv_charts_are_vertex_islands():
    from scene.texel import uv_charts

    m = _mesh(WALLS, [(0, 0, 0.5, 0.5), (0.5, 0, 0.5, 0.5)])
    n, fc = uv_charts(m.faces, len(m.vertices))
    assert n == 2 and (fc[:32] == fc[0]).all() and (fc[32:] == fc[32]).all() and fc[0] != fc[32]


def test_keep_repack_separates_touching_charts_and_keeps_densities():
    from scene.texel import repack

    # the second wall's uv box is half as wide: its texels are 2× coarser along u
    m = _mesh(WALLS, [(0.0, 0.0, 0.53, 0.5), (0.53, 0.0, 0.25, 0.5)])
    size = 16
    assert (_owners(m, size) >= 2).any()  # the charts touch: a texel column holds both
    out, rep = repack(m, size, density="keep")
    # the same faces, in the same order, at the same place
    assert np.array_equal(out.vertices[out.faces], m.vertices[m.faces])
    assert (out.uv >= 0).all() and (out.uv <= 1).all()
    assert (_owners(out, size) <= 1).all()  # no texel holds two charts
    e0, e1 = _texel_edges(m, size)
    f0, f1 = _texel_edges(out, size)
    assert f1 / f0 == pytest.approx(e1 / e0, rel=0.05)  # the relative density is kept (xatlas rounds
    # a chart to whole texels: 3 % at this tiny size)
    assert rep.charts == 2 and rep.density == "keep" and rep.size == size
    assert 0.2 < rep.utilisation <= 1.0


def _camera_on(z: float, w=200, h=100) -> Camera:
    return Camera(w, h, intrinsics(w, h, 60.0), look_at(np.array([2.5, 1.0, z]), np.array([2.5, 1.0, 0.0])))


def test_footprint_density_follows_the_distance():
    from scene.texel import chart_footprints, repack, uv_charts

    # wall 0 at z = 0, wall 1 moved back to z = -8: the camera at z = 8 sees it from twice as far
    walls = [WALLS[0], ((3, 0, -8), (2, 0, 0), (0, 2, 0))]
    m = _mesh(walls, [(0.0, 0.0, 0.5, 0.5), (0.5, 0.0, 0.5, 0.5)])
    cam = _camera_on(8.0)
    _, fc = uv_charts(m.faces, len(m.vertices))
    ppm2 = chart_footprints(m.vertices, m.faces, fc, [cam])
    # pixels per m² of a fronto-parallel wall ≈ (f / d)² (the near wall is slightly off-axis)
    f = cam.fx
    assert ppm2[0] == pytest.approx((f / 8.0) ** 2, rel=0.1)
    assert ppm2[1] == pytest.approx((f / 16.0) ** 2, rel=0.1)
    out, rep = repack(m, 32, density="footprint", cameras=[cam])
    f0, f1 = _texel_edges(out, 32)
    assert f1 / f0 == pytest.approx(2.0, rel=0.12)  # twice as far: texels twice as large
    assert np.array_equal(out.vertices[out.faces], m.vertices[m.faces])
    assert (_owners(out, 32) <= 1).all()
    # each chart's texel spans about the same pixels of its best view
    ppt = [ppm2[0] * f0 ** 2, ppm2[1] * f1 ** 2]
    assert ppt[1] == pytest.approx(ppt[0], rel=0.25)


def test_footprint_keeps_a_fine_chart_fine():
    from scene.texel import repack

    # a 0.5 m board the mesh gives 8× the walls' texels per metre, seen from far: it stays finer
    board = ((6, 0, -8), (0.5, 0, 0), (0, 0.5, 0))
    m = _mesh([WALLS[0], WALLS[1], board], [(0.0, 0.0, 0.25, 0.25), (0.25, 0.0, 0.25, 0.25), (0.5, 0.0, 0.5, 0.5)])
    out, _ = repack(m, 64, density="footprint", cameras=[_camera_on(8.0)])
    e = _texel_edges(out, 64)
    assert e[2] < 0.5 * e[:2].min()


def test_repack_bad_input():
    from scene.texel import TexelError, repack

    m = _mesh(WALLS, [(0, 0, 0.5, 0.5), (0.5, 0, 0.5, 0.5)])
    with pytest.raises(TexelError, match="no UVs"):
        repack(Mesh(m.vertices, m.faces, None, None, "x.ply", {}), 32)
    with pytest.raises(TexelError, match="texture size"):
        repack(m, 4)
    with pytest.raises(TexelError, match="density"):
        repack(m, 32, density="fine")
    with pytest.raises(TexelError, match="cameras"):
        repack(m, 32, density="footprint")
    # a camera that sees nothing: the footprint is undefined
    with pytest.raises(TexelError, match="no camera sees"):
        repack(m, 32, density="footprint", cameras=[_camera_on(-8.0)])


# --------------------------------------------------------------------------- the truth reference

class _World:
    """What demo.accuracy.truth_reference reads of a VirtualWorld: ``mesh`` and ``albedo``."""

    def __init__(self, mesh, albedo):
        self.mesh, self.albedo = mesh, albedo


def _sim_mesh(m):
    from scene.texel import uv_charts
    from sim.building import Mesh as SimMesh

    _, fc = uv_charts(m.faces, len(m.vertices))
    return SimMesh(np.asarray(m.vertices, float), np.zeros_like(m.vertices), np.asarray(m.uv, float),
                   m.faces.astype(np.int32), np.zeros(len(m.faces), np.uint8), fc.astype(np.int32))


def test_reference_through_a_repacked_atlas_is_the_surface_mean():
    from demo.accuracy import truth_reference
    from sim.building import rasterize_atlas
    from scene.texel import repack

    m = _mesh(WALLS, [(0.0, 0.0, 0.5, 0.5), (0.5, 0.0, 0.5, 0.5)])
    W0 = 256
    # a linear ramp in world x (both walls; 0.1 … 0.9 over x ∈ [0, 5]), as a W0² nearest texture
    wm = _sim_mesh(m)
    tri, bary = rasterize_atlas(wm, W0, W0)
    x = np.einsum("hwk,hwkc->hwc", bary, wm.vertices[wm.faces[np.maximum(tri, 0)]])[..., 0]
    alb = np.where(tri[..., None] >= 0, (0.1 + 0.16 * x)[..., None] * np.array([1.0, 0.8, 0.6]), 0.5)
    world = _World(wm, alb.astype(np.float32))
    out, _ = repack(m, 32, density="keep")
    atlas = _sim_mesh(out)
    ref = truth_reference(world, 32, 32, atlas=atlas)
    # interior texels (all 16 samples on one chart): the ramp's mean = its value at the centre
    t2, b2 = rasterize_atlas(atlas, 32, 32)
    full = _owners(out, 32) == 1
    t4, _ = rasterize_atlas(atlas, 128, 128)
    full &= (t4 >= 0).reshape(32, 4, 32, 4).all(axis=(1, 3))
    xc = np.einsum("hwk,hwkc->hwc", b2, atlas.vertices[atlas.faces[np.maximum(t2, 0)]])[..., 0]
    want = (0.1 + 0.16 * xc)[..., None] * np.array([1.0, 0.8, 0.6])
    assert full.sum() > 100
    err = np.abs(ref - want)[full] / want[full]
    assert err.max() < 0.02  # a world texel is 1/8 of a new one: quantisation ≤ ~1 %
    # never the gutter's fill: every texel a chart touches is on the ramp's range
    touched = _owners(out, 32) >= 1
    assert (ref[touched][:, 0] >= 0.1 - 1e-3).all() and (ref[touched][:, 0] <= 0.9 + 1e-3).all()


def test_reference_same_atlas_matches_the_texel_path():
    from demo.accuracy import _reference_through_surface, truth_reference

    m = _mesh(WALLS, [(0.02, 0.02, 0.45, 0.45), (0.52, 0.02, 0.45, 0.45)])
    wm = _sim_mesh(m)
    rng = np.random.default_rng(0)
    alb = rng.uniform(0.1, 0.9, (128, 128, 3)).astype(np.float32)
    world = _World(wm, alb)
    a = truth_reference(world, 32, 32)
    b = _reference_through_surface(wm, wm, alb, 32, 32)
    from sim.building import rasterize_atlas

    t4, _ = rasterize_atlas(wm, 128, 128)
    inner = (t4 >= 0).reshape(32, 4, 32, 4).all(axis=(1, 3))
    assert inner.sum() > 200
    assert np.abs(a - b)[inner].max() < 1e-5


# --------------------------------------------------------------------------- scene build

@pytest.fixture(scope="module")
def session(tmp_path_factory):
    from test_scene_build import _camera, _poses, make_session

    root = tmp_path_factory.mktemp("texel")
    cams = {k: _camera(k) for k in range(2)}
    S, mesh = make_session(root, cams)
    return root, S, mesh, _poses(root, {"0000": cams[0], "0001": cams[1]})


def test_scene_build_texel_density_via_cli(session):
    from test_scene_build import _cli

    from scene.mesh import load_mesh
    from solve.io import load_scene_json

    root, S, mesh, poses = session
    out = root / "FP"
    r = _cli("scene", "build", S, "--mesh", mesh, "--poses", poses, "--texture", 128, "--texel-density",
             "footprint", "-o", out, "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    t = rep["texels"]
    assert t["density"] == "footprint" and t["size"] == 128 and t["charts"] > 10
    assert 0 < t["texel_m"]["min"] <= t["texel_m"]["median"] <= t["texel_m"]["max"]
    src, new = load_mesh(mesh), load_mesh(out / "mesh.ply")
    assert np.abs(new.vertices[new.faces] - src.vertices[src.faces]).max() < 1e-4  # the same faces
    assert np.abs(new.uv[new.faces] - src.uv[src.faces]).max() > 0.01  # new UVs
    si = load_scene_json(out / "scene.json")
    assert si.texture_size == (128, 128)


def test_scene_build_bad_texel_density(session):
    from test_scene_build import _cli

    root, S, mesh, poses = session
    r = _cli("scene", "build", S, "--mesh", mesh, "--poses", poses, "--texel-density", "fine", "-o", root / "BAD")
    assert r.returncode == 2 and "--texel-density" in r.stderr
    assert not (root / "BAD").exists()


def test_scene_atlas_follows_the_scene_mesh(tmp_path):
    from demo.accuracy import scene_atlas
    from rigs.errors import DemoError
    from scene.mesh import write_mesh_ply
    from scene.texel import repack

    m = _mesh(WALLS, [(0.02, 0.02, 0.45, 0.45), (0.52, 0.02, 0.45, 0.45)])
    world = _World(_sim_mesh(m), np.zeros((64, 64, 3), np.float32))
    (tmp_path / "scene.json").write_text(json.dumps({"mesh": "mesh.ply"}))
    write_mesh_ply(m, tmp_path / "mesh.ply")
    assert scene_atlas(world, tmp_path / "scene.json") is world.mesh  # the world's own UVs
    out, _ = repack(m, 32, density="keep")
    write_mesh_ply(out, tmp_path / "mesh.ply")
    atlas = scene_atlas(world, tmp_path / "scene.json")
    assert atlas is not world.mesh and np.abs(atlas.uvs[atlas.faces] - out.uv[out.faces]).max() < 1e-6
    assert np.array_equal(atlas.face_part, world.mesh.face_part)
    other = _mesh(WALLS[:1], [(0, 0, 0.5, 0.5)])
    write_mesh_ply(other, tmp_path / "mesh.ply")
    with pytest.raises(DemoError, match="not the world's mesh"):
        scene_atlas(world, tmp_path / "scene.json")
