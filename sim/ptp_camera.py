"""A virtual PTP camera: the responder side of the protocol ``capture`` speaks.

It keeps storage, objects, device properties with real DevicePropDescs (enumerations of the
standard third-stop shutter speeds 30 s … 1/8000 s, apertures f/1.4 … f/22, ISO 100 … 6400),
answers every operation ``capture`` uses, emits events, and on a capture asks its
``frame_source(settings) -> (bytes, ext)`` for the image at the exposure it is set to
(``settings``: ``exposure_s`` Fraction, ``f_number`` float, ``iso`` int). The default frame
source is the sim sensor model (:mod:`sim.sensor`) over a small synthetic radiance; the
virtual world passes ``VirtualWorld(...).frame_source(role)``.

Personalities (``vendor``): ``"generic"`` (PIMA 15740 only), ``"canon"`` (EOS: remote/event
mode, GetEvent records, SetDevicePropValueEx, RemoteRelease, D101-D103 codes) and
``"nikon"`` (InitiateCaptureRecInSdram, DeviceReady busy polling, CheckEvent, 0xD100).

Reachable through real wire bytes only:

- in-process: :func:`register` makes ``virtual://NAME`` reach it (capture's memory transport
  registry; ``capture`` never imports ``sim``) — :class:`UsbEndpoint` speaks generic containers;
- pyusb: :mod:`sim.usb_backend` wraps a :class:`UsbEndpoint` as a USB device;
- PTP/IP: :mod:`sim.ptpip_server`.

Fault knobs (:class:`Faults`, ``camera.faults``): DeviceBusy bursts, slow responses, a
disconnect at byte N of an object transfer, StoreFull, a corrupt data length field, a hostile
object file name.

Objects
-------
VirtualPtpCamera, Faults, UsbEndpoint, register, default_frame_source
"""

from __future__ import annotations

import datetime as _dt
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from capture.errors import DisconnectedError, TransportTimeout
from capture.ptp import exposure as X
from capture.ptp.canon import EosRecord, encode_eos_events
from capture.ptp.codec import (FORM_ENUM, FORM_RANGE, DeviceInfo, DevicePropDesc, ObjectInfo,
                               Reader, StorageInfo, encode_u32_array, encode_value)
from capture.ptp.codes import (CanonEvent as CE, CanonOperation as CO, CanonProp as CP, DataType,
                               DevicePropCode as P, EventCode as EC, NikonOperation as NO,
                               NikonProp as NP, ObjectFormat, OperationCode as OC,
                               ResponseCode as RC, VendorExtension)
from capture.ptp.nikon import encode_check_event
from capture.ptp.session import (NEED_DATA, Command, ContainerParser, DataChunk, DataEnd,
                                 DataStart, Event, UsbFraming)

STORAGE_ID = 0x00010001
OBJECT_DATA_OPS = {OC.GetObject, OC.GetPartialObject, CO.GetPartialObject, CO.GetObject}
#: operations whose data phase goes from the initiator to us
DATA_OUT_OPS = {OC.SetDevicePropValue, OC.SendObjectInfo, OC.SendObject, CO.SetDevicePropValueEx}
MAX_DATA_OUT = 1 << 20


def default_frame_source(vendor: str = "generic", width: int = 96, height: int = 64, seed: int = 0):
    """A frame source over the sim sensor model and a small synthetic radiance (a smooth
    colour ramp of 5…55 HDR units); each capture draws fresh noise from ``seed``'s stream."""
    from sim.sensor import probe_sensor, structure_sensor

    sensor = (probe_sensor if vendor == "nikon" else structure_sensor)(width=width, height=height)
    y, x = np.mgrid[0:height, 0:width]
    radiance = np.stack([5 + 50 * x / width, 5 + 50 * y / height, np.full(x.shape, 20.0)],
                        -1).astype(np.float32)
    rng = np.random.default_rng(seed)

    def frame(settings: dict) -> tuple[bytes, str]:
        return sensor.capture(radiance, exposure_s=settings["exposure_s"], f_number=settings["f_number"],
                              iso=settings["iso"], rng=rng), "dng"
    return frame


