"""Texel size per chart: repack a mesh's existing UV charts for the solve's texture.

A mesh's atlas is made for one texture size; the solve may use another. The demo's temple
atlas keeps 4-texel gutters at 1024², so at the quick demo's 128² a gutter is half a texel
and 9 % of the seen texels hold two charts (two surfaces metres apart, under different
light; their median albedo error is 12 %, p90 56 %, docs/scene.md "Texel size per chart").
:func:`repack` keeps the faces and each chart's shape (the UV islands: faces joined through
shared vertices) and packs the charts again with xatlas (``Atlas.add_uv_mesh``) into the
solve's ``size`` × ``size`` texture with ``padding_px`` empty texels between charts *at that
size*. Each chart's texel density is

- ``"keep"``: the density the mesh's UVs give it, relative to the others (the ground keeps
  its coarser texels), or
- ``"footprint"``: from the photos (:func:`chart_footprints`): a chart's texels per metre
  ∝ √(its pixels per m² in its best view), so every chart's texel spans about the same number
  of pixels of the photo that sees it best.

The absolute scale is the largest at which all charts fit one atlas (bisection on xatlas's
``texels_per_unit``). The result is a new :class:`scene.mesh.Mesh`: the same faces in the same
order, vertices split where xatlas needs it, new UVs (v up, docs/conventions.md).

The footprint is geometric: per face and camera, the face's projected area in pixels over its
surface area, for faces in front of the camera, inside the image and facing it; occlusion is
not tested (a face behind a column counts as seen). A chart's pixel density is the
area-weighted median over its faces of the best camera's.

Public objects
--------------
- :func:`uv_charts`, :func:`chart_footprints`, :func:`repack` → (Mesh, :class:`RepackReport`)
- :class:`TexelError`, :data:`DENSITIES`

References
----------
Young, J. xatlas: mesh parameterization / UV unwrapping library. https://github.com/jpcy/xatlas
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from scene.mesh import Mesh, MeshError

#: how :func:`repack` sets each chart's texel density
DENSITIES = ("keep", "footprint")
#: "footprint": a chart whose own texels per metre are at least this × the mesh's median
#: chart's keeps that ratio (deliberate detail such as a colour target is never coarsened)
FINE_CHART = 3.0


class TexelError(MeshError):
    """The charts cannot be repacked: no UVs, a bad size or density, xatlas failing."""


@dataclass
class RepackReport:
    """What :func:`repack` made.

    size : the texture side; charts : UV islands; density : "keep" or "footprint";
    padding_px : empty texels between charts at ``size``; utilisation : share of the atlas's
    texels a chart covers (xatlas's measure); texel_m : the texel edge on the surface in metres
    per part name (or chart index), area-weighted median over its faces; pixels_per_texel :
    the best view's pixels per texel, per part, median over its charts (footprint only).
    """

    size: int
    charts: int
    density: str
    padding_px: int
    utilisation: float
    texel_m: dict
    pixels_per_texel: dict | None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def uv_charts(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """(number of charts, (M,) chart of each face): faces joined through shared vertices.

    A PLY/OBJ atlas splits the vertices along chart seams, so an island of faces sharing
    vertices is one chart."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    F = np.asarray(faces, np.int64)
    M = len(F)
    # int8 data: only the structure matters (a 10 M-triangle mesh: 30 MB, not 240)
    g = sp.coo_matrix((np.ones(F.size, np.int8), (np.repeat(np.arange(M), 3), F.ravel())),
                      shape=(M, n_vertices)).tocsr()
    n, lab = connected_components(sp.bmat([[None, g], [g.T, None]]).tocsr(), directed=False)
    face_lab = lab[:M]
    uniq, face_chart = np.unique(face_lab, return_inverse=True)
    return int(len(uniq)), face_chart.astype(np.int64)


def _areas(p: np.ndarray) -> np.ndarray:
    """Triangle areas of (M, 3, 2|3) corner arrays."""
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    if p.shape[2] == 2:
        return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)


