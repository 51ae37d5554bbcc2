"""Ground control points on the virtual temple, and their picks in given cameras.

What a field team does with a total station and a mouse, the virtual world does exactly:
:func:`temple_gcps` places a dozen and a half well-spread targets on the temple's surface —
the corners of the bottom step and of the stylobate, the bases of the columns at the middle
of each side, the cornice's corners, both pediment apexes — each snapped to a vertex of the
mesh, so it lies on the surface; :func:`gcp_picks` projects each through each given (true)
camera, keeps the picks that camera really sees (inside the frame, in front, and not hidden:
a ray from the camera centre to the point hits nothing closer, tested against every triangle
with the Möller–Trumbore test), and adds Gaussian noise (0.3 px by default: a person clicking
on a target). :func:`write_temple_gcp_csv` writes the result as ``gcp.csv``
(:mod:`scene.gcp`).

Public objects: :func:`temple_gcps`, :func:`visible`, :func:`gcp_picks`,
:func:`write_temple_gcp_csv`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from rigs.camera import Camera
from scene.gcp import GroundControlPoint, Pick, write_gcp_csv

PICK_NOISE_PX = 0.3


def temple_gcps(mesh) -> list[tuple[str, np.ndarray]]:
    """(name, world point) of the temple's targets, each a vertex of ``mesh`` (sim.building.Mesh)."""
    info = mesh.info
    D = info["dimensions"]
    sx, sz, sd, sh, ns = D["stylobate_x"], D["stylobate_z"], D["step_depth"], D["step_height"], D["steps"]
    y_sty = info["stylobate_height_m"]
    ex = (ns - 1) * sd
    cand: list[tuple[str, tuple[float, float, float]]] = []
    for nx, x in (("e", 1.0), ("w", -1.0)):
        for nz, z in (("s", 1.0), ("n", -1.0)):
            cand.append((f"step_{nz}{nx}", (x * (sx / 2 + ex), sh, z * (sz / 2 + ex))))
            cand.append((f"stylobate_{nz}{nx}", (x * sx / 2, y_sty, z * sz / 2)))
    xc, zc = info["footprint_half_m"]
    xc -= D["roof_overhang"]
    zc -= D["roof_overhang"]
    y_co = info["cornice_top_m"]
    for nx, x in (("e", 1.0), ("w", -1.0)):
        for nz, z in (("s", 1.0), ("n", -1.0)):
            cand.append((f"cornice_{nz}{nx}", (x * xc, y_co, z * zc)))
    import math

    tp = math.tan(math.radians(D["roof_pitch_deg"]))
    xp = info["tympanum_x_m"]
    for nx, x in (("e", 1.0), ("w", -1.0)):
        cand.append((f"pediment_{nx}", (x * xp, y_co + zc * tp, 0.0)))
    # column bases at the middle of each side, on the outward face of the shaft
    cols = np.array(info["column_positions"])
    r = D["shaft_radius"]
    for name, sel, out in (("column_s", np.argmax(cols[:, 1]), (0, 1)), ("column_n", np.argmin(cols[:, 1]), (0, -1)),
                           ("column_e", np.argmax(cols[:, 0]), (1, 0)), ("column_w", np.argmin(cols[:, 0]), (-1, 0))):
        if name in ("column_s", "column_n"):
            zs = cols[sel, 1]
            row = cols[np.abs(cols[:, 1] - zs) < 1e-2]
            x, z = row[np.argmin(np.abs(row[:, 0]))]
        else:
            xs = cols[sel, 0]
            row = cols[np.abs(cols[:, 0] - xs) < 1e-2]
            x, z = row[np.argmin(np.abs(row[:, 1]))]
        cand.append((name, (x + out[0] * r, y_sty + 0.4, z + out[1] * r)))
    V = np.asarray(mesh.vertices, np.float64)
    used = set(np.unique(mesh.faces))
    idx_ok = np.array(sorted(used))
    out_pts = []
    for name, p in cand:
        d = np.linalg.norm(V[idx_ok] - np.asarray(p), axis=1)
        out_pts.append((name, V[idx_ok[int(np.argmin(d))]].copy()))
    return out_pts


def _first_hit(origin: np.ndarray, d: np.ndarray, tri: np.ndarray) -> float:
    """Distance along unit ``d`` to the nearest triangle hit (inf: none), Möller–Trumbore."""
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - tri[:, 0]
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6)
    return float(t[hit].min()) if hit.any() else float("inf")


def visible(mesh, camera: Camera, points: np.ndarray, *, tolerance_m: float = 0.02,
            margin_px: float = 2.0) -> np.ndarray:
    """(N,) bool: each point is in ``camera``'s frame, in front of it and not hidden by the mesh."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    uv, z = camera.project(P)
    inside = ((z > 0) & (uv[:, 0] >= margin_px) & (uv[:, 1] >= margin_px)
              & (uv[:, 0] <= camera.width - 1 - margin_px) & (uv[:, 1] <= camera.height - 1 - margin_px))
    tri = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.faces)]
    C = camera.position
    out = np.zeros(len(P), bool)
    for k in np.flatnonzero(inside):
        v = P[k] - C
        dist = float(np.linalg.norm(v))
        out[k] = _first_hit(C, v / dist, tri) >= dist - tolerance_m
    return out


def gcp_picks(mesh, cameras: dict[str, Camera], *, noise_px: float = PICK_NOISE_PX,
              rng: np.random.Generator | None = None,
              points: list[tuple[str, np.ndarray]] | None = None) -> list[GroundControlPoint]:
    """The temple's GCPs with their picks in ``cameras`` ({photo stem: true Camera}).

    A GCP is kept when at least one camera sees it; its picks are the true projections
    (distortion included) plus N(0, ``noise_px``²) per coordinate.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    pts = temple_gcps(mesh) if points is None else points
    P = np.array([p for _, p in pts])
    vis = {stem: visible(mesh, cam, P) for stem, cam in cameras.items()}
    out = []
    for i, (name, X) in enumerate(pts):
        picks = []
        for stem, cam in cameras.items():
            if not vis[stem][i]:
                continue
            uv = cam.project(X)[0][0] + rng.normal(0.0, noise_px, 2)
            picks.append(Pick(stem, float(uv[0]), float(uv[1])))
        if picks:
            out.append(GroundControlPoint(name, np.asarray(X, np.float64), tuple(picks), i + 1))
    return out


def write_temple_gcp_csv(path: str | os.PathLike[str], mesh, cameras: dict[str, Camera], *,
                         noise_px: float = PICK_NOISE_PX, seed: int = 0) -> Path:
    """:func:`gcp_picks` written as gcp.csv (metres, the world frame)."""
    gcps = gcp_picks(mesh, cameras, noise_px=noise_px, rng=np.random.default_rng(seed))
    return write_gcp_csv(path, gcps, comment=f"virtual temple: {len(gcps)} targets, picks with "
                                              f"{noise_px:g} px Gaussian noise (sim.gcp)")
