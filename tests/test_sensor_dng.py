"""The sensor model and the DNG writer, checked through independent readers (LibRaw via
rawpy, exifread) and against the forward model's ground truth."""

from __future__ import annotations

import io
from fractions import Fraction

import exifread
import numpy as np
import pytest
import rawpy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calibrate.color import camera_neutral, camera_to_rec709, rec709_to_camera
from sim.dng import DngError, write_dng
from sim.sensor import (CFA_PATTERNS, SensorError, SensorModel, probe_sensor,
                        structure_sensor)

H, W = 48, 64


def _read(tmp_path, data: bytes, name="f.dng"):
    p = tmp_path / name
    p.write_bytes(data)
    return p


@pytest.mark.parametrize("cfa", sorted(CFA_PATTERNS))
def test_rawpy_reads_levels_cfa_matrix(tmp_path, cfa):
    cm = np.array([[0.61, -0.05, -0.09], [-0.71, 1.49, 0.23], [-0.12, 0.18, 0.71]])
    s = SensorModel(W, H, cfa=cfa, make="Unlight", model="Testcam 1", color_matrix=cm,
                    black_level=(510, 511, 512, 513), white_level=15000)
    rad = np.full((H, W, 3), 3.0, np.float32)
    p = _read(tmp_path, s.capture(rad, exposure_s=Fraction(1, 60), f_number=4, iso=200,
                                  rng=np.random.default_rng(1)))
    with rawpy.imread(str(p)) as r:
        assert r.raw_image_visible.shape == (H, W)
        assert r.white_level == 15000
        colors = r.raw_colors_visible[:2, :2]
        desc = r.color_desc.decode()
        # LibRaw's colour indices name R, G, B (and a second G as 3)
        names = np.vectorize(lambda c: desc[c])(colors)
        assert "".join(names.reshape(-1)) == cfa
        # per-channel black: LibRaw indexes black_level_per_channel by colour index
        bl = r.black_level_per_channel
        for (dy, dx), want in zip([(0, 0), (0, 1), (1, 0), (1, 1)], (510, 511, 512, 513)):
            assert bl[r.raw_colors_visible[dy, dx]] == want
        # LibRaw turns ColorMatrix1 into its camera → sRGB matrix (dcraw's cam_xyz_coeff:
        # rows of CM·xyz_rgb normalised to sum 1, then inverted); rgb_xyz_matrix itself is
        # LibRaw's built-in table (zero for an unknown model), so calibrate reads the tag.
        np.testing.assert_allclose(np.asarray(r.color_matrix)[:, :3], _dcraw_rgb_cam(cm), atol=2e-4)
        # AsShotNeutral → LibRaw's camera multipliers are its reciprocal (G = 1)
        wb = np.asarray(r.camera_whitebalance[:3])
        np.testing.assert_allclose(wb / wb[1], 1 / camera_neutral(cm), rtol=1e-4)
        np.testing.assert_array_equal(r.raw_image_visible, s.expose(
            rad, exposure_s=Fraction(1, 60), f_number=4, iso=200, rng=np.random.default_rng(1)))
    with open(p, "rb") as fh:
        tags = exifread.process_file(fh, details=False)
    got = [Fraction(v.num, v.den) for v in tags["Image Tag 0xC621"].values]  # ColorMatrix1
    assert got == [Fraction(round(v * 10000), 10000) for v in cm.reshape(-1)]
    assert tags["Image Tag 0xC65A"].values == [21]  # CalibrationIlluminant1 = D65
    assert tags["Image Tag 0xC612"].values == [1, 4, 0, 0]  # DNGVersion


def _dcraw_rgb_cam(cm):
    xyz_rgb = np.array([[0.412453, 0.357580, 0.180423], [0.212671, 0.715160, 0.072169],
                        [0.019334, 0.119193, 0.950227]])
    cam_rgb = cm @ xyz_rgb
    cam_rgb /= cam_rgb.sum(axis=1, keepdims=True)
    return np.linalg.inv(cam_rgb)


