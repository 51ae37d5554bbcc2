"""The report page in a real browser (headless Chromium): it loads with no errors and its
images are present; a broken image is detected (the check can fail)."""

from __future__ import annotations

import numpy as np
import pytest

from calibrate.preview import tonemap, write_png
from demo.html import Report, Verdict, check_in_browser, find_chromium

pytestmark = pytest.mark.skipif(find_chromium() is None, reason="Chromium not installed (make setup installs it)")


def _report(tmp_path, *, broken: bool):
    img = tonemap(np.random.default_rng(0).random((32, 48, 3)).astype(np.float32))
    p = write_png(tmp_path / "assets" / "a.png", img)
    r = Report(tmp_path, "unlight test report", "subtitle")
    r.section("Numbers").table(["metric", "value", "verdict"], [["albedo median error", 0.0123, Verdict("pass", True)]])
    r.section("Pictures").figures([(p, "a tonemapped image")])
    if broken:
        r.html('<img src="assets/missing.png" alt="missing">')
    return r.write()


def test_report_loads_clean(tmp_path):
    res = check_in_browser(_report(tmp_path, broken=False))
    assert res["loaded"] and res["images"] == 1 and res["broken"] == [] and res["errors"] == []


def test_broken_image_is_caught(tmp_path):
    res = check_in_browser(_report(tmp_path, broken=True))
    assert res["loaded"] and res["images"] == 2
    assert res["broken"] == ["assets/missing.png"]
    assert any("missing.png" in e for e in res["errors"])
