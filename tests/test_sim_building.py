"""sim.building and sim.texture: the temple's geometry, UV atlas and ground-truth albedo."""

from __future__ import annotations

import numpy as np
import pytest

from sim.building import (PART_NAMES, BuildingError, build_temple, chart_coverage, labels_path,
                          rasterize_atlas, read_ply, texel_labels, write_ply)
from sim.texture import ALBEDO_MAX, ALBEDO_MIN, albedo_and_mask


@pytest.fixture(scope="module")
def low():
    return build_temple("low")


def test_uv_atlas_has_no_overlaps(low):
    # every texel touched (4 sample points per texel) by at most one chart
    cov = chart_coverage(low, 512, 512, samples=2)
    assert cov.max() == 1
    assert 0.5 < (cov > 0).mean() < 0.95  # packed, with gutters


def test_charts_keep_their_gutters(low):
    g = low.gutter_px
    px = np.stack([low.uvs[:, 0] * low.atlas_px, (1 - low.uvs[:, 1]) * low.atlas_px], axis=1)
    rects = np.array([(c.x0, c.y0, c.w, c.h) for c in low.charts])
    for ci in range(len(low.charts)):
        v = px[np.unique(low.faces[low.face_chart == ci])]
        x0, y0, w, h = rects[ci]
        # content stays g/2 inside its rectangle, so two charts are >= g texels apart
        assert v[:, 0].min() >= x0 + g / 2 - 1e-6 and v[:, 0].max() <= x0 + w - g / 2 + 1e-6
        assert v[:, 1].min() >= y0 + g / 2 - 1e-6 and v[:, 1].max() <= y0 + h - g / 2 + 1e-6
    # rectangles are disjoint and inside the atlas
    assert rects[:, 0].min() >= 0 and (rects[:, 0] + rects[:, 2]).max() <= low.atlas_px
    assert rects[:, 1].min() >= 0 and (rects[:, 1] + rects[:, 3]).max() <= low.atlas_px
    for i in range(len(rects)):
        a = rects[i]
        o = rects[i + 1:]
        sep = ((o[:, 0] >= a[0] + a[2]) | (o[:, 0] + o[:, 2] <= a[0])
               | (o[:, 1] >= a[1] + a[3]) | (o[:, 1] + o[:, 3] <= a[1]))
        assert sep.all()


def test_normals_unit_and_winding_outward(low):
    assert np.allclose(np.linalg.norm(low.normals, axis=1), 1.0, atol=1e-9)
    fn = low.face_normals()
    assert (np.einsum("ij,ij->i", fn, low.normals[low.faces].mean(axis=1)) > 0).all()
    assert (low.face_areas() > 0).all()


def test_triangle_count_scales_with_detail(low):
    d2 = build_temple(2)
    d4 = build_temple("default")
    n1, n2, n4 = low.n_triangles, d2.n_triangles, d4.n_triangles
    assert 3000 < n1 < 12000
    assert 3.0 < n2 / n1 < 5.0 and 3.0 < n4 / n2 < 5.0  # ~ detail²
    assert len(low.charts) == len(d4.charts)  # same charts, finer tessellation


def test_architecture_and_frame(low):
    assert set(low.part) == set(PART_NAMES)
    lo, hi = low.bounds()
    assert lo[1] == pytest.approx(0.0) and abs(lo[0] + hi[0]) < 1e-6 and abs(lo[2] + hi[2]) < 1e-6
    blo, bhi = low.bounds("roof")
    assert 7.0 < bhi[1] < 10.0  # ridge height
    slo, shi = low.bounds("step")
    assert shi[0] - slo[0] > shi[2] - slo[2]  # long axis east-west (X)
    assert low.info["n_columns"] == 2 * 13 + 2 * 4
    # the columns are fluted: shaft radius varies around its circumference
    col = low.vertices[low.faces[low.part == "column"].ravel()]
    c0 = np.array(low.info["column_positions"][0])
    near = col[np.hypot(col[:, 0] - c0[0], col[:, 2] - c0[1]) < 0.6]
    r = np.hypot(near[:, 0] - c0[0], near[:, 2] - c0[1])
    assert r.max() > 0.44 and r.min() < 0.37


