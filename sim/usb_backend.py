"""A pyusb backend (``usb.backend.IBackend``) presenting virtual PTP cameras as USB devices,
so that ``usb.core.find(backend=VirtualUsbBackend(camera))`` finds a device with a Still
Image interface (class 6/1/1: bulk OUT 0x01, bulk IN 0x82, interrupt IN 0x83) and
:mod:`capture.transport.usb` runs unchanged.

USB semantics modelled: a bulk IN read returns at most the buffer size from the current
device transfer and never crosses into the next one; a transfer whose length is a multiple of
wMaxPacketSize is followed by a zero-length packet; a host transfer that is a multiple of
wMaxPacketSize must be ended by a ZLP (we accept it); timeouts raise
``usb.core.USBTimeoutError``; a dropped link raises ``USBError`` with ENODEV; the class
requests Cancel (0x64), Device Reset (0x66) and Get Device Status (0x67) and string
descriptors (manufacturer, product, serial) answer on the control pipe.

Objects
-------
VirtualUsbBackend(*cameras, vendor_id=0x1d6b, product_id=0x0104, max_packet=512)
"""

from __future__ import annotations

import errno
import struct
from types import SimpleNamespace
from typing import TYPE_CHECKING

import usb.backend
import usb.core

from capture.errors import DisconnectedError, TransportTimeout

if TYPE_CHECKING:   # cameras are passed in; each makes its own endpoint (usb_endpoint())
    from sim.ptp_camera.device import VirtualPtpCamera
    from sim.ptp_camera.usb import UsbEndpoint

EP_OUT, EP_IN, EP_INT = 0x01, 0x82, 0x83
VENDOR_IDS = {"generic": (0x1D6B, 0x0104), "canon": (0x04A9, 0x3199), "nikon": (0x04B0, 0x0422)}


def _timeout():
    return usb.core.USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)


def _nodev():
    return usb.core.USBError("No such device (it may have been disconnected)", -4, errno.ENODEV)


class _Dev:
    def __init__(self, camera: VirtualPtpCamera, address: int, vid: int, pid: int):
        self.camera, self.address, self.vid, self.pid = camera, address, vid, pid
        self.endpoint: UsbEndpoint | None = None
        self.cur: list = []          # remaining buffers of the current IN transfer
        self.zlp = False             # a zero-length packet is owed after the current transfer
        self.truncated = False       # the current transfer is cut short by a dropped link
        self.config = 0
        self.strings = {1: camera.device_info().manufacturer, 2: camera.device_info().model,
                        3: camera.serial}


