"""USB Still Image Capture Device class transport (PIMA 15740 over USB, "USB Still Image
Capture Device Definition" 1.0) through pyusb.

- Found by interface class/subclass/protocol 6/1/1; the interface is claimed (a kernel
  driver detached where the backend supports it).
- Bulk OUT carries command and data containers (a transfer whose length is a multiple of
  wMaxPacketSize ends with a zero-length packet), bulk IN the data and response containers
  (a transfer ends on a short packet or a ZLP: ZLPs are swallowed here), interrupt IN the
  event containers.
- Class requests on the control pipe: Cancel (0x64), Device Reset (0x66),
  Get Device Status (0x67).
- The pyusb backend is injectable (``backend=``): ``usb.core.find(backend=...)`` — tests pass
  :class:`sim.usb_backend.VirtualUsbBackend`; by default ``libusb_package``'s libusb-1.0.

Objects
-------
UsbTransport (``find``), list_devices, default_backend
"""

from __future__ import annotations

import array
import errno
import struct
import time

from capture.errors import DisconnectedError, PtpProtocolError, TransportError, TransportTimeout
from capture.ptp.codes import USB_STILL_IMAGE_CLASS, UsbClassRequest as CR
from capture.ptp.session import UsbFraming
from capture.transport.base import Transport

READ_SIZE = 1 << 20     # a multiple of every wMaxPacketSize (64, 512, 1024)


def default_backend():
    """libusb-1.0 from the ``libusb_package`` wheel (no system package needed)."""
    try:
        import libusb_package
    except ImportError as exc:
        raise TransportError(f"USB support needs pyusb and libusb-package: {exc}") from None
    be = libusb_package.get_libusb1_backend()
    if be is None:
        raise TransportError("no libusb-1.0 backend could be loaded (libusb_package)")
    return be


def _ptp_interface(dev):
    for cfg in dev:
        for intf in cfg:
            if (intf.bInterfaceClass, intf.bInterfaceSubClass, intf.bInterfaceProtocol) == USB_STILL_IMAGE_CLASS:
                return cfg, intf
    return None, None


def _string(dev, index) -> str:
    import usb.util
    if not index:
        return ""
    try:
        return usb.util.get_string(dev, index) or ""
    except Exception:  # noqa: BLE001 - a device that cannot answer string descriptors still works
        return ""


def list_devices(backend=None) -> list[dict]:
    """Every USB device with a Still Image (6/1/1) interface: ids, serial, names, url."""
    import usb.core

    backend = backend or default_backend()
    out = []
    for dev in usb.core.find(find_all=True, backend=backend) or []:
        cfg, intf = _ptp_interface(dev)
        if intf is None:
            continue
        serial = _string(dev, dev.iSerialNumber)
        out.append({"vendor_id": f"{dev.idVendor:04x}", "product_id": f"{dev.idProduct:04x}",
                    "serial": serial, "manufacturer": _string(dev, dev.iManufacturer),
                    "product": _string(dev, dev.iProduct), "bus": dev.bus, "address": dev.address,
                    "url": f"usb://{dev.idVendor:04x}:{dev.idProduct:04x}" + (f"/{serial}" if serial else "")})
    return out


def _usb_error(exc, what: str, description: str):
    import usb.core
    if isinstance(exc, usb.core.USBTimeoutError) or getattr(exc, "errno", None) == errno.ETIMEDOUT:
        return TransportTimeout(f"{description}: {what} timed out")
    if getattr(exc, "errno", None) in (errno.ENODEV, errno.ENOENT, errno.ESHUTDOWN, errno.EIO) \
            or getattr(exc, "backend_error_code", None) in (-4, -1):
        return DisconnectedError(f"{description}: {what}: device disconnected ({exc})")
    return TransportError(f"{description}: {what} failed: {exc}")


