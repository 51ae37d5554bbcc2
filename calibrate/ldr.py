"""LDR (JPEG / TIFF) bracket → linear HDR OpenEXR, in the RAW path's units and header.

    read frames + EXIF (exact rationals) → [align: median-threshold bitmaps, Ward 2003]
    → response: given (sRGB, linear, FILE.json) or recovered (calibrate.response: Debevec 1997
    or Robertson 2003) → linearise → weighted merge → OpenEXR (calibrate.exr)

Each frame j has the exposure scale ``s_j = t_j × ISO_j/100 / N_j² × T_nd / gain`` (the RAW
path's, docs/conventions.md "HDR images"); a code ``Z`` is linearised by the inverse
response ``I`` and every unclipped frame estimates ``X = I(Z)/s_j``. The estimates are
combined with the inverse of their variance under a constant code noise (quantisation,
JPEG): ``Var(X_j) ∝ (I'(Z)/s_j)²`` → ``w_j = s_j² / I'(Z)²`` times Debevec's hat (which
keeps the shoulder and toe, where in-camera processing is least predictable, light);
codes at or above ``clip_code`` (clipped) and at or below ``black_code`` (near black) are
excluded, except that a pixel near black in every frame keeps its longest frame. A pixel
clipped in every frame gets the lower bound ``I(top)/s_min`` and is flagged in ``clipped``.

JPEG primaries are sRGB's = Rec.709 (D65): after linearisation the image is already linear
Rec.709, no colour matrix is applied; Adobe RGB files (EXIF ColorSpace "uncalibrated") are
reported in the notes. The values are HDR units *relative to the response's scale*: a
recovered response is fixed at mid-grey (see :mod:`calibrate.response`), so an LDR camera
needs a gain (a chart or a RAW camera of the rig) to agree with the RAW cameras in absolute
terms.

A frame rendered from a raw file by a raw converter (Adobe Camera Raw / Lightroom settings in
its XMP) is not a camera response's output; the merge names it in its warnings, and names any
link whose three channels disagree on the exposure ratio (one exposure change scales them
alike), with the per-channel ratios in the summary.

Public objects
--------------
- :class:`LdrFrame`, :func:`read_ldr`, :func:`load_ldr_bracket`, :func:`is_ldr_file`,
  :func:`raw_rendering`
- :func:`align_mtb` (Ward 2003 via cv2.AlignMTB) → :class:`Alignment`
- :func:`merge_ldr` → :class:`calibrate.hdr.HdrImage`; :func:`measure_ldr_ratios`
- :func:`ldr_hdr_from_files` (files → EXR → summary dict, what ``calibrate hdr`` runs)
- :class:`LdrError`

References
----------
- G. Ward, "Fast, robust image registration for compositing high dynamic range
  photographs from hand-held exposures", J. Graphics Tools 8(2), 2003,
  doi:10.1080/10867651.2003.10487583.
- P. E. Debevec, J. Malik, SIGGRAPH 1997, doi:10.1145/258734.258884 (the hat weight).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from calibrate.merge import MergeError
from calibrate.response import Response, ResponseError, recover_response, weights_hat_Debevec1997

LDR_SUFFIXES = (".jpg", ".jpeg", ".jpe", ".tif", ".tiff", ".png")
CLIP_FRACTION = 250 / 255  # codes at or above this fraction of the top code are clipped
BLACK_FRACTION = 3 / 255  # codes at or below this are near black
MAX_SHIFT_FRACTION = 0.03
#: channels whose measured exposure ratios differ by more than this are reported: camera JPEGs
#: measure 0.7–2.6 % (the real brackets), a Camera Raw rendering 4–13 % (the 70D kitchen)
CHANNEL_SPREAD_WARN = 0.035
MAX_IMAGE_BYTES = 1 << 30  # larger hand-held shifts are warned about


class LdrError(MergeError):
    """An LDR bracket cannot be read or merged (what, where, why)."""


@dataclass
class LdrFrame:
    """One LDR frame: codes and the EXIF exposure.

    Attributes
    ----------
    path : str; pixels : (H, W, 3) uint8/uint16 RGB codes; bits : 8 or 16
    exposure_s : Fraction | None (exact EXIF rational); f_number, iso : float | None
    nd_transmittance, gain : float; make, model, datetime : str; color_space : int | None
    exposure_source : "EXIF", "EXIF ShutterSpeedValue (APEX)" or "override"
    rendered_from : str | None — set when the file's XMP says a raw converter rendered it
    (Adobe Camera Raw / Lightroom settings applied: ``crs:RawFileName``…), see :func:`raw_rendering`
    shutter_s : Fraction | float | None — the shutter time the merge uses when it is not
    ``exposure_s`` (the APEX time of :func:`apex_shutter`); ``exposure_s`` stays the EXIF
    ExposureTime as written (headers, journals)
    """

    path: str
    pixels: np.ndarray
    bits: int
    exposure_s: Fraction | None
    f_number: float | None
    iso: float | None
    nd_transmittance: float = 1.0
    gain: float = 1.0
    make: str = ""
    model: str = ""
    datetime: str = ""
    color_space: int | None = None
    exposure_source: str = "EXIF"
    shutter_s: Fraction | float | None = None
    rendered_from: str | None = None

    @property
    def camera(self) -> str:
        from calibrate.raw import camera_name

        return camera_name(self.make, self.model) or "unknown"

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.pixels.shape[0]), int(self.pixels.shape[1]))

    def scale(self) -> float:
        """``t × ISO/100 / N² × T_nd / gain`` (LdrError naming what is missing)."""
        missing = [n for n, v in (("exposure time", self.exposure_s), ("f-number", self.f_number),
                                  ("ISO", self.iso)) if not v]
        if missing:
            raise LdrError(f"{self.path}: missing {', '.join(missing)} (not in EXIF; give it "
                           f"explicitly, e.g. --exposure/--f-number/--iso)")
        t = self.shutter_s if self.shutter_s is not None else self.exposure_s
        return (float(t) * float(self.iso) / 100.0    # type: ignore[arg-type]
                / (float(self.f_number) ** 2) * self.nd_transmittance / self.gain)  # type: ignore[arg-type]


#: APEX steps a camera's ShutterSpeedValue sits on (thirds and halves of a stop)
APEX_STEPS = (3, 2)
#: a nominal shutter marking is within this many stops of its true 2^-Tv (1/60 for 1/64 is
#: 0.093 stop; 30 s for 32 s too; a third-stop step is 0.33)
NOMINAL_MAX_STOPS = 0.1


def apex_shutter(exposure_s: Fraction | None, tv: float | None) -> Fraction | float | None:
    """The true shutter time ``2^-Tv`` of a frame whose EXIF ExposureTime is the *nominal*
    marking of its APEX ShutterSpeedValue ``tv`` (EXIF 0x9201), else None (use ExposureTime).

    Cameras time the shutter in APEX steps and write the rounded marking in ExposureTime (a
    Canon 5D Mark III's 1/60 s frame has Tv = 6, i.e. 1/64 s; 1/15 s has Tv = 4, 1/16 s; 30 s
    is 32 s). The rule: Tv is present and finite, lies on a third- or half-stop grid (within
    0.01 stop: a Tv that is just log2 of the marking, as a Canon 70D writes, is not on it and
    says nothing new), and 2^-Tv differs from ExposureTime by more than 0.5 % but at most
    :data:`NOMINAL_MAX_STOPS` (the rounding of a marking; a larger disagreement is not a
    rounding and ExposureTime is kept). Exact powers of two (1/8, 1, 8 s) agree and are kept.
    """
    import math

    if exposure_s is None or tv is None or not math.isfinite(tv) or abs(tv) > 30 or exposure_s <= 0:
        return None
    for k in APEX_STEPS:
        if abs(tv * k - round(tv * k)) < 0.01 * k:
            break
    else:
        return None
    n = round(tv * k)
    t: Fraction | float = Fraction(2) ** (-n // k) if n % k == 0 else 2.0 ** (-n / k)
    stops = abs(math.log2(float(exposure_s) / float(t)))
    if stops < math.log2(1.005) or stops > NOMINAL_MAX_STOPS:
        return None
    return t


def is_ldr_file(path: str | os.PathLike) -> bool:
    """True for JPEG/PNG by magic bytes, and TIFF by suffix (.tif/.tiff: a DNG is a TIFF too)."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(8)
    except OSError:
        return p.suffix.lower() in LDR_SUFFIXES
    if head[:3] == b"\xff\xd8\xff" or head[:8] == b"\x89PNG\r\n\x1a\n":
        return True
    return p.suffix.lower() in (".tif", ".tiff") and head[:4] in (b"II*\x00", b"MM\x00*")


