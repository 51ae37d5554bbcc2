"""The virtual temple exported as a field team receives meshes, to test mesh import.

A photogrammetry or scanning tool hands over a mesh without UVs, or with per-face UVs,
often in millimetres and Z-up. :func:`export_temple` writes the temple of
:mod:`sim.building` (the world's ground truth: metres, +Y up, its UV atlas) in each of
these forms:

- ``ply``: binary PLY, vertex ``x y z nx ny nz`` as **double** (float64, so the round trip
  is exact to 1e-9 m even in millimetres), no UVs; with ``uv=True`` a per-face ``texcoord``
  list (six floats per triangle) as photogrammetry tools write it;
- ``obj``: text OBJ, positions **welded** (one ``v`` per distinct point, as a scan has
  them), ``vn`` per truth vertex, and with ``uv=True`` a ``vt`` per truth vertex: faces
  ``f v/vt/vn`` whose ``vt`` indices differ from the ``v`` ones wherever the atlas has a
  seam (the loader must split those vertices). Numbers are written with 10 significant
  digits;
- ``glb``: binary glTF through trimesh's exporter (positions are float32 by the glTF
  specification: exact to ≈ 1e-6 m at the ground's 25 m corners, 2e-3 mm in millimetres).

``units`` ("m", "cm", "mm") scales the coordinates; ``up="z"`` writes a Z-up file with the
inverse of the import rotation: world (x, y, z) → file (x, −z, y).

Faces keep the truth's order and corner order in PLY and OBJ (GLB too, as trimesh writes
it), so a test can match faces one to one.

Public objects
--------------
:func:`export_temple`, :func:`to_file_frame`, :data:`VARIANTS` (name → keyword set of the
variants the tests use), :class:`MeshExportError`
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from rigs.errors import SimError
from sim.building import Mesh

UNIT_M = {"m": 1.0, "cm": 0.01, "mm": 0.001}
FILE_FROM_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

#: the variants a field team receives: file name → export_temple keywords
VARIANTS = {
    "temple-nouv.ply": {"fmt": "ply", "uv": False},
    "temple-nouv.obj": {"fmt": "obj", "uv": False},
    "temple-faceuv.obj": {"fmt": "obj", "uv": True},
    "temple-faceuv-mm-zup.obj": {"fmt": "obj", "uv": True, "units": "mm", "up": "z"},
    "temple-faceuv-mm-zup.ply": {"fmt": "ply", "uv": True, "units": "mm", "up": "z"},
    "temple-nouv-mm-zup.ply": {"fmt": "ply", "uv": False, "units": "mm", "up": "z"},
    "temple-mm-zup.glb": {"fmt": "glb", "uv": True, "units": "mm", "up": "z"},
}


class MeshExportError(SimError):
    """Bad export parameters."""


def to_file_frame(points: np.ndarray, *, units: str = "m", up: str = "y", direction: bool = False) -> np.ndarray:
    """World points (metres, +Y up) → the file's frame (``units``, ``up``); with
    ``direction`` (normals) only the rotation applies."""
    if units not in UNIT_M:
        raise MeshExportError(f"mesh export: units must be one of {', '.join(UNIT_M)}, got {units!r}")
    if up not in ("y", "z"):
        raise MeshExportError(f"mesh export: up must be 'y' or 'z', got {up!r}")
    p = np.asarray(points, dtype=np.float64)
    if up == "z":
        p = p @ FILE_FROM_Y_UP.T
    return p if direction else p / UNIT_M[units]


def _weld(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct points (exactly equal coordinates merged) and each input's index into them."""
    uniq, inverse = np.unique(points, axis=0, return_inverse=True)
    return uniq, inverse.reshape(-1)


