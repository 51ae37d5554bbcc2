"""HDR merge accuracy against the sensor model's ground truth (DNG brackets from sim.sensor),
exposure-ratio checks, clipping, weights, demosaicing and colour."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from calibrate.color import (REC709_LUMINANCE, REC709_TO_XYZ, camera_to_rec709, luminance,
                             rec709_to_camera)
from calibrate.demosaic import (DemosaicError, demosaic_bilinear, demosaic_hue_Cok1987,
                                demosaic_Malvar2004)
from calibrate.exr import read_exr
from calibrate.hdr import flat_field_from_mosaic, hdr_from_files, load_bracket, merge_bracket
from calibrate.merge import (MergeError, NoiseModel, estimate_noise, measure_exposure_ratios,
                             merge_mosaic, noise_weights_Granados2010, weights_hat_Debevec1997)
from sim.sensor import CFA_PATTERNS, probe_sensor, structure_sensor

H, W = 192, 288
EXPOSURES = [Fraction(1, 4000), Fraction(1, 1000), Fraction(1, 250), Fraction(1, 60), Fraction(1, 15)]


def synthetic_radiance(h=H, w=W, dynamic_range=3e4, seed=0):
    """Linear Rec.709 radiance spanning ``dynamic_range`` left to right, with texture
    (correlated across channels, as natural images are) and smooth colour variation."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    lum = np.exp((x / w) * np.log(dynamic_range)) * (1 + 0.3 * np.sin(y / 9) * np.cos(x / 13))
    col = np.stack([1 + 0.3 * np.sin(y / 50 + seed), np.ones_like(x), 1 + 0.3 * np.cos(x / 60 + seed)], -1)
    return (lum[..., None] * col).astype(np.float32)


def write_bracket(tmp_path, sensor, radiance, exposures, *, f_number=8, iso=100, nd=None,
                  seed=1, gain=1.0):
    rng = np.random.default_rng(seed)
    sig = sensor.camera_signal(radiance)
    paths = []
    for i, t in enumerate(exposures):
        p = tmp_path / f"f{i:02d}.dng"
        p.write_bytes(sensor.capture(sig, exposure_s=t, f_number=f_number, iso=iso, gain=gain,
                                     nd_transmittance=1.0 if nd is None else nd[i], rng=rng))
        paths.append(p)
    return paths


def well_exposed(sensor, radiance, exposures, *, f_number=8, iso=100, nd=None, lo=0.05, hi=0.9):
    """Pixels whose every channel is within [lo, hi] of full scale in at least one frame."""
    cam = radiance @ rec709_to_camera(sensor.color_matrix).T
    ok = np.zeros(radiance.shape[:2], bool)
    for i, t in enumerate(exposures):
        k = sensor.exposure_factor(t, f_number, iso, 1.0 if nd is None else nd[i])
        e = cam * k
        ok |= (e.min(-1) >= lo) & (e.max(-1) <= hi)
    ok[:3] = ok[-3:] = False
    ok[:, :3] = ok[:, -3:] = False
    return ok


def rel_err(img, truth, mask):
    r = np.abs(img - truth) / np.abs(truth)
    return float(np.median(r[mask])), float(np.percentile(r[mask], 95))


@pytest.mark.parametrize("sensor_fn", [structure_sensor, probe_sensor])
def test_merged_exr_matches_ground_truth(tmp_path, sensor_fn):
    s = sensor_fn(W, H)
    rad = synthetic_radiance()
    paths = write_bracket(tmp_path, s, rad, EXPOSURES)
    out = tmp_path / "hdr.exr"
    summary = hdr_from_files(paths[::-1], out)  # any order
    img, meta = read_exr(out)
    mask = well_exposed(s, rad, EXPOSURES)
    assert mask.mean() > 0.4
    med, p95 = rel_err(img, rad, mask)
    assert med < 0.01 and p95 < 0.04, (med, p95)
    # header: exact exposure strings, bracket, chromaticities, clipping, neutral
    assert sorted(meta["exposures"]) == sorted(["1/4000", "1/1000", "1/250", "1/60", "1/15"])
    assert meta["chromaticities"] == pytest.approx((0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290))
    assert meta["cameraModel"] == s.model and meta["cfaPattern"] == s.cfa
    assert meta["clippedFraction"] == 0.0
    np.testing.assert_allclose(meta["asShotNeutral"], s.as_shot_neutral, rtol=1e-5)
    assert "clipped" in meta["channels"]
    assert summary["exposure_ratios"]["corrected"] == [False] * 5


