"""The ColorChecker on the virtual temple (issue 14 item 6): the chart's texels and values in
the albedo texture, and the demo's ΔE2000 measurement of a solved texture on it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from demo.accuracy import chart_accuracy, rec709_to_lab
from rigs.errors import DemoError
from sim.building import (CHART_COLS, CHART_ROWS, PART_NAMES, BuildingError, build_temple, chart_patches,
                          rasterize_atlas, read_ply, write_ply)
from sim.texture import CHART_ALBEDO, CHART_FRAME, CHART_PATCH_NAMES, CHART_REC709, albedo_and_mask


@pytest.fixture(scope="module")
def temple():
    return build_temple("low")


@pytest.fixture(scope="module")
def tex(temple):
    a, _ = albedo_and_mask(temple, 256)
    return a, chart_patches(temple, 256, 256), chart_patches(temple, 256, 256, interior=True)


def test_constants_are_colour_sciences():
    from sim.texture import chart_rec709_from_colour_science

    ref = chart_rec709_from_colour_science()
    assert ref.shape == (24, 3)
    assert np.abs(ref - CHART_REC709).max() < 1e-4  # the constants are rounded to 5 decimals
    assert CHART_ALBEDO.min() >= 0 and CHART_ALBEDO.max() <= 1
    import colour

    assert tuple(colour.SDS_COLOURCHECKERS["BabelColor Average"].keys()) == CHART_PATCH_NAMES
    # the white patch is near-neutral, the black ≈ 3 %
    assert np.allclose(CHART_REC709[18], 0.9, atol=0.04) and np.allclose(CHART_REC709[23], 0.032, atol=0.003)


def test_every_patch_gets_interior_texels_at_the_quick_solve_size():
    # the quick demo solves a 128² texture of the default-detail temple
    m = build_temple("default")
    k = chart_patches(m, 128, 128, interior=True)
    counts = np.bincount(k[k >= 0], minlength=24)
    assert len(counts) == 24 and counts.min() >= 4


def test_the_chart_is_in_the_texture_at_its_texels(temple, tex):
    a, k, ki = tex
    assert set(np.unique(k)) == set(range(-1, 24))
    for i in range(24):
        assert np.abs(a[k == i] - CHART_ALBEDO[i]).max() < 1e-6, CHART_PATCH_NAMES[i]
    tri, bary = rasterize_atlas(temple, 256, 256)
    board = (tri >= 0) & (temple.face_part[np.maximum(tri, 0)] == PART_NAMES.index("chart"))
    frame = board & (k < 0)
    assert frame.sum() > 0.2 * board.sum()  # the black border and the gaps
    assert np.allclose(a[frame], CHART_FRAME)
    assert np.all(k[~board] == -1)
    # interior texels are a subset, with every patch represented
    assert np.all((ki == k) | (ki == -1)) and set(np.unique(ki)) == set(range(-1, 24))
    # the layout as seen from the front (north, looking south: east is on the left):
    # dark skin top left, bluish green top right, white bottom left
    f = temple.faces[tri]
    P = np.einsum("ijk,ijkd->ijd", bary, temple.vertices[f])
    c = {i: P[ki == i].mean(axis=0) for i in (0, 5, 18, 23)}
    assert c[0][0] > c[5][0] + 1.2 and abs(c[0][1] - c[5][1]) < 0.05
    assert c[0][1] > c[18][1] + 0.8 and abs(c[0][0] - c[18][0]) < 0.05
    pitch = (c[0][0] - c[5][0]) / (CHART_COLS - 1)
    assert pitch == pytest.approx((c[0][1] - c[18][1]) / (CHART_ROWS - 1), rel=0.05)


def test_the_board_hangs_on_the_north_entablature_facing_the_20_degree_view():
    from sim.world import structure_camera

    m = build_temple("default")
    b = m.info["chart_board_m"]
    o, eu, ev = (np.asarray(b[k]) for k in ("origin", "eu", "ev"))
    n = np.cross(eu, ev)
    n /= np.linalg.norm(n)
    assert np.allclose(n, [0, 0, -1])
    lo, hi = m.bounds("entablature")
    centre = o + eu / 2 + ev / 2
    assert lo[2] - 0.05 < centre[2] < lo[2] and lo[1] <= o[1] and o[1] + ev[1] <= hi[1]
    assert np.linalg.norm(eu) > 2.0 and np.linalg.norm(ev) >= 1.4
    cam = structure_camera(2, 192, 128)
    d = cam.position - centre
    assert math.degrees(math.acos(d @ n / np.linalg.norm(d))) < 35.0
    px, depth = cam.project(np.array([o, o + eu, o + ev, o + eu + ev]))
    assert np.all(depth > 0)
    assert np.all((px[:, 0] > 0) & (px[:, 0] < 192) & (px[:, 1] > 0) & (px[:, 1] < 128))
    # the board spans enough pixels: ≥ 3 per patch across
    assert np.ptp(px[:, 0]) / CHART_COLS >= 3.0


def test_chart_patches_bad_input(temple, tmp_path):
    with pytest.raises(BuildingError, match="width"):
        chart_patches(temple, 0, 16)
    p = write_ply(temple, tmp_path / "t.ply")
    with pytest.raises(BuildingError, match="no ColorChecker board"):
        chart_patches(read_ply(p), 64, 64)


# ------------------------------------------------------------------ the ΔE2000 measurement


def test_delta_e_of_the_truth_is_zero(tex):
    a, _, ki = tex
    r = chart_accuracy(a, np.ones(ki.shape, np.float32), ki, CHART_ALBEDO, CHART_PATCH_NAMES)
    assert r["patches_seen"] == 24 and r["delta_e_mean"] < 1e-3 and r["delta_e_max"] < 1e-3
    assert r["patches"][0]["name"] == "dark skin" and r["patches"][0]["texels"] > 0


def _de2000_lightness_only(L1: float, L2: float) -> float:
    """CIEDE2000 (Sharma, Wu & Dalal 2005) of two neutral colours (a* = b* = 0): ΔL'/S_L."""
    Lb = (L1 + L2) / 2
    return abs(L2 - L1) / (1 + 0.015 * (Lb - 50) ** 2 / math.sqrt(20 + (Lb - 50) ** 2))