@dataclass
class Faults:
    """Fault-injection knobs (all off by default). One-shot knobs clear when they fire."""

    busy_burst: int = 0                 # the next N operations (not Open/CloseSession, GetDeviceInfo) answer DeviceBusy
    slow_response_s: float = 0.0        # sleep before every response
    disconnect_at_byte: int | None = None   # drop the link after N bytes of object data (one-shot)
    store_full: bool = False            # captures fail with StoreFull (+ StoreFull event)
    corrupt_length: str | None = None   # "huge" | "short": next data phase announces a wrong length (one-shot)
    hostile_filename: str | None = None  # file name new objects get (e.g. "../../x", "/etc/passwd", "a\0b")


@dataclass
class _Prop:
    desc: DevicePropDesc

    @property
    def value(self):
        return self.desc.current


@dataclass
class _Object:
    info: ObjectInfo
    data: bytes


class _Conn:
    """One host connection: session state and its event queues."""

    def __init__(self, camera: "VirtualPtpCamera"):
        self.camera = camera
        self.session_id: int | None = None
        self.events: deque[Event] = deque()
        self.eos: deque[EosRecord] = deque()
        self.nikon_events: deque[Event] = deque()
        self.eos_mode = False
        self.cond = threading.Condition(camera.lock)
        self.closed = False

    def push_event(self, ev: Event) -> None:
        with self.cond:
            self.events.append(ev)
            self.cond.notify_all()

    def wait_event(self, timeout_s: float) -> Event | None:
        with self.cond:
            if not self.events and timeout_s > 0:
                self.cond.wait_for(lambda: self.events or self.closed, timeout_s)
            return self.events.popleft() if self.events else None


@dataclass
class Reply:
    code: int
    params: tuple = ()
    data: object = None        # bytes or memoryview: the data-in phase, or None
    object_data: bool = False  # data comes from an object (disconnect_at_byte counts it)


