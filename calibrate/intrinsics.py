"""Camera intrinsics from photos of a calibration board (chessboard or ChArUco), with OpenCV.

Zhang's method as OpenCV implements it: the board's corners are found in every photo
(chessboard: ``findChessboardCornersSB``, Duda & Frese 2018, falling back to the classic
``findChessboardCorners``, then ``cornerSubPix``; ChArUco: ``aruco.CharucoDetector``, markers then
the chessboard corners between them, sub-pixel refined), and ``calibrateCamera`` fits the
pinhole intrinsics and the 5-coefficient Brown–Conrady distortion (k1, k2, p1, p2, k3) with
one board pose per view by Levenberg–Marquardt on the reprojection error. Views whose own
RMS reprojection error exceeds a threshold are dropped, worst first, and the camera is fitted
again. The result is the camera JSON of docs/conventions.md ("Cameras"): OpenCV pixel
centres ((0, 0) is the centre of the top-left pixel), in the photo's full pixel grid (a RAW
file's visible photosites: the mosaic is demosaiced at full resolution, never binned), with
``world_from_camera`` the identity, plus the informational keys ``rms_px``, ``views``,
``rejected``, ``board``, ``source`` and ``notes``.

A photo is refused as a view, by name and reason, when no board is found, when too few
corners are found (ChArUco seen in part), when the board is blurred (the 10–90 % rise
distance of its black–white edges, measured as :func:`edge_width_px` does, above
``max_edge_px``: OpenCV's ``estimateChessboardSharpness`` advises below ≈ 3 px), or as an
outlier. An unreadable or corrupt file, photos of different sizes, no board in any photo and
fewer than 3 usable views are errors (:class:`IntrinsicsError`, one line).

Public objects
--------------
- :class:`BoardSpec`, :func:`parse_board` (``chessboard:9x6:0.025``,
  ``charuco:5x7:0.04:0.02:DICT_6X6_250``), :class:`BoardSpecError` (a bad spec: exit 2)
- :func:`load_grey` — a photo (JPEG/PNG/TIFF or RAW/DNG) → (H, W) uint8 grey, full grid
- :func:`detect_board` → :class:`Detection`; :func:`refine_corners`, :func:`edge_width_px`
- :func:`blur_hint` (variance of the Laplacian, for a photo with no board)
- :func:`calibrate_views` → :class:`Calibration` (the numeric core, arrays in and out)
- :func:`calibrate_images` — files in, the camera JSON dict out
- :class:`IntrinsicsError`

References
----------
- Z. Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22(11), 2000,
  doi:10.1109/34.888718.
- P. Duda, U. Frese, "Accurate detection and localization of checkerboard corners for
  calibration", BMVC 2018 (``findChessboardCornersSB``).
- S. Garrido-Jurado et al., "Automatic generation and detection of highly reliable fiducial
  markers under occlusion", Pattern Recognition 47(6), 2014, doi:10.1016/j.patcog.2014.01.005
  (ArUco; ChArUco is OpenCV's chessboard-with-markers board).
- D. C. Brown, "Decentering distortion of lenses", Photogrammetric Engineering 32(3), 1966.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rigs.errors import CalibrateError, UsageError

#: raster formats read with OpenCV; anything else goes to the RAW reader (LibRaw)
RASTER_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp"})
#: the largest photo file read (bytes)
MAX_IMAGE_BYTES = 1024 ** 3
#: fewest usable views a calibration is fitted from
MIN_VIEWS = 3
#: fewest ChArUco corners a view must show (a homography and a pose need well over 4)
MIN_CHARUCO_CORNERS = 6


class IntrinsicsError(CalibrateError):
    """Photos a camera cannot be calibrated from (unreadable, mixed sizes, no board, too few views)."""


class BoardSpecError(UsageError):
    """A ``--board`` spec that does not parse (a command-line value: exit status 2)."""


BOARD_FORMS = ("chessboard:COLSxROWS:SQUARE_M (inner corners, e.g. chessboard:9x6:0.025) or "
               "charuco:SQUARES_XxSQUARES_Y:SQUARE_M:MARKER_M:DICT (e.g. charuco:5x7:0.04:0.02:DICT_6X6_250)")


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board.

    Attributes
    ----------
    kind : ``"chessboard"`` or ``"charuco"``
    cols, rows : int
        Chessboard: inner corners per row and per column (a 10 × 7-square board has 9 × 6).
        ChArUco: squares along x and along y (its inner corners are (cols−1) × (rows−1)).
    square_m : float
        Side of one square, metres.
    marker_m : float or None
        ChArUco: side of one marker, metres (< square_m).
    dictionary : str or None
        ChArUco: the ArUco dictionary, an OpenCV name (``"DICT_6X6_250"``).

    The board frame (metres): origin at the top-left outer corner of the square grid, x along
    a row (``cols``), y down the columns, z into the board; chessboard inner corner (i, j) is
    at ((i + 1)·square, (j + 1)·square, 0), as ChArUco's chessboard corners are in OpenCV.
    """

    kind: str
    cols: int
    rows: int
    square_m: float
    marker_m: float | None = None
    dictionary: str | None = None

    @property
    def spec(self) -> str:
        """The spec string :func:`parse_board` reads back."""
        if self.kind == "chessboard":
            return f"chessboard:{self.cols}x{self.rows}:{self.square_m:g}"
        return f"charuco:{self.cols}x{self.rows}:{self.square_m:g}:{self.marker_m:g}:{self.dictionary}"

    @property
    def corner_grid(self) -> tuple[int, int]:
        """Inner corners (per row, per column)."""
        if self.kind == "chessboard":
            return self.cols, self.rows
        return self.cols - 1, self.rows - 1

    @property
    def n_corners(self) -> int:
        c, r = self.corner_grid
        return c * r

    @property
    def squares(self) -> tuple[int, int]:
        """Squares (along x, along y) of the printed grid."""
        if self.kind == "chessboard":
            return self.cols + 1, self.rows + 1
        return self.cols, self.rows

    def object_points(self) -> np.ndarray:
        """(N, 3) float64 inner corners in the board frame, metres, row-major (x fastest):
        corner id k is at column k % cols, row k // cols of the corner grid."""
        c, r = self.corner_grid
        ii, jj = np.meshgrid(np.arange(c), np.arange(r))
        pts = np.stack([(ii.ravel() + 1) * self.square_m, (jj.ravel() + 1) * self.square_m,
                        np.zeros(c * r)], axis=1)
        return pts.astype(np.float64)

    def charuco_board(self):
        """The ``cv2.aruco.CharucoBoard`` of a ChArUco spec."""
        import cv2

        if self.kind != "charuco":
            raise ValueError("not a ChArUco board")
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, str(self.dictionary)))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), float(self.square_m),
                                      float(self.marker_m), d)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"spec": self.spec, "kind": self.kind, "square_m": self.square_m}
        if self.kind == "chessboard":
            d["inner_corners"] = [self.cols, self.rows]
        else:
            d.update(squares=[self.cols, self.rows], marker_m=self.marker_m, dictionary=self.dictionary)
        return d


