"""Honest status (issue 15, item 5): demo.json's ``ok`` means every target met, the demo says
"k of n targets met", the quick demo states its own targets and why, ``--strict`` exists."""

from __future__ import annotations

import math
import subprocess
import sys

from demo.accuracy import QUICK_TARGETS, QUICK_TARGETS_NOTE, TARGETS, _verdicts, targets_for, verdict_summary
from demo.html import Report
from demo.report import budget_section, targets_line


def _metrics(albedo_median: float, quality: str = "default") -> dict:
    m = {"hdr": {"median": 0.005, "p95": 0.03, "median_2x2": 0.004, "p95_2x2": 0.02},
         "hdr_probe": {"median": 0.004}, "sun_angle_deg_max": 0.1, "sun_irradiance_err_max": 0.01,
         "sky_median_max": 0.01, "overcast_no_sun": True,
         "albedo": {"median": albedo_median, "p90": 0.05, "coverage": 0.95, "median_firm": 0.01,
                    "p90_firm": 0.04}}
    m["targets"], m["targets_note"] = targets_for({"quality": quality})
    m["verdicts"] = _verdicts(m)
    m.update(verdict_summary(m["verdicts"]))
    return m


def test_ok_only_when_every_target_is_met():
    good = _metrics(0.015)
    assert good["ok"] and good["targets_met"] == {"met": 14, "of": 14}
    bad = _metrics(0.03)  # only the albedo median misses
    assert not bad["ok"] and bad["targets_met"] == {"met": 13, "of": 14}
    assert targets_line(bad) == "13 of 14 targets met: 1 not met (demo.json's ok is false)."
    assert targets_line(good) == "14 of 14 targets met."
    # a failed overcast check counts as a failed target
    m = _metrics(0.015)
    m["overcast_no_sun"] = False
    assert not verdict_summary(_verdicts(m))["ok"]


def test_quick_targets_are_stated_and_differ_only_in_the_albedo_median():
    t, note = targets_for({"quality": "quick"})
    assert t == QUICK_TARGETS and note == QUICK_TARGETS_NOTE and "4 %" in note
    assert {k for k in TARGETS if TARGETS[k] != QUICK_TARGETS[k]} == {"albedo_median"}
    assert targets_for({"quality": "default"}) == (TARGETS, None)
    # 3 % passes the quick demo's albedo median, not the full demo's
    assert _metrics(0.03, "quick")["ok"] and not _metrics(0.03)["ok"]


def test_report_shows_the_count_the_note_and_the_budget(tmp_path):
    m = _metrics(0.03, "quick")
    r = Report(tmp_path, "t")
    r.text(targets_line(m))
    r.text(m["targets_note"])
    budget_section(r, {"stages": [{"stage": "a", "label": "true radiance + true lighting",
                                   "albedo": {"median": 0.008, "p90": 0.03, "coverage": 0.9,
                                              "median_firm": 0.007, "p90_firm": 0.02}}], "notes": []})
    page = r.render()
    assert "14 of 14 targets met." in page and "quarter" in page
    assert "true radiance + true lighting" in page and "0.80 %" in page
    assert not math.isnan(TARGETS["albedo_median"])


def test_demo_has_strict_and_budget_options():
    r = subprocess.run([sys.executable, "-m", "unlight_cli", "demo", "--help"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0
    assert "--strict" in r.stdout and "--budget" in r.stdout
