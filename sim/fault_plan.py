"""A fault plan for the simulated rig: which virtual-device fault strikes at which frame.

``unlight capture run --simulate --sim-faults PLAN.json`` arms it; the fault campaign
(benchmarks/bench_faults.py, docs/reliability.md) writes one per randomized run. The plan is
JSON ``{"faults": [FAULT, ...]}``; each fault names ``kind``, ``camera`` (a rig camera id),
``shot`` and ``frame`` (it strikes just before that frame is released), plus its knob:

========== =========================================================================
kind       knob (on the virtual device, :mod:`sim.ptp_camera.faults` / :mod:`sim.rig`)
========== =========================================================================
busy       ``burst``: DeviceBusy answers before the camera obeys again
slow       ``response_s`` delay per response, for ``frames`` frames
disconnect ``at_byte``: the link drops after that many bytes of the next download
unplug     ``replug_s``: the cable comes back after that many seconds (null: never)
card_full  the card fills (StoreFull)
box_mute   ``unmute_s``: the shutter box stops answering for that long (null: for good)
========== =========================================================================

Public objects
--------------
- :func:`load_fault_plan` — read and validate a plan (one-line :class:`FaultPlanError`).
- :func:`arm` — make a :class:`sim.rig.SimulatedRig` apply the plan at each fault's frame.
"""

from __future__ import annotations

import math
import os
import sys
import threading
from typing import TYPE_CHECKING, Any

from rigs.errors import SimError
from rigs.jsonio import read_json

if TYPE_CHECKING:
    from sim.rig import SimulatedRig

# kind → {knob: (type check, required)}
_KNOBS: dict[str, dict[str, tuple[str, bool]]] = {
    "busy": {"burst": ("count", True)},
    "slow": {"response_s": ("seconds", True), "frames": ("count", True)},
    "disconnect": {"at_byte": ("count", True)},
    "unplug": {"replug_s": ("seconds_or_null", False)},
    "card_full": {},
    "box_mute": {"unmute_s": ("seconds_or_null", False)},
}


class FaultPlanError(SimError):
    """A fault plan file is invalid (the message names the file, the fault and the key)."""


def _check(src: str, where: str, key: str, value: Any, kind: str) -> None:
    ok = {
        "count": isinstance(value, int) and not isinstance(value, bool) and value >= 0,
        "seconds": isinstance(value, (int, float)) and not isinstance(value, bool)
        and math.isfinite(value) and value >= 0,
        "seconds_or_null": value is None or (isinstance(value, (int, float)) and not isinstance(value, bool)
                                              and math.isfinite(value) and value >= 0),
    }[kind]
    if not ok:
        want = {"count": "an integer >= 0", "seconds": "a number of seconds >= 0",
                "seconds_or_null": "a number of seconds >= 0 or null"}[kind]
        raise FaultPlanError(f"{src}: {where}.{key}: expected {want}, got {value!r}")


def load_fault_plan(path: str | os.PathLike, camera_ids: set[str] | None = None) -> list[dict[str, Any]]:
    """Read and validate the plan at ``path``; returns its faults (plain dicts)."""
    src = os.fspath(path)
    doc = read_json(path, error=FaultPlanError, what="fault plan")
    faults = doc.get("faults")
    if not isinstance(faults, list):
        raise FaultPlanError(f"{src}: faults: expected a list of faults")
    out = []
    for i, f in enumerate(faults):
        where = f"faults[{i}]"
        if not isinstance(f, dict):
            raise FaultPlanError(f"{src}: {where}: expected an object")
        kind = f.get("kind")
        if kind not in _KNOBS:
            raise FaultPlanError(f"{src}: {where}.kind: expected one of {', '.join(sorted(_KNOBS))}, got {kind!r}")
        for key in ("shot", "frame"):
            _check(src, where, key, f.get(key), "count")
        cam = f.get("camera")
        if not isinstance(cam, str) or (camera_ids is not None and cam not in camera_ids):
            known = f" (the rig has {', '.join(sorted(camera_ids))})" if camera_ids else ""
            raise FaultPlanError(f"{src}: {where}.camera: not a camera of the rig: {cam!r}{known}")
        for key, (check, required) in _KNOBS[kind].items():
            if key not in f and not required:
                continue
            if key not in f:
                raise FaultPlanError(f"{src}: {where}.{key}: missing (required for {kind!r})")
            _check(src, where, key, f[key], check)
        out.append(dict(f))
    return out


def _apply(sim: SimulatedRig, f: dict[str, Any], state: dict[str, Any]) -> None:
    cam = sim.cameras[f["camera"]]
    kind = f["kind"]
    if kind == "busy":
        cam.faults.busy_burst = f["burst"]
    elif kind == "slow":
        cam.faults.slow_response_s = float(f["response_s"])
        state.setdefault("slow_until", {})[f["camera"]] = (f["shot"], f["frame"] + f["frames"])
    elif kind == "disconnect":
        cam.faults.disconnect_at_byte = f["at_byte"]
    elif kind == "unplug":
        sim.unplug(f["camera"])
        if f.get("replug_s") is not None:
            t = threading.Timer(f["replug_s"], sim.replug, args=(f["camera"],))
            t.daemon = True
            t.start()
    elif kind == "card_full":
        cam.faults.store_full = True
    elif kind == "box_mute":
        if sim.box is None:
            return
        sim.box.mute = True
        if f.get("unmute_s") is not None:
            t = threading.Timer(f["unmute_s"], setattr, args=(sim.box, "mute", False))
            t.daemon = True
            t.start()
    # the campaign's log reads these lines (stderr, never the session)
    print(f"sim: fault {kind} on {f['camera']} at {f['shot']}/{f['frame']}", file=sys.stderr, flush=True)


def arm(sim: SimulatedRig, faults: list[dict[str, Any]]) -> None:
    """Make ``sim.hooks.before_frame`` apply each fault at its (shot, frame), once."""
    pending = list(faults)
    state: dict[str, Any] = {}
    orig = sim.hooks.before_frame

    def before_frame(shot: int, frame: int, requested: dict[str, dict[str, Any]]) -> None:
        orig(shot, frame, requested)
        for cid, (s, until) in list(state.get("slow_until", {}).items()):
            if (shot, frame) >= (s, until):
                sim.cameras[cid].faults.slow_response_s = 0.0
                del state["slow_until"][cid]
        for f in [f for f in pending if (f["shot"], f["frame"]) == (shot, frame)]:
            pending.remove(f)
            _apply(sim, f, state)

    sim.hooks.before_frame = before_frame  # type: ignore[method-assign]
