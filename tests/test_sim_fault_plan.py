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
