"""``unlight calibrate session``: every shot of a capture session → HDR images + lighting.

Reads the session through :func:`rigs.session.load_session` (the journal is the source of
truth) and, for every shot and camera, merges the frames that reached ``saved`` into
``DIR/hdr/<camera>/<shot:04d>.exr`` (DIR defaults to ``S/calibrated``). Per frame:

- the file is ``S/<frame.file>`` (a path we chose at capture time, never a camera name);
- exposure time, f-number and ISO come from the file's EXIF; when the file has none, from
  the frame's ``reported`` exposure, else its ``requested`` one (the source is recorded);
- the ND transmittance is ``10^-nd`` with ``nd`` from the frame's ``requested`` record, else
  from the rig snapshot's bracket plan; the camera gain from the rig snapshot.

Before decoding, each frame's file must have the journal's size and sha256, and its EXIF
exposure time must agree with the journal's (within :data:`EXPOSURE_MISMATCH`); a frame that
fails, and a RAW that cannot be decoded (corrupt, truncated, unsupported, implausible
exposure), is reported and left out of its bracket; the rest of the bracket and every other
bracket are still processed. Then, for every shot, the probe camera's HDR goes through the
lighting recovery (:func:`calibrate.lighting.recover_lighting`) into ``DIR/lighting/<shot:04d>/``.
``DIR/calibration.json`` summarises everything: per-shot files, exposure ratios, clipped
fractions, failures, warnings (exposures the ratio check could not verify). Nothing is
written outside DIR: camera ids are checked by :func:`rigs.session.check_camera_id` and each
output path must resolve inside DIR.

The rig is the session header's snapshot, read back with :meth:`rigs.model.Rig.from_dict`
(an invalid snapshot stops the run with one line); the probe board and site come from it.
The probe camera (camera JSON, docs/conventions.md "Cameras"): the shot journal record's
``"cameras": {camera_id: camera JSON}`` when present (the virtual rig records known poses
there), else the rig camera's ``intrinsics`` file (relative to the rig file); an intrinsics
file that cannot be read is reported in the summary (the HDR is then merged without
undistortion, and that shot's lighting is skipped with the reason).

Brackets are independent tasks (:func:`_bracket_task`: verify, decode, merge, write one EXR):
one after the other in this process by default, or spread over a Dask cluster
(``workers=N``: a LocalCluster of N processes; ``scheduler="tcp://HOST:8786"``: a running one;
:mod:`calibrate.cluster`); calibration.json is assembled here in bracket order either way.

Public objects
--------------
- :func:`calibrate_session` → summary dict (also written as calibration.json)
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import os
import time
from pathlib import Path
from typing import Any, Callable

from calibrate.exr import read_exr
from calibrate.hdr import hdr_from_files
from calibrate.lighting import LightingResult, recover_lighting
from calibrate.raw import RawError, read_exif
from rigs.atomic import atomic_write_json
from rigs.camera import camera_from_dict
from rigs.errors import SessionError, UnlightError
from rigs.exposure import parse_exposure
from rigs.jsonio import read_json, to_jsonable
from rigs.model import CameraSpec, Rig
from rigs.session import FrameState, SessionState, check_camera_id, load_session


def _rig_camera(rig: Rig | None, camera_id: str) -> CameraSpec | None:
    return next((c for c in rig.cameras if c.id == camera_id), None) if rig else None


def _plan_nd(rig: Rig | None, plan: str | None, camera_id: str, frame: int) -> float | None:
    """The rig plan's ND for ``frame`` of ``camera_id`` (None when the rig has no bracket)."""
    if rig is None or not rig.plan_names:
        return None
    b = rig.plan(plan).get(camera_id)
    return b.nd[frame] if b is not None and frame < b.frames else None


def _camera_json(state: SessionState, rig: Rig | None, shot: int, camera_id: str) -> dict | None:
    cams = (state.shots.get(shot) or {}).get("cameras") or {}
    if camera_id in cams:
        return cams[camera_id]
    spec = _rig_camera(rig, camera_id)
    if rig is not None and spec is not None and spec.intrinsics:
        p = Path(spec.intrinsics)
        if not p.is_absolute() and not rig.source.startswith("<"):
            p = Path(rig.source).parent / p
        doc = read_json(p, error=SessionError, what=f"camera JSON of camera {camera_id!r}")
        if not isinstance(doc, dict):
            raise SessionError(f"{p}: camera JSON of camera {camera_id!r}: expected an object")
        return doc
    return None


