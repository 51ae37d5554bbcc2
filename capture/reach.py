"""Does the bracket reach? Checked right after the frame that decides it.

The probe's darkest frame (shortest exposure × ND transmittance, widest f-number) must have no
clipped photosite — approximately: the sun on the mirror ball is not clipped; the structure's
brightest frame must have at most 1 % black photosites — the shadows have signal.

Public objects
--------------
- :func:`analyze_quietly` — the display's clipped/black fractions of a saved RAW, or the error
- :func:`reach_warning` — the warning for a frame that shows the bracket falls short
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from capture.display import analyze_raw

if TYPE_CHECKING:
    from capture.links import CameraLink

MAX_BLACK = 0.01  # the structure's brightest frame: at most this fraction of black photosites


def analyze_quietly(path: Path) -> dict[str, Any]:
    """:func:`capture.display.analyze_raw`, or ``{"error": …}``: analysis is advice, and a
    capture never fails on it."""
    try:
        return analyze_raw(path)
    except Exception as exc:  # noqa: BLE001 - advice only
        return {"error": f"{type(exc).__name__}: {exc}"}


def reach_warning(link: CameraLink, shot: int, frame: int, a: dict[str, Any] | None) -> str | None:
    """The warning for ``frame`` of the link's camera if it is the one that shows the bracket
    falls short (None otherwise, or without an analysis)."""
    if not a or "clipped" not in a:
        return None
    spec, p, cid = link.spec, link.plan, link.spec.id
    eff = [float(p.exposures_s[i]) * p.nd_transmittance(i) / p.f_number ** 2 for i in range(p.frames)]
    darkest, brightest = eff.index(min(eff)), eff.index(max(eff))
    if spec.role == "probe" and frame == darkest and a["clipped"] > 0:
        return (f"shot {shot}: probe {cid}'s darkest frame ({frame}) is still clipped "
                f"({a['clipped']:.3%} of photosites): the bracket does not reach the sun "
                f"(add ND or a shorter exposure)")
    if spec.role == "structure" and frame == brightest and a["black"] > MAX_BLACK:
        return (f"shot {shot}: {cid}'s brightest frame ({frame}) still has {a['black']:.2%} "
                f"black photosites: the bracket does not reach the shadows (add a longer exposure)")
    return None
