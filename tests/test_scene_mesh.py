"""Mesh import (scene.mesh), the unwrap (scene.unwrap, ``unlight scene unwrap``) and the
virtual temple's field exports (sim.mesh_export).

- Every export variant (no UVs, per-face UVs, mm, Z-up; PLY, OBJ, GLB) imports back to the
  temple's geometry within 1e-6 m face by face, with its UVs and normals where present.
- Per-face UVs split vertices exactly where the UV differs; several texture pages are
  refused by name or merged into tiles; Z-up is the right-handed (x, y, z) → (x, z, −y).
- The solver's PLY (write_mesh_ply) passes solve.io.check_mesh and, through Mitsuba, puts
  the same texture coordinates on the same surface points as the truth mesh.
- ``--double-sided`` is seen as front faces from both sides by the solver's ray caster.
- ``scene unwrap``: atlas size, charts, texel size as asked; every bad input one line,
  exit 1 (2 for a bad option value), nothing written.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from unlight_cli import main

trimesh = pytest.importorskip("trimesh")
pytest.importorskip("xatlas")


@pytest.fixture(scope="module")
def temple():
    from sim.world import VirtualWorld

    return VirtualWorld("test", renderer="pattern").mesh


@pytest.fixture(scope="module")
def exports(temple, tmp_path_factory):
    from sim.mesh_export import VARIANTS, export_temple

    d = tmp_path_factory.mktemp("exports")
    return {name: export_temple(temple, d / name, **kw) for name, kw in VARIANTS.items()}


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


# --------------------------------------------------------------------------- exports

@pytest.mark.parametrize("name", ["temple-nouv.ply", "temple-nouv.obj", "temple-faceuv.obj",
                                  "temple-faceuv-mm-zup.obj", "temple-faceuv-mm-zup.ply",
                                  "temple-nouv-mm-zup.ply", "temple-mm-zup.glb"])
def test_export_variants_import_back(name, temple, exports):
    from scene.mesh import load_mesh
    from sim.mesh_export import VARIANTS

    kw = VARIANTS[name]
    m = load_mesh(exports[name], units=kw.get("units", "m"), up=kw.get("up", "y"))
    assert m.n_faces == len(temple.faces)
    # face by face, corner by corner: the same triangles in the same order
    err = np.abs(m.vertices[m.faces] - temple.vertices[temple.faces]).max()
    assert err < 1e-6, err
    assert m.normals is not None
    cos = np.einsum("fci,fci->fc", m.normals[m.faces], temple.normals[temple.faces])
    assert cos.min() > 1 - 1e-5
    if kw["uv"]:
        assert m.uv is not None
        assert np.abs(m.uv[m.faces] - temple.uvs[temple.faces]).max() < 1e-6
    else:
        assert m.uv is None
    if name.endswith(".obj"):
        # positions are welded in the OBJ: the loader split them back where vt/vn differ
        assert len(np.unique(m.vertices, axis=0)) < m.n_vertices
    assert m.info["units"] == kw.get("units", "m") and m.info["up"] == kw.get("up", "y")


def test_per_face_uvs_split_vertices(tmp_path):
    from scene.mesh import load_mesh

    # 4 positions, one of them (v1) used with two different UVs: 5 vertices after the split
    p = _write(tmp_path / "q.obj", "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
               "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.25 0.5\n"
               "f 1/1 2/2 3/3\nf 1/5 3/3 4/4\n")
    m = load_mesh(p)
    assert m.n_vertices == 5 and m.n_faces == 2
    want = {(0, 0, 0, 0, 0), (1, 0, 0, 1, 0), (1, 1, 0, 1, 1), (0, 0, 0, 0.25, 0.5), (0, 1, 0, 0, 1)}
    got = {tuple(np.round(np.r_[m.vertices[i], m.uv[i]], 6)) for i in range(m.n_vertices)}
    assert got == want
    # the same split from a PLY's per-face texcoord list
    ply = _write(tmp_path / "q.ply", "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\n"
                 "property float y\nproperty float z\nelement face 2\nproperty list uchar int vertex_indices\n"
                 "property list uchar float texcoord\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n"
                 "3 0 1 2 6 0 0 1 0 1 1\n3 0 2 3 6 0.25 0.5 1 1 0 1\n")
    m2 = load_mesh(ply)
    got2 = {tuple(np.round(np.r_[m2.vertices[i], m2.uv[i]], 6)) for i in range(m2.n_vertices)}
    assert m2.n_vertices == 5 and got2 == want


def test_units_and_z_up(tmp_path):
    from scene.mesh import load_mesh

    p = _write(tmp_path / "t.obj", "v 0 0 0\nv 1000 0 0\nv 0 2000 0\nv 0 0 3000\nf 1 2 3\nf 1 2 4\n")
    m = load_mesh(p, units="mm", up="z")
    # east (+X) stays, the file's north (+Y) becomes −Z, its up (+Z) becomes +Y
    np.testing.assert_allclose(m.vertices, [[0, 0, 0], [1, 0, 0], [0, 0, -2], [0, 3, 0]], atol=1e-12)
    # a rotation, not a mirror: the winding's normal turns with the points
    n = m.face_normals()
    np.testing.assert_allclose(n[0], [0, 1, 0], atol=1e-12)   # the file's floor (normal +Z) faces up
    np.testing.assert_allclose(n[1], [0, 0, 1], atol=1e-12)   # its wall facing −Y (south) faces +Z
    assert load_mesh(p, units="cm").vertices[1, 0] == pytest.approx(10.0)


_PAGES_OBJ = ("mtllib p.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
              "usemtl stone\nf 1/1 2/2 3/3\nusemtl paint\nf 1/1 3/3 4/4\n")
_PAGES_MTL = "newmtl stone\nmap_Kd stone_4k.jpg\nnewmtl paint\nKd 1 1 1\nmap_Kd -s 1 1 1 paint_4k.png\n"


def test_several_texture_pages_refused_or_merged(tmp_path, capsys):
    from scene.mesh import MeshError, load_mesh

    p = _write(tmp_path / "p.obj", _PAGES_OBJ)
    _write(tmp_path / "p.mtl", _PAGES_MTL)
    with pytest.raises(MeshError, match=r"p\.obj: 2 texture pages \(paint_4k\.png, stone_4k\.jpg\).*--merge-pages"):
        load_mesh(p)
    m = load_mesh(p, merge_pages=True)
    assert m.info["merged_pages"] and m.info["page_layout"]["grid"] == [2, 1]
    assert any("2 texture pages merged" in n for n in m.notes())
    # each page's [0, 1]² went into its own tile: the two triangles' UVs no longer overlap
    c = m.vertices[m.faces].mean(axis=1)
    stone = m.faces[np.argmin(np.abs(c[:, 1] - 1 / 3))]  # centroid (2/3, 1/3): the stone face
    paint = m.faces[np.argmin(np.abs(c[:, 1] - 2 / 3))]
    assert m.uv[paint][:, 0].max() < 0.5 < m.uv[stone][:, 0].min()
    # the unwrap ignores the pages (it replaces the UVs)
    code, out, err = _run(capsys, "scene", "unwrap", str(p), "-o", str(tmp_path / "u.ply"), "--texel-size", "0.1")
    assert code == 0 and "re-unwrapped" in out


def test_glb_with_two_texture_pages_refused(tmp_path):
    from PIL import Image

    from scene.mesh import MeshError, load_mesh

    parts = []
    for k, colour in enumerate(((200, 10, 10), (10, 10, 200))):
        tm = trimesh.creation.box(extents=(1, 1, 1))
        tm.apply_translation((2.0 * k, 0, 0))
        img = Image.new("RGB", (8, 8), colour)
        tm.visual = trimesh.visual.TextureVisuals(uv=np.random.default_rng(k).random((len(tm.vertices), 2)),
                                                  image=img)
        parts.append(tm)
    p = tmp_path / "two.glb"
    p.write_bytes(trimesh.exchange.gltf.export_glb(trimesh.Scene(parts)))
    with pytest.raises(MeshError, match=r"two\.glb: 2 texture pages"):
        load_mesh(p)
    assert load_mesh(p, merge_pages=True).info["merged_pages"]


def test_solver_ply_is_what_mitsuba_reads(temple, exports, tmp_path, mitsuba_variant):
    from rigs.camera import Camera, intrinsics, look_at
    from scene.mesh import load_mesh, write_mesh_ply
    from sim.building import write_ply
    from solve.io import check_mesh
    from solve.raycast import cast_photo_rays

    m = load_mesh(exports["temple-faceuv-mm-zup.obj"], units="mm", up="z")
    out = write_mesh_ply(m, tmp_path / "mesh.ply")
    check_mesh(out)
    truth = write_ply(temple, tmp_path / "truth.ply", labels=False)
    cam = Camera(96, 64, intrinsics(96, 64, 55.0), look_at(np.array([12.0, 1.6, -14.0]), np.array([0.0, 3.6, 0.0])))
    a = cast_photo_rays(truth, cam, None, rays_per_axis=1)
    b = cast_photo_rays(out, cam, None, rays_per_axis=1)
    both = a.front & b.front
    assert both.mean() > 0.5 and (a.front != b.front).mean() < 0.01
    assert np.abs(a.position[both] - b.position[both]).max() < 1e-4
    assert np.median(np.abs(a.uv[both] - b.uv[both])) < 1e-6
    assert np.percentile(np.abs(a.uv[both] - b.uv[both]), 99) < 1e-4
    with pytest.raises(Exception, match="no UVs"):
        write_mesh_ply(load_mesh(exports["temple-nouv.ply"]), tmp_path / "x.ply")
    assert not (tmp_path / "x.ply").exists()


def test_double_sided_faces_both_ways(tmp_path, mitsuba_variant):
    from rigs.camera import Camera, intrinsics, look_at
    from scene.mesh import load_mesh, write_mesh_ply
    from solve.raycast import cast_photo_rays

    # a 10×10-cell wall in the plane z = 0, wound to face +Z only
    n = 10
    xs = np.linspace(-1, 1, n + 1)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    idx = np.arange(len(V)).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    lines = [f"v {x} {y} {z}" for x, y, z in V] + [f"vt {(x + 1) / 2} {(y + 1) / 2}" for x, y, _ in V]
    lines += [f"f {i + 1}/{i + 1} {j + 1}/{j + 1} {k + 1}/{k + 1}" for i, j, k in F]
    src = _write(tmp_path / "wall.obj", "\n".join(lines) + "\n")
    one = load_mesh(src)
    two = load_mesh(src, double_sided=True)
    assert two.n_faces == 2 * one.n_faces and two.info["double_sided"]
    p1, p2 = write_mesh_ply(one, tmp_path / "one.ply"), write_mesh_ply(two, tmp_path / "two.ply")
    for side in (1.0, -1.0):
        cam = Camera(48, 48, intrinsics(48, 48, 40.0), look_at(np.array([0.3, 0.2, 3.0 * side]), np.zeros(3)))
        h1, h2 = cast_photo_rays(p1, cam, None, rays_per_axis=1), cast_photo_rays(p2, cam, None, rays_per_axis=1)
        hit = np.isfinite(h2.distance)
        assert hit.mean() > 0.5
        # every ray that hits the wall hits a copy facing it; the single-sided wall is lost from behind
        assert (h2.front == hit).all()
        assert h1.front.mean() == pytest.approx(hit.mean() if side > 0 else 0.0, abs=0.01)
        # both copies carry the wall's UVs: u = (x + 1)/2, v = (y + 1)/2 (Mitsuba's si.uv is (u, 1 − v))
        pos = h2.position[hit]
        want = np.stack([(pos[:, 0] + 1) / 2, 1 - (pos[:, 1] + 1) / 2], axis=1)
        assert np.abs(h2.uv[hit] - want).max() < 1e-3


# --------------------------------------------------------------------------- unwrap

def test_unwrap_command(exports, tmp_path, capsys):
    from scene.mesh import load_mesh
    from solve.io import check_mesh

    out = tmp_path / "uv.ply"
    code, o, err = _run(capsys, "scene", "unwrap", str(exports["temple-nouv.ply"]), "-o", str(out),
                        "--texel-size", "0.5", "--json")
    assert code == 0, err
    rep = json.loads(o)
    check_mesh(out)
    m = load_mesh(out)
    assert m.uv is not None and m.n_faces == rep["faces"]
    assert (rep["width"], rep["height"]) == (rep["texture"]["width"], rep["texture"]["height"])
    assert 64 <= rep["width"] <= 1024 and rep["charts"] >= 10
    # the texel size on the surface is the one asked for (xatlas enlarges only tiny charts)
    assert rep["texel_m_median"] == pytest.approx(0.5, rel=0.05)
    assert 0.25 < rep["texel_m_p5"] <= rep["texel_m_median"] <= rep["texel_m_p95"] < 0.55
    assert 0.1 < rep["utilisation"] <= 1.0
    # charts never share a texel (xatlas's chart of each face; the padding keeps them apart)
    from scene.unwrap import unwrap
    from sim.building import Mesh as SimMesh
    from sim.building import chart_coverage

    um, rep2 = unwrap(load_mesh(exports["temple-nouv.ply"]), 0.5)
    assert (rep2.width, rep2.height, rep2.charts) == (rep["width"], rep["height"], rep["charts"])
    fc = um.info["face_chart"]
    assert len(np.unique(fc)) == rep["charts"]
    sm = SimMesh(um.vertices, um.normals, um.uv, um.faces.astype(np.int32), np.zeros(um.n_faces, np.uint8),
                 fc.astype(np.int32))
    cover = chart_coverage(sm, rep["width"], rep["height"], samples=2)
    assert cover.max() == 1
    assert 0.1 < (cover > 0).mean() < 0.9
    # a finer texel: a bigger atlas, the same surface
    code, o, _ = _run(capsys, "scene", "unwrap", str(exports["temple-nouv.ply"]), "-o", str(tmp_path / "f.ply"),
                      "--texel-size", "0.25", "--json")
    fine = json.loads(o)
    assert fine["width"] > 1.3 * rep["width"] and fine["texel_m_median"] == pytest.approx(0.25, rel=0.05)


def test_unwrap_human_output_and_existing_uvs(exports, tmp_path, capsys):
    out = tmp_path / "uv.ply"
    code, o, err = _run(capsys, "scene", "unwrap", str(exports["temple-faceuv-mm-zup.obj"]), "-o", str(out),
                        "--texel-size", "0.5", "--units", "mm", "--up", "z", "--double-sided")
    assert code == 0, err
    assert " atlas, " in o and "charts" in o and "texel size: asked 0.5 m" in o
    assert "already had UVs: re-unwrapped" in o and "double-sided" in o
    from scene.mesh import load_mesh

    m = load_mesh(out)
    assert m.n_faces == 2 * 6906 and m.vertices[:, 1].max() > 8  # Y-up, metres: the roof is ~9 m high


def test_unwrap_too_big_names_a_texel_size_that_fits(exports, tmp_path, capsys, monkeypatch):
    import re

    import scene.unwrap as uw

    out = tmp_path / "uv.ply"
    code, o, err = _run(capsys, "scene", "unwrap", str(exports["temple-nouv.ply"]), "-o", str(out),
                        "--texel-size", "0.0001")
    assert code == 1 and not out.exists()
    assert len(err.strip().splitlines()) == 1 and "16384" in err and "temple-nouv.ply" in err
    # with a smaller limit the suggested texel size is checked to fit
    monkeypatch.setattr(uw, "MAX_ATLAS", 300)
    code, o, err = _run(capsys, "scene", "unwrap", str(exports["temple-nouv.ply"]), "-o", str(out),
                        "--texel-size", "0.2")
    assert code == 1 and not out.exists() and "300-texel limit" in err
    fit = re.search(r"--texel-size ([0-9.]+) or more", err).group(1)
    code, o, err = _run(capsys, "scene", "unwrap", str(exports["temple-nouv.ply"]), "-o", str(out),
                        "--texel-size", fit, "--json")
    assert code == 0, err
    rep = json.loads(o)
    assert max(rep["width"], rep["height"]) <= 300


_GOOD_PLY_HEAD = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                  "element face {nf}\nproperty list uchar int vertex_indices\nend_header\n")


@pytest.mark.parametrize("name,text,reason", [
    ("nan.ply", _GOOD_PLY_HEAD.format(nf=1) + "0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n", "NaN or infinite (first: vertex 1"),
    ("inf.obj", "v 0 0 0\nv inf 0 0\nv 0 1 0\nf 1 2 3\n", "NaN or infinite (first: vertex 1"),
    ("empty.ply", _GOOD_PLY_HEAD.format(nf=0) + "0 0 0\n1 0 0\n0 1 0\n", "has no faces"),
    ("points.obj", "v 0 0 0\nv 1 0 0\n", "has no faces"),
    ("flat.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 1 2\n", "all 2 faces are degenerate"),
    ("index.ply", _GOOD_PLY_HEAD.format(nf=1) + "0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "outside 0..2"),
    ("index.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "does not exist"),
    ("garbage.ply", "ply\nformat binary_little_endian 1.0\nelement vertex 99\nproperty float x\nend_header\n\x01",
     "not a readable PLY mesh"),
    ("garbage.glb", "glTF this is not a binary glTF", "not a readable GLB mesh"),
    ("mesh.stl", "solid x\nendsolid x\n", "unknown mesh format '.stl'"),
])
def test_bad_meshes_one_line_exit_1_nothing_written(name, text, reason, tmp_path, capsys):
    src = _write(tmp_path / name, text)
    out = tmp_path / "out" / "uv.ply"
    code, o, err = _run(capsys, "scene", "unwrap", str(src), "-o", str(out), "--texel-size", "0.1")
    assert code == 1, (o, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("unlight: error: ") and str(src) in lines[0], err
    assert reason in lines[0], lines[0]
    assert not out.exists() and not (out.parent.exists() and any(out.parent.iterdir()))


def test_bad_uvs_refused_by_the_loader(tmp_path):
    from scene.mesh import MeshError, load_mesh

    base = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"
    p = _write(tmp_path / "nanuv.obj", base + "vt 0 0\nvt nan 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    with pytest.raises(MeshError, match=r"nanuv\.obj: 1 texture coordinates are NaN"):
        load_mesh(p)
    p = _write(tmp_path / "tiled.obj", base + "vt 0 0\nvt 3.5 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    with pytest.raises(MeshError, match=r"tiled\.obj: texture coordinates outside \[0, 1\] \(u 0\.\.3\.5"):
        load_mesh(p)
    assert load_mesh(p, drop_uv=True).uv is None  # the unwrap does not care


def test_size_cap_and_not_a_file(exports, tmp_path, capsys, monkeypatch):
    out = tmp_path / "uv.ply"
    monkeypatch.setenv("UNLIGHT_MAX_MESH_BYTES", "1000")
    code, _, err = _run(capsys, "scene", "unwrap", str(exports["temple-nouv.ply"]), "-o", str(out),
                        "--texel-size", "0.5")
    assert code == 1 and "more than the 1000-byte limit" in err and not out.exists()
    monkeypatch.delenv("UNLIGHT_MAX_MESH_BYTES")
    code, _, err = _run(capsys, "scene", "unwrap", str(tmp_path), "-o", str(out), "--texel-size", "0.5")
    assert code == 1 and "unknown mesh format" in err
    d = tmp_path / "dir.ply"
    d.mkdir()
    code, _, err = _run(capsys, "scene", "unwrap", str(d), "-o", str(out), "--texel-size", "0.5")
    assert code == 1 and "directory" in err and not out.exists()


@pytest.mark.parametrize("argv,reason", [
    (["--texel-size", "0"], "--texel-size: expected a positive number"),
    (["--texel-size", "-0.1"], "--texel-size: expected a positive number"),
    (["--texel-size", "nan"], "--texel-size: expected a positive number"),
    (["--texel-size", "0.1", "--padding", "-1"], "--padding"),
])
def test_bad_options_exit_2_nothing_written(argv, reason, exports, tmp_path, capsys):
    out = tmp_path / "uv.ply"
    code, _, err = _run(capsys, "scene", "unwrap", str(exports["temple-nouv.ply"]), "-o", str(out), *argv)
    assert code == 2 and reason in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    code, _, err = _run(capsys, "scene", "unwrap", str(exports["temple-nouv.ply"]), "-o", str(tmp_path / "x.obj"),
                        "--texel-size", "0.1")
    assert code == 2 and ".ply" in err