def test_mislabelled_shutter_is_detected_and_corrected(tmp_path):
    s = structure_sensor(W, H)
    rad = synthetic_radiance()
    paths = write_bracket(tmp_path, s, rad, EXPOSURES)
    ov = [{} for _ in paths]
    ov[2] = {"exposure_s": Fraction(1, 200)}  # really 1/250
    out = tmp_path / "hdr.exr"
    res = hdr_from_files(paths, out, overrides=ov)
    r = res["exposure_ratios"]
    assert r["corrected"] == [False, False, True, False, False]
    assert r["correction"][2] == pytest.approx(200 / 250, rel=2e-3)
    assert r["measured"][1] == pytest.approx(4.0, rel=3e-3)  # 1/1000 → 1/250 as shot
    img, meta = read_exr(out)
    med, p95 = rel_err(img, rad, well_exposed(s, rad, EXPOSURES))
    assert med < 0.01 and p95 < 0.04
    assert meta["exposureCorrections"][2] == pytest.approx(0.8, rel=2e-3)
    # trusting the metadata instead visibly biases the result
    stack, frames = load_bracket(paths, overrides=ov)
    bad = merge_bracket(stack, frames, check_ratios=False)
    med_bad, _ = rel_err(bad.rgb, rad, well_exposed(s, rad, EXPOSURES))
    assert med_bad > 2 * med


def test_small_shutter_error_within_tolerance_is_kept(tmp_path):
    s = structure_sensor(W, H)
    rad = synthetic_radiance()
    paths = write_bracket(tmp_path, s, rad, EXPOSURES)
    stack, frames = load_bracket(paths)
    black = np.stack([f.black for f in frames])
    white = np.array([f.white for f in frames])
    scale = np.array([f.scale() for f in frames])
    r = measure_exposure_ratios(stack, black, white, scale, tolerance=0.02)
    assert not any(r.corrected)
    np.testing.assert_allclose(r.measured, r.metadata, rtol=5e-3)


def test_probe_bracket_with_nd_and_sun(tmp_path):
    """The probe plan: ND 3.0 frames and open frames; a tiny 'sun' far beyond every frame's
    range is clipped everywhere and flagged, with the shortest frame's lower bound."""
    s = probe_sensor(W, H)
    rad = synthetic_radiance(dynamic_range=1e4) * 5
    rad[90:96, 140:146] = 5e9  # saturates even 1/8000 s, f/16, ND 3
    exps = [Fraction(1, 8000), Fraction(1, 2000), Fraction(1, 500), Fraction(1, 8000),
            Fraction(1, 2000), Fraction(1, 500), Fraction(1, 125), Fraction(1, 30)]
    nd = [1e-3] * 3 + [1.0] * 5
    paths = write_bracket(tmp_path, s, rad, exps, f_number=16, nd=nd)
    ov = [{"nd_transmittance": t} for t in nd]
    out = tmp_path / "probe.exr"
    res = hdr_from_files(paths, out, overrides=ov)
    img, meta = read_exr(out)
    clipped = meta["channels"]["clipped"] > 0
    assert clipped[90:96, 140:146].all()
    assert clipped.sum() <= 6 * 6 + 4 * 6 + 4  # the block (and demosaic neighbours at most)
    assert meta["clippedFraction"] == pytest.approx(res["clipped_fraction"])
    smin = min(s.exposure_factor(t, 16, 100, n) for t, n in zip(exps, nd))
    # the flagged value is the brightest grey within every channel's bound 1/s_min
    n = s.as_shot_neutral
    np.testing.assert_allclose(img[92, 142], 1 / (smin * n.max()), rtol=1e-4)
    assert np.all(img[92, 142] < rad[92, 142])
    mask = well_exposed(s, rad, exps, f_number=16, nd=nd) & ~clipped
    med, p95 = rel_err(img, rad, mask)
    assert med < 0.01 and p95 < 0.04
    assert meta["ndTransmittances"] == pytest.approx(nd)


