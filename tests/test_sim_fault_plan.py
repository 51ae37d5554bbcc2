"""sim/fault_plan.py: `capture run --simulate --sim-faults PLAN.json` arms the virtual faults."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim.fault_plan import FaultPlanError, load_fault_plan

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "rigs" / "virtual.toml"


@pytest.mark.parametrize("faults, match", [
    ("x", "faults: expected a list"),
    ([1], r"faults\[0\]: expected an object"),
    ([{"kind": "fire", "shot": 0, "frame": 0, "camera": "probe"}], r"faults\[0\].kind: expected one of"),
    ([{"kind": "busy", "shot": -1, "frame": 0, "camera": "probe", "burst": 1}], r"faults\[0\].shot"),
    ([{"kind": "busy", "shot": 0, "frame": 0, "camera": "moon", "burst": 1}], "not a camera of the rig: 'moon'"),
    ([{"kind": "busy", "shot": 0, "frame": 0, "camera": "probe"}], r"faults\[0\].burst: missing"),
    ([{"kind": "slow", "shot": 0, "frame": 0, "camera": "probe", "response_s": float("nan"), "frames": 1}],
     r"faults\[0\].response_s: expected a number of seconds"),
])
def test_bad_plans_are_one_line(tmp_path, faults, match):
    p = tmp_path / "plan.json"
    p.write_text(json.dumps({"faults": faults}))
    with pytest.raises(FaultPlanError, match=match) as e:
        load_fault_plan(p, {"structure", "probe"})
    assert "\n" not in str(e.value) and str(p) in str(e.value)


def test_a_plan_strikes_at_its_frame_and_the_session_completes(tmp_path):
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"faults": [
        {"kind": "busy", "shot": 0, "frame": 2, "camera": "probe", "burst": 3}]}))
    S = tmp_path / "S"
    r = subprocess.run([sys.executable, "-m", "unlight_cli", "capture", "run", "--rig", str(RIG), "--simulate",
                        "--sim-faults", str(plan), "-o", str(S), "--quality", "test", "--hold-ms", "5", "--json"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "sim: fault busy on probe at 0/2" in r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["complete"] is True
    # without --simulate the option is refused before anything is written
    r = subprocess.run([sys.executable, "-m", "unlight_cli", "capture", "run", "--rig", str(RIG), "--simulate",
                        "--sim-faults", str(tmp_path / "missing.json"), "-o", str(tmp_path / "T")],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 1 and "no such fault plan" in r.stderr and not (tmp_path / "T").exists()


def test_a_full_card_on_a_camera_that_sends_no_storefull_stops_at_once(tmp_path):
    """The virtual Canon in EOS event mode takes no picture on a full card and says nothing
    (no StoreFull event): after the object timeout the runner asks the storage, finds no free
    space, and stops with the card-full line after one attempt, not four timeouts; resume
    then completes the session (found by the fault campaign, docs/reliability.md)."""
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"faults": [{"kind": "card_full", "shot": 0, "frame": 2, "camera": "structure"}]}))
    S = tmp_path / "S"
    base = [sys.executable, "-m", "unlight_cli", "capture"]
    r = subprocess.run([*base, "run", "--rig", str(RIG), "--simulate", "--sim-faults", str(plan), "-o", str(S),
                        "--quality", "test", "--hold-ms", "5", "--object-timeout", "2", "--quiet"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 1
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("unlight: error:")]
    assert len(lines) == 1 and "camera structure: the card is full (shot 0 frame 2)" in lines[0], r.stderr
    journal = [json.loads(ln) for ln in (S / "journal.jsonl").read_text().splitlines()]
    fails = [j for j in journal if j.get("camera") == "structure" and j.get("shot") == 0 and j.get("frame") == 2
             and j.get("type") == "failed"]
    assert len(fails) == 1  # one attempt, then the run stopped
    r = subprocess.run([*base, "resume", str(S), "--json", "--hold-ms", "5"], capture_output=True, text=True,
                       cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout.strip().splitlines()[-1])["complete"] is True
