"""demo.accuracy and demo.report: the albedo's errors over the whole texture and per part,
and the per-part table on the report page."""

from __future__ import annotations

import numpy as np
import pytest

from demo.accuracy import MIN_PART_TEXELS, albedo_accuracy
from demo.html import Report
from demo.report import part_rows
from rigs.errors import DemoError


def _case():
    h, w = 40, 50
    truth = np.full((h, w, 3), 0.5, np.float32)
    parts = {"column": np.zeros((h, w), bool), "step": np.zeros((h, w), bool),
             "pediment": np.zeros((h, w), bool), "roof": np.zeros((h, w), bool)}
    parts["column"][:, :20] = True   # 800 texels, 10 % too bright
    parts["step"][:, 20:45] = True   # 1000 texels, 1 % too dark
    parts["pediment"][:2, 45:50] = True  # 10 texels: too few for statistics
    parts["roof"][2:, 45:50] = True  # never seen
    albedo = truth.copy()
    albedo[parts["column"]] *= 1.10
    albedo[parts["step"]] *= 0.99
    conf = np.full((h, w), 2.0, np.float32)
    conf[parts["roof"]] = 0.0
    conf[:, 40:45] = 0.5  # seen, but less than a pixel's worth
    visible = conf > 0
    visible[parts["roof"]] = True  # the photos' rays reach it, yet the solve saw nothing
    return albedo, conf, truth, visible, parts


def test_albedo_accuracy_per_part():
    albedo, conf, truth, visible, parts = _case()
    a = albedo_accuracy(albedo, conf, truth, visible, parts)
    p = a["parts"]
    assert set(p) == {"column", "step", "pediment"}  # the roof is never seen
    assert p["column"]["texels"] == 800 and p["column"]["median"] == pytest.approx(0.10, rel=1e-4)
    assert p["column"]["p90"] == pytest.approx(0.10, rel=1e-4)
    assert p["step"]["texels"] == 1000 and p["step"]["median"] == pytest.approx(0.01, rel=1e-3)
    assert p["pediment"]["texels"] == 10 < MIN_PART_TEXELS
    assert p["pediment"]["median"] is None and p["pediment"]["p90"] is None
    seen = (conf > 0).sum()
    assert a["seen_texels"] == seen == sum(v["texels"] for v in p.values())
    assert a["firm_texels"] == (conf >= 1).sum()
    assert a["coverage"] == pytest.approx(seen / visible.sum())
    # the whole texture's median: 10 texels exact, 1000 at 1 %, 800 at 10 %
    assert a["median"] == pytest.approx(0.01, rel=1e-3)


def test_albedo_accuracy_rejects_mismatched_shapes():
    albedo, conf, truth, visible, parts = _case()
    with pytest.raises(DemoError, match="disagree"):
        albedo_accuracy(albedo, conf[:-1], truth, visible, parts)
    parts["step"] = parts["step"][:, :-1]
    with pytest.raises(DemoError, match="part 'step' labels"):
        albedo_accuracy(albedo, conf, truth, visible, parts)


def test_report_page_has_the_per_part_table(tmp_path):
    a = albedo_accuracy(*_case())
    rows = part_rows(a["parts"])
    assert rows[0] == ["column", 800, "10.00 %", "10.00 %"]
    assert rows[2] == ["pediment", 10, "—", "—"]
    r = Report(tmp_path, "t")
    r.table(["part", "texels seen", "median error", "p90 error"], rows)
    page = r.render()
    assert "<td>column</td><td class=\"num\">800</td><td>10.00 %</td>" in page