def test_gain_and_iso_units(tmp_path):
    """Two cameras with different gains and ISOs agree in HDR units (docs/conventions.md)."""
    rad = synthetic_radiance(h=64, w=96, dynamic_range=100) * 50
    s = structure_sensor(96, 64)
    a = write_bracket(tmp_path / "a", s, rad, [Fraction(1, 500), Fraction(1, 125)], iso=100, gain=1.0) \
        if (tmp_path / "a").mkdir() is None else None
    b = write_bracket(tmp_path / "b", s, rad, [Fraction(1, 2000), Fraction(1, 500)], iso=400, gain=2.5) \
        if (tmp_path / "b").mkdir() is None else None
    ra = hdr_from_files(a, tmp_path / "a.exr")
    rb = hdr_from_files(b, tmp_path / "b.exr", overrides=[{"gain": 2.5}] * 2)
    ia, _ = read_exr(tmp_path / "a.exr")
    ib, _ = read_exr(tmp_path / "b.exr")
    m = np.zeros(ia.shape[:2], bool)
    m[4:-4, 4:-4] = True
    assert abs(np.median(ib[m] / ia[m]) - 1) < 0.01
    assert ra["clipped_fraction"] == rb["clipped_fraction"] == 0.0


def test_merge_is_pure_and_weights_injectable(rng):
    s = structure_sensor(64, 48)
    rad = synthetic_radiance(48, 64, 1e3) * 20
    sig = s.camera_signal(rad)
    exps = [Fraction(1, 1000), Fraction(1, 250), Fraction(1, 60)]
    stack = np.stack([s.expose(sig, exposure_s=t, f_number=8, iso=100, rng=rng) for t in exps])
    black = np.array(s.black_levels, float).reshape(2, 2)
    scale = [s.exposure_factor(t, 8, 100) for t in exps]
    truth = s.camera_signal(rad)
    noise = NoiseModel(np.full(3, (16383 - 1024) / s.full_well_e),
                       np.full(3, ((16383 - 1024) / s.full_well_e * s.read_noise_e) ** 2), "given")
    res_g = merge_mosaic(stack, black, 16383, scale, noise=noise)
    res_h = merge_mosaic(stack, black, 16383, scale, noise=noise, weighting_function=weights_hat_Debevec1997)
    err_g = np.abs(res_g.mosaic / truth - 1)
    err_h = np.abs(res_h.mosaic / truth - 1)
    assert res_g.mosaic.dtype == np.float32 and res_g.mosaic.shape == (48, 64)
    assert np.mean(err_g) < np.mean(err_h)  # noise-optimal beats the hat
    assert np.median(err_g) < 0.01
    # the input is not modified and the result is deterministic
    again = merge_mosaic(stack.copy(), black, 16383, scale, noise=noise)
    np.testing.assert_array_equal(again.mosaic, res_g.mosaic)
    # estimated noise parameters are the right order of magnitude
    est = estimate_noise(stack, black, 16383)
    true_a = (16383 - 1024) / s.full_well_e
    assert np.all((est.a > 0.5 * true_a) & (est.a < 3 * true_a))


def test_granados_weights_are_inverse_variance():
    mu = np.array([[100.0], [400.0]], np.float32)
    w = noise_weights_Granados2010(mu, np.array([1.0, 4.0]), np.array([1000.0, 1000.0]),
                                   np.array([0.5, 0.5]), np.array([10.0, 10.0]))
    # Var(X̂_i) = (a μ + b) / (span s)²: ratio of weights = ratio of inverse variances
    v = (0.5 * mu[:, 0] + 10) / (1000 * np.array([1.0, 4.0])) ** 2
    assert w[1, 0] / w[0, 0] == pytest.approx(v[0] / v[1], rel=1e-5)


