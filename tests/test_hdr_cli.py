"""``unlight calibrate hdr`` and ``unlight calibrate session`` end to end (real DNG files
from the sensor model, a real journal written with rigs.session.Journal)."""

from __future__ import annotations

import hashlib
import json
from fractions import Fraction

import numpy as np
import pytest

from calibrate.exr import read_exr
from rigs.exposure import format_exposure
from rigs.model import load_rig, preset_path
from rigs.session import Journal, raw_path
from sim.sensor import probe_sensor, structure_sensor
from unlight_cli import main

H, W = 64, 96


def _radiance(scale=1.0, h=H, w=W):
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    lum = np.exp((x / w) * np.log(300.0)) * (1 + 0.2 * np.sin(y / 5))
    return (scale * lum[..., None] * np.array([1.0, 0.9, 0.8], np.float32)).astype(np.float32)


def _bracket(tmp_path, exps=(Fraction(1, 1000), Fraction(1, 250), Fraction(1, 60))):
    s = structure_sensor(W, H)
    rng = np.random.default_rng(4)
    rad = _radiance(100.0)
    paths = []
    for i, t in enumerate(exps):
        p = tmp_path / f"b{i}.dng"
        p.write_bytes(s.capture(rad, exposure_s=t, f_number=8, iso=100, rng=rng))
        paths.append(str(p))
    return paths, rad


