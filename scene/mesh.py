"""Import a field mesh (PLY, OBJ, GLB) into the world frame, and write it for the solver.

A photogrammetry or laser-scan mesh arrives in whatever its tool wrote: millimetres or
metres, Z-up or Y-up, per-face texture coordinates, several texture pages, faces wound
either way. :func:`load_mesh` reads it with trimesh and returns one :class:`Mesh` in the
conventions of docs/conventions.md ("World frame", "Textures"):

- vertices (N, 3) float64 in **metres, +Y up, right-handed**: ``units`` scales (mm, cm, m);
  ``up="z"`` applies the right-handed rotation (x, y, z) → (x, z, −y), so east stays +X and
  the Z-up file's north (+Y) becomes −Z;
- faces (M, 3) int64 (polygons are triangulated by trimesh; faces are never reordered
  within a part, degenerate faces are dropped with a note);
- uv (N, 2) float64 **as stored in the file** (v up), or None. Per-face UVs (OBJ
  ``f v/vt`` with ``vt`` indices differing from ``v``; a PLY ``texcoord`` list per face) are
  split into per-vertex UVs: a vertex is duplicated where its UV differs (trimesh's
  ``unmerge_faces``). Several texture pages (an OBJ whose materials carry different
  ``map_Kd``, a GLB with several textured primitives) are refused with the pages named, or,
  with ``merge_pages=True``, each page's UVs are packed into its own tile of one atlas;
- normals (N, 3) or None: the file's vertex normals, kept (the renderer interpolates them;
  without them Mitsuba averages the normals of the faces around each vertex);
- ``double_sided=True`` (:func:`make_double_sided`): every face also with the reverse
  winding, for thin walls and scans whose faces are wound inconsistently. The solver drops
  back-facing hits, so each copy is moved 10⁻⁵ × the bounding-box diagonal along its own
  normal: seen from either side, the nearest copy faces the camera (two coincident copies
  would leave which one a ray hits to chance: measured, 20–60 % of the rays were lost).

Every problem is one :class:`MeshError` line naming the file: unreadable (trimesh's own
exception is caught at the boundary), over the size cap (``UNLIGHT_MAX_MESH_BYTES``), no
faces, only degenerate faces, NaN/inf vertices, a face index out of range, NaN or
out-of-range UVs, several texture pages.

:func:`write_mesh_ply` writes the solver's format: binary little-endian PLY, vertex
``x y z [nx ny nz] u v`` (float32, v up: solve.scene loads it with ``flip_tex_coords``) and
triangle faces, atomically.

Public objects
--------------
- :class:`Mesh`, :class:`MeshError`, :func:`load_mesh`, :func:`write_mesh_ply`,
  :func:`make_double_sided`, :func:`pack_pages`
- :func:`add_mesh_options`, :func:`mesh_options` (the ``--units``, ``--up``,
  ``--double-sided``, ``--merge-pages`` options every mesh-reading command shares)
- :data:`UNITS`, :data:`UPS`, :data:`FORMATS`
"""

from __future__ import annotations

import io
import logging
import math
import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rigs.errors import UnlightError
from rigs.files import MAX_MESH_BYTES, read_input_bytes, size_limit

#: metres per unit of the file
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
UPS = ("y", "z")
FORMATS = {".ply": "ply", ".obj": "obj", ".glb": "glb"}
#: the right-handed rotation taking a Z-up frame to our Y-up one: (x, y, z) → (x, z, −y)
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
#: UVs this far outside [0, 1] are clipped silently (exporters' rounding); further is an error
UV_TOLERANCE = 1e-6
#: the offset of the two copies of a double-sided face, relative to the bounding-box diagonal
DOUBLE_SIDED_OFFSET = 1e-5
#: the margin left around each page inside its tile when pages are merged (fraction of a tile)
PAGE_MARGIN = 1.0 / 256


