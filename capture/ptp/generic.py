"""Generic PTP camera behaviour (PIMA 15740 only): exposure through ExposureTime 0x500D,
FNumber 0x5007, ExposureIndex 0x500F (after ExposureProgramMode = Manual and
StillCaptureMode = Normal where the camera has them), capture with InitiateCapture, events
from the interrupt endpoint / PTP/IP event connection.

Vendor drivers (:mod:`capture.ptp.canon`, :mod:`capture.ptp.nikon`) subclass
:class:`GenericDriver` and override what their cameras do differently.
"""

from __future__ import annotations

from fractions import Fraction
from typing import Any, Callable

from capture.errors import PtpLocalError, PtpProtocolError, PtpRemoteError
from capture.ptp import exposure as X
from capture.ptp.client import PtpClient, Sink
from capture.ptp.codec import DeviceInfo, DevicePropDesc, ObjectInfo
from capture.ptp.codes import DataType, DevicePropCode as P, NikonProp as NP, OperationCode as OC
from capture.ptp.session import Event


_INTEGER_TYPES = frozenset({DataType.INT8, DataType.UINT8, DataType.INT16, DataType.UINT16, DataType.INT32,
                            DataType.UINT32, DataType.INT64, DataType.UINT64})
_KNOWN_TYPES = frozenset(int(t) for t in DataType)


def prop_name(prop: int) -> str:
    for table in (P, NP):
        try:
            return table(prop).name
        except ValueError:
            pass
    return "property"


class GenericDriver:
    vendor = "generic"

    def __init__(self, client: PtpClient, info: DeviceInfo):
        self.client = client
        self.info = info
        self._types: dict[int, int] = {}
        self.object_cache: dict[int, ObjectInfo | None] = {}

    # ---- capabilities
    def has_op(self, op: int) -> bool:
        return op in self.info.operations_supported

    def has_prop(self, prop: int) -> bool:
        return prop in self.info.device_properties_supported

    def setup(self) -> None:
        """Put the camera in manual, single-frame mode where it lets us."""
        for prop, value in ((P.ExposureProgramMode, 1), (P.StillCaptureMode, 1)):
            if self.has_prop(prop):
                desc = self.desc(prop)
                if desc.get_set and desc.current != value and desc.allowed(value):
                    self.client.set_device_prop_value(prop, desc.datatype, value)

    #: properties this driver reads as numbers: a camera describing one as a string or an
    #: array is refused in one line (PtpProtocolError) before any arithmetic on its values
    numeric_props = frozenset({P.ExposureProgramMode, P.StillCaptureMode, P.ExposureTime, P.FNumber,
                               P.ExposureIndex, NP.ExposureTime})

    def desc(self, prop: int) -> DevicePropDesc:
        d = self.client.get_device_prop_desc(prop)
        if prop in self.numeric_props and d.datatype not in _INTEGER_TYPES:
            kind = DataType(d.datatype).name if d.datatype in _KNOWN_TYPES else f"0x{d.datatype:04X}"
            raise PtpProtocolError(f"camera {self.info.model!r}: DevicePropDesc of {prop_name(prop)} "
                                   f"(0x{prop:04X}) is typed {kind}, expected an integer")
        self._types[prop] = d.datatype
        return d

    def value(self, prop: int) -> Any:
        if prop not in self._types:
            return self.desc(prop).current
        return self.client.get_device_prop_value(prop, self._types[prop])

    def _set(self, prop: int, target: float, decode: Callable[[Any], Any],
             encode: Callable[[float], Any], what: str) -> None:
        if not self.has_prop(prop):
            raise PtpLocalError(f"camera {self.info.model!r} has no {what} property (0x{prop:04X})")
        d = self.desc(prop)
        if not d.get_set:
            raise PtpLocalError(f"camera {self.info.model!r}: {what} (0x{prop:04X}) is read-only "
                                f"(is the mode dial on M?)")
        raw = X.snap_desc(d, target, decode, encode)
        if raw != d.current:
            self.client.set_device_prop_value(prop, d.datatype, raw)

    # ---- exposure
    @property
    def exposure_prop(self) -> int:
        """The property the exposure time is set through."""
        return P.ExposureTime

    def decode_exposure(self, v: int) -> Fraction:
        return X.units_to_exposure(v)

    def encode_exposure(self, t: Fraction) -> int:
        return X.exposure_to_units(Fraction(t))

    def set_exposure(self, exposure_s: X.Seconds | None = None, f_number: float | None = None,
                     iso: float | None = None) -> X.Exposure:
        if exposure_s is not None:
            self._set(self.exposure_prop, float(exposure_s), self.decode_exposure,
                      lambda t: self.encode_exposure(Fraction(t).limit_denominator(100000)), "exposure time")
        if f_number is not None:
            self._set(P.FNumber, float(f_number), lambda v: v / 100, lambda n: round(n * 100), "f-number")
        if iso is not None:
            self._set(P.ExposureIndex, float(iso), lambda v: v, lambda n: round(n), "ISO (ExposureIndex)")
        return self.get_exposure()

    def get_exposure(self) -> X.Exposure:
        t = self.decode_exposure(self.value(self.exposure_prop))
        n = self.value(P.FNumber) / 100 if self.has_prop(P.FNumber) else 0.0
        iso = int(self.value(P.ExposureIndex)) if self.has_prop(P.ExposureIndex) else 0
        return X.Exposure(t, round(float(n), 2), iso)

    # ---- capture and events
    def trigger(self) -> None:
        self.client.initiate_capture(0, 0)

    def poll_events(self, timeout_s: float) -> list[Event]:
        return self.client.poll_events(timeout_s)

    # ---- objects
    def get_partial(self, handle: int, offset: int, size: int, sink: Sink) -> int:
        return self.client.get_partial_object(handle, offset, size, sink)

    def can_partial(self) -> bool:
        return self.has_op(OC.GetPartialObject)

    def delete(self, handle: int) -> None:
        self.client.delete_object(handle)

    def camera_time(self) -> str | None:
        if not self.has_prop(P.DateTime):
            return None
        try:
            return str(self.client.get_device_prop_value(P.DateTime, DataType.STR))
        except PtpRemoteError:
            return None
