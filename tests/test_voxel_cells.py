"""solve.voxels on the virtual temple: charts found from the UV connectivity equal the charts
the temple was built from, cells own whole charts and are balanced, the cells' meshes together
render the original mesh, proxies lie on the surface and carry the albedo, and a film crop
window is the same pixels as the full frame."""

from __future__ import annotations

import numpy as np
import pytest

TEX = 128


def _camera(mesh, direction, w, h):
    from rigs.camera import Camera, intrinsics, look_at

    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    c = (lo + hi) / 2
    eye = c + np.asarray(direction) * float(np.linalg.norm(hi - lo))
    return Camera(w, h, intrinsics(w, h, 50.0), look_at(eye, c))


@pytest.fixture(scope="module")
def temple(tmp_path_factory):
    from sim.building import build_temple, write_ply

    tmp = tmp_path_factory.mktemp("vox")
    mesh = build_temple(2, atlas_px=TEX)  # 26 k triangles: enough for the quadric decimation to bite
    path = write_ply(mesh, tmp / "mesh.ply")
    return tmp, mesh, path


@pytest.fixture(scope="module")
def plan(temple):
    from solve.voxels import build_voxels

    tmp, mesh, path = temple
    return build_voxels(path, (TEX, TEX), 4, tmp / "work")


def test_charts_from_uv_connectivity_are_the_built_charts(temple):
    from scene.texel import uv_charts
    from solve.voxels import read_mesh

    _, mesh, path = temple
    m = read_mesh(path)
    _, found = uv_charts(m.faces, len(m.vertices))
    built = mesh.face_chart
    # the same partition of the faces: a bijection between labels
    pairs = np.unique(np.stack([found, built], axis=1), axis=0)
    assert len(pairs) == len(np.unique(found)) == len(np.unique(built))


def test_rasterizer_agrees_with_the_sim_atlas_raster(temple):
    from sim.building import rasterize_atlas
    from solve.voxels import rasterize_uv

    _, mesh, _ = temple
    tri, bary = rasterize_uv(mesh.uvs, mesh.faces.astype(np.int64), TEX, TEX)
    ref, ref_b = rasterize_atlas(mesh, TEX, TEX)
    covered = ref.ravel() >= 0
    assert np.mean((tri >= 0) == covered) > 0.999
    both = covered & (tri >= 0)
    # a texel centre on a shared edge may go to either face: compare the points, not the ids
    v = mesh.vertices[mesh.faces]
    p_mine = np.einsum("nk,nkd->nd", bary[both], v[tri[both]])
    p_ref = np.einsum("nk,nkd->nd", ref_b.reshape(-1, 3)[both], v[ref.ravel()[both]])
    assert np.max(np.linalg.norm(p_mine - p_ref, axis=1)) < 1e-6


def test_cells_own_whole_charts_and_are_balanced(plan, temple):
    _, mesh, _ = temple
    assert plan.n_cells == 4
    per_chart = [np.unique(plan.face_cell[mesh.face_chart == c]) for c in np.unique(mesh.face_chart)]
    assert all(len(u) == 1 for u in per_chart)
    # every texel has one owner, and a chart's texels belong to the chart's cell
    assert plan.texel_cell.shape == (TEX * TEX,) and plan.texel_cell.min() >= 0
    cost = plan.cell_faces / plan.cell_faces.sum() + plan.cell_texels / plan.cell_texels.sum()
    assert cost.max() / cost.min() < 2.5, cost
    # spatial: the cells' boxes are not all the same box
    vol = np.prod(plan.bounds[:, 1] - plan.bounds[:, 0], axis=1)
    full = np.prod(mesh.vertices.max(0) - mesh.vertices.min(0))
    assert vol.sum() < 2.0 * full


