"""PTP codec: round trips, hostile lengths, and the fuzz invariant (arbitrary bytes, whole or
byte by byte, parse or raise PtpProtocolError — nothing else), h11's fuzz/afl-server.py idea."""

from __future__ import annotations

import struct

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from capture.errors import PtpLocalError, PtpProtocolError, PtpRemoteError
from capture.ptp import codec
from capture.ptp.canon import EosRecord, encode_eos_events, parse_eos_events
from capture.ptp.codec import (FORM_ENUM, FORM_NONE, FORM_RANGE, Container, DeviceInfo,
                               DevicePropDesc, ObjectInfo, Reader, StorageInfo)
from capture.ptp.codes import (CanonEvent, DataType, EventCode, ObjectFormat, OperationCode,
                               op_name, response_name)
from capture.ptp.nikon import encode_check_event, parse_check_event
from capture.ptp.ptpip import PtpIpFraming, PtpIpParser
from capture.ptp.session import (NEED_DATA, Command, ContainerParser, DataChunk, DataEnd,
                                 DataStart, Event, Response, UsbFraming)

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
ptp_text = st.text(st.characters(min_codepoint=1, max_codepoint=0xD7FF), max_size=40)


# ------------------------------------------------------------------ codes
def test_every_standard_response_code_is_named():
    for code in range(0x2001, 0x2024):
        assert "unnamed" not in response_name(code), hex(code)
    assert response_name(0x2019) == "DeviceBusy"
    assert op_name(0x9116) == "GetEvent" and op_name(0x90C8) == "DeviceReady"


def test_remote_error_names_the_response():
    e = PtpRemoteError.from_response(0x2009, OperationCode.GetObjectInfo)
    assert "InvalidObjectHandle (0x2009)" in str(e) and "GetObjectInfo" in str(e)
    assert e.code == 0x2009


# ------------------------------------------------------------------ strings and values
@given(ptp_text)
def test_string_round_trip(s):
    enc = codec.encode_string(s)
    r = Reader(enc)
    assert r.string() == s and r.remaining == 0


def test_string_known_bytes():
    assert codec.encode_string("") == b"\x00"
    assert codec.encode_string("Hi") == b"\x03H\x00i\x00\x00\x00"


def test_string_too_long_is_local_error():
    with pytest.raises(PtpLocalError, match="too long"):
        codec.encode_string("x" * 255)


def test_string_without_nul_is_protocol_error():
    with pytest.raises(PtpProtocolError, match="not NUL-terminated"):
        Reader(b"\x02H\x00i\x00").string("Model")


@pytest.mark.parametrize("dtype,value", [
    (DataType.INT8, -5), (DataType.UINT8, 200), (DataType.INT16, -3000), (DataType.UINT16, 60000),
    (DataType.INT32, -7), (DataType.UINT32, 0xDEADBEEF), (DataType.INT64, -(1 << 40)),
    (DataType.UINT64, 1 << 63), (DataType.UINT128, (1 << 127) + 5), (DataType.STR, "20040801T120000"),
    (DataType.AUINT16, [1, 2, 3]), (DataType.AUINT32, []),
])
def test_value_round_trip(dtype, value):
    enc = codec.encode_value(dtype, value)
    assert Reader(enc).value(dtype) == value


def test_value_out_of_range_is_local_error():
    with pytest.raises(PtpLocalError, match="cannot encode"):
        codec.encode_value(DataType.UINT8, 300)


def test_hostile_array_count_does_not_allocate():
    data = struct.pack("<I", 0xFFFFFFFF) + b"\0" * 6
    with pytest.raises(PtpProtocolError, match=r"claims 4294967295 elements .* only 6 bytes remain"):
        Reader(data, "DeviceInfo").array(DataType.AUINT16, "OperationsSupported")


# ------------------------------------------------------------------ containers
@given(st.sampled_from([1, 3, 4]), u16, u32, st.lists(u32, max_size=5))
def test_container_round_trip(ctype, code, tid, params):
    c = Container(ctype, code, tid, tuple(params))
    assert codec.decode_container(codec.encode_container(c)) == c


