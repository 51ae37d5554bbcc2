"""The high-level tethering API: one :class:`PtpCamera` per connected camera.

The session runner (``capture/runner.py``) and ``unlight capture shoot`` use only this
module. Under it: :mod:`capture.ptp` (sans-IO codec, state machine, vendor drivers) and
:mod:`capture.transport` (USB, PTP/IP, in-memory).

Objects
-------
PtpCamera
    ``open(url, *, usb_backend=None, timeout_s=5.0)``; ``identity``; ``set_exposure``;
    ``get_exposure``; ``trigger``; ``wait_object``; ``handles``; ``object_info``;
    ``download``; ``delete``; ``drain_events``; ``camera_time``; ``close``; context manager.
Exposure
    frozen: ``exposure_s`` (Fraction, nominal seconds), ``f_number`` (float), ``iso`` (int).
NewObject
    frozen: ``handle`` (int), ``info`` (:class:`~capture.ptp.codec.ObjectInfo`),
    ``event_time_ns`` (host ``time.time_ns()`` when the ObjectAdded arrived).
ObjectInfo, Event
    re-exported from :mod:`capture.ptp.codec` / :mod:`capture.ptp.session`.
Errors
    :class:`PtpLocalError`, :class:`PtpRemoteError` (``code``), :class:`PtpProtocolError`,
    :class:`TransportError`, :class:`DisconnectedError`, :class:`TransportTimeout`,
    :class:`DeviceBusyError`, :class:`StoreFullError`, :class:`CameraUrlError` — all
    :class:`rigs.errors.UnlightError` subclasses (re-exported from :mod:`capture.errors`).

Examples
--------
>>> with PtpCamera.open("virtual://structure") as cam:            # doctest: +SKIP
...     cam.set_exposure(exposure_s=Fraction(1, 125), f_number=8, iso=100)
...     known = set(cam.handles())
...     t_ns = cam.trigger()
...     obj = cam.wait_object(timeout_s=10, known_handles=known)
...     with open("0000_00.dng", "wb") as f:
...         cam.download(obj.handle, f)
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from fractions import Fraction

from capture.errors import (CameraUrlError, DeviceBusyError, DisconnectedError, PtpLocalError,
                            PtpProtocolError, PtpRemoteError, StoreFullError, TransportError,
                            TransportTimeout)
from capture.ptp.client import PtpClient
from capture.ptp.codec import ObjectInfo
from capture.ptp.codes import EventCode, VendorExtension
from capture.ptp.exposure import Exposure
from capture.ptp.session import Event
from capture.urls import CameraUrl, parse_camera_url

__all__ = ["PtpCamera", "Exposure", "NewObject", "ObjectInfo", "Event", "open_transport",
           "PtpLocalError", "PtpRemoteError", "PtpProtocolError", "TransportError",
           "DisconnectedError", "TransportTimeout", "DeviceBusyError", "StoreFullError",
           "CameraUrlError", "DEFAULT_CHUNK"]

#: GetPartialObject chunk size: large enough that per-transaction overhead is < 1 %
DEFAULT_CHUNK = 8 << 20


@dataclass(frozen=True)
class NewObject:
    handle: int
    info: ObjectInfo
    event_time_ns: int


def open_transport(url: CameraUrl, *, usb_backend=None, timeout_s: float = 5.0):
    """Open the transport a parsed camera URL names."""
    if url.scheme == "virtual":
        from capture.transport.memory import MemoryTransport
        return MemoryTransport(url.name)
    if url.scheme == "ptpip":
        from capture.transport.ptpip import PtpIpTransport
        return PtpIpTransport(url.host, url.port, timeout_s=timeout_s)
    if url.scheme == "usb":
        from capture.transport.usb import UsbTransport
        return UsbTransport.find(url.vendor_id, url.product_id, url.serial, backend=usb_backend)
    raise CameraUrlError(f"unsupported camera URL {url}")


def choose_driver(info):
    """Vendor behaviour from DeviceInfo's VendorExtensionID (libgphoto2 also fixes up bodies
    that report Microsoft's MTP id 0x6: the manufacturer string then decides)."""
    from capture.ptp.canon import CanonEosDriver
    from capture.ptp.generic import GenericDriver
    from capture.ptp.nikon import NikonDriver

    vid = info.vendor_extension_id
    maker = info.manufacturer.lower()
    if vid == VendorExtension.Microsoft:
        vid = VendorExtension.Canon if "canon" in maker else VendorExtension.Nikon if "nikon" in maker else vid
    if vid == VendorExtension.Canon and 0x9116 in info.operations_supported:
        return CanonEosDriver
    if vid == VendorExtension.Nikon:
        return NikonDriver
    return GenericDriver