def test_a_known_lightness_shift_gives_the_expected_delta_e():
    # neutral greys (R = G = B → a* = b* = 0 under D65) solved 10 % too bright
    greys = np.array([0.05, 0.18, 0.4, 0.8])
    truth = np.repeat(greys[:, None], 3, axis=1)
    patches = np.repeat(np.arange(4), 25).reshape(10, 10)
    albedo = np.repeat(truth[patches.ravel()], 1, axis=0).reshape(10, 10, 3) * 1.10
    r = chart_accuracy(albedo, np.ones((10, 10)), patches, truth)
    Y = greys

    def L(y):
        return 116 * np.cbrt(y) - 16 if y > 216 / 24389 else 24389 / 27 * y

    want = [_de2000_lightness_only(L(y), L(1.1 * y)) for y in Y]
    got = [p["delta_e"] for p in r["patches"]]
    assert np.allclose(got, want, rtol=1e-3)
    assert r["delta_e_mean"] == pytest.approx(np.mean(want), rel=1e-3)
    assert np.allclose(rec709_to_lab(truth)[:, 1:], 0, atol=0.01)


def test_the_median_ignores_outlier_texels_and_unseen_ones(tex):
    a, _, ki = tex
    bad = a.copy()
    conf = np.ones(ki.shape, np.float32)
    for i in range(24):
        ys, xs = np.nonzero(ki == i)
        bad[ys[0], xs[0]] = [1.0, 0.0, 1.0]  # one wild texel per patch: the median ignores it
        conf[ys[1], xs[1]] = 0.0
        bad[ys[1], xs[1]] = [0.0, 1.0, 0.0]  # an unseen texel does not count
    r = chart_accuracy(bad, conf, ki, CHART_ALBEDO)
    assert r["delta_e_max"] < 0.5


