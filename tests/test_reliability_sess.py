"""Issue 17, the session slice: corrupted or hostile session folders and RAW files end in one
line and a non-zero exit (or the documented per-frame refusal), never a traceback, never a
write outside the session or output folder, never a silent use of changed data.

Every test starts from a real session shot by ``unlight capture run --simulate`` (the virtual
cameras and shutter box over their real protocols), made once per module and copied per test,
then changed the way an attacker or a failing disk would change it.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import resource
import shutil
import signal
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibrate.exr import read_exr
from calibrate.raw import RawError, read_raw
from capture.resume import verify_session
from rigs.session import load_session
from unlight_cli import main

ROOT = Path(__file__).resolve().parents[1]
SIM_DNG = ROOT / "fixtures" / "sim" / "structure" / "frame_00.dng"


def unlight(*args, preexec_fn=None, timeout=120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "unlight_cli", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout, preexec_fn=preexec_fn)


@pytest.fixture(scope="module")
def shot_session(tmp_path_factory) -> Path:
    """One complete one-shot session of the virtual rig (memory transport), seed 3."""
    d = tmp_path_factory.mktemp("shot")
    rig = d / "rig.toml"
    rig.write_text((ROOT / "rigs" / "virtual.toml").read_text().replace('transport = "usb"',
                                                                        'transport = "memory"'))
    r = unlight("capture", "run", "--rig", rig, "--out", d / "S", "--simulate", "--seed", 3,
                "--quality", "test", "--shots", 1, "--hold-ms", 5, "--json")
    assert r.returncode == 0, r.stderr
    assert verify_session(d / "S") == []
    return d / "S"


@pytest.fixture
def session(shot_session, tmp_path) -> Path:
    s = tmp_path / "S"
    shutil.copytree(shot_session, s)
    return s


# ------------------------------------------------------------------ helpers
def records(s: Path) -> list[dict]:
    return [json.loads(line) for line in (s / "journal.jsonl").read_text().splitlines()]


def write_records(s: Path, recs: list[dict]) -> None:
    (s / "journal.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    (s / "session.json").unlink(missing_ok=True)


def line_of(recs: list[dict], pred) -> int:
    return next(i for i, r in enumerate(recs, 1) if pred(r))


def saved_rec(recs, camera, frame) -> dict:
    return next(r for r in recs if r["type"] == "saved" and r["camera"] == camera and r["frame"] == frame)


def tree(d: Path) -> dict[str, str]:
    """Every regular file under d → sha256 (what 'nothing was lost or changed' compares)."""
    return {p.relative_to(d).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


def one_line_error(r_or_err: str | subprocess.CompletedProcess, *needles: str) -> str:
    err = r_or_err if isinstance(r_or_err, str) else r_or_err.stderr
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("unlight: error:")]
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def cli(capsys, *args) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def ifd_entries(b: bytes | bytearray, off: int) -> dict[int, int]:
    """TIFF IFD at ``off`` (little-endian, as sim writes DNGs): tag → entry offset."""
    n = struct.unpack_from("<H", b, off)[0]
    return {struct.unpack_from("<H", b, off + 2 + 12 * i)[0]: off + 2 + 12 * i for i in range(n)}


def ifd0(b) -> dict[int, int]:
    assert b[:2] == b"II"
    return ifd_entries(b, struct.unpack_from("<I", b, 4)[0])


def set_exposure_time(path: Path, num: int, den: int) -> None:
    """Rewrite the EXIF ExposureTime rational of a DNG in place."""
    b = bytearray(path.read_bytes())
    exif_off = struct.unpack_from("<I", b, ifd0(b)[0x8769] + 8)[0]
    e = ifd_entries(b, exif_off)[0x829A]
    struct.pack_into("<II", b, struct.unpack_from("<I", b, e + 8)[0], num, den)
    path.write_bytes(bytes(b))


def rehash(s: Path, camera: str, frame: int) -> None:
    """Journal the file as it is now (a camera that wrote it so: the sha256 matches)."""
    recs = records(s)
    rec = saved_rec(recs, camera, frame)
    data = (s / rec["file"]).read_bytes()
    rec["sha256"], rec["size"] = hashlib.sha256(data).hexdigest(), len(data)
    write_records(s, recs)


# ------------------------------------------------------------------ 1. camera ids
@pytest.mark.parametrize("hostile", ["../../X", "/tmp/unlight-hostile-X", "a/b", ".."])
def test_hostile_camera_id_refused_nothing_written(session, tmp_path, capsys, hostile):
    recs = records(session)
    for r in recs:
        if r.get("camera") == "structure":
            r["camera"] = hostile
    write_records(session, recs)
    before = tree(tmp_path)
    out = tmp_path / "deep" / "er" / "OUT"
    code, _, err = cli(capsys, "calibrate", "session", session, "-o", out)
    assert code == 1
    one_line_error(err, "journal.jsonl: line", "bad camera id", repr(hostile))
    assert tree(tmp_path) == before and not Path("/tmp/unlight-hostile-X").exists()
    r = unlight("capture", "resume", session)
    assert r.returncode == 1
    one_line_error(r, "bad camera id")
    assert tree(tmp_path) == before


def test_output_through_a_symlink_outside_out_refused(session, tmp_path, capsys):
    out, elsewhere = tmp_path / "OUT", tmp_path / "elsewhere"
    (out / "hdr").mkdir(parents=True)
    elsewhere.mkdir()
    (out / "hdr" / "structure").symlink_to(elsewhere)
    code, _, err = cli(capsys, "calibrate", "session", session, "-o", out, "--no-lighting")
    assert code == 0  # the probe bracket still merged
    assert "outside the output folder" in err and "Traceback" not in err
    assert list(elsewhere.iterdir()) == []
    summary = json.loads((out / "calibration.json").read_text())
    assert not summary["shots"]["0000"]["structure"]["ok"]
    assert summary["shots"]["0000"]["probe"]["ok"]


# ------------------------------------------------------------------ 2. saved.file == raw_path()
@pytest.mark.parametrize("where", ["outside", "other_frame", "absolute"])
def test_saved_file_must_be_its_raw_path(session, tmp_path, capsys, where):
    genuine = session / "raw" / "structure" / "0000_01.dng"
    outside = tmp_path / "outside.dng"
    shutil.copy(genuine, outside)
    recs = records(session)
    rec = saved_rec(recs, "structure", 1)
    rec["file"] = {"outside": "../outside.dng", "other_frame": "raw/structure/0000_02.dng",
                   "absolute": str(outside)}[where]
    rec["sha256"] = hashlib.sha256(outside.read_bytes()).hexdigest()
    write_records(session, recs)
    n = line_of(recs, lambda r: r is rec)
    before = tree(session)
    r = unlight("capture", "resume", session)
    assert r.returncode == 1
    one_line_error(r, f"journal.jsonl: line {n} (saved)", "'raw/structure/0000_01.dng'")
    assert tree(session) == before and genuine.is_file()  # nothing moved into quarantine
    assert not (session / "quarantine").exists()
    code, _, err = cli(capsys, "calibrate", "session", session, "-o", tmp_path / "OUT")
    assert code == 1
    one_line_error(err, f"line {n} (saved)")


# ------------------------------------------------------------------ 3. sha256 verified per frame
def test_flipped_bit_refused_per_frame_rest_merges(session, tmp_path, capsys):
    p = session / "raw" / "structure" / "0000_02.dng"
    b = bytearray(p.read_bytes())
    b[-100] ^= 0x01  # one bit of pixel data
    p.write_bytes(bytes(b))
    out = tmp_path / "OUT"
    code, _, err = cli(capsys, "calibrate", "session", session, "-o", out, "--no-lighting")
    assert code == 0 and "Traceback" not in err
    assert "failed: shot 0 structure: raw/structure/0000_02.dng: sha256 differs from the journal" in err
    summary = json.loads((out / "calibration.json").read_text())
    e = summary["shots"]["0000"]["structure"]
    assert e["ok"] and [f["file"] for f in e["skipped_frames"]] == ["raw/structure/0000_02.dng"]
    assert len(e["frames"]) == 4 and not any(f["file"].endswith("0000_02.dng") for f in e["frames"])
    assert any(f.get("frame") == 2 and "sha256" in f["error"] for f in summary["failures"])


def test_truncated_file_refused_by_size(session, tmp_path, capsys):
    p = session / "raw" / "probe" / "0000_04.dng"
    p.write_bytes(p.read_bytes()[:-10])
    code, _, err = cli(capsys, "calibrate", "session", session, "-o", tmp_path / "OUT", "--no-lighting")
    assert code == 0 and "raw/probe/0000_04.dng: " in err and "the journal says" in err


# ------------------------------------------------------------------ 4. exposure values
def test_absurd_exif_exposure_refused_not_merged(session, tmp_path, capsys):
    p = session / "raw" / "structure" / "0000_01.dng"
    set_exposure_time(p, 1, 4294967295)
    rehash(session, "structure", 1)  # the camera wrote it so: the hash matches
    with pytest.raises(RawError, match=r"exposure time 1/4294967295 s \(exif\) is outside"):
        read_raw(p)
    out = tmp_path / "OUT"
    code, _, err = cli(capsys, "calibrate", "session", session, "-o", out, "--no-lighting")
    assert code == 0 and "Traceback" not in err
    assert "0000_01.dng" in err and "1/4294967295" in err
    summary = json.loads((out / "calibration.json").read_text())
    e = summary["shots"]["0000"]["structure"]
    assert e["ok"] and len(e["frames"]) == 4 and len(e["skipped_frames"]) == 1
    img, _ = read_exr(out / e["file"])
    assert np.isfinite(img).all() and np.abs(img).max() < 1e6  # sunlit scene: ~10^4; not ±3.7e11


def test_exif_exposure_contradicting_the_journal_refused(session, tmp_path, capsys):
    p = session / "raw" / "structure" / "0000_03.dng"  # journaled 1/60 s
    set_exposure_time(p, 1, 2)
    rehash(session, "structure", 3)
    out = tmp_path / "OUT"
    code, _, err = cli(capsys, "calibrate", "session", session, "-o", out, "--no-lighting")
    assert code == 0
    assert "raw/structure/0000_03.dng: EXIF ExposureTime 1/2 s disagrees with the journal's reported 1/60 s" in err
    e = json.loads((out / "calibration.json").read_text())["shots"]["0000"]["structure"]
    assert e["ok"] and len(e["frames"]) == 4


def test_unverifiable_exposure_ratio_is_a_warning(session, tmp_path, capsys):
    out = tmp_path / "OUT"
    code, _, err = cli(capsys, "calibrate", "session", session, "-o", out, "--no-lighting")
    assert code == 0
    summary = json.loads((out / "calibration.json").read_text())
    # the tiny test images leave the ends of the brackets without enough overlap to measure
    warned = {w["camera"]: w["warning"] for w in summary["warnings"]}
    assert "exposure not verified for" in warned["structure"] and "0000_00.dng (1/4000 s)" in warned["structure"]
    assert "warning: shot 0 structure: exposure not verified" in err


# ------------------------------------------------------------------ corrupted session files
def _mutate(kind: str, recs: list[dict]) -> tuple[int, str]:
    """Change one record as the issue lists; returns (its line, what the message names)."""
    if kind == "type_list":
        r = next(r for r in recs if r["type"] == "saved")
        r["type"] = ["saved"]
        return recs.index(r) + 1, "unknown record type ['saved']"
    if kind == "saved_without_file":
        r = next(r for r in recs if r["type"] == "saved")
        del r["file"]
        return recs.index(r) + 1, "missing 'file'"
    if kind == "camera_without_camera":
        r = next(r for r in recs if r["type"] == "camera")
        del r["camera"]
        return recs.index(r) + 1, "(camera): missing 'camera'"
    if kind == "shot_zero":
        r = next(r for r in recs if r["type"] == "shot")
        r["shot"] = "zero"
        return recs.index(r) + 1, "'shot' must be an integer >= 0, got 'zero'"
    if kind == "frame_shot_zero":
        r = next(r for r in recs if r["type"] == "planned")
        r["shot"] = "zero"
        return recs.index(r) + 1, "'shot' must be an integer >= 0, got 'zero'"
    if kind == "rig_list":
        recs[0]["rig"] = [1, 2]
        return 1, "'rig' must be an object"
    if kind == "seed_abc":
        recs[0]["seed"] = "abc"
        return 1, "'seed' must be an integer, got 'abc'"
    if kind == "requested_nd_text":
        r = next(r for r in recs if r["type"] == "planned")
        r["requested"]["nd"] = "dark"
        return recs.index(r) + 1, "'nd' must be a finite number >= 0"
    if kind == "record_not_object":
        recs[3] = [1, 2, 3]
        return 4, "corrupt journal record"
    raise AssertionError(kind)


KINDS = ["type_list", "saved_without_file", "camera_without_camera", "shot_zero", "frame_shot_zero",
         "rig_list", "seed_abc", "requested_nd_text", "record_not_object"]


@pytest.mark.parametrize("kind", KINDS)
def test_wrong_shaped_record_is_one_line_naming_file_and_line(session, tmp_path, capsys, kind):
    recs = records(session)
    line, what = _mutate(kind, recs)
    write_records(session, recs)
    before = tree(session)
    where = f"{session / 'journal.jsonl'}: line {line}"
    r = unlight("capture", "resume", session)
    assert r.returncode == 1
    one_line_error(r, where, what)
    code, _, err = cli(capsys, "calibrate", "session", session, "-o", tmp_path / "OUT")
    assert code == 1
    one_line_error(err, where, what)
    assert tree(session) == before


def test_session_json_alone_with_a_hostile_file_refused(session, capsys, tmp_path):
    doc = json.loads((session / "session.json").read_text())
    doc["shots"][0]["frames"][0]["file"] = "../../etc/passwd"
    (session / "session.json").write_text(json.dumps(doc))
    (session / "journal.jsonl").unlink()
    code, _, err = cli(capsys, "calibrate", "session", session, "-o", tmp_path / "OUT")
    assert code == 1
    one_line_error(err, "session.json: shots[0].frames[0]", "'file' must be")


@pytest.mark.parametrize("line", ["[" * 100_000 + "]" * 100_000, '{"type": "note", "n": ' + "9" * 5000 + "}"])
def test_deeply_nested_or_huge_number_line_is_corrupt(session, capsys, tmp_path, line):
    j = session / "journal.jsonl"
    lines = j.read_text().splitlines(True)
    j.write_text("".join(lines[:5]) + line + "\n" + "".join(lines[5:]))
    code, _, err = cli(capsys, "calibrate", "session", session, "-o", tmp_path / "OUT")
    assert code == 1
    one_line_error(err, "journal.jsonl: line 6: corrupt journal record")


def test_journal_fifo_refused_not_hung(session, capsys, tmp_path):
    (session / "journal.jsonl").unlink()
    os.mkfifo(session / "journal.jsonl")
    code, _, err = cli(capsys, "calibrate", "session", session, "-o", tmp_path / "OUT")
    assert code == 1
    one_line_error(err, "journal.jsonl: not a regular file")


# ------------------------------------------------------------------ disks that refuse writes
def _partial(session: Path, keep_lines: int = 40) -> None:
    """Cut the journal as a kill -9 would have (whole records only)."""
    lines = (session / "journal.jsonl").read_text().splitlines(True)
    (session / "journal.jsonl").write_text("".join(lines[:keep_lines]))
    (session / "session.json").unlink()


def _without_dac_override() -> None:
    """preexec: drop CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH and CAP_FOWNER from the bounding set,
    so that the command (even as root, as the tests run) honours file permissions."""
    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (1, 2, 3):
        if libc.prctl(24, cap, 0, 0, 0) != 0:  # PR_CAPBSET_DROP
            raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")


def _can_drop_caps() -> bool:
    r = subprocess.run([sys.executable, "-c", "pass"], preexec_fn=_without_dac_override,
                       capture_output=True)
    return r.returncode == 0


def test_read_only_session_folder_one_line_nothing_changed(session):
    _partial(session)
    if os.geteuid() == 0 and not _can_drop_caps():
        pytest.skip("root without CAP_SETPCAP: file permissions cannot be enforced")
    before = tree(session)
    modes = []
    for root, dirs, files in os.walk(session):
        modes.append((root, os.stat(root).st_mode))
        os.chmod(root, 0o555)
        for f in files:
            os.chmod(os.path.join(root, f), 0o444)
    try:
        r = unlight("capture", "resume", session, "--json", preexec_fn=_without_dac_override)
    finally:
        for root, mode in reversed(modes):
            os.chmod(root, mode)
    assert r.returncode == 1
    one_line_error(r, str(session), "Permission denied")
    assert tree(session) == before


def test_full_disk_during_resume_one_line_then_resumable(session):
    """A file-size limit (EFBIG: what ENOSPC looks like to the journal: a write that fails)
    stops resume at its first journal append; once lifted, resume finishes the session."""
    _partial(session)
    journal = session / "journal.jsonl"
    whole_before = journal.read_bytes()
    limit = len(whole_before) + 20

    def small_disk() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    r = unlight("capture", "resume", session, "--json", preexec_fn=small_disk)
    assert r.returncode == 1
    one_line_error(r, "journal.jsonl: cannot append to the journal: File too large",
                   f"unlight capture resume {session}")
    assert journal.read_bytes().startswith(whole_before)  # every whole record kept
    r = unlight("capture", "resume", session, "--json")
    assert r.returncode == 0, r.stderr
    st = load_session(session)
    assert st.complete and verify_session(session, st) == [] and len(st.saved()) == 14


# ------------------------------------------------------------------ RAW
def test_calibration_illuminant_count_zero(tmp_path):
    b = bytearray(SIM_DNG.read_bytes())
    e = ifd0(b)[0xC65A]
    struct.pack_into("<I", b, e + 4, 0)  # CalibrationIlluminant1 with no values
    p = tmp_path / "f.dng"
    p.write_bytes(bytes(b))
    fr = read_raw(p)  # was IndexError; an empty tag counts as absent
    assert "DNG ColorMatrix1 (D65)" not in fr.color_matrix_source


@pytest.mark.parametrize("pattern,message", [
    ([2, 1] + [0] * 14, r"unsupported CFA layout \(LibRaw filters: 6\)"),  # rawpy NotImplementedError
    ([0, 1, 2, 1, 1, 2, 1, 0] * 2, r"CFA pattern 4×4 .* not supported"),
    ([1] + [0] * 15, r"CFA pattern 16×16 .* not supported"),
])
def test_cfa_layouts_refused(tmp_path, pattern, message):
    b = bytearray(SIM_DNG.read_bytes())
    tags = ifd0(b)
    struct.pack_into("<HH", b, tags[0x828D] + 8, 4, 4)  # CFARepeatPatternDim 4×4
    struct.pack_into("<II", b, tags[0x828E] + 4, 16, len(b))  # CFAPattern: 16 bytes at the end
    b += bytes(pattern)
    p = tmp_path / "f.dng"
    p.write_bytes(bytes(b))
    with pytest.raises(RawError, match=message):
        read_raw(p)


def test_fuzz_found_dng_mutation(tmp_path):
    """tests/test_fuzz.py::test_mutated_dng, flips=[(1236, 136), (230, 136), (223, 223)]: the
    CFAPattern count and the repeat dimensions destroyed (LibRaw then reads past the file,
    which raised NotImplementedError 'filters: N' depending on its state)."""
    for header_only in (True, False):
        blob = bytearray(SIM_DNG.read_bytes())
        span = 4096 if header_only else len(blob)
        for off, val in [(1236, 136), (230, 136), (223, 223)]:
            blob[off % span] = val
        p = tmp_path / "m.dng"
        p.write_bytes(bytes(blob))
        for _ in range(3):
            with pytest.raises(RawError):
                read_raw(p)
