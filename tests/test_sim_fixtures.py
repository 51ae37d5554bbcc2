"""fixtures/sim: the committed DNG brackets are what this code makes, and decode right."""

from __future__ import annotations

import hashlib
import json
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "sim"


def test_manifest_matches_files():
    man = json.loads((FIX / "manifest.json").read_text())
    assert man["files"], "empty fixture manifest"
    total = 0
    for rel, sha in man["files"].items():
        blob = (FIX / rel).read_bytes()
        total += len(blob)
        assert hashlib.sha256(blob).hexdigest() == sha, rel
    assert total < 3_000_000  # "a few MB at most"


@pytest.mark.parametrize("role", ["structure", "probe"])
def test_dngs_decode_with_metadata(role):
    import exifread
    import rawpy

    b = json.loads((FIX / role / "bracket.json").read_text())
    for f in b["frames"]:
        p = FIX / role / f["file"]
        with rawpy.imread(str(p)) as r:
            # rawpy lists black levels per colour index; map through the CFA tile
            per_tile = [r.black_level_per_channel[c] for c in r.raw_pattern.ravel()]
            assert per_tile == b["sensor"]["black_level"]
            assert r.white_level == b["sensor"]["white_level"]
            assert r.raw_image_visible.max() <= r.white_level
        with open(p, "rb") as fh:
            tags = exifread.process_file(fh, details=False)
        t = tags["EXIF ExposureTime"].values[0]
        assert Fraction(t.num, t.den) == Fraction(f["exposure_s"])


@pytest.mark.parametrize("role", ["structure", "probe"])
def test_reexposing_the_ground_truth_gives_the_same_frames(role, tmp_path):
    """Re-exposing the committed radiance reproduces the committed DNGs.

    Not byte for byte: the sensor model's float arithmetic (vignetting, gain, noise scaling)
    rounds differently on another CPU or numpy build, which moves a photosite by 1 DN now and
    then (seen: one byte of one frame on another machine). A real change to the sensor model
    or the noise seed moves most photosites by many DN, so the test allows at most 1 DN on at
    most 0.1 % of the photosites, and requires identical metadata (every TIFF/EXIF tag).
    """
    import exifread
    import rawpy

    from calibrate.exr import read_exr
    from sim.make_fixtures import FIXTURE_SETTINGS
    from sim.world import VirtualWorld

    man = json.loads((FIX / "manifest.json").read_text())
    rad, _ = read_exr(FIX / role / "radiance.exr")
    world = VirtualWorld(FIXTURE_SETTINGS, seed=man["seed"], cache_dir=tmp_path)
    frames = world.bracket(role, shot=man["shot"], radiance=rad)
    b = json.loads((FIX / role / "bracket.json").read_text())
    assert len(frames) == len(b["frames"])
    for (st, blob), f in zip(frames, b["frames"]):
        ref_path = FIX / role / f["file"]
        new_path = tmp_path / f["file"]
        new_path.write_bytes(blob)
        assert len(blob) == ref_path.stat().st_size, f["file"]
        with rawpy.imread(str(ref_path)) as r:
            ref = r.raw_image_visible.astype(np.int32)
        with rawpy.imread(str(new_path)) as r:
            got = r.raw_image_visible.astype(np.int32)
        assert got.shape == ref.shape, f["file"]
        diff = np.abs(got - ref)
        assert diff.max() <= 1, (f["file"], int(diff.max()))
        assert np.count_nonzero(diff) <= 1e-3 * diff.size, (f["file"], int(np.count_nonzero(diff)))
        tags = []
        for path in (ref_path, new_path):
            with open(path, "rb") as fh:
                t = exifread.process_file(fh, details=False)
            tags.append({k: str(v) for k, v in t.items() if k != "JPEGThumbnail"})
        assert tags[0] == tags[1], f["file"]


def test_structure_bracket_merges_back_to_its_radiance(tmp_path):
    from calibrate.exr import read_exr
    from unlight_cli import main

    out = tmp_path / "hdr.exr"
    frames = sorted(str(p) for p in (FIX / "structure").glob("frame_*.dng"))
    assert main(["calibrate", "hdr", *frames, "-o", str(out)]) == 0
    hdr, _ = read_exr(out)
    truth, _ = read_exr(FIX / "structure" / "radiance.exr")
    ratio = hdr / np.maximum(truth, 1e-3)
    assert np.allclose(np.median(ratio.reshape(-1, 3), axis=0), 1.0, atol=0.02)
