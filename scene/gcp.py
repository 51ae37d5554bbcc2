"""Ground control points: ``gcp.csv``, the surveyed points that tie a reconstruction to the mesh.

A ground control point (GCP) is a target on the building — a printed marker, a sharp stone
corner — whose position is known in the mesh's frame (surveyed with a total station, or read
off the mesh), and which is picked by hand in two or more photos. ``unlight scene build
--gcp gcp.csv`` triangulates each from its picks with the structure-from-motion cameras and
fits the similarity that takes the reconstruction onto the mesh (:mod:`scene.align`).

The file is CSV, one point per row::

    # name, X, Y, Z (the mesh file's frame and units), then photo, u, v picks
    name,X,Y,Z,photo,u,v,photo,u,v
    stylobate_ne,7.5,0.9,-3.5,IMG_0042,1873.2,2210.5,IMG_0043,901.7,2188.0

- ``#`` starts a comment line; blank lines are skipped; a first row whose X is not a number
  is a header;
- ``photo`` is the photo's file stem (``IMG_0042`` for ``IMG_0042.CR2``; a name with an
  extension is accepted and its stem used), the same stem as the poses folder's camera file;
- ``u, v`` are OpenCV pixel coordinates in that photo as shot (x right, y down, the centre of
  the top-left pixel at (0, 0): add −0.5 to a tool that puts it at (0.5, 0.5));
- X, Y, Z are in ``units`` (``m``, ``cm`` or ``mm``) and in the frame of the mesh *file*;
  :mod:`scene.build` moves them to the world frame with the same transform as the mesh.

A bad row is one line naming ``file:line`` and the reason.

Public objects: :class:`GroundControlPoint`, :class:`Pick`, :func:`read_gcp_csv`,
:func:`write_gcp_csv`, :class:`GcpError`, :data:`UNITS`.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rigs.errors import UnlightError

#: unit name → metres
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
MAX_GCP_BYTES = 16 << 20


class GcpError(UnlightError):
    """A gcp.csv is invalid (file:line and the reason)."""


@dataclass(frozen=True)
class Pick:
    """One observation of a GCP: a photo stem and OpenCV pixel coordinates (u, v)."""

    photo: str
    u: float
    v: float


@dataclass(frozen=True)
class GroundControlPoint:
    """A surveyed point and its picks.

    Attributes
    ----------
    name : str
    world : (3,) float64 — metres (after the ``units`` conversion), mesh-file frame
    picks : tuple of Pick
    line : int — the row's line in the file (for messages)
    """

    name: str
    world: np.ndarray
    picks: tuple[Pick, ...]
    line: int = 0


def _num(text: str) -> float | None:
    try:
        v = float(text)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def read_gcp_csv(path: str | os.PathLike[str], *, units: str = "m") -> list[GroundControlPoint]:
    """Read gcp.csv (see the module docstring).

    Parameters
    ----------
    path : the CSV file
    units : ``m``, ``cm`` or ``mm`` — the unit of X, Y, Z

    Raises
    ------
    GcpError
        ``file:line: reason`` — too few fields, a field that is not a finite number, picks
        not in threes, an empty photo name, a duplicate name, no point at all.
    """
    from rigs.files import read_input_bytes

    src = os.fspath(path)
    if units not in UNITS:
        raise GcpError(f"{src}: units must be one of {', '.join(UNITS)}, got {units!r}")
    scale = UNITS[units]
    data = read_input_bytes(src, what="GCP file", error=GcpError, max_bytes=MAX_GCP_BYTES)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise GcpError(f"{src}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    out: list[GroundControlPoint] = []
    seen: dict[str, int] = {}
    first = True
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        row = [f.strip() for f in next(csv.reader([line]))]
        while row and row[-1] == "":
            row.pop()  # a trailing comma
        where = f"{src}:{lineno}"
        if first and len(row) >= 4 and _num(row[1]) is None:
            first = False
            continue  # the header row
        first = False
        if len(row) < 7:
            raise GcpError(f"{where}: expected name, X, Y, Z, then at least one photo, u, v pick; "
                           f"got {len(row)} fields")
        name = row[0]
        if not name:
            raise GcpError(f"{where}: the point has no name")
        xyz = [_num(t) for t in row[1:4]]
        for axis, t, v in zip("XYZ", row[1:4], xyz):
            if v is None:
                raise GcpError(f"{where}: {name}: {axis} = {t!r} is not a finite number")
        rest = row[4:]
        if len(rest) % 3:
            raise GcpError(f"{where}: {name}: picks come in threes (photo, u, v); "
                           f"{len(rest)} fields after X, Y, Z")
        picks = []
        photos: set[str] = set()
        for k in range(0, len(rest), 3):
            photo, tu, tv = rest[k:k + 3]
            if not photo or "/" in photo or "\\" in photo:
                raise GcpError(f"{where}: {name}: pick {k // 3 + 1}: {photo!r} is not a photo stem")
            stem = photo
            u, v = _num(tu), _num(tv)
            if u is None or v is None:
                raise GcpError(f"{where}: {name}: pick {k // 3 + 1} ({photo}): u, v = {tu!r}, {tv!r} "
                               f"are not finite numbers")
            if stem in photos:
                raise GcpError(f"{where}: {name}: photo {photo} is picked twice")
            photos.add(stem)
            picks.append(Pick(stem, float(u), float(v)))
        if name in seen:
            raise GcpError(f"{where}: {name}: duplicate point name (also on line {seen[name]})")
        seen[name] = lineno
        world = np.array(xyz, dtype=np.float64) * scale
        out.append(GroundControlPoint(name, world, tuple(picks), lineno))
    if not out:
        raise GcpError(f"{src}: no ground control points (rows: name, X, Y, Z, photo, u, v, ...)")
    return out


def write_gcp_csv(path: str | os.PathLike[str], gcps: list[GroundControlPoint], *,
                  comment: str | None = None) -> Path:
    """Write gcp.csv atomically (metres; coordinates with full precision)."""
    from rigs.atomic import atomic_write_bytes

    buf = io.StringIO()
    if comment:
        for ln in comment.splitlines():
            buf.write(f"# {ln}\n")
    w = csv.writer(buf, lineterminator="\n")
    most = max((len(g.picks) for g in gcps), default=1)
    w.writerow(["name", "X", "Y", "Z"] + ["photo", "u", "v"] * most)
    for g in gcps:
        row = [g.name] + [repr(float(c)) for c in g.world]
        for p in g.picks:
            row += [p.photo, f"{p.u:.4f}", f"{p.v:.4f}"]
        w.writerow(row)
    atomic_write_bytes(Path(path), buf.getvalue().encode("utf-8"))
    return Path(path)