class UsbTransport(Transport):
    framing = UsbFraming

    def __init__(self, dev, *, description: str = "usb"):
        import usb.core
        import usb.util

        self.dev = dev
        self.description = description
        cfg, intf = _ptp_interface(dev)
        if intf is None:
            raise TransportError(f"{description}: device has no Still Image interface (class 6/1/1)")
        try:
            try:
                active = dev.get_active_configuration()
            except usb.core.USBError:
                active = None
            if active is None or active.bConfigurationValue != cfg.bConfigurationValue:
                dev.set_configuration(cfg.bConfigurationValue)
            self.intf_number = intf.bInterfaceNumber
            try:
                if dev.is_kernel_driver_active(self.intf_number):
                    dev.detach_kernel_driver(self.intf_number)
            except (NotImplementedError, usb.core.USBError):
                pass
            usb.util.claim_interface(dev, self.intf_number)
        except usb.core.USBError as exc:
            raise TransportError(f"{description}: cannot claim the PTP interface: {exc} "
                                 f"(another program, e.g. gvfs, may hold the camera)") from None
        d = usb.util
        eps = list(intf)
        pick = lambda direction, kind: next((e for e in eps if d.endpoint_direction(e.bEndpointAddress) == direction  # noqa: E731
                                             and d.endpoint_type(e.bmAttributes) == kind), None)
        self.ep_out = pick(d.ENDPOINT_OUT, d.ENDPOINT_TYPE_BULK)
        self.ep_in = pick(d.ENDPOINT_IN, d.ENDPOINT_TYPE_BULK)
        self.ep_int = pick(d.ENDPOINT_IN, d.ENDPOINT_TYPE_INTR)
        if self.ep_out is None or self.ep_in is None:
            raise TransportError(f"{description}: PTP interface lacks bulk IN/OUT endpoints")
        self.max_packet_out = self.ep_out.wMaxPacketSize or 512
        self._bufs = [array.array("B", bytes(READ_SIZE)), array.array("B", bytes(READ_SIZE))]
        self._which = 0
        self._closed = False

    @classmethod
    def find(cls, vendor_id: int, product_id: int, serial: str | None = None, *, backend=None) -> "UsbTransport":
        import usb.core

        url = f"usb://{vendor_id:04x}:{product_id:04x}" + (f"/{serial}" if serial else "")
        backend = backend or default_backend()
        devs = [d for d in (usb.core.find(find_all=True, idVendor=vendor_id, idProduct=product_id,
                                          backend=backend) or []) if _ptp_interface(d)[1] is not None]
        if serial is not None:
            devs = [d for d in devs if _string(d, d.iSerialNumber) == serial]
        if not devs:
            raise TransportError(f"{url}: no such USB PTP camera connected (see `unlight capture devices`)")
        if len(devs) > 1:
            raise TransportError(f"{url}: {len(devs)} matching cameras: add the serial, usb://VID:PID/SERIAL")
        return cls(devs[0], description=url)

    @staticmethod
    def _ms(timeout_s: float) -> int:
        return max(1, int(timeout_s * 1000))     # 0 means "forever" to libusb: never pass it

    def _check(self):
        if self._closed:
            raise DisconnectedError(f"{self.description}: transport is closed")

    def write(self, buffers, timeout_s: float) -> None:
        import usb.core
        self._check()
        # one container = one transfer (header and payload together)
        data = b"".join(bytes(b) for b in buffers) if len(buffers) != 1 else buffers[0]
        try:
            n = self.dev.write(self.ep_out, data, self._ms(timeout_s))
            if n != len(data):
                raise TransportError(f"{self.description}: short bulk write ({n} of {len(data)} bytes)")
            if len(data) % self.max_packet_out == 0:
                self.dev.write(self.ep_out, b"", self._ms(timeout_s))   # zero-length packet ends it
        except usb.core.USBError as exc:
            raise _usb_error(exc, "bulk write", self.description) from None

    def read(self, timeout_s: float):
        import usb.core
        self._check()
        deadline = time.monotonic() + timeout_s
        buf = self._bufs[self._which]
        self._which ^= 1
        while True:
            try:
                n = self.dev.read(self.ep_in, buf, self._ms(max(0.001, deadline - time.monotonic())))
            except usb.core.USBError as exc:
                raise _usb_error(exc, "bulk read", self.description) from None
            if n:
                return memoryview(buf)[:n]
            if time.monotonic() >= deadline:    # only zero-length packets: the transfer ended
                raise TransportTimeout(f"{self.description}: no data within {timeout_s:g} s")

    def read_event(self, timeout_s: float):
        import usb.core
        self._check()
        if self.ep_int is None:
            if timeout_s > 0:
                time.sleep(timeout_s)
            return None
        try:
            data = self.dev.read(self.ep_int, self.ep_int.wMaxPacketSize or 64, self._ms(max(timeout_s, 0.001)))
        except usb.core.USBTimeoutError:
            return None
        except usb.core.USBError as exc:
            err = _usb_error(exc, "interrupt read", self.description)
            if isinstance(err, TransportTimeout):
                return None
            raise err from None
        return bytes(data) or None

    # ---- class requests (USB Still Image class 5.2)
    def cancel(self, transaction_id: int) -> None:
        """Cancel Request 0x64: data = CancellationCode 0x4001 + the transaction id."""
        self._ctrl(0x21, CR.CancelRequest, struct.pack("<HI", 0x4001, transaction_id))

    def reset(self) -> None:
        """Device Reset Request 0x66: the device closes the session and clears its pipes."""
        self._ctrl(0x21, CR.DeviceReset, None)

    def device_status(self) -> tuple[int, tuple[int, ...]]:
        """Get Device Status 0x67 → (response code, stalled endpoint numbers)."""
        raw = bytes(self._ctrl(0xA1, CR.GetDeviceStatus, 32))
        if len(raw) < 4:
            raise PtpProtocolError(f"{self.description}: Get Device Status returned {len(raw)} bytes")
        length, code = struct.unpack_from("<HH", raw, 0)
        if length < 4 or length > len(raw) or (length - 4) % 4:
            raise PtpProtocolError(f"{self.description}: Get Device Status length field {length} invalid")
        return code, struct.unpack_from(f"<{(length - 4) // 4}I", raw, 4)

    def _ctrl(self, bm, req, data_or_len):
        import usb.core
        try:
            return self.dev.ctrl_transfer(bm, req, 0, self.intf_number, data_or_len, 2000)
        except usb.core.USBError as exc:
            raise _usb_error(exc, f"class request 0x{req:02X}", self.description) from None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            import usb.util
            usb.util.release_interface(self.dev, self.intf_number)
            usb.util.dispose_resources(self.dev)
        except Exception:  # noqa: BLE001 - releasing a vanished device must not mask the original error
            pass
