"""The sun from the probe spheres (Debevec et al. 2004, Sec. 3.2).

The sun is far too bright for the mirror sphere — it stays clipped at the fastest exposure —
so:

- **Direction**: the shiny black sphere's specular highlight (a ~4 % mirror: the sun's
  image is in range). Its sub-pixel centre is intersected with the fitted sphere; the camera
  ray reflected about the normal there points at the sun. The highlight is a point source's
  image, about 1 px wide: a Bayer mosaic undersamples it, and demosaicing moves its centroid
  by ~0.1 px (≈ 0.25° of sun at a 40-px sphere). So the centre is a Gaussian-PSF fit
  (:func:`fit_spot`) on the merged mosaic's photosites — recovered exactly from the HDR,
  whose demosaic keeps every measured sample (:func:`photosites_from_attributes`) — each
  colour at its own photosites, sharing the centre and width; without the HDR header, the
  same fit on luminance; the 5×5 background-subtracted centroid seeds it. Cross-checks: the
  mirror's sun blob (its centroid, or the centroid of the clipped photosites when the HDR
  carries a ``clipped`` channel), and the
  solar ephemeris when the rig gives a site and the shot a time (:mod:`calibrate.ephemeris`).
- **Sun region of the sky**: mirror pixels spoilt by the sun (the blob above
  ``SUN_THRESHOLD`` × the mirror's median, plus the clipped mask, dilated by the pixel
  filter's reach) are masked in the unwrapped sky and filled from around them
  (:func:`sun_mask_image`).
- **Irradiance** per channel by linear least squares over the diffuse sphere's pixels:
  I / ρ = D_sky + α · D_sun, with D_sky = E_sky(n) / π predicted from the (sun-free) sky by
  cosine convolution in spherical harmonics (:mod:`calibrate.sh`) and D_sun = max(0, n·s) / π
  a unit sun; α is then the sun's irradiance (HDR units × sr, sun.json's ``irradiance``).
  Excluded: pixels within ``rim_deg`` of the silhouette (grazing normals), normals facing
  down (lit by, and shadowed by, the board: ``min_normal_up``), pixels whose view of the sun
  another sphere blocks. The residual is reported.
- **Overcast** is detected, not assumed: no highlight on the black sphere (peak below
  ``HIGHLIGHT_MIN_RATIO`` × the sphere's median) and no blob on the mirror → no sun; the sky
  carries everything (α = 0 and the residual tells how well).

Public objects
--------------
- :class:`SunObservation`, :func:`black_highlight`, :func:`mirror_blob`
- :class:`Photosites`, :func:`photosites_from_attributes`, :func:`fit_spot`
- :func:`sun_mask_image`, :func:`reflect_pixel`
- :class:`IrradianceFit`, :func:`solve_irradiance`, :func:`diffuse_samples`
- :func:`angle_deg`

References
----------
Debevec, P., et al. (2004). Estimating surface reflectance properties of a complex scene
under captured natural illumination. USC ICT Technical Report ICT-TR-06.2004.
Ramamoorthi, R., Hanrahan, P. (2001). doi:10.1145/383259.383317
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from calibrate.color import luminance
from calibrate.sh import irradiance, project_env
from calibrate.spheres import ProbeError, SphereFit, pixel_rays
from rigs.camera import Camera

HIGHLIGHT_MIN_RATIO = 50.0  # peak / median of the black sphere for a sun highlight
SUN_THRESHOLD = 8.0  # mirror pixels above this × the mirror's median belong to the sun blob
TRIM_SIGMAS = 4.0  # diffuse pixels off the model by more than this × robust σ are dropped
SUN_CORE_RATIO = 200.0  # …and a blob must reach this × the median to be the sun
SPOT_HALF_PX = 3  # the highlight's PSF fit uses the (2·3+1)² photosites around the peak


def angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


@dataclass
class SunObservation:
    """A sun direction seen on one sphere (world frame)."""

    source: str  # 'black' or 'mirror'
    detected: bool
    to_sun: np.ndarray | None = None
    centroid_px: np.ndarray | None = None
    peak_ratio: float = 0.0
    clipped: bool = False
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"source": self.source, "detected": bool(self.detected),
                "to_sun": None if self.to_sun is None else [float(v) for v in self.to_sun],
                "centroid_px": None if self.centroid_px is None else [float(v) for v in self.centroid_px],
                # a clipped peak has no measured ratio (it is a lower bound): null
                "peak_ratio": float(self.peak_ratio) if math.isfinite(self.peak_ratio) else None,
                "clipped": bool(self.clipped), **self.extra}


def reflect_pixel(fit: SphereFit, camera: Camera, px) -> np.ndarray:
    """World direction the camera ray through pixel ``px`` takes after reflection off the
    fitted sphere (the ray must hit it)."""
    d = pixel_rays(camera, np.asarray(px, float).reshape(1, 2))[0]
    c = fit.centre_cam
    b = d @ c
    disc = b * b - (c @ c - fit.radius_m ** 2)
    if disc < 0:
        # on the silhouette within sub-pixel error: take the tangent point
        disc = 0.0
    t = b - math.sqrt(disc)
    n = (d * t - c) / fit.radius_m
    w = d - 2 * (d @ n) * n
    R = camera.world_from_camera[:3, :3]
    w = R @ w
    return w / np.linalg.norm(w)


def _crop(fit: SphereFit, camera: Camera, scale: float = 1.0):
    cx, cy = fit.centre_px
    r = fit.radius_px * scale
    x0, x1 = max(0, int(math.floor(cx - r))), min(camera.width, int(math.ceil(cx + r)) + 1)
    y0, y1 = max(0, int(math.floor(cy - r)), ), min(camera.height, int(math.ceil(cy + r)) + 1)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    return x0, y0, xx, yy


def _crop_luminance(image, x0, y0, xx, yy, pad: int = 0) -> np.ndarray:
    """Luminance indexed like the full frame but computed only on the crop (+ ``pad``);
    the array ends at the crop's bottom-right corner, zeros above and left of it."""
    h, w = image.shape[:2]
    a0, b0 = max(0, y0 - pad), max(0, x0 - pad)
    a1, b1 = min(h, int(yy.max()) + 1 + pad), min(w, int(xx.max()) + 1 + pad)
    lum = np.zeros((a1, b1), np.float32)
    lum[a0:a1, b0:b1] = luminance(image[a0:a1, b0:b1])
    return lum


