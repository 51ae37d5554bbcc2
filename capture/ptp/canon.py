"""Canon EOS extension: remote mode, event mode, GetEvent polling, SetDevicePropValueEx,
RemoteRelease (libgphoto2 ``camlibs/ptp2/ptp.h``, ``ptp-pack.c`` ``ptp_unpack_CANON_changes``).

EOS bodies do not report their exposure properties through GetDevicePropDesc: the current
values arrive as PropValueChanged (0xC189) records and the allowed values as
AvailListChanged (0xC18A) records in the data of GetEvent (0x9116); new files arrive as
ObjectAddedEx (0xC181) records. A GetEvent data phase is a sequence of records
``u32 size, u32 type, payload`` ended by the record ``(8, 0)``.

Objects
-------
parse_eos_events(data) -> list[EosRecord]      bounds-checked record decoder
encode_eos_events(records) -> bytes            the responder side (sim)
CanonEosDriver
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

from capture.errors import PtpProtocolError, PtpRemoteError
from capture.ptp import exposure as X
from capture.ptp.client import DATASET_MAX, PtpClient, Sink
from capture.ptp.codec import Buffer, DeviceInfo, ObjectInfo
from capture.ptp.codes import CanonEvent as CE, CanonOperation as CO, CanonProp as CP
from capture.ptp.codes import EventCode, OperationCode as OC
from capture.ptp.generic import GenericDriver
from capture.ptp.session import Event

# ObjectAddedEx record layout (libgphoto2 PTP_ece_OA_*): offsets from the record start
OA_OBJECT_ID, OA_STORAGE_ID, OA_OFC, OA_SIZE, OA_PARENT, OA_NAME = 0x08, 0x0C, 0x10, 0x1C, 0x20, 0x28
# RequestObjectTransfer record (capture to the host's SDRAM; libgphoto2 PTP_ece_OI_*)
OI_OBJECT_ID, OI_OFC, OI_SIZE, OI_NAME = 0x08, 0x0C, 0x14, 0x1C


@dataclass(frozen=True)
class EosRecord:
    type: int
    prop: int = 0
    value: int = 0
    values: tuple[int, ...] = ()
    handle: int = 0
    info: ObjectInfo | None = None
    raw: bytes = field(default=b"", repr=False)


def parse_eos_events(data: Buffer) -> list[EosRecord]:
    """Decode a GetEvent data phase; every size is checked against the bytes present."""
    mv = memoryview(data)
    out: list[EosRecord] = []
    pos = 0
    while True:
        if len(mv) - pos < 8:
            if len(mv) == pos:
                return out   # some bodies omit the terminator
            raise PtpProtocolError(f"Canon GetEvent: record header truncated at offset {pos}")
        size, rtype = struct.unpack_from("<II", mv, pos)
        if size == 8 and rtype == 0:
            return out
        if size < 8 or size > len(mv) - pos:
            raise PtpProtocolError(f"Canon GetEvent: record at offset {pos} claims {size} bytes, "
                                   f"{len(mv) - pos} remain")
        rec = mv[pos:pos + size]
        if rtype == CE.PropValueChanged and size >= 16:
            prop, value = struct.unpack_from("<II", rec, 8)
            out.append(EosRecord(rtype, prop=prop, value=value))
        elif rtype == CE.AvailListChanged and size >= 20:
            prop, _dtype, n = struct.unpack_from("<III", rec, 8)
            if n * 4 > size - 20:
                raise PtpProtocolError(f"Canon GetEvent: AvailListChanged 0x{prop:04X} claims {n} "
                                       f"values in {size - 20} bytes")
            out.append(EosRecord(rtype, prop=prop, values=struct.unpack_from(f"<{n}I", rec, 20)))
        elif rtype == CE.ObjectAddedEx and size > OA_NAME:
            handle, storage = struct.unpack_from("<II", rec, OA_OBJECT_ID)
            ofc = struct.unpack_from("<H", rec, OA_OFC)[0]
            osize, parent = struct.unpack_from("<II", rec, OA_SIZE)
            name = bytes(rec[OA_NAME:]).split(b"\0", 1)[0].decode("latin-1")
            info = ObjectInfo(storage_id=storage, format=ofc, compressed_size=osize,
                              parent_object=parent, filename=name)
            out.append(EosRecord(rtype, handle=handle, info=info))
        elif rtype == CE.RequestObjectTransfer and size > OI_NAME:
            handle = struct.unpack_from("<I", rec, OI_OBJECT_ID)[0]
            ofc = struct.unpack_from("<H", rec, OI_OFC)[0]
            osize = struct.unpack_from("<I", rec, OI_SIZE)[0]
            name = bytes(rec[OI_NAME:]).split(b"\0", 1)[0].decode("latin-1")
            out.append(EosRecord(rtype, handle=handle,
                                 info=ObjectInfo(format=ofc, compressed_size=osize, filename=name)))
        else:
            out.append(EosRecord(rtype, raw=bytes(rec[8:])))
        pos += size


def encode_eos_events(records: Iterable[EosRecord]) -> bytes:
    """Encode records (responder side): PropValueChanged, AvailListChanged, ObjectAddedEx."""
    parts = []
    for r in records:
        if r.type == CE.PropValueChanged:
            parts.append(struct.pack("<IIII", 16, r.type, r.prop, r.value))
        elif r.type == CE.AvailListChanged:
            parts.append(struct.pack(f"<IIIII{len(r.values)}I", 20 + 4 * len(r.values), r.type,
                                     r.prop, 6, len(r.values), *r.values))
        elif r.type == CE.ObjectAddedEx and r.info is not None:
            name = r.info.filename.encode("latin-1", "replace") + b"\0"
            body = bytearray(OA_NAME - 8)
            struct.pack_into("<II", body, OA_OBJECT_ID - 8, r.handle, r.info.storage_id)
            struct.pack_into("<H", body, OA_OFC - 8, r.info.format)
            struct.pack_into("<II", body, OA_SIZE - 8, min(r.info.compressed_size, 0xFFFFFFFF),
                             r.info.parent_object)
            payload = bytes(body) + name
            payload += b"\0" * (-len(payload) % 4)
            parts.append(struct.pack("<II", 8 + len(payload), r.type) + payload)
        else:
            parts.append(struct.pack("<II", 8 + len(r.raw), r.type) + r.raw)
    parts.append(struct.pack("<II", 8, 0))
    return b"".join(parts)


class CanonEosDriver(GenericDriver):
    vendor = "canon"
    poll_interval_s = 0.02

    def __init__(self, client: PtpClient, info: DeviceInfo):
        super().__init__(client, info)
        self.props: dict[int, int] = {}
        self.avail: dict[int, tuple[int, ...]] = {}
        self._pending = client.event_queue()    # bounded, as the client's own queue

    def setup(self) -> None:
        # libgphoto2 camera_prepare_canon_eos: SetRemoteMode(1), SetEventMode(1), then GetEvent
        self.client.transact(CO.SetRemoteMode, (1,))
        self.client.transact(CO.SetEventMode, (1,))
        self.get_event()

    def get_event(self) -> list[Event]:
        """One GetEvent round trip: cache properties and allowed values; return the PTP events
        it stands for (ObjectAdded, DevicePropChanged)."""
        _, data = self.client.transact(CO.GetEvent, max_in=DATASET_MAX)
        events = self.client.event_queue()     # a record flood is cut (counted) here
        for r in parse_eos_events(data or b"\x08\0\0\0\0\0\0\0"):
            if r.type == CE.PropValueChanged:
                self.props[r.prop] = r.value
                events.append(Event(EventCode.DevicePropChanged, 0, (r.prop,)))
            elif r.type == CE.AvailListChanged:
                self.avail[r.prop] = tuple(r.values)
            elif r.type in (CE.ObjectAddedEx, CE.RequestObjectTransfer):
                self.object_cache[r.handle] = r.info
                events.append(Event(EventCode.ObjectAdded, 0, (r.handle,)))
        return events.drain()

    def poll_events(self, timeout_s: float) -> list[Event]:
        deadline = time.monotonic() + timeout_s
        while True:
            events = self.client.poll_events(0.0) + self.get_event()
            if events or time.monotonic() >= deadline:
                return events
            time.sleep(min(self.poll_interval_s, max(0.0, deadline - time.monotonic())))

    def _set_ex(self, prop: int, target: float, table: Mapping[int, Any]) -> None:
        allowed = self.avail.get(prop) or tuple(table)
        code = X.snap_log(allowed, float(target), lambda c: float(table[c]) if c in table else 0.0)
        if self.props.get(prop) != code:
            self.client.transact(CO.SetDevicePropValueEx, (), struct.pack("<III", 12, prop, code))

    def set_exposure(self, exposure_s: X.Seconds | None = None, f_number: float | None = None,
                     iso: float | None = None) -> X.Exposure:
        if exposure_s is not None:
            self._set_ex(CP.ShutterSpeed, float(exposure_s), X.CANON_SHUTTER)
        if f_number is not None:
            self._set_ex(CP.Aperture, float(f_number), X.CANON_APERTURE)
        if iso is not None:
            self._set_ex(CP.ISOSpeed, float(iso), X.CANON_ISO)
        self._pending.extend(self.get_event())     # the camera reports the values it took
        return self.get_exposure()

    def get_exposure(self) -> X.Exposure:
        missing = [p for p in (CP.ShutterSpeed, CP.Aperture, CP.ISOSpeed) if p not in self.props]
        if missing:
            self._pending.extend(self.get_event())
            missing = [p for p in missing if p not in self.props]
        if missing:
            raise PtpProtocolError("Canon EOS: camera never reported " +
                                   ", ".join(f"0x{p:04X}" for p in missing) + " through GetEvent")
        return X.Exposure(X.canon_shutter_from_code(self.props[CP.ShutterSpeed]),
                          X.canon_aperture_from_code(self.props[CP.Aperture]),
                          X.canon_iso_from_code(self.props[CP.ISOSpeed]))

    def trigger(self) -> None:
        if not self.has_op(CO.RemoteRelease) and self.has_op(CO.RemoteReleaseOn):
            # newer bodies: press fully (3) without AF (0), then release (libgphoto2 eos capture)
            self.client.transact(CO.RemoteReleaseOn, (3, 0))
            self.client.transact(CO.RemoteReleaseOff, (3,))
            return
        resp, _ = self.client.transact(CO.RemoteRelease)
        if resp.params and resp.params[0] != 0:
            raise PtpRemoteError(f"Canon RemoteRelease failed with status 0x{resp.params[0]:X} "
                                 f"(focus failed, card missing or busy)", code=resp.code,
                                 operation=CO.RemoteRelease)

    def drain_pending(self) -> list[Event]:
        return self._pending.drain()

    def get_partial(self, handle: int, offset: int, size: int, sink: Sink) -> int:
        if self.has_op(OC.GetPartialObject):
            return self.client.get_partial_object(handle, offset, size, sink)
        return self.client.get_partial_object(handle, offset, size, sink, op=CO.GetPartialObject)

    def can_partial(self) -> bool:
        return self.has_op(OC.GetPartialObject) or self.has_op(CO.GetPartialObject)

    def delete(self, handle: int) -> None:
        if self.has_op(OC.DeleteObject):
            self.client.delete_object(handle)
        else:
            self.client.transact(CO.DeleteObject, (handle,))
