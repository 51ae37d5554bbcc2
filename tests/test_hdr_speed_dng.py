"""The direct DNG read and the list-of-mosaics merge equal what they replace: LibRaw's decode
of every CFA layout the sim writes (mosaic, levels, CFA, metadata), the merge of a stack, and
the whole pipeline with the direct read switched off; files outside the plain layout (the real
Magic Lantern DNG, compressed or 14-bit packed strips, linearisation tables…) go to LibRaw;
the exact float32 thresholds of the merge decide what the products they replace decide."""

from __future__ import annotations

import mmap
from fractions import Fraction

import numpy as np
import pytest

import calibrate.raw as raw_mod
from calibrate.hdr import hdr_from_files, load_bracket, merge_bracket
from calibrate.merge import _min_x_at_least, estimate_noise, merge_mosaic, noise_weights_Granados2010
from calibrate.raw import _dng_layout, read_exif, read_raw
from sim.sensor import CFA_PATTERNS, structure_sensor

H, W = 64, 96
EXPOSURES = [Fraction(1, 2000), Fraction(1, 500), Fraction(1, 125), Fraction(1, 30)]


def _bracket(tmp_path, cfa="RGGB", exposures=EXPOSURES):
    s = structure_sensor(W, H, cfa=cfa)
    rng = np.random.default_rng(3)
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    rad = (np.exp(x / W * np.log(1e4)) * (1 + 0.2 * np.sin(y / 3)))[..., None] * np.array([1.0, 0.8, 0.6])
    rad[:6, :6] = 1e9
    sig = s.camera_signal(rad.astype(np.float32))
    paths = []
    for i, t in enumerate(exposures):
        p = tmp_path / f"{cfa}_{i}.dng"
        p.write_bytes(s.capture(sig, exposure_s=t, f_number=8, iso=100, rng=rng))
        paths.append(p)
    return paths


def _libraw_only(monkeypatch):
    monkeypatch.setattr(raw_mod, "_fast_dng", lambda *a, **k: None)


def _is_mapped(a: np.ndarray) -> bool:
    while a is not None and not isinstance(a, mmap.mmap):
        a = a.obj if isinstance(a, memoryview) else getattr(a, "base", None)
    return a is not None


@pytest.mark.parametrize("cfa", sorted(CFA_PATTERNS))
def test_direct_read_equals_libraw(tmp_path, monkeypatch, cfa):
    p = _bracket(tmp_path, cfa, EXPOSURES[:1])[0]
    assert read_exif(p)["dng_raw"]["cfa"] == list(CFA_PATTERNS[cfa])
    fast = read_raw(p, mmap=True)
    assert _is_mapped(fast.mosaic) and not fast.mosaic.flags.writeable  # no copy, no decode
    copied = read_raw(p)
    assert copied.mosaic.flags.writeable and not _is_mapped(copied.mosaic)
    _libraw_only(monkeypatch)
    ref = read_raw(p)
    np.testing.assert_array_equal(fast.mosaic, ref.mosaic)
    np.testing.assert_array_equal(copied.mosaic, ref.mosaic)
    for name in ("cfa", "black", "color_matrix", "as_shot_neutral"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)
    for name in ("white", "color_matrix_source", "exposure_s", "f_number", "iso", "make", "model",
                 "datetime", "exposure_source", "notes", "shape"):
        assert getattr(fast, name) == getattr(ref, name), name


def test_other_layouts_go_to_libraw(shared_fixtures):
    base = {0xC612: [1, 4, 0, 0], 0x00FE: [0], 0x0100: [8], 0x0101: [4], 0x0102: [16], 0x0103: [1],
            0x0106: [32803], 0x0111: [100, 132], 0x0117: [32, 32], 0x828D: [2, 2], 0x828E: [0, 1, 1, 2],
            0xC616: [0, 1, 2], 0xC619: [2, 2], 0xC61A: [10, 11, 12, 13], 0xC61D: [1000]}
    lay = _dng_layout(base)
    assert lay == {"width": 8, "height": 4, "offset": 100, "cfa": [0, 1, 1, 2],
                   "black": [10.0, 11.0, 12.0, 13.0], "white": 1000.0}
    assert _dng_layout({**base, 0xC619: [1, 1], 0xC61A: [7]})["black"] == [7.0] * 4
    for change in ({0x0103: [7]},                      # lossless JPEG
                   {0x0102: [14]},                     # packed 14-bit
                   {0x00FE: [1]},                      # a preview IFD
                   {0x0106: [34892]},                  # LinearRaw (demosaiced)
                   {0x0111: [100, 140]},               # strips not contiguous
                   {0x0117: [32, 30]},                 # too short for the image
                   {0x828E: [0, 1, 1, 3]},             # not R, G, B planes
                   {0xC61A: [10.5]},                   # fractional black (LibRaw rounds its own way)
                   {0xC619: [2, 2], 0xC61A: [10]},     # black repeat without one per position
                   {0xC618: [0, 1]},                   # LinearizationTable
                   {0xC68D: [0, 0, 4, 8]},             # ActiveArea
                   {0xC740: [0]},                      # OpcodeList1
                   {0x014A: [900]}):                   # SubIFDs: the raw may be elsewhere
        assert _dng_layout({**base, **change}) is None, change
    assert _dng_layout({k: v for k, v in base.items() if k != 0xC612}) is None  # a TIFF, not a DNG
    # the real Magic Lantern DNG (ActiveArea, 14-bit): LibRaw decodes it, as before
    p = shared_fixtures / "raw" / "colorchart.dng"
    assert "dng_raw" not in read_exif(p)
    fr = read_raw(p, mmap=True)
    assert fr.mosaic.flags.writeable and fr.shape == (1156, 1734)


