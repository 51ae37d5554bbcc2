"""Mirror-sphere unwrapping with the exact perspective model.

For each output direction ω (world frame, toward the sky) of an equirectangular env map in
the Mitsuba ``envmap`` convention (:mod:`rigs.lighting`), find the sphere point P whose
reflection of the camera ray goes to ω. In the camera frame (camera at the origin, sphere
centre C, radius ρ, both from :class:`calibrate.spheres.SphereFit`: D = ρ / sin α), the
view ray is v = P / |P| and the law of reflection ω = v − 2 (v·n) n makes the normal the
bisector n = (ω − v) / |ω − v|. The fixed point P = C + ρ n(v(P)) converges geometrically
(contraction ≈ ρ / D ≈ 0.04 per step), so 6 iterations reach ~1e-8 rad. P is projected with
the camera's K (and distortion) and the image is sampled bilinearly (``cv2.remap``), divided
by the mirror's reflectance — constant, or the conductor Fresnel term at the incidence angle
when the rig gives n and k (Born & Wolf; the exact unpolarised formula).

What the sphere cannot show is flagged in ``MirrorEnv.masks`` and filled smoothly
(push–pull, :func:`fill_masked`): ``unseen`` — directions behind the sphere (the reflection
point would be on the far side) and those seen within ``rim_px`` of the silhouette (mixed
with the background by the pixel filter); ``camera`` — a cone of ``camera_cone_deg``
around the direction back to the camera (the camera and photographer); ``spheres`` — rays
from P that hit another sphere of the board; ``board`` — rays from P that hit the board
(modelled as the horizontal plane under the lowest sphere, out to ``board_radius_m``);
``sun`` — where the image is contaminated by the sun (see :mod:`calibrate.sun`). The sky
brightens steeply toward the sun (the aureole: the e^(Dγ) term of Perez et al. 1993), so a
smooth fill from the hole's rim would leave it a dark patch, 1.5–2 % of the sky's
horizontal irradiance low on the virtual clear skies; :func:`fill_aureole` refills the
hole with the profile log L = a + b·γ + c·y fitted on the ring of sky around it.

Public objects
--------------
- :class:`MirrorEnv` (env, masks, valid, sample_px), :func:`unwrap_mirror`
- :func:`mirror_points` (the fixed-point solve), :func:`fresnel_conductor`
- :func:`fill_masked` (push–pull fill of an equirectangular map), :func:`fill_split`
- :func:`fill_aureole` (the sun's hole refilled with the circumsolar sky's profile)
- :func:`despeckle_sphere` (isolated outliers on the mirror replaced by their 5×5 median)

References
----------
Debevec, P. (1998). Rendering synthetic objects into real scenes. SIGGRAPH 98, 189–198.
doi:10.1145/280814.280864 (mirror-sphere light probes).
Born, M., Wolf, E. (1999). Principles of Optics, 7th ed., §14.2 (reflection by metals).
Perez, R., Seals, R., Michalsky, J. (1993). All-weather model for sky luminance distribution.
Solar Energy 50(3), 235–245. doi:10.1016/0038-092X(93)90017-I (the circumsolar term).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from calibrate.color import luminance
from calibrate.spheres import ProbeError, SphereFit, project_cam
from rigs.camera import Camera
from rigs.lighting import env_directions

GROUND_SOURCE_DEG = 4.0
SPECKLE_RATIO = 20.0
MASK_NAMES = ("unseen", "camera", "spheres", "board", "sun")


@dataclass
class MirrorEnv:
    """An unwrapped mirror sphere.

    Attributes
    ----------
    env : (H, W, 3) float32 — radiance (HDR units), masked directions filled.
    masks : dict name → (H, W) bool — True where that cause hides the direction.
    sample_px : (H, W, 2) float32 — the probe-image pixel each direction was read from.
    incidence_cos : (H, W) float32 — cos of the incidence angle on the mirror.
    """

    env: np.ndarray
    masks: dict = field(default_factory=dict)
    sample_px: np.ndarray | None = None
    incidence_cos: np.ndarray | None = None
    speckles: int = 0  # isolated outlier pixels replaced before sampling

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: measured directions (no mask set)."""
        m = np.zeros(self.env.shape[:2], bool)
        for v in self.masks.values():
            m |= v
        return ~m