class PtpCamera:
    """A PTP camera with an open session. Use :meth:`open`; close it (or use ``with``).

    After a :class:`TransportError` or :class:`PtpProtocolError` the camera object is
    unusable (as h11 refuses use after an error: reopen a wedged camera, never limp on): open the URL again, and
    resume an interrupted download with ``download(handle, f, offset=bytes_already_written)``.
    """

    def __init__(self, transport, *, timeout_s: float = 5.0, url: str = ""):
        self.url = url
        self.transport = transport
        self.client = PtpClient(transport, timeout_s=timeout_s)
        self._events = self.client.event_queue()    # bounded: a flood is dropped and counted
        self._closed = False
        try:
            self.device_info = self.client.get_device_info()
            self.driver = choose_driver(self.device_info)(self.client, self.device_info)
            self.client.open_session(1)
            self.driver.setup()
        except BaseException:
            transport.close()
            raise

    @classmethod
    def open(cls, url: str, *, usb_backend=None, timeout_s: float = 5.0) -> "PtpCamera":
        """Open ``url`` (``ptpip://…``, ``usb://…``, ``virtual://…``), read DeviceInfo, open a
        session and prepare the vendor mode (Canon: remote + event mode).

        Parameters
        ----------
        url : str
        usb_backend : pyusb backend, optional
            Passed to ``usb.core.find(backend=...)`` (tests pass ``sim.usb_backend``'s).
        timeout_s : float
            Timeout of every read on the link.
        """
        parsed = parse_camera_url(url)
        transport = open_transport(parsed, usb_backend=usb_backend, timeout_s=timeout_s)
        return cls(transport, timeout_s=timeout_s, url=str(parsed))

    # ------------------------------------------------------------------ identity
    @property
    def identity(self) -> dict:
        i = self.device_info
        return {"manufacturer": i.manufacturer, "model": i.model, "serial": i.serial_number,
                "device_version": i.device_version,
                "vendor_extension_id": i.vendor_extension_id, "vendor": self.driver.vendor}

    @property
    def vendor(self) -> str:
        return self.driver.vendor

    def _live(self):
        if self._closed:
            raise PtpLocalError(f"camera {self.url or self.transport.description} is closed")

    # ------------------------------------------------------------------ exposure
    def set_exposure(self, *, exposure_s: Fraction | None = None, f_number: float | None = None,
                     iso: int | None = None) -> Exposure:
        """Set what is given, each snapped to the nearest value the camera allows (its
        DevicePropDesc enumeration or range; Canon: its AvailListChanged list), and return
        what the camera reports afterwards — the values to record."""
        self._live()
        for name, v in (("exposure_s", exposure_s), ("f_number", f_number), ("iso", iso)):
            if v is not None and not float(v) > 0:
                raise PtpLocalError(f"set_exposure: {name} must be > 0, got {v!r}")
        return self.driver.set_exposure(exposure_s, f_number, iso)

    def get_exposure(self) -> Exposure:
        self._live()
        return self.driver.get_exposure()

    # ------------------------------------------------------------------ capture
    def trigger(self) -> int:
        """Fire the shutter (InitiateCapture, Canon RemoteRelease, Nikon
        InitiateCaptureRecInSdram + DeviceReady); returns host ``time.time_ns()`` taken just
        before the request went out."""
        self._live()
        t_ns = time.time_ns()
        self.driver.trigger()
        return t_ns

    def wait_object(self, *, timeout_s: float, known_handles: set[int] | None = None) -> NewObject:
        """Wait for the next ObjectAdded whose handle is not in ``known_handles`` (Canon: via
        GetEvent polling). Other events are kept for :meth:`drain_events`. Matching is by
        handle, never by the camera's file name.

        Raises
        ------
        StoreFullError
            A StoreFull event arrived.
        TransportTimeout
            No new object within ``timeout_s``.
        """
        self._live()
        known = set(known_handles or ())
        deadline = time.monotonic() + timeout_s
        pending = list(getattr(self.driver, "drain_pending", lambda: [])())
        while True:
            for i, ev in enumerate(pending):
                if ev.code == EventCode.StoreFull:
                    self._events.extend(pending[i + 1:])
                    raise StoreFullError(f"{self.url}: camera reports its storage is full (StoreFull event)",
                                         code=0x200C)
                if ev.code == EventCode.ObjectAdded and ev.params and ev.params[0] not in known:
                    t_ns = time.time_ns()
                    self._events.extend(pending[i + 1:])
                    handle = ev.params[0]
                    return NewObject(handle, self.object_info(handle), t_ns)
                if ev.code == EventCode.DeviceInfoChanged:
                    self._refresh_device_info()
                self._events.append(ev)
            pending = []
            left = deadline - time.monotonic()
            if left <= 0:
                # Not every camera says StoreFull: a Canon EOS in event mode just takes no
                # picture. Ask the storage before blaming the link, so a full card stops the
                # run with the right message instead of four object timeouts.
                full = self._full_storage()
                if full:
                    raise StoreFullError(f"{self.url}: no new object within {timeout_s:g} s and the "
                                         f"camera reports no free space ({full})", code=0x200C)
                raise TransportTimeout(f"{self.url}: no new object (ObjectAdded) within {timeout_s:g} s")
            pending = self.driver.poll_events(min(left, 0.5))

    def _full_storage(self) -> str | None:
        """The description of a storage with no room left, or None (also when the camera
        cannot tell: StorageInfo is advice here, the timeout stands on its own)."""
        try:
            ids = self.client.get_storage_ids()
            for sid in ids:
                info = self.client.get_storage_info(sid)
                if info.free_space_images == 0 or (info.max_capacity and info.free_space_bytes == 0):
                    return f"storage 0x{sid:08X} {info.description!r}".rstrip()
        except (PtpRemoteError, TransportError):
            return None
        return None

    def drain_events(self) -> list[Event]:
        """Every event received and not yet consumed (call after each bracket)."""
        self._live()
        out = self._events.drain() + list(getattr(self.driver, "drain_pending", lambda: [])())
        fresh = self.driver.poll_events(0.0)
        if any(e.code == EventCode.DeviceInfoChanged for e in fresh):
            self._refresh_device_info()
        return out + fresh

    def _refresh_device_info(self) -> None:
        """DeviceInfoChanged: re-read DeviceInfo (identity, operations, properties)."""
        self.device_info = self.client.get_device_info()
        self.driver.info = self.device_info

    # ------------------------------------------------------------------ objects
    def handles(self) -> list[int]:
        self._live()
        return self.client.get_object_handles(0xFFFFFFFF, 0, 0)

    def object_info(self, handle: int) -> ObjectInfo:
        """ObjectInfo (``filename`` is the camera's and untrusted: never use it as a path)."""
        self._live()
        if not self.driver.has_op(0x1008) and handle in self.driver.object_cache:
            return self.driver.object_cache[handle]
        return self.client.get_object_info(handle)

    def download(self, handle: int, fileobj, *, offset: int = 0, chunk_size: int = DEFAULT_CHUNK,
                 progress=None, size: int | None = None) -> int:
        """Write the object's bytes from ``offset`` on to ``fileobj`` (``.write``) in
        GetPartialObject chunks; returns the object's total size (offset + bytes written).

        ``progress(done_bytes, total_bytes)`` is called after every chunk. After a
        :class:`DisconnectedError` reopen the camera and call again with ``offset`` = the
        bytes already written. Without GetPartialObject support only ``offset=0`` works
        (GetObject).
        """
        self._live()
        if chunk_size <= 0 or chunk_size > 0xFFFFFFFF:
            raise PtpLocalError(f"chunk_size {chunk_size} must be in 1..2^32-1")
        if size is None:
            size = self.object_info(handle).compressed_size
        if offset < 0 or offset > size:
            raise PtpLocalError(f"download offset {offset} outside object of {size} bytes")
        write = fileobj.write
        if not self.driver.can_partial():
            if offset:
                raise PtpLocalError("camera lacks GetPartialObject: cannot resume a download")
            n = self.client.get_object(handle, write, max_size=size)
            if n != size:
                raise PtpProtocolError(f"GetObject({handle:#x}) sent {n} bytes, ObjectInfo says {size}")
            if progress:
                progress(n, size)
            return n
        unknown = size == 0xFFFFFFFF    # ObjectInfo's u32 cannot say: read until a short chunk
        done = offset
        while done < size:
            want = min(chunk_size, size - done)
            n = self.driver.get_partial(handle, done, want, write)
            if n <= 0 and not unknown:
                raise PtpProtocolError(f"GetPartialObject({handle:#x}, {done}) returned no data "
                                       f"before the {size} bytes ObjectInfo announced")
            done += n
            if progress:
                progress(done, size)
            if unknown and n < want:
                break
        return done

    def delete(self, handle: int) -> None:
        self._live()
        self.driver.delete(handle)

    def camera_time(self) -> str | None:
        """The camera's clock (DateTime 0x5011, ``YYYYMMDDThhmmss``), or None."""
        self._live()
        return self.driver.camera_time()

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        init = self.client.initiator
        try:
            if init.state.name == "ERROR":
                # a transaction died half way: ask the device to drop it (USB class Cancel
                # request, PTP/IP Cancel packet) so the next session starts clean
                self.transport.cancel(init.tid)
            elif init.session_id is not None:
                self.client.close_session()
        except Exception:  # noqa: BLE001 - closing a dead link must not mask the error that killed it
            pass
        finally:
            self.transport.close()

    def __enter__(self) -> "PtpCamera":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
