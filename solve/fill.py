"""Filling texels no photo sees (confidence 0) — for display and inter-reflection only.

Unseen texels (the back of a column, the ground under the cameras) are never *solved*: their
confidence stays 0 and the output says so. They still light the scene by inter-reflection,
so during the solve and in ``albedo.exr`` they take a smooth guess from the seen texels:
push-pull (Gortler et al. 1996): average the seen texels down a pyramid, then pull the
coarse averages back up into the holes.

Public objects
--------------
- :func:`push_pull_fill`
- :func:`push_pull_fill_banded` (the same, in place, in bands: an atlas on disk)

References
----------
Gortler, S. J., Grzeszczuk, R., Szeliski, R., Cohen, M. F. (1996). The Lumigraph.
SIGGRAPH '96, 43–54. https://doi.org/10.1145/237170.237200
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def push_pull_fill(image: np.ndarray, known: np.ndarray, *, inplace: bool = False) -> np.ndarray:
    """Fill ``image`` where ``known`` is False from the known texels.

    Parameters
    ----------
    image : (H, W, C) float
    known : (H, W) bool
    inplace : write the filled texels into ``image`` itself (no texture-sized copy)

    Returns
    -------
    (H, W, C) same dtype; known texels unchanged. All-unknown input is returned as is.

    Memory: the first level is done in place, in row strips; the pyramid below it (a quarter
    of the texels and less) in float64 — about 14 bytes per texel of RGB beyond the image,
    so that a 16k² atlas can be filled.
    """
    img = np.asarray(image)
    k = np.asarray(known, dtype=bool)
    out = img if inplace else img.copy()
    if k.all() or not k.any():
        return out
    h, wd = k.shape
    ch = img.shape[2]
    ph, pw = (h + 1) // 2, (wd + 1) // 2
    # push: 2×2 sums of the known texels (odd sizes: the missing row/column has weight 0)
    ws, isum = _known_sums(k, img, (ph, pw))
    with np.errstate(invalid="ignore", divide="ignore"):
        coarse = np.where(ws[..., None] > 0, isum / ws[..., None], 0.0)
    del isum
    coarse = _fill(coarse, np.minimum(ws, 1.0))
    # pull: nearest upsampling of the filled coarse level into the holes, strip by strip
    rows = max(2, (1 << 22) // max(wd * ch, 1) // 2 * 2)
    cols = np.arange(wd) // 2
    for r0 in range(0, h, rows):
        r1 = min(h, r0 + rows)
        hole = ~k[r0:r1]
        if hole.any():
            up = coarse[np.arange(r0, r1) // 2][:, cols]
            out[r0:r1][hole] = up[hole].astype(out.dtype, copy=False)
    return out


def _known_sums(k: np.ndarray, img: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The first level's push: per 2×2 block, the count of known texels and the sum of their
    values (odd sizes: the missing row/column counts 0), as float64 arrays of ``shape``."""
    ws = np.zeros(shape)
    isum = np.zeros(shape + (img.shape[2],))
    for dy in (0, 1):
        for dx in (0, 1):
            sk = k[dy::2, dx::2]
            a, b = sk.shape
            ws[:a, :b] += sk
            for c in range(img.shape[2]):
                isum[:a, :b, c] += np.where(sk, img[dy::2, dx::2, c], 0.0)
    return ws, isum


