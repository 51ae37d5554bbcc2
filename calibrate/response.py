"""Camera response curves of LDR (JPEG/TIFF) frames: recovery from a bracket, known curves, files.

A JPEG or TIFF pixel code ``Z`` is not linear in the light: the camera applied a tone curve
``Z = f(X)`` (and quantised it) before writing the file. The *inverse response*
``I = f⁻¹`` maps each code back to a relative linear exposure, one table per channel
(256 entries for 8-bit files, 65536 for 16-bit). :class:`Response` holds that table;
``response.linearise(codes)`` applies it.

Where the table comes from:

- **Debevec & Malik 1997** (:func:`recover_Debevec1997`): with ``g = ln I``, every sample
  pixel i seen in frame j with exposure ``s_j`` gives ``g(Z_ij) = ln E_i + ln s_j``
  (Debevec & Malik 1997, Eq. 2); the hat weight ``w(z)`` (their Eq. 4) and a smoothness
  term ``λ Σ w(z) g''(z)²`` (their Eq. 3) make one sparse linear least-squares problem in
  the L values of ``g`` and the N sample log-radiances (scipy sparse normal equations), per
  channel, on samples spread over the whole range of scene values (:func:`sample_pixels`).
- **Robertson, Borman & Stevenson 2003** (:func:`recover_Robertson2003`): the iterative
  maximum-likelihood estimate — alternate ``E_i = Σ_j w_ij s_j I(Z_ij) / Σ_j w_ij s_j²`` and
  ``I(m) = mean{E_i s_j : Z_ij = m}`` (their Eqs. 7 and 10) until ``I`` stops changing, with
  their Gaussian-like weight.
- Known curves: :func:`srgb_response` (IEC 61966-2-1 decoding), :func:`linear_response`, or a
  JSON file written by :meth:`Response.save` (``--save-response`` / ``--response FILE.json``).

**Normalisation.** A recovered response is known only up to one scale (Debevec's ``g`` up
to an additive constant). Every recovered table is scaled so that the middle code (128 of
255, 32768 of 65535) maps to the sRGB decoding of that code, ``I(128) = 0.2158``: a camera
whose curve is close to sRGB near mid-grey then gives the same HDR numbers with the
recovered and with the ``sRGB`` response, and a response recovered twice from the same
camera is the same table. The known ``sRGB`` and ``linear`` tables map the top code to 1.

Public objects
--------------
- :class:`Response` (``linearise``, ``derivative``, ``to_dict``, ``save``), :func:`load_response`,
  :func:`response_from_dict`
- :func:`srgb_response`, :func:`linear_response`, :func:`named_response`
- :func:`recover_Debevec1997`, :func:`recover_Robertson2003`, :func:`sample_pixels`
- :func:`weights_hat_Debevec1997`, :func:`weights_Robertson2003`
- :class:`ResponseError`

References
----------
- P. E. Debevec, J. Malik, "Recovering high dynamic range radiance maps from photographs",
  SIGGRAPH 1997, doi:10.1145/258734.258884.
- M. A. Robertson, S. Borman, R. L. Stevenson, "Estimation-theoretic approach to dynamic
  range enhancement using multiple exposures", J. Electronic Imaging 12(2), 2003,
  doi:10.1117/1.1557695.
- IEC 61966-2-1:1999, sRGB (the decoding function).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from rigs.errors import CalibrateError

FORMAT = "unlight-response"
VERSION = 1
SOLVE_LEVELS = 256  # 16-bit codes are binned to this many levels for the Debevec solve


class ResponseError(CalibrateError):
    """A camera response cannot be recovered, read or used (what, where, why)."""


def srgb_decode(v: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding: encoded [0, 1] → linear [0, 1] (float64)."""
    v = np.asarray(v, np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB encoding: linear [0, 1] → encoded [0, 1] (float64)."""
    x = np.clip(np.asarray(x, np.float64), 0.0, None)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def mid_code(levels: int) -> int:
    """The middle code (128 of 256 levels, 32768 of 65536)."""
    return levels // 2


def mid_value(levels: int) -> float:
    """The linear value the middle code is normalised to: its sRGB decoding (0.2158 for 8 bit)."""
    return float(srgb_decode(mid_code(levels) / (levels - 1)))


@dataclass
class Response:
    """An inverse camera response: code → relative linear exposure, per channel.

    Attributes
    ----------
    inverse : (3, L) float64 — ``I(z)`` for codes z = 0 … L−1 (R, G, B), non-decreasing
    name : str — what it is ("sRGB", "linear", "Debevec 1997", "Robertson 2003", …)
    source : str — where it came from ("recovered from the bracket", "built in", a file)
    meta : dict — method parameters and fit statistics (JSON-friendly)
    """

    inverse: np.ndarray
    name: str
    source: str = "built in"
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        inv = np.asarray(self.inverse, np.float64)
        if inv.ndim == 1:
            inv = np.broadcast_to(inv, (3, inv.size)).copy()
        if inv.ndim != 2 or inv.shape[0] != 3 or inv.shape[1] not in (256, 65536):
            raise ResponseError(f"response {self.name!r}: expected a (3, 256) or (3, 65536) table, "
                                f"got shape {inv.shape}")
        if not np.all(np.isfinite(inv)) or np.any(inv < 0):
            raise ResponseError(f"response {self.name!r}: table has negative or non-finite values")
        if np.any(np.diff(inv, axis=1) < 0):
            raise ResponseError(f"response {self.name!r}: table decreases (an inverse camera "
                                f"response must be non-decreasing)")
        if not np.all(inv[:, -1] > 0):
            raise ResponseError(f"response {self.name!r}: top code maps to 0")
        self.inverse = inv

    @property
    def levels(self) -> int:
        return int(self.inverse.shape[1])

    @property
    def bits(self) -> int:
        return 8 if self.levels == 256 else 16

    def linearise(self, codes: np.ndarray) -> np.ndarray:
        """(…, 3) integer codes → (…, 3) float32 relative linear values."""
        z = np.asarray(codes)
        if z.shape[-1] != 3:
            raise ResponseError(f"linearise: expected (..., 3) codes, got shape {z.shape}")
        if int(z.max(initial=0)) >= self.levels:
            raise ResponseError(f"linearise: codes up to {int(z.max())} for a {self.levels}-level response")
        lut = self.inverse.astype(np.float32)
        out = np.empty(z.shape, np.float32)
        for c in range(3):
            out[..., c] = lut[c][z[..., c]]
        return out

    def derivative(self) -> np.ndarray:
        """(3, L) dI/dz (central differences, floored at a small positive value)."""
        d = np.gradient(self.inverse, axis=1)
        floor = 1e-6 * self.inverse[:, -1:] / self.levels
        return np.maximum(d, floor)

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION, "name": self.name, "source": self.source,
                "bits": self.bits, "levels": self.levels,
                "normalisation": f"I({mid_code(self.levels)}) = sRGB decoding of the middle code "
                                 f"({mid_value(self.levels):.6f}) for recovered responses",
                "meta": self.meta,
                "inverse": {c: [float(v) for v in self.inverse[i]] for i, c in enumerate("RGB")}}

    def save(self, path: str | os.PathLike) -> Path:
        """Write the response as JSON, atomically (``--save-response``)."""
        from rigs.atomic import atomic_write_json

        p = Path(path)
        atomic_write_json(p, self.to_dict())
        return p

    def describe(self) -> str:
        """One phrase for the command line: name and source."""
        return f"{self.name} ({self.source})"


def response_from_dict(d: Any, *, where: str = "response") -> Response:
    """A :class:`Response` from :meth:`Response.to_dict`'s form (ResponseError on a bad one)."""
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise ResponseError(f"{where}: not an unlight response file (expected \"format\": \"{FORMAT}\")")
    inv = d.get("inverse")
    if not isinstance(inv, dict) or set(inv) != {"R", "G", "B"}:
        raise ResponseError(f"{where}: \"inverse\" must map R, G, B to tables of 256 or 65536 numbers")
    try:
        table = np.array([[float(v) for v in inv[c]] for c in "RGB"], np.float64)
    except (TypeError, ValueError):
        raise ResponseError(f"{where}: \"inverse\" tables must hold numbers") from None
    if table.ndim != 2:
        raise ResponseError(f"{where}: the R, G, B tables differ in length")
    try:
        return Response(table, str(d.get("name", "file")), f"file {Path(where).name}",
                        dict(d.get("meta") or {}))
    except ResponseError as exc:
        raise ResponseError(f"{where}: {exc}") from None


def load_response(path: str | os.PathLike) -> Response:
    """Read a response JSON file (``--response FILE.json``)."""
    from rigs.jsonio import read_json

    d = read_json(path, error=ResponseError, what="response file", max_bytes=16 * 1024 * 1024)
    return response_from_dict(d, where=str(path))


def srgb_response(levels: int = 256) -> Response:
    """The sRGB decoding as an inverse response (IEC 61966-2-1; top code → 1)."""
    z = np.arange(levels) / (levels - 1)
    return Response(srgb_decode(z), "sRGB", "IEC 61966-2-1 decoding",
                    {"note": "the standard curve; a camera's own curve differs (picture style)"})


def linear_response(levels: int = 256) -> Response:
    """A linear response (already linear data, e.g. 16-bit TIFF from a RAW converter; top → 1)."""
    return Response(np.arange(levels) / (levels - 1), "linear", "built in", {})


def named_response(name: str, levels: int) -> Response:
    """``sRGB`` or ``linear`` (case-insensitive) at ``levels``, else a response file path."""
    key = name.strip().lower()
    if key == "srgb":
        return srgb_response(levels)
    if key == "linear":
        return linear_response(levels)
    r = load_response(name)
    if r.levels != levels:
        raise ResponseError(f"{name}: a {r.bits}-bit response ({r.levels} codes) for "
                            f"{16 if levels == 65536 else 8}-bit frames")
    return r


# ---------------------------------------------------------------------------------- weights
def weights_hat_Debevec1997(levels: int = 256) -> np.ndarray:
    """Debevec & Malik 1997, Eq. 4: ``w(z) = z − z_min`` below the middle, ``z_max − z`` above
    (float64, (L,), peak 1, zero at both ends)."""
    z = np.arange(levels, dtype=np.float64)
    zmax = levels - 1
    w = np.where(z <= zmax / 2, z, zmax - z)
    return w / w.max()


def weights_Robertson2003(levels: int = 256) -> np.ndarray:
    """Robertson et al. 2003's Gaussian-like weight ``exp(−4 (z − c)² / c²)``, c = (L−1)/2,
    with the two end codes (clipped, black) set to 0."""
    z = np.arange(levels, dtype=np.float64)
    c = (levels - 1) / 2
    w = np.exp(-4.0 * (z - c) ** 2 / c ** 2)
    w[0] = w[-1] = 0.0
    return w


# ---------------------------------------------------------------------------------- sampling
def _check_stack(stack: np.ndarray, exposures: Sequence[float]) -> tuple[np.ndarray, np.ndarray, int]:
    a = np.asarray(stack)
    if a.ndim != 4 or a.shape[-1] != 3:
        raise ResponseError(f"expected an (F, H, W, 3) stack of frames, got shape {a.shape}")
    if a.dtype not in (np.uint8, np.uint16):
        raise ResponseError(f"expected 8- or 16-bit integer frames, got {a.dtype}")
    s = np.asarray([float(e) for e in exposures], np.float64)
    if s.shape != (a.shape[0],) or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise ResponseError(f"expected {a.shape[0]} positive exposures, got {list(exposures)}")
    if a.shape[0] < 2:
        raise ResponseError("a camera response cannot be recovered from one exposure: a bracket "
                            "of at least two frames is needed (or give the response)")
    if np.allclose(s, s[0], rtol=1e-6):
        raise ResponseError(f"all {a.shape[0]} frames have the same exposure: a camera response "
                            "cannot be recovered (it needs different exposures)")
    levels = 256 if a.dtype == np.uint8 else 65536
    return a, s, levels


def sample_pixels(stack: np.ndarray, n: int = 1000, *, valid: np.ndarray | None = None,
                  rng: np.random.Generator | None = None, bins: int = 100,
                  smooth_quantile: float = 0.5) -> np.ndarray:
    """Sample pixel indices spread over the scene's range of values, per channel.

    Pixels are ranked by the sum of their codes over the frames (monotone in the scene
    radiance), the range of that sum is cut into ``bins`` equal bins and up to ``n / bins``
    pixels are drawn from each, preferring smooth pixels (the 3×3 range of the middle
    frame within the smallest half: JPEG ringing and misalignment live on edges). Every
    part of the response curve is then constrained, not just the codes the scene has most
    of (Debevec & Malik 1997, Section 2.1, ask for samples "with a reasonably even
    distribution of pixel values").

    Parameters
    ----------
    stack : (F, H, W, 3) uint8/uint16
    valid : (H, W) bool, optional — pixels allowed (e.g. inside every aligned frame)

    Returns
    -------
    (3, n') int64 flat pixel indices per channel (n' ≤ n, same for every channel)
    """
    import cv2

    rng = np.random.default_rng(0) if rng is None else rng
    f, h, w, _ = stack.shape
    mid = stack[f // 2]
    ok_all = np.ones(h * w, bool) if valid is None else np.asarray(valid, bool).reshape(-1)
    out = []
    per_bin = max(1, n // bins)
    k = np.ones((5, 5), np.uint8)
    # roughness: the 5×5 range in the middle frame, largest over the channels (JPEG works in
    # 8×8 blocks and 4:2:0 chroma spreads an edge over 2 pixels: stay away from edges)
    rough = np.zeros(h * w, np.float32)
    for c in range(3):
        m = np.ascontiguousarray(mid[..., c]).astype(np.float32)
        rough = np.maximum(rough, (cv2.dilate(m, k) - cv2.erode(m, k)).reshape(-1))
    for c in range(3):
        tot = stack[..., c].astype(np.float64).sum(0).reshape(-1)
        ok = ok_all & np.isfinite(tot)
        lo, hi = tot[ok].min(initial=0), tot[ok].max(initial=0)
        edges = np.linspace(lo, hi, bins + 1)
        idx = np.clip(np.searchsorted(edges, tot, side="right") - 1, 0, bins - 1)
        picked: list[np.ndarray] = []
        for b in range(bins):
            cand = np.flatnonzero(ok & (idx == b))
            if cand.size == 0:
                continue
            r = rough[cand]
            smooth = cand[r <= np.quantile(r, smooth_quantile)] if cand.size > 2 * per_bin else cand
            take = min(per_bin, smooth.size)
            picked.append(rng.choice(smooth, take, replace=False))
        out.append(np.concatenate(picked) if picked else np.zeros(0, np.int64))
    m = min(len(o) for o in out)
    if m < 10:
        raise ResponseError(f"only {m} usable sample pixels: the frames are too small or flat "
                            "to recover a camera response")
    return np.stack([rng.permutation(o)[:m] for o in out]).astype(np.int64)


def _normalise(inv: np.ndarray, levels: int) -> np.ndarray:
    """Scale each channel so the middle code maps to :func:`mid_value` (see module docstring)."""
    m = mid_code(levels)
    return inv * (mid_value(levels) / inv[:, m:m + 1])


def _monotone(inv: np.ndarray) -> tuple[np.ndarray, int]:
    """Force a non-decreasing table (running max from the middle outwards); how many codes moved."""
    out = inv.copy()
    m = inv.shape[1] // 2
    out[:, m:] = np.maximum.accumulate(out[:, m:], axis=1)
    out[:, :m + 1] = np.minimum.accumulate(out[:, :m + 1][:, ::-1], axis=1)[:, ::-1]
    out = np.maximum(out, 0.0)
    return out, int(np.count_nonzero(np.abs(out - inv) > 1e-12 * np.abs(inv).max()))


def _to_full(table: np.ndarray, nb: int, levels: int) -> np.ndarray:
    """A table over ``nb`` bins (bin b = codes [b·L/nb, (b+1)·L/nb)) → all ``levels`` codes."""
    if nb == levels:
        return table
    centres = (np.arange(nb) + 0.5) * levels / nb - 0.5
    z = np.arange(levels)
    return np.stack([np.interp(z, centres, t) for t in table])


# ---------------------------------------------------------------------------------- Debevec
def recover_Debevec1997(stack: np.ndarray, exposures: Sequence[float], *, smoothness: float = 200.0,
                        samples: int = 3000, valid: np.ndarray | None = None,
                        rng: np.random.Generator | None = None) -> Response:
    """Recover the inverse response by Debevec & Malik 1997 (sparse least squares, per channel).

    Parameters
    ----------
    stack : (F, H, W, 3) uint8 or uint16 — the aligned bracket (F ≥ 2, different exposures)
    exposures : (F,) relative exposures ``s_j = t × ISO/100 / N²`` (any common scale)
    smoothness : λ of Debevec & Malik's Eq. 3, relative to 256 levels (the second-difference
        operator is rescaled for 16-bit files binned to :data:`SOLVE_LEVELS`)
    samples : sample pixels per channel (:func:`sample_pixels`)
    valid : (H, W) bool, optional — pixels usable for samples

    Returns
    -------
    Response (normalised, see the module docstring); ``meta`` has λ, the sample count and the
    rms log residual of the fit.

    Raises
    ------
    ResponseError — one frame, equal exposures, too few samples
    """
    from scipy.sparse import coo_matrix, diags

    a, s, levels = _check_stack(stack, exposures)
    f = a.shape[0]
    nb = min(levels, SOLVE_LEVELS)
    idx = sample_pixels(a, samples, valid=valid, rng=rng)
    wz = weights_hat_Debevec1997(nb)
    # a small floor keeps the end codes constrained by their neighbours (g stays defined)
    wz_fit = np.maximum(wz, 1.0 / nb)
    tables = np.empty((3, nb))
    resid = []
    flat = a.reshape(f, -1, 3)
    for c in range(3):
        z = flat[:, idx[c], c].astype(np.int64)  # (F, N)
        if nb != levels:
            z = z * nb // levels
        n = z.shape[1]
        # rows: F·N data equations, 1 normalisation, nb−2 smoothness
        rows, cols, vals, rhs = [], [], [], []
        r = np.arange(f * n)
        wij = wz_fit[z.reshape(-1)]
        rows += [r, r]
        cols += [z.reshape(-1), nb + np.tile(np.arange(n), f)]
        vals += [wij, -wij]
        rhs.append(wij * np.repeat(np.log(s), n))
        k = f * n
        rows.append(np.array([k]))
        cols.append(np.array([nb // 2]))
        vals.append(np.array([1.0]))
        rhs.append(np.array([0.0]))
        k += 1
        zz = np.arange(1, nb - 1)
        lam = smoothness * (nb / 256.0) ** 2  # same curvature penalty per unit of code range
        rr = k + np.arange(zz.size)
        for off, coef in ((-1, 1.0), (0, -2.0), (1, 1.0)):
            rows.append(rr)
            cols.append(zz + off)
            vals.append(lam * wz[zz] * coef)
        rhs.append(np.zeros(zz.size))
        A = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(k + zz.size, nb + n)).tocsr()
        b = np.concatenate(rhs)
        # normal equations, with the N log-radiances eliminated (their block is diagonal: each
        # data row has one): an exact dense L×L solve, much faster than LSQR on this stiff system
        ata = (A.T @ A).tocsr()
        atb = A.T @ b
        d = ata.diagonal()[nb:]
        age = ata[:nb, nb:]
        schur = ata[:nb, :nb].toarray() - (age @ diags(1.0 / d) @ age.T).toarray()
        g = np.linalg.solve(schur, atb[:nb] - age @ (atb[nb:] / d))
        lnE = (atb[nb:] - age.T @ g) / d
        res = (g[z] - lnE[None, :] - np.log(s)[:, None])
        good = wz[z] > 0.1
        resid.append(float(np.sqrt(np.mean(res[good] ** 2))) if good.any() else float("nan"))
        tables[c] = g
    inv = _to_full(np.exp(tables - tables[:, nb // 2: nb // 2 + 1]), nb, levels)
    inv, moved = _monotone(inv)
    inv = _normalise(inv, levels)
    return Response(inv, "Debevec 1997", "recovered from the bracket",
                    {"method": "Debevec-Malik 1997 (sparse least squares)", "smoothness": smoothness,
                     "samples": int(idx.shape[1]), "frames": int(f), "solve_levels": nb,
                     "rms_log_residual": resid, "codes_made_monotone": moved,
                     "exposures": [float(v) for v in s]})


# ---------------------------------------------------------------------------------- Robertson
def recover_Robertson2003(stack: np.ndarray, exposures: Sequence[float], *, max_iterations: int = 60,
                          tolerance: float = 1e-4, max_pixels: int = 200_000, smoothness: float = 1000.0,
                          valid: np.ndarray | None = None,
                          rng: np.random.Generator | None = None) -> Response:
    """Recover the inverse response by Robertson, Borman & Stevenson 2003 (iterative ML).

    Starting from a linear ``I``, alternate the radiance estimate (Robertson et al. 2003,
    Eq. 7) ``E_i = Σ_j w(Z_ij) s_j I(Z_ij) / Σ_j w(Z_ij) s_j²`` and the response update
    (Eq. 10) ``I(m) = mean of E_i s_j over the samples with Z_ij = m``, renormalising
    ``I`` at the middle code each time, until the largest relative change of ``I`` over the
    codes in use is below ``tolerance``. Codes never observed are interpolated between
    their observed neighbours. Uses up to ``max_pixels`` pixels (a random subsample).

    One addition to the paper: after each update ``ln I`` is smoothed with Debevec's
    second-difference penalty (``smoothness`` λ, weights = the weighted code counts; 0
    turns it off). Without it the ML estimate is not unique for exposures in exact
    geometric steps — any wiggle of ``ln I`` periodic in log exposure with the step as its
    period is invisible to the data (OpenCV's CalibrateRobertson shows it: 10–20 % ripples
    on a 2-stop bracket) — and brackets are shot in exact steps.

    Returns
    -------
    Response (normalised); ``meta`` has the iterations and the final change.
    """
    a, s, levels = _check_stack(stack, exposures)
    f = a.shape[0]
    rng = np.random.default_rng(0) if rng is None else rng
    flat = a.reshape(f, -1, 3)
    pix = np.arange(flat.shape[1])
    if valid is not None:
        pix = pix[np.asarray(valid, bool).reshape(-1)]
    if pix.size > max_pixels:
        pix = np.sort(rng.choice(pix, max_pixels, replace=False))
    if pix.size < 10:
        raise ResponseError("too few usable pixels to recover a camera response")
    w = weights_Robertson2003(levels)
    m0 = mid_code(levels)
    inv = np.empty((3, levels))
    iters, change = [], []
    for c in range(3):
        z = flat[:, pix, c].astype(np.int64)  # (F, P)
        wz = w[z]
        cur = np.arange(levels, dtype=np.float64) / (levels - 1) + 1e-6
        cur *= 1.0 / cur[m0]
        counts = np.bincount(z.reshape(-1), minlength=levels)
        seen = counts > 0
        it, delta = 0, np.inf
        for it in range(1, max_iterations + 1):
            num = (wz * s[:, None] * cur[z]).sum(0)
            den = (wz * (s ** 2)[:, None]).sum(0)
            E = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
            ok = np.isfinite(E)
            es = (E[None, :] * s[:, None])
            zs = z[:, ok].reshape(-1)
            sums = np.bincount(zs, weights=es[:, ok].reshape(-1), minlength=levels)
            cnt = np.bincount(zs, minlength=levels)
            new = cur.copy()
            have = cnt > 0
            new[have] = sums[have] / cnt[have]
            if have.sum() >= 2:
                new[~have] = np.interp(np.flatnonzero(~have), np.flatnonzero(have), new[have])
            if not new[m0] > 0:
                raise ResponseError("Robertson 2003: the middle code is never observed with a "
                                    "usable exposure: the response cannot be normalised")
            new /= new[m0]
            if smoothness > 0:
                new = _smooth_log(new, np.bincount(z.reshape(-1), weights=wz.reshape(-1),
                                                   minlength=levels), smoothness)
            delta = float(np.max(np.abs(new[seen] - cur[seen]) / np.maximum(cur[seen], 1e-9)))
            cur = new
            if delta < tolerance:
                break
        iters.append(it)
        change.append(delta)
        inv[c] = cur
    inv, moved = _monotone(inv)
    inv = _normalise(inv, levels)
    return Response(inv, "Robertson 2003", "recovered from the bracket",
                    {"method": "Robertson-Borman-Stevenson 2003 (iterative ML)", "iterations": iters,
                     "smoothness": smoothness,
                     "final_change": change, "pixels": int(pix.size), "frames": int(f),
                     "codes_made_monotone": moved, "exposures": [float(v) for v in s]})


def _smooth_log(inv: np.ndarray, weight: np.ndarray, lam: float) -> np.ndarray:
    """Whittaker smoother of ``ln inv``: argmin Σ c_m (y_m − ln I_m)² + λ Σ (Δ² y)² (c = weight)."""
    from scipy.sparse import diags
    from scipy.sparse.linalg import spsolve

    n = inv.size
    y = np.log(np.maximum(inv, 1e-12))
    c = weight / max(float(weight.max()), 1e-12)
    c = np.maximum(c, 1e-6)
    d2 = diags([np.ones(n - 2), -2 * np.ones(n - 2), np.ones(n - 2)], [0, 1, 2], shape=(n - 2, n))
    lam_n = lam * (n / 256.0) ** 4
    A = (diags(c) + lam_n * (d2.T @ d2)).tocsc()
    return np.exp(spsolve(A, c * y))


METHODS = {"debevec": recover_Debevec1997, "robertson": recover_Robertson2003}


def recover_response(stack: np.ndarray, exposures: Sequence[float], method: str = "debevec",
                     **kw) -> Response:
    """Dispatch to :func:`recover_Debevec1997` or :func:`recover_Robertson2003` by name."""
    try:
        fn = METHODS[method.lower()]
    except KeyError:
        raise ResponseError(f"unknown response method {method!r} (known: {', '.join(METHODS)})") from None
    return fn(stack, exposures, **kw)