@given(u16, u32, st.binary(max_size=300))
def test_data_container_round_trip(code, tid, payload):
    c = Container(2, code, tid, (), payload)
    raw = codec.encode_container(c)
    assert struct.unpack_from("<I", raw)[0] == 12 + len(payload)
    assert codec.decode_container(raw) == c


def test_container_validation():
    with pytest.raises(PtpLocalError):
        Container(3, 0x2001, 0, tuple(range(6)))
    with pytest.raises(PtpProtocolError, match="shorter than the 12-byte header"):
        codec.decode_header(struct.pack("<IHHI", 8, 3, 0x2001, 0))
    with pytest.raises(PtpProtocolError, match="exceeds 32 bytes"):
        codec.decode_header(struct.pack("<IHHI", 0x7FFFFFFF, 3, 0x2001, 0))
    with pytest.raises(PtpProtocolError, match="unknown container type 9"):
        codec.decode_header(struct.pack("<IHHI", 12, 9, 0x2001, 0))


# ------------------------------------------------------------------ datasets
device_infos = st.builds(
    DeviceInfo, u16, u32, u16, ptp_text, u16, st.lists(u16, max_size=20).map(tuple),
    st.lists(u16, max_size=5).map(tuple), st.lists(u16, max_size=10).map(tuple),
    st.lists(u16, max_size=3).map(tuple), st.lists(u16, max_size=3).map(tuple),
    ptp_text, ptp_text, ptp_text, ptp_text)
object_infos = st.builds(ObjectInfo, u32, u16, u16, u32, u16, u32, u32, u32, u32, u32, u32, u32,
                         u16, u32, u32, ptp_text, ptp_text, ptp_text, ptp_text)
storage_infos = st.builds(StorageInfo, u16, u16, u16, st.integers(0, 2**64 - 1),
                          st.integers(0, 2**64 - 1), u32, ptp_text, ptp_text)


@st.composite
def prop_descs(draw):
    dtype = draw(st.sampled_from([DataType.UINT8, DataType.UINT16, DataType.INT16, DataType.UINT32,
                                  DataType.INT64, DataType.STR]))
    if dtype == DataType.STR:
        val = ptp_text
        form = draw(st.sampled_from([FORM_NONE, FORM_ENUM]))
    else:
        lo, hi = {DataType.UINT8: (0, 255), DataType.UINT16: (0, 65535), DataType.INT16: (-32768, 32767),
                  DataType.UINT32: (0, 2**32 - 1), DataType.INT64: (-2**63, 2**63 - 1)}[dtype]
        val = st.integers(lo, hi)
        form = draw(st.sampled_from([FORM_NONE, FORM_RANGE, FORM_ENUM]))
    rng = tuple(draw(st.lists(val, min_size=3, max_size=3))) if form == FORM_RANGE else ()
    enum = tuple(draw(st.lists(val, max_size=30))) if form == FORM_ENUM else ()
    return DevicePropDesc(draw(u16), dtype, draw(st.integers(0, 1)), draw(val), draw(val), form, rng, enum)


@FUZZ
@given(st.one_of(device_infos, object_infos, storage_infos, prop_descs()))
def test_dataset_round_trip(ds):
    assert type(ds).from_bytes(ds.to_bytes()) == ds


@FUZZ
@given(st.one_of(device_infos, object_infos, storage_infos, prop_descs()), st.data())
def test_truncated_dataset_raises_protocol_error(ds, data):
    raw = ds.to_bytes()
    cut = data.draw(st.integers(0, len(raw) - 1))
    with pytest.raises(PtpProtocolError, match="truncated|NUL|claims|remain"):
        type(ds).from_bytes(raw[:cut])


