"""RAW decoding: LibRaw (rawpy) for the mosaic and levels, exifread for exact EXIF rationals.

What is read, and from where (docs/hdr.md, "The pipeline"):

- the **visible mosaic** ``raw_image_visible`` (copied out of LibRaw, uint16), never a
  LibRaw-processed image (no automatic brightness, no automatic maximum);
- the **CFA**: LibRaw's colour index per photosite of the visible area (``raw_colors_visible``)
  mapped through ``color_desc`` to 0 = R, 1 = G, 2 = B; only 2×2 Bayer RGB sensors are merged;
- **black** per CFA position (``black_level_per_channel`` by colour index) and the **white
  level** (``white_level``: the file's WhiteLevel / the camera maximum, not a data maximum);
- the **colour matrix** XYZ → camera, from the TIFF tags (LibRaw only exposes its own
  built-in table as ``rgb_xyz_matrix`` — all zero for cameras it does not list — and turns
  the DNG matrix into a row-normalised camera → sRGB matrix that loses the scale we need):
  as the DNG specification (chapter 6) says when the file has two ``ColorMatrix`` tags,
  ``ForwardMatrix``, ``AnalogBalance`` or ``CameraCalibration``
  (:func:`calibrate.color.dng_color_matrix`: interpolated in mired at the scene white found
  from ``AsShotNeutral``); a lone D65 ``ColorMatrix1`` as it is; else LibRaw's table (Adobe's
  D65 matrices); else a lone non-D65 matrix with a one-line warning in ``notes``; else none
  (the caller must supply one);
- **as-shot neutral**: reciprocal of LibRaw's camera multipliers, G = 1 (recorded, not applied);
- **exposure**: ExposureTime and FNumber as exact EXIF rationals (EXIF IFD, else IFD 0 as in
  Kodak KDC files), ISO from ISOSpeedRatings / PhotographicSensitivity; when EXIF has none,
  LibRaw's decoded values (``raw.other``; its shutter is a float, recorded as such);
  every one of them can be overridden (session manifest, command line);
- **ND transmittance** and **rig gain** are not in the file: they come from the rig.

A plain uncompressed DNG (:func:`_dng_layout`: the mosaic itself in IFD 0, 16-bit samples in
contiguous strips, 2×2 R/G/B CFA, integer black levels, one white level, none of the tags that
make LibRaw change the data) is read without LibRaw: the strips are memory-mapped (``mmap=True``:
a read-only view, no copy) or copied once, the levels and CFA come from its DNG tags. The first
such file of each camera and layout in a process is decoded by LibRaw too and must agree exactly,
else LibRaw decodes them all (``_DNG_VERIFIED``).

Public objects
--------------
- :func:`read_raw` → :class:`RawFrame`; :func:`read_exif` (exact rationals)
- :class:`RawError` (corrupt, truncated, unsupported, missing metadata)
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from rigs.errors import CalibrateError


class RawError(CalibrateError):
    """A RAW file cannot be used: corrupt, truncated, unsupported, or metadata missing."""


@dataclass(frozen=True)
class RawFrame:
    """One decoded RAW frame.

    Attributes
    ----------
    path : str
    mosaic : (H, W) uint16 — the visible photosites, DN
    cfa : (2, 2) uint8 — colour of the top-left tile, 0 = R, 1 = G, 2 = B
    black : (2, 2) float64 — black level per tile position, DN
    white : float — saturation level, DN
    color_matrix : (3, 3) float64 or None — XYZ (D65) → camera
    color_matrix_source : str
    as_shot_neutral : (3,) float64 or None
    exposure_s : Fraction or None; f_number, iso : float or None
    nd_transmittance, gain : float — from the rig (1 when not given)
    make, model : str; datetime : str or None
    exposure_source : str — where exposure_s came from ("exif", "libraw", "override")
    """

    path: str
    mosaic: np.ndarray
    cfa: np.ndarray
    black: np.ndarray
    white: float
    color_matrix: np.ndarray | None
    color_matrix_source: str
    as_shot_neutral: np.ndarray | None
    exposure_s: Fraction | None
    f_number: float | None
    iso: float | None
    make: str = ""
    model: str = ""
    datetime: str | None = None
    nd_transmittance: float = 1.0
    gain: float = 1.0
    exposure_source: str = "exif"
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def camera(self) -> str:
        """``"Canon EOS 5D Mark II"``, ``"NIKON D700"``: the model, prefixed by the make
        unless the model already names it."""
        return camera_name(self.make, self.model)

    @property
    def shape(self) -> tuple[int, int]:
        return self.mosaic.shape  # type: ignore[return-value]

    @property
    def cfa_name(self) -> str:
        return "".join("RGB"[c] for c in self.cfa.reshape(-1))

    def scale(self) -> float:
        """``t × ISO/100 / N² × T_nd / gain``: HDR value → fraction of full scale."""
        missing = [n for n, v in (("exposure time", self.exposure_s), ("f-number", self.f_number),
                                  ("ISO", self.iso)) if not v]
        if missing:
            raise RawError(f"{self.path}: missing {', '.join(missing)} (not in EXIF; give it "
                           f"explicitly, e.g. --exposure/--f-number/--iso)")
        return (float(self.exposure_s) * float(self.iso) / 100.0
                / (float(self.f_number) ** 2) * self.nd_transmittance / self.gain)

    def with_(self, **kw) -> "RawFrame":
        return replace(self, **kw)


def camera_name(make: str, model: str) -> str:
    """The model, prefixed by the make unless the model already starts with its first word."""
    make, model = (make or "").strip(), (model or "").strip()
    first = make.split()[0].lower() if make else ""
    if not make or model.lower().startswith(first):
        return model or make
    return f"{make} {model}"


def _ratio(v: Any) -> Fraction | None:
    try:
        if hasattr(v, "num") and hasattr(v, "den"):
            if v.den == 0:
                return None
            return Fraction(int(v.num), int(v.den))
        return Fraction(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None


def read_exif(path: str | os.PathLike) -> dict[str, Any]:
    """EXIF and DNG colour tags of a RAW file as exact values.

    Returns a dict with (when present) ``exposure_s`` (Fraction), ``f_number`` (Fraction),
    ``iso`` (int), ``datetime`` (str), ``make``, ``model``, ``color_matrix_1``/``_2`` (9
    Fractions), ``illuminant_1``/``_2`` (int), ``as_shot_neutral`` (3 Fractions),
    ``strips`` [(offset, count), ...] of IFD 0 (for truncation checks). Zero values (e.g.
    Magic Lantern's ExposureTime 0) are treated as absent.
    """
    import logging

    import exifread

    logging.getLogger("exifread").setLevel(logging.CRITICAL)  # it logs parse noise on odd files
    with open(path, "rb") as fh:
        try:
            tags = exifread.process_file(fh, details=False)
        except Exception:  # noqa: BLE001 - exifread raises assorted errors on garbage
            tags = {}
    try:
        return _exif_values(tags)
    except (IndexError, TypeError, ValueError, AttributeError, KeyError, ZeroDivisionError,
            OverflowError) as exc:  # a tag of the wrong type or count (exifread passes them on)
        raise RawError(f"{path}: malformed EXIF/DNG tag ({type(exc).__name__}: {exc})") from None


def _exif_values(tags: dict[str, Any]) -> dict[str, Any]:
    """The values :func:`read_exif` returns, from exifread's tags; a tag without values (count
    0) counts as absent."""
    out: dict[str, Any] = {}

    def first(*names):
        for n in names:
            if n in tags:
                return tags[n]
        return None

    t = first("EXIF ExposureTime", "Image ExposureTime")
    if t is not None and t.values:
        r = _ratio(t.values[0])
        if r:
            out["exposure_s"] = r
    f = first("EXIF FNumber", "Image FNumber")
    if f is not None and f.values:
        r = _ratio(f.values[0])
        if r:
            out["f_number"] = r
    iso = first("EXIF ISOSpeedRatings", "EXIF PhotographicSensitivity", "Image ISOSpeedRatings")
    if iso is not None and iso.values:
        try:
            v = int(iso.values[0])
            if v > 0:
                out["iso"] = v
        except (TypeError, ValueError):
            pass
    d = first("EXIF DateTimeOriginal", "Image DateTimeOriginal", "Image DateTime")
    if d is not None and str(d).strip():
        out["datetime"] = str(d).strip()
    for key, name in (("make", "Image Make"), ("model", "Image Model")):
        if name in tags:
            out[key] = str(tags[name]).strip()
    for key, tag in (("color_matrix_1", "Image Tag 0xC621"), ("color_matrix_2", "Image Tag 0xC622"),
                     ("as_shot_neutral", "Image Tag 0xC628"), ("analog_balance", "Image Tag 0xC627"),
                     ("camera_calibration_1", "Image Tag 0xC623"), ("camera_calibration_2", "Image Tag 0xC624"),
                     ("forward_matrix_1", "Image Tag 0xC714"), ("forward_matrix_2", "Image Tag 0xC715")):
        if tag in tags and tags[tag].values:
            vals = [_ratio(v) for v in tags[tag].values]
            if all(v is not None for v in vals):
                out[key] = vals
    for key, tag in (("illuminant_1", "Image Tag 0xC65A"), ("illuminant_2", "Image Tag 0xC65B")):
        if tag in tags and tags[tag].values:
            out[key] = int(tags[tag].values[0])
    if "Image StripOffsets" in tags and "Image StripByteCounts" in tags:
        out["strips"] = list(zip([int(v) for v in tags["Image StripOffsets"].values],
                                 [int(v) for v in tags["Image StripByteCounts"].values]))
    layout = _dng_layout({v.tag: v.values for k, v in tags.items()
                          if k.startswith("Image ") and hasattr(v, "tag")})
    if layout is not None:
        out["dng_raw"] = layout
    return out


#: IFD-0 tags that change what LibRaw makes of the strips (LinearizationTable, BlackLevelDeltaH/V,
#: DefaultCropOrigin/Size, ActiveArea, MaskedAreas, OpcodeList1/2/3), or say that the raw data
#: may be elsewhere (SubIFDs) or tiled: a file with any of them is always decoded by LibRaw
_DNG_SLOW_TAGS = (0xC618, 0xC61B, 0xC61C, 0xC61F, 0xC620, 0xC68D, 0xC68E, 0xC740, 0xC741, 0xC74E,
                  0x014A, 0x0142, 0x0144)


def _dng_layout(ifd0: dict[int, Any]) -> dict[str, Any] | None:
    """The plain DNG layout :func:`read_raw` reads without LibRaw, or None.

    IFD 0 must hold the full-resolution mosaic itself (NewSubFileType 0, Photometric CFA,
    one uncompressed 16-bit sample per photosite in contiguous strips, a 2×2 CFA of R, G, B
    planes in rectangular layout), with integer black levels (one, or one per CFA position),
    one white level, and none of :data:`_DNG_SLOW_TAGS`. What :func:`sim.dng.write_dng` and
    uncompressed in-camera DNGs write.
    """
    def vals(code: int, default: Any = None) -> Any:
        v = ifd0.get(code)
        return default if v is None else (list(v) if isinstance(v, (list, tuple)) else [v])

    try:
        if any(c in ifd0 for c in _DNG_SLOW_TAGS) or 0xC612 not in ifd0:  # DNGVersion
            return None
        if vals(0x00FE, [0]) != [0] or vals(0x0106) != [32803] or vals(0x0103) != [1] \
                or vals(0x0102) != [16] or vals(0x0115, [1]) != [1] or vals(0x011C, [1]) != [1]:
            return None
        w, h = int(vals(0x0100)[0]), int(vals(0x0101)[0])
        offs, cnts = [int(v) for v in vals(0x0111, [])], [int(v) for v in vals(0x0117, [])]
        if not offs or len(offs) != len(cnts) or sum(cnts) != w * h * 2 or w < 2 or h < 2 \
                or any(offs[i] + cnts[i] != offs[i + 1] for i in range(len(offs) - 1)):
            return None
        if vals(0x828D) != [2, 2] or vals(0xC617, [1]) != [1]:
            return None
        plane = [int(v) for v in vals(0xC616, [0, 1, 2])]
        pattern = [int(v) for v in vals(0x828E, [])]
        if sorted(plane) != [0, 1, 2] or len(pattern) != 4 or not all(0 <= v < 3 for v in pattern):
            return None
        cfa = [plane[v] for v in pattern]
        rep = [int(v) for v in vals(0xC619, [1, 1])]
        black = [_ratio(v) for v in vals(0xC61A, [0])]
        if rep not in ([1, 1], [2, 2]) or len(black) != rep[0] * rep[1] \
                or any(b is None or b.denominator != 1 for b in black):
            return None
        white = vals(0xC61D)
        if white is None or len(white) != 1 or _ratio(white[0]) is None:
            return None
        return {"width": w, "height": h, "offset": offs[0], "cfa": cfa,
                "black": [float(b) for b in black] * (4 // len(black)), "white": float(_ratio(white[0]))}
    except (TypeError, ValueError, IndexError, AttributeError, ZeroDivisionError):
        return None


# Plausible values: anything outside is a damaged tag (ExposureTime 1/4294967295 would make
# the frame's values ~10^11 in the merge), never a photograph
EXPOSURE_RANGE_S = (Fraction(1, 1_000_000), Fraction(86_400))  # 1 µs … one day
F_NUMBER_RANGE = (0.5, 1024.0)
ISO_RANGE = (1.0, 10_000_000.0)


def _check_plausible(p: Path, t: Fraction | None, fnum: float | None, iso: float | None,
                     src: str) -> None:
    """RawError for an exposure time, f-number or ISO no camera takes a picture with."""
    from rigs.exposure import format_exposure

    lo, hi = EXPOSURE_RANGE_S
    if t is not None and not lo <= t <= hi:
        raise RawError(f"{p}: exposure time {format_exposure(t)} s ({src}) is outside "
                       f"{format_exposure(lo)}…{format_exposure(hi)} s: a damaged tag, frame refused")
    if fnum is not None and not F_NUMBER_RANGE[0] <= fnum <= F_NUMBER_RANGE[1]:
        raise RawError(f"{p}: f-number {fnum:g} is outside {F_NUMBER_RANGE[0]:g}…{F_NUMBER_RANGE[1]:g}: "
                       f"a damaged tag, frame refused")
    if iso is not None and not ISO_RANGE[0] <= iso <= ISO_RANGE[1]:
        raise RawError(f"{p}: ISO {iso:g} is outside {ISO_RANGE[0]:g}…{ISO_RANGE[1]:g}: "
                       f"a damaged tag, frame refused")


def _check_strips(path: Path, exif: dict) -> None:
    size = path.stat().st_size
    for off, cnt in exif.get("strips", []):
        if off + cnt > size:
            raise RawError(f"{path}: truncated RAW (image data ends at byte {off + cnt}, "
                           f"file has {size})")


def _dng_matrix(exif: dict) -> tuple[np.ndarray, str] | None:
    """The DNG chapter-6 matrix (calibrate.color.dng_color_matrix) when the file has more than
    one D65 ColorMatrix alone: two illuminants, ForwardMatrix, AnalogBalance or CameraCalibration
    (a D65-only ColorMatrix1 is used as it is, exactly as before)."""
    from calibrate.color import dng_color_matrix

    def m(key, n=9):
        v = exif.get(key)
        return np.array([float(x) for x in v]) if v is not None and len(v) == n else None

    cm1, cm2 = m("color_matrix_1"), m("color_matrix_2")
    extra = {k: m(k, 3 if k == "analog_balance" else 9) for k in (
        "analog_balance", "camera_calibration_1", "camera_calibration_2", "forward_matrix_1", "forward_matrix_2")}
    if cm1 is None or (cm2 is None and not any(v is not None for v in extra.values())):
        return None
    neutral = m("as_shot_neutral", 3)
    try:
        cm, info = dng_color_matrix(cm1, exif.get("illuminant_1"), cm2, exif.get("illuminant_2"),
                                    as_shot_neutral=neutral, **extra)
    except (ValueError, np.linalg.LinAlgError, CalibrateError):
        return None
    ill = exif.get("illuminant_1", "unstated")
    parts = ["ColorMatrix1/2 interpolated" if cm2 is not None else
             "ColorMatrix1" + ("" if ill == 21 else f" (illuminant {ill}, not D65)")]
    if info["cct_k"]:
        parts.append(f"at {info['cct_k']:.0f} K (weight {info['weight_1']:.3f} on matrix 1)")
    if extra["forward_matrix_1"] is not None and neutral is not None:
        parts.append("ForwardMatrix, adapted back from D50")
    parts += [n for n, k in (("AnalogBalance", "analog_balance"), ("CameraCalibration", "camera_calibration_1"))
              if extra[k] is not None]
    return cm, "DNG chapter 6: " + ", ".join(parts)


def _pick_color_matrix(exif: dict, libraw_matrix: np.ndarray) -> tuple[np.ndarray | None, str]:
    dng = _dng_matrix(exif)
    if dng is not None:
        return dng
    for i in (1, 2):
        cm = exif.get(f"color_matrix_{i}")
        if cm is not None and len(cm) == 9 and exif.get(f"illuminant_{i}") == 21:
            return np.array([float(v) for v in cm]).reshape(3, 3), f"DNG ColorMatrix{i} (D65)"
    lm = np.asarray(libraw_matrix, np.float64)[:3, :3]
    if np.any(lm != 0):
        return lm, "LibRaw built-in table (Adobe D65)"
    for i in (2, 1):  # a DNG matrix of another or unstated illuminant: better than nothing
        cm = exif.get(f"color_matrix_{i}")
        if cm is not None and len(cm) == 9:
            return (np.array([float(v) for v in cm]).reshape(3, 3),
                    f"DNG ColorMatrix{i} (illuminant {exif.get(f'illuminant_{i}', 'unstated')}, not D65)")
    return None, "none"


def _libraw_decode(p: Path, into: np.ndarray | None, check: np.ndarray | None = None) -> tuple:
    """Mosaic, CFA, black (2, 2), white, LibRaw's colour matrix, camera WB and ``other``
    (shutter, aperture, ISO) of one RAW file, decoded by LibRaw (any format it reads).

    With ``check``, the mosaic is only compared with it: the first element is then True
    when LibRaw's equals ``check``, else False (nothing is copied).
    """
    import rawpy

    try:
        with rawpy.imread(str(p)) as raw:
            if raw.raw_type != rawpy.RawType.Flat or raw.num_colors < 3:
                raise RawError(f"{p}: not a Bayer RAW (LibRaw raw_type {raw.raw_type.name})")
            try:
                pattern = raw.raw_pattern
            except NotImplementedError as exc:  # rawpy: a LibRaw 'filters' code it has no table for
                raise RawError(f"{p}: unsupported CFA layout (LibRaw {exc}): only 2×2 Bayer RGB "
                               f"sensors are merged") from None
            if pattern is None:
                raise RawError(f"{p}: no colour filter array (LibRaw filters 0): only 2×2 Bayer RGB "
                               f"sensors are merged")
            pattern = np.asarray(pattern)
            if pattern.shape != (2, 2):
                raise RawError(f"{p}: CFA pattern {'×'.join(map(str, pattern.shape))} (e.g. X-Trans 6×6, Leaf 16×16, "
                               f"or a 4×4 repeat) is not supported, only 2×2 Bayer")
            desc = raw.color_desc.decode("ascii", "replace")
            vis = raw.raw_image_visible
            # the colour index of the visible area's top-left tile: raw_colors_visible[:2, :2]
            # without computing it for every photosite (raw_color takes full-raw coordinates)
            sz = raw.sizes
            colors_idx = np.array([[raw.raw_color(y + sz.top_margin, x + sz.left_margin) for x in (0, 1)]
                                   for y in (0, 1)])
            if check is not None:  # compared where it lies, not copied
                mosaic = vis if np.array_equal(vis, check) else None
            elif into is not None:
                _check_into(p, into, vis.shape)
                np.copyto(into, vis, casting="unsafe")
                mosaic = into
            else:
                mosaic = np.array(vis, dtype=np.uint16, copy=True)
            bl_by_color = list(raw.black_level_per_channel)
            white = float(raw.white_level)
            libraw_cm = np.asarray(raw.rgb_xyz_matrix)
            cam_wb = np.asarray(raw.camera_whitebalance, np.float64)
            other = raw.other
    except RawError:
        raise
    except rawpy.LibRawFileUnsupportedError:
        raise RawError(f"{p}: not a RAW file LibRaw can decode (corrupt, truncated or "
                       f"unsupported format)") from None
    except (rawpy.LibRawError, OSError, ValueError, IndexError, TypeError, AttributeError,
            RuntimeError) as exc:  # LibRaw / rawpy on a damaged file: never a traceback
        name = type(exc).__name__
        raise RawError(f"{p}: corrupt or truncated RAW ({name}: {exc})") from None
    if check is not None:
        mosaic = check if mosaic is not None else np.zeros((0, 0), np.uint16)
    if mosaic.ndim != 2 or mosaic.size == 0 or mosaic.shape[0] < 2 or mosaic.shape[1] < 2 \
            or colors_idx.shape != (2, 2):
        if check is not None:
            return (False,) + (None,) * 6
        raise RawError(f"{p}: empty image")
    letters = [desc[i] if 0 <= i < len(desc) else "?" for i in colors_idx.reshape(-1)]
    if any(c not in "RGB" for c in letters):
        raise RawError(f"{p}: CFA colours {''.join(letters)} ({desc}) are not Bayer RGB")
    cfa = np.array(["RGB".index(c) for c in letters], np.uint8).reshape(2, 2)
    if any(not 0 <= i < len(bl_by_color) for i in colors_idx.reshape(-1)):
        raise RawError(f"{p}: black levels for {len(bl_by_color)} colours, the CFA uses more")
    black = np.array([float(bl_by_color[i]) for i in colors_idx.reshape(-1)]).reshape(2, 2)
    if not white > black.max():
        raise RawError(f"{p}: white level {white} is not above black {black.max()}")
    return (True if check is not None else mosaic), cfa, black, white, libraw_cm, cam_wb, other


def _check_into(p: Path, into: np.ndarray, shape: tuple) -> None:
    if into.shape != tuple(shape):
        raise RawError(f"mixed image sizes in one bracket: {p} is {shape[1]}×{shape[0]}, the "
                       f"other frames are {into.shape[1]}×{into.shape[0]}")


#: (make, model, width, height, byte order, CFA) → whether the direct DNG read reproduced LibRaw's
#: decode of the first such file this process read (checked once per camera and layout)
_DNG_VERIFIED: dict[tuple, bool] = {}


def _fast_dng(p: Path, exif: dict, *, into: np.ndarray | None, mmap: bool, color_matrix,
              exposure_given: tuple[bool, bool, bool]) -> tuple | None:
    """The mosaic and levels of a plain uncompressed DNG (:func:`_dng_layout`) read straight
    from the file's strips — a read-only memory map when ``mmap`` (no copy, no decode: the
    merge reads the page cache), else copied once — or None when LibRaw must decode it.

    Everything else LibRaw would contribute must be unused: the colour matrix comes from the
    DNG tags (or an override), the white balance from AsShotNeutral, exposure time, f-number
    and ISO from EXIF (or overrides). The first file of each camera and layout is decoded by
    LibRaw as well and must agree exactly (mosaic, CFA, black, white), else LibRaw decodes
    every such file of this process.
    """
    import mmap as _mmap

    lay = exif.get("dng_raw")
    if lay is None:
        return None
    if color_matrix is None:
        src = _pick_color_matrix(exif, np.zeros((3, 3)))[1]
        if not src.startswith("DNG") or "not D65" in src:  # LibRaw's own table might win
            return None
    n = exif.get("as_shot_neutral")
    if n is None or len(n) != 3 or not all(float(v) > 0 for v in n):
        return None
    if not all(g or k in exif for g, k in zip(exposure_given, ("exposure_s", "f_number", "iso"))):
        return None
    w, h = lay["width"], lay["height"]
    try:
        with open(p, "rb") as fh:
            order = fh.read(2)
            if order not in (b"II", b"MM"):
                return None
            mm = _mmap.mmap(fh.fileno(), 0, access=_mmap.ACCESS_READ)
        view = np.frombuffer(mm, dtype="<u2" if order == b"II" else ">u2", count=w * h,
                             offset=lay["offset"]).reshape(h, w)
    except (OSError, ValueError):
        return None
    cfa = np.array(lay["cfa"], np.uint8).reshape(2, 2)
    black = np.array(lay["black"], np.float64).reshape(2, 2)
    white = float(lay["white"])
    if not white > black.max():
        return None
    key = (exif.get("make", ""), exif.get("model", ""), w, h, order, tuple(lay["cfa"]))
    ok = _DNG_VERIFIED.get(key)
    if ok is None:
        try:
            ref = _libraw_decode(p, None, check=view)
        except RawError:
            ok = False
        else:
            ok = bool(ref[0] is True and np.array_equal(ref[1], cfa)
                      and np.array_equal(ref[2], black) and ref[3] == white)
        _DNG_VERIFIED[key] = ok
    if not ok:
        return None
    if into is not None:
        _check_into(p, into, view.shape)
        np.copyto(into, view, casting="unsafe")
        mosaic = into
    elif mmap and view.dtype.byteorder in ("=", "<") and np.little_endian:
        mosaic = view
    else:
        mosaic = np.array(view, dtype=np.uint16)
    return mosaic, cfa, black, white


def read_raw(path: str | os.PathLike, *, exposure_s=None, f_number: float | None = None,
             iso: float | None = None, nd_transmittance: float = 1.0, gain: float = 1.0,
             color_matrix=None, into: np.ndarray | None = None, mmap: bool = False) -> RawFrame:
    """Decode one RAW file (any format LibRaw reads).

    Parameters
    ----------
    path : path-like
    exposure_s, f_number, iso : optional overrides (session manifest or user); an override
        wins over the file.
    nd_transmittance : float in (0, 1]
        The ND filter in front of the lens for this frame (rig); 1 = none.
    gain : float
        The rig's camera gain (docs/conventions.md, "HDR images").
    color_matrix : (3, 3), optional
        XYZ (D65) → camera, overriding the file's.
    into : (H, W) uint16 array, optional
        Copy the mosaic into this buffer (e.g. one slice of a preallocated bracket stack)
        instead of a new array; its shape must match the visible image.
    mmap : bool
        Where the file is a plain uncompressed DNG (:func:`_dng_layout`: what the sim and
        uncompressed in-camera DNGs write), return the mosaic as a read-only memory map of the
        file's strips instead of a copy (the HDR merge reads it straight from the page cache).
        Either way such files are read without LibRaw's decode, once checked against it.

    Raises
    ------
    RawError
        Missing, unreadable, unsupported, corrupt or truncated file; not a 2×2 Bayer RGB
        sensor; bad override values.
    """
    p = Path(path)
    if not p.is_file():
        raise RawError(f"{p}: no such RAW file")
    if not 0 < nd_transmittance <= 1:
        raise RawError(f"{p}: ND transmittance must be in (0, 1], got {nd_transmittance}")
    if not gain > 0:
        raise RawError(f"{p}: camera gain must be > 0, got {gain}")
    exif = read_exif(p)
    _check_strips(p, exif)
    fast = _fast_dng(p, exif, into=into, mmap=mmap, color_matrix=color_matrix,
                     exposure_given=(exposure_s is not None, f_number is not None, iso is not None))
    if fast is not None:
        mosaic, cfa, black, white = fast
        libraw_cm, cam_wb, other = np.zeros((3, 3)), np.zeros(4), None
    else:
        mosaic, cfa, black, white, libraw_cm, cam_wb, other = _libraw_decode(p, into)
    if color_matrix is not None:
        cm, cm_src = np.asarray(color_matrix, np.float64).reshape(3, 3), "override"
    else:
        cm, cm_src = _pick_color_matrix(exif, libraw_cm)
    neutral = None
    if "as_shot_neutral" in exif and len(exif["as_shot_neutral"]) == 3:
        n = np.array([float(v) for v in exif["as_shot_neutral"]])
        if np.all(n > 0):
            neutral = n / n[1]
    if neutral is None and np.all(cam_wb[:3] > 0):
        neutral = (1.0 / cam_wb[:3]) / (1.0 / cam_wb[1])
    notes: list[str] = []
    if "not D65" in cm_src:
        notes.append(f"{p.name}: warning: the only colour matrix is not for D65 ({cm_src}): colours are "
                     f"approximate (calibrate them with a ColorChecker: `unlight calibrate colour`)")
    src = "exif"
    t = exif.get("exposure_s")
    if t is None and getattr(other, "shutter_speed", 0) and other.shutter_speed > 0 \
            and abs(other.shutter_speed - 1.0) > 1e-9:  # LibRaw reports 1.0 when unknown
        t = Fraction(float(other.shutter_speed)).limit_denominator(100000)
        src = "libraw"
        notes.append("exposure time from LibRaw (float), not an EXIF rational")
    n_ = exif.get("f_number")
    fnum = float(n_) if n_ else (float(other.aperture) if getattr(other, "aperture", 0) and
                                 abs(other.aperture - 1.0) > 1e-9 else None)
    iso_ = exif.get("iso") or (float(other.iso_speed) if getattr(other, "iso_speed", 0) else None)
    if exposure_s is not None:
        try:
            from rigs.exposure import parse_exposure

            t = parse_exposure(exposure_s)
        except ValueError as exc:
            raise RawError(f"{p}: exposure override: {exc}") from None
        src = "override"
    if f_number is not None:
        fnum = float(f_number)
    if iso is not None:
        iso_ = float(iso)
    _check_plausible(p, t, fnum, iso_, src)
    return RawFrame(path=str(p), mosaic=mosaic, cfa=cfa, black=black, white=white,
                    color_matrix=cm, color_matrix_source=cm_src, as_shot_neutral=neutral,
                    exposure_s=t, f_number=fnum, iso=float(iso_) if iso_ else None,
                    make=exif.get("make", ""), model=exif.get("model", ""),
                    datetime=exif.get("datetime"), nd_transmittance=float(nd_transmittance),
                    gain=float(gain), exposure_source=src, notes=tuple(notes))
