"""Voxels: the mesh split into spatial cells that own whole UV charts, and each cell's proxies.

"Unlighting the Parthenon" (Tchou et al. 2004) handled a 90-million-polygon model by
subdividing the geometry into voxels: "during each iteration we separately update each
voxel's reflectance using low resolution representations of the other voxels for the global
illumination calculation". This module builds that subdivision once per solve:

1. **Charts** — the connected components of the mesh's UV connectivity (faces that share a
   vertex, hence a uv): a chart is one island of the atlas (:func:`scene.texel.uv_charts`).
2. **Texel owners** — the atlas is rasterised (texel centres in uv triangles); a texel
   outside every triangle (a gutter, a border texel a ``nearest`` lookup still reads) takes
   the chart of the nearest covered texel (:func:`rasterize_uv`, :func:`texel_charts`).
3. **Cells** — recursive bisection of the charts' area-weighted centroids along the longest
   axis, each cut placed so that both sides carry the same cost, cost = a chart's share of
   the triangles + its share of the texels (both matter: triangles for the render, texels
   for the update). A cell owns whole charts, so every texel has exactly one owner and the
   per-cell updates merge into the albedo without overlap (:func:`split_cells`).
4. **Proxies** — each cell's low-resolution stand-in for the other cells' renders: its
   faces welded by position (so chart seams do not open into cracks that leak light) and
   quadric-decimated with fast-simplification to ``proxy_ratio`` of the triangles; its
   albedo is a coarse texture of one texel per proxy triangle, baked every iteration from
   the current albedo by averaging the texels nearest to four points of the triangle
   (:func:`build_voxels`, :func:`bake_proxy`). A cell's update renders its own faces at
   full resolution with the proxies of all the others.

Everything lands in a work folder (meshes as PLY for Mitsuba, bake indices and the plan as
``.npz``), which is how a cell's task on another machine reads its geometry: the folder must
be on a path every worker sees (docs/solve.md, "Voxels on Dask").

Public objects
--------------
- :class:`MeshArrays`, :func:`read_mesh`, :func:`write_ply`
- :func:`rasterize_uv`, :func:`texel_charts`, :func:`split_cells`
- :class:`VoxelPlan`, :func:`plan_voxels`, :func:`build_voxels` (:func:`build_cell` per cell, on Dask
  when given a client), :func:`load_plan`
- :func:`bake_proxy`, :func:`auto_voxel_count`, :func:`mesh_triangles`
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scene.texel import uv_charts  # the atlas's islands, shared with scene build's repack
from solve.scene import SceneError

#: the automatic voxel count: one cell (the monolithic solve) up to this many triangles …
AUTO_TRIANGLES_PER_CELL = 1_000_000
#: … and this many texels (a 4096² atlas)
AUTO_TEXELS_PER_CELL = 4096 * 4096
#: proxies keep this fraction of a cell's triangles
PROXY_RATIO = 0.1
#: a proxy never has fewer triangles than this (small cells stay recognisable)
PROXY_MIN_FACES = 64
#: … and keeps more (doubling) until its triangles lie within this fraction of the cell's
#: diagonal of the surface (95th percentile): a proxy casts the sun's shadows and occludes,
#: so a coarse one moves shadow edges onto texels the geometry pass calls lit
PROXY_TOLERANCE = 0.002
PLAN_VERSION = 2
#: atlas rows rasterised at once (:func:`atlas_charts`) and the rows either side a gutter
#: texel looks for its chart in
BAND_ROWS = 1024
BAND_MARGIN = 16
#: texels around a chart's rectangle in its cell's texture page (a bilinear lookup reads one)
PAGE_MARGIN = 1


@dataclass(frozen=True)
class MeshArrays:
    """A triangle mesh as arrays: vertices (N, 3), faces (M, 3) int64, uvs (N, 2) in the file's
    convention (v up), normals (N, 3) or None."""

    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    normals: np.ndarray | None


def read_mesh(path: str | os.PathLike) -> MeshArrays:
    """Read the solver's mesh (PLY or OBJ with UVs) without reordering anything (trimesh)."""
    import trimesh

    p = Path(path)
    try:
        m = trimesh.load(str(p), process=False, force="mesh")
    except Exception as exc:  # noqa: BLE001 - trimesh raises many kinds on a bad file
        raise SceneError(f"{p}: cannot read the mesh: {exc}") from None
    uv = getattr(m.visual, "uv", None)
    if uv is None or len(uv) != len(m.vertices):
        raise SceneError(f"{p}: the mesh has no per-vertex UVs (the voxel split needs the atlas)")
    normals = np.asarray(m.vertex_normals, dtype=np.float64) if _has_normals(p) else None
    return MeshArrays(np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64),
                      np.asarray(uv, dtype=np.float64), normals)


