"""Filling texels no photo sees (confidence 0) — for display and inter-reflection only.

Unseen texels (the back of a column, the ground under the cameras) are never *solved*: their
confidence stays 0 and the output says so. They still light the scene by inter-reflection,
so during the solve and in ``albedo.exr`` they take a smooth guess from the seen texels:
push-pull (Gortler et al. 1996): average the seen texels down a pyramid, then pull the
coarse averages back up into the holes.

Public objects
--------------
- :func:`push_pull_fill`

References
----------
Gortler, S. J., Grzeszczuk, R., Szeliski, R., Cohen, M. F. (1996). The Lumigraph.
SIGGRAPH '96, 43–54. https://doi.org/10.1145/237170.237200
"""

from __future__ import annotations

import numpy as np


def push_pull_fill(image: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill ``image`` where ``known`` is False from the known texels.

    Parameters
    ----------
    image : (H, W, C) float
    known : (H, W) bool

    Returns
    -------
    (H, W, C) same dtype; known texels unchanged. All-unknown input is returned as is.
    """
    img = np.asarray(image)
    k = np.asarray(known, dtype=bool)
    if k.all() or not k.any():
        return img.copy()
    out = _fill(img.astype(np.float64), k.astype(np.float64))
    res = np.where(k[..., None], img, out)
    return res.astype(img.dtype, copy=False)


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
