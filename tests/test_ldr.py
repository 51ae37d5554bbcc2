"""LDR (JPEG/TIFF) brackets: response recovery against the sim's known tone curve and against
OpenCV / colour-hdri, the merge against the true radiance, alignment, real Canon JPEG brackets
(EXIF exposures against measured ratios), and the ``calibrate hdr`` CLI paths and bad inputs.

The sim bracket is the structure camera's rendered radiance (quality "quick", 192×128)
through sim.ldr's "srgb-shoulder" curve, 8-bit, JPEG q92 4:2:0, with shot/read noise and an
auto-ISO frame (1/30 s ISO 200). Scale: a recovered response is fixed at mid-grey
(calibrate.response), so the merged HDR equals K × radiance times one unknown constant; the
tests divide it out with the median ratio over the compared pixels (the true response file,
which has no unknown scale, must give the constant 1 ± 1 %).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calibrate.exr import read_exr
from calibrate.ldr import LdrError, ldr_hdr_from_files, load_ldr_bracket, measure_ldr_ratios
from calibrate.response import (ResponseError, load_response, recover_Debevec1997, recover_Robertson2003,
                                srgb_response)
from sim.ldr import jpeg_bracket, jpeg_plan, true_inverse_response

ROOT = Path(__file__).resolve().parents[1]
# the shared fixtures sit beside the checkout (../shared) or, for a worktree, two levels up
REAL = next((p for p in (ROOT.parent / "shared" / "fixtures" / "real" / "brackets",
                         ROOT.parent.parent / "shared" / "fixtures" / "real" / "brackets") if p.is_dir()),
            None)
WELL = slice(32, 225)  # the well-exposed codes (8-bit): hat weight ≥ 1/4


def _scale_free_error(inv: np.ndarray, true: np.ndarray) -> float:
    """Largest relative error of ``inv`` against ``true`` over WELL, after the best common scale."""
    a, b = inv[WELL], true[WELL]
    sc = np.exp(np.mean(np.log(a / b)))
    return float(np.max(np.abs(a / (sc * b) - 1)))


@pytest.fixture(scope="module")
def sim_bracket(tmp_path_factory):
    from sim.ldr import write_jpeg_bracket
    from sim.world import VirtualWorld

    base = tmp_path_factory.mktemp("ldr")
    world = VirtualWorld("test", seed=0, cache_dir=base / "cache")
    out = base / "bracket"
    manifest = write_jpeg_bracket(world, "structure", 0, out, upsample=3)  # 192×144
    return out, manifest


@pytest.fixture(scope="module")
def sim_bracket_quick(tmp_path_factory):
    from sim.ldr import write_jpeg_bracket
    from sim.world import VirtualWorld

    base = tmp_path_factory.mktemp("ldrq")
    world = VirtualWorld("quick", seed=0, cache_dir=base / "cache")
    out = base / "bracket"
    return out, write_jpeg_bracket(world, "structure", 0, out)  # 192×128 at full render detail


def _stack(out: Path, manifest: dict):
    frames = load_ldr_bracket([out / f["file"] for f in manifest["frames"]])
    return np.stack([f.pixels for f in frames]), np.array([f.scale() for f in frames])


def _smooth_mask(truth: np.ndarray) -> np.ndarray:
    """Where the truth is locally smooth (3×3 max/min within 15 % in every channel): JPEG's
    8×8 blocks and 4:2:0 chroma cannot be right per pixel on texture (as test_hdr_world)."""
    import cv2

    k3 = np.ones((3, 3), np.uint8)
    m = np.all([cv2.dilate(truth[..., c], k3) <= 1.15 * np.maximum(cv2.erode(truth[..., c], k3), 1e-12)
                for c in range(3)], axis=0)
    m[:4] = m[-4:] = False
    m[:, :4] = m[:, -4:] = False
    return m


def test_sim_plan_has_auto_iso_and_exif(sim_bracket):
    out, manifest = sim_bracket
    fr = manifest["frames"]
    assert [f["exposure_s"] for f in fr] == ["1/4000", "1/1000", "1/250", "1/60", "1/30"]
    assert [f["iso"] for f in fr] == [100, 100, 100, 100, 200]  # auto ISO above 1/30 s
    frames = load_ldr_bracket([out / f["file"] for f in fr])
    assert [str(f.exposure_s) for f in frames] == ["1/4000", "1/1000", "1/250", "1/60", "1/30"]
    assert [f.iso for f in frames] == [100, 100, 100, 100, 200] and frames[0].f_number == pytest.approx(2.8)
    assert frames[4].scale() / frames[3].scale() == pytest.approx(4.0)


@pytest.mark.parametrize("curve", ["srgb-shoulder", "filmic"])
def test_tone_curves_are_invertible(curve):
    from sim.ldr import inverse_tone_curve, tone_curve

    x = np.geomspace(1e-5, 1.0, 400)
    y = tone_curve(x, curve)
    assert np.all(np.diff(y) > 0) and tone_curve(0.0, curve) == 0 and tone_curve(1.0, curve) == pytest.approx(1)
    assert np.allclose(inverse_tone_curve(y, curve), x, rtol=1e-3)


def test_debevec_recovers_the_true_curve(sim_bracket):
    stack, s = _stack(*sim_bracket)
    true = true_inverse_response()
    r = recover_Debevec1997(stack, s)
    errs = [_scale_free_error(r.inverse[c], true) for c in range(3)]
    print(json.dumps({"debevec_max_rel_error_codes_32_224": errs}))
    assert max(errs) < 0.02, errs
    # normalisation: the middle code maps to its sRGB decoding in every channel
    assert np.allclose(r.inverse[:, 128], 0.21586, rtol=1e-4)


def test_robertson_and_opencv_cross_check(sim_bracket):
    import cv2

    stack, s = _stack(*sim_bracket)
    true = true_inverse_response()
    rob = recover_Robertson2003(stack, s)
    e_rob = [_scale_free_error(rob.inverse[c], true) for c in range(3)]
    deb = recover_Debevec1997(stack, s)
    bgr = [np.ascontiguousarray(f[..., ::-1]) for f in stack]
    cv_deb = cv2.createCalibrateDebevec(300, 10.0).process(bgr, s.astype(np.float32))[:, 0, ::-1].T
    e_cv = [_scale_free_error(cv_deb[c].astype(np.float64), deb.inverse[c]) for c in range(3)]
    cv_rob = cv2.createCalibrateRobertson().process(bgr, s.astype(np.float32))[:, 0, ::-1].T
    e_cvr = [_scale_free_error(cv_rob[c].astype(np.float64), true) for c in range(3)]
    print(json.dumps({"robertson_vs_truth": e_rob, "cv2_debevec_vs_ours": e_cv, "cv2_robertson_vs_truth": e_cvr}))
    assert max(e_rob) < 0.05, e_rob
    # OpenCV's Debevec (300 random samples, λ = 10) agrees with ours within its own noise
    assert max(e_cv) < 0.15, e_cv


@pytest.mark.slow
def test_colour_hdri_cross_check_and_full_render(sim_bracket_quick):
    from colour_hdri import camera_response_functions_Debevec1997

    stack, s = _stack(*sim_bracket_quick)
    true = true_inverse_response()
    deb = recover_Debevec1997(stack, s)
    e_deb = [_scale_free_error(deb.inverse[c], true) for c in range(3)]
    crf = _colour_hdri_crf(stack, s, camera_response_functions_Debevec1997)
    e_ch = [_scale_free_error(np.maximum(crf[:, c], 1e-12), deb.inverse[c]) for c in range(3)]
    print(json.dumps({"debevec_vs_truth_quick_render": e_deb, "colour_hdri_vs_ours": e_ch}))
    assert e_deb[1] < 0.02 and max(e_deb) < 0.03, e_deb
    assert max(e_ch) < 0.06, e_ch


def _colour_hdri_crf(stack, s, fn):
    from colour_hdri import Image as CImage
    from colour_hdri import ImageStack
    from colour_hdri.utilities import Metadata

    ims = ImageStack()
    for z, si in zip(stack, s):
        im = CImage()
        im.data = z.astype(np.float64) / 255.0
        # colour-hdri's exposure: t × ISO/100 / N² with N = 1, ISO = 100 → t = s
        im.metadata = Metadata(f_number=1.0, exposure_time=float(si), iso=100.0)
        ims.append(im)
    return fn(ims, l_s=30, n=256, normalise=True)


def test_merge_matches_the_true_radiance(sim_bracket, tmp_path):
    out, manifest = sim_bracket
    paths = [out / f["file"] for f in manifest["frames"]]
    truth, _ = read_exr(out / "truth.exr")
    mask = _smooth_mask(truth) & (truth.min(-1) > 0)
    res = {}
    for name, resp in (("recovered", None), ("true", str(out / "response.json"))):
        summary = ldr_hdr_from_files(paths, tmp_path / f"{name}.exr", response=resp)
        img, meta = read_exr(tmp_path / f"{name}.exr")
        m = mask & (meta["channels"]["clipped"] == 0)
        q = img[m] / truth[m]
        sc = float(np.median(q))
        res[name] = {"scale": sc, "median": float(np.median(np.abs(q / sc - 1))),
                     "p95": float(np.percentile(np.abs(q / sc - 1), 95)), "pixels": int(m.sum()),
                     "response": summary["response"]["name"]}
        assert meta["response"] == summary["response"]["name"]
        assert meta["exposures"] == [f["exposure_s"] for f in manifest["frames"]]
        assert meta["isos"] == [100.0, 100.0, 100.0, 100.0, 200.0]
    print(json.dumps(res))
    assert res["recovered"]["median"] <= 0.02 and res["true"]["median"] <= 0.02, res
    assert res["true"]["scale"] == pytest.approx(1.0, abs=0.01)  # no unknown scale with the true curve
    assert res["recovered"]["response"] == "Debevec 1997"


def test_apex_shutter_rule():
    from fractions import Fraction as F

    from calibrate.ldr import apex_shutter

    # a Canon 5D Mark III: nominal markings, APEX on the third-stop grid → the true time
    assert apex_shutter(F(1, 60), 6.0) == F(1, 64) and apex_shutter(F(1, 15), 4.0) == F(1, 16)
    assert apex_shutter(F(30), -5.0) == 32 and apex_shutter(F(1, 125), 7.0) == F(1, 128)
    assert apex_shutter(F(1, 100), 20 / 3) == pytest.approx(2 ** (-20 / 3), rel=1e-12)
    # agreement (powers of two), a Tv that is log2 of the marking (Canon 70D), no Tv, a
    # disagreement larger than a rounding: ExposureTime is kept
    for t, tv in ((F(1, 8), 3.0), (F(1, 4), 2.0), (F(1, 60), 5.906891), (F(1, 60), None),
                  (F(1, 60), 4.0), (F(1, 60), float("nan"))):
        assert apex_shutter(t, tv) is None, (t, tv)


def test_nominal_exif_times_with_apex_merge_right(sim_bracket, tmp_path):
    """A bracket timed 1/64, 1/16, 1/4 s whose EXIF says 1/60, 1/15, 1/4 (a Canon's markings) with
    the true APEX Tv beside it: the merge uses 2^-Tv (ratios and radiance right); the same files
    without Tv are 6.7 % off per link, as the measured ratios then say."""
    from fractions import Fraction as F

    out, _ = sim_bracket
    rad, _ = read_exr(out / "radiance.exr")
    true_t, nominal, tv = [F(1, 64), F(1, 16), F(1, 4)], [F(1, 60), F(1, 15), F(1, 4)], [6, 4, 2]
    res = {}
    for with_tv in (True, False):
        plan = [{"exposure_s": t, "exif_exposure_s": n, "apex_tv": v if with_tv else None, "f_number": 8.0,
                 "iso": 400, "ev": e} for t, n, v, e in zip(true_t, nominal, tv, (-2, 0, 2))]
        b = jpeg_bracket(rad, plan, seed=3, k=None)
        paths = []
        for i, (_, blob) in enumerate(b["frames"]):
            (tmp_path / f"{with_tv}{i}.jpg").write_bytes(blob)
            paths.append(tmp_path / f"{with_tv}{i}.jpg")
        s = ldr_hdr_from_files(paths, tmp_path / f"{with_tv}.exr", response=str(out / "response.json"))
        img, meta = read_exr(tmp_path / f"{with_tv}.exr")
        assert meta["exposures"] == ["1/60", "1/15", "1/4"]  # the EXIF value still flows as written
        truth = rad * np.float32(b["k"])
        m = (meta["channels"]["clipped"] == 0) & _smooth_mask(truth) & (truth.min(-1) > 0)
        res[with_tv] = (s, float(np.median(img[m] / truth[m])))
    s, scale = res[True]
    assert [f["exposure_source"] for f in s["frames"]] == ["EXIF ShutterSpeedValue (APEX)"] * 2 + ["EXIF"]
    assert s["exposure_ratios"]["metadata"] == pytest.approx([4.0, 4.0])
    assert np.allclose(s["exposure_ratios"]["measured"], 4.0, rtol=0.01), s["exposure_ratios"]
    assert scale == pytest.approx(1.0, abs=0.01)
    s0, _ = res[False]
    assert s0["exposure_ratios"]["metadata"] == pytest.approx([4.0, 3.75])
    assert abs(s0["exposure_ratios"]["measured"][1] / 3.75 - 1) > 0.05


def test_hand_held_shift_is_found(tmp_path):
    from sim.world import VirtualWorld

    world = VirtualWorld("test", seed=1, cache_dir=tmp_path / "cache")
    rad = np.repeat(np.repeat(world.radiance("structure", 0), 3, 0), 3, 1)  # 144×192
    b = jpeg_bracket(rad, jpeg_plan((-2, 0, 2)), seed=3, hand_held_px=4)
    paths = []
    for i, (st, blob) in enumerate(b["frames"]):
        p = tmp_path / f"f{i}.jpg"
        p.write_bytes(blob)
        paths.append(p)
    summary = ldr_hdr_from_files(paths, tmp_path / "o.exr", response="sRGB")
    found = summary["alignment"]["shifts_px"]
    # the sim moved frame content by +shift; aligning moves it back by −shift (±1 px: MTB)
    for (dx, dy), (sx, sy) in zip(found, b["shifts"]):
        assert abs(dx + sx) <= 1 and abs(dy + sy) <= 1, (found, b["shifts"])


@pytest.mark.parametrize("name", ["frobisher_001",
                                  pytest.param("rawio_foyer_canon5d3", marks=pytest.mark.slow),
                                  pytest.param("rawio_kitchen_canon70d", marks=pytest.mark.slow)])
def test_real_brackets_merge_with_their_exif_exposures(name, tmp_path):
    if REAL is None or not (REAL / name).is_dir():
        pytest.skip("shared real brackets not present")
    paths = sorted((REAL / name).glob("*.jpg"))
    summary = ldr_hdr_from_files(paths, tmp_path / "o.exr")
    img, meta = read_exr(tmp_path / "o.exr")
    assert np.all(np.isfinite(img)) and img.min() >= 0
    expected = {"frobisher_001": (["1/8", "1", "8"], [8.0] * 3, [100.0] * 3),
                "rawio_foyer_canon5d3": (["1/15", "1/60", "1/4"], [8.0] * 3, [400.0] * 3),
                "rawio_kitchen_canon70d": (["30", "1/60", "1/8", "1", "8"], [13.0] * 5, [100.0] * 5)}[name]
    assert (meta["exposures"], meta["fNumbers"], meta["isos"]) == expected
    er = summary["exposure_ratios"]
    rel = np.array(er["measured"]) / np.array(er["metadata"]) - 1
    print(json.dumps({name: {"metadata": er["metadata"], "measured": er["measured"],
                             "shifts": summary["alignment"]["shifts_px"]}}))
    # the 5D Mark III writes nominal markings (1/60, 1/15) in ExposureTime and the true APEX
    # Tv (6, 4 → 1/64, 1/16 s) beside them: the merge uses 2^-Tv (calibrate.ldr.apex_shutter),
    # measured 0.3 % (it was 3.3–3.6 % on the markings).
    if name == "rawio_foyer_canon5d3":
        assert [f["exposure_source"] for f in summary["frames"]].count("EXIF ShutterSpeedValue (APEX)") == 2
    # The 70D's frames are not camera JPEGs: their XMP says Adobe Camera Raw 11.3.1 rendered them
    # from IMG_1065…1069.CR2 (profile "Adobe Color": a 3D look table and a hue-preserving tone
    # curve in ProPhoto RGB, then sRGB), which no per-channel response inverts. The channels of one
    # link disagree on its ratio by 4–13 % (a shared exposure cannot: it scales all three alike),
    # against 0.7–2.6 % for the two camera-JPEG brackets; the all-channel ratios are −3 … +10 % off.
    # The exposures are not what is wrong (manual mode, f/13, ISO 100; the sub-second
    # timestamps follow the marked durations), so the 12 % tolerance is the rendering's, and the
    # merge says so in its warnings (docs/colour.md, "JPEG brackets").
    pc = np.array(er["measured_per_channel"], np.float64)
    spread = pc.max(0) / pc.min(0) - 1
    print(json.dumps({name: {"channel_spread": spread.tolist()}}))
    rendered = [w for w in summary["warnings"] if w.startswith("raw-converter rendering")]
    if name == "rawio_kitchen_canon70d":
        assert len(rendered) == 1 and "5 of 5 frames" in rendered[0] and ".CR2, Adobe Camera Raw 11.3.1" in rendered[0]
        assert spread.max() > 0.08 and sum("channels disagree" in w for w in summary["warnings"]) >= 2
    else:
        assert not rendered and spread.max() < 0.03 and not any("channels disagree" in w for w in summary["warnings"])
    assert np.all(np.abs(rel) < {"frobisher_001": 0.01, "rawio_foyer_canon5d3": 0.01,
                                 "rawio_kitchen_canon70d": 0.12}[name]), rel
    # leave-one-out (not circular): a response from the other frames measures this one
    frames = load_ldr_bracket(paths)
    st = np.stack([f.pixels for f in frames])
    s = np.array([f.scale() for f in frames])
    order = list(np.argsort(s))
    if len(frames) >= 3:
        k = order[0]
        rest = [i for i in range(len(frames)) if i != k]
        resp = recover_Debevec1997(st[rest], s[rest])
        m = measure_ldr_ratios(np.stack([resp.linearise(z) for z in st]), st, s, order, 256)
        assert abs(m[0] / (s[order[1]] / s[order[0]]) - 1) < 0.12, m
    # the sRGB curve is not a Canon's: its ratios are far off (why the response is recovered)
    lin = np.stack([srgb_response().linearise(z) for z in st])
    m_srgb = measure_ldr_ratios(lin, st, s, order, 256)
    assert np.nanmax(np.abs(np.array(m_srgb) / np.array(er["metadata"]) - 1)) > 0.2


# ------------------------------------------------------------------------------ the CLI
class _Run:
    def __init__(self, returncode: int, stdout: str, stderr: str):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


@pytest.fixture
def _cli(capsys):
    """``unlight …`` in-process (the real parser and error handling), like test_hdr_cli."""
    from unlight_cli import main

    def run(*args):
        capsys.readouterr()
        code = main([str(a) for a in args])
        out = capsys.readouterr()
        return _Run(code, out.out, out.err)

    return run


def test_cli_jpeg_bracket_and_response_reuse(sim_bracket, tmp_path, _cli):
    out, manifest = sim_bracket
    paths = [out / f["file"] for f in manifest["frames"]]
    r = _cli("calibrate", "hdr", *paths, "-o", tmp_path / "a.exr", "--save-response", tmp_path / "r.json")
    assert r.returncode == 0, r.stderr
    assert "response: Debevec 1997 (recovered from the bracket)" in r.stdout
    resp = load_response(tmp_path / "r.json")
    r = _cli("calibrate", "hdr", *paths, "-o", tmp_path / "b.exr", "--response", tmp_path / "r.json",
             "--no-align", "--json")
    assert r.returncode == 0, r.stderr
    js = json.loads(r.stdout)
    assert js["response"]["name"] == "Debevec 1997" and js["alignment"] is None
    a, _ = read_exr(tmp_path / "a.exr")
    b, _ = read_exr(tmp_path / "b.exr")
    assert np.allclose(a, b, rtol=1e-4)  # the saved response reproduces the merge
    assert resp.levels == 256
    r = _cli("calibrate", "hdr", paths[2], "-o", tmp_path / "one.exr", "--response", "sRGB")
    assert r.returncode == 0 and "response: sRGB" in r.stdout, r.stderr


_CRS_XMP = (b'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
            b'<rdf:Description xmlns:crs="http://ns.adobe.com/camera-raw-settings/1.0/" crs:Version="11.3.1" '
            b'crs:RawFileName="IMG_%04d.CR2" crs:AlreadyApplied="True" crs:Name="Adobe Color"/></rdf:RDF></x:xmpmeta>')


def _with_xmp(jpeg: bytes, xmp: bytes) -> bytes:
    """The JPEG with an XMP APP1 segment right after SOI (where Photoshop puts it)."""
    body = b"http://ns.adobe.com/xap/1.0/\x00" + xmp
    return jpeg[:2] + b"\xff\xe1" + (len(body) + 2).to_bytes(2, "big") + body + jpeg[2:]


def test_cli_raw_converter_rendering_is_reported(sim_bracket, tmp_path, _cli):
    """JPEGs whose XMP says Adobe Camera Raw rendered them from raw files (the 70D kitchen
    bracket's case) merge, with one warning naming the raw file and the converter; the same
    camera JPEGs without it carry none, and their channels agree on every exposure ratio."""
    from calibrate.ldr import raw_rendering

    out, manifest = sim_bracket
    paths = [out / f["file"] for f in manifest["frames"]]
    marked = []
    for i, p in enumerate(paths):
        q = tmp_path / p.name
        q.write_bytes(_with_xmp(p.read_bytes(), _CRS_XMP % (1065 + i)))
        marked.append(q)
    assert raw_rendering(marked[0].read_bytes()) == "IMG_1065.CR2, Adobe Camera Raw 11.3.1, profile 'Adobe Color'"
    assert raw_rendering(paths[0].read_bytes()) is None
    r = _cli("calibrate", "hdr", *marked, "-o", tmp_path / "m.exr", "--json")
    assert r.returncode == 0, r.stderr
    w = [x for x in json.loads(r.stdout)["warnings"] if x.startswith("raw-converter rendering")]
    assert len(w) == 1 and f"{len(paths)} of {len(paths)} frames" in w[0] and "IMG_1065.CR2" in w[0], w
    r = _cli("calibrate", "hdr", *paths, "-o", tmp_path / "p.exr", "--json")
    js = json.loads(r.stdout)
    assert r.returncode == 0 and not any("raw-converter" in x or "channels disagree" in x for x in js["warnings"])
    pc = np.array(js["exposure_ratios"]["measured_per_channel"], np.float64)
    assert pc.shape == (3, len(paths) - 1) and np.all(pc.max(0) / pc.min(0) - 1 < 0.035), pc
    a, _ = read_exr(tmp_path / "m.exr")
    b, _ = read_exr(tmp_path / "p.exr")
    assert np.allclose(a, b, rtol=1e-5)  # the warning only: the pixels are merged alike


def _one_line_error(r, *needles):
    assert r.returncode != 0
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_cli_bad_inputs(sim_bracket, tmp_path, _cli):
    from PIL import Image

    out, manifest = sim_bracket
    paths = [out / f["file"] for f in manifest["frames"]]
    o = tmp_path / "x.exr"
    _one_line_error(_cli("calibrate", "hdr", paths[0], "-o", o), "one frame", "--response")
    small = tmp_path / "small.jpg"
    Image.open(paths[1]).resize((64, 48)).save(small, exif=Image.open(paths[1]).getexif())
    _one_line_error(_cli("calibrate", "hdr", paths[0], small, "-o", o), "mixed image sizes")
    _one_line_error(_cli("calibrate", "hdr", paths[0], paths[1], "-o", o, "--exposure", "1/100"),
                    "same exposure")
    noexif = tmp_path / "noexif.jpg"
    Image.open(paths[1]).save(noexif)
    _one_line_error(_cli("calibrate", "hdr", paths[0], noexif, "-o", o), "noexif.jpg", "missing exposure time")
    dng = ROOT / "fixtures"
    raws = sorted(dng.rglob("*.dng"))
    if raws:
        _one_line_error(_cli("calibrate", "hdr", paths[0], raws[0], "-o", o), "mixed RAW and LDR")
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "unlight-response", "inverse": {"R": [1, 0]}}')
    _one_line_error(_cli("calibrate", "hdr", *paths[:2], "-o", o, "--response", bad), "bad.json")
    assert not o.exists()
    # --exposure rescues the frame without EXIF
    r = _cli("calibrate", "hdr", paths[0], noexif, "-o", o, "--exposure", "1/4000", "1/1000", "--iso", "100",
             "--f-number", "2.8")
    assert r.returncode == 0, r.stderr


def test_response_file_errors(tmp_path):
    from calibrate.response import Response, named_response

    with pytest.raises(ResponseError, match="decreases"):
        Response(np.linspace(1, 0, 256), "x")
    p = tmp_path / "r.json"
    srgb_response().save(p)
    assert np.allclose(named_response(str(p), 256).inverse, srgb_response().inverse)
    with pytest.raises(ResponseError, match="16-bit frames|8-bit"):
        named_response(str(p), 65536)
    with pytest.raises(ResponseError, match="one exposure"):
        recover_Debevec1997(np.zeros((1, 8, 8, 3), np.uint8), [1.0])
    with pytest.raises(ResponseError, match="same exposure"):
        recover_Robertson2003(np.zeros((2, 8, 8, 3), np.uint8), [1.0, 1.0])


def test_sixteen_bit_tiff(tmp_path):
    """16-bit TIFFs (a linear export): the merge with --response linear recovers the exposure."""
    import cv2

    rng = np.random.default_rng(5)
    x = np.exp(rng.uniform(np.log(1e-3), np.log(1.0), (64, 96, 3)))
    paths = []
    for i, t in enumerate((1, 4, 16)):
        z = np.clip(np.rint(np.clip(x * t / 16, 0, 1) * 65535), 0, 65535).astype(np.uint16)
        p = tmp_path / f"f{i}.tif"
        cv2.imwrite(str(p), z[..., ::-1])
        paths.append(p)
    ov = [{"exposure_s": f"{t}/16", "f_number": 1.0, "iso": 100} for t in (1, 4, 16)]
    summary = ldr_hdr_from_files(paths, tmp_path / "o.exr", overrides=ov, response="linear", align=False)
    img, meta = read_exr(tmp_path / "o.exr")
    assert meta["inputEncoding"] == "16-bit TIF" and summary["response"]["name"] == "linear"
    ok = x.max(-1) < 0.9
    assert np.median(np.abs(img[ok] / x[ok] - 1)) < 0.005
    r = recover_Debevec1997(np.stack([cv2.imread(str(p), cv2.IMREAD_UNCHANGED)[..., ::-1] for p in paths]),
                            [1, 4, 16])
    assert r.levels == 65536
    with pytest.raises(LdrError, match="one frame"):
        ldr_hdr_from_files(paths[:1], tmp_path / "p.exr", overrides=ov[:1])


def test_alignment_failure_is_one_warning(sim_bracket):
    from calibrate.ldr import align_mtb

    stack, s = _stack(*sim_bracket)
    st = stack[:3].copy()
    st[0] = np.random.default_rng(0).integers(0, 256, st[0].shape, dtype=np.uint8)  # not the same scene
    al = align_mtb(st, [0, 1, 2])
    fails = [n for n in al.notes if "alignment failed" in n]
    assert len(fails) == 1 and "frame(s) 0" in fails[0], al.notes
    assert al.mismatch[0] > 0.2 and al.mismatch[2] < 0.05
