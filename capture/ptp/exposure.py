"""Exposure values on the wire: the standard third-stop scales, PTP's units, and snapping a
request to what a camera's DevicePropDesc allows.

- ExposureTime 0x500D: UINT32 in units of 1/10000 s (PIMA 15740 13.2.13). Fast speeds are
  not representable (1/8000 s = 1.25 units), so values decode to the *nominal* speed they
  stand for (:func:`nominal_exposure`), the one the camera writes into EXIF.
- FNumber 0x5007: UINT16, f-number × 100. ExposureIndex 0x500F: UINT16 ISO.
- Nikon 0xD100: UINT32 ``numerator << 16 | denominator`` seconds (exact).
- Canon EOS D102/D101/D103: APEX-like codes, 8 per stop, thirds at +3 and +5
  (libgphoto2 ``camlibs/ptp2/config.c`` tables).

Objects
-------
SHUTTER_SPEEDS, F_NUMBERS, ISOS            nominal third-stop scales
nominal_exposure, exposure_to_units, units_to_exposure
nikon_encode_exposure, nikon_decode_exposure
canon_shutter_code/canon_shutter_from_code, canon_aperture_*, canon_iso_*
snap(desc_or_values, target, key)          nearest allowed value (log distance)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Callable, Iterable, Union

from capture.errors import PtpLocalError, PtpProtocolError
from capture.ptp.codec import FORM_ENUM, FORM_RANGE, DevicePropDesc

F = Fraction
_SLOW = [F(30), F(25), F(20), F(15), F(13), F(10), F(8), F(6), F(5), F(4), F(16, 5), F(5, 2), F(2),
         F(8, 5), F(13, 10), F(1), F(4, 5), F(3, 5), F(1, 2), F(2, 5), F(3, 10)]
_FAST_DEN = [4, 5, 6, 8, 10, 13, 15, 20, 25, 30, 40, 50, 60, 80, 100, 125, 160, 200, 250, 320,
             400, 500, 640, 800, 1000, 1250, 1600, 2000, 2500, 3200, 4000, 5000, 6400, 8000]
#: nominal third-stop shutter speeds, slow → fast (30 s … 1/8000 s)
SHUTTER_SPEEDS: tuple[Fraction, ...] = tuple(_SLOW + [F(1, d) for d in _FAST_DEN])
#: nominal third-stop f-numbers f/1.0 … f/32
F_NUMBERS: tuple[float, ...] = (1.0, 1.1, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2, 2.5, 2.8, 3.2, 3.5, 4.0,
                                4.5, 5.0, 5.6, 6.3, 7.1, 8.0, 9.0, 10.0, 11.0, 13.0, 14.0, 16.0,
                                18.0, 20.0, 22.0, 25.0, 29.0, 32.0)
#: nominal third-stop ISOs 100 … 25600
ISOS: tuple[int, ...] = (100, 125, 160, 200, 250, 320, 400, 500, 640, 800, 1000, 1250, 1600, 2000,
                         2500, 3200, 4000, 5000, 6400, 8000, 10000, 12800, 16000, 20000, 25600)
_THIRDS = (0, 3, 5)


#: an exposure time as callers give it (seconds)
Seconds = Union[Fraction, float, int, str]


def nominal_exposure(seconds: Seconds) -> Fraction:
    """The nominal speed within 1/6 stop of ``seconds`` (else the exact value as a Fraction)."""
    t = float(seconds)
    if t <= 0:
        raise PtpProtocolError(f"exposure time {seconds!r} is not positive")
    best = min(SHUTTER_SPEEDS, key=lambda s: abs(math.log2(float(s) / t)))
    if abs(math.log2(float(best) / t)) <= 1 / 6 + 1e-9:
        return best
    return Fraction(seconds).limit_denominator(100000)


def exposure_to_units(t: Fraction) -> int:
    """Seconds → PTP ExposureTime units (1/10000 s), at least 1."""
    return max(1, round(Fraction(t) * 10000))


def units_to_exposure(units: int) -> Fraction:
    """PTP ExposureTime units → the nominal speed they stand for."""
    if units <= 0 or units == 0xFFFFFFFF:
        raise PtpProtocolError(f"ExposureTime value {units} is not a timed exposure (bulb/auto)")
    return nominal_exposure(Fraction(units, 10000))


def nikon_encode_exposure(t: Fraction) -> int:
    t = Fraction(t)
    if t.numerator > 0xFFFF or t.denominator > 0xFFFF:
        t = t.limit_denominator(0xFFFF)
    return (t.numerator << 16) | t.denominator


def nikon_decode_exposure(v: int) -> Fraction:
    num, den = v >> 16, v & 0xFFFF
    if not num or not den:
        raise PtpProtocolError(f"Nikon ExposureTime 0x{v:08X} is not a timed exposure")
    return Fraction(num, den)


def _code(index: int, base: int) -> int:
    return base + 8 * (index // 3) + _THIRDS[index % 3]


#: Canon EOS ShutterSpeed code ↔ nominal seconds (0x10 = 30 s, 0x38 = 1 s, 0xA0 = 1/8000)
CANON_SHUTTER = {_code(i, 0x10): s for i, s in enumerate(SHUTTER_SPEEDS)}
#: Canon EOS Aperture code ↔ f-number (0x08 = f/1.0, 0x20 = f/2.8, 0x58 = f/32)
CANON_APERTURE = {_code(i, 0x08): n for i, n in enumerate(F_NUMBERS)}
#: Canon EOS ISOSpeed code ↔ ISO (0x48 = 100, 0x70 = 3200)
CANON_ISO = {_code(i, 0x48): n for i, n in enumerate(ISOS)}


def _unknown(code: int, what: str) -> PtpProtocolError:
    return PtpProtocolError(f"Canon {what} code 0x{code:X} is not a known value")


def canon_shutter_from_code(code: int) -> Fraction:
    if code not in CANON_SHUTTER:
        raise _unknown(code, "ShutterSpeed")
    return CANON_SHUTTER[code]


def canon_aperture_from_code(code: int) -> float:
    if code not in CANON_APERTURE:
        raise _unknown(code, "Aperture")
    return CANON_APERTURE[code]


def canon_iso_from_code(code: int) -> int:
    if code not in CANON_ISO:
        raise _unknown(code, "ISOSpeed")
    return CANON_ISO[code]


def _same(v: Any) -> Any:
    return v


def snap_log(allowed: Iterable[Any], target: float, decode: Callable[[Any], Any] = _same) -> Any:
    """The allowed raw value whose decoded value is nearest ``target`` in log scale."""
    choices = list(allowed)
    if not choices:
        raise PtpLocalError("the camera allows no values for this property")
    if target <= 0:
        raise PtpLocalError(f"requested value {target} must be > 0")

    def dist(v: Any) -> float:
        try:
            d = float(decode(v))
        except PtpProtocolError:
            return math.inf
        return abs(math.log(d / target)) if d > 0 else math.inf
    best = min(choices, key=dist)
    if dist(best) == math.inf:
        raise PtpLocalError("the camera allows no usable values for this property")
    return best


def snap_desc(desc: DevicePropDesc, target: float, decode: Callable[[Any], Any] = _same,
              encode: Callable[[float], Any] = _same) -> Any:
    """Snap ``target`` (in decoded units: seconds, f-number, ISO) to a DevicePropDesc:
    enumeration → the member nearest in log scale; range → ``encode(target)`` clamped to
    [min, max] and rounded to the step; no form → ``encode(target)``. Returns the raw value."""
    if desc.form == FORM_ENUM:
        return snap_log(desc.enum, float(target), decode)
    value = int(encode(target))
    if desc.form == FORM_RANGE:
        lo, hi, step = desc.range
        value = min(max(value, lo), hi)
        if step:
            value = lo + round((value - lo) / step) * step
            if value > hi:
                value -= step
    return value


@dataclass(frozen=True)
class Exposure:
    """What a camera reports it will expose with: ``exposure_s`` (exact nominal Fraction,
    seconds), ``f_number`` (float), ``iso`` (int)."""

    exposure_s: Fraction
    f_number: float
    iso: int

    def to_dict(self) -> dict[str, Any]:
        from rigs.exposure import format_exposure
        return {"exposure_s": format_exposure(self.exposure_s), "f_number": self.f_number, "iso": self.iso}
