"""The transaction state machine (both roles drive one table) and camera URLs."""

from __future__ import annotations

import pytest

from capture.errors import CameraUrlError, PtpLocalError, PtpProtocolError
from capture.ptp.codes import OperationCode as OC
from capture.ptp.session import (IDLE, TRANSITIONS, Command, DataChunk, DataEnd, DataStart, Event,
                                 Initiator, Responder, Response, Role, TxState)
from capture.urls import parse_camera_url


def test_transaction_ids_and_session():
    i = Initiator()
    assert i.start(OC.GetDeviceInfo, max_data_in=100) == 0      # outside a session: 0
    i.receive(DataStart(OC.GetDeviceInfo, 0, 3))
    i.receive(DataChunk(0, memoryview(b"abc")))
    i.receive(DataEnd(0))
    i.receive(Response(0x2001, 0))
    assert i.state is IDLE
    assert i.start(OC.OpenSession, (1,)) == 0
    i.receive(Response(0x2001, 0))
    assert i.session_id == 1
    assert [i.start(OC.GetStorageIDs, max_data_in=10), i.receive(Response(0x2001, 1))][0] == 1
    assert i.start(OC.CloseSession) == 2
    i.receive(Response(0x2001, 2))
    assert i.session_id is None


def test_events_interleave_anywhere():
    i = Initiator()
    i.start(OC.GetDeviceInfo, max_data_in=10)
    assert i.receive(Event(0x4002, 0, (5,))) == Event(0x4002, 0, (5,))
    assert i.state is TxState.SENT


@pytest.mark.parametrize("events,match", [
    ([Response(0x2001, 7)], "for transaction 7, expected 0"),
    ([DataStart(OC.CloseSession, 0, 4)], "data phase this operation does not have"),
    ([DataEnd(0)], "DataEnd not allowed while sent"),
])
def test_violations_move_to_error(events, match):
    i = Initiator()
    i.start(OC.CloseSession)
    with pytest.raises(PtpProtocolError, match=match):
        for e in events:
            i.receive(e)
    assert i.state is TxState.ERROR
    with pytest.raises(PtpLocalError, match="ERROR"):
        i.start(OC.GetDeviceInfo)


def test_data_limits():
    i = Initiator()
    i.start(OC.GetObject, max_data_in=10)
    with pytest.raises(PtpProtocolError, match="exceeds the 10 bytes expected"):
        i.receive(DataStart(OC.GetObject, 0, 11))
    i = Initiator()
    i.start(OC.GetObject, max_data_in=10)
    i.receive(DataStart(OC.GetObject, 0, 4))
    with pytest.raises(PtpProtocolError, match="overran"):
        i.receive(DataChunk(0, memoryview(b"12345")))
    i = Initiator()
    i.start(OC.GetObject, max_data_in=10)
    i.receive(DataStart(OC.GetObject, 0, 4))
    i.receive(DataChunk(0, memoryview(b"12")))
    with pytest.raises(PtpProtocolError, match="ended after 2 of 4"):
        i.receive(DataEnd(0))


def test_one_transaction_at_a_time():
    i = Initiator()
    i.start(OC.GetDeviceInfo, max_data_in=10)
    with pytest.raises(PtpLocalError, match="in progress"):
        i.start(OC.GetDeviceInfo)


def test_transition_table_is_closed():
    sources = {s for _, s in TRANSITIONS}
    targets = {t for row in TRANSITIONS.values() for t in row.values()}
    assert TxState.ERROR not in sources | targets   # ERROR is terminal: no transition leaves it
    assert targets | {TxState.ERROR} == set(TxState)  # every state is reachable
    assert targets <= sources                        # and every reachable state has a way on


class _Pair:
    """An initiator and a responder in lock step: what one sends, the other receives
    (h11's ``ConnectionPair``); both must end in the same state."""

    def __init__(self):
        self.i, self.r = Initiator(), Responder(max_data_out=64)

    def initiator(self, ev):
        self.r.receive(self.i.send(ev))
        assert self.i.state is self.r.state

    def responder(self, ev):
        self.i.receive(self.r.send(ev))
        assert self.i.state is self.r.state