def _positive(text: str, what: str, spec: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise BoardSpecError(f"--board {spec!r}: {what} {text!r} is not a number (expected {BOARD_FORMS})") from None
    if not math.isfinite(v) or v <= 0:
        raise BoardSpecError(f"--board {spec!r}: {what} must be a finite length > 0 (metres), got {text}")
    return v


def parse_board(spec: str) -> BoardSpec:
    """Parse ``chessboard:9x6:0.025`` or ``charuco:5x7:0.04:0.02:DICT_6X6_250``.

    Raises
    ------
    BoardSpecError
        One line naming the spec and what is wrong with it.
    """
    text = str(spec).strip()
    parts = text.split(":")
    kind = parts[0].lower()
    if kind not in ("chessboard", "charuco"):
        raise BoardSpecError(f"--board {spec!r}: unknown board kind {parts[0]!r} (expected {BOARD_FORMS})")
    want = 3 if kind == "chessboard" else 5
    if len(parts) != want:
        raise BoardSpecError(f"--board {spec!r}: expected {want} fields separated by ':', got {len(parts)} "
                             f"(expected {BOARD_FORMS})")
    m = re.fullmatch(r"(\d+)[xX×](\d+)", parts[1].strip())
    if not m:
        raise BoardSpecError(f"--board {spec!r}: size {parts[1]!r} is not COLSxROWS (e.g. 9x6)")
    cols, rows = int(m.group(1)), int(m.group(2))
    square = _positive(parts[2], "square size", text)
    if kind == "chessboard":
        if cols < 2 or rows < 2 or cols * rows < 6 or cols > 200 or rows > 200:
            raise BoardSpecError(f"--board {spec!r}: a chessboard needs 2..200 inner corners per side "
                                 f"(and at least 6 in all), got {cols}x{rows}")
        return BoardSpec("chessboard", cols, rows, square)
    if cols < 3 or rows < 3 or cols > 200 or rows > 200:
        raise BoardSpecError(f"--board {spec!r}: a ChArUco board needs 3..200 squares per side, got {cols}x{rows}")
    marker = _positive(parts[3], "marker size", text)
    if marker >= square:
        raise BoardSpecError(f"--board {spec!r}: the marker ({marker:g} m) must be smaller than the square "
                             f"({square:g} m)")
    name = parts[4].strip().upper()
    import cv2

    if not name.startswith("DICT_") or not isinstance(getattr(cv2.aruco, name, None), int):
        known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int))
        raise BoardSpecError(f"--board {spec!r}: unknown ArUco dictionary {parts[4]!r} (one of "
                             f"{', '.join(known[:6])}, …, {known[-1]})")
    b = BoardSpec("charuco", cols, rows, square, marker, name)
    n_markers = (cols * rows) // 2
    dict_size = int(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)).bytesList.shape[0])
    if n_markers > dict_size:
        raise BoardSpecError(f"--board {spec!r}: {cols}x{rows} squares need {n_markers} markers, "
                             f"{name} has only {dict_size}")
    return b


