"""OpenEXR I/O through the ``openexr`` package (``OpenEXR.File``).

opencv-contrib 5.x wheels cannot read or write EXR (docs/conventions.md, "Machine notes"), so every
stage reads and writes EXR here. Images are ``(H, W, 3)`` float32, linear Rec.709 (D65),
scene-referred; extra single channels (e.g. a clipped mask) are written by name. Header
attributes are written as given (str, float, int, list of float/str); the Rec.709
``chromaticities`` are always recorded.

Public objects
--------------
- :func:`write_exr` (atomic), :func:`read_exr` → ``(array, metadata)``
- :data:`REC709_CHROMATICITIES`
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from rigs.atomic import fsync_dir
from rigs.errors import CalibrateError

# (red x, y, green x, y, blue x, y, white x, y): ITU-R BT.709 primaries, D65 white
REC709_CHROMATICITIES = (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290)
_RESERVED = {"channels", "compression", "dataWindow", "displayWindow", "lineOrder",
             "pixelAspectRatio", "screenWindowCenter", "screenWindowWidth", "type"}


class ExrError(CalibrateError):
    """An EXR file cannot be read or written (file and reason)."""


def _attr(value: Any) -> Any:
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, (list, tuple, np.ndarray)):
        vals = list(value)
        if all(isinstance(v, str) for v in vals):
            return [str(v) for v in vals]
        return [float(v) for v in vals]
    if isinstance(value, dict):
        import json

        return json.dumps(value)
    return value


def write_exr(path: str | os.PathLike, rgb: np.ndarray, *, attributes: dict[str, Any] | None = None,
              channels: dict[str, np.ndarray] | None = None, half: bool = False,
              compression: str = "zip", planar: bool = False) -> Path:
    """Write an RGB image (and optional extra channels) to an EXR file, atomically.

    Parameters
    ----------
    path : path-like
        Output ``.exr`` path; the file appears only when complete.
    rgb : (H, W, 3) array
        Linear Rec.709 radiance; stored float32 (or half when ``half``).
    attributes : dict, optional
        Header attributes (names must not clash with the EXR's required ones).
    channels : dict of name → (H, W) array, optional
        Extra channels, e.g. ``{"clipped": mask}``; boolean masks are stored as half
        floats (0 or 1, exact), other arrays like the image.
    half : bool
        Store 16-bit half floats (previews only: HDR radiance overflows half at 65504).
    compression : {"zip", "piz", "zips", "rle", "none"}
        Lossless codecs every OpenEXR reader decodes (docs/hdr.md, "Speed and memory",
        measures them on a 24-MP HDR).
    planar : bool
        ``rgb`` is given as (3, H, W) planes (R, G, B); float32 planes are written without
        a copy (what the HDR merge produces, to keep peak memory low).

    Returns
    -------
    Path
    """
    import OpenEXR

    a = np.asarray(rgb)
    if planar:
        if a.ndim != 3 or a.shape[0] != 3:
            raise ExrError(f"{path}: expected (3, H, W) planes, got shape {a.shape}")
    elif a.ndim != 3 or a.shape[2] != 3:
        raise ExrError(f"{path}: expected an (H, W, 3) image, got shape {a.shape}")
    dtype = np.float16 if half else np.float32
    if not planar:
        a = np.ascontiguousarray(a, dtype=dtype)
    comp = {"zip": OpenEXR.ZIP_COMPRESSION, "piz": OpenEXR.PIZ_COMPRESSION,
            "zips": OpenEXR.ZIPS_COMPRESSION, "rle": OpenEXR.RLE_COMPRESSION,
            "none": OpenEXR.NO_COMPRESSION}.get(compression)
    if comp is None:
        raise ExrError(f"{path}: unknown compression {compression!r}")
    header: dict[str, Any] = {"compression": comp, "type": OpenEXR.scanlineimage,
                              "chromaticities": REC709_CHROMATICITIES}
    for k, v in (attributes or {}).items():
        if k in _RESERVED:
            raise ExrError(f"{path}: header attribute {k!r} is reserved")
        header[k] = _attr(v)
    if planar:
        chans = {k: np.ascontiguousarray(a[i], dtype=dtype) for i, k in enumerate("RGB")}
        hw = a.shape[1:]
    else:
        chans = {"R": np.ascontiguousarray(a[..., 0]), "G": np.ascontiguousarray(a[..., 1]),
                 "B": np.ascontiguousarray(a[..., 2])}
        hw = a.shape[:2]
    for name, c in (channels or {}).items():
        c = np.asarray(c)
        if c.shape != hw:
            raise ExrError(f"{path}: channel {name!r} has shape {c.shape}, expected {hw}")
        if c.dtype == bool:
            # 0 or 1 as half floats, built from the bits (half 1.0 is 0x3C00): one integer
            # product instead of numpy's much slower bool → float16 conversion
            chans[name] = np.multiply(c, np.uint16(0x3C00), dtype=np.uint16).view(np.float16)
        else:
            chans[name] = np.ascontiguousarray(c, dtype=dtype)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    # OpenEXR writes by file name: write to a temporary sibling, then rename atomically.
    tmp = str(p.with_name(f".{p.name}.{os.getpid()}.part"))
    try:
        OpenEXR.File(header, chans).write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, p)
        fsync_dir(p.parent)
    except Exception as exc:  # noqa: BLE001 - the OpenEXR binding raises bare RuntimeError/TypeError
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise ExrError(f"{p}: cannot write EXR: {exc}") from None
    return p


def read_exr(path: str | os.PathLike, *, extra_channels: bool = True) -> tuple[np.ndarray, dict[str, Any]]:
    """Read an EXR written by us (or any RGB EXR).

    Returns
    -------
    rgb : (H, W, 3) float32
    metadata : dict
        Header attributes (minus the EXR's required ones), plus ``"channels"``: a dict of
        extra single channels (H, W) float32 when ``extra_channels``.

    Raises
    ------
    ExrError
        Missing file, not an EXR, or no R, G, B channels.
    """
    import OpenEXR

    p = Path(path)
    if not p.is_file():
        raise ExrError(f"{p}: no such EXR file")
    try:
        f = OpenEXR.File(str(p))
        chans = f.channels()
        header = f.header()
    except Exception as exc:  # noqa: BLE001 - the OpenEXR binding raises bare RuntimeError/TypeError
        raise ExrError(f"{p}: not a readable EXR file ({exc})") from None
    if "RGB" in chans:
        rgb = np.asarray(chans["RGB"].pixels, dtype=np.float32)
    elif "RGBA" in chans:
        rgb = np.asarray(chans["RGBA"].pixels, dtype=np.float32)[..., :3]
    elif all(c in chans for c in "RGB"):
        rgb = np.stack([np.asarray(chans[c].pixels, np.float32) for c in "RGB"], axis=-1)
    elif "Y" in chans:
        y = np.asarray(chans["Y"].pixels, dtype=np.float32)
        rgb = np.stack([y, y, y], axis=-1)
    else:
        raise ExrError(f"{p}: no R, G, B channels (has {', '.join(chans)})")
    meta = {k: v for k, v in header.items() if k not in _RESERVED}
    if "chromaticities" in meta:
        meta["chromaticities"] = tuple(float(v) for v in meta["chromaticities"])
    if extra_channels:
        meta["channels"] = {k: np.asarray(v.pixels, dtype=np.float32) for k, v in chans.items()
                            if k not in ("RGB", "RGBA", "R", "G", "B", "A")}
    return np.ascontiguousarray(rgb), meta
