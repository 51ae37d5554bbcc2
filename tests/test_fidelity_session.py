"""The ephemeris cross-check in sessions (issue 15, item 4): the capture runner journals each
shot's time (``time_utc``, beside ``started``), ``calibrate session`` reads it and lighting.json
gains ``estimate_vs_ephemeris`` — through a real session made with ``capture run --simulate``."""

from __future__ import annotations

import datetime as dt
import json
import subprocess
import sys
from pathlib import Path

import pytest

from calibrate.session import shot_time
from capture.display import QuietDisplay
from capture.metrics import Metrics
from capture.recorder import Recorder
from rigs.model import load_rig
from rigs.session import load_session

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "rigs" / "virtual.toml"


def unlight(*args, timeout=600) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", "unlight_cli", *map(str, args)], cwd=ROOT, capture_output=True,
                       text=True, timeout=timeout)
    assert r.returncode == 0, (args, r.stderr[-2000:])
    return r


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    S = tmp_path_factory.mktemp("ephem") / "S"
    unlight("capture", "run", "--rig", RIG, "--out", S, "--simulate", "--seed", 0, "--quality", "quick",
            "--shots", 1, "--hold-ms", 5, "--json")
    unlight("calibrate", "session", S, "-o", S / "cal", "--json")
    return S


def test_session_runs_the_ephemeris_check(session):
    rec = load_session(session).shots[0]
    # the simulated rig journals its virtual clock: the time its sun was placed at (UTC)
    assert rec["time_utc"] == "2004-06-15T06:30:00+00:00" and isinstance(rec["started"], float)
    light = json.loads((session / "cal" / "lighting" / "0000" / "lighting.json").read_text())
    assert light["ephemeris"] == {"checked": True, "time_utc": "2004-06-15T06:30:00+00:00",
                                  "time_source": "time_utc"}
    # the recovered sun agrees with the ephemeris within the recovery's own accuracy (~0.3°
    # at the quick probe size), far inside the 1° warning
    e = light["estimate_vs_ephemeris"]
    assert e is not None and 0.0 < e < 0.6, e
    assert light["cross_check_deg"]["estimate_vs_ephemeris"] == e
    assert not any("ephemeris" in w for w in light["warnings"])
    cal = json.loads((session / "cal" / "calibration.json").read_text())
    assert cal["lighting"]["0000"]["estimate_vs_ephemeris"] == e


def test_real_capture_journals_the_laptop_clock_as_utc(tmp_path):
    """Without a simulated clock the recorder journals ``time_utc`` from its own clock."""
    rec = Recorder(tmp_path / "S", QuietDisplay(), Metrics())
    rec.open(load_rig(RIG), str(RIG), "sunny", 1, {})
    before = dt.datetime.now(dt.timezone.utc)
    rec.shot_started(0, "sunny", {})
    rec.close()
    shot = load_session(tmp_path / "S").shots[0]
    t, src = shot_time(shot)
    assert src == "time_utc" and abs((t - before).total_seconds()) < 5
    assert abs(dt.datetime.fromisoformat(shot["time_utc"]).timestamp() - shot["started"]) < 1e-3


def test_shot_time_sources():
    utc = dt.timezone.utc
    assert shot_time({"time_utc": "2004-06-15T09:30:00+03:00"}) == (dt.datetime(2004, 6, 15, 6, 30, tzinfo=utc),
                                                                   "time_utc")
    assert shot_time({"datetime": "2004-06-15T06:30:00Z"})[1] == "datetime"
    # an older journal: only the runner's `started` (seconds since the epoch)
    t, src = shot_time({"started": 1087281000.0})
    assert src == "started" and t == dt.datetime(2004, 6, 15, 6, 30, tzinfo=utc)
    # a time without an offset is not a time the ephemeris can use
    assert shot_time({"time": "2004-06-15T09:30:00"}) == (None, None)
    assert shot_time({}) == (None, None)
