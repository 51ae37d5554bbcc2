"""The whole lighting recovery from one probe HDR image: sky env (sun removed) + sun.

Steps (Debevec et al. 2004; each in its module):

1. find and fit the board's spheres (:mod:`calibrate.spheres`);
2. the sun on the mirror: the pixels it spoils (blob + ``clipped`` photosites, dilated)
   (:func:`calibrate.sun.sun_mask_image`);
3. unwrap the mirror (:mod:`calibrate.mirror`) twice: ``env`` — camera, other spheres,
   board, unseen directions and the sun masked and filled (written as ``env.exr``); and the
   *local* sky — the same but with the board kept, which is what the diffuse sphere beside
   the mirror actually sees below the horizon (used only for D_sky); once the sun's
   direction is known, the sun's hole in both is refilled with the circumsolar profile
   (:func:`calibrate.mirror.fill_aureole`);
4. the sun's direction from the black sphere's highlight (a Gaussian-PSF fit on the merged
   mosaic's photosites when the HDR header says which colour each pixel measured), cross-checked with the mirror's
   blob and, given site and time, the ephemeris (:mod:`calibrate.sun`,
   :mod:`calibrate.ephemeris`); none of these → overcast (no sun);
5. the sun's irradiance per channel from the diffuse sphere by least squares.

Outputs in ``out_dir``: ``env.exr`` (float32, with a ``mask`` channel: 1 where the value was
filled rather than measured), ``sun.json`` (only when there is a sun), ``lighting.json``
(sphere fits, sun observations and cross-check angles, irradiance fit and residuals, the
sun:sky horizontal irradiance ratio, masks' coverage), ``sky_preview.png`` (the sky
tonemapped, the sun marked), ``diffuse_check.png`` (the diffuse sphere observed | predicted
| 10× difference).

Public objects
--------------
- :func:`recover_lighting` → :class:`LightingResult`
"""

from __future__ import annotations

import math
import os
import time as _time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from calibrate.mirror import MASK_NAMES, MirrorEnv, fill_aureole, fill_split, unwrap_mirror
from calibrate.spheres import ProbeError, find_spheres
from calibrate.sun import (IrradianceFit, angle_deg, black_highlight, mirror_blob, photosites_from_attributes,
                           solve_irradiance, sun_mask_image)
from calibrate.preview import tonemap, write_png
from rigs.atomic import atomic_write_json
from rigs.camera import Camera
from rigs.jsonio import to_jsonable
from rigs.lighting import Sun, direction_to_pixel, save_sun
from rigs.model import ProbeBoard, Site

CROSS_CHECK_WARN_DEG = 1.0


@dataclass
class LightingResult:
    """What :func:`recover_lighting` found.

    Attributes
    ----------
    env : (H, W, 3) float32 sky (sun removed, masked directions filled), world frame.
    env_filled : (H, W) bool — directions filled rather than measured.
    sun : rigs.lighting.Sun or None (overcast).
    fits : list of SphereFit (board order).
    observations : dict 'black' / 'mirror' → SunObservation.
    irradiance_fit : IrradianceFit (residuals on the diffuse sphere).
    cross_check_deg : dict — angles between the sun estimates.
    sun_sky_ratio : float — sun : sky horizontal irradiance (G channel; 0 when no sun).
    report : dict — everything written to lighting.json.
    """

    env: np.ndarray
    env_filled: np.ndarray
    sun: Sun | None
    fits: list
    observations: dict
    irradiance_fit: IrradianceFit
    cross_check_deg: dict = field(default_factory=dict)
    sun_sky_ratio: float = 0.0
    report: dict = field(default_factory=dict)
    masks: dict = field(default_factory=dict)

    @property
    def residuals(self) -> dict:
        """The diffuse sphere's fit residuals (``irradiance_fit.to_dict()``; docs/lighting.md)."""
        return self.irradiance_fit.to_dict()


def _check_image(rgb) -> np.ndarray:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ProbeError(f"probe image: expected an (H, W, 3) array, got shape {a.shape}")
    a = a.astype(np.float32, copy=False)
    bad = ~np.isfinite(a)
    if bad.any():
        raise ProbeError(f"probe image: {int(bad.any(axis=2).sum())} pixels are NaN or infinite")
    return np.maximum(a, 0)