def test_initiator_and_responder_drive_one_table():
    p = _Pair()
    p.i.max_data_from_peer = 100
    p.initiator(Command(OC.GetDeviceInfo, 0, (), 1))
    assert p.r.state is TxState.SENT
    p.responder(DataStart(OC.GetDeviceInfo, 0, 3))
    p.responder(Event(0x4002, 0, (1,)))                  # events interleave anywhere
    p.responder(DataChunk(0, memoryview(b"abc")))
    p.responder(DataEnd(0))
    p.responder(Response(0x2001, 0))
    p.initiator(Command(OC.OpenSession, 0, (7,), 1))
    p.responder(Response(0x2001, 0))
    assert p.i.session_id == p.r.session_id == 7
    p.initiator(Command(OC.SetDevicePropValue, 1, (0x5007,), 2))
    assert p.r.state is TxState.SENT_DATA_OUT
    for ev in (DataStart(OC.SetDevicePropValue, 1, 2), DataChunk(1, memoryview(b"\x20\x03")), DataEnd(1)):
        p.initiator(ev)
    assert p.r.data_received == 2
    p.responder(Response(0x2001, 1))
    assert p.r.state is IDLE


@pytest.mark.parametrize("role,events,match", [
    # the responder answers a command that still owes its data phase
    (Role.RESPONDER, [Command(OC.SetDevicePropValue, 0, (0x5007,)), Response(0x2001, 0)],
     "Response not allowed while sent_data_out"),
    # the responder sends data for a transaction that is not running
    (Role.RESPONDER, [DataStart(OC.GetObject, 0, 4)], "DataStart not allowed while idle"),
    # the initiator sends a second command before the first is answered
    (Role.INITIATOR, [Command(OC.GetDeviceInfo, 0), Command(OC.GetDeviceInfo, 0)],
     "Command not allowed while sent"),
    # the initiator cannot send an event
    (Role.INITIATOR, [Event(0x4002, 0)], "Event not allowed while idle"),
])
def test_out_of_order_is_our_fault_or_the_peers(role, events, match):
    """The same out-of-order container is PtpLocalError for the side that would send it and
    PtpProtocolError (then ERROR) for the side that receives it."""
    sender = Initiator() if role is Role.INITIATOR else Responder(64)
    receiver = Responder(64) if role is Role.INITIATOR else Initiator()
    *setup, bad = events
    for ev in setup:
        # the command comes from the initiator; the responder side receives it
        (sender.send if role is Role.INITIATOR else sender.receive)(ev)
        (receiver.receive if role is Role.INITIATOR else receiver.send)(ev)
    state = sender.state
    with pytest.raises(PtpLocalError, match=match):
        sender.send(bad)
    assert sender.state is state                         # nothing was sent: the state stands
    with pytest.raises(PtpProtocolError, match=match + r".*\(sent by the (camera|initiator)\)"):
        receiver.receive(bad)
    assert receiver.state is TxState.ERROR


def test_responder_limits_the_data_out_phase():
    r = Responder(max_data_out=4)
    r.receive(Command(OC.SetDevicePropValue, 3, (0x5011,)))
    with pytest.raises(PtpProtocolError, match="data phase of 5 bytes exceeds the 4 bytes expected"):
        r.receive(DataStart(OC.SetDevicePropValue, 3, 5))
    r = Responder(max_data_out=4)
    r.receive(Command(OC.SetDevicePropValue, 3, (0x5011,)))
    with pytest.raises(PtpProtocolError, match="DataStart for transaction 4, expected 3"):
        r.receive(DataStart(OC.SetDevicePropValue, 4, 2))


def test_initiator_misuse_is_local():
    i = Initiator()
    with pytest.raises(PtpLocalError, match="has a data-out phase"):
        i.start(OC.SetDevicePropValue, (0x5007,))
    assert i.state is IDLE
    i.start(OC.GetDeviceInfo, max_data_in=10)
    with pytest.raises(PtpLocalError, match="DataStart not allowed while sent"):
        i.send_data(b"xy")


