"""The Canon EOS and Nikon operations of the virtual camera (opcodes and behaviour as
libgphoto2's ``ptp.h`` / ``library.c`` drive them), one handler each, as in
:mod:`sim.ptp_camera.operations`.

Objects
-------
canon_operations(release_on_off)   {opcode: handler}: remote / event mode, GetEvent records,
                                   SetDevicePropValueEx, RemoteRelease (older bodies) or
                                   RemoteReleaseOn/Off (newer), the EOS object operations
NIKON_OPERATIONS                   {opcode: handler}: InitiateCaptureRecInSdram, DeviceReady
                                   busy polling, CheckEvent
"""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING

from capture.ptp.canon import EosRecord, encode_eos_events
from capture.ptp.codes import (CanonEvent as CE, CanonOperation as CO, EventCode as EC,
                               NikonOperation as NO, OperationCode as OC, ResponseCode as RC)
from capture.ptp.nikon import encode_check_event
from capture.ptp.session import Command, Event
from sim.ptp_camera.operations import GENERIC_OPERATIONS, Handler, Params, Reply

if TYPE_CHECKING:
    from sim.ptp_camera.device import Connection, VirtualPtpCamera


# --------------------------------------------------------------------------- Canon EOS
def canon_set_remote_mode(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                          data: bytes | None) -> Reply:
    return Reply(RC.OK)


def canon_set_event_mode(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                         data: bytes | None) -> Reply:
    conn.eos_mode = bool(p[0])
    if conn.eos_mode:       # entering event mode reports every property and its choices
        for prop, vals in cam.canon_avail.items():
            conn.eos.append(EosRecord(CE.AvailListChanged, prop=prop, values=vals))
        for prop, v in cam.canon_props.items():
            conn.eos.append(EosRecord(CE.PropValueChanged, prop=prop, value=v))
    return Reply(RC.OK)


def canon_get_event(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                    data: bytes | None) -> Reply:
    recs = list(conn.eos)
    conn.eos.clear()
    return Reply(RC.OK, data=encode_eos_events(recs))


def canon_set_device_prop_value_ex(cam: VirtualPtpCamera, conn: Connection, cmd: Command,
                                   p: Params, data: bytes | None) -> Reply:
    if not data or len(data) < 12:
        return Reply(RC.InvalidDevicePropFormat)
    _size, prop, value = struct.unpack_from("<III", data, 0)
    if prop not in cam.canon_avail:
        return Reply(RC.DevicePropNotSupported)
    if value not in cam.canon_avail[prop]:
        return Reply(RC.InvalidDevicePropValue)
    cam.canon_props[prop] = value
    cam.broadcast_eos(EosRecord(CE.PropValueChanged, prop=prop, value=value))
    return Reply(RC.OK)


def canon_remote_release(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                         data: bytes | None) -> Reply:
    code, _ = cam.capture()
    return Reply(code, (0,)) if code == RC.OK else Reply(code)


def canon_remote_release_on(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                            data: bytes | None) -> Reply:
    if p[0] & 2:        # 2 = full press: the shutter fires
        code, _ = cam.capture()
        return Reply(code)
    return Reply(RC.OK)


def canon_remote_release_off(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                             data: bytes | None) -> Reply:
    return Reply(RC.OK)


def canon_operations(release_on_off: bool) -> dict[int, Handler]:
    """The EOS camera's table: the standard operations, their EOS twins, and one of the two
    release styles (``release_on_off``: newer bodies have only RemoteReleaseOn/Off)."""
    g = GENERIC_OPERATIONS
    ops = {**g,
           CO.GetStorageIDs: g[OC.GetStorageIDs], CO.GetObjectInfo: g[OC.GetObjectInfo],
           CO.GetObject: g[OC.GetObject], CO.DeleteObject: g[OC.DeleteObject],
           CO.GetPartialObject: g[OC.GetPartialObject],
           CO.SetDevicePropValueEx: canon_set_device_prop_value_ex,
           CO.SetRemoteMode: canon_set_remote_mode, CO.SetEventMode: canon_set_event_mode,
           CO.GetEvent: canon_get_event}
    if release_on_off:
        ops.update({CO.RemoteReleaseOn: canon_remote_release_on, CO.RemoteReleaseOff: canon_remote_release_off})
    else:
        ops[CO.RemoteRelease] = canon_remote_release
    return ops


# --------------------------------------------------------------------------- Nikon
def nikon_initiate_capture_rec_in_sdram(cam: VirtualPtpCamera, conn: Connection, cmd: Command,
                                        p: Params, data: bytes | None) -> Reply:
    code, _ = cam.capture()
    if code == RC.OK:
        cam.busy_polls = cam.ready_polls
        cam.broadcast(Event(EC.CaptureComplete, cmd.transaction_id, ()))
    return Reply(code)


def nikon_device_ready(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                       data: bytes | None) -> Reply:
    if cam.busy_polls > 0:
        cam.busy_polls -= 1
        return Reply(RC.DeviceBusy)
    return Reply(RC.OK)


def nikon_check_event(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                      data: bytes | None) -> Reply:
    evs = list(conn.nikon_events)
    conn.nikon_events.clear()
    return Reply(RC.OK, data=encode_check_event(evs))


NIKON_OPERATIONS: dict[int, Handler] = {
    **GENERIC_OPERATIONS,
    NO.InitiateCaptureRecInSdram: nikon_initiate_capture_rec_in_sdram,
    NO.DeviceReady: nikon_device_ready,
    NO.CheckEvent: nikon_check_event,
}
