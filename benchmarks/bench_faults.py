#!/usr/bin/env python3
"""Fault campaign: randomized faulted `capture run --simulate` sessions checked against clean runs.

Each run of the campaign is one `unlight capture run --simulate` session (a subprocess, the
real command line) with faults of the virtual devices switched on at random frames — DeviceBusy
bursts, slow responses, a link dropped mid-download, a camera unplugged (and plugged back, or
not), a full card, a shutter box that stops answering — and, in about half the runs, a
``kill -9`` of the runner at a random moment (and sometimes of the first resume too). Then
`unlight capture resume S` until the session is complete. The final session is compared frame
by frame and hash by hash with an undisturbed run of the same world seed:

- a frame is the key ``(shot, frame, camera)``; its file must be
  ``raw/<camera>/<shot:04d>_<frame:02d>.<ext>`` and its bytes must have the sha256 of the same
  key in the undisturbed run. That comparison is exact because the virtual rig's DNG bytes are
  a function of (seed, shot, frame, camera) only (sim/rig.py: noise seeded per frame, capture
  time from the shot's schedule); the campaign checks that on every reference (two clean runs
  of a seed must agree, and ``session.json``'s sha256 must be the file's);
- **lost**: a key of the reference with no file on disk or no saved frame in ``session.json``;
- **duplicated**: a key with more than one file in ``raw/`` or more than one entry in
  ``session.json`` or more than one ``saved`` record in the journal, and any key on disk or in
  ``session.json`` that the reference does not have;
- **corrupted**: a key whose file's sha256 (or ``session.json``'s sha256, size or file name)
  is not the reference's;
- and each run must end complete, with no traceback on any stderr, no leftover ``*.part``
  file, no hang (every process under a timeout) and exit status 0 from its last resume.

How faults reach a CLI process: each faulted run is ``unlight capture run --simulate
--sim-faults PLAN.json ...``; the plan (sim/fault_plan.py) makes the simulated rig's hooks
apply the faults at the planned (shot, frame) through the virtual devices' knobs. Resumes are
the plain CLI (``python -m unlight_cli capture resume S``): the fault is gone, as after a card
swap or a replugged cable.

Usage: benchmarks/bench_faults.py [--runs N] [--seed S] [--jobs J] [--shots K] [--only I ...]
       [--quick] [--keep DIR] [--json PATH]
Writes benchmarks/results/faults.json (--quick: faults_quick.json; or --json PATH): the table, and every failed run with
its plan, details and stderr; one line per run in faults_runs.jsonl beside it.
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures as cf
import hashlib
import json
import os
import platform
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable

#: fault kinds a plan draws from (``kill`` is drawn separately)
KINDS = ("busy", "slow", "disconnect", "unplug", "card_full", "box_mute")
FRAMES_PER_SHOT = 9          # rigs/virtual.toml, plan "sunny": probe 9 frames, structure 5
RAW_NAME = re.compile(r"^(\d{4})_(\d{2})\.([A-Za-z0-9]+)$")
CLI_OPTS = ["--hold-ms", "5", "--object-timeout", "5", "--reconnect-timeout", "3", "--json"]
RUN_TIMEOUT_S = 120.0        # one process; a run past it counts as a hang


# -- plans ------------------------------------------------------------------------------


def plan_run(campaign_seed: int, index: int, *, n_seeds: int, shots: int) -> dict:
    """The random plan of run ``index`` of a campaign: a pure function of its arguments.

    Returns
    -------
    dict
        ``index``, ``seed`` (the virtual world's), ``transport`` (``"virtual"``: usb + PTP/IP
        as rigs/virtual.toml, or ``"memory"``), ``faults`` (list of ``{"kind", "shot",
        "frame", "camera", ...}``), ``kill`` (None or ``{"after_records", "delay_s"}``) and
        ``kill_resume`` (the same for the first resume, or None).
    """
    r = random.Random(f"{campaign_seed}/{index}")
    plan: dict = {"index": index, "seed": 1000 + r.randrange(n_seeds), "shots": shots,
                  "transport": r.choice(("virtual", "memory")), "faults": []}
    n_frames = FRAMES_PER_SHOT * shots
    for _ in range(r.choice((0, 1, 1, 2, 2, 3))):
        kind = r.choice(KINDS)
        at = r.randrange(n_frames)
        f: dict = {"kind": kind, "shot": at // FRAMES_PER_SHOT, "frame": at % FRAMES_PER_SHOT,
                   # the structure camera has frames 0-4 only: later frames act on the probe
                   "camera": "probe" if at % FRAMES_PER_SHOT >= 5 else r.choice(("structure", "probe"))}
        if kind == "busy":
            f["burst"] = r.randint(1, 12)
        elif kind == "slow":
            f["response_s"] = round(r.uniform(0.002, 0.03), 4)
            f["frames"] = r.randint(1, 3)
        elif kind == "disconnect":
            f["at_byte"] = r.randint(1, 14000)     # a test-quality DNG is ~14.5 kB
        elif kind == "unplug":                     # None: never plugged back (run stops)
            f["replug_s"] = None if r.random() < 0.2 else round(r.uniform(0.1, 1.5), 3)
        elif kind == "box_mute":
            f["unmute_s"] = None if r.random() < 0.2 else round(r.uniform(0.1, 1.5), 3)
        plan["faults"].append(f)
    plan["kill"] = _kill(r, shots) if r.random() < 0.5 else None
    plan["kill_resume"] = _kill(r, shots) if plan["kill"] and r.random() < 0.3 else None
    return plan


def _kill(r: random.Random, shots: int) -> dict:
    # after the journal has ``after_records`` lines (a clean 1-shot run writes 79), wait
    # ``delay_s`` more: the kill lands between records too (mid-download, mid-rename, ...)
    return {"after_records": r.randint(2, 80 * shots), "delay_s": round(r.uniform(0.0, 0.06), 4)}


def rig_file(transport: str, workdir: Path) -> Path:
    """rigs/virtual.toml as it is, or with both cameras on capture's in-process transport."""
    src = ROOT / "rigs" / "virtual.toml"
    if transport == "virtual":
        return src
    p = workdir / "rig-memory.toml"
    if not p.exists():
        text = src.read_text(encoding="utf-8")
        text = text.replace('transport = "usb"', 'transport = "memory"')
        text = text.replace('transport = "ptpip"', 'transport = "memory"')
        # campaign workers call this concurrently: a unique temporary per writer (one shared
        # "rig-memory.tmp" was renamed away under a second writer: FileNotFoundError)
        from rigs.atomic import atomic_write_text

        atomic_write_text(p, text)
    return p


