"""A minimal, real DNG 1.4 writer (uncompressed 16-bit Bayer CFA in IFD 0).

The file is little-endian TIFF/EP: IFD 0 holds the raw mosaic itself (NewSubFileType 0,
Photometric 32803 = CFA, one sample of 16 bits per photosite, uncompressed strips), the DNG
tags LibRaw needs to decode levels and colour (DNGVersion 1.4, UniqueCameraModel,
CFARepeatPatternDim / CFAPattern, CFAPlaneColor, CFALayout, BlackLevelRepeatDim 2×2 with one
BlackLevel per CFA position, WhiteLevel, ColorMatrix1 (SRATIONAL, XYZ → camera),
CalibrationIlluminant1 = 21 (D65), AsShotNeutral), and an EXIF IFD with ExposureTime (the
exact RATIONAL, never rounded), FNumber, ISOSpeedRatings, ExifVersion and DateTimeOriginal.

Why not tifffile: tifffile writes an image plus ``extratags`` into one IFD, but it cannot
write a linked EXIF sub-IFD (tag 34665 must hold the *offset* of another IFD it does not
lay out), and it would choose its own strip layout and tags (e.g. Software, resolution)
which makes byte-for-byte reproducibility depend on its version. The TIFF layout is small
enough to write exactly: header, IFD 0 (+ its out-of-line values), EXIF IFD (+ values), strips.

Public objects
--------------
- :func:`write_dng` → bytes; :func:`save_dng` (atomic file write)

References
----------
- Adobe, *Digital Negative (DNG) Specification* 1.4.0.0, June 2012.
- Adobe, *TIFF Revision 6.0*, 1992; CIPA DC-008 (Exif 2.3) for the EXIF IFD.
"""

from __future__ import annotations

import datetime as _dt
import os
import struct
from fractions import Fraction

import numpy as np

from rigs.atomic import atomic_write_bytes
from rigs.errors import SimError

BYTE, ASCII, SHORT, LONG, RATIONAL, UNDEFINED, SRATIONAL = 1, 2, 3, 4, 5, 7, 10
_SIZE = {BYTE: 1, ASCII: 1, SHORT: 2, LONG: 4, RATIONAL: 8, UNDEFINED: 1, SRATIONAL: 8}
_CFA = {"RGGB": (0, 1, 1, 2), "BGGR": (2, 1, 1, 0), "GRBG": (1, 0, 2, 1), "GBRG": (1, 2, 0, 1)}
_STRIP_BYTES = 1 << 18  # ~256 KiB strips


class DngError(SimError):
    """A DNG cannot be written from what was given."""


def _rational(value, *, signed: bool = False, max_den: int = 1_000_000) -> tuple[int, int]:
    f = Fraction(value) if isinstance(value, (int, Fraction)) else Fraction(str(float(value)))
    if f.denominator > max_den or abs(f.numerator) > 2 ** 31 - 1:
        f = f.limit_denominator(max_den)
    n, d = f.numerator, f.denominator
    lim = 2 ** 31 - 1 if signed else 2 ** 32 - 1
    if abs(n) > lim or d > lim or (not signed and n < 0):
        raise DngError(f"value {value!r} does not fit a {'S' if signed else ''}RATIONAL")
    return n, d


def _encode(typ: int, values) -> bytes:
    if typ in (ASCII,):
        return values.encode("ascii", "replace") + b"\x00"
    if typ in (BYTE, UNDEFINED):
        return bytes(values)
    if typ == SHORT:
        return struct.pack(f"<{len(values)}H", *values)
    if typ == LONG:
        return struct.pack(f"<{len(values)}I", *values)
    if typ == RATIONAL:
        return b"".join(struct.pack("<II", *_rational(v)) for v in values)
    if typ == SRATIONAL:
        return b"".join(struct.pack("<ii", *_rational(v, signed=True)) for v in values)
    raise DngError(f"unsupported TIFF type {typ}")


