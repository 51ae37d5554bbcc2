"""Nikon extension: InitiateCaptureRecInSdram (0x90C0) + DeviceReady (0x90C8) polling,
CheckEvent (0x90C7) event polling, and the exact shutter speed property 0xD100
(``numerator << 16 | denominator``) where the body has it (libgphoto2 ``ptp.h``,
``library.c`` ``camera_nikon_capture``).

CheckEvent's data: ``u16 count`` then ``count × (u16 event code, u32 parameter)``.
"""

from __future__ import annotations

import struct
import time
from fractions import Fraction
from typing import Sequence

from capture.errors import DeviceBusyError, PtpProtocolError, PtpRemoteError
from capture.ptp import exposure as X
from capture.ptp.client import DATASET_MAX
from capture.ptp.codec import Buffer
from capture.ptp.codes import DevicePropCode as P, NikonOperation as NO, NikonProp as NP
from capture.ptp.codes import ResponseCode as RC
from capture.ptp.generic import GenericDriver
from capture.ptp.session import Event


def parse_check_event(data: Buffer | None) -> list[Event]:
    mv = memoryview(data or b"\0\0")
    if len(mv) < 2:
        raise PtpProtocolError("Nikon CheckEvent: data shorter than its 2-byte count")
    n = struct.unpack_from("<H", mv, 0)[0]
    if 2 + 6 * n > len(mv):
        raise PtpProtocolError(f"Nikon CheckEvent: {n} events claimed, {len(mv) - 2} bytes present")
    return [Event(code, 0, (param,)) for code, param in
            (struct.unpack_from("<HI", mv, 2 + 6 * i) for i in range(n))]


def encode_check_event(events: Sequence[Event]) -> bytes:
    return struct.pack("<H", len(events)) + b"".join(
        struct.pack("<HI", e.code, e.params[0] if e.params else 0) for e in events)


class NikonDriver(GenericDriver):
    vendor = "nikon"
    ready_deadline_s = 30.0
    poll_interval_s = 0.02

    @property
    def exposure_prop(self) -> int:
        return NP.ExposureTime if self.has_prop(NP.ExposureTime) else P.ExposureTime

    def decode_exposure(self, v: int) -> Fraction:
        if self.exposure_prop == NP.ExposureTime:
            return X.nikon_decode_exposure(v)
        return X.units_to_exposure(v)

    def encode_exposure(self, t: Fraction) -> int:
        if self.exposure_prop == NP.ExposureTime:
            return X.nikon_encode_exposure(t)
        return X.exposure_to_units(t)

    def trigger(self) -> None:
        if not self.has_op(NO.InitiateCaptureRecInSdram):
            return super().trigger()
        self.client.transact(NO.InitiateCaptureRecInSdram, (0xFFFFFFFF,))   # 0xFFFFFFFF: no AF
        if self.has_op(NO.DeviceReady):
            deadline = time.monotonic() + self.ready_deadline_s
            while True:
                resp, _ = self.client.transact(NO.DeviceReady, busy_retry=False, check=False)
                if resp.code == RC.OK:
                    return
                if resp.code != RC.DeviceBusy:
                    raise PtpRemoteError.from_response(resp.code, NO.DeviceReady)
                if time.monotonic() > deadline:
                    raise DeviceBusyError.from_response(resp.code, NO.DeviceReady)
                time.sleep(self.poll_interval_s)

    def poll_events(self, timeout_s: float) -> list[Event]:
        if not self.has_op(NO.CheckEvent):
            return super().poll_events(timeout_s)
        deadline = time.monotonic() + timeout_s
        while True:
            _, data = self.client.transact(NO.CheckEvent, max_in=DATASET_MAX)
            events = self.client.poll_events(0.0) + parse_check_event(data)
            if events or time.monotonic() >= deadline:
                return events
            time.sleep(min(self.poll_interval_s, max(0.0, deadline - time.monotonic())))
