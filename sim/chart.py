"""A virtual ColorChecker Classic photographed under a virtual sky, written as a real DNG.

The chart's 24 patches are colour-science's measured reflectance spectra
(``colour.SDS_COLOURCHECKERS``, "BabelColor Average" by default), mounted in a black frame and
placed in perspective in front of a weathered marble wall under a strip of sky, as a field
user would shoot it beside the probe (docs/colour.md). The light on the chart's plane is
spectral: the sun's beam (a 5778 K spectrum through the atmosphere's spectral transmittance,
:func:`sim.sky.sun_transmittance`, at the illuminance :func:`sim.sky.sun_for` gives) times the
cosine of its incidence, plus the sky and ground of the preset's env map integrated over the
chart's hemisphere (cosine-weighted), given the CIE daylight spectrum of that light's
correlated colour temperature (a Planckian spectrum below 4000 K). Radiance is ρ(λ)·E(λ)/π.

The virtual camera is *not* colorimetric: its spectral sensitivities are a real camera's
(``colour.MSDS_CAMERA_SENSITIVITIES``, "Nikon 5100 (NPL)"), and its DNG colour matrices are
fitted the way a raw converter's are, by least squares XYZ → camera over a training chart (Ohta's
ColorChecker spectra, not the rendered ones) under each calibration illuminant, white-preserving
(the illuminant's white maps exactly to its camera neutral): a dual-illuminant DNG like a real
camera's (ColorMatrix1 Standard A, ColorMatrix2 D65, AsShotNeutral the camera's neutral of the
light on the chart), so the merge interpolates them at the scene white (DNG spec chapter 6) and
the HDR's own colour carries the camera's real metameric error that the chart correction must
remove. Camera
signals are normalised so that the merge (docs/conventions.md, "HDR images") returns ≈ XYZ →
Rec.709 in the sky module's photometric HDR units; the mosaic then goes through
:class:`sim.sensor.SensorModel` (shot + read noise, 14-bit, clipping) and :mod:`sim.dng`, so a
test runs the real ``calibrate hdr`` / ``calibrate colour`` path on it.

Public objects
--------------
- :func:`chart_irradiance` → (spectrum (81,), info); :func:`virtual_camera` → :class:`SpectralCamera`
- :func:`render_chart` → :class:`ChartShot` (camera-RGB image, true XYZ of each patch, corners)
- :func:`chart_dng` (bytes of one DNG), :func:`save_chart_dng`
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from rigs.errors import SimError

LAM_NM = np.arange(380.0, 781.0, 5.0)
CHART_SPECTRA = "BabelColor Average"
TRAINING_SPECTRA = "ColorChecker N Ohta"
CAMERA_SENSITIVITIES = "Nikon 5100 (NPL)"
FRAME_REFLECTANCE = 0.035  # the chart's black frame
#: chart layout in millimetres (ColorChecker Classic: 279 × 216 mm card, 40 mm patches on a
#: 46 mm pitch... here the patch field only, with a 12 mm black border)
PATCH_MM, PITCH_MM, BORDER_MM = 40.0, 46.0, 12.0


class ChartError(SimError):
    """Bad virtual chart parameters (unknown preset, a chart facing away from all light)."""


def _colour():
    import warnings

    import colour

    warnings.filterwarnings("ignore", module="colour")
    return colour


def _shape():
    return _colour().SpectralShape(380, 780, 5)


def _cmfs() -> np.ndarray:
    colour = _colour()
    return colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(_shape()).values


def chart_reflectances(name: str = CHART_SPECTRA) -> tuple[list[str], np.ndarray]:
    """(patch names, (24, 81) reflectance spectra 380…780 nm step 5)."""
    colour = _colour()
    sds = colour.SDS_COLOURCHECKERS[name]
    names = list(sds.keys())
    return names, np.array([sds[k].copy().align(_shape()).values for k in names], np.float64)


def _daylight(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """A relative spectrum for light of chromaticity ``xy``: CIE daylight at its CCT (≥ 4000 K),
    else Planckian."""
    colour = _colour()
    cct = float(colour.temperature.xy_to_CCT(xy, method="McCamy 1992"))
    if not math.isfinite(cct) or cct <= 0:
        cct = 6504.0
    if cct >= 4000.0:
        xy_d = colour.temperature.CCT_to_xy_CIE_D(min(cct, 25000.0))
        sd = colour.sd_CIE_illuminant_D_series(xy_d)
    else:
        sd = colour.sd_blackbody(max(cct, 1000.0))
    return sd.copy().align(_shape()).values.astype(np.float64), cct


def chart_normal(lighting) -> np.ndarray:
    """The chart faces the sun (docs/colour.md); under an overcast sky it faces north, 45° up."""
    if lighting.sun is not None:
        return np.asarray(lighting.sun.to_sun, np.float64)
    n = np.array([0.0, math.sin(math.radians(45)), -math.cos(math.radians(45))])
    return n / np.linalg.norm(n)


def chart_irradiance(lighting, normal=None) -> tuple[np.ndarray, dict[str, Any]]:
    """Spectral irradiance on the chart's plane, (81,) scaled so that ∫E·ȳ = illuminance (lux).

    Returns the spectrum and ``info`` (illuminance of sun and sky, CCT of the sky light and of
    the total, the normal).
    """
    from calibrate.color import REC709_TO_XYZ
    from rigs.lighting import env_directions, env_solid_angles
    from sim import sky

    n = chart_normal(lighting) if normal is None else np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    env = lighting.env
    h, w = env.shape[:2]
    cosw = np.clip(env_directions(w, h) @ n, 0.0, None) * env_solid_angles(w, h)
    e_sky_709 = (env.astype(np.float64) * cosw[..., None]).sum(axis=(0, 1))
    xyz_sky = REC709_TO_XYZ @ e_sky_709
    cmf = _cmfs()
    s_sky, cct_sky = _daylight(_colour().XYZ_to_xy(xyz_sky))
    e = s_sky / (s_sky @ cmf[:, 1]) * xyz_sky[1]
    e_sun = 0.0
    if lighting.sun is not None:
        d = np.asarray(lighting.sun.to_sun, np.float64)
        el = math.degrees(math.asin(max(-1.0, min(1.0, d[1]))))
        spec = sky._planck(LAM_NM, sky.SUN_TEMPERATURE_K) * sky.sun_transmittance(
            el, float(lighting.meta.get("turbidity", 3.0)), LAM_NM)
        y_sun = float((REC709_TO_XYZ @ np.asarray(lighting.sun.irradiance, np.float64))[1])
        e_sun = y_sun * max(0.0, float(d @ n))
        if spec @ cmf[:, 1] > 0:
            e = e + spec / (spec @ cmf[:, 1]) * e_sun
    if not e @ cmf[:, 1] > 0:
        raise ChartError(f"virtual chart: no light reaches the chart's plane (normal {n.tolist()})")
    xyz = e @ cmf
    cct = float(_colour().temperature.xy_to_CCT(_colour().XYZ_to_xy(xyz), method="McCamy 1992"))
    return e, {"normal": n.tolist(), "sky_lux": float(xyz_sky[1]), "sun_lux": float(e_sun),
               "lux": float(xyz[1]), "cct_sky_k": cct_sky, "cct_k": cct}


@dataclass(frozen=True)
class SpectralCamera:
    """A camera with spectral sensitivities ``sens`` (81, 3) and its fitted colour matrices."""

    name: str
    sens: np.ndarray
    color_matrix: np.ndarray  # XYZ (D65) → camera, as in a DNG
    signal_scale: float       # camera-signal divisor: the merge's green-preserving scale
    color_matrix_a: np.ndarray | None = None  # XYZ (Standard A) → camera: the DNG's ColorMatrix1

    def neutral(self, spd: np.ndarray) -> np.ndarray:
        """The camera's neutral (G = 1) under a light of spectrum ``spd`` (81,): AsShotNeutral."""
        n = np.asarray(spd, np.float64) @ self.sens
        return n / n[1]

    def signal(self, radiance_spd: np.ndarray) -> np.ndarray:
        """Camera signal (..., 3) of radiance spectra (..., 81) in photometric units."""
        k = 1.0 / _cmfs()[:, 1].sum()  # shared with the XYZ normalisation in render_chart
        return (np.asarray(radiance_spd) @ self.sens) * k / self.signal_scale


