"""Fuzzing: every parser of outside bytes either parses or raises its one-line error.

h11's fuzz invariant (STYLE.md, "Tests"): arbitrary input, whole or byte by byte, parses or
raises the layer's error, nothing else — no TypeError, KeyError, IndexError, RecursionError,
no hang. Targets: the PTP/IP and USB container stream parsers (events come from the same
parsers), the PTP datasets, the session journal and its rebuild, the DNG/RAW reader on
mutated real DNGs, the rig loader, the scene loader.

The default run is a short budget (``UNLIGHT_FUZZ_EXAMPLES``, default 60 examples per
target); ``benchmarks/bench_fuzz.py`` runs the long budget. Each crash found becomes a
named regression test in the module of the code it broke.
"""

from __future__ import annotations

import json
import os
import string
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rigs.errors import UnlightError

N = int(os.environ.get("UNLIGHT_FUZZ_EXAMPLES", "60"))
FUZZ = settings(max_examples=N, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.data_too_large])
ROOT = Path(__file__).resolve().parents[1]

# JSON values with a bias toward the shapes our files use
_scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**40, 2**40),
                     st.floats(allow_nan=True, allow_infinity=True),
                     st.text(string.printable, max_size=12),
                     st.sampled_from(["saved", "planned", "fired", "camera", "shot", "header",
                                      "../../x", "/etc/passwd", "1/125", "structure", "probe"]))
_keys = st.one_of(st.sampled_from(["type", "shot", "frame", "camera", "file", "sha256", "size",
                                   "rig", "seed", "id", "state", "requested", "reported",
                                   "handle", "cameras", "session", "mesh", "texture", "photos",
                                   "image", "lighting", "env", "sun", "width", "height", "K",
                                   "world_from_camera", "bsdf", "mask", "name", "role"]),
                  st.text(string.ascii_lowercase, min_size=1, max_size=6))
json_values = st.recursive(_scalars, lambda kids: st.one_of(
    st.lists(kids, max_size=4), st.dictionaries(_keys, kids, max_size=6)), max_leaves=24)


def _pieces(data: bytes, cuts: list[int]) -> list[bytes]:
    cuts = sorted({c % (len(data) + 1) for c in cuts})
    out, prev = [], 0
    for c in cuts + [len(data)]:
        out.append(data[prev:c])
        prev = c
    return out


def _drain(parser, pieces, limit=10_000):
    from capture.ptp.session import NEED_DATA

    n = 0
    for p in pieces:
        parser.receive_data(p)
        while parser.next_event() is not NEED_DATA:
            n += 1
            assert n < limit, "parser produced events without consuming input"


# ------------------------------------------------------------------ PTP wire parsers
@FUZZ
@given(st.binary(max_size=400), st.lists(st.integers(0, 400), max_size=6))
def test_usb_container_parser(data, cuts):
    from capture.errors import PtpRemoteError
    from capture.ptp.session import UsbFraming

    try:
        _drain(UsbFraming.parser(), _pieces(data, cuts))
    except PtpRemoteError:
        pass


@FUZZ
@given(st.binary(max_size=400), st.lists(st.integers(0, 400), max_size=6))
def test_ptpip_parser(data, cuts):
    from capture.errors import PtpRemoteError
    from capture.ptp.ptpip import PtpIpFraming

    try:
        _drain(PtpIpFraming.parser(), _pieces(data, cuts))
    except PtpRemoteError:
        pass


@FUZZ
@given(st.binary(max_size=300))
def test_ptp_datasets(data):
    from capture.errors import PtpRemoteError
    from capture.ptp import codec

    for name in ("DeviceInfo", "ObjectInfo", "StorageInfo", "DevicePropDesc"):
        try:
            getattr(codec, name).from_bytes(data)
        except PtpRemoteError:
            pass


# ------------------------------------------------------------------ session journal
def _write_session(d: Path, records: list) -> None:
    d.mkdir(parents=True, exist_ok=True)
    with open(d / "journal.jsonl", "w", encoding="utf-8") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")


@FUZZ
@given(st.lists(json_values, max_size=6))
def test_journal_records_of_any_shape(tmp_path_factory, records):
    from rigs.session import load_session

    d = tmp_path_factory.mktemp("s")
    _write_session(d, records)
    try:
        load_session(d)
    except UnlightError:
        pass


@FUZZ
@given(st.binary(max_size=300))
def test_journal_bytes(tmp_path_factory, data):
    from rigs.session import load_session

    d = tmp_path_factory.mktemp("s")
    (d / "journal.jsonl").write_bytes(data)
    try:
        load_session(d)
    except UnlightError:
        pass


# ------------------------------------------------------------------ DNG / RAW reader
_DNGS = sorted((ROOT / "fixtures" / "sim" / "structure").glob("frame_*.dng"))


@FUZZ
@given(st.lists(st.tuples(st.integers(0, 2**31), st.integers(0, 255)), min_size=1, max_size=8),
       st.booleans())
def test_mutated_dng(tmp_path_factory, flips, header_only):
    from calibrate.raw import read_raw

    blob = bytearray(_DNGS[0].read_bytes())
    span = 4096 if header_only else len(blob)  # the tags live in the first few kB
    for off, val in flips:
        blob[off % span] = val
    p = tmp_path_factory.mktemp("d") / "m.dng"
    p.write_bytes(bytes(blob))
    try:
        read_raw(p)
    except UnlightError:
        pass


# ------------------------------------------------------------------ rig and scene files
@FUZZ
@given(st.dictionaries(_keys, json_values, max_size=6))
def test_rig_documents(doc):
    from rigs.model import parse_rig

    try:
        parse_rig(doc, source="fuzz.toml")
    except UnlightError:
        pass


@FUZZ
@given(st.binary(max_size=300))
def test_rig_bytes(tmp_path_factory, data):
    from rigs.model import load_rig

    p = tmp_path_factory.mktemp("r") / "r.toml"
    p.write_bytes(data)
    try:
        load_rig(p)
    except UnlightError:
        pass


@FUZZ
@given(json_values)
def test_scene_documents(tmp_path_factory, doc):
    from solve.io import load_scene_json

    p = tmp_path_factory.mktemp("c") / "scene.json"
    p.write_text(json.dumps(doc))
    try:
        load_scene_json(p, load_images=False)
    except UnlightError:
        pass


@pytest.mark.parametrize("text", ["[" * 50_000 + "]" * 50_000, '{"mesh": ' + "9" * 5000 + "}"])
def test_scene_pathological_json(tmp_path, text):
    from solve.io import load_scene_json

    p = tmp_path / "scene.json"
    p.write_text(text)
    with pytest.raises(UnlightError):
        load_scene_json(p, load_images=False)
