"""``unlight capture run --simulate`` / ``unlight capture resume`` as a field team runs them,
in subprocesses — including ``kill -9`` of the runner at random points: after resume the
session is complete, consistent, and byte-identical to an uninterrupted run with the same
seed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import pytest

from capture.resume import verify_session
from rigs.session import load_session

ROOT = Path(__file__).resolve().parents[1]
SCHEMA = json.loads((ROOT / "docs" / "session.schema.json").read_text())


def memory_rig(tmp_path: Path) -> Path:
    text = (ROOT / "rigs" / "virtual.toml").read_text()
    text = text.replace('transport = "usb"', 'transport = "memory"')
    p = tmp_path / "rig.toml"
    p.write_text(text)
    return p


def unlight(*args, check=True, timeout=120) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", "unlight_cli", *map(str, args)], cwd=ROOT,
                       capture_output=True, text=True, timeout=timeout)
    if check and r.returncode != 0:
        raise AssertionError(f"unlight {' '.join(map(str, args))}: exit {r.returncode}\n{r.stderr}")
    return r


def run_args(rig, out, seed, shots=1):
    return ["capture", "run", "--rig", rig, "--out", out, "--simulate", "--seed", seed,
            "--quality", "test", "--shots", shots, "--hold-ms", 5, "--json"]


def content(session_dir) -> dict[str, str]:
    st = load_session(session_dir)
    return {f.file: f.sha256 for f in st.saved()}


def assert_consistent(session_dir, frames):
    st = load_session(session_dir)
    assert st.complete, "session not complete"
    assert verify_session(session_dir, st) == []
    doc = json.loads((Path(session_dir) / "session.json").read_text())
    jsonschema.validate(doc, SCHEMA)
    files = [f["file"] for s in doc["shots"] for f in s["frames"]]
    assert len(files) == len(set(files)) == frames
    for f in (f for s in doc["shots"] for f in s["frames"]):
        assert f["state"] in ("saved", "deleted") and (Path(session_dir) / f["file"]).is_file()
    assert not list(Path(session_dir).rglob("*.part"))
    assert not (Path(session_dir) / "quarantine").exists()


def kill_after_records(args, journal: Path, n_records: int, timeout_s=60.0) -> int:
    """Start `unlight …`, SIGKILL it once the journal has n_records lines; returns how many
    lines there were at the kill."""
    proc = subprocess.Popen([sys.executable, "-m", "unlight_cli", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout_s
    seen = 0
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                seen = journal.read_bytes().count(b"\n")
            except FileNotFoundError:
                seen = 0
            if seen >= n_records:
                os.kill(proc.pid, signal.SIGKILL)
                break
            time.sleep(0.002)
    finally:
        if proc.poll() is None and time.monotonic() >= deadline:
            proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, f"runner ended on its own ({proc.returncode}) " \
                                                f"before {n_records} records (saw {seen})"
    return seen


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted one-shot run, seed 3 (memory-transport rig)."""
    d = tmp_path_factory.mktemp("ref")
    rig = memory_rig(d)
    r = unlight(*run_args(rig, d / "S", 3))
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["complete"] and summary["frames_saved"] == 14
    return rig, d / "S", summary


def test_run_simulate_complete(reference):
    rig, S, summary = reference
    assert_consistent(S, 14)
    assert summary["reshoots"] == 0 and len(summary["per_frame_s"]) == 9
    st = load_session(S)
    assert st.header["simulate"] is True and st.header["seed"] == 3
    assert st.shots[0]["cameras"]["probe"]["width"] == 96


def test_kill9_mid_bracket_resumes_identical(reference, tmp_path, rng):
    """The headline: kill -9 mid-bracket, resume, same frames and hashes as uninterrupted."""
    rig, ref, _ = reference
    S = tmp_path / "S"
    k = int(rng.integers(12, 70))
    kill_after_records(run_args(rig, S, 3), S / "journal.jsonl", k)
    st = load_session(S)
    assert not st.complete
    r = unlight("capture", "resume", S, "--json")
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["complete"]
    assert_consistent(S, 14)
    assert content(S) == content(ref)