def _fit_color_matrix(refl: np.ndarray, spd: np.ndarray, sens: np.ndarray) -> np.ndarray:
    """XYZ → camera (3×3) by least squares over the chart ``refl`` under ``spd``, constrained so
    that the light's own white maps exactly to its camera neutral (each row: equality-constrained
    least squares, solved through its KKT system)."""
    cmf = _cmfs()
    rad = refl * spd
    xyz, cam = rad @ cmf, rad @ sens
    w, n = spd @ cmf, spd @ sens
    kkt = np.block([[2.0 * xyz.T @ xyz, w[:, None]], [w[None, :], np.zeros((1, 1))]])
    return np.array([np.linalg.solve(kkt, np.concatenate([2.0 * xyz.T @ cam[:, i], [n[i]]]))[:3]
                     for i in range(3)])


def virtual_camera(name: str = CAMERA_SENSITIVITIES) -> SpectralCamera:
    """The spectral camera and its two DNG colour matrices (white-preserving least squares over
    Ohta's chart under D65 and under Standard A)."""
    colour = _colour()
    sens = colour.MSDS_CAMERA_SENSITIVITIES[name].copy().align(_shape()).values.astype(np.float64)
    _, refl = chart_reflectances(TRAINING_SPECTRA)
    d65 = colour.SDS_ILLUMINANTS["D65"].copy().align(_shape()).values
    std_a = colour.SDS_ILLUMINANTS["A"].copy().align(_shape()).values
    cm, cm_a = _fit_color_matrix(refl, d65, sens), _fit_color_matrix(refl, std_a, sens)
    c = float(np.abs(cm).max())  # overall scale is free: keep the DNG matrix's entries ≤ 1
    cm, cm_a, sens = cm / c, cm_a / c, sens / c
    from calibrate.color import D65_XYZ

    s = float((cm @ D65_XYZ)[1])
    return SpectralCamera(name, sens, cm, s, cm_a)