def run_args(rig: Path, out: Path, seed: int, shots: int) -> list[str]:
    return ["capture", "run", "--rig", str(rig), "--out", str(out), "--simulate",
            "--seed", str(seed), "--quality", "test", "--shots", str(shots), *CLI_OPTS]


# -- processes ---------------------------------------------------------------------------


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _journal_lines(p: Path) -> int:
    try:
        return p.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def run_process(cmd: list[str], *, session: Path, kill: dict | None,
                timeout_s: float = RUN_TIMEOUT_S) -> dict:
    """Run ``cmd`` (cwd = the repository root); with ``kill``, SIGKILL it at that moment.

    Returns ``{"rc", "killed", "hang", "stderr", "stdout", "wall_s", "records_at_kill"}``.
    """
    t0 = time.monotonic()
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=out, stderr=err,
                                stdin=subprocess.DEVNULL)
        killed = hang = False
        seen = None
        deadline = t0 + timeout_s
        journal = session / "journal.jsonl"
        while proc.poll() is None:
            now = time.monotonic()
            if now > deadline:
                hang = True
                proc.kill()
                break
            if kill is not None and not killed and _journal_lines(journal) >= kill["after_records"]:
                time.sleep(kill["delay_s"])
                seen = _journal_lines(journal)
                try:
                    os.kill(proc.pid, signal.SIGKILL)
                    killed = True
                except ProcessLookupError:
                    pass
            time.sleep(0.003 if kill is not None and not killed else 0.02)
        proc.wait()
        out.seek(0)
        err.seek(0)
        stdout = out.read().decode("utf-8", "replace")
        stderr = err.read().decode("utf-8", "replace")
    killed = killed and proc.returncode == -signal.SIGKILL
    return {"rc": proc.returncode, "killed": killed, "hang": hang, "stdout": stdout,
            "stderr": stderr, "wall_s": time.monotonic() - t0, "records_at_kill": seen}