def _ifd(entries: list[tuple[int, int, object]], offset: int, next_ifd: int = 0) -> bytes:
    """Serialise one IFD placed at ``offset``; out-of-line values follow it directly."""
    entries = sorted(entries, key=lambda e: e[0])
    n = len(entries)
    head = struct.pack("<H", n)
    data_off = offset + 2 + 12 * n + 4
    body = b""
    extra = b""
    for tag, typ, values in entries:
        raw = _encode(typ, values)
        count = len(raw) // _SIZE[typ]
        if len(raw) <= 4:
            field = raw.ljust(4, b"\x00")
        else:
            if (data_off + len(extra)) % 2:
                extra += b"\x00"  # TIFF: values start on a word boundary
            field = struct.pack("<I", data_off + len(extra))
            extra += raw
        body += struct.pack("<HHI", tag, typ, count) + field
    return head + body + struct.pack("<I", next_ifd) + extra


def write_dng(mosaic: np.ndarray, *, make: str, model: str, cfa: str,
              black_level, white_level: int, color_matrix, as_shot_neutral,
              exposure_s, f_number: float, iso: int,
              datetime: _dt.datetime | None = None, unique_camera_model: str | None = None,
              description: str | None = None, software: str = "unlight sim",
              color_matrix_2=None, calibration_illuminant_1: int = 21,
              calibration_illuminant_2: int = 21) -> bytes:
    """Encode a Bayer mosaic and its metadata as the bytes of a DNG file.

    Parameters
    ----------
    mosaic : (H, W) uint16
        Raw photosite values (DN, black offset included).
    make, model : str
        EXIF Make / Model; ``unique_camera_model`` defaults to ``"<make> <model>"``.
    cfa : {"RGGB", "BGGR", "GRBG", "GBRG"}
    black_level : int or 4 ints (per CFA tile position, row-major)
    white_level : int
    color_matrix : (3, 3)
        ColorMatrix1, XYZ (D65) → camera; stored as SRATIONAL /10000 when exact, else /10⁶.
    as_shot_neutral : (3,)
        AsShotNeutral (camera neutral).
    exposure_s : Fraction
        Stored exactly as a RATIONAL (``1/8000`` stays 1/8000).
    f_number : float, iso : int
    datetime : datetime, optional
        DateTimeOriginal (and DateTime); a fixed date when None (reproducible bytes).
    description : str, optional
        ImageDescription.
    color_matrix_2, calibration_illuminant_1, calibration_illuminant_2 : optional
        A second ColorMatrix (dual-illuminant DNG, e.g. ColorMatrix1 for Standard A = 17 and
        ColorMatrix2 for D65 = 21); ``calibration_illuminant_1`` is ColorMatrix1's (default D65).

    Returns
    -------
    bytes
    """
    a = np.asarray(mosaic)
    if a.ndim != 2 or a.dtype != np.uint16:
        raise DngError(f"mosaic: expected (H, W) uint16, got {a.shape} {a.dtype}")
    if cfa not in _CFA:
        raise DngError(f"cfa: expected one of {', '.join(_CFA)}, got {cfa!r}")
    h, w = a.shape
    bl = (int(black_level),) * 4 if np.ndim(black_level) == 0 else tuple(int(x) for x in black_level)
    if len(bl) != 4:
        raise DngError(f"black_level: expected 1 or 4 values, got {len(bl)}")
    cm = np.asarray(color_matrix, np.float64).reshape(-1)
    if cm.size != 9:
        raise DngError(f"color_matrix: expected 9 values, got {cm.size}")
    t = Fraction(exposure_s)
    if t <= 0:
        raise DngError(f"exposure_s must be > 0, got {exposure_s!r}")
    dt = datetime or _dt.datetime(2004, 8, 1, 12, 0, 0)
    stamp = dt.strftime("%Y:%m:%d %H:%M:%S")
    ucm = unique_camera_model or (model if model.startswith(make) else f"{make} {model}")

    def cm_value(v: float):
        f4 = Fraction(round(v * 10000), 10000)
        return f4 if abs(float(f4) - v) < 1e-12 else Fraction(round(v * 1_000_000), 1_000_000)

    rows_per_strip = max(1, min(h, _STRIP_BYTES // (2 * w)))
    n_strips = -(-h // rows_per_strip)
    strip_counts = [2 * w * min(rows_per_strip, h - i * rows_per_strip) for i in range(n_strips)]

    exif_entries = [
        (33434, RATIONAL, [t]),                       # ExposureTime (exact)
        (33437, RATIONAL, [f_number]),                # FNumber
        (34855, SHORT, [min(int(iso), 65535)]),       # ISOSpeedRatings
        (36864, UNDEFINED, b"0230"),                  # ExifVersion
        (36867, ASCII, stamp),                        # DateTimeOriginal
    ]

    def ifd0_entries(strip_offsets: list[int], exif_offset: int):
        e = [
            (254, LONG, [0]),                         # NewSubFileType: main image
            (256, LONG, [w]), (257, LONG, [h]),
            (258, SHORT, [16]), (259, SHORT, [1]),    # 16 bits, uncompressed
            (262, SHORT, [32803]),                    # Photometric: CFA
            (271, ASCII, make), (272, ASCII, model),
            (273, LONG, strip_offsets), (274, SHORT, [1]),
            (277, SHORT, [1]), (278, LONG, [rows_per_strip]), (279, LONG, strip_counts),
            (284, SHORT, [1]), (305, ASCII, software), (306, ASCII, stamp),
            (33421, SHORT, [2, 2]),                   # CFARepeatPatternDim
            (33422, BYTE, list(_CFA[cfa])),           # CFAPattern
            (34665, LONG, [exif_offset]),             # Exif IFD
            (50706, BYTE, [1, 4, 0, 0]),              # DNGVersion 1.4
            (50707, BYTE, [1, 1, 0, 0]),              # DNGBackwardVersion
            (50708, ASCII, ucm),                      # UniqueCameraModel
            (50710, BYTE, [0, 1, 2]),                 # CFAPlaneColor
            (50711, SHORT, [1]),                      # CFALayout: rectangular
            (50713, SHORT, [2, 2]),                   # BlackLevelRepeatDim
            (50714, LONG, list(bl)),                  # BlackLevel per CFA position
            (50717, LONG, [int(white_level)]),        # WhiteLevel
            (50721, SRATIONAL, [cm_value(float(v)) for v in cm]),   # ColorMatrix1
            (50728, RATIONAL, [float(v) for v in np.asarray(as_shot_neutral, np.float64)]),
            (50778, SHORT, [int(calibration_illuminant_1)]),  # CalibrationIlluminant1 (21: D65)
        ]
        if color_matrix_2 is not None:
            e += [(50722, SRATIONAL, [cm_value(float(v)) for v in np.asarray(color_matrix_2, np.float64).reshape(9)]),
                  (50779, SHORT, [int(calibration_illuminant_2)])]  # ColorMatrix2, CalibrationIlluminant2
        if description:
            e.append((270, ASCII, description))
        return e

    # two passes: lay out with dummy offsets to learn the sizes, then with the real ones
    dummy_strips = [0] * n_strips
    ifd0_len = len(_ifd(ifd0_entries(dummy_strips, 0), 8))
    exif_off = 8 + ifd0_len + (8 + ifd0_len) % 2
    exif = _ifd(exif_entries, exif_off)
    data_off = exif_off + len(exif)
    data_off += (-data_off) % 16
    offsets = [data_off + sum(strip_counts[:i]) for i in range(n_strips)]
    ifd0 = _ifd(ifd0_entries(offsets, exif_off), 8)
    assert len(ifd0) == ifd0_len
    out = bytearray(b"II*\x00" + struct.pack("<I", 8))
    out += ifd0
    out += b"\x00" * (exif_off - len(out))
    out += exif
    out += b"\x00" * (data_off - len(out))
    out += np.ascontiguousarray(a, dtype="<u2").tobytes()
    return bytes(out)


def save_dng(path: str | os.PathLike, mosaic: np.ndarray, **metadata) -> None:
    """:func:`write_dng` to a file, atomically (temp + fsync + rename)."""
    atomic_write_bytes(path, write_dng(mosaic, **metadata))
