"""RAW decoding: real camera files, our DNGs, and every error path (one clear line each)."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from calibrate.hdr import hdr_from_files, load_bracket
from calibrate.merge import MergeError
from calibrate.raw import RawError, read_exif, read_raw
from sim.sensor import probe_sensor, structure_sensor


def _dng(tmp_path, name="a.dng", sensor=None, t=Fraction(1, 250), value=100.0, seed=0):
    s = sensor or structure_sensor(64, 48)
    p = tmp_path / name
    p.write_bytes(s.capture(np.full((s.height, s.width, 3), value, np.float32), exposure_s=t,
                            f_number=8, iso=100, rng=np.random.default_rng(seed)))
    return p


def test_real_colorchart_dng_levels(shared_fixtures):
    fr = read_raw(shared_fixtures / "raw" / "colorchart.dng")
    assert fr.shape == (1156, 1734)  # visible area (ActiveArea applied)
    assert fr.cfa_name == "RGGB"
    assert np.all(fr.black == 2056) and fr.white == 15000
    assert 1900 < fr.mosaic.min() and fr.mosaic.max() <= 15000
    assert fr.camera == "Canon EOS Kiss X4"
    # Magic Lantern wrote ExposureTime/FNumber/ISO = 0: absent, not zero
    assert fr.exposure_s is None and fr.f_number is None and fr.iso is None
    with pytest.raises(RawError, match="missing exposure time, f-number, ISO"):
        fr.scale()
    assert fr.color_matrix is not None and "ColorMatrix1" in fr.color_matrix_source
    np.testing.assert_allclose(fr.as_shot_neutral, [1 / 2.477, 1, 1.462 / 2.477], rtol=1e-3)


def test_real_colorchart_with_overrides_merges(shared_fixtures, tmp_path):
    p = shared_fixtures / "raw" / "colorchart.dng"
    res = hdr_from_files([p], tmp_path / "c.exr",
                         overrides=[{"exposure_s": "1/60", "f_number": 5.6, "iso": 100}])
    assert res["width"] == 1734 and res["frames"][0]["exposure_source"] == "override"
    assert res["clipped_fraction"] < 0.05


def test_real_kodak_kdc_levels_and_ifd0_exif(shared_fixtures):
    fr = read_raw(shared_fixtures / "raw" / "RAW_KODAK_DC50.KDC")
    assert fr.shape == (512, 768) and fr.white == 16383 and np.all(fr.black == 0)
    assert sorted(fr.cfa.reshape(-1).tolist()) == [0, 1, 1, 2]
    assert fr.exposure_s == Fraction(87, 20000)  # exact, from IFD 0 (no EXIF IFD in KDC)
    assert fr.f_number == pytest.approx(6.2) and fr.iso == pytest.approx(84)
    assert fr.color_matrix is None  # neither the file nor LibRaw's table has one
    with pytest.raises(MergeError, match="no colour matrix"):
        hdr_from_files([shared_fixtures / "raw" / "RAW_KODAK_DC50.KDC"], None)


def test_real_gopro_gpr_fails_cleanly(shared_fixtures):
    p = shared_fixtures / "raw" / "GOPR0024.GPR"
    with pytest.raises(RawError, match="GOPR0024.GPR: not a RAW file LibRaw can decode"):
        read_raw(p)
    ex = read_exif(p)  # EXIF is still readable
    assert ex["exposure_s"] == Fraction(1, 455) and ex["f_number"] == Fraction(14, 5)


@pytest.mark.parametrize("cut", [0.5, 0.9, 0.001])
def test_truncated_dng(tmp_path, cut):
    p = _dng(tmp_path)
    data = p.read_bytes()
    p.write_bytes(data[: max(16, int(len(data) * cut))])
    with pytest.raises(RawError, match=r"a\.dng: (truncated RAW|corrupt or truncated|not a RAW)"):
        read_raw(p)


def test_corrupt_and_missing_files(tmp_path):
    bad = tmp_path / "bad.dng"
    bad.write_bytes(b"this is not a raw file" * 100)
    with pytest.raises(RawError, match="bad.dng: not a RAW file"):
        read_raw(bad)
    with pytest.raises(RawError, match="no such RAW file"):
        read_raw(tmp_path / "nope.dng")


def test_mixed_cameras_in_one_bracket(tmp_path):
    a = _dng(tmp_path, "a.dng")
    b = _dng(tmp_path, "b.dng", sensor=probe_sensor(64, 48))
    with pytest.raises(MergeError, match="mixed cameras in one bracket: .*a.dng is 'Canon EOS 5D "
                                         "Mark II', .*b.dng is 'NIKON D700'"):
        load_bracket([a, b])


def test_mixed_sizes_in_one_bracket(tmp_path):
    a = _dng(tmp_path, "a.dng")
    b = _dng(tmp_path, "b.dng", sensor=structure_sensor(32, 48))
    with pytest.raises(MergeError, match="mixed image sizes"):
        load_bracket([a, b])


def test_missing_exposure_time(tmp_path):
    from sim.dng import write_dng

    s = structure_sensor(64, 48)
    m = s.expose(np.full((48, 64, 3), 100.0, np.float32), exposure_s=Fraction(1, 100), f_number=8,
                 iso=100, rng=np.random.default_rng(0))
    meta = s.dng_metadata(exposure_s=Fraction(1, 100), f_number=8, iso=100)
    data = bytearray(write_dng(m, **meta))
    # zero the ExposureTime rational (what Magic Lantern writes when it does not know)
    import struct

    entry = data.find(struct.pack("<HHI", 33434, 5, 1))  # the ExposureTime IFD entry
    assert entry > 0
    (off,) = struct.unpack("<I", data[entry + 8:entry + 12])
    assert struct.unpack("<II", data[off:off + 8]) == (1, 100)
    data[off:off + 8] = struct.pack("<II", 0, 1)
    p = tmp_path / "noexp.dng"
    p.write_bytes(bytes(data))
    fr = read_raw(p)
    assert fr.exposure_s is None
    with pytest.raises(RawError, match="noexp.dng: missing exposure time"):
        hdr_from_files([p], tmp_path / "o.exr")
    ok = read_raw(p, exposure_s="1/100")
    assert ok.exposure_s == Fraction(1, 100) and ok.exposure_source == "override"


def test_no_usable_photosite_bracket(tmp_path):
    s = structure_sensor(64, 48)
    paths = [_dng(tmp_path, f"{i}.dng", sensor=s, t=t, value=1e9, seed=i)
             for i, t in enumerate([Fraction(1, 100), Fraction(1, 50)])]
    with pytest.raises(MergeError, match="no usable photosite"):
        hdr_from_files(paths, tmp_path / "o.exr")


def test_our_dng_roundtrip_fields(tmp_path):
    p = _dng(tmp_path, t=Fraction(1, 3))
    fr = read_raw(p, nd_transmittance=1e-3, gain=2.0)
    assert fr.exposure_s == Fraction(1, 3) and fr.f_number == 8 and fr.iso == 100
    assert fr.scale() == pytest.approx((1 / 3) / 64 * 1e-3 / 2.0)
    assert fr.color_matrix_source == "DNG ColorMatrix1 (D65)"
    assert fr.datetime == "2004:08:01 12:00:00"
    with pytest.raises(RawError, match="ND transmittance"):
        read_raw(p, nd_transmittance=2.0)