def test_mapped_bracket_merges_like_the_stack(tmp_path, monkeypatch):
    paths = _bracket(tmp_path)
    mapped, frames = load_bracket(paths, mmap=True)
    assert isinstance(mapped, list) and all(_is_mapped(m) for m in mapped)
    stack, _ = load_bracket(paths)
    assert stack.shape == (len(paths), H, W)
    black = np.stack([f.black for f in frames])
    white = np.array([f.white for f in frames])
    scale = np.array([f.scale() for f in frames])
    a = merge_mosaic(mapped, black, white, scale, threads=2, rows=8)
    b = merge_mosaic(stack, black, white, scale, threads=1)
    np.testing.assert_array_equal(a.mosaic, b.mosaic)
    np.testing.assert_array_equal(a.frames_used, b.frames_used)
    assert a.noise.to_dict() == b.noise.to_dict() and a.ratios.to_dict() == b.ratios.to_dict()
    # a holder [list] is emptied like a holder [stack]
    holder = [mapped]
    del mapped
    img = merge_bracket(holder, frames)
    assert holder == [] and np.isfinite(img.planes).all()
    # the whole pipeline with LibRaw's decode gives the same image
    fast = hdr_from_files(paths, tmp_path / "fast.exr", threads=2)
    _libraw_only(monkeypatch)
    slow = hdr_from_files(paths, tmp_path / "slow.exr", threads=1)
    from calibrate.exr import read_exr

    fa, fm = read_exr(tmp_path / "fast.exr")
    sa, sm = read_exr(tmp_path / "slow.exr")
    np.testing.assert_array_equal(fa, sa)
    np.testing.assert_array_equal(fm["channels"]["clipped"], sm["channels"]["clipped"])
    assert fast["noise"] == slow["noise"] and fast["exposure_ratios"] == slow["exposure_ratios"]
    for stage in ("decode", "merge", "demosaic_color", "write"):
        assert fast["timings"][f"{stage}_cpu_s"] >= 0 and fast["timings"][f"{stage}_s"] >= 0


def test_fast_weights_equal_the_weighting_function(tmp_path):
    """The in-place default weights are noise_weights_Granados2010's float32 operations."""
    stack, frames = load_bracket(_bracket(tmp_path), mmap=True)
    black = np.stack([f.black for f in frames])
    white = np.array([f.white for f in frames])
    scale = np.array([f.scale() for f in frames])
    noise = estimate_noise(stack, black, white)
    fast = merge_mosaic(stack, black, white, scale, noise=noise, check_ratios=False)
    generic = merge_mosaic(stack, black, white, scale, noise=noise, check_ratios=False,
                           weighting_function=lambda *a: noise_weights_Granados2010(*a))
    np.testing.assert_array_equal(fast.mosaic, generic.mosaic)
    np.testing.assert_array_equal(fast.frames_used, generic.frames_used)
    assert (fast.frames_used >= 2).mean() > 0.5 and fast.clipped.any()


def test_exact_thresholds():
    rng = np.random.default_rng(1)
    for dn, level in zip(rng.uniform(1e-3, 1e7, 300), rng.uniform(1e-2, 2e4, 300)):
        t = _min_x_at_least(dn, level)
        d, lv = np.float32(dn), np.float32(level)
        below = np.nextafter(t, np.float32(-np.inf))
        assert np.float32(t * d) >= lv and np.float32(below * d) < lv


def test_a_layout_libraw_disagreed_with_stays_with_libraw(tmp_path, monkeypatch):
    p = _bracket(tmp_path, "GRBG", EXPOSURES[:1])[0]
    fr = read_raw(p, mmap=True)
    key = ("Canon", fr.model, W, H, b"II", tuple(CFA_PATTERNS["GRBG"]))
    assert raw_mod._DNG_VERIFIED[key] is True  # checked against LibRaw once, and agreed
    monkeypatch.setitem(raw_mod._DNG_VERIFIED, key, False)
    again = read_raw(p, mmap=True)
    assert not _is_mapped(again.mosaic) and again.mosaic.flags.writeable  # LibRaw decoded it
    np.testing.assert_array_equal(again.mosaic, fr.mosaic)
