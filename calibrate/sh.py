"""Real spherical harmonics and the cosine convolution of an environment map.

The irradiance a surface of normal n receives from an environment L is the convolution of L
with the clamped cosine; in spherical harmonics it is diagonal (Ramamoorthi & Hanrahan 2001,
Eqs. 7–9): E(n) = Σ_lm Â_l L_lm Y_lm(n) with Â_0 = π, Â_1 = 2π/3, Â_l = 0 for odd l > 1 and,
for even l, Â_l = 2π (−1)^(l/2 − 1) / ((l + 2)(l − 1)) · l! / (2^l ((l/2)!)²). Â_l falls
like l^−5/2, so an order-8 expansion reproduces E of a sky with a sharp horizon to ~0.1 %
(tests/test_lighting_sh.py checks it against brute-force integration). A Lambertian surface
of albedo ρ then has radiance ρ E / π.

Directions are world-frame unit vectors; the polar axis is +Y (θ = arccos y), φ = atan2(x, −z),
the env-map convention of :mod:`rigs.lighting` (any fixed convention would do: projection and
evaluation use the same one).

Public objects
--------------
- :func:`sh_basis` (dirs (N, 3), lmax) → (N, (lmax+1)²)
- :func:`project_env` (env, lmax) → coefficients ((lmax+1)², C)
- :func:`cosine_lobe` (lmax) → Â_l, :func:`irradiance` (coeffs, normals) → (N, C)

References
----------
Ramamoorthi, R., Hanrahan, P. (2001). An efficient representation for irradiance environment
maps. SIGGRAPH 2001, 497–500. doi:10.1145/383259.383317
"""

from __future__ import annotations

import math

import numpy as np

from rigs.lighting import env_directions, env_solid_angles


def sh_basis(dirs: np.ndarray, lmax: int) -> np.ndarray:
    """Orthonormal real SH Y_lm (index l² + l + m) at unit directions (N, 3) → (N, (lmax+1)²)."""
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    ct = np.clip(d[:, 1], -1, 1)
    st = np.sqrt(np.maximum(0.0, 1 - ct * ct))
    phi = np.arctan2(d[:, 0], -d[:, 2])
    n = len(d)
    out = np.zeros((n, (lmax + 1) ** 2))
    # associated Legendre P_l^m(ct) by the standard stable recursions (no Condon–Shortley)
    P = {}
    pmm = np.ones(n)
    for m in range(lmax + 1):
        if m > 0:
            pmm = pmm * (2 * m - 1) * st
        P[(m, m)] = pmm
        if m + 1 <= lmax:
            P[(m + 1, m)] = ct * (2 * m + 1) * pmm
        for l in range(m + 2, lmax + 1):
            P[(l, m)] = ((2 * l - 1) * ct * P[(l - 1, m)] - (l + m - 1) * P[(l - 2, m)]) / (l - m)
    for l in range(lmax + 1):
        for m in range(0, l + 1):
            k = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - m) / math.factorial(l + m))
            if m == 0:
                out[:, l * l + l] = k * P[(l, 0)]
            else:
                out[:, l * l + l + m] = math.sqrt(2) * k * np.cos(m * phi) * P[(l, m)]
                out[:, l * l + l - m] = math.sqrt(2) * k * np.sin(m * phi) * P[(l, m)]
    return out


def project_env(env: np.ndarray, lmax: int = 8, *, max_width: int = 256) -> np.ndarray:
    """SH coefficients ((lmax+1)², C) of an equirectangular env map (Mitsuba envmap
    convention), integrating over pixel solid angles; the map is first area-averaged to at
    most ``max_width`` columns (the cosine lobe needs no more)."""
    import cv2

    a = np.asarray(env, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    h, w = a.shape[:2]
    if w > max_width:
        nw = max_width
        nh = max(4, int(round((h - 1) * nw / w)) + 1)
        a = cv2.resize(a, (nw, nh), interpolation=cv2.INTER_AREA)
        if a.ndim == 2:
            a = a[..., None]
        h, w = a.shape[:2]
    dirs = env_directions(w, h).reshape(-1, 3)
    dw = np.broadcast_to(env_solid_angles(w, h), (h, w)).reshape(-1)
    Y = sh_basis(dirs, lmax)
    return (Y * dw[:, None]).T @ a.reshape(-1, a.shape[2]).astype(np.float64)


def cosine_lobe(lmax: int) -> np.ndarray:
    """Â_l, l = 0 … lmax (Ramamoorthi & Hanrahan 2001, Eq. 9)."""
    a = np.zeros(lmax + 1)
    for l in range(lmax + 1):
        if l == 0:
            a[l] = math.pi
        elif l == 1:
            a[l] = 2 * math.pi / 3
        elif l % 2 == 0:
            a[l] = (2 * math.pi * (-1) ** (l // 2 - 1) / ((l + 2) * (l - 1))
                    * math.factorial(l) / (2 ** l * math.factorial(l // 2) ** 2))
    return a


def irradiance(coeffs: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Irradiance E(n) (N, C) from SH coefficients ((lmax+1)², C) at unit normals (N, 3)."""
    c = np.asarray(coeffs, dtype=np.float64)
    lmax = int(round(math.sqrt(c.shape[0]))) - 1
    A = cosine_lobe(lmax)
    scale = np.concatenate([[A[l]] * (2 * l + 1) for l in range(lmax + 1)])
    return sh_basis(normals, lmax) @ (c * scale[:, None])


def irradiance_brute(env: np.ndarray, normals: np.ndarray, *, max_width: int = 128) -> np.ndarray:
    """Reference: E(n) = Σ L(ω) max(0, n·ω) dΩ over a downsampled map (for tests)."""
    import cv2

    a = np.asarray(env, dtype=np.float32)
    h, w = a.shape[:2]
    if w > max_width:
        nh = max(4, int(round((h - 1) * max_width / w)) + 1)
        a = cv2.resize(a, (max_width, nh), interpolation=cv2.INTER_AREA)
        h, w = a.shape[:2]
    dirs = env_directions(w, h).reshape(-1, 3)
    dw = np.broadcast_to(env_solid_angles(w, h), (h, w)).reshape(-1)
    cosv = np.maximum(0, np.asarray(normals, np.float64) @ dirs.T)
    return cosv @ (a.reshape(-1, 3).astype(np.float64) * dw[:, None])