class VirtualPtpCamera:
    """A virtual PTP camera (see module docstring).

    Parameters
    ----------
    vendor : "generic" | "canon" | "nikon"
    frame_source : callable(settings) -> (bytes, ext), optional
    serial : str
    name : str
        Friendly name (PTP/IP Init Command Ack).
    """

    def __init__(self, vendor: str = "generic", frame_source=None, *, serial: str = "UNL0001",
                 name: str | None = None, ready_polls: int = 2, canon_release_on_off: bool = False):
        if vendor not in ("generic", "canon", "nikon"):
            raise ValueError(f"vendor must be generic, canon or nikon, got {vendor!r}")
        self.vendor = vendor
        self.frame_source = frame_source or default_frame_source(vendor)
        self.serial = serial
        self.name = name or f"unlight virtual {vendor} camera"
        self.guid = (b"unlightvcam" + serial.encode()[:5]).ljust(16, b"\0")[:16]
        self.canon_release_on_off = canon_release_on_off   # newer EOS: RemoteReleaseOn/Off only
        self.faults = Faults()
        self.firmware = "1.0-unlight"
        self.lock = threading.RLock()
        self.objects: dict[int, _Object] = {}
        self._next_handle = 0x00010001
        self._object_bytes_sent = 0
        self.conns: list[_Conn] = []
        self.ready_polls = ready_polls    # Nikon: DeviceReady answers busy this many times after a capture
        self._busy_polls = 0
        self.captures = 0
        self.props: dict[int, _Prop] = {}
        self._init_props()
        self.log: list[tuple[str, int]] = []   # (op code, response code) of every operation
        self._ops = frozenset(self.device_info().operations_supported)

    # ------------------------------------------------------------------ properties
    def _add(self, code, dtype, current, *, enum=None, rng=None, get_set=1):
        form = FORM_ENUM if enum is not None else FORM_RANGE if rng is not None else 0
        self.props[code] = _Prop(DevicePropDesc(code, dtype, get_set, current, current, form,
                                                tuple(rng or ()), tuple(enum or ())))

    def _init_props(self):
        speeds = [s for s in X.SHUTTER_SPEEDS]
        fnums = [n for n in X.F_NUMBERS if 1.4 <= n <= 22]
        isos = [i for i in X.ISOS if i <= 6400]
        self._add(P.BatteryLevel, DataType.UINT8, 80, rng=(0, 100, 1), get_set=0)
        self._add(P.ExposureProgramMode, DataType.UINT16, 2, enum=(1, 2, 3, 4))
        self._add(P.StillCaptureMode, DataType.UINT16, 1, enum=(1, 2))
        self._add(P.DateTime, DataType.STR, self._now_str())
        self._add(P.FNumber, DataType.UINT16, 800, enum=[round(n * 100) for n in fnums])
        self._add(P.ExposureIndex, DataType.UINT16, 100, enum=isos)
        units = sorted({X.exposure_to_units(s) for s in speeds})
        self._add(P.ExposureTime, DataType.UINT32, X.exposure_to_units(Fraction(1, 125)), enum=units)
        if self.vendor == "nikon":
            self._add(NP.ExposureTime, DataType.UINT32, X.nikon_encode_exposure(Fraction(1, 125)),
                      enum=[X.nikon_encode_exposure(s) for s in speeds])
        if self.vendor == "canon":
            inv = lambda t: {v: k for k, v in t.items()}  # noqa: E731
            self.canon_avail = {
                CP.ShutterSpeed: tuple(sorted(inv(X.CANON_SHUTTER)[s] for s in speeds)),
                CP.Aperture: tuple(sorted(inv(X.CANON_APERTURE)[n] for n in fnums)),
                CP.ISOSpeed: tuple(sorted(inv(X.CANON_ISO)[i] for i in isos)),
            }
            self.canon_props = {CP.ShutterSpeed: 0x70, CP.Aperture: 0x38, CP.ISOSpeed: 0x48}

    @staticmethod
    def _now_str() -> str:
        return _dt.datetime.now().strftime("%Y%m%dT%H%M%S")

    def settings(self) -> dict:
        """The exposure the camera would capture with now."""
        if self.vendor == "canon":
            return {"exposure_s": X.CANON_SHUTTER[self.canon_props[CP.ShutterSpeed]],
                    "f_number": X.CANON_APERTURE[self.canon_props[CP.Aperture]],
                    "iso": X.CANON_ISO[self.canon_props[CP.ISOSpeed]]}
        if self.vendor == "nikon":
            t = X.nikon_decode_exposure(self.props[NP.ExposureTime].value)
        else:
            t = X.units_to_exposure(self.props[P.ExposureTime].value)
        return {"exposure_s": t, "f_number": self.props[P.FNumber].value / 100,
                "iso": int(self.props[P.ExposureIndex].value)}

    # ------------------------------------------------------------------ device info
    def device_info(self) -> DeviceInfo:
        ops = [OC.GetDeviceInfo, OC.OpenSession, OC.CloseSession, OC.GetStorageIDs,
               OC.GetStorageInfo, OC.GetNumObjects, OC.GetObjectHandles, OC.GetObjectInfo,
               OC.GetObject, OC.GetThumb, OC.DeleteObject, OC.InitiateCapture,
               OC.GetDevicePropDesc, OC.GetDevicePropValue, OC.SetDevicePropValue,
               OC.GetPartialObject]
        events = [EC.ObjectAdded, EC.ObjectRemoved, EC.DevicePropChanged, EC.StoreFull,
                  EC.DeviceInfoChanged, EC.CaptureComplete]
        props = sorted(self.props)
        vext, vver, vdesc = 0, 0, ""
        maker, model = "unlight", "Virtual PTP Camera"
        if self.vendor == "canon":
            ops += [CO.GetStorageIDs, CO.GetObjectInfo, CO.GetObject, CO.DeleteObject,
                    CO.GetPartialObject, CO.SetDevicePropValueEx,
                    CO.SetRemoteMode, CO.SetEventMode, CO.GetEvent]
            ops += [CO.RemoteReleaseOn, CO.RemoteReleaseOff] if self.canon_release_on_off else [CO.RemoteRelease]
            props += [CP.Aperture, CP.ShutterSpeed, CP.ISOSpeed]
            vext, vver, vdesc = VendorExtension.Canon, 100, "canon.com: 1.0"
            maker, model = "Canon Inc.", "Canon EOS 5D Mark II (virtual)"
        elif self.vendor == "nikon":
            ops += [NO.InitiateCaptureRecInSdram, NO.DeviceReady, NO.CheckEvent]
            vext, vver, vdesc = VendorExtension.Nikon, 100, "nikon.com: 1.0"
            maker, model = "Nikon Corporation", "D700 (virtual)"
        return DeviceInfo(100, vext, vver, vdesc, 0, tuple(sorted(set(ops))), tuple(events),
                          tuple(props), (ObjectFormat.DNG,), (ObjectFormat.DNG, ObjectFormat.EXIF_JPEG),
                          maker, model, self.firmware, self.serial)

    # ------------------------------------------------------------------ connections
    def connect(self) -> _Conn:
        with self.lock:
            c = _Conn(self)
            self.conns.append(c)
            return c

    def disconnect(self, conn: _Conn) -> None:
        with self.lock:
            conn.closed = True
            with conn.cond:
                conn.cond.notify_all()
            if conn in self.conns:
                self.conns.remove(conn)

    def _broadcast(self, ev: Event) -> None:
        for c in list(self.conns):
            if c.session_id is None:
                continue
            if self.vendor == "nikon":
                c.nikon_events.append(ev)
            elif self.vendor == "canon" and c.eos_mode:
                continue    # EOS in event mode reports through GetEvent records only
            else:
                c.push_event(ev)

    def _broadcast_eos(self, rec: EosRecord) -> None:
        for c in list(self.conns):
            if c.eos_mode:
                c.eos.append(rec)

    # ------------------------------------------------------------------ capture
    def _capture(self) -> tuple[int, int | None]:
        """Take a frame; returns (response code, handle)."""
        if self.faults.store_full:
            self._broadcast(Event(EC.StoreFull, 0, (STORAGE_ID,)))
            return RC.StoreFull, None
        settings = self.settings()
        data, ext = self.frame_source(dict(settings))
        handle = self._next_handle
        self._next_handle += 1
        self.captures += 1
        prefix = {"canon": "IMG_", "nikon": "DSC_"}.get(self.vendor, "UNL_")
        name = (self.faults.hostile_filename if self.faults.hostile_filename is not None
                else f"{prefix}{self.captures:04d}.{ext.upper()}")
        fmt = ObjectFormat.DNG if ext.lower() == "dng" else ObjectFormat.UndefinedImage
        info = ObjectInfo(storage_id=STORAGE_ID, format=fmt, compressed_size=len(data),
                          parent_object=0, filename=name, capture_date=self._now_str(),
                          modification_date=self._now_str(), image_bit_depth=14)
        self.objects[handle] = _Object(info, bytes(data))
        self._broadcast(Event(EC.ObjectAdded, 0, (handle,)))
        self._broadcast_eos(EosRecord(CE.ObjectAddedEx, handle=handle, info=info))
        return RC.OK, handle

    def external_release(self) -> int | None:
        """The shutter button (or the shutter box's channel) was pressed: capture at the current
        settings and emit ObjectAdded (Canon: an ObjectAddedEx record). Returns the handle."""
        with self.lock:
            code, handle = self._capture()
            if handle is not None:
                self._broadcast(Event(EC.CaptureComplete, 0, ()))
            return handle

    def update_firmware(self, version: str) -> None:
        """Change what DeviceInfo reports (a firmware update) and emit DeviceInfoChanged."""
        with self.lock:
            self.firmware = version
            self._broadcast(Event(EC.DeviceInfoChanged, 0, ()))

    def add_object(self, data: bytes, filename: str = "IMG_0000.DNG", fmt: int = ObjectFormat.DNG) -> int:
        """Put a ready-made object on the card (tests, benchmarks)."""
        with self.lock:
            handle = self._next_handle
            self._next_handle += 1
            self.objects[handle] = _Object(ObjectInfo(storage_id=STORAGE_ID, format=fmt,
                                                      compressed_size=len(data), filename=filename,
                                                      capture_date=self._now_str()), data)
            return handle

    # ------------------------------------------------------------------ operations
    def handle(self, conn: _Conn, cmd: Command, data_out: bytes | None) -> Reply:
        """Answer one operation (the whole protocol logic; framing lives in the adaptors)."""
        with self.lock:
            reply = self._handle(conn, cmd, data_out)
        self.log.append((hex(cmd.code), reply.code))
        if self.faults.slow_response_s:
            time.sleep(self.faults.slow_response_s)
        return reply

    def _handle(self, conn: _Conn, cmd: Command, data: bytes | None) -> Reply:
        op, p = cmd.code, cmd.params + (0,) * (5 - len(cmd.params))
        if op == OC.GetDeviceInfo:
            return Reply(RC.OK, data=self.device_info().to_bytes())
        if op == OC.OpenSession:
            if conn.session_id is not None:
                return Reply(RC.SessionAlreadyOpened, (conn.session_id,))
            if p[0] == 0:
                return Reply(RC.InvalidParameter)
            conn.session_id = p[0]
            return Reply(RC.OK)
        if conn.session_id is None:
            return Reply(RC.SessionNotOpen)
        if op == OC.CloseSession:
            conn.session_id = None
            conn.eos_mode = False
            return Reply(RC.OK)
        if self.faults.busy_burst > 0:
            self.faults.busy_burst -= 1
            return Reply(RC.DeviceBusy)
        if op not in self._ops:
            return Reply(RC.OperationNotSupported)

        if op in (OC.GetStorageIDs, CO.GetStorageIDs):
            return Reply(RC.OK, data=encode_u32_array([STORAGE_ID]))
        if op == OC.GetStorageInfo:
            if p[0] != STORAGE_ID:
                return Reply(RC.InvalidStorageId)
            used = sum(len(o.data) for o in self.objects.values())
            cap = 32 << 30
            free = 0 if self.faults.store_full else cap - used
            return Reply(RC.OK, data=StorageInfo(0x0004, 0x0002, 0, cap, free,
                                                 0 if self.faults.store_full else 0xFFFFFFFF,
                                                 "Virtual CF card", "UNLIGHT").to_bytes())
        if op in (OC.GetObjectHandles, OC.GetNumObjects):
            if p[0] not in (STORAGE_ID, 0xFFFFFFFF):
                return Reply(RC.InvalidStorageId)
            hs = [h for h, o in sorted(self.objects.items())
                  if (not p[1] or o.info.format == p[1]) and p[2] in (0, 0xFFFFFFFF, o.info.parent_object)]
            if op == OC.GetNumObjects:
                return Reply(RC.OK, (len(hs),))
            return Reply(RC.OK, data=encode_u32_array(hs))
        if op in (OC.GetObjectInfo, CO.GetObjectInfo):
            o = self.objects.get(p[0])
            return Reply(RC.OK, data=o.info.to_bytes()) if o else Reply(RC.InvalidObjectHandle)
        if op in (OC.GetObject, CO.GetObject):
            o = self.objects.get(p[0])
            return Reply(RC.OK, data=memoryview(o.data), object_data=True) if o else Reply(RC.InvalidObjectHandle)
        if op in (OC.GetPartialObject, CO.GetPartialObject):
            o = self.objects.get(p[0])
            if not o:
                return Reply(RC.InvalidObjectHandle)
            off, size = p[1], p[2]
            if off > len(o.data):
                return Reply(RC.InvalidParameter)
            chunk = memoryview(o.data)[off:off + size]
            return Reply(RC.OK, (len(chunk),), data=chunk, object_data=True)
        if op == OC.GetThumb:
            return Reply(RC.InvalidObjectHandle) if p[0] not in self.objects else Reply(RC.NoThumbnailPresent)
        if op in (OC.DeleteObject, CO.DeleteObject):
            if p[0] == 0xFFFFFFFF:
                handles = list(self.objects)
            elif p[0] in self.objects:
                handles = [p[0]]
            else:
                return Reply(RC.InvalidObjectHandle)
            for h in handles:
                del self.objects[h]
                self._broadcast(Event(EC.ObjectRemoved, 0, (h,)))
            return Reply(RC.OK)
        if op == OC.InitiateCapture:
            if p[0] not in (0, STORAGE_ID):
                return Reply(RC.InvalidStorageId)
            code, handle = self._capture()
            if code == RC.OK:
                self._broadcast(Event(EC.CaptureComplete, cmd.transaction_id, ()))
            return Reply(code)
        if op == OC.GetDevicePropDesc:
            pr = self.props.get(p[0])
            if pr is None:
                return Reply(RC.DevicePropNotSupported)
            if p[0] == P.DateTime:
                self._set_prop(P.DateTime, self._now_str())
            return Reply(RC.OK, data=self.props[p[0]].desc.to_bytes())
        if op == OC.GetDevicePropValue:
            pr = self.props.get(p[0])
            if pr is None:
                return Reply(RC.DevicePropNotSupported)
            if p[0] == P.DateTime:
                self._set_prop(P.DateTime, self._now_str())
            pr = self.props[p[0]]
            return Reply(RC.OK, data=encode_value(pr.desc.datatype, pr.value))
        if op == OC.SetDevicePropValue:
            pr = self.props.get(p[0])
            if pr is None:
                return Reply(RC.DevicePropNotSupported)
            if not pr.desc.get_set:
                return Reply(RC.AccessDenied)
            try:
                r = Reader(data or b"", "SetDevicePropValue")
                value = r.value(pr.desc.datatype)
            except Exception:
                return Reply(RC.InvalidDevicePropFormat)
            if not pr.desc.allowed(value):
                return Reply(RC.InvalidDevicePropValue)
            self._set_prop(p[0], value)
            self._broadcast(Event(EC.DevicePropChanged, 0, (p[0],)))
            return Reply(RC.OK)
        # ---- Canon EOS
        if op == CO.SetRemoteMode:
            return Reply(RC.OK)
        if op == CO.SetEventMode:
            conn.eos_mode = bool(p[0])
            if conn.eos_mode:
                for prop, vals in self.canon_avail.items():
                    conn.eos.append(EosRecord(CE.AvailListChanged, prop=prop, values=vals))
                for prop, v in self.canon_props.items():
                    conn.eos.append(EosRecord(CE.PropValueChanged, prop=prop, value=v))
            return Reply(RC.OK)
        if op == CO.GetEvent:
            recs = list(conn.eos)
            conn.eos.clear()
            return Reply(RC.OK, data=encode_eos_events(recs))
        if op == CO.SetDevicePropValueEx:
            if not data or len(data) < 12:
                return Reply(RC.InvalidDevicePropFormat)
            size, prop, value = struct.unpack_from("<III", data, 0)
            if prop not in self.canon_avail:
                return Reply(RC.DevicePropNotSupported)
            if value not in self.canon_avail[prop]:
                return Reply(RC.InvalidDevicePropValue)
            self.canon_props[prop] = value
            self._broadcast_eos(EosRecord(CE.PropValueChanged, prop=prop, value=value))
            return Reply(RC.OK)
        if op == CO.RemoteRelease:
            code, _ = self._capture()
            return Reply(code, (0,)) if code == RC.OK else Reply(code)
        if op == CO.RemoteReleaseOn:
            if p[0] & 2:        # 2 = full press: the shutter fires
                code, _ = self._capture()
                return Reply(code)
            return Reply(RC.OK)
        if op == CO.RemoteReleaseOff:
            return Reply(RC.OK)
        # ---- Nikon
        if op == NO.InitiateCaptureRecInSdram:
            code, handle = self._capture()
            if code == RC.OK:
                self._busy_polls = self.ready_polls
                self._broadcast(Event(EC.CaptureComplete, cmd.transaction_id, ()))
            return Reply(code)
        if op == NO.DeviceReady:
            if self._busy_polls > 0:
                self._busy_polls -= 1
                return Reply(RC.DeviceBusy)
            return Reply(RC.OK)
        if op == NO.CheckEvent:
            evs = list(conn.nikon_events)
            conn.nikon_events.clear()
            return Reply(RC.OK, data=encode_check_event(evs))
        return Reply(RC.OperationNotSupported)

    def _set_prop(self, code: int, value) -> None:
        d = self.props[code].desc
        self.props[code] = _Prop(DevicePropDesc(d.code, d.datatype, d.get_set, d.factory_default,
                                                value, d.form, d.range, d.enum))

    # ------------------------------------------------------------------ faults on the wire
    def wire_reply(self, framing, cmd: Command, reply: Reply) -> tuple[list, bool]:
        """The reply as the buffers to send (data phase, response) with the fault knobs
        applied. Returns ``(buffers_or_transfers, disconnect)``: on a disconnect the buffers
        end mid-transfer and the link must be dropped after sending them."""
        transfers = []
        if reply.data is not None:
            payload = reply.data
            bufs = framing.data(cmd.code, cmd.transaction_id, payload)
            if self.faults.corrupt_length:
                kind, self.faults.corrupt_length = self.faults.corrupt_length, None
                bufs = _corrupt(framing, bufs, kind, len(payload))
            if reply.object_data and self.faults.disconnect_at_byte is not None:
                left = self.faults.disconnect_at_byte - self._object_bytes_sent
                if left < len(payload):
                    self.faults.disconnect_at_byte = None
                    self._object_bytes_sent = 0
                    transfers.append(_truncate_payload(bufs, max(0, left)))
                    return transfers, True
                self._object_bytes_sent += len(payload)
            transfers.append(bufs)
        transfers.append([framing.response(reply.code, cmd.transaction_id, reply.params)])
        return transfers, False