def recover_lighting(probe_rgb: np.ndarray, *, board: ProbeBoard, camera: Camera, out_dir=None,
                     env_width: int = 1024, clipped_mask: np.ndarray | None = None,
                     site: Site | None = None, time: datetime | None = None, lmax: int = 8,
                     time_source: str | None = None, hdr_attributes: dict | None = None) -> LightingResult:
    """Recover the sky env and the sun from a probe HDR image.

    Parameters
    ----------
    probe_rgb : (H, W, 3) float32, linear HDR radiance of the probe camera (HDR units).
    board : rigs.model.ProbeBoard — the rig's spheres (left to right), reflectances, albedo.
    camera : rigs.camera.Camera — the probe camera: K, distortion, world_from_camera.
    out_dir : path, optional — write env.exr, sun.json, lighting.json and the previews.
    env_width : env width (height = width / 2).
    clipped_mask : (H, W) bool, optional — photosites clipped in every frame (the HDR's
        ``clipped`` channel).
    site, time : optional — the ephemeris cross-check (time must carry a UTC offset).
    lmax : SH order of the cosine convolution.
    time_source : optional — where ``time`` came from (recorded in lighting.json).
    hdr_attributes : optional — the probe HDR's EXR header (``read_exr``'s metadata): its
        ``cfaPattern`` and ``colorMatrix`` let the black sphere's highlight be fitted on the
        merged mosaic's photosites (:func:`calibrate.sun.photosites_from_attributes`), so
        demosaicing does not move the sun; without them the fit uses luminance.

    Returns
    -------
    LightingResult

    Raises
    ------
    ProbeError
        A sphere not found, a failed fit, an unusable diffuse sphere, bad input.
    """
    t0 = _time.perf_counter()
    img = _check_image(probe_rgb)
    if clipped_mask is not None:
        clipped_mask = np.asarray(clipped_mask) > 0
        if clipped_mask.shape != img.shape[:2]:
            raise ProbeError(f"clipped mask has shape {clipped_mask.shape}, image {img.shape[:2]}")
    if env_width < 16 or env_width % 2:
        raise ProbeError(f"env width must be an even number >= 16, got {env_width}")
    kinds = [s.kind for s in board.spheres]
    for k in ("mirror", "diffuse"):
        if k not in kinds:
            raise ProbeError(f"probe board has no {k} sphere (has {', '.join(kinds) or 'none'})")
    layout: dict = {}
    fits = find_spheres(img, board, camera, clipped_mask=clipped_mask, layout_report=layout)
    timings = {"spheres_s": _time.perf_counter() - t0}
    by_kind = {f.kind: f for f in fits}
    mfit = by_kind["mirror"]
    mspec = board.spheres[mfit.index]
    others = [f for f in fits if f is not mfit]
    t1 = _time.perf_counter()
    spoilt, core = sun_mask_image(img, mfit, camera, clipped_mask=clipped_mask)
    refl = mspec.reflectance if mspec.reflectance is not None else (0.52, 0.52, 0.52)
    kw = dict(reflectance=refl, fresnel=mspec.fresnel, width=env_width, height=env_width // 2,
              other_spheres=others, sun_mask_px=spoilt)
    # one unwrap, two fills: the exported sky (board masked) and the local sky (board kept)
    mir = unwrap_mirror(img, mfit, camera, fill=False, **kw)
    raw = mir.env
    valid = mir.valid
    if valid.sum() < 0.05 * valid.size:
        raise ProbeError(f"mirror sphere: only {valid.mean():.1%} of the env is visible")
    mir.env = fill_split(raw, valid)
    valid_local = ~np.logical_or.reduce([m for k, m in mir.masks.items() if k != "board"])
    local = MirrorEnv(fill_split(raw, valid_local), {}, None, None)
    timings["unwrap_s"] = _time.perf_counter() - t1
    t2 = _time.perf_counter()
    obs = {"mirror": mirror_blob(img, mfit, camera, core, clipped_mask=clipped_mask)}
    if "black" in by_kind:
        photosites, why = photosites_from_attributes(hdr_attributes)
        if photosites is not None:  # the values as merged: clamping negative noise would bend the inverse
            photosites.image = np.asarray(probe_rgb, np.float32)
        obs["black"] = black_highlight(img, by_kind["black"], camera, clipped_mask=clipped_mask,
                                       photosites=photosites)
        if photosites is None:
            obs["black"].extra["photosites"] = why if hdr_attributes is not None else "no HDR header given"
    cross = {}
    to_sun = None
    if obs.get("black") is not None and obs["black"].detected:
        to_sun = obs["black"].to_sun
        if obs["mirror"].detected:
            cross["black_vs_mirror"] = angle_deg(obs["black"].to_sun, obs["mirror"].to_sun)
    elif obs["mirror"].detected:
        to_sun = obs["mirror"].to_sun
    aureole: dict = {"applied": False, "reason": "no sun"}
    if to_sun is not None and mir.masks["sun"].any():
        # the sun's hole: refilled with the circumsolar profile, in both skies
        mir.env, aureole = fill_aureole(mir.env, mir.masks["sun"], mir.valid, to_sun)
        local.env, _ = fill_aureole(local.env, mir.masks["sun"], valid_local, to_sun)
    ephem = None
    if site is not None and time is not None:
        from calibrate.ephemeris import solar_direction

        ephem = solar_direction(time, site.latitude_deg, site.longitude_deg,
                                elevation_m=site.elevation_m)
        if to_sun is not None:
            cross["estimate_vs_ephemeris"] = angle_deg(to_sun, ephem)
    warnings = [f"sun directions disagree by {v:.2f}° ({k})" for k, v in cross.items()
                if v > CROSS_CHECK_WARN_DEG]
    for i, dev in (layout.get("refit") or {}).items():
        what = "failed" if dev is None else f"was {100 * dev:+.1f} % off in distance"
        warnings.append(f"probe sphere {i}: its first fit {what}; refit where the board's layout puts it")
    dfit = by_kind["diffuse"]
    albedo = board.spheres[dfit.index].albedo or (0.30, 0.31, 0.32)
    irr = solve_irradiance(img, dfit, camera, local.env, albedo=albedo, to_sun=to_sun, others=others, lmax=lmax)
    timings["sun_s"] = _time.perf_counter() - t2
    sun = None
    if to_sun is not None:
        if max(irr.irradiance) <= 0:
            warnings.append("a sun highlight was seen but the diffuse sphere shows no sunlight")
        else:
            sun = Sun(tuple(float(v) for v in to_sun), tuple(float(v) for v in irr.irradiance))
    e_sky = irr.sky_irradiance_horizontal
    ratio = 0.0
    if sun is not None:
        ratio = float(sun.irradiance[1] * max(sun.to_sun[1], 0.0) / max(e_sky[1], 1e-30))
    filled = ~mir.valid
    report = {
        "spheres": [f.to_dict() for f in fits],
        "layout": layout,
        "sun": None if sun is None else {**sun.to_dict(), "elevation_deg": sun.elevation_deg},
        "overcast": sun is None,
        "observations": {k: v.to_dict() for k, v in obs.items()},
        "cross_check_deg": cross,
        "ephemeris_to_sun": None if ephem is None else [float(v) for v in ephem],
        "estimate_vs_ephemeris": cross.get("estimate_vs_ephemeris"),
        "ephemeris": _ephemeris_status(site, time, to_sun, time_source),
        "irradiance_fit": irr.to_dict(),
        "sky_irradiance_horizontal": [float(v) for v in e_sky],
        "sun_sky_ratio": ratio,
        "mirror_speckles_replaced": int(mir.speckles),
        "sun_hole_fill": aureole,
        "env": {"width": env_width, "height": env_width // 2,
                "filled_fraction": float(filled.mean()),
                "masks": {k: float(mir.masks[k].mean()) for k in MASK_NAMES}},
        "warnings": warnings,
        "timings_s": timings,
    }
    res = LightingResult(mir.env, filled, sun, fits, obs, irr, cross, ratio, report, mir.masks)
    if out_dir is not None:
        write_outputs(res, out_dir, probe_rgb=img)
    return res