@functools.lru_cache(maxsize=4)
def _env_directions32(width: int, height: int) -> np.ndarray:
    """(H·W, 3) float32 env directions, cached (read-only) across unwraps."""
    d = env_directions(width, height).reshape(-1, 3).astype(np.float32)
    d.setflags(write=False)
    return d


def mirror_points(omega_cam: np.ndarray, centre: np.ndarray, radius: float, iterations: int = 6):
    """Sphere points whose reflection of the camera ray (camera at the origin) goes to ω.

    Parameters
    ----------
    omega_cam : (N, 3) unit directions (camera frame)
    centre : (3,) sphere centre (camera frame, metres); radius : metres

    Returns
    -------
    P : (N, 3) points; n : (N, 3) unit normals; v : (N, 3) unit view rays;
    ok : (N,) bool — the point faces the camera (−v·n > 0) and the solve converged.
    """
    # float32 halves the memory traffic; its 6e-8 rounding is 1e-5 px on the sphere
    dt = np.float32 if np.asarray(omega_cam).dtype == np.float32 else np.float64
    omega = np.asarray(omega_cam, dtype=dt)
    c = np.asarray(centre, dtype=np.float64)
    ox, oy, oz = omega[:, 0], omega[:, 1], omega[:, 2]  # component arrays: fewer temporaries
    cn = c / np.linalg.norm(c)
    vx, vy, vz = (np.full(len(omega), cn[i], dtype=dt) for i in range(3))
    radius = dt(radius)
    c = c.astype(dt)
    for _ in range(iterations + 1):
        nx, ny, nz = ox - vx, oy - vy, oz - vz
        nn = np.sqrt(nx * nx + ny * ny + nz * nz)
        inv = radius / np.maximum(nn, 1e-12)
        px, py, pz = c[0] + nx * inv, c[1] + ny * inv, c[2] + nz * inv
        ip = 1.0 / np.sqrt(px * px + py * py + pz * pz)
        v_prev = (vx, vy, vz)
        vx, vy, vz = px * ip, py * ip, pz * ip
    # the last pass recomputed v from P: (v_prev, n, P) are consistent, v its update
    v = np.stack(v_prev, axis=1)
    n = np.stack([nx, ny, nz], axis=1) / np.maximum(nn, 1e-12)[:, None]
    p = np.stack([px, py, pz], axis=1)
    step = np.sqrt((vx - v_prev[0]) ** 2 + (vy - v_prev[1]) ** 2 + (vz - v_prev[2]) ** 2)
    nn = nn[:, None]
    tol = 1e-6 if dt is np.float64 else 2e-6
    ok = (np.einsum("ij,ij->i", -v, n) > 1e-3) & (nn[:, 0] > 1e-6) & (step < tol)
    return p, n, v, ok