def test_no_usable_photosite_raises(rng):
    s = structure_sensor(32, 32)
    rad = np.full((32, 32, 3), 1e9, np.float32)
    stack = np.stack([s.expose(rad, exposure_s=Fraction(1, 100), f_number=8, iso=100, rng=rng)] * 2)
    with pytest.raises(MergeError, match="no usable photosite"):
        merge_mosaic(stack, np.array(s.black_levels, float).reshape(2, 2), 16383, [1e-4, 2e-4])
    dark = np.full((2, 32, 32), 1024, np.uint16)
    with pytest.raises(MergeError, match="no usable photosite"):
        merge_mosaic(dark, np.full((2, 2), 1024.0), 16383, [1e-4, 2e-4],
                     noise=NoiseModel(np.ones(2) * 0.25, np.ones(2) * 30))


def test_merge_input_errors():
    with pytest.raises(MergeError, match="stack"):
        merge_mosaic(np.zeros((4, 4), np.uint16), 0, 100, [1])
    with pytest.raises(MergeError, match="scale"):
        merge_mosaic(np.zeros((2, 4, 4), np.uint16), 0, 100, [1, -1])


@pytest.mark.parametrize("cfa", sorted(CFA_PATTERNS))
def test_demosaic_malvar_beats_bilinear_on_correlated_texture(cfa):
    h, w = 96, 128
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    lum = 1 + 0.5 * np.sin(x / 3.1) * np.cos(y / 4.3) + 0.3 * np.sin((x - y) / 2.7)
    col = np.stack([1 + 0.2 * np.sin(x / 40), np.ones_like(x), 1 + 0.2 * np.cos(y / 30)], -1)
    img = (lum[..., None] * col).astype(np.float32)
    c = np.array(CFA_PATTERNS[cfa]).reshape(2, 2)
    mos = np.take_along_axis(img, np.tile(c, (h // 2, w // 2))[..., None].astype(int), 2)[..., 0]
    e_m = np.abs(demosaic_Malvar2004(mos, c) / img - 1)[2:-2, 2:-2]
    e_b = np.abs(demosaic_bilinear(mos, c) / img - 1)[2:-2, 2:-2]
    assert np.median(e_m) < 0.6 * np.median(e_b)
    # a photographic texture (±25 %, the benchmark's scene) with slowly varying hue:
    # colour ratios are smooth where colour differences are not, so Cok's hue
    # interpolation beats Malvar's R/B
    # measured in Rec.709, where the colour matrix amplifies independent per-channel errors
    # (Malvar) but not the common-mode ones of hue interpolation
    lum = 1 + 0.25 * np.sin(y / 7.0) * np.cos(x / 11.0) + 0.1 * np.sin((x + 2 * y) / 3.0)
    rec = (lum[..., None] * col).astype(np.float32)
    m = camera_to_rec709(structure_sensor(8, 8).color_matrix).astype(np.float32)
    img = rec @ np.linalg.inv(m).T
    mos = np.take_along_axis(img, np.tile(c, (h // 2, w // 2))[..., None].astype(int), 2)[..., 0]
    e_m = np.abs(demosaic_Malvar2004(mos, c) @ m.T / rec - 1)[2:-2, 2:-2]
    e_h = np.abs(demosaic_hue_Cok1987(mos, c) @ m.T / rec - 1)[2:-2, 2:-2]
    assert np.percentile(e_h, 95) < 0.7 * np.percentile(e_m, 95)
    # measured samples pass through unchanged
    out = demosaic_Malvar2004(mos, c)
    idx = np.tile(c, (h // 2, w // 2))[..., None].astype(int)
    np.testing.assert_array_equal(np.take_along_axis(out, idx, 2)[..., 0], mos)


def test_demosaic_hdr_edge_does_not_ring():
    m = np.ones((32, 32), np.float32)
    m[12:20, 12:20] = 1e5
    for fn in (demosaic_Malvar2004, demosaic_hue_Cok1987):
        out = fn(m, np.array([[0, 1], [1, 2]]))
        assert out.min() >= 1.0 and out.max() <= 1e5
    with pytest.raises(DemosaicError):
        demosaic_Malvar2004(m, np.array([[0, 0], [1, 2]]))


def test_color_of_grey_is_grey(tmp_path):
    s = probe_sensor(64, 48)
    rad = np.full((48, 64, 3), 300.0, np.float32)
    paths = write_bracket(tmp_path, s, rad, [Fraction(1, 500), Fraction(1, 125)])
    hdr_from_files(paths, tmp_path / "g.exr")
    img, _ = read_exr(tmp_path / "g.exr")
    np.testing.assert_allclose(np.median(img[4:-4, 4:-4].reshape(-1, 3), 0), [300, 300, 300], rtol=5e-3)
    np.testing.assert_allclose(camera_to_rec709(s.color_matrix) @ s.as_shot_neutral, 1, atol=1e-12)


def test_rec709_luminance_is_the_y_row_of_the_primaries():
    # BT.709 prints the weights to 4 places; the matrix built from the chromaticities agrees
    np.testing.assert_allclose(REC709_LUMINANCE, REC709_TO_XYZ[1], atol=1e-4)
    assert REC709_LUMINANCE.sum() == pytest.approx(1.0, abs=1e-12)
    img = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [2.0, 2.0, 2.0]]], np.float32)
    y = luminance(img)
    assert y.dtype == np.float32 and y.shape == (1, 3)
    np.testing.assert_allclose(y, [[0.2126, 0.7152, 2.0]], rtol=1e-6)


def test_flat_field_removes_vignetting(tmp_path):
    s = structure_sensor(W, H, vignetting=0.6)
    rad = synthetic_radiance(dynamic_range=50) * 100
    flat_frame = s.expose(np.full((H, W, 3), 2000.0, np.float32), exposure_s=Fraction(1, 250),
                          f_number=8, iso=100, rng=np.random.default_rng(3))
    flat = flat_field_from_mosaic(flat_frame, s.cfa_colors, black=np.array(s.black_levels).reshape(2, 2))
    exps = [Fraction(1, 1000), Fraction(1, 250), Fraction(1, 60)]
    paths = write_bracket(tmp_path, s, rad, exps)
    stack, frames = load_bracket(paths)
    with_flat = merge_bracket(stack, frames, flat=flat).rgb
    stack, frames = load_bracket(paths)
    without = merge_bracket(stack, frames).rgb
    mask = well_exposed(s, rad, exps) & well_exposed(s, rad * s.vignetting_map()[..., None], exps)
    med_f, _ = rel_err(with_flat, rad, mask)
    med_n, _ = rel_err(without, rad, mask)
    assert med_f < 0.01 and med_n > 0.05


def test_undistort_given_intrinsics(tmp_path):
    from rigs.camera import camera_from_dict

    s = structure_sensor(96, 64)
    rad = synthetic_radiance(64, 96, 100) * 50
    paths = write_bracket(tmp_path, s, rad, [Fraction(1, 500), Fraction(1, 125)])
    cam = camera_from_dict({"width": 96, "height": 64, "K": [[80, 0, 47.5], [0, 80, 31.5], [0, 0, 1]],
                            "dist": [-0.2, 0.05, 0, 0, 0], "world_from_camera": np.eye(4).tolist()})
    stack, frames = load_bracket(paths)
    hdr = merge_bracket(stack, frames, camera=cam)
    assert hdr.attributes.get("undistorted") == 1
    stack, frames = load_bracket(paths)
    plain = merge_bracket(stack, frames)
    # the centre is unchanged, the corners move
    np.testing.assert_allclose(hdr.rgb[30:34, 46:50], plain.rgb[30:34, 46:50], rtol=0.02)
    assert not np.allclose(hdr.rgb[2:8, 2:8], plain.rgb[2:8, 2:8], rtol=0.02)


def test_two_frame_disagreement_is_reported_not_guessed(tmp_path):
    s = structure_sensor(W, H)
    rad = synthetic_radiance(dynamic_range=300) * 30
    paths = write_bracket(tmp_path, s, rad, [Fraction(1, 500), Fraction(1, 125)])
    res = hdr_from_files(paths, tmp_path / "o.exr", overrides=[{}, {"exposure_s": Fraction(1, 100)}])
    r = res["exposure_ratios"]
    assert r["corrected"] == [False, False]
    assert r["measured"][0] == pytest.approx(4.0, rel=5e-3)
    assert any("cannot tell which" in n for n in res["notes"])