class MeshError(UnlightError):
    """A mesh file cannot be imported: the file and the reason, one line."""


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh in the world frame (docs/conventions.md).

    Attributes
    ----------
    vertices : (N, 3) float64 — metres, +Y up, right-handed
    faces : (M, 3) int64 — indices into ``vertices``
    uv : (N, 2) float64 or None — texture coordinates as stored in OBJ/PLY (v up), in [0, 1]
    normals : (N, 3) float64 or None — unit vertex normals from the file
    source : str — the file it came from
    info : dict — format, units, up, pages, double_sided, notes (what the loader did)
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    normals: np.ndarray | None = None
    source: str = ""
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def n_faces(self) -> int:
        return int(len(self.faces))

    @property
    def n_vertices(self) -> int:
        return int(len(self.vertices))

    def face_areas(self) -> np.ndarray:
        """(M,) float64 face areas in m²."""
        t = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)

    def face_normals(self) -> np.ndarray:
        """(M, 3) unit geometric normals (counter-clockwise winding; zero for degenerate faces)."""
        t = self.vertices[self.faces]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        used = self.vertices[np.unique(self.faces)]
        return used.min(axis=0), used.max(axis=0)

    def notes(self) -> list[str]:
        return list(self.info.get("notes", []))


# --------------------------------------------------------------------------- options

def add_mesh_options(parser, *, merge_pages: bool = True) -> None:
    """Add ``--units``, ``--up``, ``--double-sided`` (and ``--merge-pages``) to ``parser``."""
    parser.add_argument("--units", choices=tuple(UNITS), default="m",
                        help="the mesh file's length unit (default m; scans are often in mm)")
    parser.add_argument("--up", choices=UPS, default="y",
                        help="the file's up axis (default y; z: rotated (x, y, z) → (x, z, −y), "
                        "east stays +X, north becomes −Z)")
    parser.add_argument("--double-sided", action="store_true",
                        help="add every face again with the reverse winding (thin walls, scans "
                        "wound inconsistently: the solver ignores back faces)")
    if merge_pages:
        parser.add_argument("--merge-pages", action="store_true",
                            help="a mesh with several texture pages: pack each page's UVs into a "
                            "tile of one atlas (default: refuse)")


def mesh_options(args) -> dict[str, Any]:
    """The :func:`load_mesh` keywords from options added by :func:`add_mesh_options`."""
    return {"units": args.units, "up": args.up, "double_sided": bool(args.double_sided),
            "merge_pages": bool(getattr(args, "merge_pages", False))}


def mesh_size_limit() -> int:
    """The mesh size cap: ``UNLIGHT_MAX_MESH_BYTES`` (e.g. ``8G``) or 2 GiB."""
    return size_limit("UNLIGHT_MAX_MESH_BYTES", MAX_MESH_BYTES, error=MeshError)


# --------------------------------------------------------------------------- loading

def _first_line(exc: BaseException) -> str:
    s = str(exc).strip()
    return (s.splitlines()[0] if s else type(exc).__name__)[:200]


def _obj_pages(text: bytes, base: Path) -> dict[str, str]:
    """material name → its ``map_Kd`` (texture page) from the OBJ's ``mtllib`` files."""
    pages: dict[str, str] = {}
    for m in re.finditer(rb"^[ \t]*mtllib[ \t]+(.+?)[ \t]*\r?$", text, re.MULTILINE):
        for name in m.group(1).decode("utf-8", "replace").split():
            p = base / name
            try:
                mtl = read_input_bytes(p, error=MeshError, what="material file", max_bytes=64 << 20)
            except MeshError:
                continue  # a missing .mtl: trimesh loads the geometry without it, as we do
            current = None
            for ln in mtl.decode("utf-8", "replace").splitlines():
                t = ln.strip().split(None, 1)
                if not t:
                    continue
                if t[0] == "newmtl" and len(t) == 2:
                    current = t[1].strip()
                elif t[0] == "map_Kd" and len(t) == 2 and current is not None:
                    # options (-s, -o ...) come before the file name, which is last
                    pages[current] = t[1].split()[-1]
    return pages


