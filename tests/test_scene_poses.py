"""`unlight scene poses` at a small size: mixed photo formats, refusal by name, bad input.

Six real photos of the Middlebury temple ring (adjacent views) are posed through the CLI,
two of them handed over as DNG (mosaicked, written by sim.dng, read back through
calibrate.raw) and two as linear EXR, so every loader feeds COLMAP; the poses must agree
with the gantry calibration as in the full test. The virtual temple photographed for
photogrammetry (sim.sfm_views) is the slow end-to-end test.
"""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pycolmap")
cv2 = pytest.importorskip("cv2")

from scene.poses import read_poses, read_report  # noqa: E402
from test_scene_poses_middlebury import RING, _camera_json, _gantry, errors  # noqa: E402
from unlight_cli import main  # noqa: E402

VIEWS = [f"templeSR{i:04d}" for i in range(6, 12)]
need_ring = pytest.mark.skipif(not (RING / "templeSR_par.txt").is_file(), reason="Middlebury fixture absent")


def _linear(png: Path) -> np.ndarray:
    s = cv2.imread(str(png), cv2.IMREAD_COLOR)[:, :, ::-1].astype(np.float64) / 255
    return np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4)


def _as_dng(png: Path, out: Path) -> None:
    from sim.dng import save_dng

    lin = _linear(png)
    m = np.empty(lin.shape[:2])
    m[0::2, 0::2], m[0::2, 1::2], m[1::2, 0::2], m[1::2, 1::2] = (lin[0::2, 0::2, 0], lin[0::2, 1::2, 1],
                                                                  lin[1::2, 0::2, 1], lin[1::2, 1::2, 2])
    mosaic = np.round(512 + m * (16383 - 512)).astype(np.uint16)
    save_dng(out, mosaic, make="unlight", model="test", cfa="RGGB", black_level=512, white_level=16383,
             color_matrix=np.eye(3), as_shot_neutral=[1.0, 1.0, 1.0], exposure_s=Fraction(1, 100),
             f_number=8.0, iso=100)


def _photos(tmp_path: Path) -> list[str]:
    from calibrate.exr import write_exr

    d = tmp_path / "photos"
    d.mkdir()
    out = []
    for k, v in enumerate(VIEWS):
        src = RING / f"{v}.png"
        if k in (1, 4):
            _as_dng(src, d / f"{v}.dng")
            out.append(str(d / f"{v}.dng"))
        elif k in (2, 3):
            write_exr(d / f"{v}.exr", (_linear(src) * 40.0).astype(np.float32))
            out.append(str(d / f"{v}.exr"))
        else:
            out.append(str(src))
    return out


@need_ring
def test_poses_cli_mixed_formats_and_refusal(tmp_path, capsys):
    photos = _photos(tmp_path)
    cam = _camera_json(tmp_path)
    out = tmp_path / "poses"
    assert main(["scene", "poses", *photos, "--camera", str(cam), "-o", str(out), "--json", "--threads", "2"]) == 0
    rep = json.loads(capsys.readouterr().out)
    cams = read_poses(out)
    assert set(cams) == set(VIEWS), rep["unregistered"]
    _, truth = _gantry()
    rot, centre, _ = errors(cams, truth)
    assert rot < 1.0 and centre < 0.02, (rot, centre)
    errs = {s: json.loads((out / f"{s}.json").read_text())["reprojection_px"] for s in VIEWS}
    assert all(0 < e < 1.0 for e in errs.values())
    assert (out / "points.ply").is_file() and rep["points"] > 100
    # a threshold between the best and the worst photo refuses the worst by name, writes no file for it
    worst = max(errs, key=errs.get)
    limit = (max(errs.values()) + min(errs.values())) / 2
    out2 = tmp_path / "poses2"
    assert main(["scene", "poses", *photos, "--camera", str(cam), "-o", str(out2), "--threads", "2",
                 "--max-reprojection-px", f"{limit:.6f}"]) == 0
    err = capsys.readouterr().err
    refused = read_report(out2)["refused"]
    assert any(Path(p).stem == worst for p in refused), refused
    assert f"refused: {Path([p for p in photos if Path(p).stem == worst][0]).name}" in err
    assert not (out2 / f"{worst}.json").exists()


def _fails(capsys, args, code, *needles):
    assert main(args) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("unlight: error: "), err
    for n in needles:
        assert n in err[0], err[0]


@need_ring
def test_poses_bad_input_one_line_nothing_written(tmp_path, capsys):
    cam = _camera_json(tmp_path)
    out = tmp_path / "poses"
    a = RING / "templeSR0001.png"
    dup = tmp_path / "other"
    dup.mkdir()
    (dup / "templeSR0001.jpg").write_bytes(b"")
    _fails(capsys, ["scene", "poses", str(a), str(dup / "templeSR0001.jpg"), "--camera", str(cam), "-o", str(out)],
           1, "templeSR0001", "same", "stem")
    txt = tmp_path / "notes.txt"
    txt.write_text("x")
    _fails(capsys, ["scene", "poses", str(a), str(txt), "--camera", str(cam), "-o", str(out)], 1, "notes.txt", "suffix")
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((240, 320, 3), np.uint8))
    _fails(capsys, ["scene", "poses", str(a), str(small), "--camera", str(cam), "-o", str(out)],
           1, "small.png", "320×240", "640×480")
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    _fails(capsys, ["scene", "poses", str(a), str(broken), "--camera", str(cam), "-o", str(out)], 1, "broken.png")
    _fails(capsys, ["scene", "poses", str(a), str(a), "--camera", str(tmp_path / "nope.json"), "-o", str(out)],
           1, "nope.json")
    _fails(capsys, ["scene", "poses", str(a), "--camera", str(cam), "-o", str(out), "--max-reprojection-px", "-1"],
           2, "--max-reprojection-px")
    _fails(capsys, ["scene", "poses", str(a), "--camera", str(cam), "-o", str(out), "--overlap", "0"], 2, "--overlap")
    _fails(capsys, ["scene", "poses", str(a), "--camera", str(cam), "-o", str(out)], 1, "at least 2 photos")
    assert not out.exists()


def test_previews_of_tiff_and_float_inputs(tmp_path):
    from scene.sfm import load_preview, to_srgb8

    ramp = (np.arange(64 * 48 * 3, dtype=np.float64).reshape(48, 64, 3) / (64 * 48 * 3))
    t16 = tmp_path / "a.tif"
    cv2.imwrite(str(t16), np.round(ramp * 65535).astype(np.uint16)[:, :, ::-1])
    got = load_preview(t16)
    assert got.shape == (48, 64, 3) and got.dtype == np.uint8
    assert np.abs(got.astype(int) - np.round(ramp * 255).astype(int)).max() <= 1  # 16 → 8 bit, channel order kept
    # linear → sRGB: the 99th percentile of luminance lands at 0.9 (sRGB code ≈ 243)
    lin = np.full((10, 10, 3), 0.5, np.float32)
    assert int(to_srgb8(lin)[0, 0, 0]) == round(255 * (1.055 * 0.9 ** (1 / 2.4) - 0.055))
