"""A reconstruction's frame → the mesh's (world) frame: ground control points, then ICP.

Structure-from-motion gives cameras up to a similarity of the world (scale, rotation,
translation). Three or more ground control points (:mod:`scene.gcp`), each picked in two or
more photos, fix it:

1. **triangulation** — each GCP from its picks with the SfM cameras: the picks are
   undistorted (``cv2.undistortPoints``), the linear DLT (Hartley & Zisserman 2004, *Multiple
   View Geometry*, 2nd ed., §12.2) gives a first point, and a Gauss–Newton refinement of the
   reprojection error through the full camera model (distortion included;
   ``scipy.optimize.least_squares``) the final one;
2. **similarity** — the least-squares similarity of Umeyama (1991) from the triangulated
   points onto the surveyed ones (:func:`scene.similarity.umeyama`; points on a line or
   coincident are refused: a rotation about the line is left free);
3. **check** — per GCP, the residual in metres (aligned triangulation vs survey); per pick,
   the reprojection error in pixels of the *surveyed* point through the *aligned* camera —
   what the solver will see: a photo whose RMS is over the threshold is refused by name, and
   the fit is repeated without it (:func:`align_refusing`: one badly registered photo must
   not bend the alignment of the others);
4. **ICP** (optional) — the aligned sparse points (``POSES/points.ply``) are pulled onto the
   mesh surface (ICP against dense, area-uniform surface samples in a ``scipy.spatial.cKDTree``,
   point-to-plane: each point is paired with its foot on the nearest sample's face plane;
   each iteration keeps the closest ``trim`` fraction of pairs and refits a similarity with
   Umeyama): it corrects the small error GCP picks leave, and its
   before/after RMS distance says how well the reconstruction sits on the mesh.

Public objects: :func:`triangulate`, :func:`align_to_gcps` → :class:`Alignment`,
:func:`align_refusing` (a photo that the fit cannot explain set aside),
:func:`icp_refine` → :class:`IcpResult`, :func:`surface_samples`, :func:`reprojection_errors`,
:class:`AlignError`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rigs.camera import Camera
from rigs.errors import UnlightError
from scene.gcp import GroundControlPoint
from scene.similarity import DegenerateError, Similarity, umeyama


class AlignError(UnlightError):
    """The poses cannot be aligned: too few usable GCPs, degenerate ones, unknown photos."""


def _normalized(cam: Camera, uv: np.ndarray) -> np.ndarray:
    """Undistorted normalised image coordinates (N, 2) of OpenCV pixels (N, 2)."""
    import cv2

    pts = np.asarray(uv, np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(pts, cam.K, cam.dist).reshape(-1, 2)


def triangulate_dlt(cameras: list[Camera], uv: np.ndarray) -> np.ndarray:
    """The linear (DLT) triangulation of one point from ≥ 2 views (Hartley & Zisserman §12.2).

    Parameters
    ----------
    cameras : list of Camera (≥ 2)
    uv : (n, 2) OpenCV pixel coordinates, one per camera

    Returns
    -------
    (3,) float64 — the point in the cameras' frame
    """
    xy = np.vstack([_normalized(c, p) for c, p in zip(cameras, np.asarray(uv, np.float64).reshape(-1, 2))])
    rows = []
    for c, (x, y) in zip(cameras, xy):
        P = c.camera_from_world[:3, :]
        rows += [x * P[2] - P[0], y * P[2] - P[1]]
    A = np.asarray(rows)
    # scale the columns: a reconstruction at 1000 units from its origin is still well conditioned
    s = np.maximum(np.abs(A).max(axis=0), 1e-300)
    _, _, Vt = np.linalg.svd(A / s)
    X = Vt[-1] / s
    return np.asarray(X[:3] / X[3], dtype=np.float64)


def refine_point(cameras: list[Camera], uv: np.ndarray, X0: np.ndarray) -> np.ndarray:
    """Gauss–Newton (Levenberg–Marquardt) refinement of a point's reprojection error."""
    from scipy.optimize import least_squares

    obs = np.asarray(uv, np.float64).reshape(-1, 2)

    def resid(X):
        return np.concatenate([c.project(X)[0][0] - o for c, o in zip(cameras, obs)])

    r = least_squares(resid, np.asarray(X0, np.float64), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return np.asarray(r.x, dtype=np.float64)


@dataclass(frozen=True)
class Triangulated:
    """A GCP triangulated in the reconstruction's frame."""

    name: str
    point: np.ndarray  # (3,) reconstruction frame
    photos: tuple[str, ...]
    reprojection_px: tuple[float, ...]  # of the triangulated point, per pick


#: the widest angle between a GCP's rays must be at least this (rays from one viewpoint — the
#: same camera position under another lighting — meet anywhere along their line)
MIN_RAY_ANGLE_DEG = 2.0


def triangulate(cameras: dict[str, Camera], gcp: GroundControlPoint, *,
                min_ray_angle_deg: float = MIN_RAY_ANGLE_DEG) -> Triangulated:
    """One GCP from its picks (DLT, then refined). Picks in photos with no camera are ignored.

    Raises
    ------
    AlignError
        Fewer than 2 picks in photos that have a camera, rays that meet at less than
        ``min_ray_angle_deg`` (no baseline), or the point behind a camera.
    """
    picks = [p for p in gcp.picks if p.photo in cameras]
    if len(picks) < 2:
        have = ", ".join(p.photo for p in picks) or "none"
        raise AlignError(f"GCP {gcp.name} (line {gcp.line}): needs picks in at least 2 photos with "
                         f"a camera, has {len(picks)} ({have})")
    cams = [cameras[p.photo] for p in picks]
    uv = np.array([[p.u, p.v] for p in picks])
    X = refine_point(cams, uv, triangulate_dlt(cams, uv))
    rays = np.array([X - c.position for c in cams])
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-300)
    widest = float(np.degrees(np.arccos(np.clip((rays @ rays.T).min(), -1.0, 1.0))))
    if not widest >= min_ray_angle_deg:
        raise AlignError(f"GCP {gcp.name} (line {gcp.line}): its rays meet at {widest:.2f}° "
                         f"(< {min_ray_angle_deg:g}°): pick it in photos from viewpoints farther apart")
    depth = np.array([c.project(X)[1][0] for c in cams])
    if np.any(depth <= 0):
        bad = ", ".join(p.photo for p, d in zip(picks, depth) if d <= 0)
        raise AlignError(f"GCP {gcp.name} (line {gcp.line}): triangulates behind the camera of {bad} "
                         f"(a pick in the wrong photo?)")
    err = tuple(float(np.linalg.norm(c.project(X)[0][0] - o)) for c, o in zip(cams, uv))
    return Triangulated(gcp.name, X, tuple(p.photo for p in picks), err)


