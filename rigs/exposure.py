"""Exposure times as exact fractions.

Exposure times are kept as :class:`fractions.Fraction` end to end: they are the file's exact
EXIF rationals, never rounded to powers of two (docs/conventions.md, "HDR images"). The rig writes
them as strings: ``"1/8000"``, ``"1/3"``, ``"2"``, ``"0.5"``, ``"2.5"``.
"""

from __future__ import annotations

import re
from fractions import Fraction

_FORM = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*(?:/\s*(\d+(?:\.\d+)?))?\s*s?\s*$")


def parse_exposure(text: str | int | float | Fraction) -> Fraction:
    """Parse an exposure time in seconds.

    Parameters
    ----------
    text : str, int, float or Fraction
        ``"1/8000"``, ``"1/3"``, ``"30"``, ``"0.5"``; numbers are accepted as is.

    Returns
    -------
    Fraction
        The exposure time in seconds, > 0.

    Raises
    ------
    ValueError
        With a one-line reason (the caller adds where the value came from).

    Examples
    --------
    >>> parse_exposure("1/8000")
    Fraction(1, 8000)
    >>> parse_exposure("2.5")
    Fraction(5, 2)
    """
    if isinstance(text, bool):
        raise ValueError(f"expected an exposure like '1/125', got {text!r}")
    if isinstance(text, Fraction):
        value = text
    elif isinstance(text, int):
        value = Fraction(text)
    elif isinstance(text, float):
        if text != text or text in (float("inf"), float("-inf")):
            raise ValueError(f"expected a finite exposure time, got {text!r}")
        value = Fraction(str(text))
    elif isinstance(text, str):
        m = _FORM.match(text)
        if not m:
            raise ValueError(f"expected an exposure like '1/125' or '0.5', got {text!r}")
        num = Fraction(m.group(1))
        den = Fraction(m.group(2)) if m.group(2) is not None else Fraction(1)
        if den == 0:
            raise ValueError(f"exposure {text!r} divides by zero")
        value = num / den
    else:
        raise ValueError(f"expected an exposure string like '1/125', got {type(text).__name__}")
    if value <= 0:
        raise ValueError(f"exposure must be > 0 s, got {text!r}")
    return value


def format_exposure(value: Fraction) -> str:
    """Format an exposure the way photographers write it: ``1/8000``, ``1/3``, ``2``, ``5/2``."""
    value = Fraction(value)
    if value.denominator == 1:
        return str(value.numerator)
    return f"{value.numerator}/{value.denominator}"
