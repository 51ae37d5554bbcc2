"""Hostile files (issue 17): rig files, scene.json, meshes, cameras, sun files, output folders
and option values an attacker (or an accident) hands the toolkit. Every case is a real file on
disk (``/dev/zero``, a FIFO made with ``os.mkfifo``, nested documents written here) through the
real entry point, and ends in one line naming the file, key or option, with a non-zero exit."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rigs.errors import RigError, UnlightError
from rigs.model import load_rig, preset_path

ROOT = Path(__file__).resolve().parents[1]
DEV_ZERO = Path("/dev/zero")
needs_dev_zero = pytest.mark.skipif(not DEV_ZERO.exists(), reason="no /dev/zero")
needs_fifo = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no os.mkfifo")


def _cli(*argv: str, timeout: float = 120, env: dict | None = None) -> subprocess.CompletedProcess:
    """``python -m unlight_cli ARGV`` in a child (a hang fails by the generous timeout)."""
    return subprocess.run([sys.executable, "-m", "unlight_cli", *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, **(env or {})})


def _one_line(r: subprocess.CompletedProcess, code: int, *needles: str) -> str:
    err = r.stderr.strip()
    assert r.returncode == code, (r.returncode, r.stdout[-2000:], err[-2000:])
    assert "Traceback" not in err and len(err.splitlines()) == 1, err[-2000:]
    for n in needles:
        assert n in err, (n, err)
    return err


def _rig_text(intrinsics: str | None = None) -> str:
    text = preset_path("virtual").read_text()
    if intrinsics is not None:
        # the first camera table gains an intrinsics key
        i = text.index("[[camera]]") + len("[[camera]]\n")
        text = text[:i] + f"intrinsics = {json.dumps(intrinsics)}\n" + text[i:]
    return text


# ------------------------------------------------------------------ rig files
@needs_dev_zero
def test_rig_check_dev_zero_is_refused_without_reading():
    r = _cli("rig", "check", "/dev/zero", timeout=60)
    _one_line(r, 1, "/dev/zero", "not a regular file")


@needs_fifo
def test_rig_check_fifo_does_not_hang(tmp_path):
    fifo = tmp_path / "rig.toml"
    os.mkfifo(fifo)
    r = _cli("rig", "check", str(fifo), timeout=60)
    _one_line(r, 1, str(fifo), "FIFO")


def test_rig_too_large_is_refused(tmp_path):
    from rigs.files import MAX_RIG_BYTES

    p = tmp_path / "big.toml"
    with open(p, "wb") as f:
        f.truncate(MAX_RIG_BYTES + 1)
    with pytest.raises(RigError, match="byte limit"):
        load_rig(p)


@pytest.mark.parametrize("text", ["a = " + "[" * 100_000 + "]" * 100_000,
                                  "a = " + "{b = " * 5000 + "1" + "}" * 5000])
def test_rig_nested_toml_is_one_line(tmp_path, text):
    p = tmp_path / "nested.toml"
    p.write_text(text)
    r = _cli("rig", "check", str(p))
    _one_line(r, 1, str(p), "nested too deeply")


def test_rig_huge_integer_is_one_line(tmp_path):
    p = tmp_path / "digits.toml"
    p.write_text('name = "x"\nseed = ' + "9" * 5000 + "\n")
    with pytest.raises(RigError, match="digits.toml"):
        load_rig(p)


@needs_dev_zero
def test_rig_intrinsics_dev_zero_is_refused_by_rig_check(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text(_rig_text("/dev/zero"))
    r = _cli("rig", "check", str(p), timeout=60)
    _one_line(r, 1, str(p), "camera[0].intrinsics", "/dev/zero", "not a regular file")


def test_rig_intrinsics_must_be_a_camera_json(tmp_path):
    (tmp_path / "cam.json").write_text('{"width": 4}')
    p = tmp_path / "rig.toml"
    p.write_text(_rig_text("cam.json"))  # relative to the rig file's folder
    with pytest.raises(RigError, match=r"camera\[0\]\.intrinsics: .*cam.json"):
        load_rig(p)


def test_rig_intrinsics_not_written_yet_is_a_note(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text(_rig_text("cameras/later.json"))
    assert load_rig(p).cameras[0].intrinsics == "cameras/later.json"
    r = _cli("rig", "check", str(p))
    assert r.returncode == 0 and "does not exist yet" in r.stderr