def raw_rendering(data: bytes) -> str | None:
    """What rendered this JPEG/TIFF from a raw file, from its XMP packet: Adobe Camera Raw or
    Lightroom leave their settings there (``crs:RawFileName``, ``crs:AlreadyApplied="True"``,
    ``crs:Version``, the profile's ``crs:Name``/``crs:CameraProfile``); None for a camera's own
    JPEG. Such a rendering is not a per-channel camera response (a 3D look table and a
    hue-preserving RGB tone curve in ProPhoto RGB, then sRGB), so no response recovered from
    the bracket linearises it exactly (docs/colour.md, "JPEG brackets")."""
    import re

    i = data.find(b"<x:xmpmeta")
    j = data.find(b"</x:xmpmeta>", i) if i >= 0 else -1
    if i < 0 or j < 0:
        return None
    xmp = data[i:j].decode("utf-8", "replace")

    def tag(name: str) -> str | None:
        m = re.search(r'crs:%s="([^"]*)"' % name, xmp) or re.search(r"<crs:%s>([^<]*)<" % name, xmp)
        return m.group(1).strip() if m else None

    raw, applied = tag("RawFileName"), tag("AlreadyApplied")
    if raw is None and (applied or "").lower() != "true":
        return None
    ver, prof = tag("Version"), tag("Name") or tag("CameraProfile")
    parts = [raw or "a raw file", f"Adobe Camera Raw {ver}" if ver else "Adobe Camera Raw / Lightroom"]
    if prof:
        parts.append(f"profile {prof!r}")
    return ", ".join(parts)