def fresnel_conductor(cos_i: np.ndarray, n: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Unpolarised Fresnel reflectance of a conductor of index n + ik at cos θ_i (..., 3)."""
    ci = np.clip(np.asarray(cos_i, dtype=np.float64), 0, 1)[..., None]
    n = np.asarray(n, dtype=np.float64)
    k = np.asarray(k, dtype=np.float64)
    c2 = ci * ci
    s2 = 1 - c2
    a = n * n - k * k - s2
    b = np.sqrt(a * a + 4 * n * n * k * k)
    a2b2 = b
    a_ = np.sqrt(np.maximum(0.5 * (a2b2 + a), 0))
    rs = (a2b2 + c2 - 2 * a_ * ci) / (a2b2 + c2 + 2 * a_ * ci)
    rp = rs * (a2b2 * c2 + s2 * s2 - 2 * a_ * ci * s2) / (a2b2 * c2 + s2 * s2 + 2 * a_ * ci * s2)
    return 0.5 * (rs + rp)


def despeckle_sphere(image: np.ndarray, fit: SphereFit, camera: Camera, *, keep=None,
                     ratio: float = SPECKLE_RATIO) -> tuple[np.ndarray, int]:
    """Replace isolated outliers on the mirror (a hot pixel, a glint, a path-tracing
    firefly: luminance above ``ratio`` × its 5×5 median) by that median, outside ``keep``
    (the sun's pixels). A single such pixel, unwrapped, would light the whole env map.

    Returns the image (a copy only when something changed) and the number replaced."""
    import cv2


    cx, cy = fit.centre_px
    r = fit.radius_px + 4
    x0, x1 = max(0, int(cx - r)), min(camera.width, int(cx + r) + 1)
    y0, y1 = max(0, int(cy - r)), min(camera.height, int(cy + r) + 1)
    crop = np.ascontiguousarray(image[y0:y1, x0:x1], dtype=np.float32)
    med = cv2.medianBlur(crop, 5)
    lum, lmed = luminance(crop), luminance(med)
    bad = lum > ratio * np.maximum(lmed, 1e-30)
    if keep is not None:
        bad &= ~np.asarray(keep, bool)[y0:y1, x0:x1]
    n = int(bad.sum())
    if n == 0:
        return image, 0
    out = np.array(image, dtype=np.float32, copy=True)
    sub = out[y0:y1, x0:x1]
    sub[bad] = med[bad]
    return out, n


def _ray_hits_sphere(o, d, c, r):
    oc = o - c
    b = np.einsum("ij,ij->i", oc, d)
    q = np.einsum("ij,ij->i", oc, oc) - r * r
    disc = b * b - q
    t = -b - np.sqrt(np.maximum(disc, 0))
    return (disc > 0) & (t > 1e-6)


def _occluder_masks(fit: SphereFit, camera: Camera, others, board_radius_m, dilate_px: float = 2.0):
    """Masks of mirror pixels whose reflected ray hits another sphere, or the board (the
    horizontal plane through the lowest sphere bottom, within ``board_radius_m`` of the
    row's middle), dilated by ``dilate_px``: ((x0, y0), spheres, board or None) on the
    crop around the mirror whose top-left pixel is (x0, y0)."""
    import cv2

    from calibrate.spheres import pixel_rays

    cx, cy = fit.centre_px
    r = fit.radius_px * 1.2 + 3
    x0, x1 = max(0, int(cx - r)), min(camera.width, int(cx + r) + 1)
    y0, y1 = max(0, int(cy - r)), min(camera.height, int(cy + r) + 1)
    # big spheres: decide on a coarser grid (≥ ~100 px radius) and upsample; the dilation
    # below runs at full resolution
    step = max(1, int(round(fit.radius_px / 100)))
    yy, xx = np.mgrid[y0:y1:step, x0:x1:step]
    d = pixel_rays(camera, np.stack([xx.ravel(), yy.ravel()], axis=1))
    c = fit.centre_cam
    b = d @ c
    disc = b * b - (c @ c - fit.radius_m ** 2)
    on = disc > 0
    t = b - np.sqrt(np.maximum(disc, 0))
    p = d * t[:, None]
    n = (p - c) / fit.radius_m
    w = d - 2 * np.einsum("ij,ij->i", d, n)[:, None] * n
    fits = [f for f in others if f and f is not fit]
    hit_s = np.zeros(len(d), bool)
    for o in fits:
        hit_s |= _ray_hits_sphere(p, w, o.centre_cam, o.radius_m)
    hit_s &= on
    hit_b = None
    if board_radius_m is not None:
        up = camera.world_from_camera[:3, :3][1, :]
        allf = [fit, *fits]
        h0 = min(float(s.centre_cam @ up - s.radius_m) for s in allf)
        mid = np.mean([s.centre_cam for s in allf], axis=0)
        dy = w @ up
        down = on & (dy < -1e-9)
        tt = np.where(down, (h0 - p @ up) / np.where(down, dy, -1.0), 0.0)
        q = p + w * tt[:, None] - mid
        q -= np.outer(q @ up, up)
        hit_b = down & (np.linalg.norm(q, axis=1) < board_radius_m)
    k = 2 * int(math.ceil(dilate_px)) + 1
    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))

    def crop(m):
        m = m.reshape(yy.shape).astype(np.uint8)
        if step > 1:
            m = np.repeat(np.repeat(m, step, axis=0), step, axis=1)[: y1 - y0, : x1 - x0]
        return cv2.dilate(m, ker) > 0

    return (x0, y0), crop(hit_s), (crop(hit_b) if hit_b is not None else None)


def fill_masked(env: np.ndarray, valid: np.ndarray, *, levels: int | None = None) -> np.ndarray:
    """Fill invalid pixels of an equirectangular map smoothly (push–pull, Gortler et al.
    1996): weighted 2× averaging down to a coarse level, then back up, keeping valid pixels
    exact. Pixels are weighted by their solid angle (sin θ)."""
    import cv2

    h, w = valid.shape
    sin_t = np.sin(np.linspace(0, np.pi, h))[:, None]
    wgt = (valid * np.maximum(sin_t, 1e-3)).astype(np.float32)
    val = np.asarray(env, dtype=np.float32)
    pyr = []
    cur_v, cur_w = val * wgt[..., None], wgt.copy()
    nlev = levels or int(math.log2(min(h, w))) - 1
    for _ in range(nlev):
        pyr.append((cur_v, cur_w))
        hh, ww = cur_w.shape
        if hh < 4 or ww < 4:
            break
        cur_v = cv2.resize(cur_v, (ww // 2, hh // 2), interpolation=cv2.INTER_AREA)
        cur_w = cv2.resize(cur_w, (ww // 2, hh // 2), interpolation=cv2.INTER_AREA)
    est = cur_v / np.maximum(cur_w, 1e-30)[..., None]
    if np.any(cur_w <= 0):
        mean = (cur_v.sum(axis=(0, 1)) / max(cur_w.sum(), 1e-30))
        est[cur_w <= 0] = mean
    for v_l, w_l in reversed(pyr):
        hh, ww = w_l.shape
        up = cv2.resize(est, (ww, hh), interpolation=cv2.INTER_LINEAR)
        a = np.clip(w_l / np.maximum(w_l.max(), 1e-30) * 4, 0, 1)[..., None]
        here = v_l / np.maximum(w_l, 1e-30)[..., None]
        est = np.where(w_l[..., None] > 0, a * here + (1 - a) * up, up)
    out = np.where(valid[..., None], val, est)
    return out.astype(np.float32)


def unwrap_mirror(image: np.ndarray, fit: SphereFit, camera: Camera, *, reflectance=(0.52, 0.52, 0.52),
                  fresnel=None, width: int = 1024, height: int | None = None,
                  other_spheres: list[SphereFit] = (), board_radius_m: float | None = 0.3,
                  camera_cone_deg: float = 3.0, rim_px: float = 2.0, sun_mask_px: np.ndarray | None = None,
                  fill: bool = True, keep_board: bool = False) -> MirrorEnv:
    """Unwrap the mirror sphere into a world-frame env map (Mitsuba envmap convention).

    Parameters
    ----------
    image : (H, W, 3) float32 probe HDR image (radiance, HDR units).
    fit : the mirror's SphereFit; camera : the probe camera (K, dist, world_from_camera).
    reflectance : (3,) the mirror's reflectance (the rig's ``reflectance``).
    fresnel : rigs.model.Fresnel, optional — then reflectance × F(θ_i; n, k) / F(0; n, k).
    width, height : env size (default 1024 × 512).
    other_spheres : the board's other fits (their reflections are masked).
    board_radius_m : float or None — mask rays hitting the board plane within this radius.
    camera_cone_deg : half angle of the masked cone around the camera.
    rim_px : directions read within this distance of the silhouette are masked.
    sun_mask_px : (H, W) bool, optional — image pixels spoilt by the sun (masked as 'sun').
    fill : fill masked directions (push–pull); keep_board : do not mask the board.

    Returns
    -------
    MirrorEnv
    """
    import cv2

    img = np.asarray(image, dtype=np.float32)
    W = int(width)
    H = int(height) if height is not None else W // 2
    if W < 8 or H < 4:
        raise ProbeError(f"env size {W}×{H} too small")
    if not fit:
        raise ProbeError(f"mirror sphere fit failed: {fit.reason}")
    R = camera.world_from_camera[:3, :3]
    dirs_w = _env_directions32(W, H)
    omega = (dirs_w @ R).astype(np.float32)  # world → camera: R^T ω (row vectors)
    c = fit.centre_cam
    rho = fit.radius_m
    p, n, v, ok = mirror_points(omega, c, rho)
    px = project_cam(camera, p)
    # how far inside the silhouette (pixels ≈ f · angular margin)
    # inside the silhouette by ≥ rim_px (pixels ≈ f · angular margin): cos(angle to the
    # axis) > cos(α − rim_px / f), no arccos needed
    unseen = ~ok | (v @ fit.axis.astype(np.float32) < math.cos(fit.alpha_rad - rim_px / camera.fx))
    inb = (px[:, 0] >= 0) & (px[:, 0] <= camera.width - 1) & (px[:, 1] >= 0) & (px[:, 1] <= camera.height - 1)
    unseen |= ~inb
    mapx = px[:, 0].reshape(H, W).astype(np.float32)
    mapy = px[:, 1].reshape(H, W).astype(np.float32)
    img, n_speckles = despeckle_sphere(img, fit, camera, keep=sun_mask_px)
    env = cv2.remap(img, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    cos_i = np.clip(np.einsum("ij,ij->i", -v, n), 0, 1)
    refl = np.asarray(reflectance, dtype=np.float64)
    if fresnel is not None:
        f = fresnel_conductor(cos_i, fresnel.n, fresnel.k) / fresnel_conductor(np.ones(1), fresnel.n, fresnel.k)
        refl = refl * f
        env = env / refl.reshape(H, W, 3).astype(np.float32)
    else:
        env = env / refl.astype(np.float32)
    masks = {"unseen": unseen.reshape(H, W)}
    # the camera: directions from the sphere back toward it
    to_cam = -c / np.linalg.norm(c)
    masks["camera"] = (omega @ to_cam > math.cos(math.radians(camera_cone_deg))).reshape(H, W)
    # neighbours and board: decided per image pixel (forward reflection), then dilated by
    # the pixel filter's reach so their blurred edges go too, and pulled back to the env
    (ox, oy), spheres_px, board_px = _occluder_masks(fit, camera, other_spheres,
                                                     None if keep_board else board_radius_m, dilate_px=rim_px)
    cmapx, cmapy = mapx - np.float32(ox), mapy - np.float32(oy)

    def to_env(m_img):
        if m_img is None:
            return np.zeros((H, W), bool)
        e = cv2.remap(m_img.astype(np.float32), cmapx, cmapy, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return e > 0

    masks["spheres"] = to_env(spheres_px) & ~masks["unseen"]
    masks["board"] = to_env(board_px) & ~masks["unseen"]
    if sun_mask_px is not None:
        sm = np.asarray(sun_mask_px)
        sh, sw = spheres_px.shape
        masks["sun"] = to_env(sm[oy:oy + sh, ox:ox + sw]) if sm.shape == img.shape[:2] else to_env(None)
    else:
        masks["sun"] = np.zeros((H, W), bool)
    out = MirrorEnv(env.astype(np.float32), masks, np.stack([mapx, mapy], axis=-1),
                    cos_i.reshape(H, W).astype(np.float32), n_speckles)
    if fill:
        valid = out.valid
        if valid.sum() < 0.05 * valid.size:
            raise ProbeError(f"mirror sphere: only {valid.mean():.1%} of the env is visible")
        out.env = fill_split(out.env, valid)
    return out


def fill_split(env: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """:func:`fill_masked` separately above and below the horizon (row (H−1)/2), so the sky
    is filled from sky and the ground from ground (the horizon is a real discontinuity);
    a half with under 0.2 % valid pixels is filled from the whole map."""
    h = valid.shape[0]
    rows = np.arange(h)[:, None]
    up = np.broadcast_to(rows <= (h - 1) / 2, valid.shape)
    out = np.array(env, dtype=np.float32, copy=True)
    whole = None
    # ground sources start a few degrees below the horizon: the horizon band mixes sky in
    # (pixel blur on the mirror's rim), and a bright source there floods the filled ground
    below = np.broadcast_to(rows / (h - 1) * 180.0 > 90.0 + GROUND_SOURCE_DEG, valid.shape)
    for half, src in ((up, up), (~up, below)):
        v = valid & src
        if v.sum() < 0.002 * half.sum():
            v = valid & half  # not enough deep ground: take the band under the horizon
        if v.sum() >= 0.002 * half.sum():
            f = fill_masked(env, v)
        else:
            whole = fill_masked(env, valid) if whole is None else whole
            f = whole
        out[half & ~valid] = f[half & ~valid]
    out[valid] = np.asarray(env, np.float32)[valid]
    return out


AUREOLE_RING_DEG = 10.0  # the profile is fitted on sky this far beyond the hole's edge (at least)
AUREOLE_MAX_GAIN = 4.0  # the refill never exceeds this × the brightest sky of the ring
AUREOLE_MIN_SLOPE_PER_DEG = -0.005  # log-radiance slope toward the sun below which there is an aureole


def fill_aureole(env: np.ndarray, hole: np.ndarray, valid: np.ndarray, to_sun) -> tuple[np.ndarray, dict]:
    """Refill the sun's hole in the sky (``hole``: the env's ``sun`` mask) with the
    circumsolar profile: per channel, log L = a + b·γ + c·y (γ the angle from the sun,
    radians; y the direction's height) fitted, weighted by solid angle, on the ``valid`` sky
    between the hole's edge γ_max and γ_max + max(:data:`AUREOLE_RING_DEG`, γ_max / 2), and
    evaluated in the hole's sky part (the ground is not the aureole's). Only where the sky
    does brighten toward the sun (b < 0 in every channel) — otherwise (a cloud, an overcast
    sky) the smooth fill stays. Returns (env, report): ``applied``, ``hole_deg``, ``slope_per_deg``.
    """
    h, w = hole.shape
    valid = np.asarray(valid, bool).reshape(h, w)
    d = _env_directions32(w, h).astype(np.float64).reshape(h, w, 3)
    s = np.asarray(to_sun, np.float64)
    s = s / np.linalg.norm(s)
    gam = np.arccos(np.clip(d @ s, -1, 1))
    sky = d[..., 1] > 0
    target = hole & sky
    if not target.any():
        return env, {"applied": False, "reason": "no sky in the sun's hole"}
    gmax = float(gam[target].max())
    ring_w = max(math.radians(AUREOLE_RING_DEG), 0.5 * gmax)
    ring = valid & sky & ~hole & (gam >= gmax) & (gam < gmax + ring_w)
    rep: dict = {"hole_deg": math.degrees(gmax)}
    if ring.sum() < 30:
        return env, {**rep, "applied": False, "reason": f"only {int(ring.sum())} sky pixels around the hole"}
    th = (np.arange(h) + 0.5) / h * math.pi
    wgt = np.broadcast_to(np.sin(th)[:, None], (h, w))[ring]
    A = np.stack([np.ones(int(ring.sum())), gam[ring], d[..., 1][ring]], axis=1)
    vals = np.asarray(env, np.float64)[ring]
    if np.any(vals <= 0):
        return env, {**rep, "applied": False, "reason": "non-positive sky around the hole"}
    sw = np.sqrt(wgt)[:, None]
    coef, *_ = np.linalg.lstsq(A * sw, np.log(vals) * sw, rcond=None)
    rep["slope_per_deg"] = [float(v) for v in np.radians(coef[1])]
    if np.any(coef[1] > math.degrees(AUREOLE_MIN_SLOPE_PER_DEG)):
        return env, {**rep, "applied": False, "reason": "the sky does not brighten toward the sun"}
    At = np.stack([np.ones(int(target.sum())), gam[target], d[..., 1][target]], axis=1)
    fill = np.exp(At @ coef)
    fill = np.minimum(fill, AUREOLE_MAX_GAIN * vals.max(axis=0))
    out = np.array(env, dtype=np.float32, copy=True)
    out[target] = fill.astype(np.float32)
    return out, {**rep, "applied": True}