def _ephemeris_status(site: Site | None, time: datetime | None, to_sun, source: str | None) -> dict:
    """lighting.json's ``ephemeris``: the time used (UTC) and its source, or why no check ran."""
    if site is None:
        return {"checked": False, "reason": "the rig has no [site]"}
    if time is None:
        return {"checked": False, "reason": "no shot time (a time with a UTC offset)"}
    utc = time.astimezone(timezone.utc).isoformat()
    if to_sun is None:
        return {"checked": False, "reason": "no sun was measured", "time_utc": utc, "time_source": source}
    return {"checked": True, "time_utc": utc, "time_source": source}


def write_outputs(res: LightingResult, out_dir, *, probe_rgb: np.ndarray | None = None) -> dict:
    """env.exr (+ ``mask`` channel), sun.json, lighting.json, sky_preview.png, diffuse_check.png."""
    from calibrate.exr import write_exr

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"env": write_exr(out / "env.exr", res.env, channels={"mask": res.env_filled.astype(np.float32)},
                              attributes={"unlight_source": "calibrate.lighting"})}
    sun_path = out / "sun.json"
    if res.sun is not None:
        save_sun(sun_path, res.sun, source="calibrate.lighting")
        paths["sun"] = sun_path
    elif sun_path.exists():
        os.unlink(sun_path)  # a stale sun from an earlier run would lie about this shot
    atomic_write_json(out / "lighting.json", to_jsonable(res.report))
    paths["lighting"] = out / "lighting.json"
    paths["sky_preview"] = write_png(out / "sky_preview.png", _sky_preview(res))
    if probe_rgb is not None:
        paths["diffuse_check"] = write_png(out / "diffuse_check.png", _diffuse_preview(res, probe_rgb))
    return paths