def _summary(stdout: str) -> dict | None:
    for line in reversed(stdout.strip().splitlines()):
        try:
            doc = json.loads(line)
        except ValueError:
            continue
        if isinstance(doc, dict) and "complete" in doc:
            return doc
    return None


# -- checking ----------------------------------------------------------------------------


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def disk_frames(session: Path) -> tuple[dict, list[str], list[str]]:
    """``{(shot, frame, camera): [relative file, ...]}`` of ``raw/``, the ``*.part`` (hidden)
    files, and files whose names are not a frame's."""
    frames: dict = collections.defaultdict(list)
    parts, odd = [], []
    raw = session / "raw"
    for p in sorted(raw.rglob("*")) if raw.is_dir() else []:
        if not p.is_file():
            continue
        rel = p.relative_to(session).as_posix()
        if p.name.startswith(".") or p.name.endswith(".part"):
            parts.append(rel)
            continue
        m = RAW_NAME.match(p.name)
        if m is None or p.parent.parent != raw:
            odd.append(rel)
            continue
        frames[(int(m[1]), int(m[2]), p.parent.name)].append(rel)
    return dict(frames), parts, odd


def session_frames(session: Path) -> tuple[dict, bool]:
    """``{key: [frame entry, ...]}`` of session.json's saved/deleted frames, and ``complete``."""
    doc = json.loads((session / "session.json").read_text(encoding="utf-8"))
    out: dict = collections.defaultdict(list)
    for s in doc.get("shots", []):
        for f in s.get("frames", []):
            if f.get("state") in ("saved", "deleted"):
                out[(f["shot"], f["frame"], f["camera"])].append(f)
    return dict(out), bool(doc.get("complete"))


def journal_saves(session: Path) -> collections.Counter:
    c: collections.Counter = collections.Counter()
    for line in (session / "journal.jsonl").read_bytes().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # a torn line (repaired by the next append)
        if isinstance(rec, dict) and rec.get("type") == "saved":
            c[(rec.get("shot"), rec.get("frame"), rec.get("camera"))] += 1
    return c


def reference_hashes(session: Path) -> dict:
    """``{key: {"file", "sha256", "size"}}`` of a clean session, checked for self-consistency."""
    disk, parts, odd = disk_frames(session)
    js, complete = session_frames(session)
    if not complete or parts or odd or set(disk) != set(js):
        raise RuntimeError(f"{session}: the undisturbed run is not a clean session "
                           f"(complete={complete}, parts={parts}, odd={odd})")
    ref = {}
    for key, files in disk.items():
        if len(files) != 1 or len(js[key]) != 1:
            raise RuntimeError(f"{session}: reference frame {key} twice")
        h = sha256(session / files[0])
        if js[key][0]["sha256"] != h:
            raise RuntimeError(f"{session}: reference frame {key}: session.json sha256 is not the file's")
        ref[key] = {"file": files[0], "sha256": h, "size": (session / files[0]).stat().st_size}
    return ref


def check_session(session: Path, ref: dict) -> dict:
    """Compare a finished session with the reference, frame by frame and hash by hash."""
    disk, parts, odd = disk_frames(session)
    try:
        js, complete = session_frames(session)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        js, complete = {}, False
        odd.append(f"session.json: {type(exc).__name__}: {exc}")
    saves = journal_saves(session) if (session / "journal.jsonl").exists() else collections.Counter()
    lost, dup, corrupt, details = 0, 0, 0, []
    for key, want in ref.items():
        files, entries = disk.get(key, []), js.get(key, [])
        if not files or not entries:
            lost += 1
            details.append(f"lost {key}: files {files}, session.json entries {len(entries)}")
            continue
        if len(files) > 1 or len(entries) > 1 or saves.get(key, 0) > 1:
            dup += 1
            details.append(f"duplicated {key}: files {files}, session.json {len(entries)}, "
                           f"journal saved {saves.get(key, 0)}")
        bad = [f for f in files if sha256(session / f) != want["sha256"]]
        e = entries[0]
        if bad or e.get("sha256") != want["sha256"] or e.get("file") != want["file"] \
                or e.get("size") != want["size"]:
            corrupt += 1
            details.append(f"corrupted {key}: files with other bytes {bad}, session.json "
                           f"file {e.get('file')} sha256 {str(e.get('sha256'))[:12]}")
    extra = sorted(set(disk) - set(ref)) + sorted(set(js) - set(ref) - set(disk))
    for key in extra:
        dup += 1
        details.append(f"extra frame {key} (not in the undisturbed run)")
    quarantine = session / "quarantine"
    q = sorted(p.relative_to(session).as_posix() for p in quarantine.rglob("*") if p.is_file()) \
        if quarantine.is_dir() else []
    return {"complete": complete, "lost": lost, "duplicated": dup, "corrupted": corrupt,
            "parts_left": len(parts), "odd_files": odd, "quarantined": q, "details": details}