def _image_key(img) -> str | None:
    if img is None:
        return None
    import hashlib

    try:
        return hashlib.sha256(img.tobytes()).hexdigest()[:12]
    except Exception:  # noqa: BLE001 - PIL images of odd modes raise various errors; key by identity then
        return f"image-{id(img)}"


def _parts(obj, trimesh) -> list[tuple[Any, np.ndarray]]:
    """(geometry, 4×4 world transform) for every triangle geometry instance of the file."""
    if isinstance(obj, trimesh.Scene):
        # each node of the scene graph (a GLB's node hierarchy) places one geometry; the
        # geometry itself is used untouched (Scene.dump() would drop the file's normals)
        out = []
        for node in obj.graph.nodes_geometry:
            transform, name = obj.graph[node]
            g = obj.geometry.get(name)
            if isinstance(g, trimesh.Trimesh):
                out.append((g, np.asarray(transform, dtype=np.float64)))
        return out
    if isinstance(obj, trimesh.Trimesh):
        return [(obj, np.eye(4))]
    return []


def _read_parts(path: Path, fmt: str, data: bytes) -> list[dict[str, Any]]:
    """The file's triangle parts as plain arrays: vertices, faces, uv, normals, page."""
    import trimesh

    logging.getLogger("trimesh").setLevel(logging.ERROR)  # missing texture images are not our concern
    try:
        obj = trimesh.load(io.BytesIO(data), file_type=fmt, process=False,
                           resolver=trimesh.resolvers.FilePathResolver(str(path.parent)))
    except IndexError as exc:
        raise MeshError(f"{path}: a face refers to a vertex or texture coordinate that does not "
                        f"exist ({_first_line(exc)})") from None
    except Exception as exc:  # noqa: BLE001 - trimesh's parsers raise whatever numpy/struct/json raise on bad bytes
        raise MeshError(f"{path}: not a readable {fmt.upper()} mesh ({type(exc).__name__}: "
                        f"{_first_line(exc)})") from None
    obj_pages = _obj_pages(data, path.parent) if fmt == "obj" else {}
    out = []
    for g, T in _parts(obj, trimesh):
        V = np.asarray(g.vertices, dtype=np.float64).reshape(-1, 3)
        F = np.asarray(g.faces, dtype=np.int64).reshape(-1, 3)
        if len(F) == 0:
            continue
        has_n = "vertex_normals" in g._cache.cache  # normals that came with the file
        N = np.asarray(g.vertex_normals, dtype=np.float64) if has_n else None
        if not np.allclose(T, np.eye(4)):
            A = T[:3, :3]
            V = V @ A.T + T[:3, 3]
            if N is not None:
                N = N @ np.linalg.inv(A)  # normals transform by the inverse transpose
            if np.linalg.det(A) < 0:  # a mirroring node flips the winding
                F = F[:, [0, 2, 1]]
        vis = g.visual
        uv = getattr(vis, "uv", None) if getattr(vis, "kind", None) == "texture" else None
        uv = None if uv is None or len(uv) != len(V) else np.asarray(uv, dtype=np.float64)
        page = None
        if uv is not None:
            mat = getattr(vis, "material", None)
            name = str(getattr(mat, "name", "") or "")
            if fmt == "obj":
                page = obj_pages.get(name)
            else:
                img = getattr(mat, "baseColorTexture", None) or getattr(mat, "image", None)
                key = _image_key(img)
                page = None if key is None else f"{name or 'texture'} [{key}]"
            page = page or "(no texture)"
        out.append({"vertices": V, "faces": F, "uv": uv, "normals": N, "page": page})
    return out


def _check_array(path: Path, what: str, a: np.ndarray) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        i = int(np.flatnonzero(bad.any(axis=1))[0])
        n = int(bad.any(axis=1).sum())
        plural = {"vertex": "vertices"}.get(what, what + "s")
        raise MeshError(f"{path}: {n} of {len(a)} {plural if len(a) != 1 else what} are NaN or infinite "
                        f"(first: {what} {i}, {a[i].tolist()})")


