"""``unlight capture run`` and ``unlight capture resume``: bracketed, synchronized sessions.

``run --simulate`` wires the rig to virtual cameras and a virtual shutter box (sim/rig.py);
that import happens only inside the ``--simulate`` branch: nothing in capture but this wiring
imports sim (tests/test_import_graph.py checks it).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(s):
    p = s.add_parser(
        "run", help="run a capture session from a rig",
        description="Capture a session: for each shot and bracket frame set every camera's "
        "exposure, fire them together (shutter box or PTP), download, verify and journal every "
        "frame to S/raw/<camera>/<shot>_<frame>.<ext>. Interrupted? `unlight capture resume S`.")
    p.add_argument("--rig", required=True, help="rig file (TOML), e.g. rigs/parthenon.toml")
    p.add_argument("-o", "--out", required=True, metavar="S", help="session directory to create")
    p.add_argument("--plan", default=None, help="bracket plan name (default: the rig's first)")
    p.add_argument("--shots", type=int, default=1, help="number of shots (default 1)")
    p.add_argument("--simulate", action="store_true",
                   help="run the rig on virtual cameras and a virtual shutter box")
    p.add_argument("--seed", type=int, default=0, help="--simulate: the virtual world's seed")
    p.add_argument("--quick", action="store_true",
                   help="--simulate: the virtual world's small 'quick' images (demos)")
    p.add_argument("--quality", choices=("test", "quick", "default", "reference"), default=None,
                   help="--simulate: the virtual world's quality preset (default: 'default', "
                   "or 'quick' with --quick; 'test' is tiny, for tests)")
    p.add_argument("--sim-faults", metavar="PLAN.json", default=None,
                   help="--simulate: a fault plan — which virtual-device fault (busy, slow, "
                   "disconnect, unplug, card_full, box_mute) strikes at which frame "
                   "(sim/fault_plan.py; the fault campaign, docs/reliability.md)")
    _common(p)
    p.set_defaults(func=cmd_run)

    r = s.add_parser(
        "resume", help="resume an interrupted session",
        description="Continue a session from its journal after a crash, kill, disconnect or "
        "full card: saved frames are kept, frames still on a camera are downloaded, the rest "
        "are shot again (marked as reshoots).")
    r.add_argument("session", metavar="S", help="the session directory")
    _common(r)
    r.set_defaults(func=cmd_resume)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="no live display; print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no live display")
    p.add_argument("--hold-ms", type=int, default=100, help="shutter-box contact hold (ms)")
    p.add_argument("--object-timeout", type=float, default=20.0, metavar="S",
                   help="seconds to wait for a camera's new object after a release")
    p.add_argument("--reconnect-timeout", type=float, default=300.0, metavar="S",
                   help="seconds to wait for a camera or box that went away (default 300)")
    p.add_argument("--max-object-mb", type=float, default=2048.0, metavar="MB",
                   help="refuse camera objects larger than this (default 2048; a RAW is tens of MB)")
    p.add_argument("--min-free-mb", type=float, default=64.0, metavar="MB",
                   help="free disk space to keep beyond each download (default 64)")
    p.add_argument("--no-prompt", action="store_true",
                   help="do not stop to ask for ND filter changes (filters handled otherwise); "
                   "also the default when stdin is not a terminal")


def megabytes(name: str, value: float, *, positive: bool) -> int:
    """An ``--…-mb`` option's value in bytes (UsageError unless finite and > 0, or ≥ 0)."""
    import math

    from rigs.errors import UsageError

    if not math.isfinite(value) or value < 0 or (positive and value == 0):
        raise UsageError(f"--{name}: must be a finite number {'>' if positive else '>='} 0, got {value}")
    return int(value * (1 << 20))


def _options(args):
    from capture.options import RunOptions

    return RunOptions(hold_ms=args.hold_ms, object_timeout_s=args.object_timeout,
                      reconnect_timeout_s=args.reconnect_timeout,
                      max_object_bytes=megabytes("max-object-mb", args.max_object_mb, positive=True),
                      min_free_bytes=megabytes("min-free-mb", args.min_free_mb, positive=False))


def _display(args):
    from capture.display import Display, QuietDisplay

    return QuietDisplay() if (args.json or args.quiet) else Display()