def _has_normals(p: Path) -> bool:
    """Whether the file stores vertex normals (else Mitsuba computes them, as for the cells)."""
    with open(p, "rb") as fh:
        if p.suffix.lower() == ".ply":
            return b"property float nx" in fh.read(4096).split(b"end_header")[0]
        return any(line.startswith(b"vn ") for line in fh)


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray,
              normals: np.ndarray | None = None) -> Path:
    """Binary little-endian PLY (x y z [nx ny nz] u v float32, int faces), written atomically."""
    from rigs.atomic import atomic_write_bytes

    props = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else []) + ["u", "v"]
    header = ["ply", "format binary_little_endian 1.0", "comment unlight solve.voxels",
              f"element vertex {len(vertices)}"]
    header += [f"property float {p}" for p in props]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    cols = [vertices] + ([normals] if normals is not None else []) + [uvs]
    vdata = np.concatenate(cols, axis=1).astype("<f4")
    ft = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
    fdata = np.empty(len(faces), ft)
    fdata["n"] = 3
    fdata["i"] = faces
    atomic_write_bytes(path, ("\n".join(header) + "\n").encode("ascii") + vdata.tobytes() + fdata.tobytes())
    return path


def _texel_triangles(uvs: np.ndarray, faces: np.ndarray, width: int, height: int) -> np.ndarray:
    """(M, 3, 2) the faces' corners in texel-centre coordinates (column, row)."""
    px = np.stack([uvs[:, 0] * width - 0.5, (1.0 - uvs[:, 1]) * height - 0.5], axis=1)
    return px[faces]


