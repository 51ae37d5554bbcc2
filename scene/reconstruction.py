"""Existing reconstructions → our camera JSON: COLMAP (text or binary), OpenSfM, Metashape.

``unlight scene import`` reads a reconstruction made elsewhere and converts every camera to
docs/conventions.md ("Cameras": OpenCV pinhole, pixel centres at integer coordinates,
``world_from_camera``, x right / y down / z forward). What each format says, and what we do:

- **COLMAP** (a model folder: ``cameras``, ``images``, ``points3D`` as ``.txt`` or ``.bin``;
  the layout of COLMAP's ``src/colmap/scene/reconstruction_io.cc``): images store
  ``cam_from_world`` as a unit quaternion (w, x, y, z; Hamilton) and a translation, so
  ``world_from_camera`` is its inverse. COLMAP puts the centre of the top-left pixel at
  (0.5, 0.5): ``cx = cx_colmap − 0.5``, ``cy = cy_colmap − 0.5``. Camera models
  SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV and FULL_OPENCV (with k4 = k5 = k6
  = 0) map to K + ``[k1, k2, p1, p2, k3]`` exactly (COLMAP's OPENCV model is OpenCV's);
  fisheye and the other models are refused with the reason. Each photo's mean reprojection
  error is recomputed from its observations through the converted camera.
- **OpenSfM** ``reconstruction.json`` (a list of reconstructions): ``perspective`` cameras
  (``focal``, ``k1``, ``k2``) and ``brown`` ones (``focal_x``, ``focal_y``, ``c_x``, ``c_y``,
  ``k1``, ``k2``, ``k3``, ``p1``, ``p2``) are in normalised image coordinates: a pixel (u, v)
  is ((u + ½ − w/2)/s, (v + ½ − h/2)/s) with s = max(w, h), so ``fx = focal_x·s`` and
  ``cx = w/2 − ½ + c_x·s``. A shot's ``rotation`` is the axis-angle of the world → camera
  rotation, ``translation`` its translation (x_cam = R·X + t).
- **Metashape** cameras XML (File → Export → Cameras): each sensor's ``calibration`` gives
  ``f``, ``cx``, ``cy`` (offsets from the image centre, in a frame whose top-left pixel centre
  is (0.5, 0.5)), ``b1`` (fx = f + b1), ``b2`` (skew), ``k1..k3`` and ``p1``, ``p2`` — and
  Metashape's p1 multiplies the y-tangential term that OpenCV calls p2 (Agisoft Metashape
  manual, appendix "Camera models": x' = x·(1 + K1r² + …) + P1(r² + 2x²) + 2P2xy), so
  OpenCV ``p1 = P2``, ``p2 = P1``. A camera's ``transform`` is chunk-from-camera (axes as
  OpenCV's); the chunk's own ``transform`` (rotation, translation, scale) takes the chunk to
  the world when present. Cameras that are disabled or were not aligned (no ``transform``)
  are skipped and noted; ``k4`` and ``p3``/``p4`` are refused when non-zero.

Non-square pixels (fx ≠ fy) are kept exactly: the solver needs square pixels, and ``scene
build`` resamples the photos. Every bad input (unknown format, truncated binary model,
an image whose camera id does not exist, NaN poses, two photos with one file stem) is one
:class:`ReconstructionError` line naming the file.

:func:`write_colmap_text` writes our cameras as a COLMAP text model (the inverse mapping),
so a COLMAP model round-trips through camera JSON.

Public objects: :class:`Reconstruction`, :func:`read_reconstruction`, :func:`detect_format`,
:func:`read_colmap`, :func:`read_opensfm`, :func:`read_metashape`, :func:`write_colmap_text`,
:func:`colmap_camera_to_k`, :class:`ReconstructionError`, :data:`FORMATS`.
"""

from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

import numpy as np

from rigs.camera import Camera, CameraError, camera_from_dict
from rigs.errors import UnlightError

FORMATS = ("colmap-text", "colmap-binary", "opensfm", "metashape")
#: the largest reconstruction file read (a 2 GiB points3D.bin is ~30 M points)
MAX_MODEL_BYTES = 2 * 1024 ** 3

#: COLMAP camera models: id → (name, number of parameters) — src/colmap/sensor/models.h
COLMAP_MODELS: dict[int, tuple[str, int]] = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
    4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16), 12: ("SIMPLE_DIVISION", 4), 13: ("DIVISION", 5),
    14: ("SIMPLE_FISHEYE", 3), 15: ("FISHEYE", 4), 16: ("EUCM", 6), 17: ("EQUIRECTANGULAR", 2),
}
_MODEL_BY_NAME = {name: (i, n) for i, (name, n) in COLMAP_MODELS.items()}
#: the models that map exactly to OpenCV's pinhole + [k1, k2, p1, p2, k3]
MAPPED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