def test_no_patch_seen_is_not_measured(tex):
    a, _, ki = tex
    r = chart_accuracy(a, np.zeros(ki.shape, np.float32), ki, CHART_ALBEDO, CHART_PATCH_NAMES)
    assert r["patches_seen"] == 0 and r["delta_e_mean"] is None and r["delta_e_max"] is None
    assert all(p["delta_e"] is None and p["solved"] is None for p in r["patches"])
    # a few patches seen: mean and max over those only
    conf = np.where(np.isin(ki, [0, 1]), 1.0, 0.0).astype(np.float32)
    r = chart_accuracy(a * 0.9, conf, ki, CHART_ALBEDO, CHART_PATCH_NAMES)
    assert r["patches_seen"] == 2 and r["delta_e_mean"] > 0.5
    from demo.report import chart_rows, chart_swatches

    img = chart_swatches(r)
    assert img.shape == (192, 288, 3) and img.dtype == np.uint8
    rows = chart_rows(r)
    assert len(rows) == 24 and rows[2][-1] == "—" and rows[0][-1] != "—"


def test_chart_accuracy_rejects_mismatched_shapes():
    with pytest.raises(DemoError, match="disagree"):
        chart_accuracy(np.zeros((4, 4, 3)), np.ones((4, 5)), np.zeros((4, 4), int), CHART_ALBEDO)


def test_verdict_row_and_not_measured():
    from demo.accuracy import TARGETS, _verdicts

    base = {"hdr": None, "hdr_probe": None, "sun_angle_deg_max": None, "sun_irradiance_err_max": None,
            "sky_median_max": None, "albedo": {}, "overcast_no_sun": True, "targets": dict(TARGETS)}
    rows = {r[0]: r for r in _verdicts({**base, "chart": {"delta_e_mean": 1.5}})}
    assert rows["held-out chart: mean ΔE2000"][2:] == (1.5, 2.0, True)
    rows = {r[0]: r for r in _verdicts({**base, "chart": {"delta_e_mean": None}})}
    assert rows["held-out chart: mean ΔE2000"][4] is None  # n/a, not a failure or a crash


def test_the_chart_is_held_out_of_the_whole_texture_numbers():
    from demo.accuracy import albedo_accuracy

    h = w = 8
    truth = np.full((h, w, 3), 0.5, np.float32)
    albedo = truth.copy()
    chart = np.zeros((h, w), bool)
    chart[:, :4] = True
    albedo[chart] = 0.1  # badly solved chart texels
    parts = {"cella": ~chart, "chart": chart}
    a = albedo_accuracy(albedo, np.ones((h, w), np.float32), truth, np.ones((h, w), bool), parts)
    assert a["median"] == 0 and a["p90"] == 0 and a["seen_texels"] == 32 and a["coverage"] == 1.0
    assert a["parts"]["chart"]["texels"] == 32 and a["parts"]["chart"]["median"] == pytest.approx(0.8)


def test_no_calibration_or_solve_code_sees_the_chart():
    """Held out: nothing in calibrate/, scene/ or solve/ (nor the demo's pipeline) reads the
    chart's labels or reflectances; only demo/accuracy.py and the report measure it."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    names = ("chart_patches", "CHART_ALBEDO", "CHART_REC709", "chart_board_m", "chart_coords")
    files = [*(root / "calibrate").rglob("*.py"), *(root / "scene").rglob("*.py"),
             *(root / "solve").rglob("*.py"), root / "demo" / "pipeline.py"]
    assert files
    for f in files:
        text = f.read_text(encoding="utf-8")
        assert not any(n in text for n in names), f
