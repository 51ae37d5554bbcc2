"""A field laptop's install: only the core dependencies, and capture still works.

The test builds a virtual environment (no system site-packages) holding unlight installed
from this checkout with its core dependencies only — no Mitsuba, OpenEXR, OpenCV or SciPy —
and runs, through the installed ``unlight`` entry point, ``unlight rig check`` and a whole
simulated capture: the virtual rig then photographs the procedural test pattern
(:mod:`sim.pattern`), says so once on stderr, and writes real DNG frames.

The environment is cached under ``$UNLIGHT_CACHE/core-venv`` (default
``~/.cache/unlight/core-venv``), keyed by a hash of pyproject.toml, the Python version and
this checkout's path; the checkout is installed editable, so the cached environment runs the
code as it is now. Building it the first time takes pip half a minute.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from rigs.model import load_rig

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("mitsuba", "drjit", "OpenEXR", "cv2", "scipy", "matplotlib", "exifread", "jsonschema")


def _cache_root() -> Path:
    base = os.environ.get("UNLIGHT_CACHE")
    return Path(base) if base else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "unlight"


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return env


def _core_venv() -> Path:
    """The cached core-only environment (built under a lock when missing or stale)."""
    h = hashlib.sha256((ROOT / "pyproject.toml").read_bytes())
    h.update(f"{sys.version_info[:3]}|{ROOT}".encode())
    venv = _cache_root() / "core-venv" / h.hexdigest()[:16]
    ready = venv / ".unlight-core-ready"
    venv.parent.mkdir(parents=True, exist_ok=True)
    with open(venv.parent / f"{venv.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another test run may be building the same one
        if not ready.is_file():
            shutil.rmtree(venv, ignore_errors=True)  # a build that died half-way
            subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, env=_env())
            r = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet",
                                "-e", str(ROOT)], capture_output=True, text=True, env=_env(),
                               timeout=900, check=False)
            assert r.returncode == 0, f"pip install of the core failed:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
            ready.write_text("ok\n")
    return venv


def test_capture_runs_simulated_with_only_the_core_installed(tmp_path):
    venv = _core_venv()
    py, unlight = venv / "bin" / "python", venv / "bin" / "unlight"
    env = {**_env(), "UNLIGHT_CACHE": str(tmp_path / "cache")}
    # it really is a core-only environment, and unlight comes from this checkout
    probe = ("import importlib.util, json, unlight_cli; print(json.dumps({'file': unlight_cli.__file__, "
             f"'heavy': [m for m in {HEAVY!r} if importlib.util.find_spec(m)]}}))")
    r = subprocess.run([str(py), "-c", probe], capture_output=True, text=True, env=env, cwd=tmp_path,
                       check=False)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["heavy"] == []
    assert Path(info["file"]).resolve() == ROOT / "unlight_cli.py"

    r = subprocess.run([str(unlight), "rig", "check", str(ROOT / "rigs" / "virtual.toml")],
                       capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120, check=False)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-2000:])
    assert "virtual" in r.stdout

    session = tmp_path / "S"
    r = subprocess.run([str(unlight), "capture", "run", "--rig", str(ROOT / "rigs" / "virtual.toml"),
                        "--simulate", "--out", str(session), "--shots", "1", "--quick", "--quiet"],
                       capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300, check=False)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-2000:])
    assert r.stderr.count("procedural test pattern") == 1
    assert "Mitsuba and OpenEXR are not installed" in r.stderr
    rig = load_rig(ROOT / "rigs" / "virtual.toml")
    plan = rig.plan(rig.plan_names[0])  # capture run's default: the rig's first plan
    for spec in rig.cameras:
        dngs = sorted((session / "raw" / spec.id).glob("0000_*.dng"))
        assert len(dngs) == plan[spec.id].frames, (spec.id, dngs)
        for p in dngs:
            head = p.read_bytes()[:4]
            assert head in (b"II*\x00", b"MM\x00*") and p.stat().st_size > 10_000, p
    records = [json.loads(line) for line in (session / "journal.jsonl").read_text().splitlines()]
    started = [r for r in records if r.get("type") == "shot" and "started" in r]
    assert len(started) == 1 and started[0]["radiance"] == "test pattern"  # the fallback is recorded

    # a stage whose extra is missing says which extra to install, in one line
    r = subprocess.run([str(unlight), "calibrate", "session", str(session), "-o", str(tmp_path / "cal")],
                       capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120, check=False)
    assert r.returncode == 1, (r.stdout[-2000:], r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install 'unlight[calibrate]'" in lines[0], r.stderr