def _inside(fit: SphereFit, camera: Camera, xx, yy, frac: float) -> np.ndarray:
    """Pixels whose ray is within ``frac`` of the silhouette cone's angular radius."""
    d = pixel_rays(camera, np.stack([xx.ravel(), yy.ravel()], axis=1))
    ang = np.arccos(np.clip(d @ fit.axis, -1, 1))
    return (ang < frac * fit.alpha_rad).reshape(xx.shape)


def _centroid(lum: np.ndarray, peak_yx, half: int = 2) -> tuple[np.ndarray, float]:
    y, x = peak_yx
    h, w = lum.shape
    y0, y1, x0, x1 = max(0, y - half), min(h, y + half + 1), max(0, x - half), min(w, x + half + 1)
    ring_y0, ring_y1 = max(0, y - half - 3), min(h, y + half + 4)
    ring_x0, ring_x1 = max(0, x - half - 3), min(w, x + half + 4)
    ring = lum[ring_y0:ring_y1, ring_x0:ring_x1].copy()
    ring[y0 - ring_y0:y1 - ring_y0, x0 - ring_x0:x1 - ring_x0] = np.nan
    bg = float(np.nanmedian(ring))
    win = np.maximum(lum[y0:y1, x0:x1].astype(np.float64) - bg, 0)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    s = win.sum()
    return np.array([(win * xx).sum() / s, (win * yy).sum() / s]), bg


