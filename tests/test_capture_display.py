"""The field display: the RAW check against known mosaics, the bracket-reach warnings, and
what the live table shows."""

from __future__ import annotations

import io
from fractions import Fraction

import numpy as np
import pytest

from capture.display import Display, analyze_raw
from capture.links import CameraLink
from capture.reach import reach_warning
from rigs.model import BracketPlan, CameraSpec


def _dng(tmp_path, mosaic, sensor):
    from sim.dng import write_dng

    meta = sensor.dng_metadata(exposure_s=Fraction(1, 125), f_number=8, iso=100)
    p = tmp_path / "x.dng"
    p.write_bytes(write_dng(mosaic, **meta))
    return p


def test_analyze_raw_counts_clipped_and_black_exactly(tmp_path):
    from sim.sensor import structure_sensor

    s = structure_sensor(32, 24)
    white = s.white_level
    m = np.full((24, 32), 5000, np.uint16)
    m[0, :10] = white            # 10 clipped
    m[1, :3] = white - 1         # not clipped
    m[2, :7] = 1025              # black level ~1024: no signal (≤ black + 0.05 % of range)
    m[3, :4] = 1200              # signal
    a = analyze_raw(_dng(tmp_path, m, s))
    assert a["photosites"] == 24 * 32 and a["white"] == white
    assert a["clipped"] == pytest.approx(10 / 768)
    assert a["black"] == pytest.approx(7 / 768)
    assert a["max"] == white


def test_analyze_raw_bad_file(tmp_path):
    p = tmp_path / "bad.dng"
    p.write_bytes(b"not a raw")
    with pytest.raises(Exception):
        analyze_raw(p)


def _link(role, exposures, nd=None):
    ex = tuple(Fraction(e) for e in exposures)
    plan = BracketPlan("p", ex, 16.0, 100, tuple(nd or [0.0] * len(ex)))
    return CameraLink(CameraSpec(id=role, role=role, connection="virtual"), plan)


def test_reach_warnings_only_on_the_deciding_frame():
    probe = _link("probe", ["1/8000", "1/2000", "1/8000", "1/30"], nd=[3, 3, 0, 0])
    clipped = {"clipped": 0.001, "black": 0.0}
    clean = {"clipped": 0.0, "black": 0.0}
    # the darkest frame is 0 (1/8000 s through ND 3), not 2 (1/8000 s, no ND)
    assert "does not reach the sun" in reach_warning(probe, 0, 0, clipped)
    assert reach_warning(probe, 0, 2, clipped) is None
    assert reach_warning(probe, 0, 0, clean) is None
    st = _link("structure", ["1/4000", "1/15", "1/250"])
    dark = {"clipped": 0.0, "black": 0.05}
    assert "does not reach the shadows" in reach_warning(st, 1, 1, dark)
    assert reach_warning(st, 1, 0, dark) is None
    assert reach_warning(st, 1, 1, {"clipped": 0.0, "black": 0.005}) is None
    assert reach_warning(st, 1, 1, {"error": "x"}) is None


def test_run_warns_when_the_probe_bracket_misses_the_sun(tmp_path):
    """A probe bracket without ND, starting at 1/8 s: the sun on the mirror clips."""
    from test_capture_runner import rig_toml, run  # same directory, shared helpers

    text = rig_toml()
    text = text.replace('exposures_s = ["1/8000", "1/2000", "1/500", "1/8000", "1/2000", "1/500", '
                        '"1/125", "1/30", "1/8"]', 'exposures_s = ["1/8", "1/2"]')
    text = text.replace("nd = [3.0, 3.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]", "nd = 0.0")
    s, _, _ = run(tmp_path / "S", text)
    assert s.complete
    assert any("probe probe's darkest frame (0) is still clipped" in w for w in s.warnings), s.warnings
    from rigs.session import load_session

    notes = [n for n in load_session(tmp_path / "S").notes if n.get("check") == "bracket-reach"]
    assert notes and notes[0]["camera"] == "probe" and notes[0]["frame"] == 0


def test_live_table_shows_states_progress_and_waiting():
    from rich.console import Console

    class R:  # what Display.start reads of a runner
        links = {"structure": _link("structure", ["1/125"]), "probe": _link("probe", ["1/8000"])}

    buf = io.StringIO()
    d = Display(console=Console(file=buf, width=100, force_terminal=False))
    d.start(R())
    d.camera_state("structure", "connected", "Canon")
    d.camera_state("probe", "waiting", "camera probe (usb://04b0:0422) is gone: reconnect it")
    d.shot_started(2, 5, 9)
    d.frame_started(2, 4, ["structure"], {"structure": {"exposure_s": "1/125", "f_number": 8,
                                                        "iso": 100, "nd": 3.0}})
    d.download_progress("structure", 2_500_000, 5_000_000)
    d.frame_done(2, 3, {"structure": {"clipped": 0.125, "black": 0.5}})
    d.message("warning", "shot 2: probe probe's darkest frame (0) is still clipped")
    c = Console(file=io.StringIO(), width=100)
    c.print(d._render())
    out = c.file.getvalue()
    d.stop()
    assert "shot 3/5, 9 frames" in out
    assert "2/4 1/125s f/8 100 ND3" in out
    assert "███···" in out and "5.0MB" in out
    assert "12.5" in out and "50.0" in out
    assert "WAITING" in out and "camera probe (usb://04b0:0422) is gone" in out
    assert "darkest frame (0) is still clipped" in out
