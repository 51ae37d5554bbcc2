"""The poses folder: one camera JSON per registered photo, plus the sparse points.

``unlight scene poses`` (structure-from-motion) and ``unlight scene import`` (an existing
reconstruction) both write it; ``unlight scene build`` reads it::

    POSES/
      <photo file stem>.json   camera JSON (docs/conventions.md, "Cameras"): IMG_0042.CR2 → IMG_0042.json
      points.ply               sparse points (x, y, z float64, red/green/blue uchar), optional
      poses.json               the run's report: {"source", "frame", "photos": {stem: {...}}, ...}

The frame of the poses is whatever the reconstruction gave (``poses.json``'s ``frame``:
``"sfm"`` for an arbitrary similarity of the world, ``"world"`` once aligned to the mesh).

Public objects: :func:`write_poses`, :func:`read_poses`, :func:`write_points_ply`,
:func:`read_points_ply`, :class:`PosesError`, :data:`REPORT`, :data:`POINTS`.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from rigs.camera import Camera, CameraError, camera_from_dict
from rigs.errors import UnlightError
from rigs.files import MAX_MESH_BYTES, read_input_bytes
from rigs.jsonio import read_json, to_jsonable

REPORT = "poses.json"
POINTS = "points.ply"
#: a photo stem that can name a file in the poses folder (no separators, no leading dot)
_STEM = re.compile(r"^[^/\\\0.][^/\\\0]*$")


class PosesError(UnlightError):
    """A poses folder (or what would go in it) is invalid: the file and the reason."""


def _check_stem(stem: str) -> str:
    if not isinstance(stem, str) or not _STEM.match(stem) or stem in (Path(REPORT).stem, Path(POINTS).stem):
        raise PosesError(f"poses: {stem!r} cannot name a camera file (a photo's file stem, not "
                         f"'{Path(REPORT).stem}' or '{Path(POINTS).stem}')")
    return stem


def write_poses(out: str | os.PathLike[str], cameras: dict[str, Camera | dict[str, Any]], *,
                points: np.ndarray | None = None, colors: np.ndarray | None = None,
                report: dict[str, Any] | None = None,
                info: dict[str, dict[str, Any]] | None = None) -> Path:
    """Write a poses folder atomically, file by file (every file complete or absent).

    Parameters
    ----------
    out : path
        The folder (created). Camera files of stems not in ``cameras`` are left alone.
    cameras : {photo stem: Camera or camera dict}
        One camera per registered photo (a dict is validated as a camera JSON first).
    points, colors : (N, 3) float arrays, optional
        Sparse points (world or SfM frame) and their 0..255 colours → ``points.ply``.
    report : dict, optional
        → ``poses.json`` (``photos`` is filled with each stem's ``info``).
    info : {stem: dict}, optional
        Informational keys merged into each camera file (rigs.camera.INFO_KEYS only).

    Returns
    -------
    Path
        The folder.
    """
    from rigs.atomic import atomic_write_json
    from rigs.camera import INFO_KEYS

    out = Path(out)
    docs = {}
    for stem, cam in cameras.items():
        _check_stem(stem)
        d = cam.to_dict() if isinstance(cam, Camera) else dict(cam)
        camera_from_dict(d, f"{stem}.json")  # validate before anything is written
        for k, v in (info or {}).get(stem, {}).items():
            if k not in INFO_KEYS:
                raise PosesError(f"poses: {stem}: {k!r} is not an informational camera key "
                                 f"(one of {', '.join(sorted(INFO_KEYS))})")
            d[k] = v
        docs[stem] = d
    out.mkdir(parents=True, exist_ok=True)
    for stem, d in docs.items():
        atomic_write_json(out / f"{stem}.json", to_jsonable(d))
    if points is not None:
        write_points_ply(out / POINTS, points, colors)
    rep = dict(report or {})
    rep["photos"] = {stem: to_jsonable((info or {}).get(stem, {})) for stem in docs}
    atomic_write_json(out / REPORT, to_jsonable(rep))
    return out


def read_poses(folder: str | os.PathLike[str]) -> dict[str, Camera]:
    """The cameras of a poses folder, by photo stem (sorted); :class:`PosesError` if none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise PosesError(f"{folder}: not a poses folder (no such directory)")
    cams: dict[str, Camera] = {}
    for p in sorted(folder.glob("*.json")):
        if p.name == REPORT:
            continue
        try:
            cams[p.stem] = camera_from_dict(read_json(p, error=PosesError, what="camera file"), str(p))
        except CameraError as exc:
            raise PosesError(str(exc)) from None
    if not cams:
        raise PosesError(f"{folder}: no camera files (<photo stem>.json) in the poses folder")
    return cams


def read_report(folder: str | os.PathLike[str]) -> dict[str, Any]:
    """``poses.json`` of a poses folder ({} when absent)."""
    p = Path(folder) / REPORT
    if not p.exists():
        return {}
    doc = read_json(p, error=PosesError, what="poses report")
    if not isinstance(doc, dict):
        raise PosesError(f"{p}: expected a JSON object")
    return doc


def write_points_ply(path: str | os.PathLike[str], points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """A binary little-endian PLY of points (double x, y, z; uchar red, green, blue), atomically."""
    from rigs.atomic import atomic_write_bytes

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(pts)):
        raise PosesError(f"{path}: points must be finite")
    if colors is None:
        col = np.full((len(pts), 3), 200, np.uint8)
    else:
        col = np.clip(np.asarray(colors, dtype=np.float64).reshape(-1, 3), 0, 255).round().astype(np.uint8)
        if len(col) != len(pts):
            raise PosesError(f"{path}: {len(col)} colours for {len(pts)} points")
    rec = np.empty(len(pts), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
                                     ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rec["x"], rec["y"], rec["z"] = pts.T
    rec["red"], rec["green"], rec["blue"] = col.T
    header = ("ply\nformat binary_little_endian 1.0\ncomment unlight sparse points\n"
              f"element vertex {len(pts)}\nproperty double x\nproperty double y\nproperty double z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    atomic_write_bytes(Path(path), header.encode("ascii") + rec.tobytes())
    return Path(path)


def read_points_ply(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """The points and colours of a :func:`write_points_ply` file: (N, 3) float64, (N, 3) uint8."""
    p = os.fspath(path)
    data = read_input_bytes(p, what="points file", error=PosesError, max_bytes=MAX_MESH_BYTES)
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise PosesError(f"{p}: not a PLY file")
    header = data[:end].decode("ascii", "replace")
    m = re.search(r"element vertex (\d+)", header)
    if "binary_little_endian" not in header or not m or "property double x" not in header:
        raise PosesError(f"{p}: not a points file written by unlight (binary PLY, double x y z, uchar rgb)")
    n = int(m.group(1))
    dt = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    body = data[end + len(b"end_header\n"):]
    if len(body) < n * dt.itemsize:
        raise PosesError(f"{p}: truncated ({len(body)} bytes for {n} points)")
    rec = np.frombuffer(body[: n * dt.itemsize], dtype=dt)
    return (np.stack([rec["x"], rec["y"], rec["z"]], axis=1),
            np.stack([rec["red"], rec["green"], rec["blue"]], axis=1))