def pack_pages(parts: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Pack each texture page's UVs into its own tile of one atlas.

    Pages (sorted by name) fill a grid of ⌈√n⌉ columns, row by row from the top; each page's
    [0, 1]² goes into its tile, inset by :data:`PAGE_MARGIN` of a tile on every side so that
    neighbouring pages do not share texels.

    Returns
    -------
    parts : the parts with their uv remapped
    layout : {"pages": [...], "grid": [columns, rows], "tiles": {page: [column, row]}}
    """
    pages = sorted({p["page"] for p in parts if p["page"] is not None})
    cols = max(1, math.ceil(math.sqrt(len(pages))))
    rows = max(1, math.ceil(len(pages) / cols))
    tiles = {pg: (k % cols, k // cols) for k, pg in enumerate(pages)}
    out = []
    m = PAGE_MARGIN
    for p in parts:
        q = dict(p)
        if p["uv"] is not None:
            c, r = tiles[p["page"]]
            u = (c + m + p["uv"][:, 0] * (1 - 2 * m)) / cols
            # row 0 of the grid is the top of the atlas (v ≈ 1)
            v = 1.0 - (r + m + (1.0 - p["uv"][:, 1]) * (1 - 2 * m)) / rows
            q["uv"] = np.stack([u, v], axis=1)
        out.append(q)
    return out, {"pages": pages, "grid": [cols, rows], "tiles": {k: list(v) for k, v in tiles.items()}}


def load_mesh(path: str | os.PathLike[str], *, units: str = "m", up: str = "y", double_sided: bool = False,
              merge_pages: bool = False, drop_uv: bool = False) -> Mesh:
    """Read a PLY, OBJ or GLB mesh into the world frame (see the module docstring).

    Parameters
    ----------
    path : path-like
        ``.ply``, ``.obj`` (with its ``.mtl``, if any, beside it) or ``.glb``.
    units : {"m", "cm", "mm"}
        The file's length unit.
    up : {"y", "z"}
        The file's up axis; ``"z"`` is rotated to +Y by (x, y, z) → (x, z, −y).
    double_sided : bool
        Add every face again with the reverse winding (:func:`make_double_sided`).
    merge_pages : bool
        Several texture pages: pack them into one atlas instead of refusing.
    drop_uv : bool
        Ignore the file's UVs (``scene unwrap`` makes new ones): several pages, NaN or
        out-of-range UVs are then no error.

    Returns
    -------
    Mesh

    Raises
    ------
    MeshError
        One line naming the file: unknown extension, unreadable or oversized file, no faces,
        only degenerate faces, non-finite vertices, indices out of range, bad UVs, several
        texture pages (without ``merge_pages``).
    """
    p = Path(path)
    if units not in UNITS:
        raise MeshError(f"{p}: units must be one of {', '.join(UNITS)}, got {units!r}")
    if up not in UPS:
        raise MeshError(f"{p}: up must be 'y' or 'z', got {up!r}")
    fmt = FORMATS.get(p.suffix.lower())
    if fmt is None:
        raise MeshError(f"{p}: unknown mesh format {p.suffix or '(no extension)'!r} "
                        f"(expected {', '.join(FORMATS)})")
    data = read_input_bytes(p, error=MeshError, what="mesh file", max_bytes=mesh_size_limit())
    parts = _read_parts(p, fmt, data)
    if not parts:
        raise MeshError(f"{p}: the {fmt.upper()} file has no faces (a point cloud or an empty mesh)")
    notes: list[str] = []
    for k, q in enumerate(parts):
        n = len(q["vertices"])
        _check_array(p, "vertex", q["vertices"])
        F = q["faces"]
        if F.min() < 0 or F.max() >= n:
            bad = int(np.flatnonzero((F < 0).any(axis=1) | (F >= n).any(axis=1))[0])
            raise MeshError(f"{p}: face {bad} has vertex index {F[bad].tolist()}, outside "
                            f"0..{n - 1} ({n} vertices)")
    info: dict[str, Any] = {"format": fmt, "units": units, "up": up, "parts": len(parts),
                            "double_sided": bool(double_sided), "pages": [], "merged_pages": False}
    has_uv = [q["uv"] is not None for q in parts]
    if drop_uv:
        if any(has_uv):
            notes.append("the file's UVs were ignored")
        for q in parts:
            q["uv"] = None
    elif any(has_uv) and not all(has_uv):
        notes.append(f"only {sum(has_uv)} of {len(parts)} parts have UVs: the UVs were dropped "
                     "(run `unlight scene unwrap`)")
        for q in parts:
            q["uv"] = None
    elif all(has_uv):
        for q in parts:
            uv = q["uv"]
            bad = ~np.isfinite(uv).all(axis=1)
            if bad.any():
                raise MeshError(f"{p}: {int(bad.sum())} texture coordinates are NaN or infinite "
                                f"(first: vertex {int(np.flatnonzero(bad)[0])}); re-unwrap with "
                                "`unlight scene unwrap`")
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            if lo.min() < -UV_TOLERANCE or hi.max() > 1 + UV_TOLERANCE:
                raise MeshError(f"{p}: texture coordinates outside [0, 1] (u {lo[0]:.4g}..{hi[0]:.4g}, "
                                f"v {lo[1]:.4g}..{hi[1]:.4g}): tiled or wrapped UVs cannot address one "
                                "albedo atlas; re-unwrap with `unlight scene unwrap`")
            q["uv"] = np.clip(uv, 0.0, 1.0)
        pages = sorted({q["page"] for q in parts})
        info["pages"] = pages
        if len(pages) > 1:
            if not merge_pages:
                raise MeshError(f"{p}: {len(pages)} texture pages ({', '.join(pages)}); the solver needs "
                                "one atlas: pass --merge-pages to pack them into one, or re-unwrap "
                                "with `unlight scene unwrap`")
            parts, layout = pack_pages(parts)
            info["merged_pages"] = True
            info["page_layout"] = layout
            notes.append(f"{len(pages)} texture pages merged into one atlas, a {layout['grid'][0]}×"
                         f"{layout['grid'][1]} grid of tiles ({', '.join(pages)})")
    # concatenate the parts
    V = np.concatenate([q["vertices"] for q in parts])
    offs = np.cumsum([0] + [len(q["vertices"]) for q in parts[:-1]])
    F = np.concatenate([q["faces"] + o for q, o in zip(parts, offs)])
    uv = None if parts[0]["uv"] is None else np.concatenate([q["uv"] for q in parts])
    N = None
    if all(q["normals"] is not None for q in parts):
        N = np.concatenate([q["normals"] for q in parts])
        ln = np.linalg.norm(N, axis=1)
        if not np.all(np.isfinite(N)) or np.any(ln < 1e-12):
            notes.append("the file's vertex normals have zero or non-finite entries: ignored")
            N = None
        else:
            N = N / ln[:, None]
    # units and up axis
    V = V * UNITS[units]
    if up == "z":
        V = V @ Z_UP_TO_Y_UP.T
        if N is not None:
            N = N @ Z_UP_TO_Y_UP.T
    # degenerate faces (zero area, or repeated indices)
    t = V[F]
    area2 = np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    used = V[np.unique(F)]
    diag = float(np.linalg.norm(used.max(axis=0) - used.min(axis=0)))
    degenerate = (area2 <= (1e-12 * diag) ** 2) | (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    if degenerate.all():
        raise MeshError(f"{p}: all {len(F)} faces are degenerate (zero area): nothing to texture")
    if degenerate.any():
        notes.append(f"{int(degenerate.sum())} degenerate (zero-area) faces dropped")
        F = F[~degenerate]
    info["input_faces"] = int(len(degenerate))
    info["notes"] = notes
    mesh = Mesh(V, F.astype(np.int64), uv, N, str(p), info)
    if double_sided:
        mesh = make_double_sided(mesh)
    return mesh


def make_double_sided(mesh: Mesh, *, offset: float = DOUBLE_SIDED_OFFSET) -> Mesh:
    """Every face twice: as it is and with the reverse winding, each copy moved a little
    along its own normal (``offset`` × the bounding-box diagonal) so that, seen from either
    side, the nearer copy is the one facing the viewer.

    Each copy gets its own three vertices (so the offset can follow each face's normal):
    the result has 6 vertices per face. Both copies share the face's UVs (one texel per
    surface point: a thin wall's two sides are averaged into it) and its vertex normals
    (flipped for the reversed copy).
    """
    lo, hi = mesh.bounds()
    eps = offset * float(np.linalg.norm(hi - lo))
    n = mesh.face_normals()
    t = mesh.vertices[mesh.faces]  # (M, 3, 3)
    front = t + eps * n[:, None, :]
    back = (t - eps * n[:, None, :])[:, [0, 2, 1]]
    V = np.concatenate([front.reshape(-1, 3), back.reshape(-1, 3)])
    F = np.arange(len(V), dtype=np.int64).reshape(-1, 3)
    uv = None
    if mesh.uv is not None:
        u = mesh.uv[mesh.faces]
        uv = np.concatenate([u.reshape(-1, 2), u[:, [0, 2, 1]].reshape(-1, 2)])
    N = None
    if mesh.normals is not None:
        nn = mesh.normals[mesh.faces]
        N = np.concatenate([nn.reshape(-1, 3), -nn[:, [0, 2, 1]].reshape(-1, 3)])
    info = dict(mesh.info)
    info["double_sided"] = True
    info["double_sided_offset_m"] = eps
    return replace(mesh, vertices=V, faces=F, uv=uv, normals=N, info=info)


# --------------------------------------------------------------------------- writing

def write_mesh_ply(mesh: Mesh, path: str | os.PathLike[str], *, comments: tuple[str, ...] = ()) -> Path:
    """Write the solver's mesh: binary little-endian PLY with vertex ``x y z [nx ny nz] u v``
    (float32; u, v as stored, v up) and triangle faces (uchar count, int indices), atomically.

    Raises
    ------
    MeshError
        The mesh has no UVs (the solver needs them: run ``unlight scene unwrap``).
    """
    from rigs.atomic import atomic_write_bytes

    p = Path(path)
    if mesh.uv is None:
        raise MeshError(f"{mesh.source or p}: the mesh has no UVs; the solver needs them "
                        "(run `unlight scene unwrap`)")
    if p.suffix.lower() != ".ply":
        raise MeshError(f"{p}: the solver's mesh is written as .ply, got {p.suffix or '(no extension)'!r}")
    n, m = mesh.n_vertices, mesh.n_faces
    props = ["x", "y", "z"] + (["nx", "ny", "nz"] if mesh.normals is not None else []) + ["u", "v"]
    header = ["ply", "format binary_little_endian 1.0", "comment unlight scene mesh (metres, +Y up, uv v up)"]
    header += [f"comment {c}" for c in comments if "\n" not in c]
    header += [f"element vertex {n}"] + [f"property float {k}" for k in props]
    header += [f"element face {m}", "property list uchar int vertex_indices", "end_header"]
    cols = [mesh.vertices] + ([mesh.normals] if mesh.normals is not None else []) + [mesh.uv]
    vdata = np.concatenate(cols, axis=1).astype("<f4")
    fdata = np.empty(m, np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    fdata["n"] = 3
    fdata["i"] = mesh.faces
    blob = ("\n".join(header) + "\n").encode("ascii") + vdata.tobytes() + fdata.tobytes()
    p.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(p, blob)
    return p