# EXIF and the journal may round differently (1/3 vs 0.3 s, 1/320 vs 1/300); a frame whose
# file says more than one stop away from what the camera reported (else what was requested)
# is not the frame the journal describes, or its EXIF is wrong: it is left out
EXPOSURE_MISMATCH = 2.0


def _verify_file(session_dir: Path, fs: FrameState) -> Path:
    """The frame's file, checked against the journal's size and sha256.

    Raises
    ------
    SessionError
        The file is missing, or differs from what capture saved (a flipped bit, an edit).
    """
    assert fs.file is not None
    path = session_dir / fs.file
    if not path.is_file():
        raise SessionError(f"{fs.file}: missing (the journal says it was saved)")
    h = hashlib.sha256()
    size = 0
    try:
        with open(path, "rb") as f:
            while chunk := f.read(1 << 20):
                h.update(chunk)
                size += len(chunk)
    except OSError as exc:
        raise SessionError(f"{fs.file}: cannot be read: {exc.strerror or exc}") from None
    if fs.size is not None and size != fs.size:
        raise SessionError(f"{fs.file}: {size} bytes, the journal says {fs.size}: not the file "
                           f"capture saved, left out")
    if fs.sha256 is not None and h.hexdigest() != fs.sha256:
        raise SessionError(f"{fs.file}: sha256 differs from the journal (the file changed after "
                           f"capture): left out")
    return path


def _check_exposure_vs_journal(fs: FrameState, exif: dict) -> None:
    t = exif.get("exposure_s")
    if t is None:
        return
    for src_name, src in (("reported", fs.reported or {}), ("requested", fs.requested or {})):
        v = src.get("exposure_s")
        if v in (None, ""):
            continue
        try:
            j = parse_exposure(v)
        except (TypeError, ValueError):
            continue
        if j > 0 and not 1 / EXPOSURE_MISMATCH <= float(t) / float(j) <= EXPOSURE_MISMATCH:
            raise RawError(f"{fs.file}: EXIF ExposureTime {t} s disagrees with the journal's "
                           f"{src_name} {v} s (more than {EXPOSURE_MISMATCH:g}×): left out")
        return


def _frame_overrides(session_dir: Path, fs: FrameState, rig: Rig | None,
                     plan: str | None) -> tuple[Path, dict, list[str]]:
    path = _verify_file(session_dir, fs)
    notes: list[str] = []
    ov: dict[str, Any] = {}
    exif = read_exif(path)
    _check_exposure_vs_journal(fs, exif)
    meta = fs.reported or {}
    req = fs.requested or {}
    for key, conv in (("exposure_s", parse_exposure), ("f_number", float), ("iso", float)):
        if key in exif:
            continue
        for src_name, src in (("reported", meta), ("requested", req)):
            if src.get(key) not in (None, "", 0):
                try:
                    ov[key] = conv(src[key])
                except (TypeError, ValueError):
                    continue
                notes.append(f"{fs.file}: {key} not in EXIF, used the {src_name} value {src[key]}")
                break
    nd = req.get("nd")
    if nd is None:
        nd = _plan_nd(rig, plan, fs.camera, fs.frame)
    ov["nd_transmittance"] = 10.0 ** (-float(nd or 0.0))
    spec = _rig_camera(rig, fs.camera)
    if spec is None:
        notes.append(f"{fs.file}: camera {fs.camera!r} is not in the session's rig: gain 1")
    ov["gain"] = spec.gain if spec is not None else 1.0
    return path, ov, notes