def reprojection_errors(cameras: dict[str, Camera], gcps: list[GroundControlPoint]
                        ) -> dict[str, list[tuple[str, float]]]:
    """Per photo: (GCP name, |projected surveyed point − pick| px) of the cameras given."""
    out: dict[str, list[tuple[str, float]]] = {}
    for g in gcps:
        for p in g.picks:
            cam = cameras.get(p.photo)
            if cam is None:
                continue
            uv, z = cam.project(g.world)
            e = float(np.linalg.norm(uv[0] - [p.u, p.v])) if z[0] > 0 else float("inf")
            out.setdefault(p.photo, []).append((g.name, e))
    return out


@dataclass
class Alignment:
    """The result of :func:`align_to_gcps`.

    Attributes
    ----------
    similarity : Similarity — reconstruction frame → world
    gcps : per GCP ``{"name", "residual_m", "picks", "triangulation_px"}``
    photos : per photo stem ``{"rms_px", "max_px", "picks"}`` — every surveyed GCP picked in
        it (triangulated or not) through the aligned camera
    skipped : GCPs left out (fewer than 2 usable picks), with the reason
    """

    similarity: Similarity
    gcps: list[dict[str, Any]]
    photos: dict[str, dict[str, Any]]
    skipped: list[str] = field(default_factory=list)

    @property
    def rms_m(self) -> float:
        r = np.array([g["residual_m"] for g in self.gcps])
        return float(np.sqrt(np.mean(r * r))) if len(r) else float("nan")

    def to_dict(self) -> dict[str, Any]:
        return {"similarity": self.similarity.to_dict(), "rms_m": self.rms_m, "gcps": self.gcps,
                "photos": self.photos, "skipped": self.skipped}


