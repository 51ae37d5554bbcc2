"""demo.budget.hdr_error_parts: the demo's HDR structure error split by gradient, luminance and
channel — its overall numbers equal demo.accuracy._hdr_error's, an error put only on the edges
(or only in the shadow, only in R) shows up only there, and bad input is one DemoError."""

from __future__ import annotations

import numpy as np
import pytest

from demo.accuracy import _hdr_error
from demo.budget import hdr_error_parts
from rigs.errors import DemoError


def _scene(h=64, w=80):
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    lum = np.where(x < w / 2, 1.0, 0.1).astype(np.float32)  # a sunlit half and a shadow (10:1 edge)
    lum *= 1 + 0.05 * np.sin(y / 7)
    return (lum[..., None] * np.array([0.8, 1.0, 0.6], np.float32)).astype(np.float32)


def test_matches_the_demo_metric_and_finds_the_parts():
    t = _scene()
    hdr = t.copy()
    edge = np.zeros(t.shape[:2], bool)
    edge[:, 38:42] = True
    hdr[edge] *= 1.2  # 20 % error on the edge only
    hdr[:, 60:, 0] *= 1.03  # 3 % in R, in the shadow only
    parts = hdr_error_parts(hdr, t)
    ref = _hdr_error(hdr, t, None)
    assert parts["all"]["median"] == pytest.approx(ref["median"], rel=1e-6)
    assert parts["all"]["p95"] == pytest.approx(ref["p95"], rel=1e-6)
    # the steepest 1 % of pixels: the edge (its two columns are 2.5 % of the image)
    assert parts["gradient"][-1]["median"] > 0.15 and parts["gradient"][-2]["p95"] > 0.15
    assert parts["gradient"][0]["median"] < 0.02  # the flat half of the image: the R error at most
    shadow, sun = parts["luminance"][0], parts["luminance"][3]
    assert shadow["pixels"] > 0 and sun["pixels"] > 0
    assert sun["median"] == pytest.approx(0.0, abs=1e-6) and shadow["median"] == pytest.approx(0.01, rel=1e-3)
    assert parts["channel"]["R"]["p95"] > 3 * parts["channel"]["G"]["p95"]
    assert parts["near_clipped"] is None


def test_clipped_pixels_and_bad_input():
    t = _scene()
    clipped = np.zeros(t.shape[:2], np.float32)
    clipped[10:12, 10:12] = 1
    parts = hdr_error_parts(t, t, clipped)
    assert parts["all"]["pixels"] == _hdr_error(t, t, clipped)["pixels"]
    assert parts["near_clipped"]["pixels"] == 6 * 6 - 4
    with pytest.raises(DemoError, match="must be the same"):
        hdr_error_parts(t[:10], t)
