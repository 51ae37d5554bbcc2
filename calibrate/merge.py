"""HDR merge in the mosaic domain, with noise-aware weights (Granados et al. 2010).

Every frame ``i`` of a bracket measures, per photosite, ``y_i = (raw_i − black)/(white − black)``
(a fraction of full scale) of the same scene value ``X`` (HDR units, camera colour):
``E[y_i] = s_i · X`` with the exposure scale ``s_i = t_i × ISO_i/100 / N_i² × T_nd,i / gain``
(docs/conventions.md, "HDR images"). Each frame is an estimate ``X̂_i = y_i / s_i`` with variance

    Var(X̂_i) = (a_i · μ_i + b_i) / (span_i · s_i)²              (Granados et al. 2010, Eq. 4)

where ``μ_i = s_i · X · span_i`` is the expected signal in DN above black, ``a_i`` the
conversion gain (DN per electron: shot noise is Poisson in electrons) and ``b_i`` the read
noise variance (DN²). The minimum-variance unbiased combination weighs each sample by
``1 / Var(X̂_i)`` (Granados et al. 2010, Eq. 7: :func:`noise_weights_Granados2010`). The
weights are evaluated at the *predicted* signal ``μ_i = s_i X₀ span_i`` from a first-pass
estimate ``X₀`` rather than at the measured one: weights computed from a sample's own noisy
value correlate with its noise and bias the mean (dark samples get more weight).

Samples are excluded when they are clipped or near it — measured ``raw ≥ black + high·span``
or predicted ``μ_i ≥ high·span`` (predicted so that noise near the threshold does not
truncate the distribution) — and when near black (predicted ``μ_i < low_dn``) unless the
frame is the longest usable one for that photosite. A photosite clipped in *every* frame
gets an honest lower bound: the shortest frame's clipped value ``1 / s_min`` ("at least
this"; optionally scaled per CFA colour by ``clip_fill`` so that the filled region is
neutral), and is flagged in :attr:`MergeResult.clipped`.

Exposure ratios (:func:`measure_exposure_ratios`): for each pair of neighbouring frames
(sorted by scale), the ratio ``Σ y_j / Σ y_i`` over photosites well exposed in both (robustly
trimmed around the median of the per-photosite ratios). The per-frame log-deviation from
the metadata, chained from the first frame and re-centred on its median (so the majority
of frames is trusted), says which frame is mislabelled; frames off by more than the
tolerance get the measured scale.

Everything is a pure function over arrays (as colour-hdri's ``image_stack_to_HDRI``; files
are opened only in :mod:`calibrate.hdr`): float32 pixels and sums, row chunks so that no
full-bracket float temporary is ever made, bands of chunks merged in parallel threads.

Public objects
--------------
- :func:`merge_mosaic` → :class:`MergeResult`
- :func:`noise_weights_Granados2010`, :func:`weights_hat_Debevec1997` (injectable weights)
- :func:`shared_exposure_warnings` — frames of a bracket that share one exposure and ND
- :class:`NoiseModel`, :func:`estimate_noise`
- :func:`measure_exposure_ratios` → :class:`RatioCheck`
- :class:`MergeError`

References
----------
- M. Granados, B. Ajdin, M. Wand, C. Theobalt, H.-P. Seidel, H. P. A. Lensch, "Optimal HDR
  reconstruction with linear digital cameras", CVPR 2010, doi:10.1109/CVPR.2010.5540208.
- S. W. Hasinoff, F. Durand, W. T. Freeman, "Noise-optimal capture for high dynamic range
  photography", CVPR 2010, doi:10.1109/CVPR.2010.5540167.
- P. E. Debevec, J. Malik, "Recovering high dynamic range radiance maps from photographs",
  SIGGRAPH 1997, doi:10.1145/258734.258884 (the hat weights, for comparison).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from rigs.errors import CalibrateError
from rigs.exposure import format_exposure


class MergeError(CalibrateError):
    """A bracket cannot be merged (no usable photosite, inconsistent frames, bad inputs)."""


@dataclass(frozen=True)
class NoiseModel:
    """Per-frame noise: variance (DN²) = ``a · μ + b`` for a signal of μ DN above black.

    Attributes
    ----------
    a : (F,) float64 — conversion gain, DN per electron
    b : (F,) float64 — read noise variance, DN² (quantisation 1/12 included)
    source : str — "given", "estimated" or "default"
    """

    a: np.ndarray
    b: np.ndarray
    source: str = "given"

    def to_dict(self) -> dict:
        return {"a_dn_per_e": [float(v) for v in self.a], "b_read_var_dn2": [float(v) for v in self.b],
                "source": self.source}


WeightFunction = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def noise_weights_Granados2010(mu_dn: np.ndarray, scale: np.ndarray, span: np.ndarray,
                               a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Inverse-variance weights of the per-frame estimates ``X̂_i = y_i / s_i``.

    ``w_i = (span_i · s_i)² / (a_i · μ_i + b_i)`` (Granados et al. 2010, Eq. 7 with the
    noise model of their Eq. 4, in DN).

    Parameters
    ----------
    mu_dn : (F, ...) float32 — predicted signal above black, DN (≥ 0)
    scale, span, a, b : (F,) — exposure scale, white − black (DN), noise parameters

    Returns
    -------
    (F, ...) float32
    """
    shape = (-1,) + (1,) * (mu_dn.ndim - 1)
    num = (np.asarray(span, np.float64) * np.asarray(scale, np.float64)) ** 2
    # normalise by the largest numerator: float32 keeps 38 decades, but be safe
    num = (num / num.max()).astype(np.float32).reshape(shape)
    den = np.maximum(mu_dn, 0) * np.asarray(a, np.float32).reshape(shape) \
        + np.asarray(b, np.float32).reshape(shape)
    return num / den