@FUZZ
@given(st.one_of(device_infos, object_infos, storage_infos, prop_descs()), st.binary(min_size=1, max_size=50))
def test_oversized_dataset_keeps_its_fields(ds, tail):
    # vendors append fields; a longer dataset decodes to the same standard fields
    assert type(ds).from_bytes(ds.to_bytes() + tail) == ds


def test_prop_desc_enum_count_checked_before_loop():
    raw = struct.pack("<HHBHHBH", 0x500D, DataType.UINT16, 1, 1, 1, FORM_ENUM, 0xFFFF)
    with pytest.raises(PtpProtocolError, match="enumeration claims 65535 values"):
        DevicePropDesc.from_bytes(raw)


def test_prop_desc_allowed():
    d = DevicePropDesc(0x5007, DataType.UINT16, 1, 800, 800, FORM_RANGE, (100, 2200, 10))
    assert d.allowed(560) and not d.allowed(565) and not d.allowed(2300)


@FUZZ
@given(st.binary(max_size=200))
def test_datasets_fuzz(data):
    for cls in (DeviceInfo, ObjectInfo, StorageInfo, DevicePropDesc):
        try:
            cls.from_bytes(data)
        except PtpProtocolError:
            pass


# ------------------------------------------------------------------ stream parsers
def _drain(parser, pieces):
    out = []
    for p in pieces:
        parser.receive_data(p)
        while (ev := parser.next_event()) is not NEED_DATA:
            out.append(bytes(ev.data) if isinstance(ev, DataChunk) else ev)
    return out


def _merge(events):
    """Coalesce consecutive data chunks (their split depends on how bytes arrived)."""
    out = []
    for e in events:
        if isinstance(e, bytes) and out and isinstance(out[-1], bytes):
            out[-1] += e
        else:
            out.append(e)
    return out


@FUZZ
@given(st.lists(st.tuples(st.sampled_from("cdre"), u16, u32, st.lists(u32, max_size=5),
                          st.binary(max_size=100)), max_size=6), st.data())
def test_usb_stream_round_trip_any_split(items, data):
    raw, expect = b"", []
    for kind, code, tid, params, payload in items:
        if kind == "c":
            raw += UsbFraming.command(code, tid, params)
            expect.append(Command(code, tid, tuple(params)))
        elif kind == "r":
            raw += UsbFraming.response(code, tid, params)
            expect.append(Response(code, tid, tuple(params)))
        elif kind == "e":
            raw += UsbFraming.event(code, tid, params[:3])
            expect.append(Event(code, tid, tuple(params[:3])))
        else:
            raw += b"".join(bytes(b) for b in UsbFraming.data(code, tid, payload))
            expect += [DataStart(code, tid, len(payload))] + ([payload] if payload else []) + [DataEnd(tid)]
    cuts = sorted(data.draw(st.lists(st.integers(0, len(raw)), max_size=8)))
    pieces = [raw[a:b] for a, b in zip([0] + cuts, cuts + [len(raw)])]
    assert _merge(_drain(ContainerParser(), pieces)) == expect


@FUZZ
@given(st.lists(st.tuples(st.sampled_from("crsed"), u16, u32, st.lists(u32, max_size=5),
                          st.binary(max_size=3000)), max_size=5), st.data())
def test_ptpip_stream_round_trip_any_split(items, data):
    PtpIpFraming.chunk = 1000      # exercise Data + End Data splitting
    try:
        raw, expect = b"", []
        for kind, code, tid, params, payload in items:
            if kind == "c":
                raw += PtpIpFraming.command(code, tid, params, 1)
                expect.append(Command(code, tid, tuple(params), 1))
            elif kind == "r":
                raw += PtpIpFraming.response(code, tid, params)
                expect.append(Response(code, tid, tuple(params)))
            elif kind == "e":
                raw += PtpIpFraming.event(code, tid, params[:3])
                expect.append(Event(code, tid, tuple(params[:3])))
            elif kind == "s":
                raw += PtpIpFraming.init_command_request(bytes(range(16)), "host-é")
                req = PtpIpFraming.init_command_request(bytes(range(16)), "host-é")
                expect.append(PtpIpParser()._control(1, memoryview(req)[8:]))
            else:
                raw += b"".join(bytes(b) for b in PtpIpFraming.data(code, tid, payload))
                expect += [DataStart(0, tid, len(payload))] + ([payload] if payload else []) + [DataEnd(tid)]
        cuts = sorted(data.draw(st.lists(st.integers(0, len(raw)), max_size=8)))
        pieces = [raw[a:b] for a, b in zip([0] + cuts, cuts + [len(raw)])]
        assert _merge(_drain(PtpIpParser(), pieces)) == expect
    finally:
        PtpIpFraming.chunk = 1 << 20