def _corrupt(framing, bufs, kind: str, n: int) -> list:
    hdr = bytearray(bufs[0])
    if framing.name == "usb":
        struct.pack_into("<I", hdr, 0, 0xFFFFFFF0 if kind == "huge" else 4)
    else:   # PTP/IP Start Data: total length
        struct.pack_into("<Q", hdr, 12, (1 << 40) if kind == "huge" else max(0, n - 1))
    return [bytes(hdr)] + list(bufs[1:])


def _truncate_payload(bufs: list, keep: int) -> list:
    """Keep the headers and only ``keep`` payload bytes (large buffers are payload)."""
    out = []
    for b in bufs:
        if isinstance(b, memoryview) or len(b) > 32:
            take = min(keep, len(b))
            if take:
                out.append(b[:take])
            keep -= take
            if keep <= 0:
                break
        else:
            out.append(b)
    return out


# --------------------------------------------------------------------------- USB framing adaptor
class UsbEndpoint:
    """The camera behind generic-container pipes: what the memory transport and the pyusb
    backend talk to. ``out`` holds the device→host *transfers* (each a list of buffers: one
    data container, or one response container); ``events`` come from the connection."""

    def __init__(self, camera: VirtualPtpCamera):
        self.camera = camera
        self.conn = camera.connect()
        self.parser = ContainerParser("host→camera container")
        self.out: deque[list] = deque()
        self.dead = False
        self._cmd: Command | None = None
        self._data = bytearray()
        self._in_data = False

    def host_write(self, buffers) -> None:
        if self.dead:
            raise DisconnectedError("virtual camera: link is down")
        for b in buffers:
            self.parser.receive_data(b)
        while True:
            ev = self.parser.next_event()
            if ev is NEED_DATA:
                return
            if isinstance(ev, Command):
                if ev.code in DATA_OUT_OPS:
                    self._cmd, self._data, self._in_data = ev, bytearray(), True
                    continue
                self._answer(ev, None)
            elif isinstance(ev, DataStart):
                if ev.total is not None and ev.total > MAX_DATA_OUT:
                    self._fail_link()
                    return
            elif isinstance(ev, DataChunk):
                self._data += ev.data
                if len(self._data) > MAX_DATA_OUT:
                    self._fail_link()
                    return
            elif isinstance(ev, DataEnd) and self._cmd is not None:
                cmd, self._cmd, self._in_data = self._cmd, None, False
                self._answer(cmd, bytes(self._data))

    def _fail_link(self):
        self.dead = True
        self.camera.disconnect(self.conn)

    def _answer(self, cmd: Command, data: bytes | None) -> None:
        reply = self.camera.handle(self.conn, cmd, data)
        transfers, drop = self.camera.wire_reply(UsbFraming, cmd, reply)
        self.out.extend(transfers)
        if drop:
            self.out.append(None)   # marker: the link drops here

    def next_transfer(self):
        """The next device→host transfer (list of buffers); raises at a dropped link."""
        if not self.out:
            if self.dead:
                raise DisconnectedError("virtual camera: link dropped")
            return None
        t = self.out.popleft()
        if t is None:
            self._fail_link()
            raise DisconnectedError("virtual camera: link dropped mid-transfer")
        return t

    # memory-transport interface: buffers one by one
    def host_read(self, timeout_s: float):
        while True:
            if self.out and self.out[0] is not None and not self.out[0]:
                self.out.popleft()
                continue
            if not self.out:
                if self.dead:
                    raise DisconnectedError("virtual camera: link dropped")
                raise TransportTimeout(f"virtual camera: nothing to read (waited {timeout_s:g} s)")
            if self.out[0] is None:
                self.out.popleft()
                self._fail_link()
                raise DisconnectedError("virtual camera: link dropped mid-transfer")
            return self.out[0].pop(0)

    def host_read_event(self, timeout_s: float):
        if self.dead:
            raise DisconnectedError("virtual camera: link dropped")
        ev = self.conn.wait_event(timeout_s)
        return None if ev is None else UsbFraming.event(ev.code, ev.transaction_id, ev.params)

    def host_cancel(self, tid: int) -> None:
        self.out.clear()

    def close(self) -> None:
        self.camera.disconnect(self.conn)


