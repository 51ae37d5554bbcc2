"""Finding the probe board's spheres in a probe HDR image.

Candidates come from OpenCV's Hough transform on a tonemapped (log) image, or from the rig's
pixel hints (``center_px``, ``radius_px``, "a few pixels off at best"). Each candidate is
refined to sub-pixel accuracy by an edge-based fit with the exact perspective model: a
sphere of known radius images as the cone of rays tangent to it, so the silhouette's rays
d_i satisfy ∠(d_i, ĉ) = α with ĉ the direction of the sphere centre and α = asin(r / D).
Edge points are the maxima of the radial derivative of log radiance (parabolic sub-sample
refinement) along 360 rays; the cone is fitted by robust least squares (``soft_l1``), edge
points that do not agree (the board contact, the sphere's shadow, clipped highlights on the
rim) are trimmed and the fit repeated. The distance follows from the apparent angular radius
and the known diameter: D = r / sin α. The black sphere's edge points are corrected for its
Fresnel rim (:func:`fresnel_rim_bias_px`): at grazing its coating mirrors the board behind
it, which moves the visible step ~0.25 px inside the silhouette — on average: what the rim
mirrors differs around it (the neighbouring spheres at its sides), so its fit also carries a
cos 2φ / sin 2φ edge offset as nuisance terms (``rim_harmonic``), which would otherwise pull
its centre up by 0.05–0.17 px (the sun direction by up to 0.2°).

Which sphere is which is told by appearance — black: darkest; diffuse: smoothest shading
(least high-frequency energy in log radiance); mirror: the rest (sky texture, widest range)
— and checked against the rig's left-to-right order.

A failed fit cannot be used silently: :meth:`SphereFit.from_edges` returns a falsy
:class:`FailedSphereFit` that raises :class:`ProbeError` on any use (skimage 0.26's
``FailedEstimation`` pattern, ``skimage/measure/fit.py``).

Public objects
--------------
- :class:`ProbeError`
- :class:`SphereFit` (kind, centre_px, radius_px, centre_cam, distance_m, rms_px, …),
  :class:`FailedSphereFit`
- :func:`find_spheres` (image, board, camera) → list of SphereFit in the board's order
- :func:`sphere_normals` (fit, camera, pixels) → unit normals (camera frame) of the pixels
- :func:`fresnel_rim_bias_px`, :func:`pixel_rays`, :func:`project_cam`
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from calibrate.color import luminance
from rigs.camera import Camera
from rigs.errors import CalibrateError
from rigs.model import ProbeBoard

MAX_RMS_FRACTION = 0.008  # edge-fit residual allowed: max(1 px, this × radius)
HOUGH_MAX_SIZE = 1024  # candidates are searched on an image at most this big
MIN_EDGE_CONTRAST = 0.2  # |Δ log L| across a silhouette edge point
PSF_SIGMA_PX = 0.5  # the probe camera's blur (Gaussian σ, pixels) assumed at the black rim
LAYOUT_TOLERANCE = 0.02  # a fit's distance may differ this much from what its neighbours say


class ProbeError(CalibrateError):
    """A probe image cannot be calibrated (a sphere not found, a fit failed, bad input)."""


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def pixel_rays(camera: Camera, px: np.ndarray) -> np.ndarray:
    """Unit rays (N, 3) in the camera frame through OpenCV pixel coordinates (undistorted)."""
    px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    if np.any(camera.dist):
        import cv2

        und = cv2.undistortPoints(px.reshape(-1, 1, 2), camera.K, camera.dist).reshape(-1, 2)
        x, y = und[:, 0], und[:, 1]
    else:
        y = (px[:, 1] - camera.cy) / camera.fy
        x = (px[:, 0] - camera.cx - camera.K[0, 1] * y) / camera.fx
    return _unit(np.stack([x, y, np.ones_like(x)], axis=1))


def project_cam(camera: Camera, p_cam: np.ndarray) -> np.ndarray:
    """OpenCV pixels (N, 2) of camera-frame points (distortion applied)."""
    return camera.project_camera_frame(p_cam)


@dataclass(frozen=True)
class SphereFit:
    """A fitted sphere (camera frame, metres; OpenCV pixels).

    Attributes
    ----------
    kind : str
        'mirror', 'black' or 'diffuse' (as assigned).
    index : int
        Position in the rig's ``[[probe.spheres]]`` list.
    axis : (3,) unit vector toward the sphere centre (camera frame).
    alpha_rad : float
        Angular radius of the silhouette cone.
    radius_m : float
    centre_px : (2,) projection of the 3-D centre; radius_px : f · tan α.
    rms_px : float
        RMS of the silhouette residuals (pixels) over the inlier edge points.
    n_edges : int
        Inlier edge points used.
    """

    kind: str
    index: int
    axis: np.ndarray
    alpha_rad: float
    radius_m: float
    centre_px: np.ndarray
    radius_px: float
    rms_px: float
    n_edges: int
    source: str = "hough"
    appearance: dict = field(default_factory=dict)

    def __bool__(self) -> bool:
        return True

    @property
    def distance_m(self) -> float:
        return self.radius_m / math.sin(self.alpha_rad)

    @property
    def centre_cam(self) -> np.ndarray:
        return self.axis * self.distance_m

    def centre_world(self, camera: Camera) -> np.ndarray:
        M = camera.world_from_camera
        return M[:3, :3] @ self.centre_cam + M[:3, 3]

    def to_dict(self) -> dict:
        return {"kind": self.kind, "index": self.index, "centre_px": [float(v) for v in self.centre_px],
                "radius_px": float(self.radius_px), "centre_cam_m": [float(v) for v in self.centre_cam],
                "distance_m": float(self.distance_m), "rms_px": float(self.rms_px),
                "n_edges": int(self.n_edges), "source": self.source,
                "appearance": {k: float(v) for k, v in self.appearance.items()}}

    @classmethod
    def from_edges(cls, edges_px: np.ndarray, camera: Camera, radius_m: float, *, kind: str = "?",
                   index: int = -1, source: str = "hough", init=None,
                   max_rms_px: float = 1.5, rim_harmonic: bool = False) -> "SphereFit | FailedSphereFit":
        """Fit the silhouette cone to edge points (N, 2); a :class:`FailedSphereFit` when it
        cannot be done (too few points, no convergence, a bad residual).

        ``rim_harmonic``: the edge offset may also vary as a·cos 2φ + b·sin 2φ around the
        outline (φ its angle in the image) — a glossy sphere's rim mirrors its surroundings,
        the neighbours at its sides, board and sky above and below, so its visible step sits
        at a depth that varies around it with that symmetry; fitted as nuisance terms they
        no longer pull the centre (which is a cos φ / sin φ offset)."""
        from scipy.optimize import least_squares

        edges_px = np.asarray(edges_px, dtype=np.float64).reshape(-1, 2)
        if len(edges_px) < 12:
            return FailedSphereFit(f"{kind} sphere: only {len(edges_px)} edge points (need >= 12)")
        d = pixel_rays(camera, edges_px)
        if init is None:
            axis0 = _unit(d.mean(axis=0))
            alpha0 = float(np.median(np.arccos(np.clip(d @ axis0, -1, 1))))
        else:
            axis0, alpha0 = init
        # parametrise the axis by two tangent-plane offsets around axis0 (no singularity)
        t1 = _unit(np.cross(axis0, [0.0, 1.0, 0.0] if abs(axis0[1]) < 0.9 else [1.0, 0.0, 0.0]))
        t2 = np.cross(axis0, t1)
        f = camera.fx

        def axis_of(p):
            return _unit(axis0 + p[0] * t1 + p[1] * t2)

        c0 = edges_px.mean(axis=0)
        phi = np.arctan2(edges_px[:, 1] - c0[1], edges_px[:, 0] - c0[0])
        harm = np.stack([np.cos(2 * phi), np.sin(2 * phi)], axis=1) if rim_harmonic else np.zeros((len(d), 0))

        def resid(p):
            a = axis_of(p)
            return (np.arccos(np.clip(d @ a, -1, 1)) - p[2]) * f - harm @ p[3:]  # ≈ pixels

        p0 = np.concatenate([[0.0, 0.0, alpha0], np.zeros(harm.shape[1])])
        keep = np.ones(len(d), bool)
        try:
            for scale in (1.0, 0.5, 0.3):
                r = least_squares(lambda p: resid(p)[keep], p0, loss="cauchy", f_scale=scale)
                p0 = r.x
                res = resid(p0)
                mad = 1.4826 * np.median(np.abs(res[keep])) + 0.02
                keep = np.abs(res) < max(3.0 * mad, 0.15)
                if keep.sum() < 12:
                    break
        except (ValueError, np.linalg.LinAlgError) as exc:
            return FailedSphereFit(f"{kind} sphere: least squares failed ({exc})")
        if keep.sum() < 12 or not r.success:
            return FailedSphereFit(f"{kind} sphere: edge fit did not converge ({keep.sum()} inliers)")
        a, alpha = axis_of(p0), float(p0[2])
        if not 0 < alpha < math.pi / 2 or a[2] <= 0:
            return FailedSphereFit(f"{kind} sphere: fitted cone is not in front of the camera")
        # robust spread of the inliers (1.4826 × MAD ≈ σ for Gaussian edge noise)
        rms = float(1.4826 * np.median(np.abs(resid(p0)[keep])))
        if rms > max_rms_px:
            return FailedSphereFit(f"{kind} sphere: edge fit residual {rms:.2f} px is too large")
        dist = radius_m / math.sin(alpha)
        c_px = project_cam(camera, a * dist)[0]
        return cls(kind, index, a, alpha, radius_m, c_px, f * math.tan(alpha), rms, int(keep.sum()), source)


class FailedSphereFit:
    """A sphere fit that did not succeed: falsy, and any use raises :class:`ProbeError`."""

    def __init__(self, reason: str):
        object.__setattr__(self, "reason", reason)

    def __bool__(self) -> bool:
        return False

    def __getattr__(self, name):
        raise ProbeError(f"cannot use a failed sphere fit: {self.reason}")

    def __repr__(self) -> str:
        return f"FailedSphereFit({self.reason!r})"


def _tonemap8(lum: np.ndarray) -> np.ndarray:
    v = np.log(np.maximum(lum, 1e-12))
    finite = v[lum > 0]
    if finite.size == 0:
        raise ProbeError("probe image is black")
    lo, hi = np.percentile(finite, [1, 99.5])
    return (np.clip((v - lo) / max(hi - lo, 1e-6), 0, 1) * 255).astype(np.uint8)


def _hough_candidates(lum: np.ndarray, n: int, r_range=None) -> list[tuple[float, float, float]]:
    import cv2

    # candidates only: search a ≤ HOUGH_MAX_SIZE image (the edge fit runs at full size)
    H0, W0 = lum.shape
    scale = min(1.0, HOUGH_MAX_SIZE / max(H0, W0))
    if scale < 1.0:
        lum = cv2.resize(lum, (max(1, round(W0 * scale)), max(1, round(H0 * scale))), interpolation=cv2.INTER_AREA)
        if r_range is not None:
            r_range = (r_range[0] * scale, r_range[1] * scale)
    img = cv2.GaussianBlur(_tonemap8(lum), (0, 0), 1.5)
    h, w = img.shape
    lo, hi = r_range or (max(8, int(min(h, w) * 0.03)), int(min(h, w) * 0.45))
    found: list = []
    for p2 in (40, 30, 22, 15):
        c = cv2.HoughCircles(img, cv2.HOUGH_GRADIENT, dp=1, minDist=max(lo * 1.6, 10),
                             param1=60, param2=p2, minRadius=int(lo), maxRadius=int(hi))
        if c is not None:
            found = [tuple(map(float, x)) for x in c[0]]
            if len(found) >= n:
                break
    # back to full-resolution pixel coordinates (centres of pixels are integers)
    return [((x + 0.5) / scale - 0.5, (y + 0.5) / scale - 0.5, r / scale) for x, y, r in found]


def _edge_points(lum: np.ndarray, cx: float, cy: float, r: float, *, n_rays: int = 360,
                 band: float = 0.18, step: float = 0.1, exclude: np.ndarray | None = None):
    """Sub-pixel silhouette points along ``n_rays`` rays from (cx, cy).

    Coarse: where |d log L / dρ| peaks in [r(1−band), r(1+band)] (log: the step between a
    dark sphere and the board is as visible as a bright one). Fine: where |dL/dρ| peaks
    within ±1.5 px of it, refined by a parabola — in linear radiance the blurred step's
    derivative is the (symmetric) PSF centred on the edge, whereas the log derivative
    I'/I peaks on the dark side.
    """
    import cv2

    th = np.arange(n_rays) * 2 * np.pi / n_rays
    half = max(3.0, band * r)
    rho = np.arange(r - half, r + half + step / 2, step)
    # work on the crop the rays cover (big images: never touch the whole frame)
    m = int(math.ceil(r + half + 4))
    H0, W0 = lum.shape
    x0, x1 = max(0, int(cx) - m), min(W0, int(cx) + m + 1)
    y0, y1 = max(0, int(cy) - m), min(H0, int(cy) + m + 1)
    crop = lum[y0:y1, x0:x1]
    pos = crop[crop > 0]
    floor = np.percentile(pos, 0.1) if pos.size else 1e-12
    lumc = np.maximum(crop, floor).astype(np.float32)
    logl = np.log(lumc)
    xs = (cx - x0 + np.cos(th)[:, None] * rho[None, :]).astype(np.float32)
    ys = (cy - y0 + np.sin(th)[:, None] * rho[None, :]).astype(np.float32)
    lum = lumc
    prof = cv2.remap(logl, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    lin = cv2.remap(lum, xs, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    g = np.abs(np.gradient(prof, step, axis=1))
    k = np.argmax(g[:, 1:-1], axis=1) + 1
    rows = np.arange(n_rays)
    strength = g[rows, k]
    gl = np.abs(np.gradient(lin, step, axis=1))
    w = int(round(1.5 / step))
    idx = np.clip(k[:, None] + np.arange(-w, w + 1)[None, :], 1, len(rho) - 2)
    k2 = idx[rows, np.argmax(gl[rows[:, None], idx], axis=1)]
    g0, g1, g2 = gl[rows, k2 - 1], gl[rows, k2], gl[rows, k2 + 1]
    den = g0 - 2 * g1 + g2
    off = np.where(np.abs(den) > 1e-30, 0.5 * (g0 - g2) / np.where(den == 0, 1, den), 0.0)
    rr = rho[k2] + np.clip(off, -1, 1) * step
    ok = strength > 0.25 * np.median(strength) + 1e-6
    # a silhouette is a real step: log-radiance contrast of ≥ MIN_EDGE_CONTRAST between
    # 1–2 px inside and 1–2 px outside (the board against the sphere's own shadow is none)
    a1, a2 = int(round(1.0 / step)), int(round(2.0 / step))
    ii = np.clip(k2[:, None] - np.arange(a1, a2)[None, :], 0, len(rho) - 1)
    oo = np.clip(k2[:, None] + np.arange(a1, a2)[None, :], 0, len(rho) - 1)
    contrast = np.abs(prof[rows[:, None], oo].mean(axis=1) - prof[rows[:, None], ii].mean(axis=1))
    ok &= contrast > MIN_EDGE_CONTRAST
    pts = np.stack([cx + np.cos(th) * rr, cy + np.sin(th) * rr], axis=1)
    if exclude is not None:
        xi = np.clip(np.round(pts[:, 0]).astype(int), 0, exclude.shape[1] - 1)
        yi = np.clip(np.round(pts[:, 1]).astype(int), 0, exclude.shape[0] - 1)
        ok &= ~exclude[yi, xi]
    return pts[ok], strength[ok]


def fresnel_rim_bias_px(radius_px: float, ior: float, sigma_px: float = PSF_SIGMA_PX) -> float:
    """Where the edge locator finds a glossy dielectric sphere's silhouette, relative to the
    true one (pixels; negative = inside).

    Near the rim the coating's Fresnel reflectance F(θ) rises to 1 at grazing, where the
    sphere mirrors what lies just behind its silhouette — the same board it is seen
    against. So across the silhouette the radiance, relative to the background, is F(θ(u))
    inside (sin θ = u / R) and 1 outside; blurred by a Gaussian PSF of ``sigma_px`` the step
    of largest slope sits inside the silhouette. This 1-D model gives the offset, which the
    black sphere's edge points are corrected by.
    """
    R = float(radius_px)
    u = np.arange(R - 8, R + 8, 0.005)
    ci = np.sqrt(np.clip(1 - (u / R) ** 2, 0, 1))
    st = np.sqrt(1 - ci ** 2) / ior
    ct = np.sqrt(np.clip(1 - st ** 2, 0, 1))
    f = 0.5 * (((ci - ior * ct) / (ci + ior * ct)) ** 2 + ((ior * ci - ct) / (ior * ci + ct)) ** 2)
    f = np.where(u < R, f, 1.0)
    k = np.arange(-4 * sigma_px, 4 * sigma_px + 1e-9, 0.005)
    g = np.exp(-k ** 2 / (2 * sigma_px ** 2))
    P = np.convolve(f, g / g.sum(), "same")
    d = np.gradient(P)
    m = (u > R - 3) & (u < R + 1.5)
    return float(u[np.argmax(np.where(m, d, -np.inf))] - R)


def _refine(lum, camera, radius_m, cx, cy, r, *, kind="?", index=-1, source="hough", exclude=None,
            rim_ior: float | None = None):
    fit = None
    # the residual allowed grows with the sphere (blur and texture scale with it)
    tol = max(1.0, MAX_RMS_FRACTION * r)
    for band, max_rms in ((0.12, 4.0 * tol), (0.05, tol), (0.04, tol)):
        pts, _ = _edge_points(lum, cx, cy, r, band=band, exclude=exclude)
        if rim_ior is not None:
            bias = fresnel_rim_bias_px(r, rim_ior)
            dvec = pts - np.array([cx, cy])
            dn = np.linalg.norm(dvec, axis=1, keepdims=True)
            pts = np.array([cx, cy]) + dvec / dn * (dn - bias)
        fit = SphereFit.from_edges(pts, camera, radius_m, kind=kind, index=index, source=source,
                                   max_rms_px=max_rms, rim_harmonic=rim_ior is not None and band < 0.1)
        if not fit:
            return fit
        # the ellipse's centre is not the projected sphere centre: re-centre on the outline
        cx, cy, r = _outline_circle(fit, camera)
    return fit


def _outline_circle(fit: SphereFit, camera: Camera) -> tuple[float, float, float]:
    """Mean centre and radius (pixels) of the fitted silhouette's image."""
    a = fit.axis
    t1 = _unit(np.cross(a, [0.0, 1.0, 0.0]))
    t2 = np.cross(a, t1)
    th = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    d = (np.cos(fit.alpha_rad) * a[None, :] + np.sin(fit.alpha_rad)
         * (np.cos(th)[:, None] * t1 + np.sin(th)[:, None] * t2))
    px = project_cam(camera, d)
    c = px.mean(axis=0)
    return float(c[0]), float(c[1]), float(np.mean(np.linalg.norm(px - c, axis=1)))


