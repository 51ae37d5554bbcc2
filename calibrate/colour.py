"""ColorChecker colour correction: find the chart, sample it in linear data, fit, grade in ΔE2000.

A ColorChecker Classic (24 patches) photographed beside the probe gives a correction from the
camera's own linear colour to colorimetric linear Rec.709 (docs/colour.md). The input is
linearised first by its own rule (``input_encoding``): an HDR EXR is used as it is; a RAW/DNG
(one frame, or a bracket) goes through the HDR merge of :mod:`calibrate.hdr` (camera → XYZ
through the DNG colour matrix → Rec.709); an sRGB JPEG/PNG/TIFF is decoded with the sRGB
transfer function. The chart is found by OpenCV's ``cv2.mcc`` detector on an 8-bit tone-mapped
preview (the detector takes 8-bit images only); each patch is then sampled in the **linear**
data over the central half of its detected quadrilateral (borders excluded), clipped pixels
excluded, with its noise (std/mean) reported. The light on the chart is found from its four
light neutrals (:func:`scene_white`: the light under which the *reference's* neutrals look as
measured — a ColorChecker's white is not spectrally flat, so its own tint is not the light's);
the target is the reference as it looks under that light (:func:`reference_under`: the patches'
spectra under CIE daylight of its CCT — below 4000 K the CIE daylight basis at the measured white
(a low sun) or a blackbody (tungsten), ``light="auto"`` keeping whichever explains the chart
better — or Bradford from the reference's D50 with ``adaptation="cat"``), or under D65 with
``white_balance=True``. The correction fixes the
camera's colour, not the colour of the light, so corrected images stay colorimetric as
docs/conventions.md ("HDR images") asks. The fit is colour-science's
``colour.characterisation.matrix_colour_correction`` (Cheung 2004: 3×3 least squares; or
Finlayson 2015 root-polynomial), refined by default to minimise ΔE2000 itself (scipy
``least_squares``). Every patch is graded with CIEDE2000 (colour-science) in CIELAB (D65) after
adapting the corrected colour and the target from the chart's light to D65, before (the input's
own colour, exposure matched on the greys) and after; ``leave_one_out`` also grades each patch
with a fit that did not see it.

The correction is applied to column vectors ``rgb_out = matrix @ rgb_in`` (Cheung) or
``matrix @ expand(rgb_in)`` with the root-polynomial expansion (Finlayson); both are
homogeneous of degree 1, so they do not change the HDR units unless ``absolute`` asked the grey
patches to fix the exposure scale (then a perfect white diffuser lit like the chart reads 1).

Public objects
--------------
- :func:`calibrate_colour` (files → result dict, also written as colour.json + PNG)
- :func:`load_linear` → :class:`LinearImage`; :func:`detect_charts` / :func:`detect_chart` →
  :class:`ChartDetection`;
  :func:`sample_patches`; :func:`fit_correction`; :func:`reference_xyz`, :func:`reference_under`,
  :func:`scene_white`
- :class:`ColourCorrection` (``from_dict``, ``apply``, ``apply_planes``, ``apply_hdr``,
  ``applies_to``, ``summary``), :func:`load_correction`, :func:`session_correction` →
  :class:`ColourSet` (one correction per camera), :func:`match_radiometry` (one radiance
  scale across cameras)
- :data:`REFERENCES`, :data:`DEFAULT_REFERENCE`, :class:`ColourCalibrationError`

References
----------
- Cheung, Westland, Connah, Ripamonti (2004). A comparative study of the characterisation of
  colour cameras by means of neural networks and polynomial transforms. Coloration Technology
  120(1), 19–25.
- Finlayson, Mackiewicz, Hurlbert (2015). Color correction using root-polynomial regression.
  IEEE TIP 24(5), 1460–1470. doi:10.1109/TIP.2015.2405336
- Sharma, Wu, Dalal (2005). The CIEDE2000 color-difference formula. Color Res. Appl. 30(1).
- X-Rite (2014). ColorChecker Classic reference values "After November 2014" (D50), as
  distributed by colour-science (``colour.CCS_COLOURCHECKERS``).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from rigs.errors import CalibrateError

DEFAULT_REFERENCE = "ColorChecker24 - After November 2014"
REFERENCES = ("ColorChecker24 - After November 2014", "ColorChecker24 - Before November 2014",
              "ColorChecker 2005", "BabelColor Average")
METHODS = {"cheung": "Cheung 2004", "finlayson": "Finlayson 2015"}
NEUTRALS = tuple(range(18, 24))  # white 9.5 … black 2
#: the four lightest neutrals (white … neutral 5) estimate the scene white; the two darkest
#: are too noisy and too flare-sensitive for it
WHITE_PATCHES = (18, 19, 20, 21)
RAW_EXTS = {".dng", ".cr2", ".cr3", ".nef", ".arw", ".orf", ".rw2", ".raf", ".pef", ".srw", ".kdc",
            ".gpr", ".3fr", ".iiq", ".erf", ".mrw", ".nrw", ".raw"}
LDR_EXTS = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}
#: a patch with more clipped pixels than this is refused (the chart is over-exposed)
MAX_CLIPPED_FRACTION = 0.05
#: the sampled part of each patch: this fraction of its size around the centre
PATCH_INNER = 0.5
CAT = "Bradford"
MAX_IMAGE_BYTES = 2 << 30  # 2 GiB: any RAW or EXR a camera writes


class ColourCalibrationError(CalibrateError):
    """The chart cannot be used: no chart, clipped, unreadable input, bad colour.json."""


# --------------------------------------------------------------------------- colorimetry

def _colour():
    import warnings

    import colour

    warnings.filterwarnings("ignore", module="colour")
    return colour


def d65_xy() -> np.ndarray:
    return np.array([0.3127, 0.3290])


def _xyz_to_709() -> np.ndarray:
    from calibrate.color import XYZ_TO_REC709

    return XYZ_TO_REC709


def _709_to_xyz() -> np.ndarray:
    from calibrate.color import REC709_TO_XYZ

    return REC709_TO_XYZ


def reference_xyz(name: str = DEFAULT_REFERENCE) -> tuple[list[str], np.ndarray, np.ndarray]:
    """``(patch names, XYZ (24, 3) under the reference illuminant (white Y = 1),
    XYZ of that illuminant (3,))`` of a colour-science ColorChecker reference."""
    colour = _colour()
    if name not in REFERENCES:
        raise ColourCalibrationError(f"--reference {name!r}: unknown ColorChecker reference "
                                     f"(known: {', '.join(REFERENCES)})")
    cc = colour.CCS_COLOURCHECKERS[name]
    names = list(cc.data.keys())
    xyz = colour.xyY_to_XYZ(np.array(list(cc.data.values()), np.float64))
    return names, xyz, colour.xy_to_XYZ(np.asarray(cc.illuminant, np.float64))


def adapt(xyz: np.ndarray, white_from: np.ndarray, white_to: np.ndarray) -> np.ndarray:
    """Bradford chromatic adaptation (colour-science's von Kries with the Bradford cone space)."""
    colour = _colour()
    wf = np.asarray(white_from, np.float64) / white_from[1]
    wt = np.asarray(white_to, np.float64) / white_to[1]
    return colour.adaptation.chromatic_adaptation_VonKries(xyz, wf, wt, transform=CAT)


def lab_d65(xyz: np.ndarray) -> np.ndarray:
    return _colour().XYZ_to_Lab(xyz, d65_xy())


def delta_e2000(lab_a: np.ndarray, lab_b: np.ndarray) -> np.ndarray:
    return np.asarray(_colour().delta_E(lab_a, lab_b, method="CIE 2000"), np.float64)


def srgb_decode(v: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB EOTF (colour-science's ``cctf_decoding``), float32."""
    return np.asarray(_colour().cctf_decoding(np.asarray(v, np.float64), function="sRGB"), np.float32)


def srgb_encode_u8(linear: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(linear, np.float32), 0.0, 1.0)
    x = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return (x * 255.0 + 0.5).astype(np.uint8)


# --------------------------------------------------------------------------- input

@dataclass
class LinearImage:
    """The input, linearised: ``rgb`` (H, W, 3) float32 linear, ``clipped`` (H, W) bool."""

    rgb: np.ndarray
    clipped: np.ndarray
    encoding: str
    source: list[str]
    camera: str | None = None
    attributes: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def _kind(path: Path) -> str:
    ext = path.suffix.lower()
    if ext == ".exr":
        return "exr"
    if ext in RAW_EXTS:
        return "raw"
    if ext in LDR_EXTS:
        return "ldr"
    raise ColourCalibrationError(f"{path}: unsupported image type {ext or '(no extension)'!r} "
                                 f"(EXR, a RAW/DNG, or an sRGB JPEG/PNG/TIFF)")


def load_linear(paths: Sequence[str | os.PathLike]) -> LinearImage:
    """Read and linearise the chart photograph (see the module docstring).

    Several RAW files are one bracket (merged); EXR and JPEG/PNG inputs take one file.
    """
    from rigs.files import check_input_file

    ps = [Path(p) for p in paths]
    if not ps:
        raise ColourCalibrationError("no image given")
    kinds = {_kind(p) for p in ps}
    for p in ps:
        check_input_file(p, error=ColourCalibrationError, what="chart image", max_bytes=MAX_IMAGE_BYTES)
    if len(kinds) > 1:
        raise ColourCalibrationError(f"mixed image types ({', '.join(sorted(kinds))}): give one "
                                     f"EXR, one JPEG/PNG, or the RAW files of one bracket")
    kind = kinds.pop()
    if kind != "raw" and len(ps) > 1:
        raise ColourCalibrationError(f"{len(ps)} {kind.upper()} files: give one chart image (only RAW "
                                     f"files are merged as a bracket; merge JPEG brackets with "
                                     f"`unlight calibrate hdr` first)")
    if kind == "exr":
        return _load_exr(ps[0])
    if kind == "ldr":
        return _load_ldr(ps[0])
    return _load_raw(ps)


def _load_exr(p: Path) -> LinearImage:
    from calibrate.exr import read_exr

    rgb, meta = read_exr(p)
    clipped = meta.get("channels", {}).get("clipped")
    clip = clipped > 0 if clipped is not None else np.zeros(rgb.shape[:2], bool)
    clip |= ~np.all(np.isfinite(rgb), axis=-1)
    rgb = np.nan_to_num(rgb, nan=0.0, posinf=0.0, neginf=0.0)
    cam = None
    if meta.get("cameraModel") and meta.get("cameraModel") != "unknown":
        from calibrate.raw import camera_name

        cam = camera_name(str(meta.get("cameraMake", "")), str(meta["cameraModel"]))
    attrs = {k: v for k, v in meta.items() if k != "channels"}
    notes = []
    if "colourCorrection" in attrs:
        notes.append(f"{p.name} is already colour-corrected ({attrs['colourCorrection']}): the "
                     f"new matrix applies on top of that correction")
    return LinearImage(rgb, clip, "linear", [str(p)], cam, attrs, notes)


def _load_ldr(p: Path) -> LinearImage:
    import cv2

    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim not in (2, 3) or img.size == 0:
        raise ColourCalibrationError(f"{p}: not a readable image (corrupt or not an image)")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    img = img[..., :3][..., ::-1]  # BGR(A) → RGB
    if img.dtype == np.uint8:
        top = 255.0
    elif img.dtype == np.uint16:
        top = 65535.0
    else:
        raise ColourCalibrationError(f"{p}: {img.dtype} pixels: expected 8- or 16-bit sRGB")
    v = img.astype(np.float32) / np.float32(top)
    clipped = np.any(img >= top - 0.5 * (top / 255.0), axis=-1)
    return LinearImage(srgb_decode(v), clipped, "srgb", [str(p)], None, {},
                       [f"{p.name}: decoded as sRGB (IEC 61966-2-1) to linear"])


def _load_raw(ps: list[Path]) -> LinearImage:
    from calibrate.hdr import load_bracket, merge_bracket
    from calibrate.raw import read_exif

    notes: list[str] = []
    overrides = []
    for p in ps:
        ex = read_exif(p)
        ov: dict[str, Any] = {}
        missing = [k for k in ("exposure_s", "f_number", "iso") if k not in ex]
        if missing and len(ps) == 1:
            ov = {"exposure_s": ex.get("exposure_s", 1), "f_number": float(ex.get("f_number", 1.0)),
                  "iso": float(ex.get("iso", 100))}
            notes.append(f"{p.name}: no {', '.join(missing)} in the file: relative units (a colour "
                         f"correction does not need them; --absolute scales from the greys)")
        overrides.append(ov)
    stack, frames = load_bracket(ps, overrides=overrides)
    frames = [f.with_(mosaic=np.broadcast_to(np.uint16(0), f.shape)) for f in frames]
    holder = [stack]
    del stack
    hdr = merge_bracket(holder, frames)
    notes += [str(n) for n in hdr.merge.notes]
    src = str(hdr.attributes.get("colorMatrixSource", ""))
    if "not D65" in src:
        notes.append(f"{ps[0].name}: colour matrix {src}: the input's own colour is approximate; the "
                     f"chart fit corrects it")
    return LinearImage(hdr.rgb, hdr.clipped, "linear", [str(p) for p in ps], frames[0].camera,
                       dict(hdr.attributes), notes)


# --------------------------------------------------------------------------- detection

@dataclass
class ChartDetection:
    """A detected chart: ``patches`` (24, 4, 2) image corners of each patch (x, y), in the
    reference's patch order; ``cost`` (mcc's); ``detector``."""

    patches: np.ndarray
    cost: float
    detector: str
    candidates: int = 1

    @property
    def centres(self) -> np.ndarray:
        return self.patches.mean(axis=1)


def preview_u8(rgb: np.ndarray, clipped: np.ndarray | None = None, *, percentile: float = 99.0) -> np.ndarray:
    """An 8-bit sRGB preview (H, W, 3) uint8 RGB of linear data: exposure set so that the
    ``percentile`` of the unclipped luminance is at 90 % of full scale."""
    from calibrate.color import luminance

    y = luminance(rgb[::4, ::4])
    m = np.isfinite(y) & (y > 0)
    if clipped is not None:
        m &= ~clipped[::4, ::4]
    top = float(np.percentile(y[m], percentile)) if m.any() else 1.0
    return srgb_encode_u8(rgb * np.float32(0.9 / max(top, 1e-12)))


def detect_charts(rgb: np.ndarray, clipped: np.ndarray | None = None, *, where: str = "image"
                  ) -> list[ChartDetection]:
    """Every ColorChecker Classic 24 ``cv2.mcc`` finds on 8-bit previews of the linear data,
    lowest mcc cost first (a Passport shows two cards; a scene may hold look-alikes: the caller
    checks each candidate's patches).

    Previews at three exposures are tried in turn (the chart is often darker than the scene's
    highlights) until one gives candidates.

    Raises
    ------
    ColourCalibrationError
        No chart found.
    """
    import cv2

    found: list[ChartDetection] = []
    for pct in (99.0, 90.0, 99.9):
        img = preview_u8(rgb, clipped, percentile=pct)
        scale = 1.0
        h, w = img.shape[:2]
        if max(h, w) > 2400:  # mcc's cost grows with the image; a chart stays ≥ 20 px a patch
            scale = 2400 / max(h, w)
            img = cv2.resize(img, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
        det = cv2.mcc.CCheckerDetector.create()
        try:
            ok = det.process(np.ascontiguousarray(img[..., ::-1]), 3)
        except cv2.error as exc:
            raise ColourCalibrationError(f"{where}: the chart detector failed ({exc.msg.strip()})") from None
        if not ok:
            continue
        for c in det.getListColorChecker():
            pts = np.asarray(c.getColorCharts(), np.float64).reshape(-1, 4, 2)
            if pts.shape[0] == 24 and np.all(np.isfinite(pts)):
                found.append(ChartDetection(pts / scale, float(c.getCost()), "cv2.mcc (MCC24)"))
        if found:
            break
    if not found:
        raise ColourCalibrationError(f"{where}: no ColorChecker Classic 24 found (cv2.mcc found no "
                                     f"chart; is it in the frame, in focus, ≥ 20 px a patch, not "
                                     f"clipped?)")
    found.sort(key=lambda d: d.cost)
    for d in found:
        d.candidates = len(found)
    return found


def detect_chart(rgb: np.ndarray, clipped: np.ndarray | None = None, *, where: str = "image") -> ChartDetection:
    """The lowest-cost candidate of :func:`detect_charts`."""
    return detect_charts(rgb, clipped, where=where)[0]


# --------------------------------------------------------------------------- sampling

@dataclass
class PatchSamples:
    rgb: np.ndarray         # (24, 3) mean linear RGB
    noise: np.ndarray       # (24, 3) std / mean
    pixels: np.ndarray      # (24,) pixels used
    clipped: np.ndarray     # (24,) fraction clipped in the sampled area


def _patch_mask(quad: np.ndarray, shape: tuple[int, int], inner: float) -> tuple[np.ndarray, tuple]:
    import cv2

    c = quad.mean(axis=0)
    q = c + (quad - c) * inner
    x0, y0 = np.floor(q.min(axis=0)).astype(int)
    x1, y1 = np.ceil(q.max(axis=0)).astype(int) + 1
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, shape[1]), min(y1, shape[0])
    if x1 <= x0 or y1 <= y0:
        return np.zeros((0, 0), bool), (slice(0, 0), slice(0, 0))
    m = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.fillConvexPoly(m, np.round((q - [x0, y0]) * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
    return m.astype(bool), (slice(y0, y1), slice(x0, x1))


def sample_patches(rgb: np.ndarray, clipped: np.ndarray, det: ChartDetection, *,
                   inner: float = PATCH_INNER) -> PatchSamples:
    """Mean linear RGB of the central ``inner`` part of each patch, clipped pixels excluded."""
    out = np.zeros((24, 3))
    noise = np.zeros((24, 3))
    npx = np.zeros(24, int)
    clip = np.zeros(24)
    for i, quad in enumerate(det.patches):
        m, sl = _patch_mask(quad, rgb.shape[:2], inner)
        if m.sum() == 0:
            clip[i] = 1.0
            continue
        cl = clipped[sl][m]
        px = rgb[sl][m][~cl].astype(np.float64)
        clip[i] = float(cl.mean())
        npx[i] = len(px)
        if len(px):
            out[i] = px.mean(axis=0)
            with np.errstate(divide="ignore", invalid="ignore"):
                noise[i] = np.where(np.abs(out[i]) > 0, px.std(axis=0) / np.abs(out[i]), np.inf)
    return PatchSamples(out, noise, npx, clip)


# --------------------------------------------------------------------------- fitting

def _expand(rgb: np.ndarray, method: str, degree: int) -> np.ndarray:
    if method == "cheung":
        return np.asarray(rgb, np.float64)
    colour = _colour()
    return np.asarray(colour.characterisation.polynomial_expansion_Finlayson2015(
        np.clip(np.asarray(rgb, np.float64), 0.0, None), degree=degree), np.float64)


def _fit(rgb: np.ndarray, target: np.ndarray, method: str, degree: int) -> np.ndarray:
    colour = _colour()
    kw = {"degree": degree} if method == "finlayson" else {}
    m = colour.characterisation.matrix_colour_correction(
        np.clip(rgb, 0.0, None) if method == "finlayson" else rgb, target, method=METHODS[method], **kw)
    return np.asarray(m, np.float64)


FITS = {"de2000": "ΔE2000 minimised (scipy least_squares from the least-squares fit)",
        "ls": "linear least squares in linear Rec.709"}
ADAPTATIONS = ("spectral", "cat")
#: the light's spectrum below 4000 K (spectral adaptation): the CIE daylight basis at the measured
#: white (a low sun, default) or a blackbody (tungsten); CIE daylight of the CCT above
LIGHTS = ("auto", "daylight", "planckian")
#: patch spectra for the spectral reference: the reference's own where colour-science has them,
#: else the average chart's (BabelColor), used for its colour inconstancy only
_SPECTRA = {"BabelColor Average": "BabelColor Average"}


def _white_of(xyz: np.ndarray) -> np.ndarray:
    w = np.asarray(xyz, np.float64)[list(WHITE_PATCHES)].sum(axis=0)
    return w / w[1]


def _daylight_basis(white_xyz: np.ndarray) -> np.ndarray | None:
    """The CIE daylight basis S0 + M1·S1 + M2·S2 (Judd et al. 1964, the D-series' own basis) with
    M1, M2 solved so that its chromaticity is exactly ``white_xyz``'s (two linear equations);
    (81,) 380…780 nm, or None where that spectrum is not positive (far from daylight, < 2300 K)."""
    colour = _colour()
    shape = colour.SpectralShape(380, 780, 5)
    basis = colour.colorimetry.SDS_BASIS_FUNCTIONS_CIE_ILLUMINANT_D_SERIES
    S = np.array([basis[k].copy().align(shape).values for k in ("S0", "S1", "S2")], np.float64)
    cmf = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(shape).values
    X = S @ cmf  # (3 basis, 3 XYZ)
    w = np.asarray(white_xyz, np.float64)
    # XYZ(S) ∝ w  ⇔  X·w_Y − Y·w_X = 0 and Z·w_Y − Y·w_Z = 0, linear in (M1, M2)
    a = np.array([[X[k, 0] * w[1] - X[k, 1] * w[0], X[k, 2] * w[1] - X[k, 1] * w[2]] for k in range(3)])
    try:
        m = np.linalg.solve(a[1:].T, -a[0])
    except np.linalg.LinAlgError:
        return None
    spd = S[0] + m[0] * S[1] + m[1] * S[2]
    return spd if np.all(np.isfinite(spd)) and spd.min() > 0.01 * spd.max() else None


def _light_spectrum(white_xyz: np.ndarray, light: str = "daylight"):
    """A relative SPD for light of that white; (values (81,), CCT).

    At ≥ 4000 K CIE daylight of its CCT (the D-series). Below, ``daylight`` (default): the CIE
    daylight basis at the white's exact chromaticity (:func:`_daylight_basis`: a low sun is
    daylight reddened by a long path through the air, the variation that basis describes;
    measured at 3750 K it is within 0.02 ΔE2000 of the true spectrum's fit, a Planckian 0.13
    off); ``planckian``, or where the basis is not positive (< 2300 K): a blackbody of that CCT
    (tungsten, the CIE's own rule for the D-series' validity)."""
    colour = _colour()
    shape = colour.SpectralShape(380, 780, 5)
    cct = _cct(white_xyz) or 6504.0
    cct = float(min(max(cct, 1500.0), 25000.0))
    if cct >= 4000.0:
        sd = colour.sd_CIE_illuminant_D_series(colour.temperature.CCT_to_xy_CIE_D(cct))
    else:
        spd = _daylight_basis(white_xyz) if light == "daylight" else None
        if spd is not None:
            return spd, cct
        sd = colour.sd_blackbody(cct)
    return sd.copy().align(shape).values.astype(np.float64), cct


def _spectral_xyz(refl: np.ndarray, spd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    colour = _colour()
    cmf = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(
        colour.SpectralShape(380, 780, 5)).values
    w = spd @ cmf
    return (refl * spd) @ cmf / w[1], w / w[1]


def _chart_spectra(reference: str) -> tuple[np.ndarray, bool]:
    """(24, 81) reflectances: the reference's own (True) or the average chart's (False)."""
    colour = _colour()
    name = _SPECTRA.get(reference, "BabelColor Average")
    sds = colour.SDS_COLOURCHECKERS[name]
    shape = colour.SpectralShape(380, 780, 5)
    return np.array([sds[k].copy().align(shape).values for k in sds.keys()], np.float64), reference in _SPECTRA


def reference_under(reference: str, white: np.ndarray, *, adaptation: str = "spectral",
                    light: str = "daylight") -> tuple[np.ndarray, np.ndarray]:
    """The reference patches' XYZ (24, 3) under a light of XYZ ``white`` (Y = 1), and that light.

    ``cat``: the reference (tabulated under its illuminant, D50) adapted by Bradford. ``spectral``:
    the patches' reflectance spectra under the light's SPD (:func:`_light_spectrum`, ``light``
    daylight or planckian); for a reference colour-science has no spectra of, the Bradford values plus the
    *colour inconstancy* of the average chart (BabelColor) between its D50 and that SPD: a CAT
    maps D50 colours to another light only approximately (0.8 ΔE2000 mean at 3750 K), spectra
    do not need it.
    """
    _, xyz_ref, w_ref = reference_xyz(reference)
    white = np.asarray(white, np.float64) / white[1]
    if adaptation == "cat":
        return adapt(xyz_ref, w_ref, white), white
    spd, _ = _light_spectrum(white, light)
    refl, own = _chart_spectra(reference)
    xs, ws = _spectral_xyz(refl, spd)
    if own:
        return xs, ws
    colour = _colour()
    d50 = colour.SDS_ILLUMINANTS["D50"].copy().align(colour.SpectralShape(380, 780, 5)).values
    xb, wb = _spectral_xyz(refl, d50)
    return adapt(xyz_ref, w_ref, ws) + (xs - adapt(xb, wb, ws)), ws


def scene_white(reference: str, measured_xyz: np.ndarray, *, adaptation: str = "spectral",
                light: str = "daylight") -> np.ndarray:
    """The XYZ (Y = 1) of the light on the chart, from its four light neutrals.

    The neutrals are not spectrally flat (the white patch is slightly warm), so their own
    chromaticity is *not* the light's: the light is the white W under which the reference's
    neutrals (adapted or spectral) have the measured chromaticity (three fixed-point steps)."""
    _, xyz_ref, w_ref = reference_xyz(reference)
    wm = _white_of(measured_xyz)
    W = adapt(w_ref, _white_of(xyz_ref), wm)
    for _ in range(3 if adaptation == "spectral" else 0):
        xs, ws = reference_under(reference, W, adaptation=adaptation, light=light)
        W = adapt(ws, _white_of(xs), wm)
    return W / W[1]


def _cat_matrix(white_from: np.ndarray, white_to: np.ndarray) -> np.ndarray:
    colour = _colour()
    return np.asarray(colour.adaptation.matrix_chromatic_adaptation_VonKries(
        np.asarray(white_from) / white_from[1], np.asarray(white_to) / white_to[1], transform=CAT), np.float64)


def _de2000_refine(X: np.ndarray, terms: np.ndarray, to_lab_xyz: np.ndarray, lab_ref: np.ndarray,
                   rows: np.ndarray) -> np.ndarray:
    """Refine ``terms`` (3×K) to minimise the ΔE2000 of ``rows`` (Finlayson et al.'s practice:
    fit in the error the chart is graded by), from the least-squares start."""
    from scipy.optimize import least_squares

    _colour()
    from colour.difference import delta_E_CIE2000
    from colour.models import XYZ_to_Lab

    wxy = d65_xy()
    M = to_lab_xyz @ _709_to_xyz()  # corrected Rec.709 → the XYZ the grade's Lab is taken of
    Xr, ref = X[rows], lab_ref[rows]

    def batch(ps):  # (B, n) parameter sets → (B, rows) ΔE2000, in one colour-science call
        t = ps.reshape(len(ps), *terms.shape)
        xyz = np.einsum("rk,bck->brc", Xr, t) @ M.T
        return np.asarray(delta_E_CIE2000(XYZ_to_Lab(xyz, wxy), ref[None]), np.float64).reshape(len(ps), -1)

    def resid(p):
        return batch(p[None])[0]

    def jac(p):  # forward differences, all columns in one batch
        h = 1e-7 * np.maximum(1.0, np.abs(p))
        r = batch(np.vstack([p, p + np.diag(h)]))
        return ((r[1:] - r[0]) / h[:, None]).T

    n = terms.size
    # ΔE to 1e-6 relative is far below what a chart can tell (patch noise ≈ 0.05 ΔE)
    sol = least_squares(resid, terms.ravel(), jac=jac, method="lm" if len(rows) >= n else "trf",
                        ftol=1e-6, xtol=1e-6, max_nfev=100 * n)
    return sol.x.reshape(terms.shape) if np.all(np.isfinite(sol.x)) else terms


def fit_correction(measured: np.ndarray, reference: str = DEFAULT_REFERENCE, *, method: str = "cheung",
                   degree: int = 2, absolute: bool = False, white_balance: bool = False,
                   fit: str = "de2000", adaptation: str = "spectral", leave_one_out: bool = False,
                   light: str = "auto") -> dict[str, Any]:
    """Fit the correction to 24 measured linear Rec.709 patch colours.

    The light on the chart (:func:`scene_white`) sets the target: the reference as it looks under
    that light (:func:`reference_under`, ``adaptation`` spectral or cat; ``light`` the spectral
    model below 4000 K, daylight or planckian: :func:`_light_spectrum`; ``auto``: both fitted,
    the one whose fit explains the chart better kept — a low sun or tungsten), or under D65 with
    ``white_balance``. ``fit``: ``de2000`` (default) refines the linear least-squares terms to
    minimise ΔE2000 itself; ``ls`` keeps them. Each patch is graded in CIELAB (D65) after
    adapting the corrected colour and the target from the scene light to D65 (Bradford).
    ``leave_one_out``: also refit 24 times without one patch and grade that patch
    (``delta_e_loo``): the error on a colour the fit did not see.

    Returns a dict: ``matrix`` (3×3; for Finlayson the degree-1 part is also fitted, as the
    3×3 summary), ``terms`` (3×K, the matrix applied to the expansion; K = 3 for Cheung),
    ``exposure`` (the factor e: input ≈ e × reflectance on the greys), ``scale`` (1/e with
    ``absolute``, else 1), ``scene_white`` (XYZ, Y = 1), ``delta_e_before``/``_after`` (24,),
    ``lab_reference``, ``lab_before``, ``lab_after`` (24, 3, D65), ``light`` (the model used),
    ``light_fits`` (with ``auto`` below 4000 K: each model's mean ΔE2000 after).
    """
    if method not in METHODS:
        raise ColourCalibrationError(f"--method {method!r}: expected one of {', '.join(METHODS)}")
    if fit not in FITS:
        raise ColourCalibrationError(f"--fit {fit!r}: expected one of {', '.join(FITS)}")
    if adaptation not in ADAPTATIONS:
        raise ColourCalibrationError(f"--adaptation {adaptation!r}: expected one of {', '.join(ADAPTATIONS)}")
    if light not in LIGHTS:
        raise ColourCalibrationError(f"--light {light!r}: expected one of {', '.join(LIGHTS)}")
    kw = dict(method=method, degree=degree, absolute=absolute, white_balance=white_balance, fit=fit,
              adaptation=adaptation)
    if light == "auto":
        first = fit_correction(measured, reference, light="daylight", **kw)
        if adaptation != "spectral" or not (_cct(first["scene_white"]) or 6504.0) < 4000.0:
            return fit_correction(measured, reference, light="daylight", leave_one_out=True, **kw) \
                if leave_one_out else first  # the two models are one above 4000 K
        other = fit_correction(measured, reference, light="planckian", **kw)
        fits = {"daylight": float(first["delta_e_after"].mean()), "planckian": float(other["delta_e_after"].mean())}
        best = min(fits, key=lambda k: fits[k])
        res = {"daylight": first, "planckian": other}[best]
        if leave_one_out:
            res = fit_correction(measured, reference, light=best, leave_one_out=True, **kw)
        res["light_fits"] = fits
        return res
    names, _, _ = reference_xyz(reference)
    d65 = _colour().xy_to_XYZ(d65_xy())
    meas = np.asarray(measured, np.float64)
    to_xyz, to_709 = _709_to_xyz(), _xyz_to_709()
    xyz_in = meas @ to_xyz.T
    if not np.all(np.isfinite(xyz_in)) or not np.all(xyz_in[list(NEUTRALS), 1] > 0):
        raise ColourCalibrationError("the chart's grey patches read zero or less: no signal")
    scene = scene_white(reference, xyz_in, adaptation=adaptation, light=light)
    white = d65.copy() if white_balance else scene
    xs, ws = reference_under(reference, white, adaptation=adaptation, light=light)
    tgt_xyz = adapt(xs, ws, white)  # the SPD's white (on its locus) → ``white`` (off it by its Duv)
    g = list(NEUTRALS)
    yr, ym = tgt_xyz[g, 1], xyz_in[g, 1]
    e = float((ym @ ym) / (ym @ yr))  # input ≈ e · reference on the greys (least squares)
    rgb_n = meas / e
    xyz_n = xyz_in / e
    to_d65 = np.eye(3) if white_balance else _cat_matrix(white, d65)
    lab_ref = lab_d65(tgt_xyz @ to_d65.T)
    # before: the input's own colour, seen in the light it measures (white-balanced: as is)
    lab_before = lab_d65(xyz_n @ (np.eye(3) if white_balance else _cat_matrix(scene, d65)).T)
    de_before = delta_e2000(lab_before, lab_ref)
    target = tgt_xyz @ to_709.T
    X = _expand(rgb_n, method, degree)

    def solve(rows: np.ndarray) -> np.ndarray:
        t = _fit(rgb_n[rows], target[rows], method, degree)
        if fit == "de2000":
            t = _de2000_refine(X, t, to_d65, lab_ref, rows)
        return t

    all_rows = np.arange(24)
    terms = solve(all_rows)
    out = X @ terms.T
    lab_after = lab_d65(out @ to_xyz.T @ to_d65.T)
    de_after = delta_e2000(lab_after, lab_ref)
    m3 = terms if method == "cheung" else _fit(rgb_n, target, "cheung", 1)
    scale = 1.0 / e if absolute else 1.0
    res = {"names": names, "matrix": m3 * scale, "terms": terms * scale, "exposure": e, "scale": scale,
           "scene_white": scene, "light": light, "target_white": white, "delta_e_before": de_before,
           "delta_e_after": de_after,
           "lab_reference": lab_ref, "lab_before": lab_before, "lab_after": lab_after}
    if leave_one_out:
        loo = np.zeros(24)
        for i in range(24):
            t = solve(np.delete(all_rows, i))
            lab_i = lab_d65((X[i:i + 1] @ t.T) @ to_xyz.T @ to_d65.T)
            loo[i] = float(delta_e2000(lab_i, lab_ref[i:i + 1])[0])
        res["delta_e_loo"] = loo
    return res


def _orient(samples: PatchSamples, det: ChartDetection, reference: str) -> tuple[PatchSamples, ChartDetection, bool]:
    """mcc's patch order or its 180° turn, whichever a 3×3 fit explains better."""
    names, xyz_ref, w_ref = reference_xyz(reference)
    tgt = adapt(xyz_ref, w_ref, _colour().xy_to_XYZ(d65_xy())) @ _xyz_to_709().T

    def resid(rgb):
        m = np.linalg.lstsq(rgb, tgt, rcond=None)[0]
        r = rgb @ m - tgt
        return float((r ** 2).sum())

    rev = np.arange(24)[::-1]
    if resid(samples.rgb[rev]) < resid(samples.rgb):
        s = PatchSamples(samples.rgb[rev], samples.noise[rev], samples.pixels[rev], samples.clipped[rev])
        d = ChartDetection(det.patches[rev], det.cost, det.detector, det.candidates)
        return s, d, True
    return samples, det, False


# --------------------------------------------------------------------------- the command

def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def calibrate_colour(paths: Sequence[str | os.PathLike], out: str | os.PathLike | None, *,
                     reference: str = DEFAULT_REFERENCE, method: str = "cheung", degree: int = 2,
                     absolute: bool = False, white_balance: bool = False, fit: str = "de2000",
                     adaptation: str = "spectral", leave_one_out: bool = False, light: str = "auto",
                     png: str | os.PathLike | None | bool = True,
                     match: str | os.PathLike | None = None,
                     progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Find, sample and fit the chart; write ``out`` (colour.json) and its PNG; return the dict.

    ``png``: True → beside ``out`` (``<stem>.png``), a path, or False/None for none.
    ``match``: another camera's colour.json of the same chart: see :func:`match_radiometry`.
    Nothing is written when anything fails (one :class:`ColourCalibrationError` line).
    """
    if reference not in REFERENCES:
        raise ColourCalibrationError(f"--reference {reference!r}: unknown ColorChecker reference "
                                     f"(known: {', '.join(REFERENCES)})")
    if method not in METHODS:
        raise ColourCalibrationError(f"--method {method!r}: expected one of {', '.join(METHODS)}")
    if light not in LIGHTS:
        raise ColourCalibrationError(f"--light {light!r}: expected one of {', '.join(LIGHTS)}")
    if match is not None and (absolute or white_balance):
        raise ColourCalibrationError("--match: not with --absolute or --white-balance (the cameras are "
                                     "matched in their own, colorimetric, HDR units)")
    def step(what: str) -> None:
        if progress is not None:
            progress(what)

    if match is not None:
        _read_other(match)  # validated before any work
    step("reading / merging " + ", ".join(Path(p).name for p in paths))
    img = load_linear(paths)
    where = ", ".join(Path(p).name for p in img.source)
    step("finding the chart")
    names, _, _ = reference_xyz(reference)
    problems: list[str] = []
    chosen = None
    for cand in detect_charts(img.rgb, img.clipped, where=where):
        samples, det, turned = _orient(sample_patches(img.rgb, img.clipped, cand), cand, reference)
        bad = [names[i] for i in range(24) if samples.clipped[i] > MAX_CLIPPED_FRACTION or samples.pixels[i] < 4]
        neutral = samples.rgb[list(NEUTRALS)]
        if bad:
            problems.append(f"the chart is clipped: {len(bad)} of 24 patches have clipped pixels "
                            f"({', '.join(bad[:6])}{'…' if len(bad) > 6 else ''}): shoot it again less "
                            f"exposed (or bracket it)")
        elif np.any(neutral[:, 1] <= 0) or not np.all(np.diff(neutral[:, 1]) < 0):
            problems.append("the chart's grey ramp is not ordered white → black (a false detection, "
                            "or a chart in deep shadow or flare): refused")
        else:
            chosen = (samples, det, turned)
            break
    if chosen is None:
        raise ColourCalibrationError(f"{where}: {problems[0]}")
    samples, det, turned = chosen
    step("fitting")
    fitted = fit_correction(samples.rgb, reference, method=method, degree=degree, absolute=absolute,
                            white_balance=white_balance, fit=fit, adaptation=adaptation,
                            leave_one_out=leave_one_out, light=light)
    de_b, de_a = fitted["delta_e_before"], fitted["delta_e_after"]
    rows = []
    for i in range(24):
        rows.append({"index": i + 1, "name": names[i], "rgb": samples.rgb[i].tolist(),
                     "noise": samples.noise[i].tolist(), "pixels": int(samples.pixels[i]),
                     "centre_px": det.centres[i].tolist(),
                     "delta_e_before": float(de_b[i]), "delta_e_after": float(de_a[i]),
                     "lab_reference": fitted["lab_reference"][i].tolist(),
                     "lab_after": fitted["lab_after"][i].tolist(),
                     **({"delta_e_loo": float(fitted["delta_e_loo"][i])} if leave_one_out else {})})
    res: dict[str, Any] = {
        "version": 1,
        "matrix": fitted["matrix"].tolist(),
        "method": method,
        "method_name": METHODS[method] + (f" root-polynomial degree {degree}" if method == "finlayson" else
                                          " (3×3)") + f", {FITS[fit]}",
        "fit": fit,
        "input_encoding": img.encoding,
        "input_encoding_note": {"linear": "linear HDR values as read (EXR) or merged (RAW: the "
                                "unlight HDR merge, camera → Rec.709 through the DNG colour matrix)",
                                "srgb": "sRGB-encoded 8/16-bit values, decoded with the sRGB EOTF"}[img.encoding],
        "reference": reference,
        "adaptation": ("spectral: the patches' spectra under " + (
                       "CIE daylight of the chart's white (its CCT ≥ 4000 K, the daylight basis at its "
                       "chromaticity below)" if fitted["light"] == "daylight" else "CIE daylight / Planckian light "
                       "of the chart's white") + ("" if reference in _SPECTRA else " (the reference's values, Bradford-"
                                          "adapted, plus the average chart's colour inconstancy)")
                       if adaptation == "spectral" else f"{CAT} (colour.adaptation) from the reference's "
                       f"illuminant") + (", then to D65 (white-balanced)" if white_balance else
                                         ": the light on the chart (not white-balanced)"),
        "adaptation_method": adaptation,
        "light": fitted["light"],
        **({"light_fits": fitted["light_fits"]} if "light_fits" in fitted else {}),
        "white_balance": bool(white_balance),
        "scene_white_xy": [float(v) for v in _colour().XYZ_to_xy(fitted["scene_white"])],
        "scene_cct_k": _cct(fitted["scene_white"]),
        "exposure": fitted["exposure"],
        "camera": img.camera,
        "source": [{"file": Path(p).name, "sha256": _sha256(p)} for p in img.source],
        "detector": {"name": det.detector, "cost": det.cost, "candidates": det.candidates,
                     "turned_180": turned},
        "patches": rows,
        "delta_e": {"before": {"mean": float(de_b.mean()), "max": float(de_b.max()),
                               "median": float(np.median(de_b))},
                    "after": {"mean": float(de_a.mean()), "max": float(de_a.max()),
                              "median": float(np.median(de_a))},
                    **({"leave_one_out": {"mean": float(fitted["delta_e_loo"].mean()),
                                          "max": float(fitted["delta_e_loo"].max()),
                                          "median": float(np.median(fitted["delta_e_loo"]))}}
                       if leave_one_out else {}),
                    "metric": "CIEDE2000 in CIELAB (D65), corrected colour and reference both adapted "
                              "(Bradford) from the chart's light to D65"},
        "notes": list(img.notes),
    }
    if method == "finlayson":
        res["terms"] = fitted["terms"].tolist()
        res["degree"] = int(degree)
    if absolute:
        res["scale"] = fitted["scale"]
    if match is not None:
        match_radiometry(res, match)
    if out is not None:
        step("writing")
        _write_outputs(Path(out), res, img, det, png)
    return res


def _cct(white_xyz: np.ndarray) -> float | None:
    colour = _colour()
    try:
        v = float(colour.temperature.uv_to_CCT(colour.xy_to_UCS_uv(colour.XYZ_to_xy(white_xyz)),
                                               method="Ohno 2013")[0])
    except (ValueError, RuntimeError):
        return None
    return v if np.isfinite(v) else None


def _write_outputs(out: Path, res: dict, img: LinearImage, det: ChartDetection, png) -> None:
    from rigs.atomic import atomic_write_bytes, atomic_write_json
    from rigs.jsonio import to_jsonable

    png_path = None
    if png is True:
        png_path = out.with_suffix(".png")
    elif png:
        png_path = Path(png)
    data = None
    if png_path is not None:
        data = chart_png(img, det, res)
        res["png"] = png_path.name if png_path.parent == out.parent else str(png_path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out, to_jsonable(res))
        if png_path is not None and data is not None:
            atomic_write_bytes(png_path, data)
    except OSError as exc:
        raise ColourCalibrationError(f"{out}: cannot write: {exc.strerror or exc}") from None


def chart_png(img: LinearImage, det: ChartDetection, res: dict) -> bytes:
    """A PNG (bytes) of the chart region, corrected colours, each sampled area outlined and
    labelled with its ΔE2000 after correction (green ≤ 2, orange ≤ 4, red above)."""
    import cv2

    corr = ColourCorrection.from_dict(res, source="(this fit)")
    pts = det.patches.reshape(-1, 2)
    x0, y0 = np.floor(pts.min(axis=0)).astype(int)
    x1, y1 = np.ceil(pts.max(axis=0)).astype(int)
    pad = int(0.15 * max(x1 - x0, y1 - y0))
    h, w = img.rgb.shape[:2]
    x0, y0, x1, y1 = max(0, x0 - pad), max(0, y0 - pad), min(w, x1 + pad), min(h, y1 + pad)
    crop = corr.apply(img.rgb[y0:y1, x0:x1].copy())
    white = float(np.asarray(res["patches"][18]["rgb"]) @ np.asarray(corr.matrix)[1]) if corr.method == "cheung" \
        else float(np.asarray(res["patches"][18]["rgb"])[1])
    u8 = srgb_encode_u8(crop * np.float32(0.85 / max(white, 1e-12)))
    s = max(1, int(np.ceil(600 / max(1, x1 - x0))))
    vis = cv2.resize(np.ascontiguousarray(u8[..., ::-1]), ((x1 - x0) * s, (y1 - y0) * s),
                     interpolation=cv2.INTER_NEAREST)
    for i, quad in enumerate(det.patches):
        q = (quad - [x0, y0]) * s
        c = q.mean(axis=0)
        inner = c + (q - c) * PATCH_INNER
        de = res["patches"][i]["delta_e_after"]
        col = (60, 200, 60) if de <= 2 else (0, 160, 255) if de <= 4 else (40, 40, 230)
        cv2.polylines(vis, [np.round(q).astype(np.int32)], True, (200, 200, 200), 1, cv2.LINE_AA)
        cv2.polylines(vis, [np.round(inner).astype(np.int32)], True, col, 2, cv2.LINE_AA)
        size = float(np.linalg.norm(q[1] - q[0]))
        fs = max(0.3, size / 110)
        txt = f"{de:.1f}"
        (tw, th), _ = cv2.getTextSize(txt, cv2.FONT_HERSHEY_SIMPLEX, fs, 1)
        org = (int(c[0] - tw / 2), int(c[1] + th / 2))
        cv2.putText(vis, txt, org, cv2.FONT_HERSHEY_SIMPLEX, fs, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(vis, txt, org, cv2.FONT_HERSHEY_SIMPLEX, fs, (255, 255, 255), 1, cv2.LINE_AA)
    d = res["delta_e"]
    line = (f"dE2000 before {d['before']['mean']:.2f}/{d['before']['max']:.2f}  after "
            f"{d['after']['mean']:.2f}/{d['after']['max']:.2f} (mean/max)  {res['method']}")
    band = np.full((28, vis.shape[1], 3), 255, np.uint8)
    cv2.putText(band, line, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", np.vstack([vis, band]))
    if not ok:
        raise ColourCalibrationError("could not encode the chart PNG")
    return buf.tobytes()


# --------------------------------------------------------------------------- applying it

@dataclass
class ColourCorrection:
    """A colour.json, ready to apply to linear (H, W, 3) or planar (3, H, W) images."""

    matrix: np.ndarray
    terms: np.ndarray
    method: str
    degree: int
    reference: str
    input_encoding: str
    camera: str | None
    source: str
    delta_e_after: float | None = None
    scale: float | None = None
    sha256: str | None = None

    @classmethod
    def from_dict(cls, doc: Any, *, source: str) -> "ColourCorrection":
        if not isinstance(doc, dict):
            raise ColourCalibrationError(f"{source}: expected a colour.json object")
        try:
            m = np.asarray(doc["matrix"], np.float64)
            method = str(doc.get("method", "cheung"))
            if method not in METHODS:
                raise ValueError(f"method {method!r} (expected {', '.join(METHODS)})")
            degree = int(doc.get("degree", 1 if method == "cheung" else 2))
            terms = np.asarray(doc["terms"], np.float64) if method == "finlayson" else m
            enc = str(doc.get("input_encoding", "linear"))
        except (KeyError, TypeError, ValueError) as exc:
            raise ColourCalibrationError(f"{source}: not a colour.json ({type(exc).__name__}: {exc})") from None
        if m.shape != (3, 3) or not np.all(np.isfinite(m)) or abs(np.linalg.det(m)) < 1e-12:
            raise ColourCalibrationError(f"{source}: 'matrix' must be a finite invertible 3×3, got "
                                         f"shape {m.shape}")
        k = 3 if method == "cheung" else _expand(np.ones((1, 3)), method, degree).shape[-1]
        if terms.shape != (3, k) or not np.all(np.isfinite(terms)):
            raise ColourCalibrationError(f"{source}: 'terms' must be a finite 3×{k} matrix for "
                                         f"{method} degree {degree}, got shape {terms.shape}")
        if enc not in ("linear", "srgb"):
            raise ColourCalibrationError(f"{source}: input_encoding {enc!r} (expected linear or srgb)")
        de = (doc.get("delta_e") or {}).get("after", {}).get("mean")
        return cls(m, terms, method, degree, str(doc.get("reference", "")), enc, doc.get("camera"),
                   source, float(de) if de is not None else None,
                   float(doc["scale"]) if doc.get("scale") is not None else None)

    def apply(self, rgb: np.ndarray, *, rows: int = 256) -> np.ndarray:
        """Correct an (H, W, 3) float32 image in place (and return it)."""
        a = np.asarray(rgb)
        if a.ndim != 3 or a.shape[-1] != 3:
            raise ColourCalibrationError(f"expected an (H, W, 3) image, got shape {a.shape}")
        t = self.terms.astype(np.float32)
        for r0 in range(0, a.shape[0], rows):
            blk = a[r0:r0 + rows]
            if self.method == "cheung":
                blk[...] = blk @ t.T
            else:
                ex = _expand(blk.reshape(-1, 3), self.method, self.degree).astype(np.float32)
                blk[...] = (ex @ t.T).reshape(blk.shape)
        return a

    def apply_planes(self, planes: np.ndarray, *, rows: int = 256) -> np.ndarray:
        """Correct a planar (3, H, W) float32 image in place."""
        for r0 in range(0, planes.shape[1], rows):
            band = np.ascontiguousarray(np.moveaxis(planes[:, r0:r0 + rows], 0, -1))
            self.apply(band)
            planes[:, r0:r0 + rows] = np.moveaxis(band, -1, 0)
        return planes

    def applies_to(self, camera: str | None) -> bool:
        """True unless both this correction and ``camera`` name a camera and they differ."""
        return not self.camera or not camera or self.camera == camera

    def applies_to_frames(self, paths: Sequence[str | os.PathLike]) -> bool:
        """:meth:`applies_to` the camera named in the first RAW file's EXIF (a session holds
        several cameras: a chart fitted for one is not applied to the others)."""
        from calibrate.raw import camera_name, read_exif

        if not paths:
            return False
        ex = read_exif(paths[0])
        return self.applies_to(camera_name(ex.get("make", ""), ex.get("model", "")) or None)

    def header(self) -> dict[str, Any]:
        """EXR header attributes recording the correction."""
        return {"colourCorrection": f"{Path(self.source).name}: ColorChecker {self.reference}, "
                                    f"{self.method}" + (f", mean dE2000 {self.delta_e_after:.2f}"
                                                        if self.delta_e_after is not None else ""),
                "colourMatrix": [float(v) for v in self.matrix.reshape(-1)],
                "colourTerms": [float(v) for v in self.terms.reshape(-1)],
                "colourMethod": self.method,
                "colourSha256": self.sha256 or ""}

    def summary(self) -> dict[str, Any]:
        return {"file": self.source, "sha256": self.sha256, "method": self.method,
                "reference": self.reference, "input_encoding": self.input_encoding,
                "camera": self.camera, "matrix": self.matrix.tolist(),
                "delta_e_after_mean": self.delta_e_after}

    def apply_hdr(self, hdr) -> list[str]:
        """Correct a :class:`calibrate.hdr.HdrImage` in place, record it in its header; the
        notes (camera or encoding mismatch) are returned."""
        notes = []
        cam = None
        a = hdr.attributes
        if a.get("cameraModel") and a.get("cameraModel") != "unknown":
            from calibrate.raw import camera_name

            cam = camera_name(str(a.get("cameraMake", "")), str(a["cameraModel"]))
        if not self.applies_to(cam):
            notes.append(f"colour correction {Path(self.source).name} was fitted for {self.camera!r}, "
                         f"applied to {cam!r}")
        if self.input_encoding != "linear":
            notes.append(f"colour correction {Path(self.source).name} was fitted on sRGB-decoded "
                         f"values, applied to a linear HDR")
        self.apply_planes(hdr.planes)
        a.update(self.header())
        return notes


def load_correction(path: str | os.PathLike) -> ColourCorrection:
    """Read a colour.json (one clear line on a missing or malformed file)."""
    from rigs.jsonio import read_json

    doc = read_json(path, error=ColourCalibrationError, what="colour correction (colour.json)")
    c = ColourCorrection.from_dict(doc, source=str(path))
    c.sha256 = _sha256(str(path))
    return c


@dataclass
class ColourSet:
    """The corrections of a session, one per camera (``S/colour.json`` and/or ``S/colour/*.json``,
    or ``--colour`` files)."""

    corrections: list[ColourCorrection]

    def __bool__(self) -> bool:
        return bool(self.corrections)

    def for_frames(self, paths: Sequence[str | os.PathLike]) -> ColourCorrection | None:
        """The correction fitted for the camera of these RAW files (one naming no camera applies to
        every camera), or None."""
        named = [c for c in self.corrections if c.camera]
        for c in named:
            if c.applies_to_frames(paths):
                return c
        return next((c for c in self.corrections if not c.camera), None)

    def summary(self) -> list[dict[str, Any]]:
        return [c.summary() for c in self.corrections]


def session_correction(session_dir: str | os.PathLike, explicit=None) -> ColourSet | None:
    """``explicit`` (a path or a list of paths) if given, else ``S/colour.json`` and every
    ``S/colour/*.json`` the session has, else None. Two corrections for one camera are refused."""
    if explicit is not None:
        paths = [Path(p) for p in (explicit if isinstance(explicit, (list, tuple)) else [explicit])]
    else:
        s = Path(session_dir)
        paths = ([s / "colour.json"] if (s / "colour.json").is_file() else []) + sorted(
            (s / "colour").glob("*.json") if (s / "colour").is_dir() else [])
    if not paths:
        return None
    cs = [load_correction(p) for p in paths]
    seen: dict[str | None, str] = {}
    for c in cs:
        if c.camera in seen:
            raise ColourCalibrationError(f"{c.source}: a second colour correction for camera "
                                         f"{c.camera or '(any)'!r} (the first is {seen[c.camera]})")
        seen[c.camera] = c.source
    return ColourSet(cs)


def match_radiometry(res: dict[str, Any], other: str | os.PathLike) -> dict[str, Any]:
    """Scale a fitted correction so that this camera reads the radiance units of ``other``'s
    (another camera's colour.json of the *same chart in the same light*): the gain is the ratio
    of the two charts' exposure factors (greys, least squares), folded into ``matrix`` and
    ``terms``. Returns the ``radiometry`` record: gain, and the two cameras' agreement in % on
    the four light greys before (their HDR units as merged) and after."""
    doc = _read_other(other)
    e_other = float(doc["exposure"])
    e_this = float(res["exposure"])
    if not (e_other > 0 and e_this > 0):
        raise ColourCalibrationError(f"{other}: exposure factors must be > 0 to match cameras")
    gain = e_other / e_this
    m_o = np.asarray(doc["matrix"], np.float64) / float(doc.get("scale") or 1.0)
    y_other = np.array([(m_o @ np.asarray(doc["patches"][i]["rgb"], np.float64))[1] for i in WHITE_PATCHES])
    m_t = np.asarray(res["matrix"], np.float64)
    y_this = np.array([(m_t @ np.asarray(res["patches"][i]["rgb"], np.float64))[1] for i in WHITE_PATCHES])
    before = float(100 * np.max(np.abs(y_this / y_other - 1)))
    after = float(100 * np.max(np.abs(gain * y_this / y_other - 1)))
    res["matrix"] = (m_t * gain).tolist()
    if "terms" in res:
        res["terms"] = (np.asarray(res["terms"], np.float64) * gain).tolist()
    rec = {"match": Path(other).name, "match_camera": doc.get("camera"), "gain": gain,
           "agreement_before_pct": before, "agreement_after_pct": after,
           "note": "this camera's HDR × gain = the other camera's radiance units"}
    res["radiometry"] = rec
    return rec


def _read_other(path) -> dict:
    from rigs.jsonio import read_json

    doc = read_json(path, error=ColourCalibrationError, what="colour.json of the camera to match")
    try:
        _ = (float(doc["exposure"]), np.asarray(doc["matrix"], np.float64).reshape(3, 3),
             [np.asarray(doc["patches"][i]["rgb"], np.float64).reshape(3) for i in WHITE_PATCHES])
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise ColourCalibrationError(f"{path}: not a colour.json of `unlight calibrate colour` "
                                     f"({type(exc).__name__}: {exc})") from None
    if doc.get("white_balance"):
        raise ColourCalibrationError(f"{path}: fitted with --white-balance: match cameras on "
                                     f"colorimetric fits")
    return doc


def dumps(res: dict) -> str:
    from rigs.jsonio import to_jsonable

    return json.dumps(to_jsonable(res), indent=2)
