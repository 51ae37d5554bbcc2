"""``unlight calibrate colour`` end to end: the virtual ColorChecker under every virtual sky (real
DNGs through the real HDR merge and cv2.mcc), the real colorchart.dng, bad inputs through the
CLI, the DNG dual-illuminant interpolation, and the correction applied by ``calibrate hdr`` and
``calibrate session``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sim import sky
from unlight_cli import main

W, H = 600, 400
REF = "BabelColor Average"  # the reference of the spectra the virtual chart is made of


def _real(name: str) -> Path:
    root = Path(__file__).resolve().parents[1]
    for base in (root.parent / "shared", root.parent.parent / "shared"):
        p = base / "fixtures" / "real" / "raw" / name
        if p.is_file():
            return p
    pytest.skip(f"real fixture {name} not present")


@pytest.fixture(scope="module")
def camera():
    from sim.chart import virtual_camera

    return virtual_camera()


@pytest.fixture(scope="module")
def chart_dngs(tmp_path_factory, camera):
    from sim.chart import chart_dng

    d = tmp_path_factory.mktemp("charts")
    out = {}
    for i, preset in enumerate(sky.preset_names()):
        data, shot = chart_dng(preset, width=W, height=H, seed=i, camera=camera)
        (d / f"{preset}.dng").write_bytes(data)
        out[preset] = (d / f"{preset}.dng", shot)
    return out


@pytest.mark.parametrize("preset", sky.preset_names())
def test_virtual_chart_under_each_sky(preset, chart_dngs, tmp_path, capsys):
    from calibrate.color import REC709_TO_XYZ, camera_to_rec709, dng_color_matrix
    from sim.chart import virtual_camera

    dng, shot = chart_dngs[preset]
    from calibrate.colour import fit_correction

    out = tmp_path / "colour.json"
    assert main(["calibrate", "colour", str(dng), "-o", str(out), "--reference", REF, "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text())["matrix"] == r["matrix"]
    assert (tmp_path / "colour.png").stat().st_size > 1000
    assert len(r["patches"]) == 24 and r["input_encoding"] == "linear" and r["reference"] == REF
    # the patches were sampled where they are: the measured linear RGB equals the true radiance
    # seen through the camera and its DNG matrix (noise, demosaic), within 3 % on the greens (1 % median)
    # a dual-illuminant DNG (Standard A, D65) like a real camera's: the merge interpolates the two
    # matrices at the scene white (DNG spec chapter 6) from its AsShotNeutral
    cam = virtual_camera()
    cm, info = dng_color_matrix(cam.color_matrix_a, 17, cam.color_matrix, 21,
                                as_shot_neutral=shot.info["as_shot_neutral"])
    assert abs(info["cct_k"] - shot.info["cct_k"]) < 0.03 * shot.info["cct_k"]
    truth = shot.info["patch_signal"] @ camera_to_rec709(cm).T
    from calibrate.raw import read_raw

    frame = read_raw(dng)
    assert "ColorMatrix1/2 interpolated" in frame.color_matrix_source and np.allclose(frame.color_matrix, cm, atol=1e-4)
    meas = np.array([p["rgb"] for p in r["patches"]])
    rel = np.abs(meas[:, 1] / truth[:, 1] - 1)
    assert np.median(rel) < 0.01 and rel.max() < 0.03, rel
    # the virtual camera is a real camera's spectral sensitivities, not a colorimetric one: its
    # DNG matrix gets the patches' XYZ only to a few per cent (the error the chart corrects)
    err = np.abs(truth @ REC709_TO_XYZ.T - shot.patch_xyz) / shot.patch_xyz[18, 1]
    assert 0.002 < err.max() < 0.08, err.max()
    # independent of the fit's own target: the corrected patches against the sim's true XYZ (the
    # chart's spectra under the sky's true light), both adapted to D65 from the true light
    import colour

    from calibrate.colour import _expand, adapt, delta_e2000, lab_d65

    xyz_t = shot.patch_xyz
    out = np.array(r["matrix"]) @ (meas / r["exposure"]).T
    ox = (REC709_TO_XYZ @ out).T
    g = list(range(18, 24))
    ox *= (xyz_t[g, 1] @ xyz_t[g, 1]) / (ox[g, 1] @ xyz_t[g, 1])
    cmf = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(colour.SpectralShape(380, 780, 5)).values
    wt = shot.irradiance @ cmf / cmf[:, 1].sum() / np.pi  # a perfect white diffuser's radiance XYZ
    xyz_t, ox = xyz_t / wt[1], ox / wt[1]
    d65 = colour.xy_to_XYZ([0.3127, 0.3290])
    de_true = delta_e2000(lab_d65(adapt(ox, wt, d65)), lab_d65(adapt(xyz_t, wt, d65)))
    # the root-polynomial fit on the same samples (--method finlayson --fit ls): lower in-sample,
    # but it overfits 24 patches (tests/test_colour.py::test_leave_one_out)
    rp = fit_correction(meas, REF, method="finlayson", fit="ls")
    assert np.allclose(_expand(meas / rp["exposure"], "finlayson", 2) @ rp["terms"].T,
                       _expand(meas / rp["exposure"], "finlayson", 2) @ np.array(rp["terms"]).T)
    b, a = r["delta_e"]["before"], r["delta_e"]["after"]
    f = {"mean": float(rp["delta_e_after"].mean()), "max": float(rp["delta_e_after"].max())}
    print(f"\n{preset} ({shot.info['cct_k']:.0f} K, {shot.info['lux']:.0f} lx): ΔE2000 before "
          f"{b['mean']:.2f}/{b['max']:.2f}, after (3×3, ΔE2000 fit, spectral) {a['mean']:.2f}/{a['max']:.2f}, "
          f"against the true colours {de_true.mean():.2f}/{de_true.max():.2f}; root-polynomial LS "
          f"{f['mean']:.2f}/{f['max']:.2f} (mean/max)")
    assert a["mean"] < b["mean"] and f["mean"] < a["mean"]
    assert a["mean"] <= 1.0 and a["max"] <= 3.0      # the target, the default fit
    if preset == "sunset":
        # 3750 K: the light is the CIE daylight basis at the measured white (--light auto chose it
        # over a blackbody: 0.99 against 1.09 measured); against the sim's true colours it stays
        # 1.47, because the white itself, measured through the D65-only DNG matrix, is 0.004 off
        # in y (docs/colour.md, "What limits it")
        assert r["light"] == "daylight" and r["light_fits"]["planckian"] > r["light_fits"]["daylight"] + 0.04
        assert de_true.mean() <= 1.6
    else:
        assert "light_fits" not in r  # above 4000 K both models are CIE daylight
        assert de_true.mean() <= 1.0 and de_true.max() <= 3.0


@pytest.mark.parametrize("preset", ["sunset", pytest.param("sunny-morning", marks=pytest.mark.slow)])
def test_leave_one_out(preset, chart_dngs, tmp_path, capsys):
    """Fit on 23 patches, grade the 24th: the default 3×3 generalises (LOO within 0.25 of the
    in-sample mean), a root-polynomial does not (its worst held-out patch far above its fit's)."""
    from calibrate.colour import fit_correction

    dng, _ = chart_dngs[preset]
    out = tmp_path / "colour.json"
    assert main(["calibrate", "colour", str(dng), "-o", str(out), "--reference", REF, "--leave-one-out",
                 "--no-png"]) == 0
    assert "leave-one-out" in capsys.readouterr().out
    r = json.loads(out.read_text())
    a, lo = r["delta_e"]["after"], r["delta_e"]["leave_one_out"]
    assert len([p["delta_e_loo"] for p in r["patches"]]) == 24
    meas = np.array([p["rgb"] for p in r["patches"]])
    rp = fit_correction(meas, REF, method="finlayson", fit="ls", leave_one_out=True)
    print(f"\n{preset}: 3×3 fit {a['mean']:.2f}/{a['max']:.2f}, leave-one-out {lo['mean']:.2f}/{lo['max']:.2f}; "
          f"root-polynomial fit {rp['delta_e_after'].mean():.2f}/{rp['delta_e_after'].max():.2f}, "
          f"leave-one-out {rp['delta_e_loo'].mean():.2f}/{rp['delta_e_loo'].max():.2f}")
    assert lo["mean"] <= a["mean"] + 0.25 and lo["max"] <= a["max"] + 0.6
    assert lo["mean"] <= (1.25 if preset == "sunset" else 1.1) and lo["max"] <= 3.3  # 1.18 / 1.02 measured
    assert rp["delta_e_loo"].max() > rp["delta_e_after"].max() + 0.2


def test_absolute_scale_and_white_balance(chart_dngs, tmp_path, capsys):
    dng, shot = chart_dngs["overcast"]
    out = tmp_path / "abs.json"
    assert main(["calibrate", "colour", str(dng), "-o", str(out), "--reference", REF, "--absolute",
                 "--white-balance", "--json", "--no-png"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert not (tmp_path / "abs.png").exists()
    m = np.array(r["matrix"])
    white = m @ np.array(r["patches"][18]["rgb"])
    # a white diffuser lit like the chart reads 1, so the white patch reads its reflectance, and,
    # white-balanced, the colour of the reference's white patch under D65
    import colour

    from calibrate.color import XYZ_TO_REC709
    from calibrate.colour import adapt, reference_xyz

    _, xyz, w = reference_xyz(REF)
    expect = XYZ_TO_REC709 @ adapt(xyz[18], w, colour.xy_to_XYZ([0.3127, 0.3290]))
    assert np.allclose(white, expect, rtol=0.02), (white, expect)
    assert r["scale"] == pytest.approx(1 / r["exposure"])


def test_real_colorchart_dng(tmp_path, capsys):
    dng = _real("colorchart.dng")
    out = tmp_path / "colour.json"
    assert main(["calibrate", "colour", str(dng), "-o", str(out)]) == 0
    cap = capsys.readouterr()
    r = json.loads(out.read_text())
    b, a = r["delta_e"]["before"], r["delta_e"]["after"]
    print(f"\ncolorchart.dng ({r['camera']}, scene {r['scene_cct_k']:.0f} K): ΔE2000 before "
          f"{b['mean']:.2f}/{b['max']:.2f}, after {a['mean']:.2f}/{a['max']:.2f} (mean/max)")
    assert "ΔE2000 before" in cap.out
    assert r["detector"]["name"].startswith("cv2.mcc")
    # indoors (≈ 2840 K, tungsten-ish) --light auto keeps the blackbody: 2.71 against the daylight
    # basis's 2.84 measured
    assert r["light"] == "planckian" and r["light_fits"]["daylight"] > r["light_fits"]["planckian"]
    # the classic chart of the Passport, not its other card: the grey ramp descends, white
    # patch top-left of the bottom row
    ys = [p["rgb"][1] for p in r["patches"][18:]]
    assert all(x > y for x, y in zip(ys, ys[1:]))
    # a real scene (tungsten-ish, ≈ 2800 K, blurred, non-D65 matrix): the correction helps
    assert 1.0 < b["mean"] < 8.0 and a["mean"] < b["mean"] and a["mean"] < 4.0
    assert any("not D65" in n for n in r["notes"])
    # calibrate hdr says so too, in one line and in --json notes
    capsys.readouterr()
    assert main(["calibrate", "hdr", str(dng), "-o", str(tmp_path / "c.exr"), "--exposure", "1/60",
                 "--f-number", "5.6", "--iso", "100", "--json"]) == 0
    notes = json.loads(capsys.readouterr().out)["notes"]
    assert sum("warning: the only colour matrix is not for D65" in n for n in notes) == 1


def _png_gradient(path):
    import cv2

    y, x = np.mgrid[0:200, 0:300]
    img = np.stack([x % 255, y % 255, (x + y) % 255], axis=-1).astype(np.uint8)
    cv2.imwrite(str(path), img)


@pytest.mark.parametrize("case", ["nochart", "clipped", "halfclipped", "garbage", "missing", "type", "mixed",
                                  "badcolour"])
def test_bad_inputs(case, chart_dngs, camera, tmp_path, capsys):
    from sim.chart import chart_dng

    out = tmp_path / "colour.json"
    args = ["calibrate", "colour"]
    if case == "nochart":
        p = tmp_path / "wall.png"
        _png_gradient(p)
        args += [str(p)]
        pattern = "no ColorChecker"
    elif case == "clipped":
        data, _ = chart_dng("hazy", width=W, height=H, seed=3, camera=camera, white_fraction=1.6)
        p = tmp_path / "over.dng"
        p.write_bytes(data)
        args += [str(p)]
        pattern = "clipped"
    elif case == "halfclipped":  # over-exposed 2.3 stops: every patch above 20 % reflectance clips
        data, _ = chart_dng("sunny-morning", width=W, height=H, seed=5, camera=camera, white_fraction=5.0)
        p = tmp_path / "half.dng"
        p.write_bytes(data)
        args += [str(p)]
        pattern = "clipped"
    elif case == "garbage":
        p = tmp_path / "x.dng"
        p.write_bytes(b"II*\x00" + bytes(5000))
        args += [str(p)]
        pattern = "x.dng"
    elif case == "missing":
        args += [str(tmp_path / "nope.exr")]
        pattern = "no such"
    elif case == "type":
        p = tmp_path / "a.txt"
        p.write_text("hello")
        args += [str(p)]
        pattern = "unsupported image type"
    elif case == "mixed":
        p = tmp_path / "a.png"
        _png_gradient(p)
        args += [str(p), str(chart_dngs["hazy"][0])]
        pattern = "mixed image types"
    else:  # calibrate hdr with a malformed colour.json
        bad = tmp_path / "c.json"
        bad.write_text(json.dumps({"matrix": [[1, 0], [0, 1]]}))
        out = tmp_path / "x.exr"
        args = ["calibrate", "hdr", str(chart_dngs["hazy"][0]), "--colour", str(bad)]
        pattern = "invertible 3×3"
    code = main(args + ["-o", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 1
    assert len(err.splitlines()) == 1 and err.startswith("unlight: error:"), err
    assert pattern in err
    assert not out.exists() and not out.with_suffix(".png").exists()


def test_apply_in_hdr_recorded_in_header(chart_dngs, tmp_path, capsys):
    from calibrate.exr import read_exr

    dng = chart_dngs["sunny-afternoon"][0]
    cj = tmp_path / "colour.json"
    assert main(["calibrate", "colour", str(dng), "-o", str(cj), "--reference", REF]) == 0
    plain, corr = tmp_path / "plain.exr", tmp_path / "corr.exr"
    assert main(["calibrate", "hdr", str(dng), "-o", str(plain)]) == 0
    capsys.readouterr()
    assert main(["calibrate", "hdr", str(dng), "-o", str(corr), "--colour", str(cj), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    a, _ = read_exr(plain)
    b, meta = read_exr(corr)
    m = np.array(json.loads(cj.read_text())["matrix"])
    expect = a @ m.T.astype(np.float32)
    assert np.allclose(b, expect, rtol=1e-5, atol=1e-5 * float(np.abs(a).max()))
    assert meta["colourMethod"] == "cheung" and "colour.json" in meta["colourCorrection"]
    assert np.allclose(np.array(meta["colourMatrix"]).reshape(3, 3), m)
    assert summary["colour"]["method"] == "cheung"
    # the corrected HDR, graded again: the chart now reads (nearly) the reference
    assert main(["calibrate", "colour", str(corr), "-o", str(tmp_path / "again.json"), "--reference", REF]) == 0
    again = json.loads((tmp_path / "again.json").read_text())
    first = json.loads(cj.read_text())
    assert again["delta_e"]["before"]["mean"] == pytest.approx(first["delta_e"]["after"]["mean"], abs=0.05)
    assert any("already colour-corrected" in n for n in again["notes"])


def test_apply_in_session(tmp_path, capsys, chart_dngs):
    from test_hdr_cli import _write_session

    from calibrate.exr import read_exr

    s = tmp_path / "S"
    s.mkdir()
    _write_session(s)
    cj = tmp_path / "chart.json"
    assert main(["calibrate", "colour", str(chart_dngs["hazy"][0]), "-o", str(cj), "--reference", REF,
                 "--no-png"]) == 0
    doc = json.loads(cj.read_text())
    doc["camera"] = "Canon EOS 5D Mark II"  # the session's structure camera (the probe is a D700)
    (s / "colour.json").write_text(json.dumps(doc))
    capsys.readouterr()
    assert main(["calibrate", "session", str(s), "--no-lighting", "--json"]) == 0
    cal = json.loads((s / "calibrated" / "calibration.json").read_text())
    assert [c["camera"] for c in cal["colour"]] == ["Canon EOS 5D Mark II"]
    for shot, cams in cal["shots"].items():
        assert cams["structure"]["colour"] is True and cams["probe"]["colour"] is False
        _, ms = read_exr(s / "calibrated" / cams["structure"]["file"])
        _, mp = read_exr(s / "calibrated" / cams["probe"]["file"])
        assert "colourCorrection" in ms and "colourCorrection" not in mp
    # one file per camera under S/colour/: each bracket gets its own camera's correction
    doc["camera"], doc["matrix"] = "NIKON D700", (np.array(doc["matrix"]) * 1.25).tolist()
    (s / "colour").mkdir()
    (s / "colour" / "probe.json").write_text(json.dumps(doc))
    assert main(["calibrate", "session", str(s), "--no-lighting", "-o", str(tmp_path / "c2")]) == 0
    cal = json.loads((tmp_path / "c2" / "calibration.json").read_text())
    assert sorted(c["camera"] for c in cal["colour"]) == ["Canon EOS 5D Mark II", "NIKON D700"]
    _, mp = read_exr(tmp_path / "c2" / cal["shots"]["0000"]["probe"]["file"])
    assert np.allclose(np.array(mp["colourMatrix"]).reshape(3, 3), doc["matrix"])
    # --colour names the files instead (here: the structure camera's only)
    assert main(["calibrate", "session", str(s), "--no-lighting", "-o", str(tmp_path / "c4"),
                 "--colour", str(s / "colour.json")]) == 0
    cal = json.loads((tmp_path / "c4" / "calibration.json").read_text())
    assert [c["camera"] for c in cal["colour"]] == ["Canon EOS 5D Mark II"]
    # two corrections for one camera: one line, nothing written
    (s / "colour" / "again.json").write_text(json.dumps(doc))
    capsys.readouterr()
    assert main(["calibrate", "session", str(s), "--no-lighting", "-o", str(tmp_path / "c3")]) == 1
    assert "a second colour correction for camera 'NIKON D700'" in capsys.readouterr().err
    assert not (tmp_path / "c3").exists()


def test_dual_illuminant_interpolation():
    """DNG 1.4 chapter 6: ColorMatrix interpolated linearly in inverse CCT (mired) between the
    two calibration illuminants, the white point found by iterating from AsShotNeutral."""
    import colour

    from calibrate.color import dng_color_matrix

    cm_a = np.array([[0.9, -0.2, -0.1], [-0.5, 1.3, 0.2], [-0.1, 0.3, 0.6]])  # Standard A (2856 K)
    cm_d65 = np.array([[0.7, -0.1, -0.05], [-0.6, 1.4, 0.25], [-0.15, 0.2, 0.8]])  # D65 (6504 K)
    # hand-computed case: the scene white is 4000 K (Planckian locus); mired 1e6/2850 = 350.9,
    # 1e6/6500 = 153.8, 1e6/4000 = 250 → weight of A = (250 − 153.8) / (350.9 − 153.8) = 0.4879
    g = (1e6 / 4000 - 1e6 / 6500) / (1e6 / 2850 - 1e6 / 6500)  # the DNG SDK's 2850 K and 6500 K
    cm_true = g * cm_a + (1 - g) * cm_d65
    xy = colour.temperature.CCT_to_xy_Kang2002(4000)
    xyz = colour.xy_to_XYZ(xy)
    neutral = cm_true @ xyz
    neutral /= neutral[1]
    cm, info = dng_color_matrix(cm_a, 17, cm_d65, 21, as_shot_neutral=neutral)
    assert info["cct_k"] == pytest.approx(4000, rel=0.01)
    assert info["weight_1"] == pytest.approx(g, abs=0.005)
    assert np.allclose(cm, cm_true, atol=2e-3)
    # beyond the calibrated range the nearer matrix is used as it is
    n65 = cm_d65 @ colour.xy_to_XYZ(colour.temperature.CCT_to_xy_Kang2002(9000))
    cm9, info9 = dng_color_matrix(cm_a, 17, cm_d65, 21, as_shot_neutral=n65 / n65[1])
    assert np.allclose(cm9, cm_d65) and info9["weight_1"] == 0.0
    # AnalogBalance and CameraCalibration multiply in (DNG spec: CM = AB · CC · ColorMatrix)
    ab, cc = np.diag([1.1, 1.0, 0.9]), np.diag([1.02, 1.0, 0.97])
    cm_only, _ = dng_color_matrix(cm_d65, 21, analog_balance=np.diag(ab), camera_calibration_1=cc)
    assert np.allclose(cm_only, ab @ cc @ cm_d65)


def test_hand_written_colorimetry_equals_colour_science():
    """calibrate.color keeps its own Rec.709 matrices (importing colour-science costs seconds at
    every CLI start, the matrices are needed by every HDR merge): they equal colour-science's."""
    import colour

    from calibrate.color import D65_XYZ, REC709_TO_XYZ, XYZ_TO_REC709
    from calibrate.colour import srgb_encode_u8

    cs = colour.RGB_COLOURSPACES["ITU-R BT.709"]
    assert np.allclose(REC709_TO_XYZ, cs.matrix_RGB_to_XYZ, atol=1e-9)
    assert np.allclose(XYZ_TO_REC709, cs.matrix_XYZ_to_RGB, atol=1e-9)
    assert np.allclose(D65_XYZ, colour.xy_to_XYZ(cs.whitepoint), atol=1e-12)
    x = np.linspace(0, 1, 1001)
    ref = np.round(colour.cctf_encoding(x, function="sRGB") * 255)
    assert np.array_equal(srgb_encode_u8(x).astype(float), ref)


def test_one_radiance_scale_across_cameras(camera, tmp_path, capsys):
    """Two cameras photograph the same chart in the same light; the second one's sensor is 18 %
    less sensitive than its ISO says. --match folds the gain into its correction: afterwards
    both read the chart's greys alike, and a session applies each camera's own file."""
    from sim.chart import chart_dng

    a, _ = chart_dng("hazy", width=W, height=H, seed=11, camera=camera)
    b, _ = chart_dng("hazy", width=W, height=H, seed=12, camera=camera, sensitivity=0.82,
                     model="Nikon D5100 (virtual, second body)", tilt_deg=-12.0, roll_deg=-3.0)
    (tmp_path / "a.dng").write_bytes(a)
    (tmp_path / "b.dng").write_bytes(b)
    ja, jb = tmp_path / "a.json", tmp_path / "b.json"
    assert main(["calibrate", "colour", str(tmp_path / "a.dng"), "-o", str(ja), "--reference", REF]) == 0
    assert main(["calibrate", "colour", str(tmp_path / "b.dng"), "-o", str(jb), "--reference", REF,
                 "--match", str(ja)]) == 0
    out = capsys.readouterr().out
    rb = json.loads(jb.read_text())
    r = rb["radiometry"]
    print(f"\ngain {r['gain']:.4f} (true {1 / 0.82:.4f}); agreement {r['agreement_before_pct']:.2f}% → "
          f"{r['agreement_after_pct']:.2f}%")
    assert "the cameras agree to" in out
    assert r["gain"] == pytest.approx(1 / 0.82, rel=0.01)
    assert r["agreement_before_pct"] > 15 and r["agreement_after_pct"] < 1.0
    assert r["match_camera"] == "Nikon D5100 (virtual, NPL sensitivities)"
    # both corrected HDRs read the chart's white alike (same light, two bodies)
    ma, mb = np.array(json.loads(ja.read_text())["matrix"]), np.array(rb["matrix"])
    wa = ma @ np.array(json.loads(ja.read_text())["patches"][18]["rgb"])
    wb = mb @ np.array(rb["patches"][18]["rgb"])
    assert wb[1] == pytest.approx(wa[1], rel=0.01) and np.allclose(wa, wb, rtol=0.03), (wa, wb)
    # --match refuses a file that is not a colour.json, before any work
    (tmp_path / "bad.json").write_text("{}")
    assert main(["calibrate", "colour", str(tmp_path / "b.dng"), "-o", str(tmp_path / "c.json"),
                 "--match", str(tmp_path / "bad.json")]) == 1
    assert "not a colour.json" in capsys.readouterr().err and not (tmp_path / "c.json").exists()


def test_exr_and_srgb_inputs(chart_dngs, tmp_path, capsys):
    """The same chart as an HDR EXR (from calibrate hdr) and as an 8-bit sRGB PNG made from it:
    both are found and sampled in linear terms (the PNG through the sRGB decoding)."""
    import cv2

    from calibrate.colour import srgb_encode_u8
    from calibrate.exr import read_exr

    dng = chart_dngs["overcast"][0]
    exr = tmp_path / "c.exr"
    assert main(["calibrate", "hdr", str(dng), "-o", str(exr)]) == 0
    rgb, _ = read_exr(exr)
    assert main(["calibrate", "colour", str(exr), "-o", str(tmp_path / "e.json"), "--reference", REF]) == 0
    e = json.loads((tmp_path / "e.json").read_text())
    white = float(np.array(e["patches"][18]["rgb"])[1])
    png = tmp_path / "c.png"
    cv2.imwrite(str(png), srgb_encode_u8(rgb * np.float32(0.8 / white))[..., ::-1])
    assert main(["calibrate", "colour", str(png), "-o", str(tmp_path / "p.json"), "--reference", REF]) == 0
    p = json.loads((tmp_path / "p.json").read_text())
    assert e["input_encoding"] == "linear" and p["input_encoding"] == "srgb"
    # the PNG's linearised patches are the EXR's, scaled (8-bit quantisation: ≤ 3 % on the light ones)
    le, lp = np.array([r["rgb"] for r in e["patches"]]), np.array([r["rgb"] for r in p["patches"]])
    k = lp[18, 1] / le[18, 1]
    # out-of-gamut (negative) Rec.709 channels: the PNG clips each pixel at 0, so its mean there is
    # the positive half of the noise; they are left out of the bound
    inside = le > 0
    err = np.abs(lp / k - le) / (le + 0.01 * le[18, 1])  # near-zero channels: 1 % of white absolute
    i = np.unravel_index(np.where(inside, err, 0).argmax(), err.shape)
    assert np.median(err[inside]) < 0.01 and err[inside].max() < 0.05, (i, le[i[0]], lp[i[0]] / k)
    assert np.all(lp[~inside] / k < 0.002 * le[18, 1])
    assert abs(p["delta_e"]["after"]["mean"] - e["delta_e"]["after"]["mean"]) < 0.3


def test_forward_matrix_and_single_d65_matrix():
    """ForwardMatrix (DNG 1.2+) lands on D50; adapted back it must give the colorimetric matrix
    of a camera calibrated at D65 and keep any scene's neutral on its white. A lone D65
    ColorMatrix1 (the simulator's DNGs) is returned unchanged, so their HDR is as before."""
    import colour

    from calibrate.color import dng_color_matrix
    from sim.sensor import CANON_5D_MARK_II_COLOR_MATRIX as C

    d65 = colour.xy_to_XYZ([0.3127, 0.3290])
    d50 = colour.xy_to_XYZ(colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D50"])
    n65 = C @ d65
    cat = colour.adaptation.matrix_chromatic_adaptation_VonKries(d65, d50, transform="Bradford")
    fm = cat @ np.linalg.inv(C) @ np.diag(n65)  # what a raw converter writes for this camera
    assert np.allclose(fm @ np.ones(3), d50, atol=1e-9)
    # AsShotNeutral is stored normalised (G = 1): the matrix's overall scale is free (the merge's
    # green-preserving scale cancels it), its shape must be C's
    cm, info = dng_color_matrix(C, 21, as_shot_neutral=n65 / n65[1], forward_matrix_1=fm)
    assert info["forward_matrix"] and np.allclose(cm / cm[1, 1], C / C[1, 1], atol=1e-9)
    w = colour.xy_to_XYZ(colour.temperature.CCT_to_xy_CIE_D(5000))
    nw = C @ w
    cm_w, _ = dng_color_matrix(C, 21, as_shot_neutral=nw / nw[1], forward_matrix_1=fm)
    white = np.linalg.solve(cm_w, nw)
    assert np.allclose(white / white[1], w / w[1], atol=1e-9)
    same, info = dng_color_matrix(C, 21)
    assert np.array_equal(same, C) and info["weight_1"] == 1.0


def test_daylight_basis_light():
    """The light model below 4000 K: the CIE daylight basis solved at a white's chromaticity is the
    CIE D-series itself on the daylight locus, exact on any white it is asked for, and refused
    (a blackbody instead) where it would go negative."""
    import colour

    from calibrate.colour import _daylight_basis, _light_spectrum, _spectral_xyz

    shape = colour.SpectralShape(380, 780, 5)
    for cct in (4000.0, 5000.0, 6504.0):
        xy = colour.temperature.CCT_to_xy_CIE_D(cct)
        d = colour.sd_CIE_illuminant_D_series(xy).copy().align(shape).values
        b = _daylight_basis(colour.xy_to_XYZ(xy))
        assert np.allclose(b / b[34], d / d[34], rtol=0.015)  # at 550 nm; CIE rounds M1, M2 (≤ 1 % at 380 nm)
    refl = np.ones((1, 81))
    for xy in ([0.40, 0.39], [0.43, 0.40], [0.38, 0.37]):  # 3750 K, ≈ 3100 K, off the locus
        spd, cct = _light_spectrum(colour.xy_to_XYZ(xy), "daylight")
        _, w = _spectral_xyz(refl, spd)
        assert np.allclose(colour.XYZ_to_xy(w), xy, atol=1e-9) and cct < 4000
        bb, _ = _light_spectrum(colour.xy_to_XYZ(xy), "planckian")
        assert not np.allclose(bb / bb[34], spd / spd[34], rtol=0.05)
    xy2000 = colour.temperature.CCT_to_xy_Kang2002(2000)
    assert _daylight_basis(colour.xy_to_XYZ(xy2000)) is None
    spd, _ = _light_spectrum(colour.xy_to_XYZ(xy2000), "daylight")
    bb = colour.sd_blackbody(2000).copy().align(shape).values
    assert np.allclose(spd / spd[34], bb / bb[34], rtol=0.02)  # the blackbody (CCT ≈ 2000 K)


def test_light_option_through_cli(chart_dngs, tmp_path, capsys):
    """--light planckian at sunset is the previous model (worse there); a bad value is exit 2."""
    dng, _ = chart_dngs["sunset"]
    out = tmp_path / "p.json"
    assert main(["calibrate", "colour", str(dng), "-o", str(out), "--reference", REF, "--light", "planckian",
                 "--no-png", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["light"] == "planckian" and "light_fits" not in r and r["delta_e"]["after"]["mean"] > 1.0
    with pytest.raises(SystemExit) as exc:  # argparse's choices
        main(["calibrate", "colour", str(dng), "-o", str(tmp_path / "x.json"), "--light", "sodium"])
    assert exc.value.code == 2
    assert "--light" in capsys.readouterr().err and not (tmp_path / "x.json").exists()
