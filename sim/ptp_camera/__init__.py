"""A virtual PTP camera: the responder side of the protocol ``capture`` speaks, driving the
same transaction table as the client (:mod:`capture.ptp.session`).

Reachable through real wire bytes only:

- in-process: :func:`register` makes ``virtual://NAME`` reach it (capture's memory
  transport registry; ``capture`` never imports ``sim``) — :class:`UsbEndpoint` speaks
  generic containers;
- pyusb: :mod:`sim.usb_backend` wraps a :class:`UsbEndpoint` as a USB device;
- PTP/IP: :mod:`sim.ptpip_server`;

:func:`serve` picks one of the three.

Modules
-------
device       VirtualPtpCamera: device model, object store, properties, dispatch by opcode
operations   the standard operations, ``{opcode: handler}``
vendors      the Canon EOS and Nikon operations
faults       Faults: DeviceBusy bursts, slow responses, a disconnect at byte N of an object
             transfer, StoreFull, a corrupt data length field, a hostile object file name,
             an event flood, a byte-by-byte trickle (PTP/IP)
link         one host link: the responder's transaction table between wire and camera
usb          UsbEndpoint (generic-container pipes), register
serve        serve(camera, "memory"|"usb"|"ptpip")
"""

from sim.ptp_camera.device import VirtualPtpCamera, default_frame_source
from sim.ptp_camera.faults import Faults
from sim.ptp_camera.operations import STORAGE_ID, Reply
from sim.ptp_camera.serve import serve
from sim.ptp_camera.usb import UsbEndpoint, register

__all__ = ["VirtualPtpCamera", "default_frame_source", "Faults", "STORAGE_ID", "Reply", "serve",
           "UsbEndpoint", "register"]