class VirtualUsbBackend(usb.backend.IBackend):
    def __init__(self, *cameras: VirtualPtpCamera, max_packet: int = 512, ids=None):
        self.max_packet = max_packet
        self.devs = []
        for i, cam in enumerate(cameras):
            vid, pid = (ids or VENDOR_IDS.get(cam.vendor, VENDOR_IDS["generic"]))
            self.devs.append(_Dev(cam, i + 2, vid, pid))

    # ---- descriptors
    def enumerate_devices(self):
        return iter(self.devs)

    def get_parent(self, dev):
        return None

    def get_device_descriptor(self, dev):
        return SimpleNamespace(bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0,
                               bDeviceSubClass=0, bDeviceProtocol=0, bMaxPacketSize0=64,
                               idVendor=dev.vid, idProduct=dev.pid, bcdDevice=0x0100,
                               iManufacturer=1, iProduct=2, iSerialNumber=3, bNumConfigurations=1,
                               address=dev.address, bus=1, port_number=dev.address,
                               port_numbers=(dev.address,), speed=3)

    def get_configuration_descriptor(self, dev, config):
        if config != 0:
            raise IndexError(config)
        return SimpleNamespace(bLength=9, bDescriptorType=2, wTotalLength=39, bNumInterfaces=1,
                               bConfigurationValue=1, iConfiguration=0, bmAttributes=0xC0,
                               bMaxPower=1, extra_descriptors=[])

    def get_interface_descriptor(self, dev, intf, alt, config):
        if intf != 0 or alt != 0:
            raise IndexError(intf)
        return SimpleNamespace(bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0,
                               bNumEndpoints=3, bInterfaceClass=6, bInterfaceSubClass=1,
                               bInterfaceProtocol=1, iInterface=0, extra_descriptors=[])

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        table = [(EP_OUT, 2, self.max_packet, 0), (EP_IN, 2, self.max_packet, 0), (EP_INT, 3, 64, 4)]
        if ep >= len(table):
            raise IndexError(ep)
        addr, attr, mps, interval = table[ep]
        return SimpleNamespace(bLength=7, bDescriptorType=5, bEndpointAddress=addr, bmAttributes=attr,
                               wMaxPacketSize=mps, bInterval=interval, bRefresh=0, bSynchAddress=0,
                               extra_descriptors=[])

    # ---- device handles
    def open_device(self, dev):
        return dev

    def close_device(self, dev_handle):
        pass

    def set_configuration(self, dev_handle, config_value):
        dev_handle.config = config_value

    def get_configuration(self, dev_handle):
        return dev_handle.config

    def set_interface_altsetting(self, dev_handle, intf, altsetting):
        pass

    def claim_interface(self, dev_handle, intf):
        # claiming opens a fresh link to the camera (a new "connection": no session yet)
        if dev_handle.endpoint is None or dev_handle.endpoint.dead:
            dev_handle.endpoint = dev_handle.camera.usb_endpoint()
            dev_handle.cur, dev_handle.zlp = [], False

    def release_interface(self, dev_handle, intf):
        if dev_handle.endpoint is not None:
            dev_handle.endpoint.close()
            dev_handle.endpoint = None

    def is_kernel_driver_active(self, dev_handle, intf):
        return False

    def detach_kernel_driver(self, dev_handle, intf):
        pass

    def attach_kernel_driver(self, dev_handle, intf):
        pass

    def clear_halt(self, dev_handle, ep):
        pass

    def reset_device(self, dev_handle):
        self.release_interface(dev_handle, 0)

    # ---- transfers
    def _ep(self, dev_handle) -> UsbEndpoint:
        ep = dev_handle.endpoint
        if ep is None or ep.dead:
            raise _nodev()
        return ep

    def bulk_write(self, dev_handle, ep, intf, data, timeout):
        endpoint = self._ep(dev_handle)
        if len(data) == 0:
            return 0            # the ZLP ending a host transfer
        try:
            endpoint.host_write([bytes(data)])
        except DisconnectedError:
            raise _nodev() from None
        return len(data)

    def bulk_read(self, dev_handle, ep, intf, buff, timeout):
        endpoint = self._ep(dev_handle)
        if not dev_handle.cur:
            if dev_handle.zlp:
                dev_handle.zlp = False
                return 0
            try:
                t = endpoint.next_transfer()
            except DisconnectedError:
                raise _nodev() from None
            if t is None:
                raise _timeout()
            dev_handle.cur = [memoryview(b).cast("B") if not isinstance(b, bytes) else memoryview(b) for b in t]
            total = sum(len(b) for b in dev_handle.cur)
            dev_handle.zlp = total > 0 and total % self.max_packet == 0
            dev_handle.truncated = bool(endpoint.out) and endpoint.out[0] is None
        mv = memoryview(buff).cast("B")
        n = 0
        while dev_handle.cur and n < len(mv):
            b = dev_handle.cur[0]
            k = min(len(b), len(mv) - n)
            mv[n:n + k] = b[:k]
            n += k
            if k == len(b):
                dev_handle.cur.pop(0)
            else:
                dev_handle.cur[0] = b[k:]
        if not dev_handle.cur and dev_handle.truncated:
            dev_handle.zlp = False   # a dropped link sends no ZLP
        return n

    def intr_read(self, dev_handle, ep, intf, buff, timeout):
        endpoint = self._ep(dev_handle)
        try:
            data = endpoint.host_read_event(timeout / 1000.0)
        except (DisconnectedError, TransportTimeout):
            raise _nodev() from None
        if data is None:
            raise _timeout()
        mv = memoryview(buff).cast("B")
        n = min(len(mv), len(data))
        mv[:n] = data[:n]
        return n

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        # standard GET_DESCRIPTOR (string) for manufacturer / product / serial
        if bmRequestType == 0x80 and bRequest == 6 and (wValue >> 8) == 3:
            index = wValue & 0xFF
            raw = struct.pack("<BBH", 4, 3, 0x0409) if index == 0 else (
                lambda s: struct.pack("<BB", 2 + len(s), 3) + s)(dev_handle.strings.get(index, "").encode("utf-16-le"))
            mv = memoryview(data).cast("B")
            n = min(len(mv), len(raw))
            mv[:n] = raw[:n]
            return n
        if bmRequestType == 0x21 and bRequest == 0x64:      # Cancel Request
            if dev_handle.endpoint is not None:
                dev_handle.endpoint.host_cancel(struct.unpack_from("<HI", bytes(data))[1] if data else 0)
                dev_handle.cur, dev_handle.zlp = [], False
            return len(data or b"")
        if bmRequestType == 0x21 and bRequest == 0x66:      # Device Reset Request
            self.release_interface(dev_handle, 0)
            self.claim_interface(dev_handle, 0)
            return 0
        if bmRequestType == 0xA1 and bRequest == 0x67:      # Get Device Status
            busy = dev_handle.camera.faults.busy_burst > 0
            raw = struct.pack("<HH", 4, 0x2019 if busy else 0x2001)
            mv = memoryview(data).cast("B")
            mv[:len(raw)] = raw
            return len(raw)
        raise usb.core.USBError("Pipe error (request not supported)", -9, errno.EPIPE)
