"""The standard (PIMA 15740) operations of the virtual camera, one handler each.

A handler answers one command: ``handler(camera, conn, cmd, p, data) -> Reply`` with ``p``
the command's parameters padded with zeros to five and ``data`` the data-out phase (or
None). The camera looks handlers up in a dict ``{opcode: handler}``; the session and
busy checks every operation shares happen before, in
:meth:`~sim.ptp_camera.device.VirtualPtpCamera.handle`.

Objects
-------
Reply                the answer: response code and parameters, optional data-in phase
Handler              the handler type
STORAGE_ID           the camera's one store
GENERIC_OPERATIONS   {opcode: handler} of every standard operation the camera answers
SESSIONLESS, NEVER_BUSY   operations answered without a session / never DeviceBusy
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Union

from capture.errors import PtpProtocolError
from capture.ptp.codec import Reader, StorageInfo, encode_u32_array, encode_value
from capture.ptp.codes import (DevicePropCode as P, EventCode as EC, OperationCode as OC,
                               ResponseCode as RC)
from capture.ptp.session import Command, Event

if TYPE_CHECKING:
    from sim.ptp_camera.device import Connection, VirtualPtpCamera

STORAGE_ID = 0x00010001
ALL = 0xFFFFFFFF


@dataclass
class Reply:
    code: int
    params: tuple[int, ...] = ()
    data: Union[bytes, memoryview, None] = None   # the data-in phase, or None
    object_data: bool = False  # data comes from an object (disconnect_at_byte counts it)


Params = tuple[int, int, int, int, int]
Handler = Callable[["VirtualPtpCamera", "Connection", Command, Params, Union[bytes, None]], Reply]

#: answered before a session is open (PIMA 15740 9.2: GetDeviceInfo and OpenSession)
SESSIONLESS = frozenset({OC.GetDeviceInfo, OC.OpenSession})
#: never answered with DeviceBusy by the busy_burst fault
NEVER_BUSY = SESSIONLESS | {OC.CloseSession}


def get_device_info(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                    data: bytes | None) -> Reply:
    return Reply(RC.OK, data=cam.device_info().to_bytes())


def open_session(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                 data: bytes | None) -> Reply:
    if conn.session_id is not None:
        return Reply(RC.SessionAlreadyOpened, (conn.session_id,))
    if p[0] == 0:
        return Reply(RC.InvalidParameter)
    conn.session_id = p[0]
    return Reply(RC.OK)


def close_session(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                  data: bytes | None) -> Reply:
    conn.session_id = None
    conn.eos_mode = False
    return Reply(RC.OK)


def get_storage_ids(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                    data: bytes | None) -> Reply:
    return Reply(RC.OK, data=encode_u32_array([STORAGE_ID]))


def get_storage_info(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                     data: bytes | None) -> Reply:
    if p[0] != STORAGE_ID:
        return Reply(RC.InvalidStorageId)
    used = sum(len(o.data) for o in cam.objects.values())
    cap = 32 << 30
    full = cam.faults.store_full
    return Reply(RC.OK, data=StorageInfo(0x0004, 0x0002, 0, cap, 0 if full else cap - used,
                                         0 if full else 0xFFFFFFFF,
                                         "Virtual CF card", "UNLIGHT").to_bytes())


def _handles(cam: VirtualPtpCamera, p: Params) -> list[int]:
    return [h for h, o in sorted(cam.objects.items())
            if (not p[1] or o.info.format == p[1]) and p[2] in (0, ALL, o.info.parent_object)]


def get_num_objects(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                    data: bytes | None) -> Reply:
    if p[0] not in (STORAGE_ID, ALL):
        return Reply(RC.InvalidStorageId)
    return Reply(RC.OK, (len(_handles(cam, p)),))


def get_object_handles(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                       data: bytes | None) -> Reply:
    if p[0] not in (STORAGE_ID, ALL):
        return Reply(RC.InvalidStorageId)
    return Reply(RC.OK, data=encode_u32_array(_handles(cam, p)))


def get_object_info(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                    data: bytes | None) -> Reply:
    o = cam.objects.get(p[0])
    return Reply(RC.OK, data=o.info.to_bytes()) if o else Reply(RC.InvalidObjectHandle)


def get_object(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
               data: bytes | None) -> Reply:
    o = cam.objects.get(p[0])
    return Reply(RC.OK, data=memoryview(o.data), object_data=True) if o else Reply(RC.InvalidObjectHandle)


def get_partial_object(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                       data: bytes | None) -> Reply:
    o = cam.objects.get(p[0])
    if not o:
        return Reply(RC.InvalidObjectHandle)
    off, size = p[1], p[2]
    if off > len(o.data):
        return Reply(RC.InvalidParameter)
    chunk = memoryview(o.data)[off:off + size]
    return Reply(RC.OK, (len(chunk),), data=chunk, object_data=True)


def get_thumb(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
              data: bytes | None) -> Reply:
    return Reply(RC.InvalidObjectHandle) if p[0] not in cam.objects else Reply(RC.NoThumbnailPresent)


def delete_object(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                  data: bytes | None) -> Reply:
    if p[0] == ALL:
        handles = list(cam.objects)
    elif p[0] in cam.objects:
        handles = [p[0]]
    else:
        return Reply(RC.InvalidObjectHandle)
    for h in handles:
        del cam.objects[h]
        cam.broadcast(Event(EC.ObjectRemoved, 0, (h,)))
    return Reply(RC.OK)


def initiate_capture(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                     data: bytes | None) -> Reply:
    if p[0] not in (0, STORAGE_ID):
        return Reply(RC.InvalidStorageId)
    code, _ = cam.capture()
    if code == RC.OK:
        cam.broadcast(Event(EC.CaptureComplete, cmd.transaction_id, ()))
    return Reply(code)


def get_device_prop_desc(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                         data: bytes | None) -> Reply:
    if p[0] not in cam.props:
        return Reply(RC.DevicePropNotSupported)
    if p[0] == P.DateTime:
        cam.set_prop(P.DateTime, cam.now_str())
    return Reply(RC.OK, data=cam.props[p[0]].to_bytes())


def get_device_prop_value(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                          data: bytes | None) -> Reply:
    if p[0] not in cam.props:
        return Reply(RC.DevicePropNotSupported)
    if p[0] == P.DateTime:
        cam.set_prop(P.DateTime, cam.now_str())
    desc = cam.props[p[0]]
    return Reply(RC.OK, data=encode_value(desc.datatype, desc.current))


def set_device_prop_value(cam: VirtualPtpCamera, conn: Connection, cmd: Command, p: Params,
                          data: bytes | None) -> Reply:
    desc = cam.props.get(p[0])
    if desc is None:
        return Reply(RC.DevicePropNotSupported)
    if not desc.get_set:
        return Reply(RC.AccessDenied)
    try:
        value = Reader(data or b"", "SetDevicePropValue").value(desc.datatype)
    except PtpProtocolError:
        return Reply(RC.InvalidDevicePropFormat)
    if not desc.allowed(value):
        return Reply(RC.InvalidDevicePropValue)
    cam.set_prop(p[0], value)
    cam.broadcast(Event(EC.DevicePropChanged, 0, (p[0],)))
    return Reply(RC.OK)


GENERIC_OPERATIONS: dict[int, Handler] = {
    OC.GetDeviceInfo: get_device_info,
    OC.OpenSession: open_session,
    OC.CloseSession: close_session,
    OC.GetStorageIDs: get_storage_ids,
    OC.GetStorageInfo: get_storage_info,
    OC.GetNumObjects: get_num_objects,
    OC.GetObjectHandles: get_object_handles,
    OC.GetObjectInfo: get_object_info,
    OC.GetObject: get_object,
    OC.GetThumb: get_thumb,
    OC.DeleteObject: delete_object,
    OC.InitiateCapture: initiate_capture,
    OC.GetDevicePropDesc: get_device_prop_desc,
    OC.GetDevicePropValue: get_device_prop_value,
    OC.SetDevicePropValue: set_device_prop_value,
    OC.GetPartialObject: get_partial_object,
}