def photo_errors(cameras: dict[str, Camera], gcps: list[GroundControlPoint]) -> dict[str, dict[str, Any]]:
    out = {}
    for stem, errs in reprojection_errors(cameras, gcps).items():
        e = np.array([x for _, x in errs])
        out[stem] = {"rms_px": float(np.sqrt(np.mean(e * e))), "max_px": float(e.max()), "picks": len(e)}
    return out


def align_to_gcps(cameras: dict[str, Camera], gcps: list[GroundControlPoint], *,
                  source: str = "gcp") -> Alignment:
    """The similarity taking the reconstruction (``cameras``) onto the surveyed GCPs.

    Parameters
    ----------
    cameras : {photo stem: Camera} in the reconstruction's frame
    gcps : surveyed points (world frame, metres) with their picks
    source : the GCP file's name, for messages

    Raises
    ------
    AlignError
        Fewer than 3 GCPs with ≥ 2 usable picks; the GCPs on a line or coincident.
    """
    tri, skipped = [], []
    for g in gcps:
        try:
            tri.append((g, triangulate(cameras, g)))
        except AlignError as exc:
            skipped.append(str(exc))
    if len(tri) < 3:
        why = f" ({'; '.join(skipped)})" if skipped else ""
        raise AlignError(f"{source}: {len(tri)} GCPs could be triangulated, the alignment needs at "
                         f"least 3{why}")
    src = np.array([t.point for _, t in tri])
    dst = np.array([g.world for g, _ in tri])
    try:
        sim = umeyama(src, dst)
    except DegenerateError as exc:
        names = ", ".join(g.name for g, _ in tri)
        raise AlignError(f"{source}: GCPs {names}: {str(exc).removeprefix('similarity: ')}") from None
    moved = sim.apply(src)
    rows = [{"name": g.name, "residual_m": float(np.linalg.norm(m - g.world)), "picks": len(t.photos),
             "triangulation_px": float(max(t.reprojection_px))} for (g, t), m in zip(tri, moved)]
    aligned = {k: sim.apply_camera(c) for k, c in cameras.items()}
    return Alignment(sim, rows, photo_errors(aligned, gcps), skipped)


def align_refusing(cameras: dict[str, Camera], gcps: list[GroundControlPoint], max_px: float, *,
                   source: str = "gcp") -> tuple[Alignment, dict[str, float]]:
    """:func:`align_to_gcps`, leaving out the photos whose picks the alignment cannot explain.

    A photo with a wrong pose (a bad SfM registration) would bend the fit for all: while the
    worst photo's reprojection RMS is over ``max_px``, the photo without which the others fit
    best is set aside and the fit repeated (as long as 2 photos and 3 GCPs remain, and it
    helps). The result's ``photos`` covers
    every photo (the set-aside ones measured with the final similarity).

    Returns
    -------
    (Alignment, {stem: RMS px} of the photos over ``max_px`` under the final similarity)
    """
    used = dict(cameras)
    al = align_to_gcps(used, gcps, source=source)

    def worst(a: Alignment) -> float:
        return max((v["rms_px"] for v in a.photos.values()), default=0.0)

    while len(used) > 2 and worst(al) > max_px:
        # leave one out: the photo without which the others fit best (the worst-fitting photo
        # is often a good one that the bad one pulled away)
        best = None
        for k in used:
            trial = {q: c for q, c in used.items() if q != k}
            try:
                a = align_to_gcps(trial, gcps, source=source)
            except AlignError:
                continue
            a.photos = {q: v for q, v in a.photos.items() if q != k}
            if best is None or worst(a) < worst(best[1]):
                best = (k, a)
        if best is None or worst(best[1]) >= worst(al):
            break
        used = {q: c for q, c in used.items() if q != best[0]}
        al = best[1]
    aligned = {k: al.similarity.apply_camera(c) for k, c in cameras.items()}
    al.photos = photo_errors(aligned, gcps)
    over = {k: v["rms_px"] for k, v in al.photos.items() if v["rms_px"] > max_px}
    return al, over


