"""CLI smoke tests: every sub-command's --help works; errors are one line, exit non-zero."""

from __future__ import annotations

import subprocess
import sys

import pytest

from unlight_cli import build_parser, main

COMMANDS = [
    [], ["rig"], ["rig", "check"], ["capture"], ["capture", "devices"], ["capture", "run"],
    ["capture", "resume"], ["capture", "shoot"], ["calibrate"], ["calibrate", "hdr"],
    ["calibrate", "session"], ["calibrate", "lighting"], ["solve"], ["relight"], ["sim"],
    ["sim", "camera"], ["sim", "shutterbox"], ["sim", "bracket"], ["demo"],
]


@pytest.mark.parametrize("cmd", COMMANDS, ids=[" ".join(c) or "unlight" for c in COMMANDS])
def test_help(cmd, capsys):
    with pytest.raises(SystemExit) as exc:
        main(cmd + ["--help"])
    assert exc.value.code == 0
    assert "usage: unlight" in capsys.readouterr().out


def test_rig_check_good(capsys, repo_root):
    assert main(["rig", "check", str(repo_root / "rigs" / "parthenon.toml")]) == 0
    out = capsys.readouterr().out
    assert "parthenon-2004" in out and "mirror" in out


def test_rig_check_bad_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[[camera]]\nid = "a"\nrole = "structure"\nconnection = "ptp-usb"\n'
                   'usb_vendor = "04a9"\nusb_product = "3294"\ntrigger = "usb"\n')
    assert main(["rig", "check", str(bad)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith("unlight: error: ")
    assert "camera[0].trigger: expected 'ptp' or 'shutterbox:<n>', got 'usb'" in err


def test_console_script_runs(repo_root):
    r = subprocess.run([sys.executable, "-m", "unlight_cli", "rig", "check", "--json",
                        str(repo_root / "rigs" / "virtual.toml")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert '"name": "virtual"' in r.stdout


def test_parser_lists_every_stage():
    text = build_parser().format_help()
    for name in ("rig", "capture", "calibrate", "solve", "relight", "sim", "demo"):
        assert name in text