def test_cli_hdr_json(tmp_path, capsys):
    paths, rad = _bracket(tmp_path)
    out = tmp_path / "o.exr"
    assert main(["calibrate", "hdr", *paths, "-o", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["width"] == W and [f["exposure_s"] for f in res["frames"]] == ["1/1000", "1/250", "1/60"]
    img, meta = read_exr(out)
    assert abs(np.median(img[4:-4, 4:-4] / rad[4:-4, 4:-4]) - 1) < 0.01
    assert meta["exposures"] == ["1/1000", "1/250", "1/60"]


def test_cli_hdr_half_and_overrides(tmp_path, capsys):
    paths, rad = _bracket(tmp_path)
    out = tmp_path / "h.exr"
    # the middle frame mislabelled via the command line: measured and corrected
    assert main(["calibrate", "hdr", *paths, "-o", str(out), "--half",
                 "--exposure", "1/1000", "1/200", "1/60"]) == 0
    text = capsys.readouterr()
    assert "exposure corrected for frame(s) [1]" in text.out
    img, _ = read_exr(out)
    assert abs(np.median(img[4:-4, 4:-4] / rad[4:-4, 4:-4]) - 1) < 0.01


@pytest.mark.parametrize("form", [
    ["--exposure", "1/1000", "--exposure", "1/200", "--exposure", "1/60"],   # repeated, as capture shoot
    ["--exposure", "1/1000", "1/200", "1/60"],                               # the list form still works
    ["--exposure", "1/1000", "1/200", "--exposure", "1/60"],                 # and the two mix
], ids=["repeated", "list", "mixed"])
def test_cli_hdr_exposure_forms(tmp_path, capsys, form):
    paths, _ = _bracket(tmp_path)
    out = tmp_path / "r.exr"
    assert main(["calibrate", "hdr", *paths, "-o", str(out), "--json", "--no-ratio-check", *form]) == 0
    res = json.loads(capsys.readouterr().out)
    assert [f["exposure_s"] for f in res["frames"]] == ["1/1000", "1/200", "1/60"]


@pytest.mark.parametrize("case,pattern", [
    ("corrupt", "bad.dng: not a RAW file LibRaw can decode"),
    ("truncated", "b0.dng: truncated RAW"),
    ("mixed", "mixed cameras in one bracket"),
    ("noexp", "missing exposure time"),
    ("clipped", "no usable photosite"),
    ("nargs", "--exposure: give one value or one per RAW"),
])
def test_cli_hdr_errors_one_line(tmp_path, capsys, case, pattern, shared_fixtures):
    paths, _ = _bracket(tmp_path)
    args = list(paths)
    if case == "corrupt":
        bad = tmp_path / "bad.dng"
        bad.write_bytes(b"\x00garbage" * 500)
        args = [paths[0], str(bad)]
    elif case == "truncated":
        data = open(paths[0], "rb").read()
        open(paths[0], "wb").write(data[: len(data) // 2])
    elif case == "mixed":
        n = tmp_path / "n.dng"
        n.write_bytes(probe_sensor(W, H).capture(_radiance(), exposure_s=Fraction(1, 100), f_number=8,
                                                  iso=100, rng=np.random.default_rng(0)))
        args = [paths[0], str(n)]
    elif case == "noexp":
        args = [str(shared_fixtures / "raw" / "colorchart.dng")]
    elif case == "clipped":
        s = structure_sensor(W, H)
        c = tmp_path / "c.dng"
        c.write_bytes(s.capture(np.full((H, W, 3), 1e9, np.float32), exposure_s=Fraction(1, 10),
                                f_number=8, iso=100, rng=np.random.default_rng(0)))
        args = [str(c)]
    elif case == "nargs":
        args = paths + ["--exposure", "1/10", "1/20"]
    code = main(["calibrate", "hdr", *args, "-o", str(tmp_path / "x.exr")])
    err = capsys.readouterr().err.strip()
    assert code == (2 if case == "nargs" else 1)   # a bad option value is a usage error
    assert len(err.splitlines()) == 1 and err.startswith("unlight: error:")
    assert pattern in err
    assert not (tmp_path / "x.exr").exists()


def _zero_exposure_time(data: bytes) -> bytes:
    import struct

    b = bytearray(data)
    entry = b.find(struct.pack("<HHI", 33434, 5, 1))  # the ExposureTime IFD entry
    (off,) = struct.unpack("<I", b[entry + 8:entry + 12])
    b[off:off + 8] = struct.pack("<II", 0, 1)
    return bytes(b)


def _write_session(root, *, corrupt=None, noexp=None, with_cameras=True):
    """A session directory as capture writes it: journal records walking each frame through
    planned → exposure_set → fired → matched → saved, RAW files under raw/<camera>/."""
    rig = load_rig(preset_path("virtual"))
    plan = rig.plan("sunny")
    sensors = {"structure": structure_sensor(W, H), "probe": probe_sensor(W, H)}
    rad = {"structure": _radiance(100.0), "probe": _radiance(2000.0)}
    j = Journal(root / "journal.jsonl")
    j.append({"type": "session", "version": 1, "rig": rig.to_dict(), "plan": "sunny", "shots": 2})
    rng = np.random.default_rng(11)
    for shot in range(2):
        rec = {"type": "shot", "shot": shot}
        if with_cameras:
            rec["cameras"] = {"probe": {"width": W, "height": H,
                                        "K": [[100, 0, 47.5], [0, 100, 31.5], [0, 0, 1]],
                                        "world_from_camera": np.eye(4).tolist()}}
        j.append(rec)
        for cam in ("structure", "probe"):
            bp = plan[cam]
            frames = range(3) if cam == "structure" else range(2, 5)  # ND 3 and open frames
            for k, fr in enumerate(frames):
                req = {"exposure_s": format_exposure(bp.exposures_s[fr]), "f_number": bp.f_number,
                       "iso": bp.iso, "nd": bp.nd[fr]}
                base = {"shot": shot, "frame": k, "camera": cam}
                j.append({"type": "planned", **base, "requested": req})
                j.append({"type": "exposure_set", **base, "reported": req})
                j.append({"type": "fired", **base, "trigger": {"host_ns": 0}})
                j.append({"type": "matched", **base, "handle": 100 + k, "object": {"filename": "IMG.DNG"}})
                data = sensors[cam].capture(rad[cam], exposure_s=bp.exposures_s[fr], f_number=bp.f_number,
                                            iso=bp.iso, nd_transmittance=bp.nd_transmittance(fr), rng=rng)
                rel = raw_path(cam, shot, k, "dng")
                if corrupt == (shot, cam, k):
                    data = data[: len(data) // 3]
                if noexp == (shot, cam, k):
                    data = _zero_exposure_time(data)
                (root / rel).parent.mkdir(parents=True, exist_ok=True)
                (root / rel).write_bytes(data)
                j.append({"type": "saved", **base, "file": rel, "sha256": hashlib.sha256(data).hexdigest(),
                          "size": len(data)})
    j.close()
    return rad


def test_cli_session(tmp_path, capsys):
    s = tmp_path / "S"
    s.mkdir()
    rad = _write_session(s, corrupt=(1, "structure", 1), noexp=(0, "probe", 1))
    code = main(["calibrate", "session", str(s), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    cal = s / "calibrated"
    summary = json.loads((cal / "calibration.json").read_text())
    for shot in ("0000", "0001"):
        for cam in ("structure", "probe"):
            e = summary["shots"][shot][cam]
            assert e["ok"], e
            img, meta = read_exr(cal / "hdr" / cam / f"{shot}.exr")
            assert abs(np.median(img[4:-4, 4:-4] / rad[cam][4:-4, 4:-4]) - 1) < 0.015, (shot, cam)
    # the probe's ND 3 frames were normalised with T = 10^-3 from the rig plan
    _, meta = read_exr(cal / "hdr" / "probe" / "0000.exr")
    assert meta["ndTransmittances"] == pytest.approx([1e-3, 1.0, 1.0])
    # the truncated frame was reported and left out; the rest of its bracket merged
    bad = summary["shots"]["0001"]["structure"]
    assert len(bad["frames"]) == 2 and "truncated" in bad["skipped_frames"][0]["error"]
    assert any("0001_01.dng" in f["error"] for f in summary["failures"])
    # lighting: either recovered by the probe code or clearly reported as skipped/failed
    for shot in ("0000", "0001"):
        lit = summary["lighting"][shot]
        assert lit.get("ok") or lit.get("skipped") or lit.get("error")
    assert out["output"] == str(cal)
    # a frame without an EXIF exposure time used the journal's reported one, and said so
    probe0 = summary["shots"]["0000"]["probe"]
    assert any("exposure_s not in EXIF, used the reported value 1/8000" in n for n in probe0["notes"])
    assert probe0["frames"][1]["exposure_source"] == "override"


def test_cli_session_errors(tmp_path, capsys):
    code = main(["calibrate", "session", str(tmp_path / "nope")])
    err = capsys.readouterr().err.strip()
    assert code == 1 and "not a session directory" in err and len(err.splitlines()) == 1
