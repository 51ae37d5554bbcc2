"""Resume an interrupted capture session from its journal.

A run stopped by a crash, ``kill -9``, a pulled cable or a full card leaves a journal that is
valid up to its last whole record (:mod:`rigs.session` trims a torn tail) and, at worst,
temporary ``.part`` files of a download that never finished (:func:`rigs.atomic.atomic_open`
renames only complete files). :func:`prepare_resume` checks and tidies the directory and
returns what the runner needs to continue: the rig (from the journal's own copy of the rig
file), the plan, the number of shots and how the run was wired (real devices or
``--simulate`` with its seed). The runner then skips saved frames, downloads matched ones
still on the camera and shoots the rest again, marked as reshoots.

Public objects
--------------
- :func:`prepare_resume` → :class:`ResumeInfo`
- :func:`verify_session` — every saved frame's file exists with its journaled size and sha256,
  no two frames share a file, no file under ``raw/`` is unaccounted for
- :func:`sweep_partials`, :func:`quarantine_orphans`
"""

from __future__ import annotations

import os
import shutil
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rigs.errors import RigError, SessionError
from rigs.model import Rig, parse_rig
from rigs.session import JOURNAL, SessionState, load_session, read_journal

from capture.hashing import sha256_file


@dataclass
class ResumeInfo:
    rig: Rig
    rig_toml: str
    plan: str
    shots: int
    header: dict[str, Any]
    state: SessionState
    partials_removed: list[str]

    @property
    def simulate(self) -> bool:
        return bool(self.header.get("simulate"))


def sweep_partials(session_dir: str | os.PathLike) -> list[str]:
    """Remove the temporary files of interrupted atomic writes (``.<name>.*.part``)."""
    d = Path(session_dir)
    removed = []
    try:
        for p in sorted((d / "raw").rglob(".*.part")) if (d / "raw").is_dir() else []:
            p.unlink()
            removed.append(str(p.relative_to(d)))
        for p in sorted(d.glob(".*.part")):
            p.unlink()
            removed.append(str(p.relative_to(d)))
    except OSError as exc:  # a read-only folder: nothing of value was touched
        raise SessionError(_write_error(d, exc, "remove an unfinished download")) from None
    return removed


def _write_error(d: Path, exc: OSError, doing: str) -> str:
    """One line for a session folder that cannot be written (read-only, full disk)."""
    name = f"{exc.filename}: " if exc.filename else ""
    return (f"{d}: cannot {doing}: {name}{exc.strerror or exc}; nothing was lost: make the "
            f"folder writable (or free space), then resume again")


def _referenced(state: SessionState) -> dict[str, tuple[int, int, str]]:
    out: dict[str, tuple[int, int, str]] = {}
    for fs in state.frames.values():
        if fs.state.on_disk and fs.file:
            out[fs.file] = fs.key
    return out


def verify_session(session_dir: str | os.PathLike, state: SessionState | None = None, *,
                   check_hashes: bool = True) -> list[str]:
    """Problems with a session directory (empty list: consistent).

    Checks: every saved frame's file exists, has its journaled size and sha256; no two frames
    name one file; no file under ``raw/`` that no saved frame names (an orphan).
    """
    d = Path(session_dir)
    state = state or load_session(d)
    problems = []
    seen: dict[str, tuple] = {}
    for fs in sorted(state.frames.values(), key=lambda f: f.key):
        if not fs.state.on_disk:
            continue
        if not fs.file:
            problems.append(f"frame {fs.key}: saved without a file name")
            continue
        if fs.file in seen:
            problems.append(f"frame {fs.key}: file {fs.file} also belongs to frame {seen[fs.file]}")
        seen[fs.file] = fs.key
        p = d / fs.file
        if not p.is_file():
            problems.append(f"frame {fs.key}: {fs.file} is missing")
            continue
        if check_hashes:
            try:
                digest, size = sha256_file(p)
            except OSError as exc:
                problems.append(f"frame {fs.key}: {fs.file} cannot be read: {exc.strerror or exc}")
                continue
            if size != fs.size:
                problems.append(f"frame {fs.key}: {fs.file} has {size} bytes, journal says {fs.size}")
            elif digest != fs.sha256:
                problems.append(f"frame {fs.key}: {fs.file} sha256 differs from the journal")
    raw = d / "raw"
    if raw.is_dir():
        for p in sorted(raw.rglob("*")):
            if p.is_file():
                rel = p.relative_to(d).as_posix()
                if rel not in seen:
                    problems.append(f"{rel}: not a saved frame of the session (orphan)")
    return problems


def quarantine_orphans(session_dir: str | os.PathLike, state: SessionState) -> list[str]:
    """Move files under ``raw/`` that no saved frame names to ``quarantine/`` (never delete
    image data: a human decides). Returns their old relative paths."""
    d = Path(session_dir)
    ref = _referenced(state)
    moved: list[str] = []
    raw = d / "raw"
    if not raw.is_dir():
        return moved
    for p in sorted(raw.rglob("*")):
        if p.is_file():
            rel = p.relative_to(d).as_posix()
            if rel not in ref:
                dest = d / "quarantine" / rel
                try:
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    shutil.move(str(p), str(dest))
                except OSError as exc:  # the file stays where it was
                    raise SessionError(_write_error(d, exc, f"move {rel} into quarantine/")) from None
                moved.append(rel)
    return moved


def prepare_resume(session_dir: str | os.PathLike) -> ResumeInfo:
    """Read and tidy an interrupted session; what the runner needs to continue it.

    Raises
    ------
    SessionError
        Not a session, a journal without the rig it was shot with, or a saved frame whose
        file is missing or differs from the journal (capture never causes that: someone
        changed the directory; nothing is overwritten).
    """
    d = Path(session_dir)
    if not (d / JOURNAL).is_file():
        raise SessionError(f"{d}: no {JOURNAL}: not a capture session (or not started)")
    if not read_journal(d / JOURNAL)[0]:
        raise SessionError(f"{d}: the run was stopped before it wrote its first journal record; "
                           f"start it again with `unlight capture run … --out {d}`")
    state = load_session(d)
    h = state.header
    text = h.get("rig_toml")
    if not isinstance(text, str):
        raise SessionError(f"{d / JOURNAL}: the session header has no copy of the rig (rig_toml)")
    try:
        rig = parse_rig(tomllib.loads(text), source=f"{d / JOURNAL}:rig",
                        base_dir=Path(h["rig_dir"]) if h.get("rig_dir") else None)
    except (tomllib.TOMLDecodeError, RigError) as exc:
        raise SessionError(f"{d / JOURNAL}: the rig in the session header is invalid: {exc}") from None
    partials = sweep_partials(d)
    problems = [p for p in verify_session(d, state) if "orphan" not in p]
    if problems:
        raise SessionError(f"{d}: {problems[0]} (and {len(problems) - 1} more problems); "
                           f"the session directory was changed outside unlight")
    plan = h.get("plan")
    shots = h.get("shots")
    if not isinstance(plan, str) or not isinstance(shots, int):
        raise SessionError(f"{d / JOURNAL}: the session header lacks plan/shots")
    return ResumeInfo(rig, text, plan, shots, h, state, partials)