def read_ldr(path: str | os.PathLike, *, exposure_s=None, f_number: float | None = None,
             iso: float | None = None, nd_transmittance: float = 1.0, gain: float = 1.0) -> LdrFrame:
    """Decode one JPEG/TIFF/PNG (OpenCV, no orientation applied) and read its EXIF exactly."""
    import cv2

    from calibrate.raw import RawError, read_exif

    p = Path(path)
    from rigs.files import check_input_file

    check_input_file(p, error=LdrError, what="image", max_bytes=MAX_IMAGE_BYTES)
    data = np.fromfile(p, np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise LdrError(f"{p}: not an image OpenCV can decode (corrupt, truncated or unsupported)")
    if img.ndim == 2 or img.shape[2] == 1:
        raise LdrError(f"{p}: a greyscale image: colour (RGB) frames are needed")
    if img.dtype not in (np.uint8, np.uint16):
        raise LdrError(f"{p}: {img.dtype} samples: only 8- and 16-bit integer images are LDR frames")
    rgb = np.ascontiguousarray(img[..., 2::-1])  # BGR(A) → RGB
    rendered = raw_rendering(data[: 1 << 20].tobytes())  # XMP sits in the first segments
    try:
        ex = read_exif(p)
    except RawError as exc:
        raise LdrError(str(exc)) from None
    cs, tv = None, None
    try:
        import exifread

        with open(p, "rb") as fh:
            tags = exifread.process_file(fh, details=False, stop_tag="ColorSpace")
        if "EXIF ColorSpace" in tags:
            cs = int(tags["EXIF ColorSpace"].values[0])
        if "EXIF ShutterSpeedValue" in tags and tags["EXIF ShutterSpeedValue"].values:
            v = tags["EXIF ShutterSpeedValue"].values[0]
            tv = float(v.num) / float(v.den) if getattr(v, "den", 1) else None
    except Exception:  # noqa: BLE001 - exifread raises assorted errors on odd files; ColorSpace/Tv are extras
        cs, tv = cs, None
    src = "override" if exposure_s is not None else "EXIF"
    t = Fraction(exposure_s) if exposure_s is not None else ex.get("exposure_s")
    fn = f_number if f_number is not None else (float(ex["f_number"]) if "f_number" in ex else None)
    s_iso = iso if iso is not None else (float(ex["iso"]) if "iso" in ex else None)
    from calibrate.raw import _check_plausible

    try:
        _check_plausible(p, t, fn, s_iso, src)
    except RawError as exc:
        raise LdrError(str(exc)) from None
    shutter = apex_shutter(t, tv) if src == "EXIF" else None
    if shutter is not None:
        src = "EXIF ShutterSpeedValue (APEX)"
    return LdrFrame(str(p), rgb, 8 if rgb.dtype == np.uint8 else 16, t, fn, s_iso,
                    float(nd_transmittance), float(gain), ex.get("make", ""), ex.get("model", ""),
                    ex.get("datetime", ""), cs, src, shutter, rendered)


def load_ldr_bracket(paths: Sequence[str | os.PathLike], *, overrides: Sequence[dict] | None = None,
                     progress: Callable[[int], None] | None = None) -> list[LdrFrame]:
    """Read a bracket and check it: same size, bit depth and camera, exposures known."""
    paths = [Path(p) for p in paths]
    if not paths:
        raise LdrError("empty bracket: no image files given")
    overrides = list(overrides) if overrides is not None else [{}] * len(paths)
    if len(overrides) != len(paths):
        raise LdrError(f"{len(overrides)} per-frame settings for {len(paths)} image files")
    frames: list[LdrFrame] = []
    for p, ov in zip(paths, overrides):
        fr = read_ldr(p, **ov)
        if frames:
            f0 = frames[0]
            if fr.shape != f0.shape:
                raise LdrError(f"mixed image sizes in one bracket: {f0.path} is {f0.shape[1]}×{f0.shape[0]}, "
                               f"{fr.path} is {fr.shape[1]}×{fr.shape[0]}")
            if fr.bits != f0.bits:
                raise LdrError(f"mixed bit depths in one bracket: {f0.path} is {f0.bits}-bit, "
                               f"{fr.path} is {fr.bits}-bit")
            if (fr.make, fr.model) != (f0.make, f0.model) and fr.make and f0.make:
                raise LdrError(f"mixed cameras in one bracket: {f0.path} is {f0.camera!r}, "
                               f"{fr.path} is {fr.camera!r}")
        frames.append(fr)
        if progress:
            progress(1)
    for fr in frames:
        fr.scale()
    return frames


# ---------------------------------------------------------------------------------- alignment
@dataclass
class Alignment:
    """Integer shifts (dx, dy) that move each frame onto the reference (the middle exposure).

    ``mismatch`` is the fraction of differing median-threshold bits (outside the exclusion
    band) between each shifted frame and the reference; ``valid`` (H, W) marks the pixels
    inside every shifted frame; ``notes`` the warnings.
    """

    shifts: list[tuple[int, int]]
    reference: int
    mismatch: list[float]
    valid: np.ndarray
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"method": "median threshold bitmaps (Ward 2003, cv2.AlignMTB)", "reference": self.reference,
                "shifts_px": [list(s) for s in self.shifts],
                "mismatch": [round(float(m), 4) for m in self.mismatch]}