def _write_ply(mesh: Mesh, path: Path, P: np.ndarray, N: np.ndarray, uv: bool, comment: str) -> None:
    from rigs.atomic import atomic_write_bytes

    n, m = len(P), len(mesh.faces)
    head = ["ply", "format binary_little_endian 1.0", f"comment {comment}", f"element vertex {n}"]
    head += [f"property double {k}" for k in ("x", "y", "z", "nx", "ny", "nz")]
    head += [f"element face {m}", "property list uchar int vertex_indices"]
    fields = [("n", "u1"), ("i", "<i4", (3,))]
    if uv:
        head.append("property list uchar float texcoord")
        fields += [("nt", "u1"), ("t", "<f4", (6,))]
    head.append("end_header")
    vdata = np.concatenate([P, N], axis=1).astype("<f8")
    fdata = np.empty(m, np.dtype(fields))
    fdata["n"] = 3
    fdata["i"] = mesh.faces
    if uv:
        fdata["nt"] = 6
        fdata["t"] = mesh.uvs[mesh.faces].reshape(m, 6)
    atomic_write_bytes(path, ("\n".join(head) + "\n").encode("ascii") + vdata.tobytes() + fdata.tobytes())


def _write_obj(mesh: Mesh, path: Path, P: np.ndarray, N: np.ndarray, uv: bool, comment: str) -> None:
    from rigs.atomic import atomic_open

    V, vi = _weld(P)
    VN, ni = _weld(np.round(N, 6))
    corner_v = vi[mesh.faces] + 1
    corner_n = ni[mesh.faces] + 1
    with atomic_open(path, "w") as fh:
        fh.write(f"# {comment}\n")
        fh.write("".join(f"v {a:.10g} {b:.10g} {c:.10g}\n" for a, b, c in V))
        if uv:
            fh.write("".join(f"vt {a:.10g} {b:.10g}\n" for a, b in mesh.uvs))
        fh.write("".join(f"vn {a:.6g} {b:.6g} {c:.6g}\n" for a, b, c in VN))
        if uv:
            corner_t = mesh.faces + 1
            fh.write("".join(f"f {a}/{d}/{g} {b}/{e}/{h} {c}/{f}/{i}\n" for (a, b, c), (d, e, f), (g, h, i)
                             in zip(corner_v.tolist(), corner_t.tolist(), corner_n.tolist())))
        else:
            fh.write("".join(f"f {a}//{d} {b}//{e} {c}//{f}\n" for (a, b, c), (d, e, f)
                             in zip(corner_v.tolist(), corner_n.tolist())))


def _write_glb(mesh: Mesh, path: Path, P: np.ndarray, N: np.ndarray, uv: bool) -> None:
    import trimesh

    from rigs.atomic import atomic_write_bytes

    visual = None
    if uv:
        visual = trimesh.visual.TextureVisuals(uv=mesh.uvs, material=trimesh.visual.material.PBRMaterial(
            name="temple", baseColorFactor=[204, 204, 204, 255]))
    tm = trimesh.Trimesh(P, mesh.faces, vertex_normals=N, visual=visual, process=False)
    atomic_write_bytes(path, trimesh.exchange.gltf.export_glb(trimesh.Scene(tm), include_normals=True))


def export_temple(mesh: Mesh, path: str | os.PathLike[str], *, fmt: str | None = None, uv: bool = False,
                  units: str = "m", up: str = "y") -> Path:
    """Write ``mesh`` (a :class:`sim.building.Mesh`) as a field mesh (module docstring).

    Parameters
    ----------
    mesh : sim.building.Mesh — e.g. ``sim.world.VirtualWorld(...).mesh``
    path : the file to write (atomically)
    fmt : {"ply", "obj", "glb"}, default from the extension
    uv : write the truth's UVs (PLY: per-face ``texcoord``; OBJ: ``vt`` with their own indices)
    units : {"m", "cm", "mm"}; up : {"y", "z"}

    Returns
    -------
    Path
    """
    p = Path(path)
    fmt = fmt or p.suffix.lower().lstrip(".")
    if fmt not in ("ply", "obj", "glb"):
        raise MeshExportError(f"{p}: mesh export format must be ply, obj or glb, got {fmt!r}")
    P = to_file_frame(mesh.vertices, units=units, up=up)
    N = to_file_frame(mesh.normals, up=up, direction=True)
    comment = f"unlight sim temple, units {units}, {up.upper()}-up, {'with' if uv else 'no'} UVs"
    p.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "ply":
        _write_ply(mesh, p, P, N, uv, comment)
    elif fmt == "obj":
        _write_obj(mesh, p, P, N, uv, comment)
    else:
        _write_glb(mesh, p, P, N, uv)
    return p