def face_pixel_density(vertices: np.ndarray, faces: np.ndarray, cameras) -> np.ndarray:
    """(M, K) pixels per m² of each face in each camera (0 where behind, outside or back-facing).

    Pinhole projection of the corners (the solver's cameras are undistorted); occlusion is not
    tested."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    a3 = np.maximum(_areas(V[F]), 1e-30)
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    cen = tri.mean(axis=1)
    out = np.zeros((len(F), len(cameras)))
    for k, cam in enumerate(cameras):
        px, z = cam.project(V)
        P = px[F]
        front = (z[F] > 1e-6).all(axis=1)
        inside = ((P[..., 0] >= -0.5) & (P[..., 0] <= cam.width - 0.5)
                  & (P[..., 1] >= -0.5) & (P[..., 1] <= cam.height - 0.5)).any(axis=1)
        facing = np.einsum("ij,ij->i", n, np.asarray(cam.position, np.float64) - cen) > 0
        ok = front & inside & facing
        out[ok, k] = _areas(P[ok]) / a3[ok]
    return out


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    if len(x) == 0 or w.sum() <= 0:
        return 0.0
    o = np.argsort(x)
    c = np.cumsum(w[o])
    return float(x[o][np.searchsorted(c, 0.5 * c[-1])])


def chart_footprints(vertices: np.ndarray, faces: np.ndarray, face_chart: np.ndarray, cameras) -> np.ndarray:
    """(n_charts,) pixels per m² of each chart in its best view: over the chart's faces, the
    area-weighted median of the best camera's pixel density (:func:`face_pixel_density`);
    0 for a chart no camera sees."""
    dens = face_pixel_density(vertices, faces, cameras).max(axis=1)
    a3 = _areas(np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)])
    n = int(face_chart.max()) + 1 if len(face_chart) else 0
    out = np.zeros(n)
    order = np.argsort(face_chart, kind="stable")
    bounds = np.searchsorted(face_chart[order], np.arange(n + 1))
    for c in range(n):
        sel = order[bounds[c]:bounds[c + 1]]
        seen = dens[sel] > 0
        out[c] = _weighted_median(dens[sel][seen], a3[sel][seen]) if seen.any() else 0.0
    return out


def _pack(units: np.ndarray, faces: np.ndarray, size: int, padding_px: int, tpu: float, brute: bool = False):
    import xatlas

    at = xatlas.Atlas()
    try:
        at.add_uv_mesh(np.ascontiguousarray(units, dtype=np.float32), np.ascontiguousarray(faces, dtype=np.uint32))
        po = xatlas.PackOptions()
        po.resolution = int(size)
        po.padding = int(padding_px)
        po.texels_per_unit = float(tpu)
        po.bilinear = False
        po.bruteForce = bool(brute)
        # charts keep their orientation: rotated charts measured a −4…−8 % albedo bias on the
        # entablature, cornice and roof (docs/scene.md), unrotated ones ±1.5 %
        po.rotate_charts = False
        po.rotate_charts_to_axis = False
        at.generate(xatlas.ChartOptions(), po)
    except Exception as exc:  # noqa: BLE001 - the xatlas binding raises bare RuntimeError/ValueError
        raise TexelError(f"xatlas could not pack the charts ({exc})") from None
    return at


def repack(mesh: Mesh, size: int, *, density: str = "keep", cameras=None, padding_px: int = 1,
           part_of_face: np.ndarray | None = None, part_names=None) -> tuple[Mesh, RepackReport]:
    """The mesh's UV charts packed again for a ``size`` × ``size`` texture (module docstring).

    Parameters
    ----------
    mesh : scene.mesh.Mesh with UVs (world frame, metres)
    size : the solve's texture side (8..16384)
    density : "keep" (each chart's density from the mesh's UVs) or "footprint" (from ``cameras``)
    cameras : the photos' cameras (rigs.camera.Camera), needed for "footprint"
    padding_px : empty texels between charts at ``size`` (1..16)
    part_of_face, part_names : optional labels for the report's per-part texel sizes

    Returns
    -------
    (Mesh, RepackReport) — the same faces in the same order; ``info["face_chart"]`` (M,)

    Raises
    ------
    TexelError
        No UVs, a bad size / density / padding, "footprint" without cameras or with a chart
        no camera sees only, xatlas failing or the charts not fitting one atlas.
    """
    if mesh.uv is None:
        raise TexelError(f"{mesh.source}: the mesh has no UVs to repack (run 'unlight scene unwrap' first)")
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or not 8 <= size <= 16384:
        raise TexelError(f"{mesh.source}: texture size {size!r}: expected an integer in [8, 16384]")
    if density not in DENSITIES:
        raise TexelError(f"{mesh.source}: texel density {density!r}: expected one of {', '.join(DENSITIES)}")
    if isinstance(padding_px, bool) or not isinstance(padding_px, int) or not 1 <= padding_px <= 16:
        raise TexelError(f"{mesh.source}: padding {padding_px!r}: expected 1..16 texels")
    if density == "footprint" and not cameras:
        raise TexelError(f"{mesh.source}: --texel-density footprint needs the photos' cameras")
    V = np.asarray(mesh.vertices, np.float64)
    F = np.asarray(mesh.faces, np.int64)
    uv = np.asarray(mesh.uv, np.float64)
    n_ch, face_chart = uv_charts(F, len(V))
    a3 = _areas(V[F])
    a2 = _areas(uv[F])
    # per chart: metres of surface per uv unit (the chart's current density)
    s3 = np.bincount(face_chart, a3, n_ch)
    s2 = np.bincount(face_chart, a2, n_ch)
    if (s2 <= 0).any() or (s3 <= 0).any():
        raise TexelError(f"{mesh.source}: {int(((s2 <= 0) | (s3 <= 0)).sum())} charts have no UV or surface area")
    ppm2 = None
    if density == "keep":
        scale = np.ones(n_ch)  # uv units stay: the charts' relative densities are the mesh's
    else:
        ppm2 = chart_footprints(V, F, face_chart, cameras)
        seen = ppm2 > 0
        if not seen.any():
            raise TexelError(f"{mesh.source}: no camera sees the mesh: the footprint density is undefined")
        fill = float(np.median(ppm2[seen]))  # an unseen chart: the typical density (it is never solved)
        ppm2 = np.where(seen, ppm2, fill)
        # texels per metre ∝ √(pixels per m²): uv units scaled to metres × that density
        scale = np.sqrt(s3 / s2) * np.sqrt(ppm2)
        # a chart the mesh made ≥ FINE_CHART × finer than its median chart (a target board, an
        # inscription) is deliberate detail: it keeps its density relative to the median chart
        dens_mesh = np.sqrt(s2 / s3)  # the mesh's texels per metre (uv units)
        fine = dens_mesh >= FINE_CHART * float(np.median(dens_mesh))
        if fine.any() and (~fine).any():
            scale[fine] = np.maximum(scale[fine], float(np.median(scale[~fine])))
    # each vertex belongs to one chart (vertex-joined islands)
    v_chart = np.zeros(len(V), np.int64)
    v_chart[F.ravel()] = np.repeat(face_chart, 3)
    units = uv * scale[v_chart][:, None]
    # xatlas joins charts whose UVs touch: move each chart into its own cell of a grid first
    # (xatlas places every chart anew; the offsets only keep them apart)
    lo = np.full((n_ch, 2), np.inf)
    hi = np.full((n_ch, 2), -np.inf)
    np.minimum.at(lo, v_chart, units)
    np.maximum.at(hi, v_chart, units)
    cell = float((hi - lo).max()) * 1.5 + 1e-6
    k = int(math.ceil(math.sqrt(n_ch)))
    grid = np.stack([np.arange(n_ch) % k, np.arange(n_ch) // k], axis=1) * cell
    units = units - lo[v_chart] + grid[v_chart]
    # bisection on texels per unit: the largest that packs into one atlas
    tot = float((a2 * scale[face_chart] ** 2).sum())
    hi_t = size / math.sqrt(max(tot, 1e-30))  # the charts' area alone fills the atlas
    lo_t, best = hi_t / 64, None
    for _ in range(14):
        mid = math.sqrt(lo_t * hi_t)
        at = _pack(units, F, size, padding_px, mid)
        if at.atlas_count == 1 and at.width <= size and at.height <= size:
            lo_t, best = mid, (mid, at)
        else:
            hi_t = mid
        if hi_t / lo_t < 1.02:
            break
    if best is None:
        at = _pack(units, F, size, padding_px, lo_t)
        if at.atlas_count != 1:
            raise TexelError(f"{mesh.source}: {n_ch} charts do not fit one {size}x{size} atlas with "
                             f"{padding_px}-texel gutters")
        best = (lo_t, at)
    tpu, at = best
    vmap, idx, nuv = at[0]
    vmap = np.asarray(vmap, np.int64)
    idx = np.asarray(idx, np.int64).reshape(-1, 3)
    if len(idx) != len(F) or not np.array_equal(vmap[idx], F):
        raise TexelError(f"{mesh.source}: xatlas changed the faces while repacking")
    # xatlas's uv: atlas position / its size, y down; our texture is size², v up
    nuv = np.asarray(nuv, np.float64).reshape(-1, 2) * np.array([at.width, at.height]) / size
    new_uv = np.stack([nuv[:, 0], 1.0 - nuv[:, 1]], axis=1).clip(0.0, 1.0)
    out = replace(mesh, vertices=V[vmap], faces=idx, uv=new_uv,
                  normals=None if mesh.normals is None else np.asarray(mesh.normals)[vmap],
                  info={**mesh.info, "face_chart": face_chart,
                        "repack": {"size": int(size), "density": density, "padding_px": padding_px}})
    # report: texel edge on the surface per part (or chart), area-weighted median
    a2n = _areas(new_uv[idx]) * size * size  # texels per face
    texel_m = np.sqrt(a3 / np.maximum(a2n, 1e-30))
    groups = part_of_face if part_of_face is not None else face_chart
    names = part_names
    tm: dict[str, float] = {}
    ppt: dict[str, float] | None = {} if ppm2 is not None else None
    for gidx in np.unique(groups):
        sel = groups == gidx
        key = str(names[int(gidx)]) if names is not None else str(int(gidx))
        tm[key] = round(_weighted_median(texel_m[sel], a3[sel]), 5)
        if ppt is not None and ppm2 is not None:
            chs = np.unique(face_chart[sel])
            tex_m_ch = np.array([_weighted_median(texel_m[face_chart == c], a3[face_chart == c]) for c in chs])
            ppt[key] = round(float(np.median(ppm2[chs] * tex_m_ch ** 2)), 2)
    rep = RepackReport(int(size), n_ch, density, padding_px, float(at.utilization), tm, ppt)
    return out, rep
