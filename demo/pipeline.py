"""The demo's pipeline: the whole method on the virtual rig, and a report a person wants to read.

1. **capture** — ``unlight capture run --rig rigs/virtual.toml --simulate``: the virtual
   structure camera over USB PTP (a pyusb backend), the probe camera over PTP/IP on loopback,
   both fired by the virtual serial shutter box on a pty, bracketed and journaled. The
   virtual world's schedule photographs 3 structure viewpoints under 2 sunny lightings and
   an overcast one.
2. **calibrate** — ``unlight calibrate session``: every bracket → HDR, every probe → sky
   env + sun.
3. **scene** — the camera poses: the virtual rig knows them (the session's shot records),
   written as a poses folder in the world frame (:func:`true_poses`); ``unlight scene build``
   matches them to the session's photos, undistorts the HDRs, orients the lighting and writes
   ``scene/scene.json`` — the command a field team runs on its own poses (docs/field-guide.md);
4. **solve** — ``unlight solve`` recovers the albedo; ``unlight relight`` renders it under a
   sunset.
   With ``--poses sfm`` (:func:`_sfm_run`, :mod:`demo.sfm`) the scene is built and solved a
   second time into ``DIR/sfm/``, with poses from ``unlight scene poses`` (pycolmap on a ring
   of virtual photos and the structure photos) aligned by ``scene build --gcp --icp`` (the
   targets of ``unlight sim gcp``); both albedo errors and the SfM pose errors are reported.
5. **report** — ``DIR/report.html``: photos, recovered skies with the sun marked, the
   diffuse sphere observed vs predicted, the albedo recovered vs truth and its error map, the
   convergence plot, the relit building, accuracies and timings — checked against the
   virtual world's ground truth.

Each stage runs as the command a user would type (a subprocess of this Python), so the demo
exercises exactly the command line; the ground truth comes from :class:`sim.world.VirtualWorld`
built with the same seed and quality (its renders are cached on disk, never made twice).

Public objects: :func:`run_demo`, :func:`true_poses`, :data:`POSES`, :data:`PROFILES`, :data:`RIG`.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from rigs.errors import DemoError

RIG = Path(__file__).resolve().parents[1] / "rigs" / "virtual.toml"

#: ``scene build --texel-density`` for the demo's scenes (docs/scene.md "Texel size per chart")
SCENE_TEXEL_DENSITY = "mesh"

# quick: everything small (the CI end-to-end test); default: the full demo (< 15 min, 2 cores);
# ``relight``: the lighting preset the recovered albedo is relit under; ``demosaic``: calibrate's
# demosaicing method — menon-log, because the virtual sensor has no optical low-pass filter and its
# texture aliases near Nyquist, where menon-log removes ≈ 40 % of the albedo's demosaicing error
# (docs/hdr.md "Demosaicing"); calibrate's own default stays hue (real cameras with an OLPF).
# mlri-log takes a further 0.3 points off the full demo's albedo median (3.57 → 3.24 % with 8
# iterations) but costs the held-out ColorChecker 1.66 → 2.23 ΔE2000 (quick 7.1 → 13.0: its
# residual interpolation smears saturated patches a few pixels wide), so the demo stays on menon-log.
# ``iterations``: the full demo's solve is still converging at 4 (stage a 2.41 / 9.90 % median / p90
# at 4, 2.02 / 8.34 % at 8, where the stop rule ends it with 3 iterates averaged; stage d 3.57 / 11.66 →
# 3.45 / 10.77 %; ≈ +100 s of solve on an idle machine); the quick demo keeps 4 (6 did not help its
# stage d: docs/solve.md "Convergence")
PROFILES: dict[str, dict[str, Any]] = {
    "quick": {"quality": "quick", "iterations": 4, "spp": 16, "relight_spp": 64, "texture_scale": 0.25,
              "relight": "sunset", "low_evidence_prior": 1.0, "demosaic": "menon-log"},
    "default": {"quality": "default", "iterations": 8, "spp": 16, "relight_spp": 64, "texture_scale": 0.5,
                "relight": "sunset", "low_evidence_prior": 1.0, "demosaic": "menon-log"},
}


#: where the demo's poses come from → the function writing the poses folder (frame "world"
#: or aligned by scene build's --gcp); ``sfm`` (pycolmap on the virtual photos, aligned by
#: sim.gcp's targets) plugs in here
POSES: dict[str, Any] = {}
#: refine the SfM run's GCP alignment by ICP of the sparse points onto the mesh
SFM_ICP = True


def true_poses(session: Path, out: Path, world, **_: Any) -> dict[str, Any]:
    """The virtual rig's known structure poses (the session's shot records) as a poses folder.

    Returns ``{"poses": out, "gcp": None}`` (``scene build`` arguments: these poses are in
    the world frame, nothing to align).

    Raises
    ------
    DemoError
        A shot without a known structure camera.
    """
    from rigs.session import load_session
    from scene.poses import write_poses

    state = load_session(session)
    cams = {}
    for s in range(world.n_shots):
        cam = (state.shots.get(s, {}).get("cameras") or {}).get("structure")
        if cam is None:
            raise DemoError(f"demo: the session has no known structure camera for shot {s}")
        cams[f"{s:04d}"] = cam
    if out.exists():
        shutil.rmtree(out)
    write_poses(out, cams, report={"frame": "world", "source": "the virtual rig's known poses "
                                   "(session shot records)"})
    return {"poses": out, "gcp": None}


POSES["true"] = true_poses


def sfm_poses(session: Path, out: Path, world, **kw: Any) -> dict[str, Any]:
    """pycolmap on the virtual photos (:func:`demo.sfm.sfm_poses`): ``{"poses", "gcp", …}``."""
    from demo.sfm import sfm_poses as run

    return run(session, out, world, **kw)


POSES["sfm"] = sfm_poses


# --------------------------------------------------------------------------------------
# running the stages
# --------------------------------------------------------------------------------------


class _Stages:
    """Runs each stage as a subprocess ``unlight …``, logging it and timing it."""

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
             browser_check: bool = True, budget: bool = False, poses: str = "true") -> dict[str, Any]:
    """Run the whole pipeline into ``out``; returns the summary written to ``out/demo.json``.

    Parameters
    ----------
    out : Path
        The output folder (session, calibrated, scene, solve, relight, report.html, demo.json).
    quick : bool
        The ``quick`` profile (small images, few samples) instead of ``default``.
    seed : int
        The virtual world's seed.
    keep : bool
        Reuse a complete ``out/session`` instead of capturing again.
    browser_check : bool
        Load the report in headless Chromium at the end (:func:`demo.html.check_in_browser`).
    budget : bool
        Also solve the error budget's stages (:func:`demo.budget.run_budget`).
    poses : str
        ``"true"`` (the rig's known poses) or ``"sfm"``: also solve with poses from pycolmap
        on the virtual photos, aligned by GCPs (:func:`_sfm_run`), and report both albedo
        errors and the SfM run's pose errors (``metrics["sfm"]``).

    Returns
    -------
    dict
        ``ok`` (every target met), ``pipeline_ok``, ``targets_met``, ``report``, ``metrics``,
        ``timings``, ``commands``, ``browser_check``,
        ``profile``, ``seed``, ``shots``.

    Raises
    ------
    DemoError
        The renderer is not installed, or a stage failed (the stage and its log are named).
    """
    from rich.console import Console

    from rigs.atomic import atomic_write_json
    from rigs.jsonio import to_jsonable
    from rigs.model import load_rig
    from sim.render import renderer_missing
    from sim.world import VirtualWorld

    if poses not in POSES:
        raise DemoError(f"demo: --poses must be one of {', '.join(POSES)}, got {poses!r}")
    missing = renderer_missing()
    if missing:
        verb = "are" if " and " in missing else "is"
        raise DemoError(f"demo: the virtual world's renderer needs {missing}, which {verb} not "
                        "installed (pip install 'unlight[all]')")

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
    st.run("calibrate", ["calibrate", "session", str(session), "-o", str(calibrated),
                         *(["--demosaic", profile["demosaic"]] if profile.get("demosaic") else [])])
    # 3. scene.json from the calibrated session and the known poses, then solve --------------
    with st.timed("ground truth"):
        truth = world.write_ground_truth(out / "truth")
    known = POSES["true"](session, out / "poses", world)
    tw = max(8, int(round(world.albedo.shape[1] * profile["texture_scale"])))
    th = max(8, int(round(world.albedo.shape[0] * profile["texture_scale"])))
    if tw != th:
        raise DemoError(f"demo: the ground-truth albedo is not square ({tw}x{th} at the profile's scale)")
    st.run("scene", ["scene", "build", str(session), "--calibrated", str(calibrated), "--mesh", str(truth["mesh"]),
                     "--poses", str(known["poses"]),
                     *(["--gcp", str(known["gcp"])] if known.get("gcp") else []),
                     "--texture", str(tw), "--texel-density", SCENE_TEXEL_DENSITY, "-o", str(out / "scene")])
    scene_path = out / "scene" / "scene.json"
    scene_info = _scene_info(out / "scene", calibrated)
    solve_dir = out / "solve"
    st.run("solve", ["solve", str(scene_path), "-o", str(solve_dir), "--iterations",
                     str(profile["iterations"]), "--spp", str(profile["spp"]),
                     "--low-evidence-prior", str(profile["low_evidence_prior"])])  # noisy photos: docs/solve.md
    budget_res = None
    if budget:
        from demo.budget import run_budget

        budget_res = run_budget(out, world, scene_path, solve_dir, st, profile)
    sfm_run = None
    if poses == "sfm":
        sfm_run = _sfm_run(out, world, session, calibrated, Path(truth["mesh"]), tw, st, profile)
    # 4. relight under a sunset: the recovered albedo, and (for comparison) the truth -------
    relight_dir = out / "relight"
    relight_dir.mkdir(exist_ok=True)
    sunset = world.lighting_named(profile["relight"])
    sunset_files = sunset.save(out / "truth" / "lighting" / profile["relight"])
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
        from demo.accuracy import measure
        from demo.report import print_summary, write_report

        metrics = measure(out, world, session, calibrated, solve_dir, relight_dir, scene_info, profile)
        metrics["budget"] = budget_res
        if sfm_run is not None:
            metrics["sfm"] = _sfm_metrics(out, world, sfm_run, scene_info, metrics)
        st.timings["total"] = time.perf_counter() - t_start
        report_path = write_report(out, world, metrics, st.timings, st.commands, profile, quick=quick)
    check = None
    if browser_check:
        from demo.html import ReportError, check_in_browser

        try:
            check = check_in_browser(report_path)
        except ReportError as exc:
            check = {"loaded": False, "error": str(exc)}
    browser_ok = check is None or bool(check.get("loaded") and not check.get("broken") and not check.get("errors"))
    summary = {"ok": bool(metrics.get("ok")), "pipeline_ok": browser_ok, "targets_met": metrics.get("targets_met"),
               "report": str(report_path), "metrics": metrics, "timings": st.timings,
               "commands": [c for _, c in st.commands], "browser_check": check,
               "profile": profile, "seed": seed, "shots": n_shots, "poses": poses}
    atomic_write_json(out / "demo.json", to_jsonable(_without_arrays(summary)))
    print_summary(con, metrics, st.timings, report_path, check)
    return summary


def _sfm_run(out: Path, world, session: Path, calibrated: Path, mesh: Path, tw: int, st: _Stages,
             profile: dict[str, Any]) -> dict[str, Any]:
    """The second run: poses from pycolmap (``out/sfm``), ``scene build --gcp``, ``solve``."""
    from rigs.jsonio import read_json

    d = out / "sfm"
    if d.exists():
        shutil.rmtree(d)
    p = POSES["sfm"](session, d, world, stages=st, calibrated=calibrated)
    # a repacked atlas (SCENE_TEXEL_DENSITY): the SfM run solves on the true-pose scene's mesh, so
    # both runs share the texels their errors are counted on
    sfm_mesh = mesh if SCENE_TEXEL_DENSITY == "mesh" else out / "scene" / "mesh.ply"
    st.run("sfm scene", ["scene", "build", str(session), "--calibrated", str(calibrated), "--mesh", str(sfm_mesh),
                         "--poses", str(p["poses"]), "--gcp", str(p["gcp"]), *(["--icp"] if SFM_ICP else []),
                         "--texture", str(tw), "-o", str(d / "scene")])
    st.run("sfm solve", ["solve", str(d / "scene" / "scene.json"), "-o", str(d / "solve"), "--iterations",
                         str(profile["iterations"]), "--spp", str(profile["spp"])])
    p["build"] = read_json(d / "scene" / "build.json", error=DemoError, what="SfM scene build report")
    return p


def _sfm_metrics(out: Path, world, run: dict[str, Any], scene_info: dict[str, Any],
                 metrics: dict[str, Any]) -> dict[str, Any]:
    """The SfM run's albedo error (coverage out of the texels the true-pose photos see, so both
    runs share a denominator) beside the true-pose run's, and its pose errors."""
    from demo.accuracy import albedo_error
    from demo.sfm import sfm_pose_report

    a = albedo_error(world, out / "sfm" / "solve", out)
    keys = ("median", "p90", "coverage", "median_firm", "p90_firm", "seen_texels")
    t = metrics.get("albedo") or {}
    return {"albedo": {k: a.get(k) for k in keys}, "albedo_true_poses": {k: t.get(k) for k in keys},
            "n_photos": int(run["build"].get("n_photos", 0)), "n_photos_true": int(scene_info["photos"]),
            "poses": sfm_pose_report(run, run["build"])}


def _scene_info(scene_dir: Path, calibrated: Path) -> dict[str, Any]:
    """What the report needs of the built scene: ``{"texture": (w, h), "photos": n,
    "calibration": calibration.json, "build": build.json}``."""
    from rigs.jsonio import read_json

    build = read_json(scene_dir / "build.json", error=DemoError, what="scene build report")
    cal = read_json(calibrated / "calibration.json", error=DemoError, what="calibration report")
    return {"texture": tuple(build["texture"]), "photos": int(build["n_photos"]), "calibration": cal,
            "build": build}


def _without_arrays(x: Any) -> Any:
    """``x`` without the ``_arrays`` entries (the report's images, not demo.json's numbers)."""
    if isinstance(x, dict):
        return {k: _without_arrays(v) for k, v in x.items() if k != "_arrays"}
    if isinstance(x, (list, tuple)):
        return [_without_arrays(v) for v in x]
    return x
