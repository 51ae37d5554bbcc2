"""``unlight demo``: the whole method on the virtual rig, and a report a person wants to read.

1. **capture** — ``unlight capture run --rig rigs/virtual.toml --simulate``: the virtual
   structure camera over USB PTP (a pyusb backend), the probe camera over PTP/IP on loopback,
   both fired by the virtual serial shutter box on a pty, bracketed and journaled. The
   virtual world's schedule photographs 3 structure viewpoints under 2 sunny lightings and
   an overcast one.
2. **calibrate** — ``unlight calibrate session``: every bracket → HDR, every probe → sky
   env + sun.
3. **solve** — the camera poses are known from the virtual rig (the session's shot records);
   ``unlight solve`` recovers the albedo; ``unlight relight`` renders it under a sunset.
4. **report** — ``DIR/report.html``: photos, recovered skies with the sun marked, the
   diffuse sphere observed vs predicted, the albedo recovered vs truth and its error map, the
   convergence plot, the relit building, accuracies and timings — checked against the
   virtual world's ground truth.

Each stage runs as the command a user would type (a subprocess of this Python), so the demo
exercises exactly the command line; the ground truth comes from :class:`sim.world.VirtualWorld`
built with the same seed and quality (its renders are cached on disk, never made twice).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from rigs.errors import UnlightError

RIG = Path(__file__).resolve().parents[1] / "rigs" / "virtual.toml"


class DemoError(UnlightError):
    """A stage of the demo failed (the stage and its exit status are named)."""


# quick: everything small (the CI end-to-end test); default: the full demo (< 15 min, 2 cores)
PROFILES: dict[str, dict[str, Any]] = {
    "quick": {"quality": "quick", "iterations": 4, "spp": 16, "relight_spp": 64, "texture_scale": 0.25},
    "default": {"quality": "default", "iterations": 4, "spp": 16, "relight_spp": 64, "texture_scale": 0.5},
}
RELIGHT = "sunset"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the whole pipeline on the virtual rig → DIR/report.html",
                       description="Run the whole method on the built-in virtual rig: a simulated "
                       "field session, HDR and lighting calibration, the albedo solve and a "
                       "relighting; write DIR/report.html with accuracies against the ground truth.")
    p.add_argument("--out", default="demo-out", metavar="DIR", help="output folder (default demo-out)")
    p.add_argument("--quick", action="store_true", help="small images and few samples (a few minutes)")
    p.add_argument("--seed", type=int, default=0, help="the virtual world's seed (default 0)")
    p.add_argument("--keep", action="store_true", help="keep an existing DIR/session instead of starting over")
    p.add_argument("--no-browser-check", action="store_true",
                   help="do not load the report in headless Chromium at the end")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    summary = run_demo(Path(args.out), quick=args.quick, seed=args.seed, keep=args.keep,
                       browser_check=not args.no_browser_check)
    return 0 if summary["ok"] else 1


# --------------------------------------------------------------------------------------
# running the stages
# --------------------------------------------------------------------------------------


class _Stages:
    def __init__(self, out: Path, console):
        self.out = out
        self.con = console
        self.timings: dict[str, float] = {}
        self.commands: list[tuple[str, str]] = []
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)

    def run(self, stage: str, argv: list[str], *, show: bool = True) -> None:
        cmd = [sys.executable, "-m", "unlight_cli", *argv]
        shown = "unlight " + " ".join(_quote(a) for a in argv)
        self.commands.append((stage, shown))
        self.con.rule(f"[bold]{stage}[/bold]")
        self.con.print(f"$ {shown}", style="dim", highlight=False)
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        t0 = time.perf_counter()
        log = self.logs / f"{stage}.log"
        with open(log, "w", encoding="utf-8") as fh:
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                    env=env, cwd=Path(__file__).resolve().parents[1], bufsize=1)
            assert proc.stdout is not None
            for line in proc.stdout:
                fh.write(line)
                if show:
                    sys.stdout.write(line)
                    sys.stdout.flush()
            code = proc.wait()
        self.timings[stage] = self.timings.get(stage, 0.0) + time.perf_counter() - t0
        if code != 0:
            tail = log.read_text(encoding="utf-8", errors="replace").strip().splitlines()[-1:] or [""]
            raise DemoError(f"demo: stage '{stage}' failed (exit {code}): {tail[0]} (log: {log})")

    def timed(self, stage: str):
        stages = self

        class _T:
            def __enter__(self):
                self.t0 = time.perf_counter()
                stages.con.rule(f"[bold]{stage}[/bold]")

            def __exit__(self, *exc):
                stages.timings[stage] = stages.timings.get(stage, 0.0) + time.perf_counter() - self.t0

        return _T()


def _quote(a: str) -> str:
    return a if all(c.isalnum() or c in "-_./:=" for c in a) else json.dumps(a)


def run_demo(out: Path, *, quick: bool = False, seed: int = 0, keep: bool = False,
             browser_check: bool = True) -> dict[str, Any]:
    """Run the whole pipeline into ``out``; returns the summary written to ``out/demo.json``."""
    from rich.console import Console

    from rigs.atomic import atomic_write_json
    from rigs.model import load_rig
    from sim.world import VirtualWorld

    con = Console()
    profile = PROFILES["quick" if quick else "default"]
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    st = _Stages(out, con)
    t_start = time.perf_counter()
    rig = load_rig(RIG)
    world = VirtualWorld(profile["quality"], rig=rig, seed=seed)
    n_shots = world.n_shots

    # 1. capture ---------------------------------------------------------------------------
    session = out / "session"
    if session.exists() and not keep:
        shutil.rmtree(session)
    if not (keep and (session / "journal.jsonl").exists()):
        st.run("capture", ["capture", "run", "--rig", str(RIG), "--simulate", "--out", str(session),
                           "--plan", "sunny", "--shots", str(n_shots), "--seed", str(seed),
                           "--quality", profile["quality"], "--quiet"])
    # 2. calibrate -------------------------------------------------------------------------
    calibrated = out / "calibrated"
    if calibrated.exists():
        shutil.rmtree(calibrated)
    st.run("calibrate", ["calibrate", "session", str(session), "-o", str(calibrated)])
    # 3. scene.json from the calibrated session and the known poses, then solve --------------
    with st.timed("ground truth"):
        truth = world.write_ground_truth(out / "truth")
    scene_path, scene_info = _write_scene(out, session, calibrated, world, profile)
    solve_dir = out / "solve"
    st.run("solve", ["solve", str(scene_path), "-o", str(solve_dir), "--iterations",
                     str(profile["iterations"]), "--spp", str(profile["spp"])])
    # 4. relight under a sunset: the recovered albedo, and (for comparison) the truth -------
    relight_dir = out / "relight"
    relight_dir.mkdir(exist_ok=True)
    sunset = world.lighting_named(RELIGHT)
    sunset_files = sunset.save(out / "truth" / "lighting" / RELIGHT)
    view_cam = world.camera("structure", 0)
    cam_path = relight_dir / "camera.json"
    atomic_write_json(cam_path, view_cam.to_dict())
    env_p, sun_p = Path(sunset_files["env"]), sunset_files["sun"]

    def relight_args(albedo: Path, image: Path) -> list[str]:
        return ["relight", str(scene_path), "--albedo", str(albedo), "--env", str(env_p),
                *(["--sun", str(sun_p)] if sun_p else []), "--camera", str(cam_path),
                "-o", str(image), "--spp", str(profile["relight_spp"])]

    st.run("relight", relight_args(solve_dir / "albedo.exr", relight_dir / "sunset.exr"))
    st.run("relight (truth)", relight_args(Path(truth["albedo"]), relight_dir / "sunset_truth.exr"))

    # 5. measure against the ground truth and write the report -----------------------------
    with st.timed("report"):
        from sim import demo_report

        metrics = demo_report.measure(out, world, session, calibrated, solve_dir, relight_dir,
                                      scene_info, profile)
        st.timings["total"] = time.perf_counter() - t_start
        report_path = demo_report.write_report(out, world, metrics, st.timings, st.commands, profile,
                                               quick=quick)
    check = None
    if browser_check:
        from sim.report import ReportError, check_in_browser

        try:
            check = check_in_browser(report_path)
        except ReportError as exc:
            check = {"loaded": False, "error": str(exc)}
    summary = {"ok": bool(metrics.get("ok", True)) and (check is None or (check.get("loaded") and not check.get("broken") and not check.get("errors"))),
               "report": str(report_path), "metrics": metrics, "timings": st.timings,
               "commands": [c for _, c in st.commands], "browser_check": check,
               "profile": profile, "seed": seed, "shots": n_shots}
    atomic_write_json(out / "demo.json", _jsonable(summary))
    demo_report.print_summary(con, metrics, st.timings, report_path, check)
    return summary


def _write_scene(out: Path, session: Path, calibrated: Path, world, profile) -> tuple[Path, dict]:
    """scene.json: the structure HDRs, their known cameras, their recovered lighting."""
    from rigs.atomic import atomic_write_json
    from rigs.session import load_session

    state = load_session(session)
    cal = json.loads((calibrated / "calibration.json").read_text())
    scene_dir = out / "scene"
    (scene_dir / "cameras").mkdir(parents=True, exist_ok=True)
    photos = []
    for s in range(world.n_shots):
        hdr = calibrated / "hdr" / "structure" / f"{s:04d}.exr"
        if not hdr.exists():
            raise DemoError(f"demo: calibrate produced no {hdr}")
        cam = (state.shots.get(s, {}).get("cameras") or {}).get("structure")
        if cam is None:
            raise DemoError(f"demo: the session has no known structure camera for shot {s}")
        cpath = scene_dir / "cameras" / f"{s:04d}.json"
        atomic_write_json(cpath, cam)
        light = calibrated / "lighting" / f"{s:04d}"
        env = light / "env.exr"
        sun = light / "sun.json"
        if not env.exists():
            raise DemoError(f"demo: calibrate recovered no sky for shot {s} ({env})")
        sun_rel = None
        if sun.exists():
            doc = json.loads(sun.read_text())
            if max(doc.get("irradiance", [0])) > 0:
                sun_rel = os.path.relpath(sun, scene_dir)
        photos.append({"image": os.path.relpath(hdr, scene_dir), "mask": None,
                       "camera": os.path.relpath(cpath, scene_dir),
                       "lighting": {"env": os.path.relpath(env, scene_dir), "sun": sun_rel}})
    tw = max(8, int(round(world.albedo.shape[1] * profile["texture_scale"])))
    th = max(8, int(round(world.albedo.shape[0] * profile["texture_scale"])))
    scene = {"mesh": os.path.relpath(out / "truth" / "mesh.ply", scene_dir),
             "texture": {"width": tw, "height": th}, "bsdf": {"type": "diffuse"}, "photos": photos}
    path = scene_dir / "scene.json"
    atomic_write_json(path, scene)
    return path, {"texture": (tw, th), "photos": len(photos), "calibration": cal}


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, Path):
        return str(x)
    return x
