"""The camera JSON of docs/conventions.md ("Cameras"): OpenCV pinhole, world_from_camera pose.

``{"width": W, "height": H, "K": [[fx,0,cx],[0,fy,cy],[0,0,1]], "dist": [k1,k2,p1,p2,k3]
(optional), "world_from_camera": 4x4 row-major}``. Camera axes: x right, y down, z forward;
pixel centres at integer coordinates, (0, 0) the centre of the top-left pixel. World frame:
right-handed, metres, +Y up.

Public objects
--------------
- :class:`Camera` — validated camera with :meth:`Camera.project` and :meth:`Camera.rays`
- :func:`load_camera`, :func:`look_at`
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from rigs.errors import UnlightError
from rigs.jsonio import read_json


#: the largest image side a camera JSON may give (a 1-gigapixel frame is 32768 × 32768)
MAX_IMAGE_SIDE = 65536
#: informational keys a camera JSON may carry beside the model (written by ``calibrate
#: intrinsics``, ``scene poses`` and ``scene import``: how the camera was measured); they are
#: accepted and ignored on reading — any other unknown key is refused
INFO_KEYS = frozenset({"rms_px", "views", "rejected", "board", "reprojection_px", "source", "image",
                       "model", "notes", "points"})


class CameraError(UnlightError):
    """A camera JSON is invalid (file, key, reason)."""


@dataclass(frozen=True)
class Camera:
    """An OpenCV pinhole camera with its pose.

    Attributes
    ----------
    width, height : int
        Image size in pixels.
    K : (3, 3) float64 array
        Intrinsics; pixel centres at integer coordinates.
    world_from_camera : (4, 4) float64 array
        Rigid transform, camera axes x right, y down, z forward.
    dist : (5,) float64 array
        OpenCV distortion k1, k2, p1, p2, k3 (zeros when absent).
    """

    width: int
    height: int
    K: np.ndarray
    world_from_camera: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def position(self) -> np.ndarray:
        return self.world_from_camera[:3, 3].copy()

    @property
    def camera_from_world(self) -> np.ndarray:
        return np.linalg.inv(self.world_from_camera)

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points to pixels (no distortion applied when dist is zero).

        Parameters
        ----------
        points_world : (N, 3) array, metres

        Returns
        -------
        pixels : (N, 2) float64, OpenCV pixel coordinates (x right, y down)
        depth : (N,) float64, z in the camera frame (metres; ≤ 0 is behind the camera)
        """
        p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        cfw = self.camera_from_world
        pc = p @ cfw[:3, :3].T + cfw[:3, 3]
        return self.project_camera_frame(pc), pc[:, 2]

    def project_camera_frame(self, points_camera: np.ndarray) -> np.ndarray:
        """OpenCV pixels (N, 2) of camera-frame points (N, 3), distortion applied."""
        pc = np.asarray(points_camera, dtype=np.float64).reshape(-1, 3)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = pc[:, 0] / z, pc[:, 1] / z
        if np.any(self.dist):
            k1, k2, p1, p2, k3 = self.dist
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 ** 3
            x, y = (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                    y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
        u = self.fx * x + self.K[0, 1] * y + self.cx
        v = self.fy * y + self.cy
        return np.stack([u, v], axis=1)

    def rays(self, pixels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World-space rays through pixel coordinates (default: every pixel centre).

        Returns
        -------
        origin : (3,) float64, the camera centre (world)
        directions : (N, 3) float64 unit vectors (world), row-major pixel order
        """
        if pixels is None:
            jj, ii = np.meshgrid(np.arange(self.width), np.arange(self.height))
            pixels = np.stack([jj.ravel(), ii.ravel()], axis=1).astype(np.float64)
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        y = (pixels[:, 1] - self.cy) / self.fy
        x = (pixels[:, 0] - self.cx - self.K[0, 1] * y) / self.fx
        d = np.stack([x, y, np.ones_like(x)], axis=1)
        d = d @ self.world_from_camera[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return self.position, d

    def to_dict(self) -> dict[str, Any]:
        d = {
            "width": int(self.width),
            "height": int(self.height),
            "K": [[float(v) for v in row] for row in self.K],
            "world_from_camera": [[float(v) for v in row] for row in self.world_from_camera],
        }
        if np.any(self.dist):
            d["dist"] = [float(v) for v in self.dist]
        return d

    def scaled(self, factor: float) -> "Camera":
        """The same camera at ``factor`` × the resolution (pixel-centre convention kept)."""
        w, h = round(self.width * factor), round(self.height * factor)
        sx, sy = w / self.width, h / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = (self.cx + 0.5) * sx - 0.5
        K[1, 2] = (self.cy + 0.5) * sy - 0.5
        return Camera(w, h, K, self.world_from_camera.copy(), self.dist.copy())


def camera_from_dict(d: Any, source: str = "<camera>") -> Camera:
    """Validate a camera JSON object (see module docstring)."""

    def fail(key: str, reason: str) -> CameraError:
        return CameraError(f"{source}: {key}: {reason}")

    if not isinstance(d, dict):
        raise CameraError(f"{source}: expected a JSON object, got {type(d).__name__}")
    allowed = {"width", "height", "K", "dist", "world_from_camera"}
    for k in d:
        if k not in allowed and k not in INFO_KEYS:
            raise fail(k, f"unknown key (expected one of: {', '.join(sorted(allowed))})")
    for k in ("width", "height", "K", "world_from_camera"):
        if k not in d:
            raise fail(k, "missing required key")
    w, h = d["width"], d["height"]
    for k, v in (("width", w), ("height", h)):
        if isinstance(v, bool) or not isinstance(v, int) or not 0 < v <= MAX_IMAGE_SIDE:
            raise fail(k, f"expected a positive integer <= {MAX_IMAGE_SIDE}, got {v!r}")
    try:
        K = np.array(d["K"], dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise fail("K", "expected a 3x3 array of numbers") from None
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise fail("K", f"expected a finite 3x3 array, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise fail("K", "fx and fy must be > 0")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise fail("K", "expected [[fx,s,cx],[0,fy,cy],[0,0,1]]")
    try:
        M = np.array(d["world_from_camera"], dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise fail("world_from_camera", "expected a 4x4 array of numbers") from None
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise fail("world_from_camera", f"expected a finite 4x4 array, got shape {M.shape}")
    R = M[:3, :3]
    if not np.allclose(M[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-5) \
            or np.linalg.det(R) < 0:
        raise fail("world_from_camera", "expected a rigid transform (rotation + translation)")
    dist = np.zeros(5)
    if d.get("dist") is not None:
        try:
            dv = np.array(d["dist"], dtype=np.float64).ravel()
        except (TypeError, ValueError, OverflowError):
            raise fail("dist", "expected [k1, k2, p1, p2, k3]") from None
        if dv.size not in (4, 5) or not np.all(np.isfinite(dv)):
            raise fail("dist", f"expected 4 or 5 finite numbers, got {dv.size}")
        dist[: dv.size] = dv
    return Camera(int(w), int(h), K, M, dist)


def load_camera(path: str | os.PathLike[str]) -> Camera:
    """Load and validate a camera JSON file; :class:`CameraError` names the file and key."""
    src = os.fspath(path)
    return camera_from_dict(read_json(path, error=CameraError, what="camera file"), src)


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 1.0, 0.0)) -> np.ndarray:
    """world_from_camera for a camera at ``eye`` looking at ``target`` (OpenCV axes)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)  # right = forward × up in a right-handed, y-up world... with y down:
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: view direction parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # down
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = x, y, z, eye
    return M


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """K for a centred principal point and a horizontal field of view (square pixels)."""
    fx = width / (2 * math.tan(math.radians(hfov_deg) / 2))
    return np.array([[fx, 0, (width - 1) / 2], [0, fx, (height - 1) / 2], [0, 0, 1]])