@dataclass
class ChartShot:
    """One rendered view: ``signal`` (H, W, 3) camera signal (HDR units, before exposure),
    ``corners`` (4, 2) of the patch field (x, y), ``patch_xyz`` (24, 3) true radiance XYZ,
    ``irradiance`` (81,), ``info``."""

    signal: np.ndarray
    corners: np.ndarray
    patch_xyz: np.ndarray
    irradiance: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)


def _chart_template(px_per_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Material index image of the chart (−1 frame, 0…23 patches) and its patch-field corners."""
    wmm = 6 * PITCH_MM - (PITCH_MM - PATCH_MM) + 2 * BORDER_MM
    hmm = 4 * PITCH_MM - (PITCH_MM - PATCH_MM) + 2 * BORDER_MM
    W, H = int(round(wmm * px_per_mm)), int(round(hmm * px_per_mm))
    idx = np.full((H, W), -1, np.int16)
    for r in range(4):
        for c in range(6):
            x0 = (BORDER_MM + c * PITCH_MM) * px_per_mm
            y0 = (BORDER_MM + r * PITCH_MM) * px_per_mm
            x1, y1 = x0 + PATCH_MM * px_per_mm, y0 + PATCH_MM * px_per_mm
            idx[int(round(y0)):int(round(y1)), int(round(x0)):int(round(x1))] = r * 6 + c
    return idx, np.array([[0, 0], [W, 0], [W, H], [0, H]], np.float64)


def render_chart(preset: str = "sunny-morning", *, width: int = 960, height: int = 640, seed: int = 0,
                 camera: SpectralCamera | None = None, chart_fraction: float = 0.55,
                 tilt_deg: float = 18.0, roll_deg: float = 4.0) -> ChartShot:
    """Render the chart in its surroundings as the camera's (H, W, 3) signal.

    The chart covers about ``chart_fraction`` of the image width, seen at ``tilt_deg`` out of
    plane (a perspective keystone) and rolled by ``roll_deg``, in front of a marble wall (fbm
    texture, Mallett–Yuksel 2019 spectra from its Rec.709 albedo) with a strip of sky above.
    """
    import cv2

    from sim import sky
    from sim.texture import fbm

    colour = _colour()
    cam = camera or virtual_camera()
    try:
        lt = sky.lighting(preset, width=128, height=64)
    except sky.SkyError as exc:
        raise ChartError(str(exc)) from None
    e, info = chart_irradiance(lt)
    names, refl = chart_reflectances()
    cmf = _cmfs()
    k = 1.0 / cmf[:, 1].sum()
    rad = refl * e / math.pi
    patch_xyz = rad @ cmf * k
    patch_sig = cam.signal(rad)
    frame_sig = cam.signal(FRAME_REFLECTANCE * e / math.pi)
    # background: the wall's albedo (Rec.709) → spectra via the Mallett–Yuksel 2019 basis, so the
    # camera signal is linear in the albedo: signal = albedo @ B
    basis = colour.recovery.MSDS_BASIS_FUNCTIONS_sRGB_MALLETT2019.copy().align(_shape()).values
    B = np.stack([cam.signal(basis[:, i] * e / math.pi) for i in range(3)])  # (3 albedo, 3 cam)
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    hs, ws = (height + 3) // 4, (width + 3) // 4  # the texture is smooth: noise at ¼ resolution
    ys, xs = np.mgrid[0:hs, 0:ws].astype(np.float64) * 4.0
    pts = np.stack([xs / 90.0, ys / 90.0, np.full_like(xs, seed * 3.1)], axis=-1).reshape(-1, 3)
    n1 = cv2.resize(fbm(pts, seed=seed, octaves=4).reshape(hs, ws).astype(np.float32), (width, height),
                    interpolation=cv2.INTER_LINEAR).astype(np.float64)
    vein = np.abs(np.sin((xx + yy * 0.4) / 40.0 + 6.0 * n1))
    base = np.array([0.78, 0.74, 0.66])
    albedo = base[None, None] * (0.85 + 0.25 * n1[..., None]) * (1 - 0.25 * (vein[..., None] < 0.15))
    albedo[..., 2] *= 0.97
    img = (albedo.reshape(-1, 3) @ B).reshape(height, width, 3)
    # the sky strip on top (the env map's radiance toward the horizon, as camera signal)
    horizon = int(0.12 * height)
    sky_rgb = np.median(lt.env[lt.env.shape[0] // 2 - 6: lt.env.shape[0] // 2 - 2].reshape(-1, 3), axis=0)
    from calibrate.color import REC709_TO_XYZ

    sky_xyz = REC709_TO_XYZ @ sky_rgb.astype(np.float64)
    s_sky, _ = _daylight(colour.XYZ_to_xy(sky_xyz))
    img[:horizon] = cam.signal(s_sky / (s_sky @ cmf[:, 1]) * sky_xyz[1] / k)
    # the chart: a template warped by a homography (tilt + roll + position)
    ppm = 8.0
    idx, _ = _chart_template(ppm)
    th, tw = idx.shape
    out_w = chart_fraction * width
    sc = out_w / tw
    cx, cy = width * (0.5 + rng.uniform(-0.05, 0.05)), height * (0.55 + rng.uniform(-0.04, 0.04))
    t = math.tan(math.radians(tilt_deg))
    src = np.array([[0, 0], [tw, 0], [tw, th], [0, th]], np.float64)
    half = np.array([[-tw / 2, -th / 2], [tw / 2, -th / 2], [tw / 2, th / 2], [-tw / 2, th / 2]]) * sc
    half[:, 1] *= 1 + t * np.sign(half[:, 0]) * 0.25  # keystone: the right side nearer
    half[:, 0] *= 1 - 0.1 * t
    r = math.radians(roll_deg)
    rot = np.array([[math.cos(r), -math.sin(r)], [math.sin(r), math.cos(r)]])
    dst = half @ rot.T + [cx, cy]
    Hm = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
    table = np.vstack([patch_sig, frame_sig[None]])  # index −1 → the last row (frame)
    tex = table[idx.astype(np.int64)].astype(np.float32)
    warped = cv2.warpPerspective(tex, Hm, (width, height), flags=cv2.INTER_AREA if sc < 1 else cv2.INTER_LINEAR)
    cover = cv2.warpPerspective(np.ones((th, tw), np.float32), Hm, (width, height), flags=cv2.INTER_LINEAR)
    img = img * (1 - cover[..., None]) + warped * cover[..., None]
    field_src = np.array([[BORDER_MM, BORDER_MM], [tw / ppm - BORDER_MM, BORDER_MM],
                          [tw / ppm - BORDER_MM, th / ppm - BORDER_MM],
                          [BORDER_MM, th / ppm - BORDER_MM]]) * ppm
    corners = cv2.perspectiveTransform(field_src[None].astype(np.float32), Hm)[0].astype(np.float64)
    info.update({"patch_signal": patch_sig, "preset": preset, "camera": cam.name, "spectra": CHART_SPECTRA,
                 "patches": names})
    return ChartShot(img.astype(np.float32), corners, patch_xyz, e, info)


def _mosaic_signal(signal: np.ndarray, cfa: np.ndarray) -> np.ndarray:
    h, w = signal.shape[:2]
    out = np.empty((h, w), np.float32)
    for dy in (0, 1):
        for dx in (0, 1):
            out[dy::2, dx::2] = signal[dy::2, dx::2, int(cfa[dy, dx])]
    return out


def chart_dng(preset: str = "sunny-morning", *, width: int = 960, height: int = 640, seed: int = 0,
              white_fraction: float = 0.6, sensitivity: float = 1.0,
              model: str = "Nikon D5100 (virtual, NPL sensitivities)", **render_kw) -> tuple[bytes, ChartShot]:
    """One DNG (bytes) of the rendered chart, exposed so the white patch reaches
    ``white_fraction`` of full scale (f/8, ISO 100, an exact 1/n s shutter).

    ``sensitivity``: the camera's true response over its nominal one (a camera whose ISO is
    optimistic by 20 % has 0.8): the file's metadata does not know it, so its HDR units are off
    by that factor — what :func:`calibrate.colour.match_radiometry` measures between cameras.
    """
    from sim.sensor import structure_sensor

    cam = render_kw.pop("camera", None) or virtual_camera()
    shot = render_chart(preset, width=width, height=height, seed=seed, camera=cam, **render_kw)
    sensor = structure_sensor(width, height, color_matrix=cam.color_matrix, make="Nikon", model=model)
    from sim.dng import write_dng
    sig_white = float(shot.info["patch_signal"][18].max())  # the white patch's brightest channel
    f_number, iso = 8.0, 100
    t = white_fraction * f_number ** 2 / (iso / 100.0) / max(sig_white, 1e-12)
    t *= float(np.exp(np.random.default_rng(seed).uniform(-0.15, 0.15)))  # not exactly on target
    t_exact = Fraction(1, max(1, round(1 / t))) if t < 1 else Fraction(round(t))
    signal = _mosaic_signal(shot.signal, sensor.cfa_colors) * np.float32(sensitivity)
    neutral = cam.neutral(shot.irradiance)  # the camera's white balance on the chart's light
    mosaic = sensor.expose(signal, exposure_s=t_exact, f_number=f_number, iso=iso, rng=np.random.default_rng(seed + 1))
    meta = sensor.dng_metadata(exposure_s=t_exact, f_number=f_number, iso=iso, as_shot_neutral=neutral)
    if cam.color_matrix_a is not None:  # dual illuminant: ColorMatrix1 Standard A (17), ColorMatrix2 D65 (21)
        meta.update(color_matrix=cam.color_matrix_a, calibration_illuminant_1=17,
                    color_matrix_2=cam.color_matrix, calibration_illuminant_2=21)
    data = write_dng(mosaic, **meta)
    shot.info.update({"exposure_s": str(t_exact), "f_number": f_number, "iso": iso, "as_shot_neutral": neutral})
    return data, shot


def save_chart_dng(path: str | os.PathLike, preset: str = "sunny-morning", **kw) -> ChartShot:
    from rigs.atomic import atomic_write_bytes

    data, shot = chart_dng(preset, **kw)
    atomic_write_bytes(Path(path), data)
    return shot