@pytest.mark.slow
@pytest.mark.parametrize("transports", ["memory", "virtual.toml"])
def test_kill9_at_random_points_repeatedly(tmp_path, rng, transports):
    """Two shots; the run and then each resume killed at random points, three times; the
    final session equals an uninterrupted one."""
    if transports == "memory":
        rig = memory_rig(tmp_path)
    else:
        rig = ROOT / "rigs" / "virtual.toml"
    ref = tmp_path / "ref"
    unlight(*run_args(rig, ref, 4, shots=2))
    total = (ref / "journal.jsonl").read_bytes().count(b"\n")
    S = tmp_path / "S"
    args = run_args(rig, S, 4, shots=2)
    for i in range(3):
        now = (S / "journal.jsonl").read_bytes().count(b"\n") if S.exists() else 0
        k = now + int(rng.integers(5, max(6, (total - now) // 2)))
        kill_after_records(args, S / "journal.jsonl", k)
        args = ["capture", "resume", S, "--json"]
    unlight("capture", "resume", S, "--json")
    assert_consistent(S, 28)
    assert content(S) == content(ref)
    st = load_session(S)
    assert sum(1 for n in st.notes if n.get("type") == "resume") >= 3


def test_resume_of_complete_session_shoots_nothing(reference, tmp_path):
    import shutil

    rig, ref, _ = reference
    S = tmp_path / "S"
    shutil.copytree(ref, S)
    r = unlight("capture", "resume", S, "--json")
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["complete"] and s["frames_this_run"] == 0 and s["reshoots"] == 0
    assert content(S) == content(ref)


def test_resume_removes_unfinished_downloads(reference, tmp_path):
    import shutil

    rig, ref, _ = reference
    S = tmp_path / "S"
    shutil.copytree(ref, S)
    (S / "raw" / "probe" / ".0000_09.dng.abc123.part").write_bytes(b"half a file")
    unlight("capture", "resume", S, "--json")
    assert_consistent(S, 14)


def test_field_display_and_summary(tmp_path):
    rig = memory_rig(tmp_path)
    r = unlight("capture", "run", "--rig", rig, "--out", tmp_path / "S", "--simulate",
                "--quality", "test", "--hold-ms", 5)
    err = r.stderr
    assert "session" in err and "complete" in err and "frames saved / planned" in err
    assert "14 / 14" in err
    assert "structure" in err and "probe" in err


@pytest.mark.parametrize("args,message", [
    (["capture", "resume", "/nonexistent/S"], "no journal.jsonl: not a capture session"),
    (["capture", "run", "--rig", "rigs/virtual.toml", "--out", "{tmp}/S"],
     "the rig has virtual cameras: add --simulate"),
    (["capture", "run", "--rig", "rigs/virtual.toml", "--out", "{tmp}/S", "--simulate",
      "--plan", "foggy"], "no bracket plan 'foggy' (plans: sunny, cloudy)"),
    (["capture", "run", "--rig", "rigs/nope.toml", "--out", "{tmp}/S"], "no such rig file"),
    (["capture", "run", "--rig", "rigs/virtual.toml", "--out", "{tmp}/S", "--shots", "0",
      "--simulate"], "--shots: expected at least 1"),
])
def test_cli_errors_are_one_line(tmp_path, args, message):
    r = unlight(*[a.format(tmp=tmp_path) for a in args], check=False)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("unlight: error: ") and message in lines[0], r.stderr


def test_run_refuses_an_existing_session(reference):
    rig, S, _ = reference
    r = unlight(*run_args(rig, S, 3), check=False)
    assert r.returncode == 1 and "already holds a session" in r.stderr


def test_killed_before_the_header_starts_again(tmp_path):
    """A run killed before its first record was whole: resume says to start again, and run
    accepts the directory."""
    rig = memory_rig(tmp_path)
    S = tmp_path / "S"
    S.mkdir()
    (S / "journal.jsonl").write_bytes(b'{"type": "sess')  # torn header
    r = unlight("capture", "resume", S, check=False)
    assert r.returncode == 1 and "before it wrote its first journal record" in r.stderr
    unlight(*run_args(rig, S, 3))
    assert_consistent(S, 14)