@pytest.mark.parametrize("t", [Fraction(1, 8000), Fraction(1, 3), Fraction(13, 10), Fraction(30)])
def test_exif_exposure_exact(tmp_path, t):
    s = structure_sensor(W, H)
    data = s.capture(np.ones((H, W, 3), np.float32), exposure_s=t, f_number=5.6, iso=400,
                     rng=np.random.default_rng(0))
    tags = exifread.process_file(io.BytesIO(data), details=False)
    et = tags["EXIF ExposureTime"].values[0]
    assert Fraction(et.num, et.den) == t
    fn = tags["EXIF FNumber"].values[0]
    assert Fraction(fn.num, fn.den) == Fraction(56, 10)
    assert tags["EXIF ISOSpeedRatings"].values == [400]
    assert str(tags["EXIF DateTimeOriginal"]) == "2004:08:01 12:00:00"
    assert str(tags["Image Make"]) == "Canon"


def test_linearity_with_t_iso_fnumber(rng):
    s = probe_sensor(256, 256)
    rad = np.full((256, 256, 3), 1000.0, np.float32) * rng.uniform(0.5, 2.0, (256, 256, 1)).astype(np.float32)
    black = np.tile(np.array(s.black_levels, float).reshape(2, 2), (128, 128))
    settings = [(Fraction(1, 125), 8, 100), (Fraction(1, 500), 8, 400), (Fraction(1, 30), 16, 100),
                (Fraction(1, 60), 11, 200)]
    for t, n, iso in settings:
        m = s.expose(rad, exposure_s=t, f_number=n, iso=iso, rng=rng).astype(float)
        ok = m < s.white_level
        assert ok.mean() > 0.99
        exp = s.expected_raw(rad, exposure_s=t, f_number=n, iso=iso) - black
        ratio = (m - black)[ok].sum() / exp[ok].sum()
        assert abs(ratio - 1) < 2e-3, (t, n, iso, ratio)
        # per-photosite residual matches the shot + read noise model (in DN)
        e_full = s.full_well_e * 100 / iso
        dn_per_e = (s.white_level - black) / e_full
        var = exp * dn_per_e + (s.read_noise_e * dn_per_e) ** 2 + 1 / 12
        z = ((m - black - exp) / np.sqrt(var))[ok]
        assert 0.9 < z.std() < 1.1


def test_clipping_exactly_at_white_level(rng):
    s = structure_sensor(W, H, white_level=15600)
    rad = np.geomspace(0.01, 1000, H * W * 3).reshape(H, W, 3).astype(np.float32)
    m = s.expose(rad, exposure_s=Fraction(1, 10), f_number=8, iso=100, rng=rng)
    assert m.max() == 15600
    exp = s.expected_raw(rad, exposure_s=Fraction(1, 10), f_number=8, iso=100)
    assert np.all(m[exp > 15600 + 2000] == 15600)
    below = exp < 15600 - 2000
    assert np.all(m[below] < 15600)
    assert m.min() >= 0


def test_same_seed_same_bytes():
    s = probe_sensor(W, H, vignetting=0.3)
    rad = np.random.default_rng(5).uniform(0, 50, (H, W, 3)).astype(np.float32)
    kw = dict(exposure_s=Fraction(1, 1000), f_number=11, iso=100, nd_transmittance=1e-3)
    a = s.capture(rad, rng=np.random.default_rng(9), **kw)
    b = s.capture(rad, rng=np.random.default_rng(9), **kw)
    c = s.capture(rad, rng=np.random.default_rng(10), **kw)
    assert a == b and a != c


