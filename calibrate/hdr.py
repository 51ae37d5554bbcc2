"""RAW bracket → linear HDR OpenEXR: the pipeline around the pure merge.

    decode (calibrate.raw) → merge in the mosaic domain (calibrate.merge) → demosaic once
    (calibrate.demosaic: Malvar 2004 green + Cok 1987 hue, or ``--demosaic menon-log``) →
    camera → Rec.709 (calibrate.color) →
    [undistort] → OpenEXR with the bracket in the header (calibrate.exr)

Files are opened only here (and in the CLI); every numeric step is a function over arrays.
:func:`hdr_from_files` maps the bracket's frames (``load_bracket(mmap=True)``: plain
uncompressed DNGs are memory maps of their strips, no decode and no copy; other RAW files
are decoded by LibRaw), the merge reads them chunk by chunk and drops each chunk's pages
once merged, and the image is demosaiced and colour-converted into a planar (3, H, W)
float32 buffer that the EXR writer takes without a copy: peak memory ≈ 4 bytes/pixel × 5
plus the rows in flight (see docs/hdr.md). Every stage uses the cores through threads
(``threads=``; numpy, OpenCV and LibRaw release the GIL): frames are decoded in parallel,
the estimates run per frame, the merge and the demosaic over bands of rows, and the result
does not depend on the number of threads. ``timings`` has wall and CPU seconds per stage.

Public objects
--------------
- :func:`load_bracket` → (stack or mapped mosaics, [RawFrame]); :func:`check_bracket`
- :func:`merge_bracket` → :class:`HdrImage`; :func:`hdr_attributes`
- :func:`write_hdr`, :func:`hdr_from_files` (one call: files → EXR → summary dict)
- :func:`ratio_warnings` — what the exposure-ratio check could not verify
- :func:`flat_field_from_files`, :func:`flat_field_from_mosaic` (vignetting correction)
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from calibrate.color import camera_neutral, camera_to_rec709
from calibrate.demosaic import (CHUNKED, DEFAULT_METHOD, DESCRIPTIONS, LOG_METHODS, DemosaicError, _check,
                               demosaic_planes, log_offset)
from calibrate.exr import write_exr
from calibrate.merge import (MergeError, MergeResult, NoiseModel, _map, merge_mosaic,
                             noise_weights_Granados2010, shared_exposure_warnings)
from calibrate.raw import RawError, RawFrame, camera_name, read_exif, read_raw
from rigs.exposure import format_exposure

#: the EXR codec of merged brackets: none (docs/hdr.md, "Speed and memory"). Photon noise
#: fills the float32 mantissas, so ZIP saves only ~19 % of a 24-MP file for ~8× the write
#: time (the openexr binding compresses in one thread); every reader decodes either
HDR_COMPRESSION = "none"

#: rows per demosaic task (each reads 4 more rows each side): small enough to stay in cache
DEMOSAIC_ROWS = 128

DEMOSAIC = DESCRIPTIONS[DEFAULT_METHOD]


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process so far, every thread included."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


@dataclass
class HdrImage:
    """A merged bracket.

    Attributes
    ----------
    planes : (3, H, W) float32 — linear Rec.709, HDR units (planar: R, G, B)
    clipped : (H, W) bool — clipped in every frame of the bracket (value is a lower bound)
    attributes : dict — the EXR header attributes
    merge : MergeResult (its mosaic is released after demosaicing)
    timings : dict of stage → seconds
    """

    planes: np.ndarray
    clipped: np.ndarray
    attributes: dict[str, Any]
    merge: MergeResult
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def rgb(self) -> np.ndarray:
        """(H, W, 3) float32 view-copy (interleaved)."""
        return np.ascontiguousarray(np.moveaxis(self.planes, 0, -1))


def check_bracket(frames: Sequence[RawFrame]) -> None:
    """Raise MergeError unless every frame is from the same camera, size and CFA, with an
    exposure time, f-number and ISO."""
    if not frames:
        raise MergeError("empty bracket: no RAW files given")
    f0 = frames[0]
    for f in frames[1:]:
        if (f.make, f.model) != (f0.make, f0.model):
            raise MergeError(f"mixed cameras in one bracket: {f0.path} is {f0.camera!r}, "
                             f"{f.path} is {f.camera!r}")
        if f.shape != f0.shape:
            raise MergeError(f"mixed image sizes in one bracket: {f0.path} is "
                             f"{f0.shape[1]}×{f0.shape[0]}, {f.path} is {f.shape[1]}×{f.shape[0]}")
        if not np.array_equal(f.cfa, f0.cfa):
            raise MergeError(f"mixed CFA patterns in one bracket: {f0.path} {f0.cfa_name}, "
                             f"{f.path} {f.cfa_name}")
    for f in frames:
        f.scale()  # raises RawError naming the file and what is missing


def load_bracket(paths: Sequence[str | os.PathLike], *, overrides: Sequence[dict] | None = None,
                 progress: Callable[[int], None] | None = None,
                 threads: int | None = None, mmap: bool = False) -> tuple[Any, list[RawFrame]]:
    """Decode a bracket into one preallocated (F, H, W) uint16 stack (or, with ``mmap``, a
    list of F read-only mosaics mapped from the files).

    Parameters
    ----------
    paths : RAW files (any order)
    overrides : per-frame keyword arguments for :func:`calibrate.raw.read_raw`
        (``exposure_s``, ``f_number``, ``iso``, ``nd_transmittance``, ``gain``, ``color_matrix``)
    progress : called with 1 after each frame
    threads : frames decoded in parallel threads after the first (LibRaw's unpack releases
        the GIL); default: the cores this process may use. Errors are raised for the first
        bad frame in bracket order, whatever the thread timing.

    Returns
    -------
    stack, frames (each frame's ``mosaic`` is a view into ``stack``)
    """
    paths = [Path(p) for p in paths]
    if not paths:
        raise MergeError("empty bracket: no RAW files given")
    overrides = list(overrides) if overrides is not None else [{}] * len(paths)
    if len(overrides) != len(paths):
        raise MergeError(f"{len(overrides)} per-frame settings for {len(paths)} RAW files")
    first = read_raw(paths[0], mmap=mmap, **overrides[0])
    stack: Any
    if mmap:
        stack = [first.mosaic] + [None] * (len(paths) - 1)
        frames = [first]
    else:
        stack = np.empty((len(paths),) + first.shape, np.uint16)
        stack[0] = first.mosaic
        frames = [first.with_(mosaic=stack[0])]
    del first
    if progress:
        progress(1)

    def one(i: int) -> RawFrame | Exception:
        ex = read_exif(paths[i]) if paths[i].is_file() else {}
        make, model = ex.get("make", ""), ex.get("model", "")
        if ex and (make, model) != (frames[0].make, frames[0].model):
            other = camera_name(make, model)
            return MergeError(f"mixed cameras in one bracket: {paths[0]} is {frames[0].camera!r}, "
                              f"{paths[i]} is {other!r}")
        try:
            if mmap:
                fr = read_raw(paths[i], mmap=True, **overrides[i])
                if fr.shape != frames[0].shape:
                    return MergeError(f"mixed image sizes in one bracket: {paths[0]} is "
                                      f"{frames[0].shape[1]}×{frames[0].shape[0]}, {paths[i]} is "
                                      f"{fr.shape[1]}×{fr.shape[0]}")
                stack[i] = fr.mosaic
            else:
                fr = read_raw(paths[i], into=stack[i], **overrides[i])
        except RawError as exc:
            if str(exc).startswith("mixed image sizes"):
                return MergeError(str(exc))
            return exc
        if progress:
            progress(1)
        return fr

    for fr in _map(one, range(1, len(paths)), threads):
        if isinstance(fr, Exception):
            raise fr
        frames.append(fr)
    check_bracket(frames)
    return stack, frames


def hdr_attributes(frames: Sequence[RawFrame], merge: MergeResult,
                   color_matrix: np.ndarray, color_source: str) -> dict[str, Any]:
    """The EXR header attributes of docs/conventions.md, "HDR images" (exact exposure strings)."""
    f0 = frames[0]
    r = merge.ratios
    attrs: dict[str, Any] = {
        "unlightUnits": "HDR = (raw-black)/(white-black) * N^2 / (t * ISO/100) / T_nd * gain; "
                        "linear Rec.709 D65, colorimetric, green-preserving",
        "exposures": [format_exposure(f.exposure_s) for f in frames],
        "fNumbers": [float(f.f_number) for f in frames],
        "isos": [float(f.iso) for f in frames],
        "ndTransmittances": [float(f.nd_transmittance) for f in frames],
        "cameraGain": float(f0.gain),
        "cameraMake": f0.make or "unknown",
        "cameraModel": f0.model or "unknown",
        "cfaPattern": f0.cfa_name,
        "blackLevels": [float(v) for v in f0.black.reshape(-1)],
        "whiteLevel": float(f0.white),
        "colorMatrix": [float(v) for v in np.asarray(color_matrix).reshape(-1)],
        "colorMatrixSource": color_source,
        "asShotNeutral": ([float(v) for v in f0.as_shot_neutral] if f0.as_shot_neutral is not None
                          else [0.0, 0.0, 0.0]),
        "exposureScales": [float(v) for v in merge.scale],
        "clippedFraction": float(merge.clipped_fraction),
        "noiseModel": merge.noise.to_dict(),
        "demosaic": DEMOSAIC,
        "sourceFiles": [Path(f.path).name for f in frames],
    }
    if f0.datetime:
        attrs["capDate"] = f0.datetime  # OpenEXR's standard capture-date attribute form
    if r is not None:
        attrs["exposureOrder"] = [float(i) for i in r.order]
        attrs["exposureRatiosMetadata"] = [float(v) for v in r.metadata]
        attrs["exposureRatiosMeasured"] = [float(v) if np.isfinite(v) else -1.0 for v in r.measured]
        attrs["exposureCorrections"] = [float(v) for v in r.correction]
    return attrs


def merge_bracket(stack: np.ndarray | list, frames: Sequence[RawFrame], *, noise: NoiseModel | None = None,
                  weighting_function=noise_weights_Granados2010, ratio_tolerance: float = 0.02,
                  check_ratios: bool = True, flat: np.ndarray | None = None,
                  color_matrix=None, camera=None,
                  timings: dict | None = None, threads: int | None = None,
                  demosaic: str = DEFAULT_METHOD) -> HdrImage:
    """Merge a decoded bracket to a linear Rec.709 HDR image.

    Parameters
    ----------
    stack, frames : from :func:`load_bracket` (a stack or a list of mosaics). Pass ``stack``
        as a one-element list ``[stack]`` (keeping no other reference to it, nor frames whose
        ``mosaic`` views it) and the list is emptied after the merge, so the raw bracket is
        freed (or unmapped) before the demosaic allocates the output (what
        :func:`hdr_from_files` does).
    noise : NoiseModel, optional — estimated from the data when None
    weighting_function : injectable weights (see :mod:`calibrate.merge`)
    ratio_tolerance : relative metadata/measured disagreement that triggers a correction
    flat : (H, W) flat-field gain (vignetting) to divide out, optional
    color_matrix : (3, 3) XYZ (D65) → camera, overriding the files'
    camera : rigs.camera.Camera, optional — when it has ``dist``, lens distortion is removed
        (cv2.undistort on the float image, same K)
    threads : int, optional — threads for the merge and the demosaic (default: the cores
        this process may use; 1 = serial); the image does not depend on it
    demosaic : one of :data:`calibrate.demosaic.CHUNKED` ("hue", the default; "menon-log", "mlri-log")
    """
    timings = {} if timings is None else timings
    if demosaic not in CHUNKED:
        raise DemosaicError(f"demosaic: unknown method {demosaic!r} (expected one of {', '.join(CHUNKED)})")
    check_bracket(frames)
    cm = color_matrix if color_matrix is not None else frames[0].color_matrix
    src = "override" if color_matrix is not None else frames[0].color_matrix_source
    if cm is None:
        raise MergeError(f"{frames[0].path}: no colour matrix for {frames[0].camera!r} "
                         f"(not in the file nor in LibRaw's table): give one explicitly")
    m709 = camera_to_rec709(cm)
    neutral = camera_neutral(cm)
    clip_fill = (neutral / neutral.max())[frames[0].cfa]
    black = np.stack([f.black for f in frames])
    white = np.array([f.white for f in frames])
    scale = np.array([f.scale() for f in frames])
    t0, c0 = time.perf_counter(), _cpu_s()
    # a one-element holder [stack] (emptied below), else the stack itself
    holder = isinstance(stack, list) and len(stack) == 1 and (
        isinstance(stack[0], (list, tuple)) or getattr(stack[0], "ndim", 0) == 3)
    arr = stack[0] if holder else stack
    res = merge_mosaic(arr, black, white, scale, noise=noise,
                       weighting_function=weighting_function, check_ratios=check_ratios,
                       ratio_tolerance=ratio_tolerance, flat=flat, clip_fill=clip_fill,
                       threads=threads)
    timings["merge_s"], timings["merge_cpu_s"] = time.perf_counter() - t0, _cpu_s() - c0
    del arr
    if holder:
        stack.clear()  # the last reference: the raw bracket is freed here
    t0, c0 = time.perf_counter(), _cpu_s()
    h, w = res.mosaic.shape
    planes = np.empty((3, h, w), np.float32)
    _check(res.mosaic[:4, :4], frames[0].cfa)  # validates the CFA once
    m = np.asarray(m709, np.float32)
    cfa0 = np.asarray(frames[0].cfa)
    off = log_offset(res.mosaic) if demosaic in LOG_METHODS else None  # once, for every band

    def band(r0: int) -> None:
        # demosaic rows r0:r0+DEMOSAIC_ROWS (reading 4 rows of context each side) and
        # convert camera → Rec.709 plane by plane, straight into the output planes
        r1 = min(h, r0 + DEMOSAIC_ROWS)
        cam = demosaic_planes(res.mosaic, cfa0, r0, r1, method=demosaic, offset=off)
        tmp = np.empty_like(cam[0])  # one scratch plane: no temporary per product
        for c in range(3):
            dst = planes[c, r0:r1]
            np.multiply(cam[0], m[c, 0], out=dst)
            np.multiply(cam[1], m[c, 1], out=tmp)
            dst += tmp
            np.multiply(cam[2], m[c, 2], out=tmp)
            dst += tmp

    _map(band, range(0, h, DEMOSAIC_ROWS), threads)
    timings["demosaic_color_s"], timings["demosaic_color_cpu_s"] = time.perf_counter() - t0, _cpu_s() - c0
    res.mosaic = None  # type: ignore[assignment]  # released: the planes hold the image
    if camera is not None and getattr(camera, "dist", None) is not None and np.any(camera.dist):
        import cv2

        t0 = time.perf_counter()
        K = np.asarray(camera.K, np.float64)
        if (camera.width, camera.height) != (w, h):
            if round(camera.height * w / camera.width) != h:
                raise MergeError(f"camera intrinsics are {camera.width}×{camera.height}, the "
                                 f"image {w}×{h} (different aspect)")
            K = np.asarray(camera.scaled(w / camera.width).K, np.float64)
        dist = np.asarray(camera.dist, np.float64)
        mx, my = cv2.initUndistortRectifyMap(K, dist, None, K, (w, h), cv2.CV_32FC1)
        for c in range(3):
            planes[c] = cv2.remap(planes[c], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        res.clipped = cv2.remap(res.clipped.astype(np.uint8), mx, my, cv2.INTER_NEAREST) > 0
        timings["undistort_s"] = time.perf_counter() - t0
    attrs = hdr_attributes(frames, res, cm, src)
    attrs["demosaic"] = DESCRIPTIONS[demosaic]
    if camera is not None and getattr(camera, "dist", None) is not None and np.any(camera.dist):
        attrs["undistorted"] = 1
    return HdrImage(planes, res.clipped, attrs, res, timings)


def ratio_warnings(frames: Sequence[RawFrame], ratios: Any) -> list[str]:
    """What the exposure-ratio check could not verify, one line each (never silent).

    A frame none of whose links to its neighbours (sorted by scale) could be measured (too few
    photosites well exposed in both) keeps its metadata exposure unverified; a disagreement
    between two frames that cannot be attributed to either is reported too.
    """
    if ratios is None or len(frames) < 2:
        return []
    out: list[str] = []
    meas = list(ratios.measured)
    n = len(ratios.order)
    unverified = []
    for k, i in enumerate(ratios.order):
        links = [j for j in (k - 1, k) if 0 <= j < n - 1]
        if links and not any(np.isfinite(meas[j]) for j in links):
            unverified.append(f"{Path(frames[i].path).name} ({format_exposure(frames[i].exposure_s)} s)")
    if unverified:
        out.append(f"exposure not verified for {len(unverified)} of {n} frames: "
                   f"{', '.join(unverified)} (too few photosites well exposed in a frame and "
                   f"its neighbours): their metadata exposure was used unchecked")
    out += [str(note) for note in ratios.notes if "cannot tell" in str(note)]
    return out


def write_hdr(path: str | os.PathLike, hdr: HdrImage, *, half: bool = False,
              compression: str = HDR_COMPRESSION) -> Path:
    """Write the HDR image (R, G, B + a ``clipped`` mask channel) with its header.

    ``compression``: :data:`HDR_COMPRESSION` by default (see there), or any lossless codec
    of :func:`calibrate.exr.write_exr` ("zip", "piz", "zips", "rle").
    """
    return write_exr(path, hdr.planes, attributes=hdr.attributes, planar=True,
                     channels={"clipped": hdr.clipped}, half=half, compression=compression)


def flat_field_from_mosaic(mosaic: np.ndarray, cfa, *, black=0.0, sigma_frac: float = 0.02) -> np.ndarray:
    """A flat-field gain map (H, W) float32 from a mosaic of a uniformly lit target.

    Each CFA plane is smoothed (Gaussian, σ = ``sigma_frac`` × plane width, which removes
    noise and target texture but keeps the slow vignetting falloff) and normalised to 1 at
    the image centre. Dividing a merged mosaic by it removes vignetting.
    """
    import cv2

    m = np.asarray(mosaic, np.float32)
    h, w = m.shape
    bl = np.tile(np.asarray(black, np.float32).reshape(2, 2) if np.ndim(black) else
                 np.full((2, 2), black, np.float32), (h // 2, w // 2))
    m = m - bl
    out = np.empty((h, w), np.float32)
    for dy in (0, 1):
        for dx in (0, 1):
            plane = np.ascontiguousarray(m[dy::2, dx::2])
            s = max(1.0, sigma_frac * plane.shape[1])
            sm = cv2.GaussianBlur(plane, (0, 0), s, borderType=cv2.BORDER_REFLECT_101)
            ph, pw = sm.shape
            c = sm[ph // 2 - max(1, ph // 40): ph // 2 + max(1, ph // 40) + 1,
                   pw // 2 - max(1, pw // 40): pw // 2 + max(1, pw // 40) + 1].mean()
            if not c > 0:
                raise MergeError("flat-field image has no signal at its centre")
            out[dy::2, dx::2] = sm / c
    if np.any(out <= 0):
        raise MergeError("flat-field image has unlit regions (gain ≤ 0)")
    return out


def flat_field_from_files(paths: Sequence[str | os.PathLike]) -> np.ndarray:
    """Average one or more RAW frames of a flat target and return its gain map."""
    acc = None
    cfa = black = None
    for p in paths:
        fr = read_raw(p)
        if acc is None:
            acc = fr.mosaic.astype(np.float64)
            cfa, black = fr.cfa, fr.black
        else:
            if fr.mosaic.shape != acc.shape:
                raise MergeError(f"{p}: flat-field frames differ in size")
            acc += fr.mosaic
    if acc is None:
        raise MergeError("no flat-field frames given")
    return flat_field_from_mosaic(acc / len(paths), cfa, black=black)


def hdr_from_files(paths: Sequence[str | os.PathLike], out: str | os.PathLike | None, *,
                   overrides: Sequence[dict] | None = None, half: bool = False,
                   progress: Callable[[int], None] | None = None, threads: int | None = None,
                   compression: str = HDR_COMPRESSION, **merge_kw) -> dict[str, Any]:
    """Decode, merge and write one bracket; return a JSON-friendly summary.

    ``threads`` (default: the cores this process may use) decode, merge and demosaic in
    parallel threads; the output does not depend on it. ``compression``: see :func:`write_hdr`.
    """
    timings: dict[str, float] = {}
    t0, c0 = time.perf_counter(), _cpu_s()
    stack, frames = load_bracket(paths, overrides=overrides, progress=progress, threads=threads,
                                 mmap=True)
    timings["decode_s"], timings["decode_cpu_s"] = time.perf_counter() - t0, _cpu_s() - c0
    # keep the metadata, drop the views into the stack, hand the stack over to be freed
    frames = [f.with_(mosaic=np.broadcast_to(np.uint16(0), f.shape)) for f in frames]
    holder = [stack]
    del stack
    colour = merge_kw.pop("colour", None)  # a calibrate.colour.ColourCorrection, applied after the merge
    hdr = merge_bracket(holder, frames, timings=timings, threads=threads, **merge_kw)
    colour_notes = colour.apply_hdr(hdr) if colour is not None else []
    if out is not None:
        t0, c0 = time.perf_counter(), _cpu_s()
        write_hdr(out, hdr, half=half, compression=compression)
        timings["write_s"], timings["write_cpu_s"] = time.perf_counter() - t0, _cpu_s() - c0
    r = hdr.merge.ratios
    return {
        "output": str(out) if out is not None else None,
        "camera": frames[0].camera,
        "width": int(hdr.planes.shape[2]), "height": int(hdr.planes.shape[1]),
        "frames": [{"file": f.path, "exposure_s": format_exposure(f.exposure_s),
                    "exposure_source": f.exposure_source, "f_number": f.f_number, "iso": f.iso,
                    "nd_transmittance": f.nd_transmittance} for f in frames],
        "clipped_fraction": hdr.merge.clipped_fraction,
        "exposure_ratios": r.to_dict() if r is not None else None,
        "noise": hdr.merge.noise.to_dict(),
        "notes": list(hdr.merge.notes) + [n for n in frames[0].notes if "warning:" in n],
        "warnings": ratio_warnings(frames, r) + shared_exposure_warnings(frames) + colour_notes,
        **({"colour": colour.summary()} if colour is not None else {}),
        "timings": timings,
    }