class ReconstructionError(UnlightError):
    """A reconstruction cannot be imported: the file and the reason, one line."""


@dataclass
class Reconstruction:
    """Cameras by photo stem, in the reconstruction's own frame, with what we know of them.

    Attributes
    ----------
    format : one of :data:`FORMATS`
    path : str — the file or folder read
    cameras : {photo stem: Camera}
    info : {photo stem: dict} — informational camera keys (``image``, ``model``,
        ``reprojection_px``, ``source``)
    points, colors : (N, 3) float64 / uint8 arrays, or None
    skipped : {name: reason} — photos in the file that got no camera
    notes : list of str
    """

    format: str
    path: str
    cameras: dict[str, Camera]
    info: dict[str, dict[str, Any]] = field(default_factory=dict)
    points: np.ndarray | None = None
    colors: np.ndarray | None = None
    skipped: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------- helpers
def photo_stem(name: str) -> str:
    """The file stem of a photo name as a reconstruction stores it (``a/b/IMG_1.JPG`` → ``IMG_1``;
    Windows separators too)."""
    base = PureWindowsPath(PurePosixPath(str(name)).name).name
    stem = Path(base).stem if Path(base).suffix and len(Path(base).suffix) <= 5 else base
    return stem


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion (w, x, y, z), normalised first."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w ≥ 0, of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2 * math.sqrt(1 + tr)
        q = np.array([s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2 * math.sqrt(1 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2 * math.sqrt(1 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2 * math.sqrt(1 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4])
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def axis_angle_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation of axis-angle vector ``v`` (radians)."""
    v = np.asarray(v, np.float64)
    th = float(np.linalg.norm(v))
    if th < 1e-15:
        return np.eye(3)
    k = v / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """world_from_camera of x_cam = R·X + t."""
    M = np.eye(4)
    M[:3, :3] = R.T
    M[:3, 3] = -R.T @ t
    return M


def _camera(src: str, what: str, w: int, h: int, K: np.ndarray, dist: np.ndarray, M: np.ndarray) -> Camera:
    """A validated Camera; any fault is one line naming the file and the photo."""
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist)) and np.all(np.isfinite(M))):
        raise ReconstructionError(f"{src}: {what}: the pose or intrinsics are not finite (NaN or inf)")
    d = {"width": int(w), "height": int(h), "K": K.tolist(), "world_from_camera": M.tolist(),
         "dist": dist.tolist()}
    try:
        return camera_from_dict(d, f"{src}: {what}")
    except CameraError as exc:
        raise ReconstructionError(str(exc)) from None


def colmap_camera_to_k(model: str, params, src: str = "<camera>") -> tuple[np.ndarray, np.ndarray]:
    """K (our pixel centres) and ``[k1, k2, p1, p2, k3]`` of a COLMAP camera model + params.

    Raises
    ------
    ReconstructionError
        A model that does not map to OpenCV's pinhole + 5 coefficients (fisheye, FOV,
        division, FULL_OPENCV with k4..k6 ≠ 0), or the wrong number of parameters.
    """
    p = [float(v) for v in params]
    if model not in _MODEL_BY_NAME:
        raise ReconstructionError(f"{src}: unknown COLMAP camera model {model!r}")
    n = _MODEL_BY_NAME[model][1]
    if len(p) != n:
        raise ReconstructionError(f"{src}: COLMAP model {model} takes {n} parameters, got {len(p)}")
    dist = np.zeros(5)
    if model == "SIMPLE_PINHOLE":
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    elif model == "PINHOLE":
        fx, fy, cx, cy = p
    elif model == "SIMPLE_RADIAL":
        fx = fy = p[0]
        cx, cy, dist[0] = p[1], p[2], p[3]
    elif model == "RADIAL":
        fx = fy = p[0]
        cx, cy, dist[0], dist[1] = p[1], p[2], p[3], p[4]
    elif model == "OPENCV":
        fx, fy, cx, cy = p[:4]
        dist[:4] = p[4:8]
    elif model == "FULL_OPENCV":
        fx, fy, cx, cy = p[:4]
        dist[:4] = p[4:8]
        dist[4] = p[8]
        if any(p[9:12]):
            raise ReconstructionError(f"{src}: COLMAP FULL_OPENCV camera with k4, k5, k6 = "
                                      f"{p[9]:g}, {p[10]:g}, {p[11]:g} (OpenCV's rational model) does not "
                                      "map to [k1, k2, p1, p2, k3]: re-run the reconstruction with OPENCV")
    else:
        kind = "a fisheye model" if "FISHEYE" in model or model in ("FOV", "EUCM") else "not a pinhole model"
        raise ReconstructionError(f"{src}: COLMAP camera model {model} is {kind} and does not map to "
                                  f"OpenCV's pinhole + [k1, k2, p1, p2, k3] (use one of {', '.join(MAPPED_MODELS)}, "
                                  "or undistort the photos first)")
    K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])
    return K, dist


def _unique_stem(src: str, stems: dict[str, str], name: str) -> str:
    stem = photo_stem(name)
    if stem in stems:
        raise ReconstructionError(f"{src}: photos {stems[stem]!r} and {name!r} have the same file stem "
                                  f"{stem!r} (camera files are named <stem>.json): rename one")
    stems[stem] = name
    return stem


# --------------------------------------------------------------------------- detection
def detect_format(path: str | os.PathLike[str]) -> tuple[str, Path]:
    """(format, the file or folder to read) of a reconstruction path.

    A folder with ``cameras.txt`` + ``images.txt`` is a COLMAP text model, with
    ``cameras.bin`` + ``images.bin`` a binary one (a folder holding ``sparse/0`` or ``0`` is
    looked into); ``reconstruction.json`` (or a folder with one) is OpenSfM; an XML file
    whose root is ``<document>`` with a ``<chunk>`` is Metashape.
    """
    p = Path(path)
    if p.is_dir():
        for d in (p, p / "sparse" / "0", p / "0", p / "sparse"):
            if (d / "cameras.txt").is_file() and (d / "images.txt").is_file():
                return "colmap-text", d
            if (d / "cameras.bin").is_file() and (d / "images.bin").is_file():
                return "colmap-binary", d
        if (p / "reconstruction.json").is_file():
            return "opensfm", p / "reconstruction.json"
        raise ReconstructionError(f"{p}: not a reconstruction folder this reads (a COLMAP model needs "
                                  "cameras.txt + images.txt or cameras.bin + images.bin; OpenSfM a "
                                  "reconstruction.json)")
    if not p.exists():
        raise ReconstructionError(f"{p}: no such reconstruction file or folder")
    if not p.is_file():
        raise ReconstructionError(f"{p}: not a regular file or a folder")
    try:
        with open(p, "rb") as fh:
            head = fh.read(4096)
    except OSError as exc:
        raise ReconstructionError(f"{p}: cannot read: {exc.strerror or exc}") from None
    text = head.lstrip(b"\xef\xbb\xbf").lstrip()
    if text.startswith(b"[") or text.startswith(b"{"):
        return "opensfm", p
    if text.startswith(b"<"):
        if b"<document" in head or b"<chunk" in head:
            return "metashape", p
        raise ReconstructionError(f"{p}: an XML file but not a Metashape cameras export (no <document>/<chunk>)")
    if p.name in ("cameras.txt", "images.txt", "points3D.txt", "cameras.bin", "images.bin", "points3D.bin"):
        return detect_format(p.parent)
    raise ReconstructionError(f"{p}: unknown reconstruction format (expected a COLMAP model folder, an "
                              "OpenSfM reconstruction.json or a Metashape cameras XML)")


def read_reconstruction(path: str | os.PathLike[str]) -> Reconstruction:
    """Detect the format of ``path`` and import it (see the module docstring)."""
    fmt, p = detect_format(path)
    if fmt.startswith("colmap"):
        return read_colmap(p)
    if fmt == "opensfm":
        return read_opensfm(p)
    return read_metashape(p)


# --------------------------------------------------------------------------- COLMAP
def _read_bytes(p: Path, what: str) -> bytes:
    from rigs.files import read_input_bytes

    return read_input_bytes(p, error=ReconstructionError, what=what, max_bytes=MAX_MODEL_BYTES)


def _read_lines(p: Path, what: str) -> list[str]:
    data = _read_bytes(p, what)
    try:
        return data.decode("utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise ReconstructionError(f"{p}: {what} is not UTF-8 text (byte {exc.start}): a binary file "
                                  "named .txt?") from None


class _Bin:
    """A cursor over a binary COLMAP file: every short read is one 'truncated' line."""

    def __init__(self, p: Path, data: bytes):
        self.p, self.data, self.pos = p, data, 0

    def take(self, fmt: str) -> tuple:
        n = struct.calcsize(fmt)
        if self.pos + n > len(self.data):
            raise ReconstructionError(f"{self.p}: truncated COLMAP binary file (ends at byte {len(self.data)}, "
                                      f"needs {self.pos + n})")
        v = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += n
        return v

    def array(self, dtype: np.dtype, count: int) -> np.ndarray:
        n = dtype.itemsize * count
        if count < 0 or self.pos + n > len(self.data):
            raise ReconstructionError(f"{self.p}: truncated COLMAP binary file (ends at byte {len(self.data)}, "
                                      f"needs {self.pos + n})")
        a = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos)
        self.pos += n
        return a

    def cstring(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise ReconstructionError(f"{self.p}: truncated COLMAP binary file (an image name runs past the end)")
        s = self.data[self.pos:end].decode("utf-8", "replace")
        self.pos = end + 1
        return s

    def count(self, what: str, record_min: int) -> int:
        (n,) = self.take("<Q")
        if n * record_min > len(self.data) - self.pos:
            raise ReconstructionError(f"{self.p}: truncated or corrupt COLMAP binary file ({n} {what} "
                                      f"announced, {len(self.data) - self.pos} bytes left)")
        return int(n)


_OBS = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])


def _colmap_cameras_text(p: Path) -> dict[int, tuple[str, int, int, list[float]]]:
    cams = {}
    for ln, line in enumerate(_read_lines(p, "COLMAP cameras file"), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        tok = s.split()
        try:
            cid, model, w, h = int(tok[0]), tok[1], int(tok[2]), int(tok[3])
            params = [float(v) for v in tok[4:]]
        except (IndexError, ValueError):
            raise ReconstructionError(f"{p}: line {ln}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS…") from None
        cams[cid] = (model, w, h, params)
    return cams


def _colmap_cameras_bin(p: Path) -> dict[int, tuple[str, int, int, list[float]]]:
    b = _Bin(p, _read_bytes(p, "COLMAP cameras file"))
    cams = {}
    for _ in range(b.count("cameras", 24)):
        cid, mid, w, h = b.take("<iiQQ")
        if mid not in COLMAP_MODELS:
            raise ReconstructionError(f"{p}: camera {cid}: unknown COLMAP model id {mid} (corrupt file?)")
        name, n = COLMAP_MODELS[mid]
        cams[cid] = (name, int(w), int(h), list(b.take(f"<{n}d")))
    if b.pos != len(b.data):
        raise ReconstructionError(f"{p}: {len(b.data) - b.pos} unexpected bytes after the cameras (corrupt file?)")
    return cams


def _colmap_images_text(p: Path) -> list[tuple[int, np.ndarray, np.ndarray, int, str, np.ndarray]]:
    lines = _read_lines(p, "COLMAP images file")
    out = []
    i = 0
    while i < len(lines):
        s = lines[i].strip()
        i += 1
        if not s or s.startswith("#"):
            continue
        tok = s.split()
        try:
            iid = int(tok[0])
            q = np.array([float(v) for v in tok[1:5]])
            t = np.array([float(v) for v in tok[5:8]])
            cid = int(tok[8])
            name = " ".join(tok[9:])
            if not name or q.size != 4 or t.size != 3:
                raise ValueError
        except (IndexError, ValueError):
            raise ReconstructionError(f"{p}: line {i}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME") from None
        pts = lines[i].split() if i < len(lines) else []
        i += 1
        if len(pts) % 3:
            raise ReconstructionError(f"{p}: line {i}: POINTS2D must be triples X Y POINT3D_ID")
        try:
            obs = np.array([(float(pts[k]), float(pts[k + 1]), int(pts[k + 2])) for k in range(0, len(pts), 3)],
                           dtype=_OBS)
        except ValueError:
            raise ReconstructionError(f"{p}: line {i}: POINTS2D must be numbers X Y POINT3D_ID") from None
        out.append((iid, q, t, cid, name, obs))
    return out


def _colmap_images_bin(p: Path) -> list[tuple[int, np.ndarray, np.ndarray, int, str, np.ndarray]]:
    b = _Bin(p, _read_bytes(p, "COLMAP images file"))
    out = []
    for _ in range(b.count("images", 69)):
        iid, qw, qx, qy, qz, tx, ty, tz, cid = b.take("<I7dI")
        name = b.cstring()
        (n2,) = b.take("<Q")
        obs = b.array(_OBS, int(n2)).copy()
        out.append((iid, np.array([qw, qx, qy, qz]), np.array([tx, ty, tz]), cid, name, obs))
    if b.pos != len(b.data):
        raise ReconstructionError(f"{p}: {len(b.data) - b.pos} unexpected bytes after the images (corrupt file?)")
    return out


def _colmap_points_text(p: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ids, xyz, rgb = [], [], []
    for ln, line in enumerate(_read_lines(p, "COLMAP points3D file"), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        tok = s.split()
        try:
            ids.append(int(tok[0]))
            xyz.append([float(v) for v in tok[1:4]])
            rgb.append([int(v) for v in tok[4:7]])
            if len(xyz[-1]) != 3 or len(rgb[-1]) != 3:
                raise ValueError
        except (IndexError, ValueError):
            raise ReconstructionError(f"{p}: line {ln}: expected POINT3D_ID X Y Z R G B ERROR TRACK…") from None
    return (np.array(ids, np.int64), np.array(xyz, np.float64).reshape(-1, 3),
            np.array(rgb, np.float64).reshape(-1, 3))


def _colmap_points_bin(p: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    b = _Bin(p, _read_bytes(p, "COLMAP points3D file"))
    n = b.count("points", 43)
    ids, xyz, rgb = np.empty(n, np.int64), np.empty((n, 3)), np.empty((n, 3))
    for k in range(n):
        pid, x, y, z, r, g, bl, _err, tl = b.take("<Q3d3BdQ")
        ids[k], xyz[k], rgb[k] = pid, (x, y, z), (r, g, bl)
        b.array(np.dtype("<u4"), 2 * int(tl))
    if b.pos != len(b.data):
        raise ReconstructionError(f"{p}: {len(b.data) - b.pos} unexpected bytes after the points (corrupt file?)")
    return ids, xyz, rgb


def read_colmap(folder: str | os.PathLike[str]) -> Reconstruction:
    """A COLMAP model folder (``.txt`` or ``.bin``; ``points3D`` optional)."""
    d = Path(folder)
    binary = (d / "cameras.bin").is_file() and not (d / "cameras.txt").is_file()
    ext = ".bin" if binary else ".txt"
    cams_raw = (_colmap_cameras_bin if binary else _colmap_cameras_text)(d / f"cameras{ext}")
    images = (_colmap_images_bin if binary else _colmap_images_text)(d / f"images{ext}")
    pfile = d / f"points3D{ext}"
    if pfile.is_file():
        pids, xyz, rgb = (_colmap_points_bin if binary else _colmap_points_text)(pfile)
    else:
        pids, xyz, rgb = np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    if not np.all(np.isfinite(xyz)):
        raise ReconstructionError(f"{pfile}: points with NaN or infinite coordinates")
    order = np.argsort(pids)
    pids_sorted = pids[order]
    src_i = str(d / f"images{ext}")
    converted: dict[int, tuple[np.ndarray, np.ndarray, int, int, str]] = {}
    rec = Reconstruction("colmap-binary" if binary else "colmap-text", str(d), {})
    stems: dict[str, str] = {}
    for iid, q, t, cid, name, obs in images:
        if cid not in cams_raw:
            raise ReconstructionError(f"{src_i}: image {iid} ({name}) uses camera {cid}, which "
                                      f"{d / f'cameras{ext}'} does not define")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))) or np.linalg.norm(q) < 1e-12:
            raise ReconstructionError(f"{src_i}: image {iid} ({name}): the pose is not finite (NaN or inf) "
                                      "or its quaternion is zero")
        if cid not in converted:
            model, w, h, params = cams_raw[cid]
            K, dist = colmap_camera_to_k(model, params, f"{d / f'cameras{ext}'}: camera {cid}")
            converted[cid] = (K, dist, w, h, model)
        K, dist, w, h, model = converted[cid]
        stem = _unique_stem(src_i, stems, name)
        cam = _camera(src_i, f"image {iid} ({name})", w, h, K, dist, _pose(quat_to_matrix(q), t))
        rec.cameras[stem] = cam
        info: dict[str, Any] = {"image": name, "model": f"colmap {model}", "source": f"{rec.format} {d}"}
        seen = obs[obs["id"] >= 0] if len(obs) else obs
        if len(seen) and len(pids_sorted):
            k = np.searchsorted(pids_sorted, seen["id"])
            k = np.clip(k, 0, len(pids_sorted) - 1)
            ok = pids_sorted[k] == seen["id"]
            if np.any(ok):
                X = xyz[order[k[ok]]]
                uv, z = cam.project(X)
                meas = np.stack([seen["x"][ok], seen["y"][ok]], axis=1) - 0.5  # COLMAP → our pixel centres
                good = z > 0
                if np.any(good):
                    err = np.linalg.norm(uv[good] - meas[good], axis=1)
                    info["reprojection_px"] = float(np.mean(err))
                    info["points"] = int(good.sum())
        rec.info[stem] = info
    if not rec.cameras:
        raise ReconstructionError(f"{src_i}: the COLMAP model has no registered images")
    if len(xyz):
        rec.points, rec.colors = xyz, rgb
    return rec


def write_colmap_text(cameras: dict[str, Camera], folder: str | os.PathLike[str], points: Any = None, *,
                      names: dict[str, str] | None = None) -> Path:
    """Write cameras (by photo stem) as a COLMAP text model: cameras.txt, images.txt, points3D.txt.

    Parameters
    ----------
    cameras : {stem: Camera}
    folder : path — created; the three files are written atomically
    points : (N, 3) array, or (points, colors) with colours 0..255, optional → points3D.txt
        (empty tracks)
    names : {stem: image name}, optional — the NAME column (default ``<stem>.jpg``)

    The model chosen per camera is the simplest that holds it exactly: PINHOLE without
    distortion, SIMPLE_RADIAL / RADIAL when fx = fy and only k1 (k2) are set, OPENCV when
    k3 = 0, else FULL_OPENCV; cameras with equal intrinsics share one COLMAP camera.
    Raises :class:`ReconstructionError` for a camera with skew (COLMAP has no skew).
    """
    from rigs.atomic import atomic_write_text

    out = Path(folder)
    cam_lines, img_lines = [], []
    ids: dict[tuple, int] = {}
    for k, (stem, cam) in enumerate(cameras.items(), 1):
        if cam.K[0, 1] != 0:
            raise ReconstructionError(f"{stem}: camera has skew {cam.K[0, 1]:g}, which COLMAP cannot store")
        fx, fy, cx, cy = cam.fx, cam.fy, cam.cx + 0.5, cam.cy + 0.5
        k1, k2, p1, p2, k3 = (float(v) for v in cam.dist)
        if not np.any(cam.dist):
            model, params = "PINHOLE", [fx, fy, cx, cy]
        elif fx == fy and p1 == p2 == k3 == 0 and k2 == 0:
            model, params = "SIMPLE_RADIAL", [fx, cx, cy, k1]
        elif fx == fy and p1 == p2 == k3 == 0:
            model, params = "RADIAL", [fx, cx, cy, k1, k2]
        elif k3 == 0:
            model, params = "OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2]
        else:
            model, params = "FULL_OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]
        key = (model, cam.width, cam.height, *params)
        if key not in ids:
            ids[key] = len(ids) + 1
            cam_lines.append(f"{ids[key]} {model} {cam.width} {cam.height} " + " ".join(repr(float(v)) for v in params))
        cfw = np.linalg.inv(cam.world_from_camera)
        q = matrix_to_quat(cfw[:3, :3])
        t = cfw[:3, 3]
        name = (names or {}).get(stem, f"{stem}.jpg")
        img_lines.append(f"{k} " + " ".join(repr(float(v)) for v in (*q, *t)) + f" {ids[key]} {name}")
        img_lines.append("")
    pts_lines = []
    if points is not None:
        if isinstance(points, tuple):
            P, C = np.asarray(points[0], np.float64).reshape(-1, 3), np.asarray(points[1]).reshape(-1, 3)
        else:
            P = np.asarray(points, np.float64).reshape(-1, 3)
            C = np.full(P.shape, 200)
        for i, (p, c) in enumerate(zip(P, np.clip(np.round(C), 0, 255).astype(int)), 1):
            pts_lines.append(f"{i} {p[0]!r} {p[1]!r} {p[2]!r} {c[0]} {c[1]} {c[2]} 0")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "cameras.txt", "# Camera list with one line of data per camera:\n"
                      "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
                      f"# Number of cameras: {len(cam_lines)}\n" + "".join(s + "\n" for s in cam_lines))
    atomic_write_text(out / "images.txt", "# Image list with two lines of data per image:\n"
                      "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
                      "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
                      f"# Number of images: {len(cameras)}\n" + "".join(s + "\n" for s in img_lines))
    atomic_write_text(out / "points3D.txt", "# 3D point list with one line of data per point:\n"
                      "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
                      f"# Number of points: {len(pts_lines)}\n" + "".join(s + "\n" for s in pts_lines))
    return out


# --------------------------------------------------------------------------- OpenSfM
def _num(src: str, where: str, d: dict, key: str, default: float | None = None) -> float:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ReconstructionError(f"{src}: {where}: {key!r} must be a number, got {v!r}")
    return float(v)


def read_opensfm(path: str | os.PathLike[str]) -> Reconstruction:
    """An OpenSfM ``reconstruction.json`` (all its reconstructions; perspective and brown cameras)."""
    from rigs.jsonio import read_json

    p = Path(path)
    src = str(p)
    doc = read_json(p, error=ReconstructionError, what="OpenSfM reconstruction", expect=(list, dict),
                    max_bytes=MAX_MODEL_BYTES)
    recs = doc if isinstance(doc, list) else [doc]
    rec = Reconstruction("opensfm", src, {})
    stems: dict[str, str] = {}
    pts, cols = [], []
    for ri, r in enumerate(recs):
        if not isinstance(r, dict) or not isinstance(r.get("cameras"), dict) or not isinstance(r.get("shots"), dict):
            raise ReconstructionError(f"{src}: reconstruction {ri}: expected an object with 'cameras' and 'shots'")
        cams: dict[str, tuple[int, int, np.ndarray, np.ndarray, str]] = {}
        for cid, c in r["cameras"].items():
            where = f"camera {cid!r}"
            if not isinstance(c, dict):
                raise ReconstructionError(f"{src}: {where}: expected an object")
            kind = c.get("projection_type", "perspective")
            w, h = c.get("width"), c.get("height")
            if not isinstance(w, int) or not isinstance(h, int) or w <= 0 or h <= 0:
                raise ReconstructionError(f"{src}: {where}: width and height must be positive integers")
            s = float(max(w, h))
            dist = np.zeros(5)
            if kind == "perspective":
                fx = fy = _num(src, where, c, "focal") * s
                cx, cy = w / 2 - 0.5, h / 2 - 0.5
                dist[0], dist[1] = _num(src, where, c, "k1", 0.0), _num(src, where, c, "k2", 0.0)
            elif kind == "brown":
                fx = _num(src, where, c, "focal_x") * s
                fy = _num(src, where, c, "focal_y", c.get("focal_x")) * s
                cx = w / 2 - 0.5 + _num(src, where, c, "c_x", 0.0) * s
                cy = h / 2 - 0.5 + _num(src, where, c, "c_y", 0.0) * s
                dist[:] = [_num(src, where, c, k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")]
            else:
                raise ReconstructionError(f"{src}: {where}: OpenSfM projection type {kind!r} does not map to "
                                          "OpenCV's pinhole (only 'perspective' and 'brown' do)")
            K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
            cams[cid] = (w, h, K, dist, kind)
        for name, sh in r["shots"].items():
            where = f"shot {name!r}"
            if not isinstance(sh, dict):
                raise ReconstructionError(f"{src}: {where}: expected an object")
            cid = sh.get("camera")
            if cid not in cams:
                raise ReconstructionError(f"{src}: {where} uses camera {cid!r}, which the reconstruction does "
                                          "not define")
            try:
                rv = np.array(sh["rotation"], np.float64).reshape(3)
                tv = np.array(sh["translation"], np.float64).reshape(3)
            except (KeyError, TypeError, ValueError):
                raise ReconstructionError(f"{src}: {where}: 'rotation' and 'translation' must be 3 numbers "
                                          "each") from None
            w, h, K, dist, kind = cams[cid]
            if not (np.all(np.isfinite(rv)) and np.all(np.isfinite(tv))):
                raise ReconstructionError(f"{src}: {where}: the pose is not finite (NaN or inf)")
            stem = _unique_stem(src, stems, name)
            rec.cameras[stem] = _camera(src, where, w, h, K, dist, _pose(axis_angle_to_matrix(rv), tv))
            rec.info[stem] = {"image": name, "model": f"opensfm {kind}", "source": f"opensfm {src}"}
        for pid, pt in (r.get("points") or {}).items():
            try:
                xyz = np.array(pt["coordinates"], np.float64).reshape(3)
            except (KeyError, TypeError, ValueError):
                raise ReconstructionError(f"{src}: point {pid!r}: 'coordinates' must be 3 numbers") from None
            if not np.all(np.isfinite(xyz)):
                raise ReconstructionError(f"{src}: point {pid!r}: coordinates are not finite")
            pts.append(xyz)
            cols.append(np.array(pt.get("color", [200, 200, 200]), np.float64).reshape(3))
    if not rec.cameras:
        raise ReconstructionError(f"{src}: the OpenSfM reconstruction has no shots")
    if pts:
        rec.points, rec.colors = np.array(pts), np.array(cols)
    return rec


# --------------------------------------------------------------------------- Metashape
def _floats(src: str, el, what: str, n: int) -> np.ndarray:
    try:
        v = np.array([float(x) for x in (el.text or "").split()], np.float64)
    except ValueError:
        raise ReconstructionError(f"{src}: {what}: expected {n} numbers") from None
    if v.size != n:
        raise ReconstructionError(f"{src}: {what}: expected {n} numbers, got {v.size}")
    if not np.all(np.isfinite(v)):
        raise ReconstructionError(f"{src}: {what}: not finite (NaN or inf)")
    return v


def read_metashape(path: str | os.PathLike[str]) -> Reconstruction:
    """A Metashape (PhotoScan) cameras XML: frame sensors, aligned and enabled cameras."""
    import xml.etree.ElementTree as ET

    p = Path(path)
    src = str(p)
    data = _read_bytes(p, "Metashape cameras XML")
    if b"<!DOCTYPE" in data or b"<!ENTITY" in data:
        raise ReconstructionError(f"{src}: XML with a DOCTYPE/ENTITY declaration is refused (not a Metashape export)")
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise ReconstructionError(f"{src}: not well-formed XML ({exc})") from None
    chunk = root if root.tag == "chunk" else root.find("chunk")
    if chunk is None:
        raise ReconstructionError(f"{src}: no <chunk> in the Metashape document")
    rec = Reconstruction("metashape", src, {})
    sensors: dict[str, tuple[int, int, np.ndarray, np.ndarray] | str] = {}
    for s in chunk.iter("sensor"):
        sid = s.get("id", "?")
        where = f"sensor {sid}"
        if s.get("type", "frame") != "frame":
            sensors[sid] = f"sensor type {s.get('type')!r} is not a frame (pinhole) camera"
            continue
        cal = s.find("calibration")
        if cal is None:
            sensors[sid] = "the sensor has no calibration"
            continue
        res = cal.find("resolution") if cal.find("resolution") is not None else s.find("resolution")
        try:
            w, h = int(res.get("width")), int(res.get("height"))  # type: ignore[union-attr,arg-type]
        except (AttributeError, TypeError, ValueError):
            raise ReconstructionError(f"{src}: {where}: no <resolution width= height=>") from None

        def val(tag: str, default: float = 0.0) -> float:
            el = cal.find(tag)  # noqa: B023 - used inside this iteration only
            if el is None:
                return default
            try:
                v = float(el.text or "")
            except ValueError:
                raise ReconstructionError(f"{src}: {where}: <{tag}> is not a number") from None
            if not math.isfinite(v):
                raise ReconstructionError(f"{src}: {where}: <{tag}> is not finite")
            return v

        if cal.find("f") is None and cal.find("fx") is not None:  # PhotoScan 1.x: fx, fy, absolute cx, cy
            fx, fy = val("fx"), val("fy")
            cx, cy = val("cx") - 0.5, val("cy") - 0.5
            skew = val("skew")
        else:
            f = val("f")
            fx, fy, skew = f + val("b1"), f, val("b2")
            cx, cy = w / 2 + val("cx") - 0.5, h / 2 + val("cy") - 0.5
        for tag in ("k4", "p3", "p4"):
            if val(tag) != 0:
                raise ReconstructionError(f"{src}: {where}: <{tag}> = {val(tag):g} has no OpenCV "
                                          "[k1, k2, p1, p2, k3] equivalent")
        dist = np.array([val("k1"), val("k2"), val("p2"), val("p1"), val("k3")])  # Metashape P1 ↔ OpenCV p2
        K = np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        sensors[sid] = (w, h, K, dist)
    # the chunk's transform: world = scale · R · chunk + t
    S = np.eye(4)
    ct = chunk.find("transform")
    if ct is not None:
        R = np.eye(3)
        t = np.zeros(3)
        scale = 1.0
        if ct.find("rotation") is not None:
            R = _floats(src, ct.find("rotation"), "chunk <transform><rotation>", 9).reshape(3, 3)
        if ct.find("translation") is not None:
            t = _floats(src, ct.find("translation"), "chunk <transform><translation>", 3)
        if ct.find("scale") is not None:
            scale = float(_floats(src, ct.find("scale"), "chunk <transform><scale>", 1)[0])
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or scale <= 0:
            raise ReconstructionError(f"{src}: the chunk transform is not a similarity (rotation, scale > 0)")
        S[:3, :3] = scale * R
        S[:3, 3] = t
    stems: dict[str, str] = {}
    cameras_el = chunk.find("cameras")
    for c in (cameras_el.iter("camera") if cameras_el is not None else []):
        label = c.get("label") or c.get("id") or "?"
        where = f"camera {label!r}"
        if c.get("enabled", "true").lower() in ("false", "0"):
            rec.skipped[label] = "disabled in Metashape"
            continue
        tr = c.find("transform")
        if tr is None:
            rec.skipped[label] = "not aligned (no transform)"
            continue
        sid = c.get("sensor_id", "0")
        if sid not in sensors:
            raise ReconstructionError(f"{src}: {where} uses sensor {sid}, which the document does not define")
        if isinstance(sensors[sid], str):
            rec.skipped[label] = str(sensors[sid])
            continue
        w, h, K, dist = sensors[sid]  # type: ignore[misc]
        M = S @ _floats(src, tr, f"{where} <transform>", 16).reshape(4, 4)
        A = M[:3, :3]
        det = np.linalg.det(A)
        if not det > 0:
            raise ReconstructionError(f"{src}: {where}: the transform is not a proper similarity (det {det:g})")
        M[:3, :3] = A / det ** (1 / 3)
        stem = _unique_stem(src, stems, label)
        rec.cameras[stem] = _camera(src, where, w, h, K, dist, M)
        rec.info[stem] = {"image": label, "model": "metashape frame", "source": f"metashape {src}"}
    for label, why in rec.skipped.items():
        rec.notes.append(f"{label}: skipped ({why})")
    if not rec.cameras:
        raise ReconstructionError(f"{src}: no aligned, enabled frame cameras in the Metashape document")
    return rec