def test_camera_signal_cache_and_vignetting(rng):
    s = structure_sensor(W, H, vignetting=0.5)
    rad = np.full((H, W, 3), 2.0, np.float32)
    sig = s.camera_signal(rad)
    kw = dict(exposure_s=Fraction(1, 100), f_number=4, iso=100)
    a = s.expose(rad, rng=np.random.default_rng(3), **kw)
    b = s.expose(sig, rng=np.random.default_rng(3), **kw)
    np.testing.assert_array_equal(a, b)
    vig = s.vignetting_map()
    assert vig[H // 2, W // 2] > 0.99 and vig[0, 0] == pytest.approx(1 / 1.5 ** 2, rel=0.05)


def test_color_convention_green_preserving():
    for cm in (structure_sensor(W, H).color_matrix, probe_sensor(W, H).color_matrix):
        m = camera_to_rec709(cm)
        np.testing.assert_allclose(m @ camera_neutral(cm), [1, 1, 1], atol=1e-12)
        np.testing.assert_allclose(rec709_to_camera(cm) @ m, np.eye(3), atol=1e-12)
        # grey radiance (R = G = B = v) is seen as the camera neutral × v
        np.testing.assert_allclose(rec709_to_camera(cm) @ [2, 2, 2], 2 * camera_neutral(cm), atol=1e-12)


def test_errors():
    with pytest.raises(SensorError, match="cfa"):
        SensorModel(8, 8, cfa="RGBW")
    with pytest.raises(SensorError, match="even"):
        SensorModel(7, 8)
    s = structure_sensor(W, H)
    with pytest.raises(SensorError, match="expected"):
        s.expose(np.zeros((4, 4, 3)), exposure_s=1, f_number=1, iso=100, rng=np.random.default_rng())
    with pytest.raises(SensorError, match="rng"):
        s.expose(np.zeros((H, W, 3)), exposure_s=1, f_number=1, iso=100, rng=None)
    with pytest.raises(DngError, match="uint16"):
        write_dng(np.zeros((4, 4), np.float32), make="a", model="b", cfa="RGGB", black_level=0,
                  white_level=1, color_matrix=np.eye(3), as_shot_neutral=[1, 1, 1],
                  exposure_s=Fraction(1, 2), f_number=2, iso=100)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(w=st.integers(11, 40).map(lambda v: 2 * v), h=st.integers(11, 30).map(lambda v: 2 * v),
       cfa=st.sampled_from(sorted(CFA_PATTERNS)), black=st.integers(0, 4000),
       white_gap=st.integers(100, 12000), num=st.integers(1, 60), den=st.integers(1, 16000),
       seed=st.integers(0, 2 ** 32 - 1))
def test_dng_roundtrip_property(tmp_path, w, h, cfa, black, white_gap, num, den, seed):
    """Any mosaic, CFA, levels and exposure: LibRaw and exifread read back exactly what the
    writer was given. (LibRaw refuses images under 22 photosites a side, as dcraw does.)"""
    white = min(16383, black + white_gap)
    rng = np.random.default_rng(seed)
    mosaic = rng.integers(0, white + 1, (h, w), dtype=np.uint16)
    t = Fraction(num, den)
    data = write_dng(mosaic, make="Unlight", model="Prop", cfa=cfa, black_level=black,
                     white_level=white, color_matrix=np.eye(3) * 0.9 + 0.01,
                     as_shot_neutral=[0.5, 1, 0.7], exposure_s=t, f_number=2.8, iso=100)
    p = tmp_path / f"p_{seed}.dng"
    p.write_bytes(data)
    with rawpy.imread(str(p)) as r:
        np.testing.assert_array_equal(r.raw_image_visible, mosaic)
        assert r.white_level == white
        assert list(r.black_level_per_channel) == [black] * 4
        desc = r.color_desc.decode()
        assert "".join(desc[i] for i in r.raw_colors_visible[:2, :2].reshape(-1)) == cfa
    tags = exifread.process_file(io.BytesIO(data), details=False)
    v = tags["EXIF ExposureTime"].values[0]
    assert Fraction(v.num, v.den) == t


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0.0, 1.0), flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), max_size=8))
def test_damaged_dng_reads_or_raises_rawerror(tmp_path, cut, flips):
    """Truncated or corrupted bytes: read_raw returns a frame or raises RawError, nothing else."""
    from calibrate.raw import RawError, read_raw

    s = structure_sensor(32, 16)
    data = bytearray(s.capture(np.full((16, 32, 3), 50.0, np.float32), exposure_s=Fraction(1, 50),
                               f_number=4, iso=100, rng=np.random.default_rng(0)))
    data = data[: max(1, int(len(data) * cut))] if cut < 1 else data
    for pos, val in flips:
        data[min(len(data) - 1, int(pos * len(data)))] = val
    p = tmp_path / "d.dng"
    p.write_bytes(bytes(data))
    try:
        fr = read_raw(p)
    except RawError:
        return
    assert fr.mosaic.dtype == np.uint16 and fr.mosaic.ndim == 2