def test_proxies_are_decimated_and_lie_on_the_surface(plan, temple):
    from scipy.spatial import cKDTree

    from solve.voxels import PROXY_TOLERANCE, read_mesh

    _, mesh, _ = temple
    # dense samples of the original surface
    rng = np.random.default_rng(3)
    v = mesh.vertices[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    f = rng.choice(len(v), 200_000, p=area / area.sum())
    r = rng.random((len(f), 2))
    r = np.where(r.sum(1, keepdims=True) > 1, 1 - r, r)
    pts = v[f, 0] + r[:, :1] * (v[f, 1] - v[f, 0]) + r[:, 1:] * (v[f, 2] - v[f, 0])
    tree = cKDTree(pts)
    # what a point exactly on the surface scores against these samples (their spacing)
    base = float(np.percentile(tree.query(v.mean(axis=1))[0], 95))
    ratios = []
    for c in range(plan.n_cells):
        p = read_mesh(plan.proxy_mesh(c))
        assert len(p.faces) == plan.cell_proxy_faces[c] <= plan.cell_faces[c]
        ratios.append(len(p.faces) / plan.cell_faces[c])
        diag = float(np.linalg.norm(plan.bounds[c, 1] - plan.bounds[c, 0]))
        cen = p.vertices[p.faces].mean(axis=1)
        d, _ = tree.query(cen)
        # within the tolerance, beyond the spacing of the test samples
        assert np.percentile(d, 95) < PROXY_TOLERANCE * diag + 1.5 * base, c
    assert min(ratios) <= 0.5, ratios


def test_bake_carries_the_albedo(plan, temple):
    from solve.voxels import bake_proxy, proxy_atlas, read_mesh, rasterize_uv

    _, mesh, _ = temple
    # an albedo that is a smooth function of height: the proxy must carry it to within its coarseness
    tri, bary = rasterize_uv(mesh.uvs, mesh.faces.astype(np.int64), TEX, TEX)
    y = np.zeros(TEX * TEX)
    ok = tri >= 0
    y[ok] = np.einsum("nk,nk->n", bary[ok], mesh.vertices[mesh.faces[tri[ok]], 1])
    # a texel no centre-sample covers (the bake may read one: the texel under a triangle's
    # centroid) holds what a solve's fill gives it: its nearest covered texel's value
    from scipy.ndimage import distance_transform_edt

    _, (ii, jj) = distance_transform_edt(~ok.reshape(TEX, TEX), return_indices=True)
    y = y.reshape(TEX, TEX)[ii, jj].ravel()
    lo, hi = mesh.vertices[:, 1].min(), mesh.vertices[:, 1].max()
    alb = np.repeat((0.2 + 0.6 * (y - lo) / (hi - lo))[:, None], 3, axis=1).astype(np.float32)
    for c in range(plan.n_cells):
        g = np.load(plan.proxy_bake(c))
        tex = bake_proxy(alb, g, proxy_atlas(len(g)))
        p = read_mesh(plan.proxy_mesh(c))
        want = 0.2 + 0.6 * (p.vertices[p.faces].mean(axis=1)[:, 1] - lo) / (hi - lo)
        got = tex.reshape(-1, 3)[: len(g), 0]
        assert np.median(np.abs(got - want)) < 0.03, c


def test_cell_meshes_together_render_the_mesh(plan, temple, mitsuba_variant):
    from rigs.lighting import Sun
    from solve import scene as msc

    _, mesh, path = temple
    cam = _camera(mesh, [0.0, 0.4, 1.0], 64, 48)
    rng = np.random.default_rng(0)
    alb = rng.uniform(0.2, 0.8, (TEX, TEX, 3)).astype(np.float32)
    sun = Sun((0.3, 0.8, 0.5), (3.0, 3.0, 3.0), 0.53)
    env = np.full((16, 32, 3), 0.3, np.float32)
    whole = msc.load_scene(msc.scene_dict(shapes={"b": msc.mesh_dict(path, albedo=alb, filter_type="nearest")},
                                          cameras=[cam], env=env, sun=sun, max_depth=4, spp=64))
    from solve.voxels import cell_page

    # each cell with its own texture page (its charts' rectangles moved by whole texels)
    parts = {f"c{k}": msc.mesh_dict(plan.cell_mesh(k), albedo=cell_page(alb, plan.page_rects(k),
                                                                          tuple(plan.pages[k])),
                                    filter_type="nearest")
             for k in range(plan.n_cells)}
    split = msc.load_scene(msc.scene_dict(shapes=parts, cameras=[cam], env=env, sun=sun, max_depth=4, spp=64))
    a = msc.render(whole, spp=64, seed=1)
    b = msc.render(split, spp=64, seed=1)
    rel = np.abs(a - b).mean() / a.mean()
    assert rel < 0.03, rel


def test_crop_window_is_the_same_pixels(temple, mitsuba_variant):
    import mitsuba as mi

    from solve import scene as msc

    _, mesh, path = temple
    cam = _camera(mesh, [0.3, 0.3, 1.0], 80, 60)
    d = msc.scene_dict(shapes={"b": msc.mesh_dict(path, albedo=0.5)}, cameras=[cam],
                       env=np.full((16, 32, 3), 1.0, np.float32), max_depth=2, spp=16)
    d["integrator"] = {"type": "aov", "aovs": "pp:position"}
    full = np.array(mi.render(msc.load_scene(d), spp=64))
    d["sensor_000"]["film"].update({"crop_offset_x": 13, "crop_offset_y": 7, "crop_width": 31, "crop_height": 22})
    crop = np.array(mi.render(msc.load_scene(d), spp=64))
    assert crop.shape[:2] == (22, 31)
    win = full[7:29, 13:44]
    hit = np.all(np.isfinite(win), axis=-1) & (np.abs(win).sum(-1) > 0)
    # the same pixels see the same mean points (64 samples a pixel)
    err = np.linalg.norm(crop - win, axis=-1)[hit]
    shifted = np.linalg.norm(full[7:29, 14:45] - win, axis=-1)[hit]
    assert np.median(err) < 0.1 * np.median(shifted)


def test_banded_texel_owners_are_the_whole_atlas_ones(temple):
    from scene.texel import uv_charts
    from solve.voxels import atlas_charts, rasterize_uv, read_mesh, texel_charts

    _, _, path = temple
    m = read_mesh(path)
    _, fc = uv_charts(m.faces, len(m.vertices))
    tri, _ = rasterize_uv(m.uvs, m.faces, TEX, TEX)
    whole = texel_charts(tri, fc, TEX, TEX)
    banded = atlas_charts(m.uvs, m.faces, fc, TEX, TEX, band=16, margin=4)
    from scipy.ndimage import distance_transform_edt

    covered = tri >= 0
    near = distance_transform_edt(~covered.reshape(TEX, TEX)).ravel() <= 2  # the texels a lookup can read
    # a covered texel's chart is its face's in any band; a gutter texel next to a chart finds the
    # same nearest covered texel within its band's margin (ties aside)
    assert np.array_equal(banded[covered], whole[covered])
    assert np.mean(banded[near] == whole[near]) > 0.995
    assert np.array_equal(atlas_charts(m.uvs, m.faces, fc, TEX, TEX), whole)  # one band: identical


def test_a_cell_page_reads_the_texels_the_atlas_read(plan, temple):
    from solve.voxels import cell_page, read_mesh

    _, mesh, path = temple
    full = read_mesh(path)
    rng = np.random.default_rng(3)
    alb = rng.uniform(0.1, 0.9, (TEX, TEX, 3)).astype(np.float32)

    def lookup(img, uv):  # a nearest lookup (docs/conventions.md, "Textures")
        h, w = img.shape[:2]
        j = np.clip(np.floor(uv[:, 0] * w).astype(int), 0, w - 1)
        i = np.clip(np.floor((1 - uv[:, 1]) * h).astype(int), 0, h - 1)
        return img[i, j]

    # points inside every face of the original mesh, found again in the cells' meshes by position
    from scipy.spatial import cKDTree

    bw = np.array([0.6, 0.3, 0.1])
    want_p = np.einsum("k,fkd->fd", bw, full.vertices[full.faces])
    want = lookup(alb, np.einsum("k,fkd->fd", bw, full.uvs[full.faces]))
    got = np.zeros_like(want)
    n_pages = 0
    for c in range(plan.n_cells):
        cm = read_mesh(plan.cell_mesh(c))
        page = cell_page(alb, plan.page_rects(c), tuple(plan.pages[c]))
        n_pages += page.shape[0] * page.shape[1]
        p = np.einsum("k,fkd->fd", bw, cm.vertices[cm.faces])
        d, nn = cKDTree(want_p).query(p)
        assert np.max(d) < 1e-5
        got[nn] = lookup(page, np.einsum("k,fkd->fd", bw, cm.uvs[cm.faces]))
    # float32 uvs in the PLY: a point within 1e-6 of a texel edge may read the neighbour
    assert np.mean(np.all(got == want, axis=1)) > 0.999
    # the pages together are about the atlas, not K atlases
    assert n_pages < 2.5 * TEX * TEX


def test_voxel_memory_estimate_fits_the_paper_scale_where_the_monolithic_does_not(tmp_path):
    from types import SimpleNamespace

    from solve.distributed import estimate_voxel_memory
    from solve.memory import estimate_solve_memory

    ply = tmp_path / "m.ply"  # only the header is read: 9.92 M triangles
    ply.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 5000000\nproperty float x\n"
                    b"element face 9923014\nproperty list uchar int vertex_indices\nend_header\n")
    cam = SimpleNamespace(width=600, height=400)
    inp = SimpleNamespace(texture_size=(16384, 16384), mesh_path=ply, photos=[SimpleNamespace(camera=cam)] * 3)
    mono = estimate_solve_memory(inp, rays_per_axis=2, spp=4)
    vox = estimate_voxel_memory(inp, 16, 2, rays_per_axis=2, spp=4, tile=1024)
    assert mono.total > 40 * 2**30 and mono.largest() == "texture"
    # the driver keeps the atlas on disk and the seen texels in memory, a worker one cell's page
    assert vox["total"].total < 13 * 2**30 and vox["total"].total < 0.3 * mono.total, vox["total"].describe()
    assert vox["mapped"].total > 16 * 16384**2  # the float32 albedo and the confidence, file-backed
    reuse = estimate_voxel_memory(inp, 16, 2, rays_per_axis=2, spp=4, tile=1024, plan=False)
    assert vox["driver"].largest() == "plan" and reuse["driver"].total < vox["driver"].total / 2
    # all processes: the iterations with two busy workers, or the plan with them idle
    assert reuse["total"].total == reuse["driver"].total + 2 * reuse["worker"].total
    assert vox["total"].total == max(reuse["total"].total, vox["driver"].total + 2 * vox["worker"].terms["base"])


def test_plan_on_dask_workers_is_the_serial_plan(plan, temple):
    """The cells' meshes, pages and proxies built as Dask tasks (two worker processes) are the
    files the serial plan wrote."""
    from calibrate.cluster import dask_client
    from solve.voxels import build_voxels

    tmp, mesh, path = temple
    with dask_client(2, quiet=True) as client:
        par = build_voxels(path, (TEX, TEX), 4, tmp / "work-dask", client=client)
    assert par.n_cells == plan.n_cells
    for name in ("cell_faces", "cell_proxy_faces", "pages", "bounds"):
        assert np.array_equal(getattr(par, name), getattr(plan, name)), name
    for c in range(plan.n_cells):
        for f in (f"cell_{c:03d}.ply", f"proxy_{c:03d}.ply", f"cell_{c:03d}_page.npy", f"proxy_{c:03d}_bake.npy"):
            assert (par.workdir / f).read_bytes() == (plan.workdir / f).read_bytes(), f
