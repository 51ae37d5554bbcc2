"""Virtual calibration boards: photos of a chessboard or a ChArUco board with known intrinsics.

The board (:class:`calibrate.intrinsics.BoardSpec`) is drawn as an albedo pattern (black
squares 0.04, white 0.85; ChArUco markers from ``cv2.aruco.generateImageMarker`` placed at
the board's own marker corners, ``CharucoBoard.getObjPoints``), set at a random but realistic
pose in front of the virtual structure camera (:func:`sim.world.structure_camera`: its K and
size), lit by a smooth daylight gradient in front of a blotchy wall, and photographed the way
every virtual photo is — photons → lens → sensor → file:

1. an ideal pinhole image at twice the photo's focal length (the board is a plane: the
   pattern is warped by the homography ``K_src [r1 r2 t]``, antialiased by the 2× grid);
2. the lens: :class:`sim.sensor.LensDistortion` (OpenCV's k1, k2, p1, p2, k3 by inverse
   mapping, 3 × 3 samples per pixel);
3. the sensor: :func:`sim.sensor.structure_sensor` (shot and read noise, Bayer RGGB, 14-bit)
   into a DNG, or — for ``fmt="png"`` — that mosaic demosaiced, white-balanced and
   gamma-encoded to an 8-bit PNG, as a camera's own JPEG engine would.

Poses: the board is tilted by up to 45° about a random axis in its plane, turned by up to
±25° in its plane, and placed so that it spans 20–80 % of the frame's width or height, over
the whole frame (stratified over a 3 × 3 grid), wholly inside the (distorted) frame — a
ChArUco board may leave it by up to a quarter on each side, as it is found in part.
``truth.json`` records the camera (K, dist, size), the board, and per view the board →
camera pose (``camera_from_board`` 4×4 and OpenCV rvec/tvec), the tilt and the fill. The
board frame is :class:`~calibrate.intrinsics.BoardSpec`'s: origin at
the top-left outer corner of the square grid, x along a row, y down, z into the board.

Public objects
--------------
- :func:`board_pattern`, :func:`board_poses`, :func:`render_board_view`
- :func:`write_boards` — the whole set into a folder (what ``unlight sim boards`` runs)
- :data:`DEFAULT_DIST` — the virtual lens (a moderate barrel, slightly decentred)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from rigs.errors import SimError

#: the virtual structure lens: k1, k2, p1, p2, k3 (≈ 3 % barrel in the corners at 55° hfov)
DEFAULT_DIST = (-0.10, 0.05, 0.0008, -0.0005, 0.0)
#: albedo of the printed black and white
BLACK, WHITE = 0.04, 0.85
#: radiance of white paper under the scene's light (HDR units) and the exposure that puts it
#: at about half of full scale
WHITE_RADIANCE = 5000.0
EXPOSURE = {"exposure_s": Fraction(1, 125), "f_number": 8.0, "iso": 100}


class BoardsError(SimError):
    """Virtual board photos cannot be made with these settings."""


def board_pattern(board, px_per_square: int = 96, margin_squares: float = 0.75) -> tuple[np.ndarray, np.ndarray]:
    """The board's albedo image and the map from its pixels to the board frame.

    Parameters
    ----------
    board : calibrate.intrinsics.BoardSpec
    px_per_square : pattern pixels per square
    margin_squares : white paper around the square grid, in squares

    Returns
    -------
    albedo : (h, w) float32 in [BLACK, WHITE]
    board_from_pattern : (3, 3) float64 — homogeneous map from pattern pixel coordinates
        (centre of pixel (0, 0) at (0, 0)) to board-frame metres (x, y)
    """
    import cv2

    nx, ny = board.squares
    s = int(px_per_square)
    m = int(round(margin_squares * s))
    grid = np.indices((ny, nx)).sum(axis=0) % 2  # 0 where (row + col) is even: black squares
    squares = np.where(grid == 0, BLACK, WHITE).astype(np.float32)
    img = np.repeat(np.repeat(squares, s, axis=0), s, axis=1)
    if board.kind == "charuco":
        cb = board.charuco_board()
        dic = cb.getDictionary()
        scale = s / board.square_m
        for mid, corners in zip(np.asarray(cb.getIds()).reshape(-1), cb.getObjPoints()):
            c = np.asarray(corners, np.float64).reshape(-1, 3)[:, :2] * scale  # pattern px (edges)
            x0, y0 = c.min(axis=0)
            side = int(round(c[:, 0].max() - x0))
            x0i, y0i = int(round(x0)), int(round(y0))
            mk = cv2.aruco.generateImageMarker(dic, int(mid), side, borderBits=1)
            img[y0i:y0i + side, x0i:x0i + side] = np.where(mk > 127, WHITE, BLACK)
    img = np.pad(img, m, constant_values=WHITE)
    k = board.square_m / s
    # pattern pixel (a, b) covers [a − ½, a + ½]: its left edge is board x = (a − ½ − m)·k + … so
    # the centre of pixel a sits at board x = (a + ½ − m)·k
    board_from_pattern = np.array([[k, 0.0, (0.5 - m) * k], [0.0, k, (0.5 - m) * k], [0.0, 0.0, 1.0]])
    return img.astype(np.float32), board_from_pattern


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    import cv2

    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    R, _ = cv2.Rodrigues(a * angle)
    return R


def board_poses(board, camera, n: int, rng: np.random.Generator, *, max_tilt_deg: float = 45.0,
                fill: tuple[float, float] = (0.2, 0.8)) -> list[dict[str, Any]]:
    """``n`` random, realistic board poses in front of ``camera`` (a rigs.camera.Camera with dist).

    Each pose: tilt ~ 45°·√U about a random in-plane axis (more strong tilts than weak ones:
    they are what constrains the focal length), an in-plane turn of ±25°, the board (with
    its white margin) filling a fraction in ``fill`` of the photo's width or height
    (whichever it fills more), and its centre stratified over a 3 × 3 grid of the frame,
    anywhere that keeps the whole chessboard — or the central half of a ChArUco board, which
    is found in part — inside the distorted frame.

    Returns
    -------
    list of dict — ``R`` (3, 3), ``t`` (3,) metres (board → camera: X_c = R X_b + t),
    ``tilt_deg``, ``fill`` (the share of the frame's width or height the board spans)
    """
    nx, ny = board.squares
    wb, hb = nx * board.square_m, ny * board.square_m
    pad = 0.75 * board.square_m
    outline = np.array([[-pad, -pad, 0], [wb + pad, -pad, 0], [wb + pad, hb + pad, 0], [-pad, hb + pad, 0]])
    centre_b = np.array([wb / 2, hb / 2, 0.0])
    # a ChArUco board is found in part: up to a quarter of it on each side may leave the frame
    # (its central half must stay in), as a field team fills the corners of the frame with it;
    # a chessboard must be seen whole
    partial = 0.25 if board.kind == "charuco" else 0.0
    core_outline = centre_b + (outline - centre_b) * (1 - 2 * partial)
    W, H = camera.width, camera.height
    out: list[dict[str, Any]] = []

    def inside(px: np.ndarray) -> bool:
        return bool(np.all(px[:, 0] > 2) and np.all(px[:, 0] < W - 3) and np.all(px[:, 1] > 2)
                    and np.all(px[:, 1] < H - 3))

    for k in range(n):
        for attempt in range(200):
            tilt = math.radians(max_tilt_deg) * math.sqrt(rng.uniform(0.02, 1.0))
            phi = rng.uniform(0, 2 * math.pi)
            spin = math.radians(rng.uniform(-25, 25))
            frac = rng.uniform(*fill) * (0.98 ** attempt)
            R = _rotation([math.cos(phi), math.sin(phi), 0.0], tilt) @ _rotation([0, 0, 1.0], spin)
            # the board's longer side (as seen) spans ``frac`` of the frame's matching side
            z = max(camera.fx * (wb + 2 * pad) / (frac * W), camera.fy * (hb + 2 * pad) / (frac * H))
            # first centred, then shifted by a random share of the room left on each side,
            # so that small boards visit the corners and edges of the frame too
            t = np.array([0.0, 0.0, z]) - R @ centre_b
            pc = outline @ R.T + t
            if np.any(pc[:, 2] <= 0.05):
                continue
            px = camera.project_camera_frame(pc)
            bw, bh = np.ptp(px[:, 0]), np.ptp(px[:, 1])
            room_x = (px[:, 0].min() - 3 + partial * bw, W - 4 - px[:, 0].max() + partial * bw)
            room_y = (px[:, 1].min() - 3 + partial * bh, H - 4 - px[:, 1].max() + partial * bh)
            if min(room_x + room_y) < 0:
                continue
            # stratified over a 3 × 3 grid of the frame (view k → cell k mod 9), as a field
            # calibration covers the whole frame, corners included
            cx_k, cy_k = (k % 3 + rng.uniform()) / 3, ((k // 3) % 3 + rng.uniform()) / 3
            du = -room_x[0] + cx_k * (room_x[0] + room_x[1])
            dv = -room_y[0] + cy_k * (room_y[0] + room_y[1])
            placed = None
            for shrink in (1.0, 0.9, 0.8, 0.7, 0.6, 0.5):  # perspective: the near edge moves more
                t_k = t + np.array([shrink * du / camera.fx * z, shrink * dv / camera.fy * z, 0.0])
                pc = outline @ R.T + t_k
                px = camera.project_camera_frame(pc)
                core = camera.project_camera_frame(core_outline @ R.T + t_k)
                if np.all(pc[:, 2] > 0.05) and inside(core):
                    placed = t_k
                    break
            if placed is None:
                continue
            span = max(np.ptp(px[:, 0]) / W, np.ptp(px[:, 1]) / H)  # of the whole board, even in part
            if span <= fill[1]:
                out.append({"R": R, "t": placed, "tilt_deg": math.degrees(tilt), "fill": float(span)})
                break
        else:
            raise BoardsError(f"view {k}: no board pose fits in the {W}×{H} frame (the board is too "
                              f"large for this camera)")
    return out


def _wall(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A smooth, blotchy background (albedo 0.1–0.4)."""
    import cv2

    h, w = shape
    small = rng.uniform(0.1, 0.4, size=(6, 8)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).clip(0.05, 0.5)


def render_board_view(pattern: np.ndarray, board_from_pattern: np.ndarray, R: np.ndarray, t: np.ndarray,
                      K_src: np.ndarray, src_size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """The pinhole radiance image (h, w) float32 of the board at pose (R, t) (HDR units).

    The pattern is warped by the homography image ← pattern ``K_src [r1 r2 t] · board_from_pattern``
    (bilinear, OpenCV pixel centres on both sides) over a wall; the light falls off by ±15 %
    across the frame (a daylight gradient).
    """
    import cv2

    w, h = src_size
    Hm = np.asarray(K_src, np.float64) @ np.column_stack([R[:, 0], R[:, 1], t]) @ board_from_pattern
    flags = cv2.INTER_LINEAR
    board = cv2.warpPerspective(pattern, Hm, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    cover = cv2.warpPerspective(np.ones_like(pattern), Hm, (w, h), flags=flags,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    albedo = board + _wall((h, w), rng) * (1.0 - cover)
    gx, gy = rng.uniform(-0.15, 0.15, size=2)
    xx = np.linspace(-1, 1, w, dtype=np.float32)[None, :]
    yy = np.linspace(-1, 1, h, dtype=np.float32)[:, None]
    light = 1.0 + np.float32(gx) * xx + np.float32(gy) * yy
    return (albedo * light * np.float32(WHITE_RADIANCE)).astype(np.float32)


def _png_from_mosaic(sensor, mosaic: np.ndarray) -> bytes:
    """A camera-JPEG-like 8-bit RGB PNG of a mosaic: black off, white balance (as-shot neutral),
    bilinear demosaic, sRGB-like gamma 1/2.2."""
    import cv2

    from calibrate.intrinsics import _BAYER_TO_RGB

    h, w = mosaic.shape
    black = np.tile(np.array(sensor.black_levels, np.float32).reshape(2, 2), (h // 2, w // 2))
    lin = (mosaic.astype(np.float32) - black) / (np.float32(sensor.white_level) - black)
    gain = (1.0 / sensor.as_shot_neutral)[sensor.cfa_colors]
    lin *= np.tile(gain.astype(np.float32), (h // 2, w // 2))
    u16 = (np.clip(lin, 0, 1) * 65535 + 0.5).astype(np.uint16)
    rgb = cv2.demosaicing(u16, getattr(cv2, _BAYER_TO_RGB[sensor.cfa])).astype(np.float32) / 65535
    srgb = (np.clip(rgb / 0.9, 0, 1) ** (1 / 2.2) * 255 + 0.5).astype(np.uint8)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(srgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise BoardsError("PNG encoding failed")
    return bytes(buf)


def write_boards(out: str | Path, board, *, views: int = 12, seed: int = 0, fmt: str = "dng",
                 dist=DEFAULT_DIST, size: tuple[int, int] = (1536, 1024),
                 fill: tuple[float, float] = (0.2, 0.8),
                 progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Photograph ``board`` ``views`` times with the virtual structure camera into ``out``.

    Writes ``view_NN.dng`` (or ``.png``) and ``truth.json``; returns the truth dict.

    Parameters
    ----------
    out : folder (created)
    board : calibrate.intrinsics.BoardSpec
    views : number of photos (≥ 1)
    seed : seeds the poses, the wall, the light and the sensor noise
    fmt : ``"dng"`` or ``"png"``
    dist : the lens's k1, k2, p1, p2, k3
    size : (width, height), even (whole Bayer tiles)
    fill : the range of the share of the frame the board spans (:func:`board_poses`)
    progress : called with the view index after each photo
    """
    from rigs.atomic import atomic_write_bytes, atomic_write_json
    from rigs.camera import Camera
    from sim.sensor import LensDistortion, structure_sensor
    from sim.world import structure_camera

    if fmt not in ("dng", "png"):
        raise BoardsError(f"format: expected dng or png, got {fmt!r}")
    w, h = (int(v) for v in size)
    if w < 64 or h < 64 or w % 2 or h % 2:
        raise BoardsError(f"size: expected even width and height ≥ 64, got {w}×{h}")
    if views < 1:
        raise BoardsError(f"views: expected ≥ 1, got {views}")
    d = np.asarray(dist, np.float64).reshape(-1)
    rng = np.random.default_rng(seed)
    K = structure_camera(0, w, h).K
    cam = Camera(w, h, K, np.eye(4), d)
    lens = LensDistortion(K, d, (w, h), supersample=3)
    K_src, src_size = lens.pinhole_frame(scale=2.0)
    sensor = structure_sensor(w, h)
    pattern, board_from_pattern = board_pattern(board)
    poses = board_poses(board, cam, views, rng, fill=fill)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    records = []
    for i, pose in enumerate(poses):
        radiance = render_board_view(pattern, board_from_pattern, pose["R"], pose["t"], K_src, src_size, rng)
        photo = lens.apply(radiance, K_src)
        rgb = np.repeat(photo[:, :, None], 3, axis=2)  # a neutral board under neutral light
        name = f"view_{i:02d}.{fmt}"
        if fmt == "dng":
            blob = sensor.capture(rgb, rng=rng, **EXPOSURE)
        else:
            blob = _png_from_mosaic(sensor, sensor.expose(rgb, rng=rng, **EXPOSURE))
        atomic_write_bytes(out / name, blob)
        import cv2

        rvec, _ = cv2.Rodrigues(pose["R"])
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = pose["R"], pose["t"]
        records.append({"image": name, "camera_from_board": M.tolist(), "rvec": rvec.reshape(3).tolist(),
                        "tvec": [float(v) for v in pose["t"]], "tilt_deg": round(pose["tilt_deg"], 3),
                        "fill": round(pose["fill"], 4)})
        if progress is not None:
            progress(i)
    truth = {
        "board": board.to_dict(),
        "camera": cam.to_dict() | {"dist": [float(v) for v in d]},
        "width": w, "height": h, "K": K.tolist(), "dist": [float(v) for v in d],
        "format": fmt, "seed": seed,
        "board_frame": "origin at the top-left outer corner of the square grid, x along a row, y down, "
                       "z into the board (metres); X_camera = R X_board + t",
        "pixel_convention": "OpenCV: (0, 0) is the centre of the top-left pixel",
        "exposure": {"exposure_s": str(EXPOSURE["exposure_s"]), "f_number": EXPOSURE["f_number"],
                     "iso": EXPOSURE["iso"]},
        "views": records,
    }
    atomic_write_json(out / "truth.json", truth)
    return truth