# -- one run -----------------------------------------------------------------------------


class References:
    """One undisturbed run per world seed (shared by the threads of a campaign)."""

    def __init__(self, workdir: Path, shots: int):
        self.workdir, self.shots = workdir, shots
        self._lock = threading.Lock()
        self._locks: dict[int, threading.Lock] = {}
        self._refs: dict[int, dict] = {}

    def get(self, seed: int) -> dict:
        with self._lock:
            lock = self._locks.setdefault(seed, threading.Lock())
        with lock:
            if seed not in self._refs:
                self._refs[seed] = self._make(seed)
            return self._refs[seed]

    def _make(self, seed: int) -> dict:
        out = self.workdir / f"ref-{seed}"
        shutil.rmtree(out, ignore_errors=True)
        r = run_process([PY, "-m", "unlight_cli",
                         *run_args(rig_file("virtual", self.workdir), out, seed, self.shots)],
                        session=out, kill=None)
        if r["rc"] != 0 or r["hang"]:
            raise RuntimeError(f"undisturbed run of seed {seed} failed (exit {r['rc']}): "
                               f"{r['stderr'].strip()[-500:]}")
        return reference_hashes(out)


def campaign_run(plan: dict, refs: References, workdir: Path, *, keep: bool = False) -> dict:
    """Run one plan to the end (faulted run, kills, resumes) and check it. Returns a row."""
    t0 = time.monotonic()
    ref = refs.get(plan["seed"])
    d = workdir / f"run-{plan['index']:05d}"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    S = d / "S"
    plan_path = d / "plan.json"
    plan_path.write_text(json.dumps(plan), encoding="utf-8")
    rig = rig_file(plan["transport"], workdir)
    procs = [run_process([PY, "-m", "unlight_cli", *run_args(rig, S, plan["seed"], plan["shots"]),
                          "--sim-faults", str(plan_path)],
                         session=S, kill=plan["kill"])]
    kill_next = plan["kill_resume"]
    for _ in range(6):  # resumes until one ends complete
        last = procs[-1]
        if last["rc"] == 0 and not last["killed"] and (_summary(last["stdout"]) or {}).get("complete"):
            break
        if not (S / "journal.jsonl").exists():  # killed before the header: start again
            procs.append(run_process([PY, "-m", "unlight_cli", *run_args(rig, S, plan["seed"], plan["shots"])],
                                     session=S, kill=None))
            continue
        if kill_next is not None:  # counted from the records the journal has now
            kill_next = {**kill_next, "after_records": kill_next["after_records"]
                         + _journal_lines(S / "journal.jsonl")}
        procs.append(run_process([PY, "-m", "unlight_cli", "capture", "resume", str(S), *CLI_OPTS],
                                 session=S, kill=kill_next))
        kill_next = None
    res = check_session(S, ref) if (S / "session.json").exists() else {
        "complete": False, "lost": len(ref), "duplicated": 0, "corrupted": 0, "parts_left": 0,
        "odd_files": [], "quarantined": [], "details": ["no session.json"]}
    fired = [ln.split("fault ", 1)[1] for p in procs[:1] for ln in p["stderr"].splitlines()
             if ln.startswith("sim: fault ")]
    tracebacks = [p["stderr"] for p in procs
                  if "Traceback (most recent call last)" in p["stderr"] or "Exception in thread" in p["stderr"]]
    errors = sorted({ln.strip() for p in procs for ln in p["stderr"].splitlines()
                     if ln.startswith("unlight: error:")})
    last = procs[-1]
    final_ok = last["rc"] == 0 and not last["killed"] and not last["hang"]
    row = {
        "index": plan["index"], "seed": plan["seed"], "transport": plan["transport"],
        "faults": [f["kind"] for f in plan["faults"]], "fired": fired,
        "kill": plan["kill"] is not None, "killed": sum(p["killed"] for p in procs),
        "processes": len(procs), "exit_codes": [p["rc"] for p in procs],
        "process_s": [round(p["wall_s"], 2) for p in procs],
        "hangs": sum(p["hang"] for p in procs), "tracebacks": len(tracebacks),
        "lost": res["lost"], "duplicated": res["duplicated"], "corrupted": res["corrupted"],
        "complete": res["complete"], "parts_left": res["parts_left"],
        "quarantined": len(res["quarantined"]), "errors": errors,
        "wall_s": round(time.monotonic() - t0, 2),
    }
    row["ok"] = bool(final_ok and res["complete"] and not res["lost"] and not res["duplicated"]
                     and not res["corrupted"] and not res["parts_left"] and not res["odd_files"]
                     and not row["hangs"] and not row["tracebacks"])
    if not row["ok"]:
        row["details"] = res["details"][:20] + res["odd_files"][:5] + res["quarantined"][:5]
        row["stderr_tail"] = [p["stderr"][-1500:] for p in procs if p["stderr"].strip()][-3:]
        row["plan"] = plan
    if row["ok"] and not keep:
        shutil.rmtree(d, ignore_errors=True)
    return row