def _tonemap(a: np.ndarray, white: float) -> np.ndarray:
    return tonemap(a, exposure=1.0 / max(white, 1e-30))


def _sky_preview(res: LightingResult) -> np.ndarray:
    import cv2

    env = res.env
    h, w = env.shape[:2]
    upper = env[: h // 2]
    img = _tonemap(env, float(np.percentile(upper, 99.5)))
    img[res.env_filled] = (img[res.env_filled] * 0.6).astype(np.uint8)
    if res.sun is not None:
        col, row = direction_to_pixel(np.asarray(res.sun.to_sun), w, h)
        c = (int(round(float(col))), int(round(float(row))))
        cv2.circle(img, c, max(4, w // 80), (255, 40, 40), 2, cv2.LINE_AA)
        cv2.drawMarker(img, c, (255, 40, 40), cv2.MARKER_CROSS, max(8, w // 40), 1, cv2.LINE_AA)
    return img


def _diffuse_preview(res: LightingResult, probe: np.ndarray) -> np.ndarray:
    f = next(x for x in res.fits if x.kind == "diffuse")
    r = int(math.ceil(f.radius_px)) + 2
    cx, cy = (int(round(v)) for v in f.centre_px)
    hh, ww = probe.shape[:2]
    y0, y1, x0, x1 = max(0, cy - r), min(hh, cy + r + 1), max(0, cx - r), min(ww, cx + r + 1)
    fit = res.irradiance_fit
    obs = np.zeros((y1 - y0, x1 - x0, 3))
    pred = np.zeros_like(obs)
    xi, yi = fit.pixels[:, 0].astype(int) - x0, fit.pixels[:, 1].astype(int) - y0
    obs[yi, xi] = fit.observed
    pred[yi, xi] = fit.predicted
    white = float(np.percentile(fit.observed, 99.5))
    diff = 0.5 * white + 10 * (obs - pred)
    diff[(obs == 0).all(axis=2)] = 0
    panel = np.concatenate([obs, pred, diff], axis=1)
    scale = max(1, 160 // max(1, panel.shape[0]))
    out = _tonemap(panel, white)
    return np.repeat(np.repeat(out, scale, axis=0), scale, axis=1)