def _fill(img: np.ndarray, w: np.ndarray) -> np.ndarray:
    h, wd = w.shape
    if h == 1 and wd == 1:
        return img
    # push: 2×2 weighted averages (odd sizes padded by edge replication, weight 0)
    ph, pw = h + (h % 2), wd + (wd % 2)
    ip = np.zeros((ph, pw, img.shape[2]))
    wp = np.zeros((ph, pw))
    ip[:h, :wd] = img * w[..., None]
    wp[:h, :wd] = w
    ws = wp.reshape(ph // 2, 2, pw // 2, 2).sum(axis=(1, 3))
    isum = ip.reshape(ph // 2, 2, pw // 2, 2, -1).sum(axis=(1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        coarse = np.where(ws[..., None] > 0, isum / ws[..., None], 0.0)
    coarse = _fill(coarse, np.minimum(ws, 1.0))
    # pull: nearest upsampling of the filled coarse level into the holes
    up = np.repeat(np.repeat(coarse, 2, axis=0), 2, axis=1)[:h, :wd]
    wc = np.clip(w, 0, 1)[..., None]
    with np.errstate(invalid="ignore", divide="ignore"):
        base = np.where(w[..., None] > 0, img, 0.0)
    return base * wc + up * (1 - wc)


#: a pyramid level of at most this many texels is filled in memory (:func:`_fill`); larger
#: levels live in memory-mapped scratch files and are swept in bands of rows
SMALL_LEVEL = 1 << 22


def push_pull_fill_banded(image: np.ndarray, known, *, scratch: str | os.PathLike | None = None,
                          band: int = 1024, small: int = SMALL_LEVEL) -> None:
    """:func:`push_pull_fill` in place, in bands of rows: the same result, with memory bounded
    by a band (and the levels of at most ``small`` texels), not by the image.

    Parameters
    ----------
    image : (H, W, C) float array, e.g. an ``np.memmap`` of the atlas; filled in place
    known : (H, W) bool array(-like), or a callable ``known(r0, r1)`` → (r1 − r0, W) bool for
        rows r0…r1 (so that a caller holding the known texels as sorted ids needs no mask)
    scratch : folder for the pyramid levels larger than ``small`` texels (float64, memory-
        mapped; removed before returning); None: the system's temporary folder
    band : rows of ``image`` read at once (rounded up to even)

    The levels are computed with exactly the operations of :func:`push_pull_fill` (the first
    level's 2×2 sums of the known texels, then :func:`_fill`'s weighted 2×2 averages, whose
    weights are 0 or 1 at every level), each on a band of whole 2×2 blocks, so the result is
    :func:`push_pull_fill`'s (tests/test_voxel_fill.py).
    """
    import shutil
    import tempfile

    h, wd, ch = image.shape
    band = max(2, band + (band % 2))
    kfn = known if callable(known) else (lambda r0, r1: np.asarray(known[r0:r1], dtype=bool))
    ph, pw = (h + 1) // 2, (wd + 1) // 2
    tmp = Path(tempfile.mkdtemp(prefix="fill-", dir=scratch))
    try:
        img1, w1 = _level(tmp, 1, (ph, pw, ch), small)
        n_known = 0
        for r0 in range(0, h, band):
            r1 = min(h, r0 + band)
            k = kfn(r0, r1)
            n_known += int(k.sum())
            img = image[r0:r1]
            ws, isum = _known_sums(k, img, ((r1 - r0 + 1) // 2, pw))
            with np.errstate(invalid="ignore", divide="ignore"):
                img1[r0 // 2:r0 // 2 + len(ws)] = np.where(ws[..., None] > 0, isum / ws[..., None], 0.0)
            w1[r0 // 2:r0 // 2 + len(ws)] = np.minimum(ws, 1.0)
        if n_known == 0 or n_known == h * wd:
            return
        _fill_level(img1, w1, tmp, 2, band, small)
        cols = np.arange(wd) // 2
        for r0 in range(0, h, band):
            r1 = min(h, r0 + band)
            hole = ~kfn(r0, r1)
            if hole.any():
                up = np.asarray(img1[r0 // 2:(r1 + 1) // 2])[np.arange(r1 - r0) // 2 + (r0 % 2)][:, cols]
                blk = image[r0:r1]
                blk[hole] = up[hole].astype(image.dtype, copy=False)
                image[r0:r1] = blk
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _level(folder: Path, i: int, shape: tuple[int, int, int], small: int) -> tuple[np.ndarray, np.ndarray]:
    """A pyramid level's image (float64) and binary weights (float32: 0/1 exact), in memory
    when it has at most ``small`` texels, else memory-mapped in ``folder``."""
    if shape[0] * shape[1] <= small:
        return np.zeros(shape), np.zeros(shape[:2], np.float32)
    return (np.lib.format.open_memmap(folder / f"level{i}_img.npy", "w+", np.float64, shape),
            np.lib.format.open_memmap(folder / f"level{i}_w.npy", "w+", np.float32, shape[:2]))


def _fill_level(img: np.ndarray, w: np.ndarray, folder: Path, i: int, band: int, small: int) -> None:
    """:func:`_fill` of one level in place: in memory when small, else in bands (the next level
    in ``folder``)."""
    h, wd, ch = img.shape
    if h * wd <= small:
        img[:] = _fill(np.asarray(img), np.asarray(w, dtype=np.float64))
        return
    if h == 1 and wd == 1:
        return
    nh, nw = (h + 1) // 2, (wd + 1) // 2
    img2, w2 = _level(folder, i, (nh, nw, ch), small)
    for r0 in range(0, h, band):
        r1 = min(h, r0 + band)
        n = r1 - r0
        pr, pc = n + (n % 2), wd + (wd % 2)
        wb = np.asarray(w[r0:r1], dtype=np.float64)
        ip = np.zeros((pr, pc, ch))
        wp = np.zeros((pr, pc))
        ip[:n, :wd] = np.asarray(img[r0:r1]) * wb[..., None]
        wp[:n, :wd] = wb
        ws = wp.reshape(pr // 2, 2, pc // 2, 2).sum(axis=(1, 3))
        isum = ip.reshape(pr // 2, 2, pc // 2, 2, -1).sum(axis=(1, 3))
        with np.errstate(invalid="ignore", divide="ignore"):
            img2[r0 // 2:r0 // 2 + pr // 2] = np.where(ws[..., None] > 0, isum / ws[..., None], 0.0)
        w2[r0 // 2:r0 // 2 + pr // 2] = np.minimum(ws, 1.0)
    _fill_level(img2, w2, folder, i + 1, band, small)
    for r0 in range(0, h, band):
        r1 = min(h, r0 + band)
        c2 = np.asarray(img2[r0 // 2:(r1 + 1) // 2])
        up = np.repeat(np.repeat(c2, 2, axis=0), 2, axis=1)[:r1 - r0, :wd]
        wb = np.asarray(w[r0:r1], dtype=np.float64)
        wc = np.clip(wb, 0, 1)[..., None]
        blk = np.asarray(img[r0:r1])
        with np.errstate(invalid="ignore", divide="ignore"):
            base = np.where(wb[..., None] > 0, blk, 0.0)
        img[r0:r1] = base * wc + up * (1 - wc)