def _real_wiring(rig):
    """Connect to the rig's real devices: PTP cameras by URL, the shutter box by port."""
    from capture.camera import PtpCamera
    from capture.shutterbox import ShutterBox

    def connect(spec):
        if spec.connection == "virtual":
            from rigs.errors import RigError
            raise RigError(f"camera {spec.id} is virtual: run with --simulate")
        return PtpCamera.open(spec.url)

    open_box = None
    if rig.shutterbox is not None:
        sb = rig.shutterbox

        def open_box():
            return ShutterBox.open(sb.port, baud=sb.baud)
    return connect, open_box


def _sim_quality(args) -> str:
    import os

    return args.quality or os.environ.get("UNLIGHT_SIM_QUALITY") or ("quick" if args.quick else "default")


def _execute(args, rig, rig_toml, plan, shots, header, *, simulate, seed, quality, session_dir, faults=None):
    from capture.options import FieldHooks
    from capture.runner import SessionRunner

    sim = None
    display = _display(args)
    if simulate:
        from sim.rig import SimulatedRig  # the only place capture reaches into sim

        sim = SimulatedRig(rig, plan=plan, seed=seed, quality=quality, shots=shots)
        if faults:
            from sim.fault_plan import arm

            arm(sim, faults)
        connect, open_box, hooks = sim.connect, sim.open_box, sim.hooks
    else:
        connect, open_box = _real_wiring(rig)
        ask = None if (args.no_prompt or not sys.stdin.isatty()) else display.prompt
        hooks = FieldHooks(ask)
    runner = SessionRunner(session_dir, rig, rig_toml=rig_toml, plan=plan, shots=shots,
                           connect=connect, open_box=open_box, hooks=hooks,
                           display=display, options=_options(args), header_extra=header)
    try:
        summary = None
        try:
            summary = runner.run()
        finally:
            if sim is not None:
                sim.close()
    except BaseException:
        if args.json and runner.state is not None:
            print(json.dumps({"complete": False, **runner.summary().to_dict()}), flush=True)
        raise
    if args.json:
        print(json.dumps(summary.to_dict()), flush=True)
    elif hasattr(display, "summary"):
        display.summary(summary)
    return 0 if summary.complete else 1


def cmd_run(args: argparse.Namespace) -> int:
    from rigs.errors import SessionError
    from rigs.model import load_rig

    rig = load_rig(args.rig)
    rig_toml = Path(args.rig).read_text(encoding="utf-8")
    plan = args.plan or (rig.plan_names[0] if rig.plan_names else None)
    rig.plan(plan)  # a bad plan name fails here with the list of plans
    from rigs.session import read_journal

    out = Path(args.out)
    if (out / "journal.jsonl").exists() and read_journal(out / "journal.jsonl")[0]:
        raise SessionError(f"{out}: already holds a session; continue it with "
                           f"`unlight capture resume {out}` or choose another --out")
    if args.shots < 1:
        raise SessionError(f"--shots: expected at least 1, got {args.shots}")
    if not args.simulate and any(c.connection == "virtual" for c in rig.cameras):
        raise SessionError(f"{args.rig}: the rig has virtual cameras: add --simulate")
    header = {"simulate": bool(args.simulate), "quick": bool(args.quick),
              "rig_dir": str(Path(args.rig).resolve().parent)}
    faults = None
    if args.sim_faults is not None:
        if not args.simulate:
            from rigs.errors import UsageError

            raise UsageError("--sim-faults: only with --simulate (it arms the virtual devices' faults)")
        from sim.fault_plan import load_fault_plan  # checked before the session folder exists

        faults = load_fault_plan(args.sim_faults, {c.id for c in rig.cameras})
    if args.simulate:
        header["seed"] = args.seed
        header["quality"] = _sim_quality(args)
    return _execute(args, rig, rig_toml, plan, args.shots, header, simulate=args.simulate,
                    seed=args.seed, quality=header.get("quality"), session_dir=out, faults=faults)


def cmd_resume(args: argparse.Namespace) -> int:
    from capture.resume import prepare_resume

    info = prepare_resume(args.session)
    h = info.header
    if info.partials_removed and not args.json:
        print(f"removed {len(info.partials_removed)} unfinished download(s)", file=sys.stderr)
    return _execute(args, info.rig, info.rig_toml, info.plan, info.shots, {},
                    simulate=info.simulate, seed=int(h.get("seed") or 0),
                    quality=h.get("quality") or ("quick" if h.get("quick") else "default"),
                    session_dir=Path(args.session))
