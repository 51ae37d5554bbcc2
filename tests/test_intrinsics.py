"""``unlight calibrate intrinsics`` against ground truth: virtual boards (sim/boards.py, with
lens distortion, through the sensor and the DNG/PNG writers) and OpenCV's own calibration of
real chessboard photos (../shared/fixtures/real2/chessboard_9x6, skipped when absent); and
every bad input through the CLI: one line, a non-zero exit, nothing written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from calibrate.intrinsics import (BoardSpecError, IntrinsicsError, calibrate_images, calibrate_views,
                                  detect_board, edge_width_px, load_grey, parse_board)
from rigs.camera import Camera, load_camera
from sim.boards import write_boards
from unlight_cli import main

cv2 = pytest.importorskip("cv2")

CHESS = "chessboard:9x6:0.025"
# the example board, turned to landscape (7 × 5 squares) to fill a landscape frame
CHARUCO = "charuco:7x5:0.04:0.02:DICT_6X6_250"


def _real_chessboard() -> Path | None:
    here = Path(__file__).resolve().parents[1]
    for base in (here.parent, here.parent.parent):  # /work/main → /work; a worktree /work/wt/x → /work
        d = base / "shared" / "fixtures" / "real2" / "chessboard_9x6"
        if d.is_dir():
            return d
    return None


@pytest.fixture(scope="module")
def chess_dng(tmp_path_factory):
    out = tmp_path_factory.mktemp("chess_dng")
    truth = write_boards(out, parse_board(CHESS), views=20, seed=3, fmt="dng", size=(720, 480))
    return out, truth


@pytest.fixture(scope="module")
def charuco_png(tmp_path_factory):
    out = tmp_path_factory.mktemp("charuco_png")
    # 6×6-bit markers at half the square need ≈ 3 px a bit: the board fills half the frame or more
    truth = write_boards(out, parse_board(CHARUCO), views=16, seed=3, fmt="png", size=(960, 640),
                         fill=(0.5, 0.85))
    return out, truth


def _model_error_px(truth: dict, K: np.ndarray, dist: np.ndarray, board) -> float:
    """The largest distance, over a grid of the part of the frame the boards covered (the convex
    hull of every view's true corners), between where the true and the fitted camera put the
    same ray: focal length, centre and distortion together."""
    w, h = truth["width"], truth["height"]
    Kt, dt = np.array(truth["K"]), np.array(truth["dist"])
    true_cam = Camera(w, h, Kt, np.eye(4), dt)
    seen = []
    for v in truth["views"]:
        M = np.array(v["camera_from_board"])
        seen.append(true_cam.project_camera_frame(board.object_points() @ M[:3, :3].T + M[:3, 3]))
    seen = np.concatenate(seen)
    seen = seen[(seen[:, 0] >= 0) & (seen[:, 0] <= w - 1) & (seen[:, 1] >= 0) & (seen[:, 1] <= h - 1)]
    hull = cv2.convexHull(seen.astype(np.float32))
    grid = np.stack(np.meshgrid(np.linspace(0, w - 1, 49), np.linspace(0, h - 1, 33)), axis=-1).reshape(-1, 2)
    inside = np.array([cv2.pointPolygonTest(hull, (float(x), float(y)), False) >= 0 for x, y in grid])
    px = grid[inside].reshape(-1, 1, 2)
    assert len(px) > 0.4 * len(grid)  # the boards covered a good part of the frame
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rays = cv2.undistortPoints(px, Kt, dt, None, None, None, crit)
    rays = np.concatenate([rays.reshape(-1, 2), np.ones((len(px), 1))], axis=1)
    got = Camera(w, h, K, np.eye(4), dist).project_camera_frame(rays)
    return float(np.max(np.linalg.norm(got - px.reshape(-1, 2), axis=1)))


def _check_against_truth(cam: dict, truth: dict, board) -> dict:
    K, Kt = np.array(cam["K"]), np.array(truth["K"])
    m = {"fx_rel": K[0, 0] / Kt[0, 0] - 1, "fy_rel": K[1, 1] / Kt[1, 1] - 1,
         "cx_px": K[0, 2] - Kt[0, 2], "cy_px": K[1, 2] - Kt[1, 2], "rms_px": cam["rms_px"],
         "model_px": _model_error_px(truth, K, np.array(cam["dist"]), board)}
    assert abs(m["fx_rel"]) < 0.005 and abs(m["fy_rel"]) < 0.005, m
    assert abs(m["cx_px"]) < 1.0 and abs(m["cy_px"]) < 1.0, m
    assert m["rms_px"] <= 0.3, m
    # the fitted lens within a pixel of the true one wherever the boards were seen, while
    # dropping the distortion would be several pixels off
    assert m["model_px"] < 1.5, m
    assert _model_error_px(truth, K, np.zeros(5), board) > 4.0
    return m


@pytest.mark.parametrize("spec, want", [
    ("chessboard:9x6:0.025", ("chessboard", 9, 6, 0.025, None, None)),
    ("charuco:5x7:0.04:0.02:DICT_6X6_250", ("charuco", 5, 7, 0.04, 0.02, "DICT_6X6_250")),
    ("ChArUco:5X7:0.04:0.02:dict_4x4_50", ("charuco", 5, 7, 0.04, 0.02, "DICT_4X4_50")),
])
def test_parse_board(spec, want):
    b = parse_board(spec)
    assert (b.kind, b.cols, b.rows, b.square_m, b.marker_m, b.dictionary) == want
    assert parse_board(b.spec) == b


@pytest.mark.parametrize("spec, message", [
    ("chessboard:9x6", "expected 3 fields"),
    ("chessboard:9-6:0.025", "is not COLSxROWS"),
    ("chessboard:9x6:-1", "must be a finite length > 0"),
    ("chessboard:1x6:0.025", "2..200 inner corners"),
    ("charuco:5x7:0.04:0.05:DICT_6X6_250", "must be smaller than the square"),
    ("charuco:5x7:0.04:0.02:DICT_7X7", "unknown ArUco dictionary"),
    ("charuco:20x20:0.04:0.02:DICT_4X4_50", "has only 50"),
    ("circles:4x11:0.02", "unknown board kind"),
])
def test_parse_board_refuses(spec, message):
    with pytest.raises(BoardSpecError, match=message):
        parse_board(spec)


def test_virtual_chessboard_dng_through_the_cli(chess_dng, tmp_path, capsys):
    folder, truth = chess_dng
    out = tmp_path / "camera.json"
    photos = [str(folder / v["image"]) for v in truth["views"]]
    assert main(["calibrate", "intrinsics", *photos, "--board", CHESS, "-o", str(out), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(out.read_text())
    cam = load_camera(out)  # DESIGN.md's camera JSON, informational keys accepted
    assert (cam.width, cam.height) == (720, 480) and np.allclose(cam.world_from_camera, np.eye(4))
    m = _check_against_truth(printed, truth, parse_board(CHESS))
    print("virtual chessboard (DNG):", {k: round(float(v), 5) for k, v in m.items()})
    assert len(printed["views"]) + len(printed["rejected"]) == len(photos)
    assert len(printed["views"]) >= 18
    assert all(v["corners"] == 54 and v["rms_px"] < 1.0 for v in printed["views"])
    assert printed["board"]["spec"] == CHESS and len(printed["dist"]) == 5


def test_virtual_charuco_png(charuco_png):
    folder, truth = charuco_png
    cam = calibrate_images([folder / v["image"] for v in truth["views"]], parse_board(CHARUCO))
    m = _check_against_truth(cam, truth, parse_board(CHARUCO))
    print("virtual ChArUco (PNG):", {k: round(float(v), 5) for k, v in m.items()})
    assert len(cam["views"]) >= 12
    # partial views count: the board is often seen in part
    assert all(6 <= v["corners"] <= 24 for v in cam["views"])


@pytest.mark.slow
@pytest.mark.parametrize("spec", [CHESS, CHARUCO])
def test_virtual_boards_at_full_sensor_size(tmp_path, spec):
    """The structure camera's own 1536 × 1024 DNGs, 20 views (≈ 1 min)."""
    truth = write_boards(tmp_path, parse_board(spec), views=20, seed=11, fmt="dng", size=(1536, 1024),
                         fill=(0.2, 0.8) if spec == CHESS else (0.45, 0.85))
    cam = calibrate_images([tmp_path / v["image"] for v in truth["views"]], parse_board(spec))
    m = _check_against_truth(cam, truth, parse_board(spec))
    print(f"full size {spec}:", {k: round(float(v), 5) for k, v in m.items()}, cam["notes"][0])


def test_fix_aspect_keeps_one_focal_length(charuco_png):
    folder, truth = charuco_png
    cam = calibrate_images([folder / v["image"] for v in truth["views"][:8]], parse_board(CHARUCO),
                           fix_aspect=True)
    K = np.array(cam["K"])
    assert K[0, 0] == pytest.approx(K[1, 1], rel=1e-9)
    assert K[0, 0] == pytest.approx(truth["K"][0][0], rel=0.01)
    assert any("CALIB_FIX_ASPECT_RATIO" in n for n in cam["notes"])


def test_real_chessboard_against_opencv_reference():
    folder = _real_chessboard()
    if folder is None:
        pytest.skip("../shared/fixtures/real2/chessboard_9x6 not present")
    photos = sorted(folder.glob("right*.jpg"))
    assert len(photos) == 13
    fs = cv2.FileStorage(str(folder / "intrinsics.yml"), cv2.FILE_STORAGE_READ)
    M2 = fs.getNode("M2").mat()
    fs.release()
    cam = calibrate_images(photos, parse_board(CHESS))
    K = np.array(cam["K"])
    fx_rel, fy_rel = K[0, 0] / M2[0, 0] - 1, K[1, 1] / M2[1, 1] - 1
    print(f"real chessboard: fx {K[0, 0]:.2f} vs M2 {M2[0, 0]:.2f} ({fx_rel:+.3%}), "
          f"fy {K[1, 1]:.2f} vs {M2[1, 1]:.2f} ({fy_rel:+.3%}), rms {cam['rms_px']} px")
    assert abs(fx_rel) < 0.01 and abs(fy_rel) < 0.01
    assert (cam["width"], cam["height"]) == (640, 480)
    assert cam["rms_px"] < 0.5 and len(cam["views"]) >= 11


def test_edge_width_agrees_with_opencv(chess_dng):
    folder, truth = chess_dng
    grey = load_grey(folder / truth["views"][0]["image"])
    for sigma in (0.0, 2.0):
        g = grey if sigma == 0 else cv2.GaussianBlur(grey, (0, 0), sigma)
        ok, corners = cv2.findChessboardCornersSB(g, (9, 6), flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        assert ok
        ours = edge_width_px(g, corners.reshape(-1, 2), np.arange(54), 9)
        theirs = cv2.estimateChessboardSharpness(g, (9, 6), corners)[0][0]
        assert ours == pytest.approx(theirs, rel=0.3), (sigma, ours, theirs)
        if sigma:
            assert ours > 4.0  # what --max-edge-px refuses by default


def test_outlier_view_is_dropped_and_named():
    """calibrate_views on exact projections (+0.05 px noise) and one view whose corners were
    mismatched by 3 px: the outlier goes, the camera stays right."""
    board = parse_board(CHESS)
    K = np.array([[800.0, 0, 401.3], [0, 800.0, 298.2], [0, 0, 1]])
    dist = np.array([-0.1, 0.04, 0.0005, -0.0004, 0.0])
    rng = np.random.default_rng(11)
    obj = board.object_points()
    objs, imgs = [], []
    for k in range(8):
        rvec = rng.uniform(-0.6, 0.6, 3)
        tvec = np.array([-0.1 + 0.02 * k, -0.08, 0.5 + 0.05 * k])
        p, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
        p = p.reshape(-1, 2) + rng.normal(0, 0.05, (len(obj), 2))
        if k == 5:
            p += rng.normal(0, 3.0, p.shape)
        objs.append(obj)
        imgs.append(p)
    cal = calibrate_views(objs, imgs, (800, 600), max_view_rms=1.0)
    assert [i for i, _ in cal.outliers] == [5] and 5 not in cal.used
    assert cal.rms_px < 0.1
    # (8 central views at 0.05 px: the principal point is known to ~1 px, see the virtual tests)
    assert abs(cal.K[0, 0] / 800 - 1) < 0.003 and abs(cal.K[0, 2] - 401.3) < 3
    keep_all = calibrate_views(objs, imgs, (800, 600), max_view_rms=None)
    assert keep_all.outliers == [] and keep_all.rms_px > 0.5


# ----------------------------------------------------------------------------- bad input
def _run(argv, capsys):
    code = main(["calibrate", "intrinsics", *argv])
    err = capsys.readouterr().err.strip()
    return code, err


def test_blurred_photo_is_rejected_by_name(chess_dng, tmp_path, capsys):
    folder, truth = chess_dng
    photos = [folder / v["image"] for v in truth["views"][:3]]
    blurred = tmp_path / "shaky.png"
    cv2.imwrite(str(blurred), cv2.GaussianBlur(load_grey(folder / truth["views"][3]["image"]), (0, 0), 3.0))
    out = tmp_path / "cam.json"
    code, err = _run([*map(str, photos), str(blurred), "--board", CHESS, "-o", str(out)], capsys)
    assert code == 0, err
    cam = json.loads(out.read_text())
    assert [r["image"] for r in cam["rejected"]] == [str(blurred)]
    assert cam["rejected"][0]["reason"].startswith("blurred (edge width")
    assert "shaky.png: blurred (edge width" in " ".join(err.split())
    assert len(cam["views"]) == 3


def _walls(tmp_path: Path, n: int, size=(720, 480)) -> list[str]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        small = rng.uniform(0, 255, (12, 16)).astype(np.float32)
        img = cv2.resize(small, size, interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)
        p = tmp_path / f"wall_{i}.jpg"
        cv2.imwrite(str(p), img)
        out.append(str(p))
    return out


def test_no_board_anywhere_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "cam.json"
    code, err = _run([*_walls(tmp_path, 3), "--board", CHESS, "-o", str(out)], capsys)
    assert code == 1
    assert err == f"unlight: error: no {CHESS} board found in any of the 3 photos (check --board: a " \
                  "chessboard is given by its inner corners, cols x rows)"
    assert not out.exists()


def test_fewer_than_three_views(chess_dng, tmp_path, capsys):
    folder, truth = chess_dng
    photos = [str(folder / v["image"]) for v in truth["views"][:2]] + _walls(tmp_path, 1)
    out = tmp_path / "cam.json"
    code, err = _run([*photos, "--board", CHESS, "-o", str(out)], capsys)
    assert code == 1 and len(err.splitlines()) == 1
    assert "only 2 usable view(s) of the board in 3 photos, need at least 3" in err and "wall_0.jpg" in err
    assert not out.exists()


def test_bad_board_spec_exits_2(tmp_path, capsys):
    out = tmp_path / "cam.json"
    code, err = _run(["a.jpg", "--board", "chessboard:9x6:0.025:3", "-o", str(out)], capsys)
    assert code == 2 and len(err.splitlines()) == 1 and "--board 'chessboard:9x6:0.025:3'" in err
    code, err = _run(["a.jpg", "--board", CHESS, "-o", str(out), "--max-view-rms", "nan"], capsys)
    assert code == 2 and "--max-view-rms: expected a finite number > 0" in err
    assert not out.exists()


@pytest.mark.parametrize("name, data", [
    ("corrupt.jpg", b"\xff\xd8\xff\xe0 this is not a JPEG"),
    ("empty.png", b""),
    ("garbage.dng", b"II*\x00" + bytes(200)),
])
def test_corrupt_photo_is_one_line(chess_dng, tmp_path, capsys, name, data):
    folder, truth = chess_dng
    bad = tmp_path / name
    bad.write_bytes(data)
    out = tmp_path / "cam.json"
    photos = [str(folder / v["image"]) for v in truth["views"][:1]]
    code, err = _run([*photos, str(bad), "--board", CHESS, "-o", str(out)], capsys)
    assert code == 1 and len(err.splitlines()) == 1, err
    assert str(bad) in err and "Traceback" not in err
    assert not out.exists()


def test_photos_of_different_sizes_name_the_odd_one(chess_dng, tmp_path, capsys):
    folder, truth = chess_dng
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((200, 300), np.uint8))
    out = tmp_path / "cam.json"
    code, err = _run([str(folder / truth["views"][0]["image"]), str(small), "--board", CHESS, "-o", str(out)],
                     capsys)
    assert code == 1 and len(err.splitlines()) == 1
    assert f"{small}: 300×200 pixels, but" in err and "720×480" in err
    assert not out.exists()


def test_missing_photo(tmp_path, capsys):
    code, err = _run([str(tmp_path / "nope.jpg"), "--board", CHESS, "-o", str(tmp_path / "c.json")], capsys)
    assert code == 1 and err == f"unlight: error: {tmp_path / 'nope.jpg'}: no such photo"


def test_api_errors_are_intrinsics_errors(tmp_path):
    with pytest.raises(IntrinsicsError, match="no photos given"):
        calibrate_images([], parse_board(CHESS))
    shutil.copy(Path(__file__), tmp_path / "x.tif")
    with pytest.raises(IntrinsicsError, match="not an image OpenCV can decode"):
        load_grey(tmp_path / "x.tif")
    det = detect_board(np.full((100, 100), 128, np.uint8), parse_board(CHARUCO))
    assert not det.usable and det.reason == "no board found"
