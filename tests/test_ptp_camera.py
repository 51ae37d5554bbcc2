"""The virtual camera's operation table and its side of the transaction table."""

from __future__ import annotations

import pytest

from capture.errors import DisconnectedError
from capture.ptp.codes import OperationCode as OC, ResponseCode as RC, op_name
from capture.ptp.session import NEED_DATA, ContainerParser, Response, TxState, UsbFraming
from sim.ptp_camera import UsbEndpoint, VirtualPtpCamera

PERSONALITIES = [("generic", {}), ("canon", {}), ("canon", {"canon_release_on_off": True}),
                 ("nikon", {})]


@pytest.mark.parametrize("vendor,kw", PERSONALITIES)
def test_every_advertised_operation_has_a_handler_and_vice_versa(vendor, kw):
    cam = VirtualPtpCamera(vendor, **kw)
    advertised = set(cam.device_info().operations_supported)
    handled = set(cam.operations)
    assert advertised - handled == set(), [op_name(o) for o in advertised - handled]
    assert handled - advertised == set(), [op_name(o) for o in handled - advertised]
    assert not [o for o in handled if "unnamed" in op_name(o)]


def _responses(ep: UsbEndpoint) -> list[Response]:
    p = ContainerParser("test")
    while True:
        t = ep.next_transfer()
        if t is None:
            break
        for b in t:
            p.receive_data(b)
    out = []
    while (ev := p.next_event()) is not NEED_DATA:
        if isinstance(ev, Response):
            out.append(ev)
    return out


def test_unadvertised_operation_is_not_supported():
    ep = UsbEndpoint(VirtualPtpCamera("generic"))
    ep.host_write([UsbFraming.command(OC.OpenSession, 0, (1,))])
    ep.host_write([UsbFraming.command(0x9116, 1)])             # Canon GetEvent on a generic body
    assert [r.code for r in _responses(ep)] == [RC.OK, RC.OperationNotSupported]
    assert ep.link.tx.state is TxState.IDLE


def test_data_out_waits_for_its_data_then_answers():
    cam = VirtualPtpCamera("generic")
    ep = UsbEndpoint(cam)
    ep.host_write([UsbFraming.command(OC.OpenSession, 0, (1,))])
    ep.host_write([UsbFraming.command(OC.SetDevicePropValue, 1, (0x500F,))])   # ISO
    assert ep.link.tx.state is TxState.SENT_DATA_OUT
    ep.host_write(UsbFraming.data(OC.SetDevicePropValue, 1, b"\xc8\x00"))      # 200
    assert [r.code for r in _responses(ep)] == [RC.OK, RC.OK]
    assert cam.settings()["iso"] == 200


_INFO = UsbFraming.command(OC.GetDeviceInfo, 0)
_SET_ISO = UsbFraming.command(OC.SetDevicePropValue, 0, (0x500F,))


@pytest.mark.parametrize("first,second", [
    ([_INFO], UsbFraming.data(OC.GetDeviceInfo, 0, b"xx")),     # data for an operation that has none
    ([_SET_ISO], [_INFO]),                                      # a command while data out is owed
    ([_INFO], [UsbFraming.event(0x4002, 0, (1,))]),             # an initiator does not send events
])
def test_a_host_that_breaks_the_table_loses_the_link(first, second):
    ep = UsbEndpoint(VirtualPtpCamera("generic"))
    ep.host_write(first)
    assert not ep.dead
    ep.host_write(second)
    assert ep.dead and ep.link.tx.state is TxState.ERROR
    with pytest.raises(DisconnectedError):
        ep.host_write([_INFO])