def calibrate_session(session_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None, *,
                      half: bool = False, lighting: bool = True,
                      progress: Callable[[str, int, int], None] | None = None,
                      workers: int | None = None, scheduler: str | None = None,
                      **merge_kw) -> dict[str, Any]:
    """Merge every saved bracket of a session, then recover lighting per shot.

    Parameters
    ----------
    session_dir : the capture session directory S
    out_dir : output directory (default ``S/calibrated``)
    half : write half-float EXRs (previews only)
    lighting : run the probe lighting recovery
    progress : called as ``progress(label, done, total)`` after each bracket
    workers : merge the brackets on a Dask LocalCluster of this many worker processes
        (:func:`calibrate.cluster.dask_client`) instead of one after the other in this process
    scheduler : ``tcp://HOST:8786`` — merge them on that running Dask cluster instead; every
        worker must read the session and write DIR at the same paths (a shared folder)

    Each bracket is one task (:func:`_bracket_task`): it verifies and decodes its own files
    and writes its EXR atomically, and returns its summary entry; this process assembles
    calibration.json in bracket order, so the result does not depend on where, or in which
    order, the brackets ran. A task whose worker is lost is retried by Dask
    (:data:`TASK_RETRIES`), and one that still fails is that bracket's failure only.

    Returns
    -------
    dict — also written to ``out_dir/calibration.json``
    """
    s = Path(session_dir)
    state = load_session(s)
    out = Path(out_dir) if out_dir is not None else s / "calibrated"
    rig = _rig_of_snapshot(s, state.rig)
    plan = state.header.get("plan")
    groups: dict[tuple[int, str], list] = {}
    for fs in state.saved():
        if fs.file:
            groups.setdefault((fs.shot, fs.camera), []).append(fs)
    if not groups:
        raise SessionError(f"{s}: no saved frames to calibrate")
    summary: dict[str, Any] = {"session": str(s), "output": str(out), "shots": {},
                               "failures": [], "warnings": [], "lighting": {}}
    from calibrate.colour import session_correction

    colour = session_correction(s, merge_kw.pop("colour", None))  # --colour F…, else S/colour[/*].json
    if colour is not None:
        summary["colour"] = colour.summary()
    responses: dict[str, Any] = {}  # LDR cameras: one response each (see _merge_ldr_bracket)
    total = len(groups)
    t_all = time.perf_counter()
    tasks: dict[tuple[int, str], dict[str, Any]] = {}
    for (shot, cam), frames in sorted(groups.items()):
        # the camera JSON needs the whole journal: read here, handed to the task
        cam_notes: list[str] = []
        cam_failures: list[dict] = []
        try:
            cam_json = _camera_json(state, rig, shot, cam)
        except UnlightError as exc:
            cam_json = None
            cam_notes.append(f"{exc} (merged without undistortion)")
            cam_failures.append({"shot": shot, "camera": cam, "error": str(exc)})
        camera_obj = None
        try:
            if cam_json and any(cam_json.get("dist") or []):
                camera_obj = camera_from_dict(cam_json, source=f"shot {shot} camera {cam!r}")
        except (UnlightError, TypeError) as exc:  # TypeError: "dist" that is not a list
            cam_notes.append(f"{exc} (merged without undistortion)")
            cam_failures.append({"shot": shot, "camera": cam, "error": str(exc)})
        tasks[(shot, cam)] = dict(session_dir=s, out=out, shot=shot, cam=cam,
                                  frames=sorted(frames, key=lambda f: f.frame), rig=rig, plan=plan,
                                  camera_obj=camera_obj, colour=colour, half=half, merge_kw=merge_kw,
                                  pre_notes=cam_notes, pre_failures=cam_failures)
        if _is_ldr_bracket([s / f.file for f in frames]):
            # one response per camera, shared by its brackets: these run here, in bracket order
            tasks[(shot, cam)]["responses"] = responses
    results = _run_bracket_tasks(tasks, workers, scheduler, progress, total)
    for key in sorted(tasks):
        shot, cam = key
        r = results[key]
        summary["failures"] += r["failures"]
        summary["warnings"] += r["warnings"]
        summary["shots"].setdefault(f"{shot:04d}", {})[cam] = r["entry"]
    # lighting per shot from the probe camera
    probe_id = None
    if rig is not None:
        probe_id = rig.probe.camera if rig.probe else next(
            (c.id for c in rig.cameras if c.role == "probe"), None)
    for shot_key, cams in sorted(summary["shots"].items()):
        if not lighting:
            break
        shot = int(shot_key)
        e = cams.get(probe_id) if probe_id else None
        if e is None or not e.get("ok"):
            summary["lighting"][shot_key] = {"ok": False, "skipped": "no probe HDR for this shot"}
            continue
        try:
            cam_json = _camera_json(state, rig, shot, probe_id)
        except UnlightError as exc:
            summary["lighting"][shot_key] = {"ok": False, "error": str(exc)}
            continue
        if cam_json is None:
            summary["lighting"][shot_key] = {"ok": False,
                                             "skipped": f"no camera JSON for probe camera {probe_id!r}"}
            continue
        if e.get("file") and any(cam_json.get("dist") or []):
            cam_json = {k: v for k, v in cam_json.items() if k != "dist"}  # HDR is undistorted
        try:
            res = _call_lighting(out / e["file"], rig, cam_json,
                                 _inside(out, out / "lighting" / shot_key),
                                 state.shots.get(shot) or {})
            summary["lighting"][shot_key] = {"ok": True, "dir": f"lighting/{shot_key}",
                                             "sun": to_jsonable(res.sun),
                                             "sun_sky_ratio": to_jsonable(res.sun_sky_ratio),
                                             "estimate_vs_ephemeris": res.report.get("estimate_vs_ephemeris"),
                                             "warnings": res.report.get("warnings", [])}
        except UnlightError as exc:
            summary["lighting"][shot_key] = {"ok": False, "error": str(exc)}
            summary["failures"].append({"shot": shot, "camera": probe_id, "error": str(exc)})
    if responses:
        summary["responses"] = {c: r["record"] for c, r in responses.items()}
    summary["seconds"] = time.perf_counter() - t_all
    try:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "calibration.json", to_jsonable(summary))
    except OSError as exc:
        raise SessionError(_write_error(out / "calibration.json", exc)) from None
    return summary