def _appearance(lum: np.ndarray, fit: SphereFit, camera: Camera) -> dict:
    """Appearance statistics inside 0.85 of the silhouette: median radiance, dynamic range,
    peak / median, and ``roughness`` — the median relative residual of a 9-term quadratic
    in the normal (the order-2 spherical-harmonic space that holds ~99 % of a Lambertian
    sphere's shading under any light, Ramamoorthi & Hanrahan 2001): small for the diffuse
    sphere, large for the mirror's sky texture and the black sphere's highlight."""
    cx, cy, r = _outline_circle(fit, camera)
    h, w = lum.shape
    x0, x1 = max(0, int(cx - r)), min(w, int(cx + r) + 1)
    y0, y1 = max(0, int(cy - r)), min(h, int(cy + r) + 1)
    step = max(1, int(r // 60))  # statistics need no more than ~10⁴ pixels
    yy, xx = np.mgrid[y0:y1:step, x0:x1:step]
    inside = (xx - cx) ** 2 + (yy - cy) ** 2 < (0.85 * r) ** 2
    px = np.stack([xx[inside], yy[inside]], axis=1).astype(np.float64)
    v = np.maximum(lum[yy[inside], xx[inside]].astype(np.float64), 1e-12)
    med = float(np.median(v))
    n, hit = sphere_normals(fit, camera, px)
    n, vv = n[hit], v[hit]
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    A = np.stack([np.ones_like(x), x, y, z, x * y, y * z, x * z, x * x - y * y, 3 * z * z - 1], axis=1)
    coef, *_ = np.linalg.lstsq(A, vv, rcond=None)
    rough = float(np.median(np.abs(A @ coef - vv)) / max(np.median(vv), 1e-12))
    return {"median": med, "p99_over_p1": float(np.percentile(v, 99) / max(np.percentile(v, 1), 1e-12)),
            "peak_over_median": float(v.max() / max(med, 1e-12)), "roughness": rough}


def _assign_kinds(kinds: list[str], looks: list[dict]) -> tuple[list[int], bool]:
    """Which candidate (sorted left to right) is which board sphere.

    With one sphere of each kind, appearance decides — black: the darkest; diffuse: the
    smoothest of the rest (least Laplacian energy in log radiance); mirror: the other —
    and the result is compared with the rig's left-to-right order. Other boards keep the
    rig's order. Returns (candidate index per board sphere, whether it is the rig's order).
    """
    identity = list(range(len(kinds)))
    if sorted(kinds) != ["black", "diffuse", "mirror"]:
        return identity, True
    meds = [lk["median"] for lk in looks]
    black = int(np.argmin(meds))
    rest = [i for i in identity if i != black]
    diffuse = min(rest, key=lambda i: looks[i]["roughness"])
    mirror = [i for i in rest if i != diffuse][0]
    by_kind = {"black": black, "diffuse": diffuse, "mirror": mirror}
    order = [by_kind[k] for k in kinds]
    return order, order == identity


def find_spheres(image: np.ndarray, board: ProbeBoard, camera: Camera, *,
                 clipped_mask: np.ndarray | None = None, layout_report: dict | None = None) -> list[SphereFit]:
    """Find and fit every sphere of the board.

    Parameters
    ----------
    image : (H, W, 3) float32, linear HDR radiance of the probe camera.
    board : rigs.model.ProbeBoard (kinds, diameters, optional ``center_px``/``radius_px``).
    camera : rigs.camera.Camera (K and distortion; the image size must match).
    clipped_mask : (H, W) bool, optional
        Photosites clipped in every frame (their edges are not used).
    layout_report : dict, optional
        Filled with :func:`check_layout`'s report (what lighting.json calls ``layout``).

    Returns
    -------
    list of SphereFit, in the board's order (``fit.index`` = position in the rig).

    Raises
    ------
    ProbeError
        Wrong image shape, a sphere not found, a fit that failed, a fit the board's layout
        contradicts and no refit agrees with.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ProbeError(f"probe image: expected (H, W, 3), got shape {img.shape}")
    if img.shape[:2] != (camera.height, camera.width):
        raise ProbeError(f"probe image is {img.shape[1]}×{img.shape[0]} but the probe camera is "
                         f"{camera.width}×{camera.height}")
    lum = np.nan_to_num(luminance(img), nan=0.0, posinf=0.0)
    lum = np.maximum(lum, 0)
    n = len(board.spheres)
    if n == 0:
        raise ProbeError("probe board lists no spheres")
    exclude = None
    if clipped_mask is not None:
        import cv2

        exclude = cv2.dilate(np.asarray(clipped_mask, np.uint8), np.ones((5, 5), np.uint8)) > 0
    kinds = [s.kind for s in board.spheres]
    hinted = all(s.center_px is not None for s in board.spheres)
    cands: list[tuple[float, float, float, str]] = []
    if hinted:
        for s in board.spheres:
            r = s.radius_px
            if r is None:
                r = _radius_from_hints(board, camera, s)
            cands.append((s.center_px[0], s.center_px[1], float(r), "hint"))
    else:
        rs = [s.radius_px for s in board.spheres if s.radius_px is not None]
        rr = (0.8 * min(rs), 1.2 * max(rs)) if rs else None
        found = _hough_candidates(lum, n, rr)
        if len(found) < n:
            raise ProbeError(f"probe image: found {len(found)} sphere candidate(s), the board has {n} "
                             f"({', '.join(kinds)}); give center_px/radius_px hints in the rig")
        # keep the n strongest candidates of similar size, then order them left to right
        found = _best_row(found, n)
        cands = [(x, y, r, "hough") for x, y, r in found]
    fits: list = []
    for i, (x, y, r, src) in enumerate(cands):
        fit = _refine(lum, camera, board.spheres[i].radius_m, x, y, r, kind=kinds[i], index=i,
                      source=src, exclude=exclude, rim_ior=_rim_ior(board.spheres[i]) if hinted else None)
        fits.append(fit)
    # the board's layout: a fit that contradicts its neighbours is refit from where they say
    # it is, or refused (never used)
    layout = check_layout(lum, camera, board, fits, cands, exclude=exclude, hinted=hinted)
    if layout_report is not None:
        layout_report.update(layout)
    for i, (x, y, _, _) in enumerate(cands):
        if not fits[i]:
            raise ProbeError(f"probe sphere {i} ({kinds[i]}) near pixel ({x:.0f}, {y:.0f}) not found: "
                             f"{fits[i].reason}")
    looks = [_appearance(lum, f, camera) for f in fits]
    order, consistent = (list(range(n)), True) if hinted else _assign_kinds(kinds, looks)
    out = []
    for i, c in enumerate(order):
        f = fits[c]
        if board.spheres[i].radius_m != f.radius_m or (_rim_ior(board.spheres[i]) and not hinted):
            # re-fit with the right diameter and, for the black sphere, its Fresnel rim
            cx, cy, r = _outline_circle(f, camera)
            f = _refine(lum, camera, board.spheres[i].radius_m, cx, cy, r, kind=kinds[i], index=i,
                        source=f.source, exclude=exclude, rim_ior=_rim_ior(board.spheres[i]))
            if not f:
                raise ProbeError(f"probe sphere {i} ({kinds[i]}) not found: {f.reason}")
        app = dict(looks[c])
        app["order_consistent"] = float(consistent)
        out.append(SphereFit(kinds[i], i, f.axis, f.alpha_rad, f.radius_m, f.centre_px, f.radius_px,
                             f.rms_px, f.n_edges, f.source, app))
    _check_appearance(out)
    return out


def layout_ratios(axes: np.ndarray) -> np.ndarray | None:
    """Relative distances (mean 1) of sphere centres along their rays ``axes`` (n, 3), for
    centres in a row at equal spacing: the second differences of t_k·u_k vanish, a
    homogeneous linear system in t whose null vector is the answer. None when n < 3 or the
    rays do not determine it (degenerate, or a negative distance)."""
    u = np.asarray(axes, dtype=np.float64)
    n = len(u)
    if n < 3:
        return None
    A = np.zeros((3 * (n - 2), n))
    for k in range(1, n - 1):
        A[3 * (k - 1):3 * k, k - 1] = u[k - 1]
        A[3 * (k - 1):3 * k, k] = -2 * u[k]
        A[3 * (k - 1):3 * k, k + 1] = u[k + 1]
    _, sv, vt = np.linalg.svd(A)
    t = vt[-1]
    t = t * np.sign(t.sum())
    if np.any(t <= 0) or (len(sv) >= n and sv[n - 2] < 1e-9):
        return None
    return t / t.mean()


def check_layout(lum: np.ndarray, camera: Camera, board: ProbeBoard, fits: list, cands: list, *,
                 exclude: np.ndarray | None = None, hinted: bool = False) -> dict:
    """Check the fits (left to right) against the board's layout; refit what it contradicts.

    The spheres of the board sit side by side in a row on a flat board, equally spaced (the
    Debevec board, and every board the rig can describe: the same diameter for all). Their
    centres' *directions* are what a circle fit gets right even when a rim is weak; their
    *distances* come from the apparent radius, which a low-contrast rim shrinks. So the
    directions alone give the relative distances (:func:`layout_ratios`), the median of the
    fits' distance / ratio the scale; a fit whose distance disagrees by more than
    :data:`LAYOUT_TOLERANCE`, or that failed, is refit from the circle the layout predicts
    (and replaced in ``fits`` when the refit agrees). One that still disagrees raises
    :class:`ProbeError` naming the sphere, both distances and what to do.

    Returns
    -------
    dict
        ``checked`` (bool; ``reason`` when not), ``ratios``, ``predicted_distance_m``,
        ``fitted_distance_m``, ``deviation`` (relative, per sphere, after any refit),
        ``refit`` (the spheres refit, with their first deviation).
    """
    n = len(fits)
    if n < 3:
        return {"checked": False, "reason": "fewer than 3 spheres"}
    if len({sp.diameter_mm for sp in board.spheres}) != 1:
        return {"checked": False, "reason": "the spheres' diameters differ"}
    radius_m = board.spheres[0].radius_m
    axes = []
    for f, (x, y, _, _) in zip(fits, cands):
        axes.append(f.axis if f else pixel_rays(camera, np.array([[x, y]]))[0])
    rho = layout_ratios(np.array(axes))
    if rho is None:
        return {"checked": False, "reason": "the spheres' directions do not determine a row"}
    dist = np.array([f.distance_m if f else np.nan for f in fits])
    ok = np.isfinite(dist)
    if ok.sum() < 2:
        return {"checked": False, "reason": "fewer than 2 spheres fitted"}
    scale = float(np.median(dist[ok] / rho[ok]))
    pred = scale * rho
    dev = dist / pred - 1
    refit: dict[str, float | None] = {}
    for i in range(n):
        if fits[i] and abs(dev[i]) <= LAYOUT_TOLERANCE:
            continue
        before = None if not fits[i] else float(dev[i])
        a = _unit(np.asarray(axes[i]))
        alpha = math.asin(min(radius_m / pred[i], 0.999))
        c_px = project_cam(camera, a * pred[i])[0]
        src = (fits[i].source if fits[i] else cands[i][3]) + "+layout"
        f = _refine(lum, camera, radius_m, float(c_px[0]), float(c_px[1]), camera.fx * math.tan(alpha),
                    kind=board.spheres[i].kind if hinted else "?", index=i, source=src, exclude=exclude,
                    rim_ior=_rim_ior(board.spheres[i]) if hinted else None)
        d_new = f.distance_m / pred[i] - 1 if f else None
        what = (f"its fit puts it {dist[i]:.3f} m away (radius {fits[i].radius_px:.1f} px)" if fits[i]
                else f"its fit failed ({fits[i].reason})")
        if not f or abs(d_new) > LAYOUT_TOLERANCE:
            after = f"the refit gave {f.distance_m:.3f} m" if f else f"the refit failed ({f.reason})"
            raise ProbeError(
                f"probe sphere {i} (the {('left', 'middle', 'right')[i] if n == 3 else f'#{i}'} one): {what}, "
                f"but its neighbours on the board put it {pred[i]:.3f} m away (radius "
                f"{camera.fx * math.tan(alpha):.1f} px; spheres in a row, equally spaced) and {after}: "
                f"its rim is not where a sphere of {2000 * radius_m:.1f} mm would be — give center_px/radius_px "
                f"hints in the rig, or check diameter_mm")
        fits[i] = f
        refit[str(i)] = before
    if refit:  # the refit spheres' directions are better too: measure the row again
        rho = layout_ratios(np.array([f.axis for f in fits]))
        if rho is None:
            raise ProbeError("probe spheres: after a refit their directions no longer make a row")
        dist = np.array([f.distance_m for f in fits])
        scale = float(np.median(dist / rho))
        pred = scale * rho
        dev = dist / pred - 1
        bad = int(np.argmax(np.abs(dev)))
        if abs(dev[bad]) > LAYOUT_TOLERANCE:
            raise ProbeError(f"probe sphere {bad}: after refitting sphere(s) {', '.join(refit)} from the board's "
                             f"layout it is {dist[bad]:.3f} m away, its neighbours say {pred[bad]:.3f} m: the fits "
                             f"do not agree — give center_px/radius_px hints in the rig")
    return {"checked": True, "ratios": [float(v) for v in rho], "predicted_distance_m": [float(v) for v in pred],
            "fitted_distance_m": [float(v) for v in dist], "deviation": [float(v) for v in dev], "refit": refit,
            "tolerance": LAYOUT_TOLERANCE}


def _rim_ior(s) -> float | None:
    """The black sphere's coating index from its normal-incidence reflectance (else None)."""
    if s.kind != "black":
        return None
    r0 = float(np.mean(s.reflectance)) if s.reflectance is not None else 0.04
    r0 = min(max(r0, 1e-4), 0.25)
    return (1 + math.sqrt(r0)) / (1 - math.sqrt(r0))


def _radius_from_hints(board: ProbeBoard, camera: Camera, s) -> float:
    rs = [t.radius_px for t in board.spheres if t.radius_px is not None]
    if rs:
        return float(np.median(rs))
    xs = sorted(t.center_px[0] for t in board.spheres)
    if len(xs) > 1:
        return float(np.median(np.diff(xs))) * 0.33
    raise ProbeError("probe sphere hints: give radius_px when the board has a single sphere")


def _best_row(found, n):
    """The n Hough candidates (in vote order) that best look like the board: similar radii
    (the spheres share a diameter), not overlapping, strong votes; left to right."""
    found = list(found[:10])
    best = None
    for combo in itertools.combinations(range(len(found)), n):
        c = np.array([found[i] for i in combo])
        if any(math.hypot(*(c[a, :2] - c[b, :2])) < 0.9 * (c[a, 2] + c[b, 2])
               for a, b in itertools.combinations(range(n), 2)):
            continue
        score = c[:, 2].std() / c[:, 2].mean() + 0.02 * sum(combo)
        if best is None or score < best[0]:
            best = (score, combo)
    if best is None:
        raise ProbeError("probe image: sphere candidates overlap; give center_px hints in the rig")
    return sorted((found[i] for i in best[1]), key=lambda c: c[0])


def _check_appearance(fits: list[SphereFit]) -> None:
    """The black sphere must be the darkest; otherwise the hints or order are wrong."""
    blacks = [f for f in fits if f.kind == "black"]
    others = [f for f in fits if f.kind != "black"]
    for b in blacks:
        for o in others:
            if b.appearance["median"] > o.appearance["median"]:
                raise ProbeError(f"probe sphere {b.index} (black) is brighter than sphere {o.index} "
                                 f"({o.kind}): check the rig's sphere order and hints")


def sphere_normals(fit: SphereFit, camera: Camera, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit outward normals (N, 3, camera frame) where the pixels' rays hit the sphere, and
    the hit mask (N,) (rays that miss get NaN normals)."""
    d = pixel_rays(camera, pixels)
    c = fit.centre_cam
    b = d @ c
    disc = b * b - (c @ c - fit.radius_m ** 2)
    hit = disc >= 0
    t = b - np.sqrt(np.where(hit, disc, 0.0))
    p = d * t[:, None]
    n = (p - c) / fit.radius_m
    n[~hit] = np.nan
    return n, hit