def campaign(runs: int, seed: int, *, jobs: int = 1, shots: int = 1, n_seeds: int = 4,
             workdir: Path, only: list[int] | None = None, keep: bool = False,
             progress=None, refs: References | None = None) -> list[dict]:
    """Run the campaign's plans (all ``runs`` of them, or the indices ``only``); ``refs``:
    the undisturbed runs to compare with (made in ``workdir`` as needed when None)."""
    workdir.mkdir(parents=True, exist_ok=True)
    refs = refs or References(workdir, shots)
    plans = [plan_run(seed, i, n_seeds=n_seeds, shots=shots)
             for i in (only if only is not None else range(runs))]
    rows = []
    with cf.ThreadPoolExecutor(max_workers=max(1, jobs)) as ex:
        futs = [ex.submit(campaign_run, p, refs, workdir, keep=keep) for p in plans]
        for fut in cf.as_completed(futs):
            rows.append(fut.result())
            if progress:
                progress(rows[-1], len(rows), len(plans))
    return sorted(rows, key=lambda r: r["index"])


# -- report ------------------------------------------------------------------------------


def table(rows: list[dict]) -> list[dict]:
    """One row per fault kind (runs that had it fired) plus kill, resume-killed and all."""
    groups: dict[str, list[dict]] = collections.defaultdict(list)
    for r in rows:
        kinds = {f.split(" ", 1)[0] for f in r["fired"]}
        for k in kinds:
            groups[k].append(r)
        if not kinds:
            groups["none fired"].append(r)
        if r["killed"]:
            groups["kill -9"].append(r)
        if r["killed"] > 1:
            groups["kill -9 of resume too"].append(r)
    order = [*KINDS, "none fired", "kill -9", "kill -9 of resume too"]
    out = []
    for name, rs in [(k, groups[k]) for k in order if groups.get(k)] + [("all runs", rows)]:
        out.append({
            "fault": name, "runs": len(rs), "ok": sum(r["ok"] for r in rs),
            "lost": sum(r["lost"] for r in rs), "duplicated": sum(r["duplicated"] for r in rs),
            "corrupted": sum(r["corrupted"] for r in rs), "hangs": sum(r["hangs"] for r in rs),
            "tracebacks": sum(r["tracebacks"] for r in rs),
            "resumes_mean": round(sum(r["processes"] - 1 for r in rs) / len(rs), 2),
            "wall_s_mean": round(sum(r["wall_s"] for r in rs) / len(rs), 2),
        })
    return out


def write_results(out: Path, rows: list[dict], *, args, wall: float, planned: int) -> None:
    """The results file (rewritten as runs finish: an interrupted campaign leaves its numbers)."""
    rows = sorted(rows, key=lambda r: r["index"])
    doc = {"benchmark": "faults", "machine": platform.platform(), "cpus": os.cpu_count(),
           "python": platform.python_version(), "campaign_seed": args.seed,
           "runs": len(rows), "runs_planned": planned, "finished": len(rows) == planned,
           "shots": args.shots, "seeds": args.seeds, "jobs": args.jobs, "wall_s": round(wall, 1),
           "note": "each run: `capture run --simulate` with random device faults and maybe "
                   "kill -9, then `capture resume` until complete; compared by (shot, frame, "
                   "camera) and sha256 with an undisturbed run of the same seed",
           "rows": table(rows) if rows else [], "failed": [r for r in rows if not r["ok"]],
           "runs_file": runs_file(out).name}
    out.parent.mkdir(parents=True, exist_ok=True)
    detail = "".join(json.dumps({k: r[k] for k in RUN_KEYS if k in r}) + "\n" for r in rows)
    for path, text in ((runs_file(out), detail), (out, json.dumps(doc, indent=1) + "\n")):
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)