def test_ply_round_trip_and_mitsuba_loads_it(low, tmp_path, mitsuba_variant):
    p = write_ply(low, tmp_path / "t.ply")
    assert labels_path(p).is_file()
    m = read_ply(p)
    assert np.allclose(m.vertices, low.vertices, atol=1e-5)
    assert np.allclose(m.uvs, low.uvs, atol=1e-6)
    assert (m.faces == low.faces).all() and (m.face_part == low.face_part).all()
    assert len(m.charts) == len(low.charts)
    import mitsuba as mi

    shape = mi.load_dict({"type": "ply", "filename": str(p)})
    assert shape.face_count() == low.n_triangles
    assert shape.has_vertex_texcoords() and shape.has_vertex_normals()


def test_bad_detail_is_one_clear_error():
    with pytest.raises(BuildingError, match="unknown detail 'huge'"):
        build_temple("huge")
    with pytest.raises(BuildingError, match="detail must be an integer >= 1"):
        build_temple(0)


def test_read_ply_rejects_ascii(tmp_path):
    p = tmp_path / "a.ply"
    p.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(BuildingError, match="binary_little_endian"):
        read_ply(p)


def test_texel_labels_follow_the_charts_of_each_part(low):
    W = H = 128
    labels = texel_labels(low, W, H)
    assert tuple(labels) == PART_NAMES
    stack = np.stack(list(labels.values()))
    assert stack.sum(axis=0).max() == 1  # disjoint
    tri, _ = rasterize_atlas(low, W, H)
    assert np.array_equal(stack.any(axis=0), tri >= 0)  # every covered texel has a part, gutters none
    # a part's texels lie inside its own charts' rectangles of the nominal atlas (rows down)
    scale = W / low.atlas_px
    rows, cols = np.mgrid[0:H, 0:W]
    cx, cy = (cols + 0.5) / scale, (rows + 0.5) / scale
    for name, mask in labels.items():
        assert mask.sum() > 0, name
        inside = np.zeros((H, W), bool)
        for c in low.charts:
            if c.part == name:
                inside |= (cx >= c.x0) & (cx <= c.x0 + c.w) & (cy >= c.y0) & (cy <= c.y0 + c.h)
        assert inside[mask].all(), name
    # the ground has a quarter of the building's linear texel density: far fewer texels per m²
    assert labels["ground"].sum() < labels["step"].sum()
    with pytest.raises(BuildingError, match="width must be a positive integer"):
        texel_labels(low, 0, 8)


def test_rasterize_barycentrics_reconstruct_uv(low):
    tri, bary = rasterize_atlas(low, 256, 256)
    ii, jj = np.nonzero(tri >= 0)
    uv = np.einsum("nk,nkd->nd", bary[ii, jj], low.uvs[low.faces[tri[ii, jj]]])
    assert np.allclose(uv[:, 0], (jj + 0.5) / 256, atol=1e-6)
    assert np.allclose(uv[:, 1], 1 - (ii + 0.5) / 256, atol=1e-6)


def test_albedo_texture(low):
    tex, mask = albedo_and_mask(low, 256, seed=3)
    assert tex.dtype == np.float32 and tex.shape == (256, 256, 3)
    rest = mask & ~texel_labels(low, 256, 256)["chart"]  # the ColorChecker has its own values
    assert tex[rest].min() >= ALBEDO_MIN - 1e-6 and tex[rest].max() <= ALBEDO_MAX + 1e-6
    assert tex.min() >= 0.0 and tex.max() <= 0.92
    inside = tex[mask]
    assert np.percentile(inside, 1) < 0.12 and np.percentile(inside, 99) > 0.7  # real range
    # gutters are dilated (no black texels), painted areas exist (red metopes, blue)
    assert (tex.max(axis=2) >= 0.03).all()  # the chart's black patch and frame ≈ 0.032 … 0.035
    assert ((inside[:, 0] > 1.8 * inside[:, 2]) & (inside[:, 0] > 0.3)).any()
    assert ((inside[:, 2] > 1.5 * inside[:, 0]) & (inside[:, 2] > 0.2)).any()
    tex2, _ = albedo_and_mask(low, 256, seed=3)
    tex3, _ = albedo_and_mask(low, 256, seed=4)
    assert np.array_equal(tex, tex2) and not np.array_equal(tex, tex3)