@FUZZ
@given(st.binary(max_size=400), st.booleans())
def test_stream_parsers_fuzz(data, bytewise):
    """Arbitrary bytes, whole or byte by byte: events or PtpProtocolError, nothing else."""
    for make in (ContainerParser, PtpIpParser):
        pieces = [data[i:i + 1] for i in range(len(data))] if bytewise else [data]
        try:
            _drain(make(), pieces)
        except PtpProtocolError:
            pass


def test_huge_length_field_streams_without_allocating():
    p = ContainerParser()
    p.receive_data(struct.pack("<IHHI", 0xFFFFFFF0, 2, 0x1009, 1) + b"abc")
    assert p.next_event() == DataStart(0x1009, 1, 0xFFFFFFF0 - 12)
    assert bytes(p.next_event().data) == b"abc"
    assert p.next_event() is NEED_DATA


def test_ptpip_control_packet_cap():
    p = PtpIpParser()
    p.receive_data(struct.pack("<II", 1 << 30, 7))
    with pytest.raises(PtpProtocolError, match="control packets are at most"):
        p.next_event()


# ------------------------------------------------------------------ vendor data
def test_eos_events_round_trip():
    info = ObjectInfo(storage_id=0x10001, format=ObjectFormat.DNG, compressed_size=12345,
                      parent_object=7, filename="IMG_0001.DNG")
    recs = [EosRecord(CanonEvent.PropValueChanged, prop=0xD102, value=0x70),
            EosRecord(CanonEvent.AvailListChanged, prop=0xD102, values=(0x60, 0x70)),
            EosRecord(CanonEvent.ObjectAddedEx, handle=0x1234, info=info)]
    out = parse_eos_events(encode_eos_events(recs))
    assert out[0].value == 0x70 and out[1].values == (0x60, 0x70)
    assert out[2].handle == 0x1234 and out[2].info == info


@FUZZ
@given(st.binary(max_size=200))
def test_vendor_parsers_fuzz(data):
    for parse in (parse_eos_events, parse_check_event):
        try:
            parse(data)
        except PtpProtocolError:
            pass


def test_check_event_round_trip():
    evs = [Event(EventCode.ObjectAdded, 0, (0x10001,)), Event(EventCode.CaptureComplete, 0, (0,))]
    assert parse_check_event(encode_check_event(evs)) == evs
    with pytest.raises(PtpProtocolError, match="3 events claimed"):
        parse_check_event(b"\x03\x00" + b"\0" * 6)


def test_eos_request_object_transfer_record():
    rec = bytearray(0x1C) + b"IMG_0002.CR2\0\0\0\0"
    struct.pack_into("<II", rec, 0, len(rec), CanonEvent.RequestObjectTransfer)
    struct.pack_into("<I", rec, 8, 0x9000_0001)
    struct.pack_into("<H", rec, 0x0C, ObjectFormat.CANON_CR2)
    struct.pack_into("<I", rec, 0x14, 25_000_000)
    (r,) = parse_eos_events(bytes(rec) + struct.pack("<II", 8, 0))
    assert (r.handle, r.info.format, r.info.compressed_size, r.info.filename) == \
        (0x90000001, ObjectFormat.CANON_CR2, 25_000_000, "IMG_0002.CR2")