def surface_samples(vertices: np.ndarray, faces: np.ndarray, n: int, *, seed: int = 0,
                    return_faces: bool = False):
    """``n`` points uniformly distributed (by area) on a triangle mesh, (n, 3) float64
    (and, with ``return_faces``, the (n,) index of the face each lies on)."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not np.isfinite(area).all() or area.sum() <= 0:
        raise AlignError("mesh: no surface to sample (zero area or non-finite vertices)")
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(F), size=int(n), p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    a, b, c = 1 - s, s * (1 - r2), s * r2
    t = tri[idx]
    pts = a[:, None] * t[:, 0] + b[:, None] * t[:, 1] + c[:, None] * t[:, 2]
    return (pts, idx) if return_faces else pts


@dataclass(frozen=True)
class IcpResult:
    """ICP of the sparse points onto the mesh: the refined similarity and the distances."""

    similarity: Similarity
    rms_before_m: float
    rms_after_m: float
    iterations: int
    points: int
    kept: int

    def to_dict(self) -> dict[str, Any]:
        return {"similarity": self.similarity.to_dict(), "rms_before_m": self.rms_before_m,
                "rms_after_m": self.rms_after_m, "iterations": self.iterations, "points": self.points,
                "kept": self.kept}


def icp_refine(sim: Similarity, points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, *,
               iterations: int = 10, trim: float = 0.8, samples: int = 400_000,
               max_distance_m: float | None = None, seed: int = 0) -> IcpResult:
    """Refine ``sim`` by trimmed point-to-point ICP of ``points`` (reconstruction frame) onto the mesh.

    Parameters
    ----------
    sim : the GCP similarity (reconstruction → world), the starting point
    points : (N, 3) sparse points, reconstruction frame
    vertices, faces : the mesh (world frame)
    iterations : at most this many (stops when the similarity changes by < 1e-9)
    trim : the fraction of closest pairs kept in each fit (the rest: outliers, points off the mesh)
    samples : surface samples in the k-d tree (their spacing bounds the distance resolution)
    max_distance_m : pairs farther than this are never kept (default: 5 × the first median)

    Returns
    -------
    IcpResult — RMS distance (metres) of the kept pairs before and after
    """
    from scipy.spatial import cKDTree

    P = np.asarray(points, np.float64).reshape(-1, 3)
    P = P[np.all(np.isfinite(P), axis=1)]
    if len(P) < 10:
        raise AlignError(f"ICP: needs at least 10 sparse points, got {len(P)}")
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    # sample only the part of the mesh the points can reach (a site mesh has a lot of ground)
    W0 = sim.apply(P)
    lo, hi = W0.min(axis=0), W0.max(axis=0)
    pad = 0.1 * float(np.linalg.norm(hi - lo)) + 0.5
    cen = V[F].mean(axis=1)
    near = np.all((cen >= lo - pad) & (cen <= hi + pad), axis=1)
    Fn = F[near] if near.sum() >= 1 else F
    S, fi = surface_samples(V, Fn, samples, seed=seed, return_faces=True)
    tri = V[Fn]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    N = fn[fi]
    tree = cKDTree(S)
    k = max(3, int(round(trim * len(P))))

    def pairs(s: Similarity) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The kept pairs, their point-to-plane distances and the points' feet on the planes
        (the nearest sample's face plane: the sample spacing does not floor the distance)."""
        W = s.apply(P)
        _, i = tree.query(W)
        off = np.einsum("ij,ij->i", W - S[i], N[i])
        d = np.abs(off)
        order = np.argsort(d)[:k]
        if max_distance_m is not None:
            order = order[d[order] <= max_distance_m]
        return order, d, W - off[:, None] * N[i]

    order, d0, _ = pairs(sim)
    rms_before = float(np.sqrt(np.mean(d0[order] ** 2)))
    cur = sim
    n_it = 0
    for n_it in range(1, iterations + 1):
        order, d, foot = pairs(cur)
        if len(order) < 3:
            break
        step = umeyama(cur.apply(P[order]), foot[order])
        new = step.compose(cur)
        change = float(np.abs(new.matrix() - cur.matrix()).max())
        cur = new
        if change < 1e-9:
            break
    order, d, _ = pairs(cur)
    rms_after = float(np.sqrt(np.mean(d[order] ** 2)))
    return IcpResult(cur, rms_before, rms_after, n_it, len(P), int(len(order)))
