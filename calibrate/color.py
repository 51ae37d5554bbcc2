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
- :func:`dng_color_matrix` (DNG 1.4 chapter 6: two illuminants interpolated in mired at the
  scene white, ForwardMatrix, AnalogBalance, CameraCalibration; CCT and the Bradford
  adaptation from colour-science), :data:`DNG_ILLUMINANT_CCT`

The Rec.709 matrices stay hand-computed here (from the header chromaticities): importing
colour-science costs seconds at every command start and every HDR merge needs them;
tests/test_colour.py checks that they equal colour-science's.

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


# --------------------------------------------------------------------------- DNG chapter 6

#: CalibrationIlluminant code → correlated colour temperature (K), as the Adobe DNG SDK maps
#: them (dng_camera_profile.cpp, IlluminantToTemperature)
DNG_ILLUMINANT_CCT: dict[int, float] = {
    17: 2850.0, 3: 2850.0, 24: 3200.0, 23: 5000.0, 20: 5500.0, 1: 5500.0, 9: 5500.0, 4: 5500.0,
    18: 5500.0, 21: 6500.0, 19: 6500.0, 10: 6500.0, 22: 7500.0, 11: 7500.0,
    12: (5700.0 + 7100.0) / 2, 13: (4600.0 + 5500.0) / 2, 14: (3800.0 + 4500.0) / 2,
    2: (3800.0 + 4500.0) / 2, 15: (3250.0 + 3800.0) / 2, 16: (2600.0 + 3250.0) / 2,
}


def _xy_to_cct(xy) -> float:
    import colour

    uv = colour.xy_to_UCS_uv(np.asarray(xy, np.float64))
    return float(colour.temperature.uv_to_CCT(uv, method="Robertson 1968")[0])


def dng_color_matrix(cm1, illuminant_1: int | None, cm2=None, illuminant_2: int | None = None, *,
                     as_shot_neutral=None, analog_balance=None, camera_calibration_1=None,
                     camera_calibration_2=None, forward_matrix_1=None, forward_matrix_2=None,
                     iterations: int = 20) -> tuple[np.ndarray, dict]:
    """XYZ → camera for the scene, as the DNG specification (1.4, chapter 6) maps camera colour.

    ``CM = AB · CC · ColorMatrix`` per calibration illuminant; with two, they are interpolated
    linearly in inverse CCT (mired) at the scene white, found by iterating: guess a white, take
    the matrix there, the white is then ``CM⁻¹ · AsShotNeutral`` (xy → CCT, Robertson 1968 via
    colour-science), until it stops moving; outside the two illuminants the nearer matrix is
    used. With ForwardMatrix (interpolated the same way) camera → XYZ is the spec's
    ``FM · diag(1/ReferenceNeutral) · (AB · CC)⁻¹``, which lands on D50: it is adapted back
    (linear Bradford, colour-science) from D50 to the scene white, so the result stays
    colorimetric (docs/conventions.md), and its inverse is returned.

    Returns
    -------
    (3, 3) XYZ → camera, and info: ``cct_k`` (scene white, None when not needed),
    ``weight_1`` (the weight of matrix 1), ``forward_matrix`` (bool).
    """
    def m3(v):
        return None if v is None else np.asarray(v, np.float64).reshape(3, 3)

    c1, c2 = _as_color_matrix(cm1), (None if cm2 is None else _as_color_matrix(cm2))
    ab = np.eye(3) if analog_balance is None else np.diag(np.asarray(analog_balance, np.float64).reshape(3))
    cc1 = np.eye(3) if camera_calibration_1 is None else m3(camera_calibration_1)
    cc2 = np.eye(3) if camera_calibration_2 is None else m3(camera_calibration_2)
    fm1, fm2 = m3(forward_matrix_1), m3(forward_matrix_2)
    t1 = DNG_ILLUMINANT_CCT.get(int(illuminant_1 or 0))
    t2 = DNG_ILLUMINANT_CCT.get(int(illuminant_2 or 0)) if c2 is not None else None
    neutral = None if as_shot_neutral is None else np.asarray(as_shot_neutral, np.float64).reshape(3)
    info: dict = {"cct_k": None, "weight_1": 1.0, "forward_matrix": fm1 is not None}
    two = c2 is not None and t1 is not None and t2 is not None and t1 != t2

    def weight(cct: float) -> float:
        if not two:
            return 1.0
        lo, hi = (t1, t2) if t1 < t2 else (t2, t1)  # type: ignore[operator]
        cct = min(max(cct, lo), hi)
        g = (1 / cct - 1 / t2) / (1 / t1 - 1 / t2)  # type: ignore[operator]
        return float(min(1.0, max(0.0, g)))

    def at(g: float) -> np.ndarray:
        cm = g * (cc1 @ c1) + (1 - g) * (cc2 @ c2) if two else cc1 @ c1  # type: ignore[operator]
        return ab @ cm

    g = 1.0
    cct = None
    if two or (fm1 is not None and neutral is not None):
        if neutral is None or not np.all(neutral > 0):
            g = weight(6500.0) if two else 1.0  # no neutral: the D65-nearest end
        else:
            g = 0.5 if two else 1.0
            for _ in range(iterations):
                xyz = np.linalg.solve(at(g), neutral)
                cct = _xy_to_cct(xyz[:2] / xyz.sum())
                g_new = weight(cct)
                if abs(g_new - g) < 1e-9:
                    break
                g = g_new
    info["cct_k"], info["weight_1"] = cct, g
    cm = at(g)
    if fm1 is not None and neutral is not None and np.all(neutral > 0):
        import colour

        fm = g * fm1 + (1 - g) * fm2 if (two and fm2 is not None) else fm1
        abcc = at(g) @ np.linalg.inv(g * c1 + (1 - g) * c2 if two else c1)  # AB · CC (interpolated)
        ref_neutral = np.linalg.solve(abcc, neutral)
        cam_to_d50 = fm @ np.diag(1.0 / ref_neutral) @ np.linalg.inv(abcc)
        white = np.linalg.solve(cm, neutral)
        d50 = colour.xy_to_XYZ(colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D50"])
        cat = colour.adaptation.matrix_chromatic_adaptation_VonKries(d50, white / white[1], transform="Bradford")
        cm = np.linalg.inv(cat @ cam_to_d50)
    return cm, info
