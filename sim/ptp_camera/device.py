"""The virtual camera's device model: storage and objects, device properties with real
DevicePropDescs, host connections with their event queues, capture, and the dispatch of
every operation through a dict ``{opcode: handler}`` (:mod:`sim.ptp_camera.operations`,
:mod:`sim.ptp_camera.vendors`).

Objects
-------
VirtualPtpCamera       the camera (see its docstring)
Connection             one host connection: session and event queues
StoredObject           an object on the card: ObjectInfo and bytes
default_frame_source   frames from the sim sensor model over a small synthetic radiance
"""

from __future__ import annotations

import datetime as _dt
import threading
import time
from collections import deque
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Callable

import numpy as np

from capture.ptp import exposure as X
from capture.ptp.canon import EosRecord
from capture.ptp.codec import FORM_ENUM, FORM_RANGE, DeviceInfo, DevicePropDesc, ObjectInfo
from capture.ptp.codes import (CanonEvent as CE, CanonOperation as CO, CanonProp as CP, DataType,
                               DevicePropCode as P, EventCode as EC, NikonOperation as NO,
                               NikonProp as NP, ObjectFormat, OperationCode as OC,
                               ResponseCode as RC, VendorExtension)
from capture.ptp.session import Command, Event
from sim.ptp_camera.faults import Faults
from sim.ptp_camera.link import Framing, Link
from sim.ptp_camera.operations import (GENERIC_OPERATIONS, NEVER_BUSY, SESSIONLESS, STORAGE_ID,
                                       Handler, Reply)
from sim.ptp_camera.usb import UsbEndpoint
from sim.ptp_camera.vendors import NIKON_OPERATIONS, canon_operations

#: ``frame_source(settings) -> (bytes, ext)``; settings: exposure_s (Fraction), f_number, iso
FrameSource = Callable[[dict[str, Any]], tuple[bytes, str]]


def default_frame_source(vendor: str = "generic", width: int = 96, height: int = 64,
                         seed: int = 0) -> FrameSource:
    """A frame source over the sim sensor model and a small synthetic radiance (a smooth
    colour ramp of 5…55 HDR units); each capture draws fresh noise from ``seed``'s stream."""
    from sim.sensor import probe_sensor, structure_sensor

    sensor = (probe_sensor if vendor == "nikon" else structure_sensor)(width=width, height=height)
    y, x = np.mgrid[0:height, 0:width]
    radiance = np.stack([5 + 50 * x / width, 5 + 50 * y / height, np.full(x.shape, 20.0)],
                        -1).astype(np.float32)
    rng = np.random.default_rng(seed)

    def frame(settings: dict[str, Any]) -> tuple[bytes, str]:
        return sensor.capture(radiance, exposure_s=settings["exposure_s"], f_number=settings["f_number"],
                              iso=settings["iso"], rng=rng), "dng"
    return frame


@dataclass
class StoredObject:
    info: ObjectInfo
    data: bytes


class Connection:
    """One host connection: session state and its event queues."""

    def __init__(self, camera: VirtualPtpCamera):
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


