"""The one place that chooses Mitsuba's variant.

``llvm_ad_rgb`` needs a working LLVM (Debian's ``libllvm19``; LLVM 15/16 crash the process,
14 is refused — docs/conventions.md, "Machine notes"). Without it we fall back to ``scalar_rgb`` with a
warning, once, and record the choice (:func:`variant_info`). ``cuda_ad_rgb`` only when asked.

Mitsuba's variant is process-global, so it is set once per run: every caller goes through
:func:`use_variant`, which returns the active variant and refuses to switch to another one
mid-run (a second, different request raises :class:`VariantError`).
"""

from __future__ import annotations

import os
import threading
import warnings

from rigs.errors import SolveError

KNOWN = ("llvm_ad_rgb", "scalar_rgb", "cuda_ad_rgb")

_lock = threading.Lock()
_active: str | None = None
_fallback_reason: str | None = None


class VariantError(SolveError):
    """The requested Mitsuba variant cannot be used."""


def _probe_llvm() -> str | None:
    """Return None when LLVM JIT works, else the reason it does not."""
    import drjit as dr

    try:
        if not dr.has_backend(dr.JitBackend.LLVM):
            return "Dr.Jit found no usable LLVM library (install Debian's libllvm19)"
    except Exception as exc:  # noqa: BLE001  # pragma: no cover - depends on the machine
        return f"LLVM backend probe failed: {exc}"
    return None


def use_variant(requested: str | None = None) -> str:
    """Set (once) and return the Mitsuba variant for this process.

    Parameters
    ----------
    requested : str, optional
        ``"llvm_ad_rgb"``, ``"scalar_rgb"`` or ``"cuda_ad_rgb"``; ``None`` (or ``"auto"``)
        chooses ``llvm_ad_rgb`` when LLVM works, else ``scalar_rgb`` with a warning. The
        environment variable ``UNLIGHT_VARIANT`` overrides ``None``.

    Returns
    -------
    str
        The active variant.

    Raises
    ------
    VariantError
        Unknown variant, an unavailable one explicitly asked for, or a request for a
        different variant after one was already set in this process.
    """
    global _active, _fallback_reason
    import mitsuba as mi

    if requested in (None, "auto"):
        requested = os.environ.get("UNLIGHT_VARIANT") or None
    with _lock:
        if _active is not None:
            if requested not in (None, "auto", _active):
                raise VariantError(
                    f"Mitsuba variant {_active!r} is already active in this process; "
                    f"cannot switch to {requested!r}"
                )
            return _active
        if requested not in (None, "auto"):
            if requested not in KNOWN:
                raise VariantError(f"unknown Mitsuba variant {requested!r} (expected one of {', '.join(KNOWN)})")
            if requested == "llvm_ad_rgb":
                reason = _probe_llvm()
                if reason:
                    raise VariantError(f"llvm_ad_rgb is unavailable: {reason}")
            if requested == "cuda_ad_rgb":
                import drjit as dr

                if not dr.has_backend(dr.JitBackend.CUDA):
                    raise VariantError("cuda_ad_rgb is unavailable: no CUDA device")
            try:
                mi.set_variant(requested)
            except Exception as exc:  # noqa: BLE001 - Mitsuba's ImportError/RuntimeError/AttributeError
                raise VariantError(f"Mitsuba variant {requested!r} is unavailable: {exc}") from None
            _active = requested
            return _active
        reason = _probe_llvm()
        if reason is None:
            try:
                mi.set_variant("llvm_ad_rgb")
                _active = "llvm_ad_rgb"
                return _active
            except Exception as exc:  # noqa: BLE001  # pragma: no cover - depends on the machine
                reason = str(exc)
        _fallback_reason = reason
        warnings.warn(f"Mitsuba llvm_ad_rgb unavailable ({reason}); using scalar_rgb (slower)",
                      RuntimeWarning, stacklevel=2)
        mi.set_variant("scalar_rgb")
        _active = "scalar_rgb"
        return _active


def variant_info() -> dict:
    """What was chosen and why (recorded in solve.json and the demo report)."""
    return {"variant": _active, "fallback_reason": _fallback_reason}