def rasterize_uv(uvs: np.ndarray, faces: np.ndarray, width: int, height: int,
                 rows: tuple[int, int] | None = None, *, with_bary: bool = True,
                 T: np.ndarray | None = None, select: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray | None]:
    """Which face covers each texel centre of a ``width`` × ``height`` atlas.

    Texel (i, j) has its centre at file uv ((j+0.5)/W, 1 − (i+0.5)/H) (docs/conventions.md,
    "Textures"). Returns ``tri`` (H·W,) int64 (−1: no face) and ``bary`` (H·W, 3) (None
    without ``with_bary``). ``rows`` = (r0, r1) rasterises only those atlas rows (the arrays
    are then (r1 − r0)·W long): a 16k² atlas is done in bands. ``T`` (:func:`_texel_triangles`)
    and ``select`` (the faces that may touch the rows) save recomputing them per band.
    """
    r0, r1 = rows if rows is not None else (0, height)
    if T is None:
        T = _texel_triangles(uvs, faces, width, height)
    ids = np.arange(len(T)) if select is None else np.asarray(select, dtype=np.int64)
    Ts = T[ids]
    n_rows = r1 - r0
    tri = np.full(width * n_rows, -1, np.int64)
    bary = np.zeros((width * n_rows, 3)) if with_bary else None
    lo = np.ceil(Ts.min(axis=1)).astype(np.int64)
    hi = np.floor(Ts.max(axis=1)).astype(np.int64)
    lo = np.stack([np.clip(lo[:, 0], 0, width - 1), np.clip(lo[:, 1], r0, r1 - 1)], axis=1)
    hi = np.stack([np.clip(hi[:, 0], -1, width - 1), np.clip(hi[:, 1], r0 - 1, r1 - 1)], axis=1)
    ext = np.maximum(hi - lo + 1, 0)
    n_cand = ext[:, 0] * ext[:, 1]
    order = np.flatnonzero(n_cand > 0)
    budget = 4_000_000
    start = 0
    csum = np.cumsum(n_cand[order])
    while start < len(order):
        base = csum[start - 1] if start else 0
        stop = int(np.searchsorted(csum, base + budget, side="right"))
        stop = max(stop, start + 1)
        sel = order[start:stop]
        start = stop
        cnt = n_cand[sel]
        f = np.repeat(sel, cnt)
        k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        w = ext[f, 0]
        col = lo[f, 0] + k % w
        row = lo[f, 1] + k // w
        a, b, c = Ts[f, 0], Ts[f, 1], Ts[f, 2]
        den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
        okd = np.abs(den) > 1e-12
        den = np.where(okd, den, 1.0)
        w0 = ((b[:, 1] - c[:, 1]) * (col - c[:, 0]) + (c[:, 0] - b[:, 0]) * (row - c[:, 1])) / den
        w1 = ((c[:, 1] - a[:, 1]) * (col - c[:, 0]) + (a[:, 0] - c[:, 0]) * (row - c[:, 1])) / den
        w2 = 1.0 - w0 - w1
        ins = okd & (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        t = (row[ins] - r0) * width + col[ins]
        tri[t] = ids[f[ins]]
        if bary is not None:
            bary[t] = np.stack([w0[ins], w1[ins], w2[ins]], axis=1)
    return tri, bary


def texel_charts(tri: np.ndarray, face_chart: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H·W,) chart of every texel: the covering face's chart, else the nearest covered texel's."""
    from scipy.ndimage import distance_transform_edt

    lab = np.where(tri >= 0, face_chart[np.maximum(tri, 0)], -1).reshape(height, width)
    if not (lab >= 0).any():
        raise SceneError("the mesh's UVs cover no texel centre of the atlas")
    _, (ii, jj) = distance_transform_edt(lab < 0, return_indices=True)
    return lab[ii, jj].ravel()


def atlas_charts(uvs: np.ndarray, faces: np.ndarray, face_chart: np.ndarray, width: int, height: int, *,
                 band: int | None = None, margin: int | None = None) -> np.ndarray:
    """(H·W,) int32 chart of every texel (:func:`texel_charts`), the atlas rasterised in bands of
    ``band`` rows so that memory is bounded by a band, not the atlas (a 16k² atlas: 268 M texels).

    A gutter texel takes the chart of the nearest covered texel within its band and ``margin``
    rows either side (a texture lookup only reads texels next to a triangle; one band is
    exactly :func:`texel_charts`); a band with no covered texel at all is given chart 0.
    """
    from scipy.ndimage import distance_transform_edt

    band = BAND_ROWS if band is None else int(band)
    margin = BAND_MARGIN if margin is None else int(margin)
    T = _texel_triangles(uvs, faces, width, height)
    rmin, rmax = T[:, :, 1].min(axis=1), T[:, :, 1].max(axis=1)
    out = np.zeros(width * height, np.int32)
    covered = False
    for r0 in range(0, height, band):
        r1 = min(height, r0 + band)
        a0, a1 = max(0, r0 - margin), min(height, r1 + margin)
        sel = np.flatnonzero((rmax >= a0 - 1) & (rmin <= a1))
        tri, _ = rasterize_uv(uvs, faces, width, height, (a0, a1), with_bary=False, T=T, select=sel)
        lab = np.where(tri >= 0, face_chart[np.maximum(tri, 0)], -1).astype(np.int32).reshape(a1 - a0, width)
        del tri
        if (lab >= 0).any():
            covered = True
            if (lab < 0).any():
                _, (ii, jj) = distance_transform_edt(lab < 0, return_indices=True)
                lab = lab[ii, jj]
                del ii, jj
        else:
            lab[:] = 0
        out[r0 * width:r1 * width] = lab[r0 - a0:r1 - a0].ravel()
    if not covered:
        raise SceneError("the mesh's UVs cover no texel centre of the atlas")
    return out


def split_cells(centroids: np.ndarray, cost: np.ndarray, k: int) -> np.ndarray:
    """(C,) cell of each chart: recursive cost-balanced bisection along the longest axis.

    ``k`` cells are asked for; fewer come out only when there are fewer charts. A chart heavier
    than a whole cell's share becomes a cell of its own (charts are never cut).
    """
    n = len(centroids)
    out = np.zeros(n, dtype=np.int64)
    k = max(1, min(int(k), n))
    next_id = [0]

    def rec(ids: np.ndarray, kk: int) -> None:
        if kk <= 1 or len(ids) <= 1:
            out[ids] = next_id[0]
            next_id[0] += 1
            return
        c = centroids[ids]
        axis = int(np.argmax(c.max(axis=0) - c.min(axis=0)))
        order = ids[np.argsort(c[:, axis], kind="stable")]
        k_left = kk // 2
        cs = np.cumsum(cost[order])
        target = cs[-1] * k_left / kk
        cut = int(np.searchsorted(cs, target, side="left"))
        # the cut nearest the target, never leaving a side empty
        if cut < len(order) - 1 and abs(cs[cut] - target) < abs((cs[cut - 1] if cut else 0) - target):
            cut += 1
        cut = min(max(cut, 1), len(order) - 1)
        rec(order[:cut], k_left)
        rec(order[cut:], kk - k_left)

    rec(np.arange(n), k)
    return out


def mesh_triangles(path: str | os.PathLike) -> int:
    """The number of faces of a PLY (its header) or OBJ (its ``f`` lines), without loading it."""
    p = Path(path)
    if p.suffix.lower() == ".ply":
        with open(p, "rb") as fh:
            head = fh.read(65536).split(b"end_header")[0]
        for line in head.splitlines():
            parts = line.split()
            if len(parts) == 3 and parts[0] == b"element" and parts[1] == b"face":
                return int(parts[2])
        raise SceneError(f"{p}: no 'element face' in the PLY header")
    n = 0
    with open(p, "rb") as fh:
        for line in fh:
            if line.startswith(b"f "):
                n += max(1, len(line.split()) - 3)
    return n


def auto_voxel_count(n_triangles: int, n_texels: int) -> int:
    """The automatic cell count: 1 (the monolithic solve) for meshes up to
    :data:`AUTO_TRIANGLES_PER_CELL` triangles and :data:`AUTO_TEXELS_PER_CELL` texels, else
    enough cells that each holds at most that many of both."""
    return max(1, math.ceil(n_triangles / AUTO_TRIANGLES_PER_CELL), math.ceil(n_texels / AUTO_TEXELS_PER_CELL))


@dataclass
class VoxelPlan:
    """The subdivision of one mesh (written to ``plan.npz`` in the work folder).

    n_cells : number of cells K
    face_cell : (M,) cell of each face
    texel_cell : (H·W,) cell owning each texel
    face_chart : (M,) chart of each face
    cell_faces, cell_texels : (K,) counts; cell_proxy_faces : (K,) proxy triangles
    bounds : (K, 2, 3) axis-aligned box of each cell's faces
    texture : (W, H)
    workdir : the folder with ``cell_XXX.ply`` (page uvs), ``cell_XXX_page.npy``, ``proxy_XXX.ply``,
        ``proxy_XXX_bake.npy``
    pages : (K, 2) size (Wp, Hp) of each cell's texture page
    """

    n_cells: int
    face_cell: np.ndarray
    texel_cell: np.ndarray
    face_chart: np.ndarray
    cell_faces: np.ndarray
    cell_texels: np.ndarray
    cell_proxy_faces: np.ndarray
    bounds: np.ndarray
    texture: tuple[int, int]
    workdir: Path
    pages: np.ndarray  # (K, 2) (Wp, Hp) of each cell's texture page

    def page_rects(self, c: int) -> np.ndarray:
        """(n, 6) x0 y0 w h X0 Y0: cell c's chart rectangles in the atlas and in its page."""
        return np.load(self.workdir / f"cell_{c:03d}_page.npy")

    def cell_mesh(self, c: int) -> Path:
        return self.workdir / f"cell_{c:03d}.ply"

    def proxy_mesh(self, c: int) -> Path:
        return self.workdir / f"proxy_{c:03d}.ply"

    def proxy_bake(self, c: int) -> Path:
        return self.workdir / f"proxy_{c:03d}_bake.npy"

    def summary(self) -> dict:
        return {"cells": int(self.n_cells), "charts": int(self.face_chart.max() + 1),
                "faces": self.cell_faces.tolist(), "texels": self.cell_texels.tolist(),
                "proxy_faces": self.cell_proxy_faces.tolist(),
                "page_texels": [int(w) * int(h) for w, h in self.pages]}


def plan_voxels(mesh: MeshArrays, texture: tuple[int, int], k: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Charts, texel owners and cells: (face_chart, face_cell, texel_cell int32)."""
    W, H = texture
    _, face_chart = uv_charts(mesh.faces, len(mesh.vertices))
    tchart = atlas_charts(mesh.uvs, mesh.faces, face_chart, W, H)
    n_ch = int(face_chart.max()) + 1
    v = mesh.vertices[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    cen = v.mean(axis=1)
    del v
    aw = np.bincount(face_chart, weights=area, minlength=n_ch)
    wts = np.where(aw[face_chart] > 0, area, 1.0)
    cent = np.stack([np.bincount(face_chart, weights=cen[:, d] * wts, minlength=n_ch) for d in range(3)], axis=1)
    cent /= np.maximum(np.bincount(face_chart, weights=wts, minlength=n_ch), 1e-300)[:, None]
    n_f = np.bincount(face_chart, minlength=n_ch).astype(np.float64)
    n_t = np.bincount(tchart, minlength=n_ch).astype(np.float64)
    cost = n_f / n_f.sum() + n_t / max(n_t.sum(), 1.0)
    chart_cell = split_cells(cent, cost, k).astype(np.int32)
    _read_owners(mesh, face_chart, tchart, chart_cell, W, H)
    for a in range(0, len(tchart), 1 << 24):  # in place, in chunks: no second atlas-sized array
        tchart[a:a + (1 << 24)] = chart_cell[tchart[a:a + (1 << 24)]]
    return face_chart, chart_cell[face_chart].astype(np.int64), tchart


def _read_owners(mesh: MeshArrays, face_chart: np.ndarray, tchart: np.ndarray, chart_cell: np.ndarray,
                 W: int, H: int) -> None:
    """Make every texel's owner a chart (and cell) whose triangles read it.

    A texel-centre raster leaves two kinds of texels that another cell's triangles read with a
    ``nearest`` lookup: gutter texels given to the nearest covered texel's chart, and the
    texels under charts too small to cover any texel centre. A cell's update takes such a
    texel's irradiance from its own render, where the reading triangles are only a coarse
    proxy, so the texel drifts (on the temple at 16² texels, +3–4 % per cell). Here (the
    lookups at four points of every triangle):

    1. a texel its owner chart never reads goes to the chart that reads it most;
    2. a chart most of whose reads land on texels of another cell moves to that cell.

    ``tchart`` (texel → chart) and ``chart_cell`` (chart → cell) are changed in place.
    """
    bw = np.array([[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])
    n_ch = len(chart_cell)
    reads_t = []
    for a in range(0, len(mesh.faces), 1 << 21):  # in chunks of faces
        f = mesh.faces[a:a + (1 << 21)]
        uv = np.einsum("sk,fkd->fsd", bw, mesh.uvs[f])
        col = np.clip(np.floor(uv[..., 0] * W).astype(np.int64), 0, W - 1)
        row = np.clip(np.floor((1.0 - uv[..., 1]) * H).astype(np.int64), 0, H - 1)
        reads_t.append((row * W + col).ravel())
    rt = np.concatenate(reads_t)
    rc = np.repeat(face_chart, 4)
    key, cnt = np.unique(rt * n_ch + rc, return_counts=True)
    kt, kc = key // n_ch, key % n_ch
    own = tchart[kt]
    owner_reads = np.zeros(len(key), dtype=bool)
    owner_reads[kc == own] = True
    # 1. texels whose owner never reads them: to the chart that reads them most
    t_first = np.ones(len(kt), dtype=bool)
    t_first[1:] = kt[1:] != kt[:-1]
    grp = np.cumsum(t_first) - 1
    read_by_owner = np.bincount(grp, weights=owner_reads, minlength=int(grp[-1]) + 1) > 0 if len(grp) else []
    order = np.lexsort((-cnt, grp))
    best = np.zeros(int(grp[-1]) + 1 if len(grp) else 0, dtype=np.int64)
    g_sorted = grp[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = g_sorted[1:] != g_sorted[:-1]
    best[g_sorted[first]] = kc[order][first]
    tex_of_grp = kt[t_first]
    move = ~np.asarray(read_by_owner, dtype=bool)
    tchart[tex_of_grp[move]] = best[move]
    # 2. charts whose reads land mostly on another cell's texels move there
    own_cell = chart_cell[tchart[kt]]
    mine = own_cell == chart_cell[kc]
    total = np.bincount(kc, weights=cnt, minlength=n_ch)
    inside = np.bincount(kc, weights=cnt * mine, minlength=n_ch)
    orphan = np.flatnonzero(inside < 0.5 * total)
    if len(orphan):
        sel = np.isin(kc, orphan) & ~mine
        k2 = kc[sel] * (int(chart_cell.max()) + 1) + own_cell[sel]
        u2, w2 = np.unique(k2, return_inverse=True)
        votes = np.bincount(w2, weights=cnt[sel])
        oc, cc = u2 // (int(chart_cell.max()) + 1), u2 % (int(chart_cell.max()) + 1)
        o = np.lexsort((-votes, oc))
        f2 = np.ones(len(o), dtype=bool)
        f2[1:] = oc[o][1:] != oc[o][:-1]
        chart_cell[oc[o][f2]] = cc[o][f2]


def chart_rects(uvs: np.ndarray, faces: np.ndarray, face_chart: np.ndarray, width: int, height: int,
                margin: int = PAGE_MARGIN) -> tuple[np.ndarray, np.ndarray]:
    """The atlas rectangle of every chart of ``faces``: (charts (n,), rects (n, 4) x0 y0 w h in
    texels, with ``margin`` texels around the chart's uv extent, clipped to the atlas)."""
    cx = uvs[faces, 0] * width  # (M, 3) texel units (texel j spans [j, j + 1))
    cy = (1.0 - uvs[faces, 1]) * height
    charts, inv = np.unique(face_chart, return_inverse=True)
    n = len(charts)
    xmin = np.full(n, np.inf)
    ymin = np.full(n, np.inf)
    xmax = np.full(n, -np.inf)
    ymax = np.full(n, -np.inf)
    np.minimum.at(xmin, inv, cx.min(axis=1))
    np.minimum.at(ymin, inv, cy.min(axis=1))
    np.maximum.at(xmax, inv, cx.max(axis=1))
    np.maximum.at(ymax, inv, cy.max(axis=1))
    x0 = np.clip(np.floor(xmin).astype(np.int64) - margin, 0, width - 1)
    y0 = np.clip(np.floor(ymin).astype(np.int64) - margin, 0, height - 1)
    x1 = np.clip(np.floor(xmax).astype(np.int64) + 1 + margin, 1, width)
    y1 = np.clip(np.floor(ymax).astype(np.int64) + 1 + margin, 1, height)
    return charts, np.stack([x0, y0, np.maximum(x1 - x0, 1), np.maximum(y1 - y0, 1)], axis=1)


def pack_rects(sizes: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """Shelf packing of (n, 2) rectangle sizes (w, h), tallest first: their (n, 2) offsets
    (X0, Y0) in a page of (Wp, Hp) texels, about square."""
    w, h = sizes[:, 0].astype(np.int64), sizes[:, 1].astype(np.int64)
    area = float(np.sum(w * h))
    wp = int(max(int(w.max()), math.ceil(math.sqrt(area) * 1.05)))
    off = np.zeros((len(w), 2), np.int64)
    x = y = shelf = 0
    for i in np.argsort(-h, kind="stable"):
        if x + w[i] > wp:
            y += shelf
            x = shelf = 0
        off[i] = x, y
        x += int(w[i])
        shelf = max(shelf, int(h[i]))
    return off, (wp, int(y + shelf))


def cell_page(albedo: np.ndarray, rects: np.ndarray, size: tuple[int, int], out: np.ndarray | None = None
              ) -> np.ndarray:
    """A cell's texture page (Hp, Wp, 3) float32 from the atlas ``albedo`` (H, W, 3): every
    chart rectangle of ``rects`` (n, 6: x0 y0 w h X0 Y0) copied to its place in the page
    (into ``out`` when given, e.g. a memory-mapped file; texels outside every rectangle 0.5)."""
    wp, hp = size
    if out is None:
        out = np.empty((hp, wp, 3), np.float32)
    for a in range(0, hp, 1024):  # in bands: a memory-mapped page is written a band at a time
        out[a:a + 1024] = 0.5
    for x0, y0, w, h, X0, Y0 in rects:
        out[Y0:Y0 + h, X0:X0 + w] = albedo[y0:y0 + h, x0:x0 + w]
    return out


def _submesh(mesh: MeshArrays, faces_sel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    f = mesh.faces[faces_sel]
    used, inv = np.unique(f.ravel(), return_inverse=True)
    n = mesh.normals[used] if mesh.normals is not None else None
    return mesh.vertices[used], inv.reshape(-1, 3), mesh.uvs[used], n


def _surface_error(V: np.ndarray, F: np.ndarray, tree, samples: int = 4) -> float:
    """95th percentile distance of points on the triangles (V, F) to the surface samples in ``tree``."""
    bw = np.array([[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])
    pts = np.einsum("sk,fkd->fsd", bw[:samples], V[F]).reshape(-1, 3)
    d, _ = tree.query(pts)
    return float(np.percentile(d, 95))


def _proxy(vertices: np.ndarray, faces: np.ndarray, ratio: float,
           tolerance: float = PROXY_TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """Weld by position, then quadric decimation (fast-simplification) to ``ratio`` of the
    triangles, or more until the proxy lies within ``tolerance`` × the diagonal of the surface."""
    from scipy.spatial import cKDTree

    V, F = _weld(vertices, faces)
    target = max(PROXY_MIN_FACES, int(round(len(F) * ratio)))
    if target >= len(F):
        return V, F
    # dense samples of the original surface (area-weighted, deterministic)
    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n_s = int(min(400_000, max(20 * len(F), 20_000)))
    rng = np.random.default_rng(0)
    f = rng.choice(len(F), n_s, p=area / area.sum()) if area.sum() > 0 else rng.integers(0, len(F), n_s)
    r = rng.random((n_s, 2))
    r = np.where(r.sum(1, keepdims=True) > 1, 1 - r, r)
    pts = tri[f, 0] + r[:, :1] * (tri[f, 1] - tri[f, 0]) + r[:, 1:] * (tri[f, 2] - tri[f, 0])
    # unbalanced, uncompacted trees build faster and answer the same nearest neighbours
    tree = cKDTree(np.concatenate([pts, V]), balanced_tree=False, compact_nodes=False)
    tol = tolerance * float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    while target < len(F):
        PV, PF = _decimate(V, F, target)
        if len(PF) and _surface_error(PV, PF, tree) <= tol:
            return PV, PF
        target *= 2
    return V, F


def _weld(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices at the same position (chart seams), drop degenerate faces."""
    scale = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0))) or 1.0
    key = np.round(vertices / (scale * 1e-7)).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    V = vertices[first]
    F = inv.reshape(-1)[faces]
    return V, F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]


def _decimate(V: np.ndarray, F: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    import fast_simplification

    Vs, Fs = fast_simplification.simplify(V.astype(np.float64), F.astype(np.int32), target_count=target)
    return np.asarray(Vs, dtype=np.float64), np.asarray(Fs, dtype=np.int64)


def _vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals of a mesh (what Mitsuba computes for a mesh without normals)."""
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    vn = np.zeros_like(V)
    for k in range(3):
        np.add.at(vn, F[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)


def _transfer_normals(PV: np.ndarray, PF: np.ndarray, V: np.ndarray, F: np.ndarray,
                      N: np.ndarray | None) -> np.ndarray:
    """Per-corner shading normals of the proxy: the normal of the nearest original vertex on
    the same side of a crease (normal within 60° of the proxy face's), else the face normal.

    The shading normals change how much light a diffuse surface sends on (the cosine), so a
    flat-shaded proxy of a fluted column would light its neighbours differently."""
    from scipy.spatial import cKDTree

    on = N if N is not None else _vertex_normals(V, F)
    fn = np.cross(PV[PF[:, 1]] - PV[PF[:, 0]], PV[PF[:, 2]] - PV[PF[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    corners = PV[PF].reshape(-1, 3)
    fnc = np.repeat(fn, 3, axis=0)
    kq = min(8, len(V))
    _, nn = cKDTree(V, balanced_tree=False, compact_nodes=False).query(corners, k=kq)
    nn = nn.reshape(len(corners), kq)
    dots = np.einsum("nkd,nd->nk", on[nn], fnc)
    good = dots > 0.5
    first = np.argmax(good, axis=1)
    pick = on[nn[np.arange(len(corners)), first]]
    return np.where(good.any(axis=1)[:, None], pick, fnc)


def proxy_atlas(n_faces: int) -> tuple[int, int]:
    """(W, H) of a proxy's coarse texture: one texel per triangle, near square, ≥ 2×2."""
    w = max(2, math.ceil(math.sqrt(n_faces)))
    return w, max(2, math.ceil(n_faces / w))


def build_voxels(mesh_path: str | os.PathLike, texture: tuple[int, int], k: int, workdir: str | os.PathLike,
                 *, proxy_ratio: float = PROXY_RATIO, client=None) -> VoxelPlan:
    """Split the mesh into ``k`` cells and write every cell's mesh, texture-page layout and proxy
    into ``workdir``.

    A cell's mesh (``cell_XXX.ply``) carries *page* uvs: each of its charts' atlas rectangle
    (:func:`chart_rects`) is moved by whole texels to its place in the cell's own texture page
    (:func:`pack_rects`; layout in ``cell_XXX_page.npy``, rows x0 y0 w h X0 Y0), so a cell's
    render needs only its page (:func:`cell_page`), not the atlas, and a ``nearest`` lookup
    reads exactly the texel it read in the atlas. Returns the :class:`VoxelPlan` (also written
    to the folder: ``plan.npz`` and the memory-mapped ``texel_cell.npy``, ``face_cell.npy``,
    ``face_chart.npy``).

    ``client`` (a ``distributed.Client``): the cells' meshes, pages and proxies (the per-cell
    part, most of the plan's time) are built as Dask tasks on its workers, each from its cell's
    arrays (:func:`build_cell`; the result is the same as here, one cell after the other).
    """
    wd = Path(workdir)
    wd.mkdir(parents=True, exist_ok=True)
    mesh = read_mesh(mesh_path)
    W, H = texture
    face_chart, face_cell, texel_cell = plan_voxels(mesh, texture, k)
    K = int(face_cell.max()) + 1
    cell_faces = np.bincount(face_cell, minlength=K)
    cell_texels = np.bincount(texel_cell, minlength=K)
    proxy_faces = np.zeros(K, dtype=np.int64)
    bounds = np.zeros((K, 2, 3))
    pages = np.zeros((K, 2), np.int64)
    order = np.argsort(face_cell, kind="stable")
    starts = np.searchsorted(face_cell[order], np.arange(K + 1))

    def args(c: int) -> tuple:
        sel = order[starts[c]:starts[c + 1]]  # the cell's faces, in mesh order
        return (str(wd), c, *_submesh(mesh, sel), face_chart[sel], (W, H), proxy_ratio)

    if client is None:
        done = [build_cell(*args(c)) for c in range(K)]
    else:
        from calibrate.cluster import as_completed

        futs = [client.submit(build_cell, *args(c), pure=False, retries=2,
                              key=f"unlight-plan-cell-{c}-{os.urandom(4).hex()}") for c in range(K)]
        done = [r for _, r in as_completed(futs, "plan: cells' meshes and proxies", show=False)]
    for c, box, page, n_proxy in done:
        bounds[c], pages[c], proxy_faces[c] = box, page, n_proxy
    plan = VoxelPlan(K, face_cell, texel_cell, face_chart, cell_faces, cell_texels, proxy_faces, bounds,
                     (W, H), wd, pages)
    _save_plan(plan)
    return plan


def build_cell(workdir: str, c: int, V: np.ndarray, F: np.ndarray, U: np.ndarray, N: np.ndarray | None,
               fch: np.ndarray, texture: tuple[int, int], proxy_ratio: float = PROXY_RATIO
               ) -> tuple[int, np.ndarray, tuple[int, int], int]:
    """One cell of :func:`build_voxels` from its faces' arrays (vertices V, faces F, atlas uvs U,
    normals N or None, the faces' charts ``fch``): writes ``cell_XXX.ply`` (page uvs),
    ``cell_XXX_page.npy``, ``proxy_XXX.ply`` and ``proxy_XXX_bake.npy`` into ``workdir``.
    Returns (c, bounds (2, 3), page size (Wp, Hp), proxy triangles)."""
    from scipy.spatial import cKDTree

    wd = Path(workdir)
    W, H = texture
    bw = np.array([[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])
    box = np.stack([V.min(axis=0), V.max(axis=0)])
    # the texture page: the cell's chart rectangles, packed
    charts, rects = chart_rects(U, F, fch, W, H)
    off, (wp, hp) = pack_rects(rects[:, 2:])
    np.save(wd / f"cell_{c:03d}_page.npy", np.concatenate([rects, off], axis=1).astype(np.int64))
    vchart = np.empty(len(V), np.int64)
    vchart[F.ravel()] = np.repeat(np.searchsorted(charts, fch), 3)
    shift = off[vchart] - rects[vchart, :2]  # whole texels: (ΔX, ΔY)
    PU = np.stack([(U[:, 0] * W + shift[:, 0]) / wp, 1.0 - ((1.0 - U[:, 1]) * H + shift[:, 1]) / hp], axis=1)
    write_ply(wd / f"cell_{c:03d}.ply", V, F, PU, N)
    PV, PF = _proxy(V, F, proxy_ratio)
    pw, ph = proxy_atlas(len(PF))
    # unshared corners, all three at the triangle's own texel centre (nearest lookup)
    idx = np.arange(len(PF))
    u = (idx % pw + 0.5) / pw
    v = 1.0 - (idx // pw + 0.5) / ph
    verts = PV[PF].reshape(-1, 3)
    uv = np.repeat(np.stack([u, v], axis=1), 3, axis=0)
    normals = _transfer_normals(PV, PF, V, F, N)
    write_ply(wd / f"proxy_{c:03d}.ply", verts, np.arange(3 * len(PF)).reshape(-1, 3), uv, normals)
    # bake: at 4 points of each proxy triangle, the atlas texel at the uv centroid of the
    # nearest of the cell's triangles (by centroid)
    fuv = U[F].mean(axis=1)
    col = np.clip(np.floor(fuv[:, 0] * W).astype(np.int64), 0, W - 1)
    row = np.clip(np.floor((1.0 - fuv[:, 1]) * H).astype(np.int64), 0, H - 1)
    samples = np.einsum("sk,fkd->fsd", bw, PV[PF]).reshape(-1, 3)
    _, nn = cKDTree(V[F].mean(axis=1), balanced_tree=False, compact_nodes=False).query(samples)
    gather = (row * W + col)[nn].reshape(len(PF), 4)
    np.save(wd / f"proxy_{c:03d}_bake.npy", gather.astype(np.int64))
    return c, box, (int(wp), int(hp)), int(len(PF))


def _save_plan(plan: VoxelPlan) -> None:
    import io

    from rigs.atomic import atomic_write_bytes

    for name in ("face_cell", "texel_cell", "face_chart"):
        buf = io.BytesIO()
        np.save(buf, np.asarray(getattr(plan, name)))
        atomic_write_bytes(plan.workdir / f"{name}.npy", buf.getvalue())
    buf = io.BytesIO()
    np.savez(buf, cell_faces=plan.cell_faces, cell_texels=plan.cell_texels, cell_proxy_faces=plan.cell_proxy_faces,
             bounds=plan.bounds, pages=plan.pages,
             meta=np.array(json.dumps({"version": PLAN_VERSION, "n_cells": plan.n_cells,
                                       "texture": list(plan.texture)})))
    atomic_write_bytes(plan.workdir / "plan.npz", buf.getvalue())


def load_plan(workdir: str | os.PathLike) -> VoxelPlan:
    """Read the plan written by :func:`build_voxels`; the per-face and per-texel arrays are
    memory-mapped (a worker reads only the counts and page sizes)."""
    wd = Path(workdir)
    p = wd / "plan.npz"
    if not p.is_file():
        raise SceneError(f"{p}: no voxel plan (is the work folder on a path this worker sees?)")
    with np.load(p) as z:
        meta = json.loads(str(z["meta"]))
        if meta.get("version") != PLAN_VERSION:
            raise SceneError(f"{p}: voxel plan version {meta.get('version')}, expected {PLAN_VERSION}")
        big = {n: np.load(wd / f"{n}.npy", mmap_mode="r") for n in ("face_cell", "texel_cell", "face_chart")}
        return VoxelPlan(int(meta["n_cells"]), big["face_cell"], big["texel_cell"], big["face_chart"],
                         z["cell_faces"], z["cell_texels"], z["cell_proxy_faces"], z["bounds"],
                         tuple(meta["texture"]), wd, z["pages"])


def bake_proxy(albedo_flat: np.ndarray, gather: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A proxy's coarse texture (H, W, 3) float32 from the current albedo (texels, 3): each
    proxy triangle's texel is the mean of the albedo at its gather texels."""
    pw, ph = size
    out = np.full((pw * ph, 3), 0.5, dtype=np.float32)
    ok = gather[:, 0] >= 0
    if ok.any():
        out[: len(gather)][ok] = albedo_flat[gather[ok]].mean(axis=1)
    return out.reshape(ph, pw, 3)