#: what the per-run file (one JSON line per run, next to the results) keeps of each run
RUN_KEYS = ("index", "seed", "transport", "faults", "fired", "kill", "killed", "exit_codes",
            "process_s", "errors", "quarantined", "lost", "duplicated", "corrupted", "ok", "wall_s")


def runs_file(out: Path) -> Path:
    """``faults.json`` → ``faults_runs.jsonl`` (kept apart: benchmarks/run tabulates the
    results file, and a table of 1000 runs is not a summary)."""
    return out.with_name(out.stem + "_runs.jsonl")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000, help="runs in the campaign (default 1000)")
    ap.add_argument("--seed", type=int, default=17, help="campaign seed (plans derive from it)")
    ap.add_argument("--jobs", type=int, default=max(1, (os.cpu_count() or 2) // 2),
                    help="runs at once (each is a chain of subprocesses)")
    ap.add_argument("--shots", type=int, default=1, help="shots per session (default 1: 14 frames)")
    ap.add_argument("--seeds", type=int, default=4, help="distinct world seeds (one reference each)")
    ap.add_argument("--only", type=int, nargs="*", help="run only these run indices (reproduce)")
    ap.add_argument("--quick", action="store_true",
                    help="30 runs, written to faults_quick.json")
    ap.add_argument("--keep", metavar="DIR", help="work in DIR and keep every run's session")
    ap.add_argument("--json", metavar="PATH", help="write results here instead of "
                    "benchmarks/results/faults.json")
    args = ap.parse_args(argv)
    runs = 30 if args.quick else args.runs
    if runs < 1 or args.jobs < 1 or args.shots < 1 or args.seeds < 1:
        print("bench_faults: error: --runs, --jobs, --shots and --seeds must be at least 1",
              file=sys.stderr)
        return 2
    out = Path(args.json) if args.json else (
        ROOT / "benchmarks" / "results" / ("faults_quick.json" if args.quick else "faults.json"))
    planned = len(args.only) if args.only is not None else runs
    t0 = time.monotonic()
    done: list[dict] = []

    def progress(row, n, total):
        done.append(row)
        mark = "ok" if row["ok"] else "FAIL"
        print(f"[{n}/{total}] run {row['index']} {mark} {row['wall_s']:.1f}s "
              f"faults={','.join(row['fired']) or '-'} kills={row['killed']} "
              f"exits={row['exit_codes']} process_s={row['process_s']}", file=sys.stderr, flush=True)
        if n % 10 == 0 or not row["ok"]:
            write_results(out, done, args=args, wall=time.monotonic() - t0, planned=planned)

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-faults-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        rows = campaign(runs, args.seed, jobs=args.jobs, shots=args.shots, n_seeds=args.seeds,
                        workdir=work, only=args.only, keep=bool(args.keep), progress=progress)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    wall = time.monotonic() - t0
    write_results(out, rows, args=args, wall=wall, planned=planned)
    summary = table(rows)
    cols = list(summary[0])
    print(" | ".join(cols))
    for r in summary:
        print(" | ".join(str(r[c]) for c in cols))
    failed = [r for r in rows if not r["ok"]]
    for r in failed:
        print(f"FAILED run {r['index']}: {'; '.join(r.get('details', [])[:3]) or r['exit_codes']}\n"
              f"  reproduce: benchmarks/bench_faults.py --seed {args.seed} --shots {args.shots} "
              f"--seeds {args.seeds} --only {r['index']} --keep /tmp/faults-{r['index']}")
    try:
        shown = out.relative_to(ROOT)
    except ValueError:
        shown = out
    print(f"{len(rows) - len(failed)}/{len(rows)} runs ok in {wall:.0f} s; wrote {shown}")
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())