def _is_ldr_bracket(paths: list[Path]) -> bool:
    from calibrate.ldr import is_ldr_file

    return bool(paths) and all(is_ldr_file(p) for p in paths)


def _merge_ldr_bracket(paths: list[Path], target: Path, ovs: list[dict], *, out: Path, cam: str, shot: int,
                       half: bool, camera, colour, responses: dict[str, Any], session_dir: Path,
                       **merge_kw) -> dict[str, Any]:
    """One JPEG/TIFF bracket of a session through :mod:`calibrate.ldr`.

    The camera response is recovered once per camera (Debevec 1997, from that camera's first
    bracket with ≥ 2 frames), saved as ``DIR/responses/<camera>.json`` and reused for every later
    bracket of that camera, so all its HDRs share one scale; a session file
    ``S/responses/<camera>.json`` (a response saved by ``calibrate hdr --save-response``) is used
    instead when present. calibration.json records each camera's response under ``responses``.
    """
    from calibrate.ldr import LdrError, ldr_hdr_from_files
    from calibrate.response import ResponseError, load_response

    known = responses.get(cam)
    given = session_dir / "responses" / f"{check_camera_id(cam)}.json"
    if known is None and given.is_file():
        try:
            resp = load_response(given)
        except ResponseError as exc:
            raise LdrError(str(exc)) from None
        known = responses[cam] = {"response": resp, "record": {
            "name": resp.name, "source": f"session file responses/{given.name}", "shot": None}}
    ldr_kw = {k: v for k, v in merge_kw.items() if k in ("ratio_tolerance", "align", "method", "weights")}
    save = None
    if known is None:
        save = _inside(out, out / "responses" / f"{check_camera_id(cam)}.json")
        save.parent.mkdir(parents=True, exist_ok=True)
    try:
        res = ldr_hdr_from_files(paths, target, overrides=ovs, half=half, camera=camera,
                                 response=known["response"] if known else None, save_response=save,
                                 colour=colour.for_frames(paths) if colour else None, **ldr_kw)
    except LdrError as exc:
        if save is not None and save.parent.is_dir() and not any(save.parent.iterdir()):
            save.parent.rmdir()  # nothing half-written
        msg = str(exc)
        if "--response" in msg:  # the session's way to give a response
            msg = msg.split(" (give --response")[0] + (f" (put a response saved by `calibrate hdr "
                                                        f"--save-response` at {given})")
        raise LdrError(msg) from None
    if known is None:
        resp = load_response(save)  # type: ignore[arg-type]
        responses[cam] = {"response": resp, "record": {
            "name": res["response"]["name"], "source": res["response"]["source"], "shot": shot,
            "file": str(Path("responses") / save.name)}}  # type: ignore[union-attr]
    res["noise"] = {"model": "none (LDR: code noise through the response)"}
    res["response_used"] = responses[cam]["record"]
    return res


#: how many times Dask reruns a bracket whose worker died before giving up on it
TASK_RETRIES = 2


