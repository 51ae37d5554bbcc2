"""``--demosaic NAME`` of ``unlight calibrate hdr`` / ``calibrate session`` (real DNG brackets
from the sensor model), the HDR pipeline's chunked entry with either method, and the demo
budget's stage e following the method of the calibrated photos."""

from __future__ import annotations

import json
from fractions import Fraction

import numpy as np
import pytest

from calibrate.demosaic import DESCRIPTIONS
from calibrate.exr import read_exr, write_exr
from sim.sensor import structure_sensor
from unlight_cli import main

H, W = 64, 96


def _texture(h=H, w=W):
    """Fine constant-hue texture (0.2 … 0.3 cycles/px) on an HDR ramp: where the methods differ."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    lum = np.exp((x / w) * np.log(50.0)) * (1.6 + np.cos(2 * np.pi * (0.21 * x + 0.07 * y))
                                            * np.cos(2 * np.pi * 0.27 * y))
    return (100.0 * lum[..., None] * np.array([0.9, 1.0, 0.7], np.float32)).astype(np.float32)


def _bracket(tmp_path, rad):
    s = structure_sensor(W, H)
    rng = np.random.default_rng(8)
    paths = []
    for i, t in enumerate((Fraction(1, 1000), Fraction(1, 250), Fraction(1, 60))):
        p = tmp_path / f"b{i}.dng"
        p.write_bytes(s.capture(rad, exposure_s=t, f_number=8, iso=100, rng=rng))
        paths.append(str(p))
    return paths


def test_cli_hdr_demosaic_option(tmp_path, capsys):
    rad = _texture()
    paths = _bracket(tmp_path, rad)
    err = {}
    for name in ("hue", "menon-log", "mlri-log"):
        out = tmp_path / f"{name}.exr"
        args = ["calibrate", "hdr", *paths, "-o", str(out), "--json"] + (["--demosaic", name] if name != "hue" else [])
        assert main(args) == 0
        json.loads(capsys.readouterr().out)
        img, meta = read_exr(out)
        assert meta["demosaic"] == DESCRIPTIONS[name]
        err[name] = np.median(np.abs(img[8:-8, 8:-8] / rad[8:-8, 8:-8] - 1))
    # measured (median, shot noise included): hue 14.4 %, menon-log 6.3 %, mlri-log 4.8 %
    assert err["menon-log"] < 0.75 * err["hue"], err
    assert err["mlri-log"] < 0.9 * err["menon-log"], err


def test_cli_demosaic_bad_values(tmp_path, capsys):
    paths = _bracket(tmp_path, _texture())
    with pytest.raises(SystemExit) as e:
        main(["calibrate", "hdr", *paths, "-o", str(tmp_path / "x.exr"), "--demosaic", "vng"])
    assert e.value.code == 2
    assert "--demosaic" in capsys.readouterr().err
    # JPEG brackets are demosaiced by the camera: one line, exit 2 (a usage error), nothing written
    import cv2

    jpgs = []
    for i in range(2):
        p = tmp_path / f"f{i}.jpg"
        cv2.imwrite(str(p), np.full((16, 16, 3), 60 * (i + 1), np.uint8))
        jpgs.append(str(p))
    code = main(["calibrate", "hdr", *jpgs, "-o", str(tmp_path / "l.exr"), "--demosaic", "menon-log"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--demosaic: only for RAW brackets" in err[0]
    assert not (tmp_path / "l.exr").exists()


def test_cli_session_demosaic(tmp_path, capsys):
    from test_hdr_cli import _write_session

    s = tmp_path / "S"
    s.mkdir()
    _write_session(s)
    assert main(["calibrate", "session", str(s), "--json", "--no-lighting", "--demosaic", "menon-log"]) == 0
    capsys.readouterr()
    _, meta = read_exr(s / "calibrated" / "hdr" / "structure" / "0000.exr")
    assert meta["demosaic"] == DESCRIPTIONS["menon-log"]


def test_merge_bracket_rejects_unknown_method():
    from calibrate.demosaic import DemosaicError
    from calibrate.hdr import merge_bracket

    with pytest.raises(DemosaicError, match="unknown method 'ahd'"):
        merge_bracket(np.zeros((1, 4, 4), np.uint16), [], demosaic="ahd")


def test_budget_follows_the_calibrated_photos(tmp_path):
    from demo.budget import calibrated_demosaic

    (tmp_path / "p").mkdir()
    for name in ("menon-log", "mlri-log", "hue"):
        write_exr(tmp_path / "p" / "0000.exr", np.ones((4, 4, 3), np.float32),
                  attributes={"demosaic": DESCRIPTIONS[name]})
        (tmp_path / "scene.json").write_text(json.dumps({"photos": [{"image": "p/0000.exr"}]}))
        assert calibrated_demosaic(tmp_path / "scene.json") == name