class VirtualPtpCamera:
    """A virtual PTP camera: the responder side of the protocol ``capture`` speaks.

    It keeps storage, objects, device properties with real DevicePropDescs (enumerations of
    the standard third-stop shutter speeds 30 s … 1/8000 s, apertures f/1.4 … f/22, ISO
    100 … 6400), answers every operation it advertises in DeviceInfo (``operations``: its
    ``{opcode: handler}`` table), emits events, and on a capture asks its
    ``frame_source(settings) -> (bytes, ext)`` for the image at the exposure it is set to.

    Personalities (``vendor``): ``"generic"`` (PIMA 15740 only), ``"canon"`` (EOS:
    remote/event mode, GetEvent records, SetDevicePropValueEx, RemoteRelease, D101-D103
    codes) and ``"nikon"`` (InitiateCaptureRecInSdram, DeviceReady busy polling, CheckEvent,
    0xD100).

    Parameters
    ----------
    vendor : "generic" | "canon" | "nikon"
    frame_source : callable(settings) -> (bytes, ext), optional
        ``settings``: ``exposure_s`` Fraction, ``f_number`` float, ``iso`` int. Default:
        :func:`default_frame_source`; the virtual world passes ``VirtualWorld(...).frame_source(role)``.
    serial : str
    name : str
        Friendly name (PTP/IP Init Command Ack).
    ready_polls : int
        Nikon: DeviceReady answers DeviceBusy this many times after a capture.
    canon_release_on_off : bool
        Canon: a newer body with RemoteReleaseOn/Off instead of RemoteRelease.
    """

    def __init__(self, vendor: str = "generic", frame_source: FrameSource | None = None, *, serial: str = "UNL0001",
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
        self.objects: dict[int, StoredObject] = {}
        self._next_handle = 0x00010001
        self.conns: list[Connection] = []
        self.ready_polls = ready_polls    # Nikon: DeviceReady answers busy this many times after a capture
        self.busy_polls = 0
        self.captures = 0
        self.props: dict[int, DevicePropDesc] = {}
        self.canon_avail: dict[int, tuple[int, ...]] = {}    # Canon: property → allowed codes
        self.canon_props: dict[int, int] = {}                # Canon: property → current code
        self._init_props()
        self.log: list[tuple[str, int]] = []   # (op code, response code) of every operation
        self.operations: dict[int, Handler] = (
            canon_operations(canon_release_on_off) if vendor == "canon"
            else NIKON_OPERATIONS if vendor == "nikon" else GENERIC_OPERATIONS)

    # ------------------------------------------------------------------ properties
    def _add(self, code: int, dtype: int, current: Any, *, enum: Any = None, rng: Any = None,
             get_set: int = 1) -> None:
        form = FORM_ENUM if enum is not None else FORM_RANGE if rng is not None else 0
        self.props[code] = DevicePropDesc(code, dtype, get_set, current, current, form,
                                          tuple(rng or ()), tuple(enum or ()))

    def _init_props(self) -> None:
        speeds = [s for s in X.SHUTTER_SPEEDS]
        fnums = [n for n in X.F_NUMBERS if 1.4 <= n <= 22]
        isos = [i for i in X.ISOS if i <= 6400]
        self._add(P.BatteryLevel, DataType.UINT8, 80, rng=(0, 100, 1), get_set=0)
        self._add(P.ExposureProgramMode, DataType.UINT16, 2, enum=(1, 2, 3, 4))
        self._add(P.StillCaptureMode, DataType.UINT16, 1, enum=(1, 2))
        self._add(P.DateTime, DataType.STR, self.now_str())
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
    def now_str() -> str:
        return _dt.datetime.now().strftime("%Y%m%dT%H%M%S")

    def settings(self) -> dict[str, Any]:
        """The exposure the camera would capture with now."""
        if self.vendor == "canon":
            return {"exposure_s": X.CANON_SHUTTER[self.canon_props[CP.ShutterSpeed]],
                    "f_number": X.CANON_APERTURE[self.canon_props[CP.Aperture]],
                    "iso": X.CANON_ISO[self.canon_props[CP.ISOSpeed]]}
        if self.vendor == "nikon":
            t = X.nikon_decode_exposure(self.props[NP.ExposureTime].current)
        else:
            t = X.units_to_exposure(self.props[P.ExposureTime].current)
        return {"exposure_s": t, "f_number": self.props[P.FNumber].current / 100,
                "iso": int(self.props[P.ExposureIndex].current)}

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
    def connect(self) -> Connection:
        with self.lock:
            c = Connection(self)
            self.conns.append(c)
            return c

    def open_link(self, framing: Framing) -> Link:
        """A new host connection over ``framing`` (what a PTP/IP server serves)."""
        return Link(self, framing)

    def usb_endpoint(self) -> UsbEndpoint:
        """A new host connection behind generic-container pipes (USB, in-memory)."""
        return UsbEndpoint(self)

    def disconnect(self, conn: Connection) -> None:
        with self.lock:
            conn.closed = True
            with conn.cond:
                conn.cond.notify_all()
            if conn in self.conns:
                self.conns.remove(conn)

    def broadcast(self, ev: Event) -> None:
        for c in list(self.conns):
            if c.session_id is None:
                continue
            if self.vendor == "nikon":
                c.nikon_events.append(ev)
            elif self.vendor == "canon" and c.eos_mode:
                continue    # EOS in event mode reports through GetEvent records only
            else:
                c.push_event(ev)

    def broadcast_eos(self, rec: EosRecord) -> None:
        for c in list(self.conns):
            if c.eos_mode:
                c.eos.append(rec)

    # ------------------------------------------------------------------ capture
    def capture(self) -> tuple[int, int | None]:
        """Take a frame; returns (response code, handle)."""
        if self.faults.store_full:
            self.broadcast(Event(EC.StoreFull, 0, (STORAGE_ID,)))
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
                          parent_object=0, filename=name, capture_date=self.now_str(),
                          modification_date=self.now_str(), image_bit_depth=14)
        self.objects[handle] = StoredObject(*self.faults.bend_object(info, bytes(data)))
        self.broadcast(Event(EC.ObjectAdded, 0, (handle,)))
        self.broadcast_eos(EosRecord(CE.ObjectAddedEx, handle=handle, info=info))
        return RC.OK, handle

    def external_release(self) -> int | None:
        """The shutter button (or the shutter box's channel) was pressed: capture at the current
        settings and emit ObjectAdded (Canon: an ObjectAddedEx record). Returns the handle."""
        with self.lock:
            code, handle = self.capture()
            if handle is not None:
                self.broadcast(Event(EC.CaptureComplete, 0, ()))
            return handle

    def update_firmware(self, version: str) -> None:
        """Change what DeviceInfo reports (a firmware update) and emit DeviceInfoChanged."""
        with self.lock:
            self.firmware = version
            self.broadcast(Event(EC.DeviceInfoChanged, 0, ()))

    def add_object(self, data: bytes, filename: str = "IMG_0000.DNG", fmt: int = ObjectFormat.DNG) -> int:
        """Put a ready-made object on the card (tests, benchmarks)."""
        with self.lock:
            handle = self._next_handle
            self._next_handle += 1
            self.objects[handle] = StoredObject(ObjectInfo(storage_id=STORAGE_ID, format=fmt,
                                                      compressed_size=len(data), filename=filename,
                                                      capture_date=self.now_str()), data)
            return handle

    # ------------------------------------------------------------------ operations
    def handle(self, conn: Connection, cmd: Command, data_out: bytes | None) -> Reply:
        """Answer one operation: the checks every operation shares, then its handler."""
        with self.lock:
            reply = self._handle(conn, cmd, data_out)
            if self.faults.event_flood:     # a flood on this connection's event pipe
                n, self.faults.event_flood = self.faults.event_flood, 0
                with conn.cond:
                    conn.events.extend(Event(EC.DevicePropChanged, 0, (P.BatteryLevel,)) for _ in range(n))
                    conn.cond.notify_all()
        self.log.append((hex(cmd.code), reply.code))
        if self.faults.slow_response_s:
            time.sleep(self.faults.slow_response_s)
        return reply

    def _handle(self, conn: Connection, cmd: Command, data: bytes | None) -> Reply:
        op = cmd.code
        if op not in SESSIONLESS and conn.session_id is None:
            return Reply(RC.SessionNotOpen)
        if op not in NEVER_BUSY and self.faults.busy_burst > 0:
            self.faults.busy_burst -= 1
            return Reply(RC.DeviceBusy)
        handler = self.operations.get(op)
        if handler is None:
            return Reply(RC.OperationNotSupported)
        p = cmd.params + (0,) * (5 - len(cmd.params))
        return handler(self, conn, cmd, (p[0], p[1], p[2], p[3], p[4]), data)

    def set_prop(self, code: int, value: Any) -> None:
        d = self.props[code]
        self.props[code] = DevicePropDesc(d.code, d.datatype, d.get_set, d.factory_default,
                                          value, d.form, d.range, d.enum)