@dataclass
class Photosites:
    """The merged mosaic recovered from a demosaiced HDR: each pixel's own CFA colour.

    The HDR pipeline's demosaic keeps every measured sample unchanged (docs/hdr.md) and
    converts camera RGB to Rec.709 by one 3×3 matrix, so ``camera = M⁻¹ · rgb`` gives back,
    at each photosite, the value that photosite measured; ``channel`` says which.
    """

    matrix_inv: np.ndarray  # (3, 3) Rec.709 → camera RGB
    cfa: np.ndarray  # (2, 2) channel index per photosite of the CFA tile
    image: np.ndarray | None = None  # the HDR as read (negative noise kept); else the image given

    def values(self, image: np.ndarray, xx: np.ndarray, yy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(values, channel) of the photosites at integer pixels ``xx, yy`` (same shape)."""
        src = self.image if self.image is not None else image
        rgb = np.asarray(src[yy, xx], np.float64)
        cam = rgb @ self.matrix_inv.T
        ch = self.cfa[yy % 2, xx % 2]
        return np.take_along_axis(cam, ch[..., None], axis=-1)[..., 0], ch


def photosites_from_attributes(attributes: dict | None) -> tuple[Photosites | None, str]:
    """:class:`Photosites` from an HDR's EXR header (``cfaPattern``, ``colorMatrix``), or
    None and why (not a Bayer HDR of ours, undistorted, colour-corrected)."""
    from calibrate.color import camera_to_rec709

    a = attributes or {}
    cfa, cm = a.get("cfaPattern"), a.get("colorMatrix")
    if not isinstance(cfa, str) or len(cfa) != 4 or set(cfa) - set("RGB") or cm is None:
        return None, "the HDR's header names no Bayer pattern and colour matrix"
    if a.get("undistorted"):
        return None, "the HDR was undistorted (its pixels are no longer photosites)"
    if a.get("colourCorrection"):
        return None, "the HDR is colour-corrected (camera RGB cannot be recovered exactly)"
    try:
        m = camera_to_rec709(np.asarray(cm, np.float64).reshape(-1)[:9])
        minv = np.linalg.inv(m)
    except (ValueError, np.linalg.LinAlgError) as exc:
        return None, f"the HDR's colour matrix is unusable ({exc})"
    idx = np.array(["RGB".index(c) for c in cfa]).reshape(2, 2)
    return Photosites(minv, idx), ""


def fit_spot(values: np.ndarray, xx: np.ndarray, yy: np.ndarray, channel: np.ndarray | None = None,
             init=None, sigma0: float = 0.7) -> dict:
    """Sub-pixel centre of a compact bright spot: least squares of a Gaussian PSF,

        v(p) = b_c + A_c · exp(−|p − μ|² / 2σ²),

    with one amplitude and background per colour channel ``c`` (``channel``: each sample's
    channel, or None for one channel). For a Bayer mosaic each colour is fitted only at its
    own photosites, yet μ and σ are shared, so together they sample the spot at every pixel:
    no interpolation (demosaicing) enters, and an undersampled spot (σ ≈ 0.5 px) is located
    to a few hundredths of a pixel. μ and σ are found by ``scipy.optimize.least_squares``;
    A and b (linear) are solved exactly at each step (variable projection).

    Returns dict: ``centre`` (2,), ``sigma``, ``rms_rel`` (residual RMS / peak amplitude),
    ``success``.
    """
    from scipy.optimize import least_squares

    v = np.asarray(values, np.float64).ravel()
    x = np.asarray(xx, np.float64).ravel()
    y = np.asarray(yy, np.float64).ravel()
    ch = np.zeros(len(v), int) if channel is None else np.asarray(channel).ravel().astype(int)
    chans = np.unique(ch)
    onehot = (ch[:, None] == chans[None, :]).astype(np.float64)
    if init is None:
        w = np.maximum(v - np.median(v), 0)
        init = ((w * x).sum() / max(w.sum(), 1e-30), (w * y).sum() / max(w.sum(), 1e-30))

    def design(p):
        g = np.exp(-((x - p[0]) ** 2 + (y - p[1]) ** 2) / (2 * math.exp(2 * p[2])))
        return np.concatenate([onehot * g[:, None], onehot], axis=1)

    def resid(p):
        A = design(p)
        coef, *_ = np.linalg.lstsq(A, v, rcond=None)
        return A @ coef - v

    p0 = np.array([init[0], init[1], math.log(sigma0)])
    lo = np.array([init[0] - 1.5, init[1] - 1.5, math.log(0.2)])
    hi = np.array([init[0] + 1.5, init[1] + 1.5, math.log(5.0)])
    r = least_squares(resid, p0, bounds=(lo, hi), x_scale=np.array([0.1, 0.1, 0.1]))
    coef, *_ = np.linalg.lstsq(design(r.x), v, rcond=None)
    amp = float(np.max(np.abs(coef[:len(chans)])))
    return {"centre": np.array(r.x[:2]), "sigma": float(math.exp(r.x[2])),
            "rms_rel": float(np.sqrt(np.mean(r.fun ** 2)) / max(amp, 1e-30)), "success": bool(r.success)}


def black_highlight(image: np.ndarray, fit: SphereFit, camera: Camera, *,
                    clipped_mask: np.ndarray | None = None,
                    photosites: Photosites | None = None) -> SunObservation:
    """The sun's highlight on the black sphere: peak, sub-pixel centre, direction.

    The centre is a Gaussian-PSF fit (:func:`fit_spot`) over the photosites around the peak
    when ``photosites`` says which colour each pixel measured (the merged mosaic: no
    demosaicing enters), else over the pixels' luminance; the background-subtracted 5×5
    centroid seeds it and stands in when the fit fails. A clipped peak: the centroid of the
    clipped photosites."""
    x0, y0, xx, yy = _crop(fit, camera)
    lum = _crop_luminance(image, x0, y0, xx, yy, pad=8)
    inside = _inside(fit, camera, xx, yy, 0.97)
    sub = np.where(inside, lum[yy, xx], 0.0)
    med = float(np.median(lum[yy, xx][inside]))
    k = np.unravel_index(np.argmax(sub), sub.shape)
    peak = float(sub[k])
    ratio = peak / max(med, 1e-12)
    py, px = int(yy[k]), int(xx[k])
    if ratio < HIGHLIGHT_MIN_RATIO:
        return SunObservation("black", False, peak_ratio=ratio)
    clipped = bool(clipped_mask is not None and clipped_mask[py, px])
    c, bg = _centroid(lum, (py, px))
    extra: dict = {"centroid_5x5_px": [float(v) for v in c]}
    if clipped:
        m = np.asarray(clipped_mask, bool)[max(0, py - 4):py + 5, max(0, px - 4):px + 5]
        yv, xv = np.nonzero(m)
        c = np.array([xv.mean() + max(0, px - 4), yv.mean() + max(0, py - 4)])
        extra["method"] = "clipped centroid"
    else:
        h, w = image.shape[:2]
        half = SPOT_HALF_PX
        gy, gx = np.mgrid[max(0, py - half):min(h, py + half + 1), max(0, px - half):min(w, px + half + 1)]
        if photosites is not None:
            vals, ch = photosites.values(image, gx, gy)
            method = "gaussian fit on the photosites"
        else:
            vals, ch = lum[gy, gx].astype(np.float64), None
            method = "gaussian fit on luminance"
        try:
            spot = fit_spot(vals, gx, gy, ch, init=c)
        except (ValueError, np.linalg.LinAlgError):
            spot = {"success": False}
        if spot["success"] and np.all(np.abs(spot["centre"] - c) < 1.0) and spot["sigma"] < 3.0:
            c = spot["centre"]
            extra.update({"method": method, "spot_sigma_px": spot["sigma"], "spot_rms_rel": spot["rms_rel"]})
        else:
            extra["method"] = "5x5 centroid (the spot fit failed)"
    to_sun = reflect_pixel(fit, camera, c)
    return SunObservation("black", True, to_sun, c, ratio, clipped, extra)


def sun_mask_image(image: np.ndarray, fit: SphereFit, camera: Camera, *,
                   clipped_mask: np.ndarray | None = None, dilate_px: int = 3) -> tuple[np.ndarray, np.ndarray | None]:
    """Pixels of the mirror sphere spoilt by the sun (H, W) bool, and the sun blob's own
    pixels (or None when the mirror shows no sun)."""
    import cv2

    x0, y0, xx, yy = _crop(fit, camera, 1.05)
    lum = _crop_luminance(image, x0, y0, xx, yy)
    inside = _inside(fit, camera, xx, yy, 1.0)
    vals = lum[yy, xx]
    med = float(np.median(vals[inside]))
    blob = np.zeros(lum.shape, np.uint8)
    sel = inside & (vals > SUN_THRESHOLD * med)
    blob[yy[sel], xx[sel]] = 1
    cl = None
    if clipped_mask is not None:
        cl = np.zeros(lum.shape, bool)
        cm = np.asarray(clipped_mask, bool)[: lum.shape[0], : lum.shape[1]]
        cl[yy[inside], xx[inside]] = cm[yy[inside], xx[inside]]
        blob[cl] = 1
    n, labels = cv2.connectedComponents(blob, connectivity=8)
    core = np.zeros(lum.shape, bool)
    # the sun is one blob: the component with the most clipped photosites, else the most
    # energy (a path-tracing firefly or a glint is a lone bright pixel, the sun is not)
    best, best_key = None, None
    for i in range(1, n):
        m = labels == i
        if lum[m].max() > SUN_CORE_RATIO * med or (cl is not None and np.any(cl[m])):
            key = (int(cl[m].sum()) if cl is not None else 0, float(lum[m].sum()))
            if best_key is None or key > best_key:
                best, best_key = m, key
    if best is not None:
        core = best
    full = image.shape[:2]
    if not core.any():
        return np.zeros(full, bool), None
    k = 2 * dilate_px + 1
    spoilt = cv2.dilate(core.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0
    out_s, out_c = np.zeros(full, bool), np.zeros(full, bool)
    out_s[: spoilt.shape[0], : spoilt.shape[1]] = spoilt
    out_c[: core.shape[0], : core.shape[1]] = core
    return out_s, out_c


def mirror_blob(image: np.ndarray, fit: SphereFit, camera: Camera, core: np.ndarray | None, *,
                clipped_mask: np.ndarray | None = None) -> SunObservation:
    """The sun's image on the mirror: centroid of the clipped photosites when there are any,
    else the radiance-weighted centroid of the blob; → direction."""
    if core is None:
        return SunObservation("mirror", False)
    x0, y0, xx, yy = _crop(fit, camera, 1.05)
    lum = _crop_luminance(image, x0, y0, xx, yy)
    yv, xv = np.nonzero(core)
    clipped = clipped_mask is not None and bool(np.any(np.asarray(clipped_mask, bool)[yv, xv]))
    if clipped:
        m = np.asarray(clipped_mask, bool)[yv, xv]
        c = np.array([xv[m].mean(), yv[m].mean()])
        ratio = float("inf")
    else:
        w = lum[yv, xv].astype(np.float64)
        c = np.array([(w * xv).sum() / w.sum(), (w * yv).sum() / w.sum()])
        x0, y0, xx, yy = _crop(fit, camera)
        ratio = float(w.max() / max(np.median(lum[yy, xx]), 1e-12))
    return SunObservation("mirror", True, reflect_pixel(fit, camera, c), c, ratio, clipped,
                          {"blob_pixels": int(core.sum())})


@dataclass
class IrradianceFit:
    """The diffuse sphere's least-squares fit I/ρ = D_sky + α · D_sun (per channel)."""

    irradiance: np.ndarray  # (3,) α: the sun's irradiance (0 when there is no sun)
    residual_rel: np.ndarray  # (3,) RMS residual / mean of I/ρ
    sky_only_residual_rel: np.ndarray  # (3,) the same with α = 0
    sky_scale: np.ndarray  # (3,) diagnostic: β of the 2-parameter fit I/ρ = β D_sky + α D_sun
    n_pixels: int
    pixels: np.ndarray  # (N, 2) the pixels used
    observed: np.ndarray  # (N, 3) I/ρ
    predicted: np.ndarray  # (N, 3) D_sky + α D_sun
    sky_irradiance_horizontal: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def to_dict(self) -> dict:
        return {"irradiance": [float(v) for v in self.irradiance],
                "residual_rel": [float(v) for v in self.residual_rel],
                "sky_only_residual_rel": [float(v) for v in self.sky_only_residual_rel],
                "sky_scale_diagnostic": [float(v) for v in self.sky_scale],
                "n_pixels": int(self.n_pixels)}


def diffuse_samples(fit: SphereFit, camera: Camera, *, rim_deg: float = 15.0, min_normal_up: float = 0.05,
                    to_sun=None, others=(), margin_px: float = 2.0, max_pixels: int = 40000):
    """Pixels of the diffuse sphere used for the fit and their world normals.

    Excludes normals within ``rim_deg`` of grazing (and ``margin_px`` of the silhouette),
    normals with world y < ``min_normal_up`` (board-lit, in the board's shadow), and pixels
    whose view of the sun another sphere blocks. At most about ``max_pixels`` pixels (a
    regular grid) are used."""
    x0, y0, xx, yy = _crop(fit, camera)
    step = max(1, int(math.sqrt(xx.size / max_pixels)))  # big images: a regular subsample
    xx, yy = xx[::step, ::step], yy[::step, ::step]
    px = np.stack([xx.ravel(), yy.ravel()], axis=1).astype(np.float64)
    d = pixel_rays(camera, px)
    c = fit.centre_cam
    b = d @ c
    disc = b * b - (c @ c - fit.radius_m ** 2)
    ang = np.arccos(np.clip(d @ fit.axis, -1, 1))
    ok = (disc > 0) & ((fit.alpha_rad - ang) * camera.fx > margin_px)
    t = b - np.sqrt(np.maximum(disc, 0))
    p = d * t[:, None]
    n = (p - c) / fit.radius_m
    ok &= np.einsum("ij,ij->i", -d, n) > math.sin(math.radians(rim_deg))
    R = camera.world_from_camera[:3, :3]
    nw = n @ R.T
    ok &= nw[:, 1] > min_normal_up
    if to_sun is not None:
        s_cam = R.T @ np.asarray(to_sun, float)
        for o in others:
            if o is fit or not o:
                continue
            oc = p - o.centre_cam
            bb = oc @ s_cam
            q = np.einsum("ij,ij->i", oc, oc) - (o.radius_m * 1.05) ** 2
            disc2 = bb * bb - q
            blocked = (disc2 > 0) & (-bb - np.sqrt(np.maximum(disc2, 0)) > 0)
            ok &= ~blocked
    return px[ok], nw[ok]


def solve_irradiance(image: np.ndarray, fit: SphereFit, camera: Camera, sky_env: np.ndarray, *,
                     albedo, to_sun=None, others=(), lmax: int = 8, rim_deg: float = 15.0,
                     min_normal_up: float = 0.05) -> IrradianceFit:
    """Least squares I/ρ = D_sky + α D_sun over the diffuse sphere (see the module docstring).

    Parameters
    ----------
    image : (H, W, 3) probe HDR; fit : the diffuse sphere's SphereFit; camera : probe camera.
    sky_env : (h, w, 3) the sky as the board sees it (sun removed; the board kept).
    albedo : (3,) the diffuse sphere's albedo (rig).
    to_sun : (3,) world direction toward the sun, or None (no sun: α = 0).
    others : the board's other SphereFits (for sun shadows).

    Raises
    ------
    ProbeError
        Too few usable pixels on the diffuse sphere.
    """
    px, nw = diffuse_samples(fit, camera, rim_deg=rim_deg, min_normal_up=min_normal_up,
                             to_sun=to_sun, others=others)
    if len(px) < 30:
        raise ProbeError(f"diffuse sphere: only {len(px)} usable pixels for the sun's irradiance")
    alb = np.asarray(albedo, dtype=np.float64)
    obs = image[px[:, 1].astype(int), px[:, 0].astype(int)].astype(np.float64) / alb
    coeffs = project_env(sky_env, lmax)
    d_sky = irradiance(coeffs, nw) / math.pi
    e_h = irradiance(coeffs, np.array([[0.0, 1.0, 0.0]]))[0]
    if to_sun is not None:
        d_sun = np.maximum(0, nw @ np.asarray(to_sun, float)) / math.pi
        y = obs - d_sky
        alpha = (d_sun[:, None] * y).sum(axis=0) / max((d_sun ** 2).sum(), 1e-30)
        # one trimming round: light the model cannot have (the sun reflected onto the sphere
        # by its neighbours, a caustic) or sensor defects must not pull the fit
        r = np.abs(y - d_sun[:, None] * alpha).mean(axis=1)
        keep = r < TRIM_SIGMAS * 1.4826 * np.median(r) + 1e-12
        if keep.sum() >= 30:
            px, nw, obs, d_sky, d_sun, y = px[keep], nw[keep], obs[keep], d_sky[keep], d_sun[keep], y[keep]
            alpha = (d_sun[:, None] * y).sum(axis=0) / max((d_sun ** 2).sum(), 1e-30)
        alpha = np.maximum(alpha, 0)
        pred = d_sky + d_sun[:, None] * alpha[None, :]
        A = np.stack([np.zeros_like(d_sun), d_sun], axis=1)
        beta = np.zeros(3)
        for ch in range(3):
            A[:, 0] = d_sky[:, ch]
            sol, *_ = np.linalg.lstsq(A, obs[:, ch], rcond=None)
            beta[ch] = sol[0]
    else:
        alpha = np.zeros(3)
        pred = d_sky
        beta = (d_sky * obs).sum(axis=0) / (d_sky ** 2).sum(axis=0)
    mean = obs.mean(axis=0)
    res = np.sqrt(((obs - pred) ** 2).mean(axis=0)) / mean
    res_sky = np.sqrt(((obs - d_sky) ** 2).mean(axis=0)) / mean
    return IrradianceFit(alpha, res, res_sky, beta, len(px), px, obs, pred, e_h)
