"""The whole pipeline, end to end: ``unlight demo --quick`` on the virtual rig.

One run (module-scoped) is checked three ways: the command exits 0 and writes every stage's
outputs; the numbers in demo.json are honest measurements within sane bounds; and the report
loads in a real browser (headless Chromium) with every image present and no error.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from demo.html import check_in_browser, find_chromium


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo")
    r = subprocess.run([sys.executable, "-m", "unlight_cli", "demo", "--quick", "--out", str(out),
                        "--no-browser-check"], capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    return out


def test_every_stage_wrote_its_outputs(demo_out):
    summary = json.loads((demo_out / "demo.json").read_text())
    n = summary["shots"]
    assert n >= 3
    assert (demo_out / "session" / "journal.jsonl").exists()
    session = json.loads((demo_out / "session" / "session.json").read_text())
    assert session["complete"]
    assert len(list((demo_out / "session" / "raw" / "structure").glob("*.dng"))) >= n
    for s in range(n):
        assert (demo_out / "calibrated" / "hdr" / "structure" / f"{s:04d}.exr").exists()
        assert (demo_out / "calibrated" / "lighting" / f"{s:04d}" / "env.exr").exists()
    for f in ("albedo.exr", "confidence.exr", "solve.json"):
        assert (demo_out / "solve" / f).exists()
    assert (demo_out / "relight" / "sunset.exr").exists()
    assert set(summary["timings"]) >= {"capture", "calibrate", "solve", "relight", "report", "total"}
    # one camera reached over PTP/IP, the other over USB (the network path is exercised)
    assert {"ptpip", "usb"} <= {c["virtual"]["transport"] for c in session["session"]["rig"]["cameras"]}


def test_numbers_are_measured_and_sane(demo_out):
    m = json.loads((demo_out / "demo.json").read_text())["metrics"]
    lightings = {r["lighting"] for r in m["shots"]}
    assert {"overcast"} < lightings and len(lightings) >= 3
    assert m["hdr"]["median"] < 0.05
    assert m["sun_angle_deg_max"] is not None and m["sun_angle_deg_max"] < 2.0
    assert m["overcast_no_sun"]
    a = m["albedo"]
    assert a["median"] is not None and a["median"] < 0.15
    assert 0.5 < a["coverage"] <= 1.0
    # the per-part table: every part the photos see, measured on its own texels
    parts = a["parts"]
    assert {"step", "column", "cella", "entablature", "ground"} <= set(parts)
    assert sum(v["texels"] for v in parts.values()) <= a["seen_texels"]  # gutters have no part
    for name in ("step", "column"):
        assert parts[name]["median"] is not None and parts[name]["median"] < 0.3, (name, parts[name])
    assert "_arrays" not in a  # demo.json carries numbers, not the report's images


@pytest.mark.skipif(find_chromium() is None, reason="Chromium not installed (make setup installs it)")
def test_report_in_a_real_browser(demo_out):
    res = check_in_browser(demo_out / "report.html")
    assert res["loaded"], res
    assert res["images"] >= 10, res
    assert res["broken"] == [] and res["errors"] == [], res
