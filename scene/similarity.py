"""Similarity transforms (scale · rotation + translation) between two frames.

A reconstruction (SfM) lives in an arbitrary frame: a similarity of the world. Aligning it
— to ground control points, to a reference calibration, to a mesh — is the least-squares
similarity of Umeyama (1991), "Least-squares estimation of transformation parameters
between two point patterns" (closed form, via the SVD of the cross-covariance). Written
here rather than taken from a library because it is a few lines and we need its exact
degeneracy checks (collinear points leave a rotation about their line free).

Public objects: :class:`Similarity`, :func:`umeyama`, :class:`DegenerateError`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs.camera import Camera
from rigs.errors import UnlightError


class DegenerateError(UnlightError):
    """The points do not fix a similarity (fewer than 3, coincident or on one line)."""


@dataclass(frozen=True)
class Similarity:
    """``x_dst = scale · R @ x_src + t``.

    Attributes
    ----------
    scale : float
    R : (3, 3) rotation (det +1)
    t : (3,) translation
    """

    scale: float
    R: np.ndarray
    t: np.ndarray

    @classmethod
    def identity(cls) -> "Similarity":
        return cls(1.0, np.eye(3), np.zeros(3))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points of the source frame in the destination frame."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return self.scale * p @ self.R.T + self.t

    def matrix(self) -> np.ndarray:
        """The 4×4 matrix of the transform (homogeneous points, column vectors)."""
        M = np.eye(4)
        M[:3, :3] = self.scale * self.R
        M[:3, 3] = self.t
        return M

    def inverse(self) -> "Similarity":
        Ri = self.R.T
        return Similarity(1.0 / self.scale, Ri, -(Ri @ self.t) / self.scale)

    def compose(self, first: "Similarity") -> "Similarity":
        """``self ∘ first``: apply ``first``, then ``self``."""
        return Similarity(self.scale * first.scale, self.R @ first.R, self.scale * self.R @ first.t + self.t)

    def apply_pose(self, world_from_camera: np.ndarray) -> np.ndarray:
        """A camera pose moved to the destination frame (rotation composed, centre mapped;
        the scale moves the centre only — a camera frame stays orthonormal)."""
        M = np.asarray(world_from_camera, dtype=np.float64)
        out = np.eye(4)
        out[:3, :3] = self.R @ M[:3, :3]
        out[:3, 3] = self.apply(M[:3, 3])[0]
        return out

    def apply_camera(self, cam: Camera) -> Camera:
        """``cam`` with its pose in the destination frame (intrinsics unchanged)."""
        return Camera(cam.width, cam.height, cam.K.copy(), self.apply_pose(cam.world_from_camera), cam.dist.copy())

    def to_dict(self) -> dict:
        return {"scale": float(self.scale), "R": [[float(v) for v in r] for r in self.R],
                "t": [float(v) for v in self.t]}


def umeyama(src: np.ndarray, dst: np.ndarray, *, with_scale: bool = True,
            weights: np.ndarray | None = None) -> Similarity:
    """The least-squares similarity taking ``src`` points onto ``dst`` (Umeyama 1991).

    Parameters
    ----------
    src, dst : (N, 3) arrays, N ≥ 3, corresponding points
    with_scale : bool
        False fits a rigid transform (scale 1).
    weights : (N,) array, optional
        Non-negative weights per correspondence.

    Raises
    ------
    DegenerateError
        Fewer than 3 points, non-finite values, or points (nearly) on one line or coincident.
    """
    a = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if len(a) != len(b):
        raise DegenerateError(f"similarity: {len(a)} source points for {len(b)} destination points")
    if len(a) < 3:
        raise DegenerateError(f"similarity: needs at least 3 corresponding points, got {len(a)}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise DegenerateError("similarity: points must be finite")
    w = np.ones(len(a)) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    if len(w) != len(a) or np.any(w < 0) or w.sum() <= 0:
        raise DegenerateError("similarity: weights must be non-negative, one per point, not all zero")
    w = w / w.sum()
    ma, mb = w @ a, w @ b
    A, B = a - ma, b - mb
    for name, X in (("source", A), ("destination", B)):
        s = np.linalg.svd(X * np.sqrt(w)[:, None], compute_uv=False)
        if s[0] <= 1e-12 or s[1] / s[0] < 1e-6:
            raise DegenerateError(f"similarity: the {name} points lie on a line or coincide (a rotation "
                                  "about that line is not fixed): use points that span a plane")
    cov = (B * w[:, None]).T @ A
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_a = float(np.sum(w * np.sum(A * A, axis=1)))
    scale = float(np.trace(np.diag(S) @ D) / var_a) if with_scale else 1.0
    t = mb - scale * R @ ma
    return Similarity(scale, R, t)