def _bracket_task(session_dir: Path, out: Path, shot: int, cam: str, frames: list, rig: Rig | None,
                  plan: str | None, camera_obj: Any, colour: Any, half: bool, merge_kw: dict,
                  pre_notes: list[str], pre_failures: list[dict],
                  threads: int | None = None, responses: dict[str, Any] | None = None) -> dict[str, Any]:
    """One bracket: verify its frames, merge them, write ``out/hdr/<cam>/<shot>.exr`` (atomically).

    Runs in this process or on a Dask worker (it reads its own files; nothing but the small
    result travels back). Returns ``{"entry": …, "failures": […], "warnings": […]}`` — the
    bracket's calibration.json entry and what it adds to the summary's lists. Expected errors
    (a bad frame, an unwritable output) are in the result, never raised.
    """
    s = session_dir
    entry: dict[str, Any] = {"camera": cam, "frames": [], "skipped_frames": []}
    failures: list[dict] = []
    warnings: list[dict] = []
    paths, ovs, notes = [], [], []
    for fs in frames:
        try:
            p, ov, n = _frame_overrides(s, fs, rig, plan)
        except UnlightError as exc:
            entry["skipped_frames"].append({"file": fs.file, "error": str(exc)})
            failures.append({"shot": shot, "camera": cam, "frame": fs.frame, "error": str(exc)})
            continue
        paths.append(p)
        ovs.append(ov)
        notes += n
    target = out / "hdr" / check_camera_id(cam) / f"{shot:04d}.exr"
    try:
        _inside(out, target)
    except SessionError as exc:
        entry.update({"ok": False, "error": str(exc)})
        failures.append({"shot": shot, "camera": cam, "error": str(exc)})
        paths = []
    notes += pre_notes
    failures += pre_failures
    while paths:
        try:
            try:
                if _is_ldr_bracket(paths):  # JPEG/TIFF frames: the LDR merge with the camera's response
                    res = _merge_ldr_bracket(paths, target, ovs, out=out, cam=cam, shot=shot, half=half,
                                             camera=camera_obj, colour=colour,
                                             responses=responses if responses is not None else {},
                                             session_dir=s, **merge_kw)
                else:
                    res = hdr_from_files(paths, target, overrides=ovs, half=half, camera=camera_obj,
                                         colour=colour.for_frames(paths) if colour else None,
                                         threads=threads, **merge_kw)
            except OSError as exc:  # the output folder: read-only, full disk
                raise SessionError(_write_error(target, exc)) from None
            entry.update({"file": str(target.relative_to(out)), "ok": True, **{
                k: res[k] for k in ("clipped_fraction", "exposure_ratios", "noise", "timings",
                                    "width", "height")}, "colour": "colour" in res,
                **({"response": res["response_used"]} if "response_used" in res else {})})
            entry["frames"] = res["frames"]
            entry["notes"] = notes + res["notes"]
            for w in res.get("warnings", []):
                warnings.append({"shot": shot, "camera": cam, "warning": w})
            break
        except RawError as exc:
            # drop the bad frame, keep the rest of the bracket
            bad = next((i for i, p in enumerate(paths) if str(p) in str(exc)), None)
            entry["skipped_frames"].append({"file": str(exc).split(":")[0], "error": str(exc)})
            failures.append({"shot": shot, "camera": cam, "error": str(exc)})
            if bad is None:
                paths = []
                break
            del paths[bad], ovs[bad]
        except UnlightError as exc:
            entry.update({"ok": False, "error": str(exc)})
            failures.append({"shot": shot, "camera": cam, "error": str(exc)})
            paths = []
            break
    if not paths and "ok" not in entry:
        entry.update({"ok": False, "error": "no decodable frame in the bracket"})
        failures.append({"shot": shot, "camera": cam, "error": "no decodable frame in the bracket"})
    return {"entry": entry, "failures": failures, "warnings": warnings}