def _mtb(gray: np.ndarray, exclude: int = 4) -> tuple[np.ndarray, np.ndarray]:
    med = float(np.median(gray))
    return gray > med, np.abs(gray.astype(np.float32) - med) > exclude


def _shift(a: np.ndarray, dx: int, dy: int, fill=0) -> np.ndarray:
    out = np.full_like(a, fill)
    h, w = a.shape[:2]
    ys, yd = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
    xs, xd = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
    out[yd, xd] = a[ys, xs]
    return out


def align_mtb(stack: np.ndarray, order: Sequence[int], *, max_bits: int = 6,
              max_shift_fraction: float = MAX_SHIFT_FRACTION) -> Alignment:
    """Align every frame to the middle exposure with median-threshold bitmaps (Ward 2003).

    ``stack`` (F, H, W, 3) codes; ``order`` the frames sorted by exposure. The shift of
    each frame is cv2.AlignMTB's ``calculateShift`` against the reference (an image
    pyramid of ``max_bits`` levels: shifts up to ±2^max_bits − 1 px). A note is added when
    a shift exceeds ``max_shift_fraction`` of the image's smaller side, or when the aligned
    bitmaps still disagree on more than 20 % of their confident bits (alignment failed:
    rotation, moving subject, or too little texture).
    """
    import cv2

    f, h, w, _ = stack.shape
    ref = int(order[len(order) // 2])

    def gray8(a: np.ndarray) -> np.ndarray:
        g = cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_RGB2GRAY)
        return (g >> 8).astype(np.uint8) if g.dtype == np.uint16 else g

    grays = [gray8(stack[i]) for i in range(f)]
    # the pyramid's coarsest level must keep ≥ 8 pixels on the short side
    max_bits = int(max(1, min(max_bits, np.floor(np.log2(max(2, min(h, w) / 8))))))
    mtb = cv2.createAlignMTB(max_bits, 4, True)
    rb, re_ = _mtb(grays[ref])
    shifts: list[tuple[int, int]] = []
    mism: list[float] = []
    notes: list[str] = []
    big: list[str] = []
    failed: list[str] = []
    valid = np.ones((h, w), bool)
    lim = max_shift_fraction * min(h, w)
    for i in range(f):
        if i == ref:
            shifts.append((0, 0))
            mism.append(0.0)
            continue
        try:
            sh = mtb.calculateShift(grays[ref], grays[i])
        except cv2.error as exc:
            notes.append(f"alignment: frame {i} could not be aligned (OpenCV: {str(exc).splitlines()[-1][:80]}): "
                         f"merged unaligned")
            sh = (0, 0)
        dx, dy = int(sh[0]), int(sh[1])
        shifts.append((dx, dy))
        b, e = _mtb(_shift(grays[i], dx, dy))
        m_valid = _shift(np.ones((h, w), bool), dx, dy, False)
        valid &= m_valid
        both = e & re_ & m_valid
        mm = float(np.count_nonzero((b != rb) & both) / max(1, np.count_nonzero(both)))
        mism.append(mm)
        if max(abs(dx), abs(dy)) > lim:
            big.append(f"{i} ({dx:+d}, {dy:+d})")
        if mm > 0.2:
            failed.append(f"{i} ({mm * 100:.0f}%)")
    if big:
        notes.append(f"alignment: frame(s) {', '.join(big)} px shifted by more than "
                     f"{max_shift_fraction * 100:.0f}% of the image against frame {ref}: check the result")
    if failed:
        notes.append(f"alignment failed for frame(s) {', '.join(failed)} of threshold bits still differing "
                     f"from frame {ref} after alignment (rotation, moving subject or too little texture)")
    return Alignment(shifts, ref, mism, valid, notes)


# ---------------------------------------------------------------------------------- merge
def measure_ldr_ratios(lin: np.ndarray, codes: np.ndarray, scale: np.ndarray, order: Sequence[int],
                       levels: int, *, valid: np.ndarray | None = None,
                       min_samples: int = 200) -> list[float]:
    """Measured exposure ratio ``Σ X_j / Σ X_i`` between neighbouring frames (sorted by
    scale) over channel values well exposed in both (codes within 8–90 % of the top), 4-MAD
    trimmed; NaN where fewer than ``min_samples`` overlap."""
    lo, hi = 0.08 * (levels - 1), 0.90 * (levels - 1)
    out = []
    v = np.ones(codes.shape[1:3], bool) if valid is None else valid
    for k in range(len(order) - 1):
        i, j = order[k], order[k + 1]
        zi, zj = codes[i], codes[j]
        both = (zi >= lo) & (zi <= hi) & (zj >= lo) & (zj <= hi) & v[..., None]
        if int(both.sum()) < min_samples:
            out.append(float("nan"))
            continue
        a, b = lin[i][both].astype(np.float64), lin[j][both].astype(np.float64)
        q = b / np.maximum(a, 1e-12)
        med = np.median(q)
        mad = np.median(np.abs(q - med)) * 1.4826 + 1e-12
        keep = np.abs(q - med) <= 4 * mad
        out.append(float(b[keep].sum() / a[keep].sum()))
    return out


def merge_ldr(frames: Sequence[LdrFrame], response: Response | None = None, *, method: str = "debevec",
              align: bool = True, weights: str = "noise", ratio_tolerance: float = 0.02,
              check_ratios: bool = True, camera=None, rng: np.random.Generator | None = None,
              timings: dict | None = None):
    """Merge a checked LDR bracket to linear Rec.709 HDR (a :class:`calibrate.hdr.HdrImage`).

    Parameters
    ----------
    frames : from :func:`load_ldr_bracket`
    response : the inverse response; None → recovered with ``method`` ("debevec" or
        "robertson") from the (aligned) bracket
    align : align the frames (median-threshold bitmaps) before anything else
    weights : "noise" (``s²/I'(Z)²`` × hat, the default) or "hat" (Debevec 1997's)
    ratio_tolerance, check_ratios : measured vs EXIF exposure ratios; disagreements above
        the tolerance are reported in the notes (not corrected: with a recovered response
        the ratios are those the response was fitted to)
    camera : rigs.camera.Camera with ``dist``: remove lens distortion (as the RAW path)
    """
    from calibrate.hdr import HdrImage
    from calibrate.merge import MergeResult, NoiseModel
    from rigs.exposure import format_exposure

    timings = {} if timings is None else timings
    if not frames:
        raise LdrError("empty bracket: no image files given")
    n = len(frames)
    scale = np.array([fr.scale() for fr in frames], np.float64)
    same = np.allclose(scale, scale[0], rtol=1e-6)
    if response is None and n < 2:
        raise LdrError(f"{frames[0].path}: a bracket of one frame: a camera response cannot be recovered "
                       f"from one exposure (give --response sRGB, linear or FILE.json)")
    if response is None and same:
        raise LdrError(f"all {n} frames have the same exposure (t×ISO/100/N² = {scale[0]:.6g}): a camera "
                       f"response cannot be recovered from them (give --response, or bracket the exposure)")
    levels = 256 if frames[0].bits == 8 else 65536
    stack = np.stack([fr.pixels for fr in frames])
    order = [int(i) for i in np.argsort(scale, kind="stable")]
    notes: list[str] = []
    t0 = time.perf_counter()
    alignment = None
    valid = np.ones(stack.shape[1:3], bool)
    if align and n > 1:
        alignment = align_mtb(stack, order)
        for i, (dx, dy) in enumerate(alignment.shifts):
            if (dx, dy) != (0, 0):
                stack[i] = _shift(stack[i], dx, dy)
        valid = alignment.valid
        notes += alignment.notes
        timings["align_s"] = time.perf_counter() - t0
    if response is None:
        t0 = time.perf_counter()
        try:
            response = recover_response(stack, scale, method, valid=valid, rng=rng)
        except ResponseError as exc:
            raise LdrError(str(exc)) from None
        timings["response_s"] = time.perf_counter() - t0
    elif response.levels != levels:
        raise LdrError(f"a {response.bits}-bit response for {frames[0].bits}-bit frames")
    rendered = [fr for fr in frames if fr.rendered_from]
    if rendered:
        notes.append(f"raw-converter rendering: {len(rendered)} of {n} frames were rendered from raw files "
                     f"({Path(rendered[0].path).name}: {rendered[0].rendered_from}), not camera JPEGs: such a "
                     f"rendering is not a per-channel response, so the merge and its exposure ratios are "
                     f"approximate (merge the raw files instead)")
    if any(fr.color_space not in (None, 1) for fr in frames):
        notes.append("EXIF ColorSpace is not sRGB (Adobe RGB?): the output assumes sRGB/Rec.709 "
                     "primaries, colours will be off")
    t0 = time.perf_counter()
    top = levels - 1
    clip_code = int(np.floor(CLIP_FRACTION * top))
    black_code = int(np.ceil(BLACK_FRACTION * top))
    hat = weights_hat_Debevec1997(levels)
    if weights == "noise":
        wtab = hat[None, :] / response.derivative() ** 2  # (3, L), × s² per frame below
    elif weights == "hat":
        wtab = np.broadcast_to(hat, (3, levels)).copy()
    else:
        raise LdrError(f"unknown weights {weights!r} (noise or hat)")
    code_ok = np.zeros(levels, bool)
    code_ok[black_code + 1: clip_code] = True
    h, w = stack.shape[1:3]
    num = np.zeros((h, w, 3), np.float64)
    den = np.zeros((h, w, 3), np.float64)
    lin_all = np.empty(stack.shape, np.float32)
    inside = np.empty((n, h, w), bool)
    for j in range(n):
        z = stack[j]
        lin = response.linearise(z)
        lin_all[j] = lin
        ok_px = _shift(np.ones((h, w), bool), *alignment.shifts[j], False) if alignment else np.ones((h, w), bool)
        inside[j] = ok_px
        for c in range(3):
            zc = z[..., c]
            wc = wtab[c][zc] * (scale[j] ** 2 if weights == "noise" else 1.0)
            wc = np.where(code_ok[zc] & ok_px, wc, 0.0)
            num[..., c] += wc * (lin[..., c] / scale[j])
            den[..., c] += wc
    out = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    # no usable sample: clipped everywhere → lower bound; black everywhere → longest frame
    clipped = np.zeros((h, w), bool)
    for c in range(3):
        none = den[..., c] <= 0
        if not none.any():
            continue
        zc = stack[..., c]
        is_clip = np.all((zc >= clip_code) | ~inside, axis=0) & none
        longest = order[-1]
        lb = float(response.inverse[c, top]) / scale[order[0]]
        out[..., c] = np.where(is_clip, lb, out[..., c])
        dark = none & ~is_clip
        out[..., c] = np.where(dark, lin_all[longest][..., c] / scale[longest], out[..., c])
        clipped |= is_clip
    if clipped.any():  # the brightest grey consistent with every channel's bound (neutral)
        out[clipped] = np.maximum(out[clipped], out[clipped].max(-1, keepdims=True))
    timings["merge_s"] = time.perf_counter() - t0
    measured: list[float] = []
    per_channel: list[list[float]] = []
    if check_ratios and n > 1:
        measured = measure_ldr_ratios(lin_all, stack, scale, order, levels, valid=valid)
        # one exposure change scales every channel alike: channels that disagree on a ratio
        # mean the frames are not one per-channel response of the scene
        per_channel = [measure_ldr_ratios(lin_all[..., c:c + 1], stack[..., c:c + 1], scale, order, levels,
                                          valid=valid) for c in range(3)]
        pc = np.array(per_channel, np.float64)
        for k in range(n - 1):
            col = pc[:, k]
            if np.all(np.isfinite(col)) and col.max() / col.min() - 1 > CHANNEL_SPREAD_WARN:
                i, j = order[k], order[k + 1]
                notes.append(f"exposure ratio {Path(frames[j].path).name}/{Path(frames[i].path).name}: the "
                             f"channels disagree by {(col.max() / col.min() - 1) * 100:.1f}% (R {col[0]:.4g}, "
                             f"G {col[1]:.4g}, B {col[2]:.4g}): the frames do not share one per-channel response "
                             f"(a raw converter's or a phone's local rendering?)")
        for k, m in enumerate(measured):
            i, j = order[k], order[k + 1]
            meta = scale[j] / scale[i]
            if np.isfinite(m) and abs(m / meta - 1) > ratio_tolerance:
                notes.append(f"exposure ratio {Path(frames[j].path).name}/{Path(frames[i].path).name}: "
                             f"measured {m:.4g}, EXIF says {meta:.4g} ({(m / meta - 1) * 100:+.1f}%): "
                             f"an EXIF exposure or the response is off (metadata kept)")
    planes = np.ascontiguousarray(np.moveaxis(out.astype(np.float32), -1, 0))
    del lin_all, num, den
    if camera is not None and getattr(camera, "dist", None) is not None and np.any(camera.dist):
        planes, clipped = _undistort(planes, clipped, camera)
    f0 = frames[0]
    cf = float(clipped.mean())
    attrs: dict[str, Any] = {
        "unlightUnits": "HDR = I(code) * N^2 / (t * ISO/100) / T_nd * gain, I = the inverse camera "
                        "response (recovered ones: I(mid code) = sRGB decoding of the mid code); "
                        "linear Rec.709 D65 (sRGB primaries)",
        "inputEncoding": f"{f0.bits}-bit {Path(f0.path).suffix.lstrip('.').upper() or 'image'}",
        "response": response.name, "responseSource": response.source,
        "responseMeta": {k: v for k, v in response.meta.items() if k != "exposures"},
        "exposures": [format_exposure(fr.exposure_s) for fr in frames],
        **({"shutterTimesApex": [float(fr.shutter_s if fr.shutter_s is not None else fr.exposure_s)  # type: ignore[arg-type]
                                 for fr in frames]} if any(fr.shutter_s is not None for fr in frames) else {}),
        "fNumbers": [float(fr.f_number) for fr in frames],  # type: ignore[arg-type]
        "isos": [float(fr.iso) for fr in frames],  # type: ignore[arg-type]
        "ndTransmittances": [float(fr.nd_transmittance) for fr in frames],
        "cameraGain": float(f0.gain), "cameraMake": f0.make or "unknown", "cameraModel": f0.model or "unknown",
        "exposureScales": [float(v) for v in scale], "exposureOrder": [float(i) for i in order],
        "exposureRatiosMetadata": [float(scale[order[k + 1]] / scale[order[k]]) for k in range(n - 1)],
        "exposureRatiosMeasured": [float(v) if np.isfinite(v) else -1.0 for v in measured],
        "clippedFraction": cf, "weights": weights, "sourceFiles": [Path(fr.path).name for fr in frames],
    }
    for key in ("exposureRatiosMetadata", "exposureRatiosMeasured"):
        if not attrs[key]:  # one frame: no ratios (OpenEXR cannot type an empty list)
            del attrs[key]
    if alignment is not None:
        attrs["alignment"] = alignment.to_dict()
    if f0.datetime:
        attrs["capDate"] = f0.datetime
    if camera is not None and getattr(camera, "dist", None) is not None and np.any(camera.dist):
        attrs["undistorted"] = 1
    used = np.count_nonzero(np.stack([inside[j] for j in range(n)]), axis=0).astype(np.uint8)
    res = MergeResult(None, clipped, used, cf, scale,  # type: ignore[arg-type]  # no mosaic (LDR)
                      NoiseModel(np.zeros(n), np.zeros(n), "none (LDR: code noise through the response)"),
                      None, notes)
    hdr = HdrImage(planes, clipped, attrs, res, timings)
    hdr.response = response  # type: ignore[attr-defined]
    hdr.alignment = alignment  # type: ignore[attr-defined]
    hdr.measured_ratios = measured  # type: ignore[attr-defined]
    hdr.measured_ratios_per_channel = per_channel  # type: ignore[attr-defined]
    return hdr


def _undistort(planes: np.ndarray, clipped: np.ndarray, camera) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    _, h, w = planes.shape
    K = np.asarray(camera.K, np.float64)
    if (camera.width, camera.height) != (w, h):
        if round(camera.height * w / camera.width) != h:
            raise LdrError(f"camera intrinsics are {camera.width}×{camera.height}, the image {w}×{h} "
                           f"(different aspect)")
        K = np.asarray(camera.scaled(w / camera.width).K, np.float64)
    mx, my = cv2.initUndistortRectifyMap(K, np.asarray(camera.dist, np.float64), None, K, (w, h), cv2.CV_32FC1)
    for c in range(3):
        planes[c] = cv2.remap(planes[c], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return planes, cv2.remap(clipped.astype(np.uint8), mx, my, cv2.INTER_NEAREST) > 0


def ldr_hdr_from_files(paths: Sequence[str | os.PathLike], out: str | os.PathLike | None, *,
                       overrides: Sequence[dict] | None = None, response: Response | str | None = None,
                       save_response: str | os.PathLike | None = None, half: bool = False,
                       progress: Callable[[int], None] | None = None, **merge_kw) -> dict[str, Any]:
    """Read, merge and write one LDR bracket; return a JSON-friendly summary.

    ``response``: a :class:`Response`, a name (``sRGB``, ``linear``) or a JSON file; None →
    recovered. Outputs (the EXR, ``save_response``) are written only after the merge worked.
    """
    from calibrate.hdr import write_hdr
    from calibrate.response import named_response
    from rigs.exposure import format_exposure

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    frames = load_ldr_bracket(paths, overrides=overrides, progress=progress)
    timings["decode_s"] = time.perf_counter() - t0
    levels = 256 if frames[0].bits == 8 else 65536
    if isinstance(response, str):
        try:
            response = named_response(response, levels)
        except ResponseError as exc:
            raise LdrError(str(exc)) from None
    colour = merge_kw.pop("colour", None)  # a calibrate.colour.ColourCorrection, applied after the merge
    hdr = merge_ldr(frames, response, timings=timings, **merge_kw)
    colour_notes = colour.apply_hdr(hdr) if colour is not None else []
    resp: Response = hdr.response  # type: ignore[attr-defined]
    if out is not None:
        t0 = time.perf_counter()
        write_hdr(out, hdr, half=half)
        timings["write_s"] = time.perf_counter() - t0
    if save_response is not None:
        resp.save(save_response)
    order = hdr.attributes["exposureOrder"]
    al = hdr.alignment  # type: ignore[attr-defined]
    return {
        "output": str(out) if out is not None else None,
        "format": hdr.attributes["inputEncoding"],
        "camera": frames[0].camera,
        "width": int(hdr.planes.shape[2]), "height": int(hdr.planes.shape[1]),
        "response": {"name": resp.name, "source": resp.source,
                     "saved": str(save_response) if save_response is not None else None,
                     "meta": {k: v for k, v in resp.meta.items() if k != "exposures"}},
        "frames": [{"file": fr.path, "exposure_s": format_exposure(fr.exposure_s),
                    "exposure_source": fr.exposure_source, "f_number": fr.f_number, "iso": fr.iso,
                    **({"shutter_s": float(fr.shutter_s)} if fr.shutter_s is not None else {}),
                    "nd_transmittance": fr.nd_transmittance, "scale": float(s)}
                   for fr, s in zip(frames, hdr.attributes["exposureScales"])],
        "exposure_ratios": {"order": [int(i) for i in order],
                            "metadata": hdr.attributes.get("exposureRatiosMetadata", []),
                            "measured": [float(v) for v in hdr.measured_ratios],  # type: ignore[attr-defined]
                            "measured_per_channel": [[float(v) if np.isfinite(v) else None for v in ch]
                                                     for ch in hdr.measured_ratios_per_channel]},  # type: ignore[attr-defined]
        "alignment": al.to_dict() if al is not None else None,
        "clipped_fraction": hdr.merge.clipped_fraction,
        "notes": list(hdr.merge.notes),
        "warnings": [n for n in hdr.merge.notes if n.startswith(("alignment", "exposure ratio", "EXIF",
                                                                  "raw-converter rendering"))]
        + colour_notes,
        **({"colour": colour.summary()} if colour is not None else {}),
        "timings": timings,
    }