def register(name: str, camera: VirtualPtpCamera) -> VirtualPtpCamera:
    """Make ``virtual://name`` reach ``camera`` through capture's memory transport."""
    from capture.transport.memory import register_responder

    register_responder(name, lambda: UsbEndpoint(camera))
    return camera


import contextlib  # noqa: E402
import itertools  # noqa: E402

_names = itertools.count()


@contextlib.contextmanager
def serve(camera: VirtualPtpCamera, transport: str = "memory", *, name: str | None = None):
    """Make ``camera`` reachable over ``transport`` ("memory", "usb" or "ptpip"); yields
    ``(url, usb_backend)`` — pass both to ``PtpCamera.open(url, usb_backend=...)``."""
    if transport == "memory":
        from capture.transport.memory import unregister_responder
        name = name or f"vcam{next(_names)}"
        register(name, camera)
        try:
            yield f"virtual://{name}", None
        finally:
            unregister_responder(name)
    elif transport == "usb":
        from capture.transport.usb import list_devices
        from sim.usb_backend import VirtualUsbBackend
        backend = VirtualUsbBackend(camera)
        yield list_devices(backend)[0]["url"], backend
    elif transport == "ptpip":
        from sim.ptpip_server import PtpIpServer
        server = PtpIpServer(camera)
        host, port = server.start()
        try:
            yield f"ptpip://{host}:{port}", None
        finally:
            server.stop()
    else:
        raise ValueError(f"transport must be memory, usb or ptpip, got {transport!r}")
