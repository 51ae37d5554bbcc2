"""A UV atlas for a mesh that has none (or has unusable ones), with xatlas.

The solver recovers the albedo as one texture addressed by the mesh's UVs, so a scan
without UVs needs an atlas: :func:`unwrap` cuts the surface into charts (xatlas's chart
growing by normal deviation, roundness, straightness and seam length), parametrises each
chart with a least-squares conformal map, and packs the charts into one atlas with
``padding`` empty texels between them. The scale is fixed by the texel size on the
surface: ``texels_per_unit = 1 / texel_size_m``, and the atlas resolution follows from how
much surface there is (an atlas of about area / texel_size² / utilisation texels).

The measured spread of the texel size is part of the result: per face, the texel area its
UVs cover divided by its surface area, as an equivalent texel edge in metres (area-weighted
median and 5th–95th percentiles). xatlas enlarges charts that would be smaller than a few
texels, so tiny charts (column flutes at a coarse texel size) get finer texels than asked;
the percentiles say how much.

UVs follow docs/conventions.md, "Textures" (v up; row 0 of the texture is v ≈ 1): xatlas's
atlas row y becomes v = 1 − y / height, so the atlas image and our texture agree row by row.

Public objects
--------------
- :func:`unwrap` → (:class:`scene.mesh.Mesh` with uv, :class:`UnwrapReport`)
- :class:`UnwrapReport`, :func:`texel_size_spread`, :class:`UnwrapError`
- :data:`MAX_ATLAS` (16384, the solver's texture limit)

References
----------
Young, J. xatlas: mesh parameterization / UV unwrapping library. https://github.com/jpcy/xatlas
Lévy, B., Petitjean, S., Ray, N., Maillot, J. (2002). Least squares conformal maps for
automatic texture atlas generation. ACM TOG 21(3), 362–371. doi:10.1145/566654.566590
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable

import numpy as np

from scene.mesh import Mesh, MeshError

#: the solver's largest texture side (solve.io.MAX_TEXTURE)
MAX_ATLAS = 16384
#: below this many faces no progress note is given
BIG_MESH_FACES = 200_000


class UnwrapError(MeshError):
    """The unwrap cannot be made: a bad texel size, an atlas over the limit, xatlas failing."""


@dataclass(frozen=True)
class UnwrapReport:
    """What :func:`unwrap` made.

    Attributes
    ----------
    width, height : atlas size in texels (the scene.json ``texture`` size to use)
    charts : number of charts
    utilisation : fraction of the atlas's texels the surface maps to (Σ face UV areas / atlas
        area: what the texture spends on the surface; padding and tiny charts lower it)
    xatlas_utilisation : xatlas's own measure (texels its conservative chart raster touches)
    texel_size_m : the texel size asked for (metres)
    padding_px : empty texels between charts
    texel_m_median, texel_m_p5, texel_m_p95 : measured texel edge on the surface (metres),
        area-weighted over the faces (p5 = the finest texels, p95 = the coarsest)
    surface_m2 : the mesh's surface area
    vertices_in, vertices_out, faces : sizes before and after (vertices split at seams)
    seconds : time of the unwrap
    notes : what else happened (existing UVs replaced, ...)
    """

    width: int
    height: int
    charts: int
    utilisation: float
    xatlas_utilisation: float
    texel_size_m: float
    padding_px: int
    texel_m_median: float
    texel_m_p5: float
    texel_m_p95: float
    surface_m2: float
    vertices_in: int
    vertices_out: int
    faces: int
    seconds: float
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def texel_size_spread(mesh: Mesh, width: int, height: int) -> tuple[float, float, float]:
    """Area-weighted median, 5th and 95th percentile of the texel edge on the surface (m).

    Per face: edge = sqrt(surface area / texel area covered by its UVs) — the side of a
    square texel at that face's scale. Faces of zero UV area are left out.
    """
    if mesh.uv is None:
        raise UnwrapError(f"{mesh.source}: the mesh has no UVs")
    a3 = mesh.face_areas()
    t = mesh.uv[mesh.faces] * np.array([width, height], dtype=np.float64)
    a2 = 0.5 * np.abs((t[:, 1, 0] - t[:, 0, 0]) * (t[:, 2, 1] - t[:, 0, 1])
                      - (t[:, 2, 0] - t[:, 0, 0]) * (t[:, 1, 1] - t[:, 0, 1]))
    ok = (a2 > 0) & (a3 > 0)
    if not ok.any():
        raise UnwrapError(f"{mesh.source}: no face has a UV area")
    edge = np.sqrt(a3[ok] / a2[ok])
    w = a3[ok]
    order = np.argsort(edge)
    cw = np.cumsum(w[order]) / w.sum()

    def q(f: float) -> float:
        return float(edge[order][min(int(np.searchsorted(cw, f)), len(cw) - 1)])

    return q(0.5), q(0.05), q(0.95)


def _check_texel_size(mesh: Mesh, texel_size_m: float, padding_px: int) -> None:
    if isinstance(texel_size_m, bool) or not isinstance(texel_size_m, (int, float)) \
            or not math.isfinite(texel_size_m) or texel_size_m <= 0:
        raise UnwrapError(f"{mesh.source}: texel size must be a positive number of metres, got {texel_size_m!r}")
    if isinstance(padding_px, bool) or not isinstance(padding_px, int) or not 0 <= padding_px <= 64:
        raise UnwrapError(f"{mesh.source}: padding must be an integer in 0..64 texels, got {padding_px!r}")


def _fitting_texel(mesh: Mesh, padding_px: int, side: int, texel_m: float, *, tries: int = 4) -> float:
    """A texel size whose atlas fits :data:`MAX_ATLAS`, from an atlas of ``side`` texels at
    ``texel_m``.

    Going finer the side grows at most as 1/texel (padding and the minimum chart size weigh
    less), so scaling a smaller atlas up is safe; going coarser it shrinks more slowly than
    that, so the scaled-down guess is tried and scaled again until it fits.
    """
    fit = texel_m
    for _ in range(tries):
        fit = 1.02 * fit * side / MAX_ATLAS  # 2 % for the packing's randomness
        if side <= MAX_ATLAS:
            return fit
        a = _xatlas(mesh, fit, padding_px)
        side = max(int(a.width), int(a.height))
        if side <= MAX_ATLAS:
            return fit
    return fit * side / MAX_ATLAS


def _too_big(mesh: Mesh, texel_size_m: float, fit: float) -> UnwrapError:
    """The refusal of an atlas over :data:`MAX_ATLAS`, naming a texel size that fits."""
    return UnwrapError(f"{mesh.source}: a {texel_size_m:g} m texel over {mesh.face_areas().sum():.4g} m² "
                       f"needs an atlas over the {MAX_ATLAS}-texel limit; use --texel-size "
                       f"{_round_up(fit)} or more")


def _xatlas(mesh: Mesh, texel_size_m: float, padding_px: int):
    import xatlas

    atlas = xatlas.Atlas()
    try:
        normals = None if mesh.normals is None else np.ascontiguousarray(mesh.normals, dtype=np.float32)
        atlas.add_mesh(np.ascontiguousarray(mesh.vertices, dtype=np.float32),
                       np.ascontiguousarray(mesh.faces, dtype=np.uint32), normals)
        po = xatlas.PackOptions()
        po.texels_per_unit = float(1.0 / texel_size_m)
        po.padding = int(padding_px)
        po.resolution = 0  # one atlas whose size follows texels_per_unit
        po.bilinear = True
        atlas.generate(xatlas.ChartOptions(), po)
    except Exception as exc:  # noqa: BLE001 - the xatlas binding raises bare RuntimeError/ValueError
        raise UnwrapError(f"{mesh.source}: xatlas could not unwrap the mesh ({exc})") from None
    return atlas


def _round_up(x: float) -> str:
    """x rounded up to 2 significant digits, as text."""
    if x <= 0:
        return f"{x:g}"
    e = math.floor(math.log10(x)) - 1
    return f"{math.ceil(x / 10 ** e) * 10 ** e:.{max(0, -e)}f}"


def unwrap(mesh: Mesh, texel_size_m: float, *, padding_px: int = 2,
           progress: Callable[[str], None] | None = None) -> tuple[Mesh, UnwrapReport]:
    """A new UV atlas for ``mesh`` at a uniform texel size (see the module docstring).

    Parameters
    ----------
    mesh : scene.mesh.Mesh
        In the world frame (metres). Existing UVs are replaced (said in the notes).
    texel_size_m : float
        The texel edge on the surface in metres (> 0); xatlas's ``texels_per_unit`` is its
        inverse.
    padding_px : int
        Empty texels between charts (and the border), 0..64 (default 2: nearest lookups
        never mix charts, bilinear ones barely).
    progress : callable(str), optional
        Told what is happening on big meshes (chart computation, packing).

    Returns
    -------
    mesh : Mesh with ``uv`` (vertices split along chart seams; faces in the same order;
        normals carried over); ``info["face_chart"]`` is each face's chart, (M,) int64
    report : UnwrapReport

    Raises
    ------
    UnwrapError
        Texel size ≤ 0 or non-finite, padding out of range, an atlas over
        :data:`MAX_ATLAS` (the message gives a texel size that fits), xatlas failing.
    """
    _check_texel_size(mesh, texel_size_m, padding_px)
    t0 = time.perf_counter()
    notes = []
    if mesh.uv is not None:
        notes.append("the mesh already had UVs: replaced by a new atlas")
    # the surface alone needs area / texel² texels, whatever the packing: a hopeless texel
    # size is measured on a coarse probe atlas (about 1024 a side) instead of being tried
    area = float(mesh.face_areas().sum())
    if math.sqrt(area) / texel_size_m > MAX_ATLAS:
        probe_texel = math.sqrt(area) / 1024
        probe = _xatlas(mesh, probe_texel, padding_px)
        side = max(int(probe.width), int(probe.height))
        raise _too_big(mesh, texel_size_m, _fitting_texel(mesh, padding_px, side, probe_texel))
    if progress is not None and mesh.n_faces >= BIG_MESH_FACES:
        progress(f"unwrapping {mesh.n_faces} faces with xatlas (charts, then packing): this takes a while")
    atlas = _xatlas(mesh, texel_size_m, padding_px)
    W, H = int(atlas.width), int(atlas.height)
    if atlas.atlas_count != 1 or W < 1 or H < 1:
        raise UnwrapError(f"{mesh.source}: xatlas made {atlas.atlas_count} atlases of {W}x{H}; expected one")
    if max(W, H) > MAX_ATLAS:
        raise _too_big(mesh, texel_size_m, _fitting_texel(mesh, padding_px, max(W, H), texel_size_m))
    vmap, idx, uvs = atlas[0]
    vmap = np.asarray(vmap, dtype=np.int64)
    idx = np.asarray(idx, dtype=np.int64).reshape(-1, 3)
    uvs = np.asarray(uvs, dtype=np.float64).reshape(-1, 2)
    if len(idx) != mesh.n_faces:
        raise UnwrapError(f"{mesh.source}: xatlas returned {len(idx)} faces for {mesh.n_faces}")
    # xatlas's uv are atlas positions / size with y down the atlas image: v up for our textures
    uv = np.stack([uvs[:, 0], 1.0 - uvs[:, 1]], axis=1).clip(0.0, 1.0)
    _, vchart = atlas.get_mesh_vertex_assignment(0)
    face_chart = np.asarray(vchart, dtype=np.int64)[idx[:, 0]]
    out = replace(mesh, vertices=mesh.vertices[vmap], faces=idx, uv=uv,
                  normals=None if mesh.normals is None else mesh.normals[vmap],
                  info={**mesh.info, "unwrap": {"texel_size_m": texel_size_m, "padding_px": padding_px,
                                                "width": W, "height": H},
                        "face_chart": face_chart})
    med, p5, p95 = texel_size_spread(out, W, H)
    t = uv[idx]
    uv_area = 0.5 * np.abs((t[:, 1, 0] - t[:, 0, 0]) * (t[:, 2, 1] - t[:, 0, 1])
                           - (t[:, 2, 0] - t[:, 0, 0]) * (t[:, 1, 1] - t[:, 0, 1])).sum()
    rep = UnwrapReport(W, H, int(atlas.chart_count), float(uv_area), float(atlas.utilization), float(texel_size_m),
                       int(padding_px), med, p5, p95, float(mesh.face_areas().sum()), mesh.n_vertices,
                       out.n_vertices, out.n_faces, time.perf_counter() - t0, notes)
    return out, rep