# ----------------------------------------------------------------------------- reading photos
def load_grey(path: str | os.PathLike[str]) -> np.ndarray:
    """A photo as an (H, W) uint8 grey image in its full pixel grid.

    JPEG, PNG, TIFF and BMP are decoded by OpenCV as stored (EXIF orientation is ignored, as
    COLMAP does: the camera's sensor grid is what is calibrated); 16-bit files are scaled to
    8 bits. Any other file is read as RAW (:func:`calibrate.raw.read_raw`): per-position
    black subtracted, scaled by the white level, white-balanced with the as-shot neutral
    (so a grey board has no colour mosaic left), demosaiced by OpenCV at full resolution
    (bilinear: no shift of the pixel grid), averaged to grey, and tone-mapped
    (99.5th percentile → white, gamma 1/2.2) to 8 bits.

    Raises
    ------
    IntrinsicsError or calibrate.raw.RawError
        Missing, not a regular file, too large, or not an image its decoder can read.
    """
    import cv2

    p = Path(path)
    if p.suffix.lower() in RASTER_SUFFIXES:
        from rigs.files import read_input_bytes

        data = read_input_bytes(p, error=IntrinsicsError, what="photo", max_bytes=MAX_IMAGE_BYTES)
        buf = np.frombuffer(data, np.uint8)
        img = None
        if buf.size:
            img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH | cv2.IMREAD_IGNORE_ORIENTATION)
        if img is None or img.ndim != 2 or img.size == 0:
            raise IntrinsicsError(f"{p}: not an image OpenCV can decode (corrupt, truncated or not "
                                  f"{p.suffix.lstrip('.').upper()})")
        if img.dtype == np.uint8:
            return img
        return _tone_map(img.astype(np.float32), gamma=False)
    return _raw_grey(p)