def _run_bracket_tasks(tasks: dict[tuple[int, str], dict], workers: int | None, scheduler: str | None,
                       progress: Callable[[str, int, int], None] | None,
                       total: int) -> dict[tuple[int, str], dict]:
    """Every bracket task, one after the other here (each using every core through threads),
    or on a Dask cluster (one task per bracket; each task's threads = cores / workers on a
    LocalCluster, 1 on a cluster whose workers already run a task per core)."""
    results: dict[tuple[int, str], dict] = {}
    here = sorted(k for k, kw in tasks.items() if workers is None and scheduler is None or "responses" in kw)
    for done, key in enumerate(here, 1):  # LDR brackets share their camera's response: always here
        results[key] = _bracket_task(**tasks[key])
        if progress:
            progress(f"shot {key[0]:04d} {key[1]}", done, total)
    tasks = {k: kw for k, kw in tasks.items() if k not in results}
    if not tasks:
        return results
    from distributed import as_completed as _as_completed

    from calibrate.cluster import dask_client, default_workers

    with dask_client(workers, scheduler) as client:
        if scheduler is None:
            n = workers if workers is not None else default_workers()
            threads = max(1, default_workers() // max(1, n))
        else:
            threads = 1
        futs = {client.submit(_bracket_task, **kw, threads=threads, pure=False, retries=TASK_RETRIES,
                              key=f"bracket-{key[0]:04d}-{key[1]}-{os.getpid()}-{time.time_ns()}"): key
                for key, kw in sorted(tasks.items())}
        for done, fut in enumerate(_as_completed(list(futs)), len(results) + 1):
            key = futs[fut]
            shot, cam = key
            try:
                results[key] = fut.result()
            except Exception as exc:  # noqa: BLE001 - a lost worker (KilledWorker) or a crash: this bracket only
                err = f"bracket not merged: its task failed on the cluster ({type(exc).__name__}: {exc})"
                results[key] = {"entry": {"camera": cam, "frames": [], "skipped_frames": [], "ok": False,
                                          "error": err},
                                "failures": [{"shot": shot, "camera": cam, "error": err}], "warnings": []}
            if progress:
                progress(f"shot {shot:04d} {cam}", done, total)
    return results


def _write_error(path: Path, exc: OSError) -> str:
    return (f"{path}: cannot write: {exc.strerror or exc} (the session is only read, nothing "
            f"in it changed)")


def _inside(out: Path, path: Path) -> Path:
    """``path`` if it resolves (symbolic links followed) inside ``out``, else SessionError:
    calibrate writes nothing outside its output folder."""
    root = out.resolve()
    real = path.resolve()
    if real != root and root not in real.parents:
        raise SessionError(f"{path}: resolves to {real}, outside the output folder {root}: refused")
    return path


def _rig_of_snapshot(session_dir: Path, snapshot: dict) -> Rig | None:
    """The session header's rig snapshot (``Rig.to_dict()``) as a :class:`Rig`, or None.

    Raises
    ------
    RigError
        A snapshot that is not a valid rig, named as ``S: session rig: key: reason``.
    """
    if not snapshot:
        return None
    return Rig.from_dict(snapshot, where=f"{session_dir}: session rig")


#: shot-record keys holding an ISO 8601 time with a UTC offset, in the order they are read
TIME_KEYS = ("time_utc", "time", "datetime")


def shot_time(shot_rec: dict) -> tuple[_dt.datetime | None, str | None]:
    """When a shot was taken, and which journal key said so: ``time_utc`` (what the capture
    runner writes: ISO 8601 with offset; a simulated rig writes its virtual clock's), ``time``
    or ``datetime`` (the same, from other tools), else ``started`` (seconds since the epoch,
    the capture laptop's clock). (None, None) when the record has none of them."""
    for key in TIME_KEYS:
        v = shot_rec.get(key)
        if isinstance(v, str):
            try:
                t = _dt.datetime.fromisoformat(v)
            except ValueError:
                continue
            if t.tzinfo is not None:
                return t, key
    v = shot_rec.get("started")
    if isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v < 1e11:
        return _dt.datetime.fromtimestamp(float(v), _dt.timezone.utc), "started"
    return None, None


def _call_lighting(probe_exr: Path, rig: Rig | None, camera: dict, out_dir: Path,
                   shot_rec: dict) -> LightingResult:
    """recover_lighting(probe_rgb, board=, camera=, out_dir=, clipped_mask=, site=, time=)."""
    if rig is None or rig.probe is None:
        raise SessionError("the session's rig has no [probe] spheres: cannot recover lighting")
    rgb, meta = read_exr(probe_exr)
    clipped = meta.get("channels", {}).get("clipped")
    cam = camera_from_dict(camera, source=f"{probe_exr}: probe camera")
    if (cam.width, cam.height) != (rgb.shape[1], rgb.shape[0]):
        f = rgb.shape[1] / cam.width
        if round(cam.height * f) != rgb.shape[0]:
            raise SessionError(f"{probe_exr}: probe camera JSON is {cam.width}×{cam.height}, "
                               f"the HDR {rgb.shape[1]}×{rgb.shape[0]} (different aspect)")
        cam = cam.scaled(f)
    when, source = shot_time(shot_rec)
    return recover_lighting(rgb, board=rig.probe, camera=cam, out_dir=out_dir,
                            clipped_mask=clipped > 0 if clipped is not None else None,
                            site=rig.site, time=when, time_source=source, hdr_attributes=meta)
