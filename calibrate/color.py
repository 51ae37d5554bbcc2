"""Camera colour → linear Rec.709, the colour convention of docs/conventions.md.

docs/conventions.md ("HDR images"): colour is *colorimetric, not white-balanced*: camera RGB → CIE XYZ
through the inverse of the DNG ``ColorMatrix1`` (XYZ → camera, calibration illuminant D65),
then XYZ → linear Rec.709 (D65), the whole product scaled by one scalar so that the camera's
D65 white with G = 1 maps to R = G = B = 1 (the *green-preserving* convention). AsShotNeutral
is recorded, never applied. All arithmetic is float64 (matrices) / float32 (pixels); no
integer white balance anywhere (LibRaw's 16-bit integer WB clips highlights).

Derivation of the scale: let ``w`` be the XYZ of D65 with Y = 1 and ``n = CM·w`` the camera
response to it. With ``M = s · XYZ→709 · CM⁻¹`` and the camera white normalised to G = 1,
``M · n / n_G = s · (XYZ→709 · w) / n_G = s / n_G · (1, 1, 1)``, so ``s = n_G``.

Public objects
--------------
- :data:`XYZ_TO_REC709`, :data:`REC709_TO_XYZ`, :data:`D65_XYZ` (computed from the Rec.709
  chromaticities written in every EXR header, so the two can never disagree)
- :data:`REC709_LUMINANCE` (the BT.709 luma weights, every stage's luminance) and
  :func:`luminance`
- :func:`camera_to_rec709` (3×3 from a ColorMatrix), :func:`rec709_to_camera` (its inverse,
  used by the sensor model in ``sim``), :func:`camera_neutral` (the D65 camera white)
- :func:`apply_matrix` (float32 (H, W, 3) × 3×3, in row chunks)

References
----------
- Adobe, *Digital Negative (DNG) Specification* 1.4.0.0 (2012), chapter 6, "Mapping Camera
  Color Space to CIE XYZ Space".
- ITU-R BT.709-6 (2015), primaries and D65 white point.
"""

from __future__ import annotations

import numpy as np

from calibrate.exr import REC709_CHROMATICITIES
from rigs.errors import CalibrateError


class ColorError(CalibrateError):
    """A colour matrix that cannot be used (wrong shape, singular, not finite)."""


def _rgb_to_xyz_from_chromaticities(c: tuple[float, ...]) -> np.ndarray:
    rx, ry, gx, gy, bx, by, wx, wy = c
    prim = np.array([[rx / ry, gx / gy, bx / by],
                     [1.0, 1.0, 1.0],
                     [(1 - rx - ry) / ry, (1 - gx - gy) / gy, (1 - bx - by) / by]])
    white = np.array([wx / wy, 1.0, (1 - wx - wy) / wy])
    scale = np.linalg.solve(prim, white)
    return prim * scale[None, :]


REC709_TO_XYZ: np.ndarray = _rgb_to_xyz_from_chromaticities(REC709_CHROMATICITIES)
XYZ_TO_REC709: np.ndarray = np.linalg.inv(REC709_TO_XYZ)
_wx, _wy = REC709_CHROMATICITIES[6], REC709_CHROMATICITIES[7]
#: CIE XYZ of the D65 white point, Y = 1 (x = 0.3127, y = 0.3290 as in BT.709).
D65_XYZ: np.ndarray = np.array([_wx / _wy, 1.0, (1 - _wx - _wy) / _wy])
#: Relative luminance Y of linear Rec.709 RGB: ITU-R BT.709-6 Item 3.2, Y = 0.2126 R +
#: 0.7152 G + 0.0722 B (the Y row of :data:`REC709_TO_XYZ`, rounded to 4 places as the
#: standard prints it). The one copy every stage uses.
REC709_LUMINANCE: np.ndarray = np.array([0.2126, 0.7152, 0.0722])
REC709_LUMINANCE.flags.writeable = False


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec.709 luminance ``(...)`` float32 of a linear ``(..., 3)`` image (float32 math)."""
    return np.asarray(rgb, dtype=np.float32) @ REC709_LUMINANCE.astype(np.float32)


def _as_color_matrix(color_matrix) -> np.ndarray:
    cm = np.asarray(color_matrix, dtype=np.float64)
    if cm.shape == (9,):
        cm = cm.reshape(3, 3)
    if cm.shape == (4, 3):  # LibRaw's rgb_xyz_matrix: 4 rows, the 4th unused for RGB cameras
        cm = cm[:3]
    if cm.shape != (3, 3):
        raise ColorError(f"colour matrix: expected 3×3 (XYZ → camera), got shape {cm.shape}")
    if not np.all(np.isfinite(cm)) or abs(np.linalg.det(cm)) < 1e-9:
        raise ColorError("colour matrix is singular or not finite (all zero: the file has none)")
    return cm


def camera_neutral(color_matrix) -> np.ndarray:
    """The camera's response to D65 white, normalised to G = 1 (shape (3,), float64).

    This is the AsShotNeutral a camera would record under D65.
    """
    cm = _as_color_matrix(color_matrix)
    n = cm @ D65_XYZ
    return n / n[1]


def camera_to_rec709(color_matrix) -> np.ndarray:
    """The 3×3 matrix taking camera RGB (normalised HDR units) to linear Rec.709.

    Parameters
    ----------
    color_matrix : (3, 3) or (4, 3) or (9,) array
        DNG ``ColorMatrix1``: XYZ → camera under D65 (LibRaw: ``rgb_xyz_matrix``).

    Returns
    -------
    (3, 3) float64
        ``M = n_G · XYZ→709 · CM⁻¹`` with ``n = CM · D65``; ``M @ camera_neutral(CM) = 1``.
    """
    cm = _as_color_matrix(color_matrix)
    s = (cm @ D65_XYZ)[1]
    return s * (XYZ_TO_REC709 @ np.linalg.inv(cm))


def rec709_to_camera(color_matrix) -> np.ndarray:
    """The exact inverse of :func:`camera_to_rec709` (what a camera sees of Rec.709 radiance)."""
    cm = _as_color_matrix(color_matrix)
    s = (cm @ D65_XYZ)[1]
    return (cm @ REC709_TO_XYZ) / s


def apply_matrix(image: np.ndarray, matrix: np.ndarray, *, out: np.ndarray | None = None,
                 rows: int = 512) -> np.ndarray:
    """``out[..., i] = Σ_j matrix[i, j] · image[..., j]`` for an (H, W, 3) float32 image.

    Works in row chunks so that no full-size float64 temporary is made; ``out`` may be
    ``image`` itself (in place).
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ColorError(f"expected an (H, W, 3) image, got shape {img.shape}")
    m = np.asarray(matrix, dtype=np.float32)
    if out is None:
        out = np.empty(img.shape, dtype=np.float32)
    for r0 in range(0, img.shape[0], rows):
        blk = img[r0:r0 + rows].astype(np.float32, copy=False)
        res = blk @ m.T
        out[r0:r0 + rows] = res
    return out