def _tone_map(lin: np.ndarray, *, gamma: bool) -> np.ndarray:
    top = float(np.percentile(lin[::4, ::4], 99.5))
    if not top > 0:
        top = float(lin.max()) or 1.0
    x = np.clip(lin / top, 0.0, 1.0)
    if gamma:
        x = x ** (1 / 2.2)
    return (x * 255.0 + 0.5).astype(np.uint8)


#: OpenCV's Bayer conversion code for an RGB result, by the CFA of the top-left 2×2 tile
#: (OpenCV names the pattern by the second row's second and third pixels)
_BAYER_TO_RGB = {"RGGB": "COLOR_BayerBG2RGB", "BGGR": "COLOR_BayerRG2RGB",
                 "GRBG": "COLOR_BayerGB2RGB", "GBRG": "COLOR_BayerGR2RGB"}


def _raw_grey(p: Path) -> np.ndarray:
    import cv2

    from calibrate.raw import read_raw

    f = read_raw(p)
    h, w = f.mosaic.shape
    black = np.tile(f.black, ((h + 1) // 2, (w + 1) // 2))[:h, :w]
    lin = (f.mosaic.astype(np.float32) - black) / (np.float32(f.white) - black)
    if f.as_shot_neutral is not None and np.all(np.asarray(f.as_shot_neutral) > 0):
        gain = (1.0 / np.asarray(f.as_shot_neutral, np.float64))[f.cfa]  # (2, 2) per position
        lin *= np.tile(gain.astype(np.float32), ((h + 1) // 2, (w + 1) // 2))[:h, :w]
    mosaic16 = (np.clip(lin / max(1.0, float(lin.max())), 0.0, 1.0) * 65535.0 + 0.5).astype(np.uint16)
    rgb = cv2.demosaicing(mosaic16, getattr(cv2, _BAYER_TO_RGB[f.cfa_name]))
    grey = rgb.astype(np.float32).mean(axis=2)
    return _tone_map(grey, gamma=True)


# ----------------------------------------------------------------------------- detection
@dataclass
class Detection:
    """The board found in one photo.

    corners : (N, 2) float64 pixel coordinates (OpenCV convention) or None
    ids : (N,) int — index of each corner in :meth:`BoardSpec.object_points`
    edge_px : float or None — median 10–90 % rise distance of the board's edges, pixels
    method : str — which detector found it
    reason : str or None — why the view cannot be used (no board, too few corners, blurred)
    """

    corners: np.ndarray | None
    ids: np.ndarray | None
    edge_px: float | None = None
    method: str = ""
    reason: str | None = None

    @property
    def usable(self) -> bool:
        return self.reason is None and self.corners is not None


def _spacing(corners: np.ndarray, ids: np.ndarray, cols: int, *, q: float = 50.0) -> float:
    """The ``q``-th percentile of the distances between horizontally or vertically adjacent
    corners, pixels (the median by default; a low percentile is the most foreshortened)."""
    pos = {int(i): c for i, c in zip(ids, corners)}
    d = [np.linalg.norm(pos[i] - pos[j]) for i in pos for j in (i + 1, i + cols)
         if j in pos and (j != i + 1 or (i + 1) % cols)]
    return float(np.percentile(d, q)) if d else 10.0


def refine_corners(grey: np.ndarray, corners: np.ndarray, ids: np.ndarray, cols: int) -> np.ndarray:
    """``cornerSubPix`` on the board's corners with a window sized to the board as imaged.

    The half-window is a quarter of the 10th-percentile spacing between adjacent corners (so
    that it never reaches the next corner, even where the board is foreshortened), 2 to 30
    pixels. Measured: on the virtual boards it matches ``findChessboardCornersSB``'s
    ``CALIB_CB_ACCURACY`` mode (≈ 0.06 px median error) at a quarter of its time, and on
    OpenCV's 13 real chessboard photos it gives the lowest reprojection error (0.19 px
    against 0.25 px; a fixed 11 × 11 window, OpenCV's sample, 0.21 px).
    """
    import cv2

    c = np.ascontiguousarray(corners, np.float32).reshape(-1, 2).copy()
    win = int(np.clip(round(0.25 * _spacing(c.astype(np.float64), ids, cols, q=10.0)), 2, 30))
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    return cv2.cornerSubPix(grey, c, (win, win), (-1, -1), crit).reshape(-1, 2).astype(np.float64)


def edge_width_px(grey: np.ndarray, corners: np.ndarray, ids: np.ndarray, cols: int, *,
                  rise: float = 0.8, reach: float = 0.3) -> float | None:
    """The board's sharpness: median 10–90 % rise distance of its edges, in pixels.

    Between each pair of adjacent inner corners lies one black–white edge of the board; the
    grey level is sampled across it (bilinear, 0.25 px steps, over ±``reach`` of the corner
    spacing — less on a ChArUco board, whose markers sit that close to the edge — averaged
    along the middle 30 % of the edge), normalised from its dark to its light
    plateau, and the distance between the 10 % and 90 % crossings is that edge's width
    (``rise`` = 0.8), as OpenCV's ``estimateChessboardSharpness`` measures it (it advises
    below ≈ 3 px for a calibration photo). A Gaussian blur of σ px gives ≈ 2.56 σ.

    Parameters
    ----------
    grey : (H, W) uint8
    corners : (N, 2) pixels; ids : (N,) corner ids (row-major, ``cols`` per row)

    Returns
    -------
    float, or None when no edge could be measured
    """
    import cv2

    img = grey.astype(np.float32)
    pos = {int(i): np.asarray(c, np.float64) for i, c in zip(ids, corners)}
    widths: list[float] = []
    lo_f, hi_f = (1 - rise) / 2, (1 + rise) / 2
    for i, a in pos.items():
        for j in (i + 1, i + cols):
            if j not in pos or (j == i + 1 and not (i + 1) % cols):
                continue
            b = pos[j]
            d = b - a
            length = float(np.linalg.norm(d))
            if length < 6:
                continue
            d /= length
            n = np.array([-d[1], d[0]])
            half = reach * length
            t = np.arange(-half, half + 1e-9, 0.25)
            s = np.linspace(-0.15, 0.15, 7) * length
            mid = (a + b) / 2
            pts = mid[None, None, :] + s[:, None, None] * d[None, None, :] + t[None, :, None] * n[None, None, :]
            prof = cv2.remap(img, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32),
                             cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).mean(axis=0)
            k = max(2, len(prof) // 8)
            p0, p1 = float(prof[:k].mean()), float(prof[-k:].mean())
            if abs(p1 - p0) < 8:  # no contrast: not an edge (occluded, saturated)
                continue
            y = (prof - p0) / (p1 - p0)  # 0 on one side, 1 on the other
            c_lo = _crossing(t, y, lo_f)
            c_hi = _crossing(t, y, hi_f)
            if c_lo is not None and c_hi is not None:
                widths.append(abs(c_hi - c_lo))
    return float(np.median(widths)) if widths else None


def _crossing(t: np.ndarray, y: np.ndarray, level: float) -> float | None:
    """Where ``y`` (rising overall from 0 to 1) crosses ``level`` nearest the edge centre,
    linearly interpolated."""
    above = y >= level
    idx = np.nonzero(above[1:] != above[:-1])[0]
    if idx.size == 0:
        return None
    centre = len(t) // 2
    k = int(idx[np.argmin(np.abs(idx - centre))])
    y0, y1 = y[k], y[k + 1]
    return float(t[k] + (level - y0) / (y1 - y0) * (t[k + 1] - t[k])) if y1 != y0 else float(t[k])


def _collinear(pts: np.ndarray) -> bool:
    c = pts - pts.mean(axis=0)
    sv = np.linalg.svd(c, compute_uv=False)
    return bool(sv.size < 2 or sv[1] < 1e-3 * max(sv[0], 1e-12))


def detect_board(grey: np.ndarray, board: BoardSpec, *, max_edge_px: float = 4.0) -> Detection:
    """Find the board's inner corners in one grey photo, sub-pixel.

    Chessboard: ``findChessboardCornersSB`` (normalised image); when it finds nothing, the
    classic ``findChessboardCorners`` (adaptive threshold); both find all the corners or none,
    which :func:`refine_corners` then refines (``cornerSubPix``). ChArUco:
    ``aruco.CharucoDetector.detectBoard`` (markers, then the chessboard corners they
    bracket, refined by ``cornerSubPix``); a part of the board is enough
    (:data:`MIN_CHARUCO_CORNERS`, not all in a line). Then the edge width
    (:func:`edge_width_px`) is measured and a view above ``max_edge_px`` is refused as blurred.

    Parameters
    ----------
    grey : (H, W) uint8
    board : BoardSpec
    max_edge_px : float — the sharpness limit (pixels of 10–90 % rise)
    """
    import cv2

    cols = board.corner_grid[0]
    if board.kind == "chessboard":
        size = board.corner_grid
        ok, corners = cv2.findChessboardCornersSB(grey, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        method = "findChessboardCornersSB+cornerSubPix"
        if not ok or corners is None or len(corners) != board.n_corners:
            ok, corners = cv2.findChessboardCorners(
                grey, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
            method = "findChessboardCorners+cornerSubPix"
        if not ok or corners is None or len(corners) != board.n_corners:
            return Detection(None, None, reason="no board found")
        ids = np.arange(board.n_corners)
        pts = refine_corners(grey, corners, ids, cols)
    else:
        det = cv2.aruco.CharucoDetector(board.charuco_board())
        ch_corners, ch_ids, m_corners, _m_ids = det.detectBoard(grey)
        method = "aruco.CharucoDetector"
        n = 0 if ch_ids is None else len(ch_ids)
        if n == 0:
            nm = 0 if m_corners is None else len(m_corners)
            why = "no board found" if nm == 0 else f"no board found ({nm} markers but no corner between them)"
            return Detection(None, None, reason=why)
        pts = ch_corners.reshape(-1, 2).astype(np.float64)
        ids = np.asarray(ch_ids, np.int64).reshape(-1)
        if n < MIN_CHARUCO_CORNERS or _collinear(pts):
            return Detection(pts, ids, method=method,
                             reason=f"too few corners ({n} of {board.n_corners}, need {MIN_CHARUCO_CORNERS} "
                                    f"not in one line)")
    # on a ChArUco board the white squares hold markers: stay within 80 % of their margin
    reach = 0.3 if board.kind == "chessboard" else \
        min(0.3, 0.8 * (board.square_m - float(board.marker_m or 0)) / 2 / board.square_m)
    edge = edge_width_px(grey, pts, ids, cols, reach=reach)
    if edge is not None and edge > max_edge_px:
        return Detection(pts, ids, edge, method,
                         reason=f"blurred (edge width {edge:.1f} px > {max_edge_px:g} px: refocus or "
                                f"steady the camera)")
    return Detection(pts, ids, edge, method)


def blur_hint(grey: np.ndarray) -> float:
    """Variance of the Laplacian of ``grey`` (uint8): a sharpness index for a photo in which
    no board was found (a sharp, textured photo gives hundreds; a blurred one a few)."""
    import cv2

    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


# ----------------------------------------------------------------------------- calibration
@dataclass
class Calibration:
    """What :func:`calibrate_views` fitted.

    K : (3, 3) float64; dist : (5,) float64 (k1, k2, p1, p2, k3)
    rms_px : float — RMS reprojection error over every corner of the views used
    view_rms_px : list of float — per view used (same order as ``used``)
    used : list of int — indices of the views kept; outliers : list of (index, rms_px)
    rvecs, tvecs : per view used (board → camera, OpenCV)
    std : (9,) float64 — 1σ of fx, fy, cx, cy, k1, k2, p1, p2, k3 (OpenCV's estimate)
    """

    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    view_rms_px: list[float]
    used: list[int]
    outliers: list[tuple[int, float]] = field(default_factory=list)
    rvecs: list[np.ndarray] = field(default_factory=list)
    tvecs: list[np.ndarray] = field(default_factory=list)
    std: np.ndarray = field(default_factory=lambda: np.zeros(9))


def calibrate_views(object_points: Sequence[np.ndarray], image_points: Sequence[np.ndarray],
                    size: tuple[int, int], *, fix_aspect: bool = False,
                    max_view_rms: float | None = 1.0, min_views: int = MIN_VIEWS) -> Calibration:
    """Fit K and the 5 distortion coefficients to corner observations (Zhang 2000).

    Parameters
    ----------
    object_points : per view, (N_i, 3) board-frame points, metres
    image_points : per view, (N_i, 2) pixels (OpenCV convention)
    size : (width, height) of the photos
    fix_aspect : keep fx / fy = 1 (``CALIB_FIX_ASPECT_RATIO``)
    max_view_rms : drop the worst view while its RMS exceeds this (pixels) and more than
        ``min_views`` remain, refitting each time; None keeps every view

    Raises
    ------
    IntrinsicsError
        Fewer than ``min_views`` views, or OpenCV's fit fails.
    """
    import cv2

    if len(object_points) != len(image_points):
        raise ValueError("object_points and image_points differ in length")
    if len(object_points) < min_views:
        raise IntrinsicsError(f"{len(object_points)} usable views, need at least {min_views}")
    obj = [np.ascontiguousarray(o, np.float32).reshape(-1, 1, 3) for o in object_points]
    img = [np.ascontiguousarray(p, np.float32).reshape(-1, 1, 2) for p in image_points]
    flags = cv2.CALIB_FIX_ASPECT_RATIO if fix_aspect else 0
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    used = list(range(len(obj)))
    outliers: list[tuple[int, float]] = []
    while True:
        K0 = np.eye(3)
        try:
            rms, K, dist, rvecs, tvecs, std_i, _std_e, _per_view = cv2.calibrateCameraExtended(
                [obj[i] for i in used], [img[i] for i in used], tuple(int(v) for v in size), K0,
                np.zeros(5), flags=flags, criteria=crit)
        except cv2.error as exc:
            msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
            raise IntrinsicsError(f"OpenCV calibrateCamera failed on {len(used)} views: {msg}") from None
        view_rms = []
        for k, i in enumerate(used):
            proj, _ = cv2.projectPoints(obj[i], rvecs[k], tvecs[k], K, dist)
            e = (proj - img[i]).reshape(-1, 2)
            view_rms.append(float(np.sqrt(np.mean(np.sum(e * e, axis=1)))))
        worst = int(np.argmax(view_rms))
        if max_view_rms is None or view_rms[worst] <= max_view_rms or len(used) <= min_views:
            break
        outliers.append((used[worst], view_rms[worst]))
        used.pop(worst)
    d = np.zeros(5)
    flat = np.asarray(dist, np.float64).reshape(-1)
    d[:min(5, flat.size)] = flat[:5]
    std = np.asarray(std_i, np.float64).reshape(-1)
    std9 = np.zeros(9)
    std9[:min(9, std.size)] = std[:9]
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(d)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise IntrinsicsError("OpenCV calibrateCamera returned a degenerate camera (the views may "
                              "all show the board from the same angle: tilt it)")
    return Calibration(np.asarray(K, np.float64), d, float(rms), view_rms, used, outliers,
                       [np.asarray(r).reshape(3) for r in rvecs], [np.asarray(t).reshape(3) for t in tvecs], std9)


def calibrate_images(paths: Sequence[str | os.PathLike[str]], board: BoardSpec, *,
                     fix_aspect: bool = False, max_view_rms: float | None = 1.0,
                     max_edge_px: float = 4.0,
                     progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Calibrate a camera from photos of ``board``; returns the camera JSON dict.

    Every photo is read (:func:`load_grey`), its board found (:func:`detect_board`), and the
    camera fitted from the usable views (:func:`calibrate_views`).

    Parameters
    ----------
    paths : the photos (one camera, one zoom and focus, one size)
    board : BoardSpec
    fix_aspect, max_view_rms, max_edge_px : see :func:`calibrate_views`, :func:`detect_board`
    progress : called with each photo's name once it is done (a progress bar)

    Returns
    -------
    dict
        ``width``, ``height``, ``K``, ``dist``, ``world_from_camera`` (identity) and the
        informational ``rms_px``, ``views`` (image, rms_px, corners, edge_px, method),
        ``rejected`` (image, reason), ``board`` (the spec), ``source``, ``notes``.

    Raises
    ------
    IntrinsicsError
        No photos; a photo unreadable or corrupt; photos of different sizes; no board in
        any photo; fewer than :data:`MIN_VIEWS` usable views.
    """
    import cv2

    if not paths:
        raise IntrinsicsError("no photos given")
    size: tuple[int, int] | None = None
    first = ""
    found: list[tuple[str, Detection]] = []
    rejected: list[dict[str, Any]] = []
    obj_all = board.object_points()
    for path in paths:
        name = os.fspath(path)
        grey = load_grey(path)
        h, w = grey.shape
        if size is None:
            size, first = (w, h), name
        elif (w, h) != size:
            raise IntrinsicsError(f"{name}: {w}×{h} pixels, but {first} is {size[0]}×{size[1]}: all views must "
                                  f"come from one camera at one image size")
        det = detect_board(grey, board, max_edge_px=max_edge_px)
        if det.usable:
            found.append((name, det))
        else:
            reason = str(det.reason)
            if reason.startswith("no board found"):
                lap = blur_hint(grey)
                if lap < 20:
                    reason += f" (the photo looks blurred: variance of Laplacian {lap:.1f})"
            rejected.append({"image": name, "reason": reason})
        if progress is not None:
            progress(name)
    assert size is not None
    if not found and all(r["reason"].startswith("no board found") for r in rejected):
        raise IntrinsicsError(f"no {board.spec} board found in any of the {len(paths)} photos (check "
                              f"--board: a chessboard is given by its inner corners, cols x rows)")
    if len(found) < MIN_VIEWS:
        why = "; ".join(f"{Path(r['image']).name}: {r['reason']}" for r in rejected[:3])
        more = f"; … {len(rejected) - 3} more" if len(rejected) > 3 else ""
        raise IntrinsicsError(f"only {len(found)} usable view(s) of the board in {len(paths)} photos, need at "
                              f"least {MIN_VIEWS}" + (f" (rejected: {why}{more})" if rejected else ""))
    cal = calibrate_views([obj_all[d.ids] for _, d in found], [d.corners for _, d in found], size,
                          fix_aspect=fix_aspect, max_view_rms=max_view_rms)
    for i, rms in cal.outliers:
        rejected.append({"image": found[i][0],
                         "reason": f"outlier (view RMS {rms:.2f} px > {max_view_rms:g} px)"})
    views = []
    for k, i in enumerate(cal.used):
        name, det = found[i]
        views.append({"image": name, "rms_px": round(cal.view_rms_px[k], 4), "corners": int(len(det.ids)),
                      "edge_px": None if det.edge_px is None else round(det.edge_px, 2), "method": det.method})
    fx, fy, cx, cy = cal.std[:4]
    notes = [f"1-sigma: fx ±{fx:.2f} px, fy ±{fy:.2f} px, cx ±{cx:.2f} px, cy ±{cy:.2f} px "
             f"(OpenCV calibrateCameraExtended)",
             "pixel centres at integer coordinates ((0, 0) = centre of the top-left pixel), full photo grid"]
    if fix_aspect:
        notes.append("fx/fy fixed to 1 (CALIB_FIX_ASPECT_RATIO)")
    return {
        "width": int(size[0]), "height": int(size[1]),
        "K": [[float(v) for v in row] for row in cal.K],
        "dist": [float(v) for v in cal.dist],
        "world_from_camera": [[float(v) for v in row] for row in np.eye(4)],
        "rms_px": round(cal.rms_px, 4),
        "views": views,
        "rejected": rejected,
        "board": board.to_dict(),
        "source": f"unlight calibrate intrinsics (OpenCV {cv2.__version__} calibrateCamera, "
                  f"5 coefficients k1 k2 p1 p2 k3)",
        "notes": notes,
    }
