"""Fuzzing: every parser of outside bytes either parses or raises its one-line error.

h11's fuzz invariant (h11 ``fuzz/afl-server.py``): arbitrary input, whole or byte by byte, parses or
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


class _ScriptedPtpIp:
    """A PTP/IP peer that answers with the given byte pieces (command and event pipe alike),
    then silence: the client loop itself is the target."""

    from capture.ptp.ptpip import PtpIpFraming as framing
    description = "fuzz://ptpip"

    def __init__(self, pieces):
        self.pieces = list(pieces)

    def write(self, buffers, timeout_s):
        pass

    def read(self, timeout_s):
        from capture.errors import TransportTimeout
        if not self.pieces:
            raise TransportTimeout("fuzz peer: silent")
        return self.pieces.pop(0)

    def read_event(self, timeout_s):
        return self.pieces.pop(0) if self.pieces else None

    def cancel(self, transaction_id):
        pass


def _ptpip_packets():
    from capture.ptp.ptpip import PtpIpFraming as F

    tid = st.integers(0, 2)
    return st.one_of(
        st.binary(max_size=24),
        st.builds(lambda c, t, n: F.event(c, t, (1,) * n), st.sampled_from([0x4002, 0x4006, 0x400A]), tid,
                  st.integers(0, 3)),
        st.builds(lambda c, t: F.response(c, t), st.sampled_from([0x2001, 0x2019, 0x2002]), tid),
        st.builds(lambda t, b: b"".join(bytes(x) for x in F.data(0x1001, t, b)), tid, st.binary(max_size=40)),
        st.sampled_from([F.probe_request(), F.probe_response(), F.init_event_ack(), F.cancel(0),
                         F.init_fail(1), F.init_command_request(bytes(16), "x")]))


@FUZZ
@given(st.lists(_ptpip_packets(), max_size=8).map(b"".join), st.lists(st.integers(0, 600), max_size=6),
       st.integers(1, 8))
def test_ptpip_client_loop(data, cuts, cap):
    """Arbitrary bytes on either PTP/IP connection: a transaction ends in the layer's error
    or a response, never half (no "a transaction is in progress" after it), and an event poll
    returns at most ``cap`` events."""
    from capture.errors import PtpRemoteError, TransportError
    from capture.ptp.client import PtpClient
    from capture.ptp.session import TxState

    for target in ("command", "event"):
        client = PtpClient(_ScriptedPtpIp(_pieces(data, cuts)), timeout_s=0.01, busy_deadline_s=0.02,
                           max_events_per_poll=cap, max_queued_events=cap)
        try:
            if target == "command":
                client.transact(0x1001, max_in=1 << 16, sink=lambda mv: None, check=False)
            else:
                for _ in range(len(data) // 8 + 2):
                    assert len(client.poll_events(0.0)) <= cap
        except (PtpRemoteError, TransportError):
            pass
        assert client.initiator.state in (TxState.IDLE, TxState.ERROR)
        assert len(client.events) <= cap


def _prop_values(dtype):
    from capture.ptp.codes import DataType as D

    bits = {D.INT8: 8, D.UINT8: 8, D.INT16: 16, D.UINT16: 16, D.INT32: 32, D.UINT32: 32,
            D.INT64: 64, D.UINT64: 64}
    if dtype in bits:
        b = bits[dtype]
        return st.integers(-(1 << (b - 1)), (1 << (b - 1)) - 1) if dtype % 2 else st.integers(0, (1 << b) - 1)
    if dtype == D.STR:
        return st.text(max_size=8)
    return st.lists(_prop_values(dtype & 0xFF), max_size=3)


@st.composite
def _prop_desc(draw, code):
    from capture.ptp.codec import FORM_ENUM, FORM_NONE, FORM_RANGE, DevicePropDesc
    from capture.ptp.codes import DataType as D

    dtype = draw(st.sampled_from([t for t in D if t not in (D.UNDEF, D.INT128, D.UINT128, D.AINT128,
                                                             D.AUINT128)]))
    v = _prop_values(dtype)
    form = draw(st.sampled_from([FORM_NONE, FORM_RANGE, FORM_ENUM]))
    rng = tuple(draw(st.lists(v, min_size=3, max_size=3))) if form == FORM_RANGE else ()
    enum = tuple(draw(st.lists(v, max_size=5))) if form == FORM_ENUM else ()
    cur = draw(v)
    return DevicePropDesc(code, dtype, draw(st.sampled_from([0, 1])), cur, cur, form, rng, enum)


@settings(FUZZ, max_examples=max(10, N // 3))
@given(st.data(), st.sampled_from(["generic", "nikon"]))
def test_exposure_properties_of_any_shape(data, vendor):
    """DevicePropDescs of any type, form and value for the exposure properties, served by the
    virtual camera over the real container bytes: setting and reading the exposure raises
    the capture layer's error or works, never a TypeError."""
    from fractions import Fraction

    from capture.camera import PtpCamera
    from capture.ptp.codes import DevicePropCode as P
    from sim.ptp_camera import VirtualPtpCamera, serve

    cam = VirtualPtpCamera(vendor)
    for prop in (P.ExposureProgramMode, P.ExposureTime, P.FNumber, P.ExposureIndex, 0xD100):
        if prop in cam.props and data.draw(st.booleans()):
            cam.props[prop] = data.draw(_prop_desc(prop))
    with serve(cam, "memory") as (url, _):
        try:
            with PtpCamera.open(url) as c:
                c.set_exposure(exposure_s=Fraction(1, 60), f_number=8, iso=200)
                c.get_exposure()
        except UnlightError:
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
