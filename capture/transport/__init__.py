"""Transports behind one interface (:class:`capture.transport.base.Transport`): they only
move bytes and own timeouts; framing and the PTP state machine live in :mod:`capture.ptp`.

- :mod:`capture.transport.usb` — USB Still Image class via pyusb (backend injectable)
- :mod:`capture.transport.ptpip` — PTP/IP over TCP (port 15740)
- :mod:`capture.transport.memory` — in-process responders registered by name (``virtual://``)
"""