@pytest.mark.parametrize("url,expect", [
    ("ptpip://192.168.1.1", ("ptpip", "192.168.1.1", 15740)),
    ("ptpip://cam.local:1234", ("ptpip", "cam.local", 1234)),
    ("ptpip://[::1]:15740", ("ptpip", "::1", 15740)),
    ("usb://04a9:3218", ("usb", 0x04A9, 0x3218, None)),
    ("usb://04B0:0422/3000123", ("usb", 0x04B0, 0x0422, "3000123")),
    ("virtual://structure", ("virtual", "structure")),
])
def test_urls(url, expect):
    u = parse_camera_url(url)
    got = {"ptpip": (u.scheme, u.host, u.port), "usb": (u.scheme, u.vendor_id, u.product_id, u.serial),
           "virtual": (u.scheme, u.name)}[u.scheme]
    assert got == expect
    assert parse_camera_url(str(u)) == u


@pytest.mark.parametrize("url,match", [
    ("192.168.1.1", "expected ptpip://HOST"),
    ("ptpip://host:99999", "port 99999"),
    ("usb://canon", "hex ids"),
    ("virtual://a/b", "virtual://NAME"),
    ("ftp://x", "unknown scheme 'ftp'"),
    ("virtual://nobody-registered", None),
])
def test_bad_urls(url, match):
    if match is None:
        from capture.camera import PtpCamera
        with pytest.raises(CameraUrlError, match="no in-process camera of that name"):
            PtpCamera.open(url)
        return
    with pytest.raises(CameraUrlError, match=match):
        parse_camera_url(url)


from hypothesis import given, settings, strategies as st  # noqa: E402

_events = st.one_of(
    st.builds(DataStart, st.just(0x1009), st.integers(0, 3), st.one_of(st.none(), st.integers(0, 20))),
    st.builds(lambda t, b: DataChunk(t, memoryview(b)), st.integers(0, 3), st.binary(max_size=8)),
    st.builds(DataEnd, st.integers(0, 3)),
    st.builds(Response, st.sampled_from([0x2001, 0x2019, 0x2002]), st.integers(0, 3)),
    st.builds(Event, st.just(0x4002), st.integers(0, 3), st.just((1,))))


@settings(max_examples=300, deadline=None)
@given(st.lists(_events, max_size=8), st.integers(0, 16))
def test_any_event_sequence_is_accepted_or_a_protocol_error(events, max_in):
    i = Initiator()
    i.start(OC.GetObject, (1,), max_data_in=max_in)
    try:
        for e in events:
            i.receive(e)
            assert i.data_received <= max_in
    except PtpProtocolError:
        assert i.state is TxState.ERROR


_host_events = st.one_of(
    st.builds(Command, st.sampled_from([OC.GetObject, OC.SetDevicePropValue]), st.integers(0, 3),
              st.just(()), st.sampled_from([None, 1, 2])),
    st.builds(DataStart, st.just(0x1016), st.integers(0, 3), st.one_of(st.none(), st.integers(0, 20))),
    st.builds(lambda t, b: DataChunk(t, memoryview(b)), st.integers(0, 3), st.binary(max_size=8)),
    st.builds(DataEnd, st.integers(0, 3)),
    st.builds(Response, st.just(0x2001), st.integers(0, 3)),
    st.builds(Event, st.just(0x4002), st.integers(0, 3), st.just((1,))))


@settings(max_examples=300, deadline=None)
@given(st.lists(_host_events, max_size=8))
def test_any_host_sequence_is_accepted_or_a_protocol_error(events):
    """The responder side: whatever a host sends is accepted within the limit or raises
    PtpProtocolError (then ERROR) — nothing else."""
    r = Responder(max_data_out=12)
    try:
        for e in events:
            r.receive(e)
            assert r.data_received <= 12
            if r.state is TxState.SENT:     # answer at once, as the camera does
                r.send(Response(0x2001, r.tid))
    except PtpProtocolError:
        assert r.state is TxState.ERROR