def weights_hat_Debevec1997(mu_dn: np.ndarray, scale: np.ndarray, span: np.ndarray,
                            a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Debevec & Malik's hat ``w(z) = min(z, 1 − z)`` of the fraction of full scale, applied
    to ``X̂_i`` as Debevec 1997 does (for comparison; not noise-optimal)."""
    shape = (-1,) + (1,) * (mu_dn.ndim - 1)
    z = mu_dn / np.asarray(span, np.float32).reshape(shape)
    return np.maximum(np.minimum(z, 1 - z), 1e-4).astype(np.float32)


@dataclass(frozen=True)
class RatioCheck:
    """Measured vs metadata exposure ratios between neighbouring frames (sorted by scale).

    Attributes
    ----------
    order : frame indices sorted by metadata scale
    metadata : (F−1,) s_j / s_i from the metadata
    measured : (F−1,) from the data (NaN where fewer than ``min_samples`` overlap)
    samples : (F−1,) photosites used
    correction : (F,) multiplicative correction applied to each frame's scale (1 = metadata kept)
    corrected : (F,) bool — frames whose scale was replaced by the measured one
    tolerance : float
    notes : list of str — disagreements that could not be attributed to one frame
    """

    order: list[int]
    metadata: list[float]
    measured: list[float]
    samples: list[int]
    correction: list[float]
    corrected: list[bool]
    tolerance: float
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"order": self.order, "metadata": self.metadata, "notes": self.notes,
                "measured": [None if not np.isfinite(v) else v for v in self.measured],
                "samples": self.samples, "correction": self.correction,
                "corrected": self.corrected, "tolerance": self.tolerance}


@dataclass
class MergeResult:
    """The merged mosaic and what was learnt on the way.

    Attributes
    ----------
    mosaic : (H, W) float32 — HDR value per photosite, camera colour, HDR units
    clipped : (H, W) bool — clipped in every frame (value is the lower bound 1 / s_min)
    frames_used : (H, W) uint8 — how many frames contributed
    clipped_fraction : float
    scale : (F,) float64 — the exposure scales used (after ratio correction)
    noise : NoiseModel
    ratios : RatioCheck or None
    """

    mosaic: np.ndarray
    clipped: np.ndarray
    frames_used: np.ndarray
    clipped_fraction: float
    scale: np.ndarray
    noise: NoiseModel
    ratios: RatioCheck | None = None
    notes: list[str] = field(default_factory=list)


def _tile(a2x2: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """(…, 2, 2) per-tile values → (…, rows, cols) (rows, cols even-aligned from 0)."""
    reps = (1,) * (a2x2.ndim - 2) + ((rows + 1) // 2, (cols + 1) // 2)
    return np.tile(a2x2, reps)[..., :rows, :cols]


def _as_frames(stack) -> list[np.ndarray]:
    """An (F, H, W) stack, or a sequence of F (H, W) mosaics of one shape and dtype (e.g.
    read-only memory maps of the RAW files), as a list of (H, W) arrays — views, never copies."""
    if isinstance(stack, np.ndarray):
        if stack.ndim != 3:
            raise MergeError(f"expected an (F, H, W) stack of mosaics, got shape {stack.shape}")
        return list(stack)
    frames = [np.asarray(f) for f in stack]
    if not frames or any(f.ndim != 2 for f in frames):
        raise MergeError(f"expected (H, W) mosaics, got shapes {[f.shape for f in frames]}")
    if any(f.shape != frames[0].shape or f.dtype != frames[0].dtype for f in frames):
        raise MergeError("mosaics of one bracket differ in shape or dtype: "
                         f"{sorted({(f.shape, str(f.dtype)) for f in frames})}")
    return frames


def _check_inputs(stack, black, white, scale) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    f = len(_as_frames(stack))
    black = np.asarray(black, np.float64)
    if black.ndim == 0:
        black = np.full((2, 2), float(black))
    if black.shape == (2, 2):
        black = np.broadcast_to(black, (f, 2, 2))
    if black.shape != (f, 2, 2):
        raise MergeError(f"black: expected (F, 2, 2) or (2, 2), got {black.shape}")
    white = np.broadcast_to(np.asarray(white, np.float64), (f,)).copy()
    scale = np.asarray(scale, np.float64).reshape(-1)
    if scale.shape != (f,) or not np.all(np.isfinite(scale)) or np.any(scale <= 0):
        raise MergeError(f"scale: expected {f} positive exposure scales, got {scale}")
    if np.any(white[:, None, None] <= black):
        raise MergeError("white level must exceed black in every frame")
    return np.ascontiguousarray(black), white, scale


def _sample_rows(h: int, budget_rows: int) -> np.ndarray:
    """Even-aligned row pairs spread over the image (for statistics on a subsample)."""
    pairs = h // 2
    n = max(1, min(pairs, budget_rows // 2))
    idx = np.unique(np.linspace(0, pairs - 1, n).astype(int)) * 2
    return np.sort(np.concatenate([idx, idx + 1]))


def estimate_noise(stack: np.ndarray, black, white, *, high: float = 0.9,
                   max_rows: int = 128, max_samples: int = 300_000, threads: int | None = None) -> NoiseModel:
    """Estimate ``var = a·μ + b`` per frame from the images themselves.

    For every photosite, the second difference of its same-colour horizontal neighbours
    (two photosites apart), ``p[x−2] − 2p[x] + p[x+2]``, has variance 6σ² at that level
    plus what scene curvature adds (linear gradients cancel); a robust, median-centred MAD
    per level bin keeps edges from dominating. A weighted
    least-squares line through (level, variance) over log-spaced level bins gives ``a``
    and ``b``. Frames where the fit fails keep a conservative default (a = span/40000 e⁻,
    b = 4 DN²) and the model's source says "default".

    Parameters
    ----------
    stack : (F, H, W) uint16
    black : (F, 2, 2) or (2, 2); white : (F,) or scalar
    high : float — ignore levels above this fraction of full scale
    max_rows : int — rows sampled per frame
    max_samples : int — neighbour pairs used per frame
    threads : int, optional — frames estimated in parallel threads (default: the cores)
    """
    frames = _as_frames(stack)
    black, white, _ = _check_inputs(frames, black, white, np.ones(len(frames)))
    f, (h, w) = len(frames), frames[0].shape
    rows = _sample_rows(h, max_rows)

    def one(i: int) -> tuple[float, float, bool]:
        sub = frames[i][rows].astype(np.float32)
        _release_mapped(frames[i])
        bl = _tile(black[i], sub.shape[0], w).astype(np.float32)
        span = float(white[i] - black[i].mean())
        y = sub - bl
        clip = sub >= (bl + high * span)
        # second differences of same-colour neighbours cancel linear gradients of the
        # scene: d = p[x−2] − 2 p[x] + p[x+2], Var(d) = 6 σ² for independent noise
        d = y[:, :-4] - 2 * y[:, 2:-2] + y[:, 4:]
        m = y[:, 2:-2]
        good = ~(clip[:, :-4] | clip[:, 2:-2] | clip[:, 4:])
        d, m = d[good], m[good]
        if d.size > max_samples:  # an even spread of triples is plenty for 24 level bins
            step = d.size // max_samples + 1
            d, m = d[::step], m[::step]
        edges = np.concatenate([[-np.inf], np.geomspace(max(2.0, span * 1e-4), high * span, 24)])
        lv, vv, nn = [], [], []
        which = np.digitize(m, edges).astype(np.int8)   # bins 0 … 24
        # one stable sort by bin (radix, int8) makes every bin a contiguous slice: the same
        # samples as a mask per bin, without 24 passes over all of them
        srt = np.argsort(which, kind="stable")
        d_s, m_s = d[srt], m[srt]
        bounds = np.searchsorted(which[srt], np.arange(len(edges) + 1))
        for k in range(1, len(edges)):
            lo_, hi_ = int(bounds[k]), int(bounds[k + 1])
            n = hi_ - lo_
            if n < 400:
                continue
            dk = d_s[lo_:hi_]
            med = np.median(dk)
            mad = np.median(np.abs(dk - med))
            var = (1.4826 * mad) ** 2 / 6.0
            lv.append(float(np.median(m_s[lo_:hi_])))
            vv.append(var)
            nn.append(n)
        a, b = span / 40000.0, 4.0
        fitted = False
        if len(lv) >= 3 and (max(lv) - min(lv)) > 0.05 * span:
            L, V, N = np.array(lv), np.array(vv), np.array(nn, float)
            # weight: samples / var² (variance of a variance estimate ∝ var²/n)
            wts = np.sqrt(N) / np.maximum(V, 1e-6)
            A = np.stack([L, np.ones_like(L)], 1) * wts[:, None]
            sol, *_ = np.linalg.lstsq(A, V * wts, rcond=None)
            if np.isfinite(sol).all() and sol[0] > 0:
                a, b = float(sol[0]), float(max(sol[1], 1.0 / 12.0))
                fitted = True
        return a, b, fitted

    res = _map(one, range(f), threads)
    a_out = [r[0] for r in res]
    b_out = [r[1] for r in res]
    ok_all = all(r[2] for r in res)
    return NoiseModel(np.array(a_out), np.array(b_out), "estimated" if ok_all else "estimated/default")


def measure_exposure_ratios(stack: np.ndarray, black, white, scale, *, tolerance: float = 0.02,
                            low: float = 0.02, high: float = 0.85, max_rows: int = 512,
                            min_samples: int = 500, threads: int | None = None) -> RatioCheck:
    """Measure the exposure ratio between neighbouring frames and decide corrections.

    Parameters
    ----------
    stack : (F, H, W) uint16; black (F, 2, 2); white (F,); scale (F,) metadata scales
    tolerance : float
        Relative disagreement with the metadata above which a frame's scale is replaced.
    low, high : float
        "Well exposed": both samples within [low, high] of full scale.
    max_rows : int
        Rows sampled (the ratio is a global statistic).
    min_samples : int
        Fewer overlapping photosites → the ratio is not measured (NaN, metadata kept).
    threads : int, optional
        Frames and links computed in parallel threads (default: the cores).
    """
    frames = _as_frames(stack)
    black, white, scale = _check_inputs(frames, black, white, scale)
    f, h = len(frames), frames[0].shape[0]
    order = [int(i) for i in np.argsort(scale, kind="stable")]
    rows = _sample_rows(h, max_rows)

    def frame_y(i: int) -> np.ndarray:
        sub = frames[i][rows].astype(np.float32)
        _release_mapped(frames[i])
        # minus the black of each CFA position, in place on the four site lattices (the same
        # float32 differences as with a tiled black image, without making one)
        for dy in (0, 1):
            for dx in (0, 1):
                sub[dy::2, dx::2] -= np.float32(black[i][dy, dx])
        sub /= np.float32(white[i] - black[i].mean())
        return sub

    ys = _map(frame_y, order, threads)

    def link(k: int) -> tuple[float, int]:
        yi, yj = ys[k], ys[k + 1]
        both = (yi >= low) & (yi <= high) & (yj >= low) & (yj <= high)
        n = int(both.sum())
        if n < min_samples:
            return float("nan"), n
        a, b = yi[both].astype(np.float64), yj[both].astype(np.float64)
        q = b / a
        med = np.median(q)
        mad = np.median(np.abs(q - med)) * 1.4826 + 1e-12
        keep = np.abs(q - med) <= 4 * mad
        return float(b[keep].sum() / a[keep].sum()), int(keep.sum())

    links = _map(link, range(f - 1), threads)
    meta = [float(scale[order[k + 1]] / scale[order[k]]) for k in range(f - 1)]
    meas = [m_ for m_, _ in links]
    counts = [c_ for _, c_ in links]
    # per-frame log deviation from the metadata, chained along runs of measured links and
    # re-centred on each run's median (the majority of a run is trusted); a frame with no
    # measured link to its neighbours keeps its metadata
    dev = np.zeros(f)
    seg = np.zeros(f, int)
    for k in range(f - 1):
        if np.isfinite(meas[k]):
            dev[k + 1] = dev[k] + np.log(meas[k] / meta[k])
            seg[k + 1] = seg[k]
        else:
            seg[k + 1] = seg[k] + 1
    notes: list[str] = []
    for sgi in np.unique(seg):
        sel = seg == sgi
        if sel.sum() < 3:
            # two frames linked by one ratio: a disagreement cannot say which one is off
            if sel.sum() == 2 and abs(np.expm1(dev[sel][1] - dev[sel][0])) > tolerance:
                a_, b_ = [order[k] for k in np.flatnonzero(sel)]
                notes.append(f"frames {a_} and {b_}: measured ratio differs from the metadata by "
                             f"{np.expm1(dev[sel][1] - dev[sel][0]) * 100:+.1f}%, but with two "
                             f"frames it cannot tell which is off: metadata kept")
            dev[sel] = 0.0
            continue
        dev[sel] -= np.median(dev[sel])
    corr_sorted = np.where(np.abs(np.expm1(dev)) > tolerance, np.exp(dev), 1.0)
    correction = [1.0] * f
    corrected = [False] * f
    for k, i in enumerate(order):
        correction[i] = float(corr_sorted[k])
        corrected[i] = bool(corr_sorted[k] != 1.0)
    return RatioCheck(order, meta, meas, counts, correction, corrected, tolerance, notes)


def _release_freed_memory() -> None:
    """Hand memory freed by worker threads back to the system (glibc ``malloc_trim``).

    glibc keeps what its per-thread arenas freed (here ~120 MiB of the noise and exposure
    estimates' scratch on a 24-MP bracket) for reuse; the merge's outputs are new mappings
    that cannot reuse it, so without the trim it would add to the peak. No-op elsewhere.
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


def _mapping(a: np.ndarray) -> tuple | None:
    """(mmap, byte offset of ``a[0, 0]`` in it) when ``a`` is a C-contiguous view of a
    memory-mapped file (:func:`calibrate.raw.read_raw` with ``mmap=True``), else None."""
    import mmap

    b: object = a
    while b is not None and not isinstance(b, mmap.mmap):
        b = b.obj if isinstance(b, memoryview) else getattr(b, "base", None)
    if b is None or not a.flags.c_contiguous:
        return None
    try:
        start = np.frombuffer(b, np.uint8).__array_interface__["data"][0]
    except (ValueError, TypeError):  # closed
        return None
    return b, a.__array_interface__["data"][0] - start


def _release_rows(maps: list, r0: int, r1: int) -> None:
    """Drop this process's pages of rows r0:r1 of memory-mapped mosaics (``madvise``
    DONTNEED: they stay in the page cache and are mapped again if read again), so a mapped
    bracket's resident memory is the rows in flight, not the whole bracket."""
    import mmap

    ps = mmap.PAGESIZE
    for mp in maps:
        if mp is None:
            continue
        mm, off, row = mp
        lo, hi = -(-(off + r0 * row) // ps) * ps, (off + r1 * row) // ps * ps
        if hi > lo:
            try:
                mm.madvise(mmap.MADV_DONTNEED, lo, hi - lo)
            except (ValueError, OSError, AttributeError):  # closed, or no madvise here
                return


def _release_mapped(a: np.ndarray) -> None:
    """:func:`_release_rows` of a whole mosaic when it is memory-mapped (after sampling it)."""
    mp = _mapping(a)
    if mp is not None:
        _release_rows([(mp[0], mp[1], a.strides[0])], 0, a.shape[0])


def _threads(threads: int | None) -> int:
    """Worker threads for the array stages: ``threads``, else the cores this process may use."""
    if threads is None:
        from calibrate.cluster import default_workers  # standard library only

        return default_workers()
    if int(threads) < 1:
        raise MergeError(f"threads: expected at least 1, got {threads}")
    return int(threads)


def _map(fn: Callable, items, threads: int | None) -> list:
    """``[fn(x) for x in items]``, in parallel threads when there are several (order kept)."""
    items = list(items)
    n = min(_threads(threads), len(items))
    if n <= 1:
        return [fn(x) for x in items]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(n) as ex:
        return list(ex.map(fn, items))


def _min_x_at_least(dn: float, level: float) -> np.float32:
    """The smallest float32 ``x ≥ 0`` with ``float32(x · dn) ≥ float32(level)`` (``dn > 0``).

    Rounding is monotone, so ``x ≥ t`` decides exactly what ``x · dn ≥ level`` decides in
    float32: a comparison with a constant instead of a product and a comparison per sample.
    """
    d, lv = np.float32(dn), np.float32(level)
    x = np.float32(float(lv) / float(d))
    up, down = np.float32(np.inf), np.float32(-np.inf)
    while x > 0 and np.float32(x * d) >= lv:
        x = np.nextafter(x, down)
    while np.float32(x * d) < lv:
        x = np.nextafter(x, up)
    return np.float32(x)


class _MergePlan:
    """The per-frame constants of one merge and its row-chunk kernel.

    :meth:`run` merges rows ``r0:r1`` (whole chunks, even first row) into the output arrays;
    it allocates its own scratch, so bands may run in parallel threads (numpy releases the
    GIL in its loops). Frames are handled in scale order (position ``k``). The arithmetic is
    the reference one (tests/test_hdr_speed.py) step for step — the same float32 values decide
    every mask, so the same samples are used — with exact rewrites for speed:

    - which frame is the longest unclipped one (and the one before it) is tracked as a uint8
      index (1-byte operations, ~0.03 ns per element here), and its estimate gathered once per
      photosite (``np.take``), instead of masked float selections per frame and photosite;
    - a product compared with a constant (``x₀ · dn_k ≥ low``, ``x₀′ · dn_best ≥ high``) is
      a comparison of ``x₀`` with the exact float32 threshold (:func:`_min_x_at_least`);
    - masks are applied as products with booleans (``a·m`` selects exactly for finite values;
      masked copies cost 1.5–4.5 ns per element against ~0.2 for arithmetic);
    - sums are float32 instead of float64 (≤ 7 terms: a relative difference of ~1e-7);
    - with the default noise weights and a noise model whose variance is positive
      (``a ≥ 0``, ``b > 0``), the weights are computed per frame in place (the same float32
      operations as :func:`noise_weights_Granados2010`), with no (F, rows, W) temporaries.
    """

    def __init__(self, stack, black, white, scale, span_f, high, low_dn, rows, lower_bound, fill,
                 a, b, weighting_function, flat):
        f, w = len(stack), stack[0].shape[1]
        self.stack, self.rows, self.f, self.w = stack, rows, f, w
        order = np.argsort(scale, kind="stable")
        self.order = [int(i) for i in order]
        bl_t = _tile(black[order], rows, w).astype(np.float32)               # (F, rows, W)
        span_t = np.float32(white[order]).reshape(f, 1, 1) - bl_t
        thr_t = bl_t + np.float32(high) * span_t
        self.inv_span_t = (1.0 / span_t).astype(np.float32)
        del span_t
        self.bl_t = bl_t
        # an integer mosaic is compared with ceil(threshold) in its own dtype: for integer
        # raw, raw < t ⟺ raw < ceil(t) — the same mask, without converting raw to float
        if stack[0].dtype == np.uint16 and np.ceil(thr_t).max() <= 65535:
            self.thr_t = np.ceil(thr_t).astype(np.uint16)
        else:
            self.thr_t = thr_t
        self.inv_s = (1.0 / scale[order]).astype(np.float32)
        self.dn_per_x = (scale[order] * span_f[order]).astype(np.float32)   # predicted DN per HDR unit
        hi_dn = (high * span_f[order]).astype(np.float32)
        # x₀ ≥ low_x[k] ⟺ float32(x₀ · dn_k) ≥ low_dn (the noise floor, predicted)
        self.low_x = np.array([_min_x_at_least(d, low_dn) for d in self.dn_per_x], np.float32)
        # indexed by (position of the best frame + 1); 0 = no unclipped frame (never dropped):
        # x₀′ ≥ hi_x[j] ⟺ float32(x₀′ · dn_best) ≥ high · span of the best frame
        self.hi_x = np.concatenate([[np.float32(np.inf)],
                                    [_min_x_at_least(d, hv) for d, hv in zip(self.dn_per_x, hi_dn)]]
                                   ).astype(np.float32)
        self.low_dn = low_dn
        self.w_args = (scale[order], span_f[order], a[order], b[order])
        self.weighting_function = weighting_function
        self.fast_weights = (weighting_function is noise_weights_Granados2010
                             and bool(np.all(a >= 0) and np.all(b > 0)))
        if self.fast_weights:
            # noise_weights_Granados2010's constants, per frame (float32, the same values)
            num = (np.asarray(span_f[order], np.float64) * np.asarray(scale[order], np.float64)) ** 2
            self.w_num = (num / num.max()).astype(np.float32)
            self.w_a = np.asarray(a[order], np.float32)
            self.w_b = np.asarray(b[order], np.float32)
        self.lower_bound, self.fill, self.flat = lower_bound, fill, flat
        self.maps: list = []  # memory-mapped frames: their rows are released once merged

    def run(self, r0: int, r1: int, out: np.ndarray, clipped: np.ndarray, used: np.ndarray) -> int:
        """Merge rows r0:r1; returns how many photosites had a sample above the noise floor
        (counted until the first chunk that has one: only zero matters)."""
        f, w, rows = self.f, self.w, self.rows
        xz = np.empty((f + 1, rows * w), np.float32)   # 0, then per-frame estimates X̂_k = y_k / s_k
        xz[0] = 0
        uc = np.empty((f, rows, w), bool)           # below the clipping threshold
        bp1 = np.empty((rows, w), np.uint8)         # position of the longest unclipped frame + 1 (0: none)
        bpp = np.empty((rows, w), np.uint8)         # … of the unclipped frame before it + 1 (0: none)
        d8 = np.empty((rows, w), np.uint8)
        idx = np.empty(rows * w, np.intp)
        pix = np.arange(rows * w, dtype=np.intp)
        x0 = np.empty(rows * w, np.float32)         # estimate from the longest unclipped frame
        x0p = np.empty(rows * w, np.float32)        # … and from the unclipped frame before it
        num = np.empty((rows, w), np.float32)
        den = np.empty((rows, w), np.float32)
        wgt = np.empty((rows, w), np.float32)
        cnt = np.empty((rows, w), np.uint8)
        ok = np.empty((rows, w), bool)
        isb = np.empty((rows, w), bool)
        keep = np.empty((rows, w), bool)
        t1 = np.empty((rows, w), bool)
        n_good = 0
        for c0 in range(r0, r1, rows):
            c1 = min(r1, c0 + rows)
            n = c1 - c0
            m = n * w
            bpn, bppn, d8n = bp1[:n], bpp[:n], d8[:n]
            bpn.fill(0)
            bppn.fill(0)
            for k, i in enumerate(self.order):  # shortest → longest: the last unclipped frame wins
                raw = self.stack[i][c0:c1]
                u = uc[k, :n]
                np.less(raw, self.thr_t[k, :n], out=u)
                x = xz[k + 1, :m].reshape(n, w)
                np.subtract(raw, self.bl_t[k, :n], out=x, dtype=np.float32)
                x *= self.inv_span_t[k, :n]
                x *= self.inv_s[k]
                # bpp ← bp where u (uint8 arithmetic wraps: bpp + (bp − bpp)·u is exact);
                # bp ← k + 1 where u (= max(bp, u·(k+1)): bp ≤ k here)
                np.subtract(bpn, bppn, out=d8n)
                np.multiply(d8n, u, out=d8n)
                bppn += d8n
                np.multiply(u, np.uint8(k + 1), out=d8n, dtype=np.uint8)
                np.maximum(bpn, d8n, out=bpn)
            # gather x₀ = X̂_best (0 where none) and x₀′ = X̂ of the unclipped frame before it
            x0n, x0pn, idn, pixn = x0[:m], x0p[:m], idx[:m], pix[:m]
            np.multiply(bpn.reshape(-1), rows * w, out=idn, dtype=np.intp)
            idn += pixn
            np.take(xz.reshape(-1), idn, out=x0n)
            np.multiply(bppn.reshape(-1), rows * w, out=idn, dtype=np.intp)
            idn += pixn
            np.take(xz.reshape(-1), idn, out=x0pn)
            x0n, x0pn = x0n.reshape(n, w), x0pn.reshape(n, w)
            np.maximum(x0n, 0, out=x0n)
            # the best frame is dropped when the next shorter frame predicts it at or past
            # the threshold (deciding from its own noisy value would truncate its noise
            # distribution near saturation and bias the mean low)
            keepn = keep[:n]
            np.less(x0pn, np.take(self.hi_x, bpn), out=keepn)
            if not self.fast_weights:
                mu_all = x0n[None] * self.dn_per_x.reshape(f, 1, 1)  # predicted DN
                w_all = self.weighting_function(mu_all, *self.w_args)
                finite = bool(np.isfinite(w_all).all())
            numn, denn, cntn, okn, isbn, t1n, wn = num[:n], den[:n], cnt[:n], ok[:n], isb[:n], t1[:n], wgt[:n]
            numn.fill(0)
            denn.fill(0)
            cntn.fill(0)
            for k in range(f):
                # a sample counts when unclipped and above the noise floor; the best
                # (longest unclipped) frame's sample always, unless dropped above:
                # ok = (u ∧ ml ∧ ¬best) ∨ (best ∧ keep) = (u ∧ ml) ⊕ (best ∧ ((u ∧ ml) ⊕ keep))
                np.greater_equal(x0n, self.low_x[k], out=t1n)       # ml: above the noise floor
                np.logical_and(uc[k, :n], t1n, out=okn)
                np.equal(bpn, np.uint8(k + 1), out=isbn)
                np.logical_xor(okn, keepn, out=t1n)
                t1n &= isbn
                okn ^= t1n
                if n_good == 0:
                    n_good = int(np.count_nonzero(okn & (x0n >= self.low_x[k])))
                if self.fast_weights:
                    # noise_weights_Granados2010 at μ = x₀ · dn_k (≥ 0): num / (μ a + b)
                    np.multiply(x0n, self.dn_per_x[k], out=wn)
                    wn *= self.w_a[k]
                    wn += self.w_b[k]
                    np.divide(self.w_num[k], wn, out=wn)
                    wn *= okn
                elif finite:
                    np.multiply(w_all[k], okn, out=wn)
                else:
                    wn[...] = np.where(okn, w_all[k], np.float32(0))
                denn += wn
                wn *= xz[k + 1, :m].reshape(n, w)
                numn += wn
                cntn += okn
            xo = out[c0:c1]
            pos = denn > 0
            np.divide(numn, denn, out=xo, where=pos)
            np.copyto(xo, self.lower_bound, where=~pos)
            clip_all = bpn == 0
            if clip_all.any():
                np.copyto(xo, self.lower_bound * _tile(self.fill, n, w), where=clip_all)
            if self.flat is not None:
                xo /= np.asarray(self.flat[c0:c1], np.float32)
            clipped[c0:c1] = clip_all
            used[c0:c1] = cntn
            if self.maps:
                _release_rows(self.maps, c0, c1)
        return n_good


def merge_mosaic(stack: np.ndarray, black, white, scale, *, noise: NoiseModel | None = None,
                 weighting_function: WeightFunction = noise_weights_Granados2010,
                 high: float = 0.97, low_dn: float | None = None,
                 check_ratios: bool = True, ratio_tolerance: float = 0.02,
                 rows: int = 32, flat: np.ndarray | None = None,
                 clip_fill: np.ndarray | None = None, threads: int | None = None) -> MergeResult:
    """Merge a bracket of Bayer mosaics into one HDR mosaic (camera colour, HDR units).

    Parameters
    ----------
    stack : (F, H, W) uint16 (or any integer/float dtype), DN — or a sequence of F (H, W)
        mosaics (e.g. read-only memory maps of the files, :func:`calibrate.hdr.load_bracket`
        with ``mmap=True``)
    black : (F, 2, 2) or (2, 2) float — black per CFA tile position
    white : (F,) or scalar — saturation DN
    scale : (F,) float — ``t × ISO/100 / N² × T_nd / gain`` per frame (metadata)
    noise : NoiseModel, optional — estimated from the data when None
    weighting_function : callable
        ``(mu_dn (F, r, W), scale, span, a, b) -> (F, r, W)`` weights; default
        :func:`noise_weights_Granados2010`.
    high : float — samples at or above ``black + high·span`` (measured or predicted) excluded
    low_dn : float, optional — predicted signals below this (DN) excluded unless from the
        longest usable frame; default 3 × read-noise σ
    check_ratios : bool — measure exposure ratios and correct frames off by > ratio_tolerance
    rows : int — rows per chunk (32 × a 6000-wide mosaic keeps a chunk's temporaries in cache)
    threads : int, optional — bands of rows merged in parallel threads (default: the cores
        this process may use; 1 = serial). The result does not depend on it.
    flat : (H, W) float32, optional — flat-field gain (vignetting) to divide out
    clip_fill : (2, 2) float in (0, 1], optional — per CFA position, the fraction of the
        lower bound ``1/s_min`` given to photosites clipped in every frame. The pipeline
        passes ``n_c / max(n)`` (n the camera's D65 neutral) so that a clipped region
        becomes the brightest *grey* consistent with every channel's bound — a lower bound
        that stays neutral after colour conversion instead of turning magenta.

    Returns
    -------
    MergeResult

    Raises
    ------
    MergeError
        Inconsistent inputs, or no photosite usable in any frame.
    """
    stack = _as_frames(stack)
    black, white, scale_meta = _check_inputs(stack, black, white, scale)
    f, (h, w) = len(stack), stack[0].shape
    if h % 2 or w % 2:
        raise MergeError(f"mosaic size must be even (whole CFA tiles), got {w}×{h}")
    if flat is not None and np.asarray(flat).shape != (h, w):
        raise MergeError(f"flat field has shape {np.asarray(flat).shape}, expected {(h, w)}")
    notes: list[str] = []
    if noise is None:
        noise = estimate_noise(stack, black, white, threads=threads)
    a = np.asarray(noise.a, np.float64)
    b = np.asarray(noise.b, np.float64)
    if a.shape != (f,) or b.shape != (f,):
        raise MergeError(f"noise model has {a.shape[0]} frames, the bracket {f}")
    ratios = None
    scale_used = scale_meta.copy()
    if check_ratios and f > 1:
        ratios = measure_exposure_ratios(stack, black, white, scale_meta, tolerance=ratio_tolerance,
                                         threads=threads)
        scale_used = scale_meta * np.asarray(ratios.correction)
        notes.extend(ratios.notes)
        for i, c in enumerate(ratios.corrected):
            if c:
                notes.append(f"frame {i}: measured exposure differs from the metadata by "
                             f"{(ratios.correction[i] - 1) * 100:+.1f}%: measured scale used")
    _release_freed_memory()  # the estimates' scratch, before the outputs are filled
    maps = [(mp[0], mp[1], fr.strides[0]) if (mp := _mapping(fr)) is not None else None for fr in stack]
    _release_rows(maps, 0, h)  # the rows the estimates sampled; the merge maps them again chunk by chunk
    if low_dn is None:
        low_dn = 3.0 * float(np.sqrt(np.max(b)))
    span_f = (white - black.mean(axis=(1, 2)))  # (F,) DN of full scale (tile mean)
    out = np.empty((h, w), np.float32)
    clipped = np.empty((h, w), bool)
    used = np.empty((h, w), np.uint8)
    lower_bound = np.float32(1.0 / scale_used.min())
    fill = np.ones((2, 2), np.float32) if clip_fill is None else np.asarray(clip_fill, np.float32)
    if fill.shape != (2, 2) or not np.all((fill > 0) & (fill <= 1)):
        raise MergeError(f"clip_fill: expected (2, 2) values in (0, 1], got {fill.tolist()}")
    rows = max(2, min(rows, h) - min(rows, h) % 2)
    plan = _MergePlan(stack, black, white, scale_used, span_f, high, float(low_dn), rows,
                      lower_bound, fill, a, b, weighting_function, flat)
    plan.maps = maps
    n_threads = _threads(threads)
    # bands of whole chunks, one task each; every task writes only its own rows of the outputs
    starts = list(range(0, h, rows))
    per = max(1, -(-len(starts) // (4 * n_threads)))
    bands = [(starts[i], min(h, starts[min(len(starts) - 1, i + per - 1)] + rows))
             for i in range(0, len(starts), per)]

    def run(band: tuple[int, int]) -> int:
        return plan.run(band[0], band[1], out, clipped, used)

    if n_threads == 1 or len(bands) == 1:
        n_good = sum(run(bd) for bd in bands)
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(n_threads) as ex:
            n_good = sum(ex.map(run, bands))
    frac = float(clipped.mean())
    if frac == 1.0:
        raise MergeError("no usable photosite: every photosite is clipped in every frame")
    if n_good == 0:
        raise MergeError(f"no usable photosite: every sample is clipped or below the noise "
                         f"floor ({low_dn:.1f} DN above black) in every frame")
    return MergeResult(out, clipped, used, frac, scale_used, noise, ratios, notes)


def shared_exposure_warnings(frames) -> list[str]:
    """One line when frames of a bracket share an exposure time, f-number, ISO and ND.

    A bracket shot partly through an ND filter (the probe's sun frames) repeats exposures; if
    the ND is not recorded (no ``--nd``, no ``nd`` in the plan), those frames claim the same
    scale and the merge is silently wrong (a probe bracket merged without ``--nd`` is ~5 % low
    in the sky). ``frames`` are :class:`calibrate.raw.RawFrame`-like (``path``, ``exposure_s``,
    ``f_number``, ``iso``, ``nd_transmittance``).
    """
    groups: dict[tuple, list[int]] = {}
    for i, f in enumerate(frames):
        if f.exposure_s is not None:
            key = (f.exposure_s, f.f_number, f.iso, round(float(f.nd_transmittance), 9))
            groups.setdefault(key, []).append(i)
    same = [(k, idx) for k, idx in groups.items() if len(idx) > 1]
    if not same:
        return []
    parts = [" = ".join(os.path.basename(str(frames[i].path)) for i in idx)
             + f" ({format_exposure(t)} s, f/{n:g}, ISO {iso:g})" for (t, n, iso, _), idx in same]
    nd_none = all(k[3] == 1.0 for k, _ in same)
    what = "no ND filter recorded" if nd_none else "the same ND recorded"
    return [f"{sum(len(i) for _, i in same)} frames share an exposure with {what}: {'; '.join(parts)} — "
            "if some were shot through an ND filter, give its density (--nd, or the plan's nd), else the "
            "merged radiance is wrong"]
