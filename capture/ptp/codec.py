"""PTP wire codec: generic containers and datasets, encoders and decoders (sans-IO).

Everything is little-endian (PIMA 15740 5.3). Every length read from the wire is checked
against the bytes actually present *before* anything is allocated from it, so hostile input
can neither hang a decoder nor make it allocate gigabytes: it raises
:class:`~capture.errors.PtpProtocolError` naming the field, the offset and the reason.

Objects
-------
Reader                 bounds-checked cursor over a buffer
Container              one generic container (command, data, response, event)
encode_container, container_header, decode_container, CONTAINER_HEADER_SIZE
encode_string / Reader.string     PTP strings (u8 count incl. NUL, UCS-2LE)
encode_value / Reader.value       typed values by :class:`~capture.ptp.codes.DataType`
DeviceInfo, StorageInfo, ObjectInfo, DevicePropDesc   datasets (``from_bytes``/``to_bytes``)

References
----------
PIMA 15740:2000 / ISO 15740:2013, "Picture Transfer Protocol (PTP) for Digital Still
Photography Devices", clauses 5 (datatypes), 5.5 (datasets), D.7 (USB generic container).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any, ClassVar, Iterable, Union

from capture.errors import PtpLocalError, PtpProtocolError
from capture.ptp.codes import ContainerType, DataType

CONTAINER_HEADER_SIZE = 12
MAX_PARAMS = 5
_HDR = struct.Struct("<IHHI")
_U8, _U16, _U32, _U64 = (struct.Struct(f) for f in ("<B", "<H", "<I", "<Q"))

#: what a decoder takes: bytes-like, never copied
Buffer = Union[bytes, bytearray, memoryview]

_SCALAR: dict[int, tuple[str, int]] = {
    DataType.INT8: ("<b", 1), DataType.UINT8: ("<B", 1), DataType.INT16: ("<h", 2),
    DataType.UINT16: ("<H", 2), DataType.INT32: ("<i", 4), DataType.UINT32: ("<I", 4),
    DataType.INT64: ("<q", 8), DataType.UINT64: ("<Q", 8),
}
_STRUCTS: dict[int, struct.Struct] = {k: struct.Struct(f) for k, (f, _) in _SCALAR.items()}


class Reader:
    """A bounds-checked little-endian cursor over ``data`` (bytes, bytearray, memoryview).

    ``what`` prefixes every error (e.g. ``"ObjectInfo"``) so messages say where it broke.
    """

    __slots__ = ("buf", "pos", "what")

    def __init__(self, data: Buffer, what: str = "data"):
        self.buf = memoryview(data).cast("B") if not isinstance(data, bytes) else memoryview(data)
        self.pos = 0
        self.what = what

    @property
    def remaining(self) -> int:
        return len(self.buf) - self.pos

    def need(self, n: int, field_name: str) -> None:
        if n < 0 or self.pos + n > len(self.buf):
            raise PtpProtocolError(
                f"{self.what}: truncated at {field_name}: need {n} bytes at offset {self.pos}, "
                f"have {len(self.buf) - self.pos}")

    def _s(self, s: struct.Struct, name: str) -> int:
        self.need(s.size, name)
        v: int = s.unpack_from(self.buf, self.pos)[0]
        self.pos += s.size
        return v

    def u8(self, name: str = "u8") -> int:
        return self._s(_U8, name)

    def u16(self, name: str = "u16") -> int:
        return self._s(_U16, name)

    def u32(self, name: str = "u32") -> int:
        return self._s(_U32, name)

    def u64(self, name: str = "u64") -> int:
        return self._s(_U64, name)

    def raw(self, n: int, name: str = "bytes") -> memoryview:
        self.need(n, name)
        v = self.buf[self.pos:self.pos + n]
        self.pos += n
        return v

    def string(self, name: str = "string") -> str:
        """A PTP string: u8 count of UCS-2 code units *including* the NUL, then the units."""
        n = self.u8(name + ".length")
        if n == 0:
            return ""
        raw = self.raw(2 * n, name)
        if raw[-2:].tobytes() != b"\x00\x00":
            raise PtpProtocolError(f"{self.what}: {name} at offset {self.pos - 2 * n - 1}: "
                                   f"string of {n} units is not NUL-terminated")
        try:
            return bytes(raw[:-2]).decode("utf-16-le")
        except UnicodeDecodeError as exc:
            raise PtpProtocolError(f"{self.what}: {name}: invalid UCS-2 ({exc.reason})") from None

    def array(self, dtype: int, name: str = "array") -> list[int]:
        """A PTP array: u32 element count, then the elements (count checked against the bytes)."""
        base = dtype & ~0x4000
        if base not in _SCALAR:
            raise PtpProtocolError(f"{self.what}: {name}: unsupported array type 0x{dtype:04X}")
        fmt, size = _SCALAR[base]
        n = self.u32(name + ".count")
        if n * size > self.remaining:   # check before allocating anything from n
            raise PtpProtocolError(
                f"{self.what}: {name} claims {n} elements ({n * size} bytes) at offset {self.pos - 4}, "
                f"only {self.remaining} bytes remain")
        vals = list(struct.unpack_from(f"<{n}{fmt[1]}", self.buf, self.pos))
        self.pos += n * size
        return vals

    def value(self, dtype: int, name: str = "value") -> Any:
        """A typed value (scalar, array or string) as DevicePropDesc uses."""
        if dtype == DataType.STR:
            return self.string(name)
        if dtype in _STRUCTS:
            return self._s(_STRUCTS[dtype], name)
        if dtype in (DataType.INT128, DataType.UINT128):
            raw = bytes(self.raw(16, name))
            return int.from_bytes(raw, "little", signed=dtype == DataType.INT128)
        if dtype & 0x4000 and (dtype & ~0x4000) in _SCALAR:
            return self.array(dtype, name)
        raise PtpProtocolError(f"{self.what}: {name}: unknown data type 0x{dtype:04X}")


def encode_string(text: str) -> bytes:
    """Encode a PTP string (≤ 254 UCS-2 units plus the NUL)."""
    if not text:
        return b"\x00"
    raw = text.encode("utf-16-le") + b"\x00\x00"
    n = len(raw) // 2
    if n > 255:
        raise PtpLocalError(f"PTP string too long ({n - 1} UCS-2 units, at most 254): {text[:20]!r}…")
    return bytes([n]) + raw


def encode_value(dtype: int, value: Any) -> bytes:
    """Encode a typed value (scalar, array or string); range errors raise PtpLocalError."""
    try:
        if dtype == DataType.STR:
            return encode_string(value)
        if dtype in _STRUCTS:
            return _STRUCTS[dtype].pack(int(value))
        if dtype in (DataType.INT128, DataType.UINT128):
            return int(value).to_bytes(16, "little", signed=dtype == DataType.INT128)
        base = dtype & ~0x4000
        if dtype & 0x4000 and base in _SCALAR:
            vals = list(value)
            return _U32.pack(len(vals)) + struct.pack(f"<{len(vals)}{_SCALAR[base][0][1]}", *vals)
    except (struct.error, OverflowError, TypeError) as exc:
        raise PtpLocalError(f"cannot encode {value!r} as data type 0x{dtype:04X}: {exc}") from None
    raise PtpLocalError(f"unknown data type 0x{dtype:04X}")


def encode_array(dtype_elem: int, values: Iterable[int]) -> bytes:
    return encode_value(0x4000 | dtype_elem, values)


# --------------------------------------------------------------------------- containers
@dataclass(frozen=True)
class Container:
    """One PTP generic container (PIMA 15740 D.7.1).

    ``type``: :class:`ContainerType`; ``code``: operation, response or event code;
    ``transaction_id``: u32; ``params``: ≤ 5 u32 (command, response, event);
    ``payload``: the data phase bytes (data containers only).
    """

    type: int
    code: int
    transaction_id: int
    params: tuple[int, ...] = ()
    payload: bytes = b""

    def __post_init__(self) -> None:
        if self.type not in (1, 2, 3, 4):
            raise PtpLocalError(f"container type must be 1..4, got {self.type}")
        if not 0 <= self.code <= 0xFFFF:
            raise PtpLocalError(f"container code 0x{self.code:X} out of range")
        if not 0 <= self.transaction_id <= 0xFFFFFFFF:
            raise PtpLocalError(f"transaction id {self.transaction_id} out of range")
        if len(self.params) > MAX_PARAMS or any(not 0 <= p <= 0xFFFFFFFF for p in self.params):
            raise PtpLocalError(f"container params must be ≤ 5 u32 values, got {self.params}")
        if self.payload and self.type != ContainerType.DATA:
            raise PtpLocalError("only data containers carry a payload")
        if self.params and self.type == ContainerType.DATA:
            raise PtpLocalError("data containers carry no params")


def container_header(ctype: int, code: int, tid: int, payload_len: int) -> bytes:
    """The 12-byte generic container header for a container of ``payload_len`` bytes after it."""
    total = CONTAINER_HEADER_SIZE + payload_len
    if total > 0xFFFFFFFF:
        # PTP over USB: a data phase ≥ 4 GiB sets length 0xFFFFFFFF and ends on a short packet
        total = 0xFFFFFFFF
    return _HDR.pack(total, ctype, code, tid)


def encode_container(c: Container) -> bytes:
    """Encode a container to its wire bytes (header + params or payload)."""
    if c.type == ContainerType.DATA:
        return container_header(c.type, c.code, c.transaction_id, len(c.payload)) + bytes(c.payload)
    body = struct.pack(f"<{len(c.params)}I", *c.params)
    return container_header(c.type, c.code, c.transaction_id, len(body)) + body


def decode_header(data: Buffer, what: str = "container") -> tuple[int, int, int, int]:
    """Decode a 12-byte header → (length, type, code, transaction_id), checked."""
    if len(data) < CONTAINER_HEADER_SIZE:
        raise PtpProtocolError(f"{what}: header truncated: {len(data)} of 12 bytes")
    length, ctype, code, tid = _HDR.unpack_from(data, 0)
    if length < CONTAINER_HEADER_SIZE:
        raise PtpProtocolError(f"{what}: length field {length} is shorter than the 12-byte header")
    if ctype not in (1, 2, 3, 4):
        raise PtpProtocolError(f"{what}: unknown container type {ctype}")
    if ctype != ContainerType.DATA and length > CONTAINER_HEADER_SIZE + 4 * MAX_PARAMS:
        raise PtpProtocolError(f"{what}: {ContainerType(ctype).name.lower()} container length {length} "
                               f"exceeds 32 bytes (12 + 5 params)")
    if ctype != ContainerType.DATA and (length - CONTAINER_HEADER_SIZE) % 4:
        raise PtpProtocolError(f"{what}: parameter block of {length - 12} bytes is not a multiple of 4")
    return length, ctype, code, tid


def decode_container(data: Buffer, what: str = "container") -> Container:
    """Decode exactly one whole container from ``data`` (its length must match)."""
    length, ctype, code, tid = decode_header(data, what)
    if length != len(data):
        raise PtpProtocolError(f"{what}: length field says {length} bytes, got {len(data)}")
    body = memoryview(data)[CONTAINER_HEADER_SIZE:]
    if ctype == ContainerType.DATA:
        return Container(ctype, code, tid, (), bytes(body))
    params = struct.unpack_from(f"<{len(body) // 4}I", body, 0)
    return Container(ctype, code, tid, tuple(params))


# --------------------------------------------------------------------------- datasets
@dataclass(frozen=True)
class DeviceInfo:
    """DeviceInfo dataset (PIMA 15740 5.5.1)."""

    standard_version: int = 100
    vendor_extension_id: int = 0
    vendor_extension_version: int = 0
    vendor_extension_desc: str = ""
    functional_mode: int = 0
    operations_supported: tuple[int, ...] = ()
    events_supported: tuple[int, ...] = ()
    device_properties_supported: tuple[int, ...] = ()
    capture_formats: tuple[int, ...] = ()
    image_formats: tuple[int, ...] = ()
    manufacturer: str = ""
    model: str = ""
    device_version: str = ""
    serial_number: str = ""

    @classmethod
    def from_bytes(cls, data: Buffer) -> "DeviceInfo":
        r = Reader(data, "DeviceInfo")
        return cls(
            r.u16("StandardVersion"), r.u32("VendorExtensionID"), r.u16("VendorExtensionVersion"),
            r.string("VendorExtensionDesc"), r.u16("FunctionalMode"),
            tuple(r.array(DataType.AUINT16, "OperationsSupported")),
            tuple(r.array(DataType.AUINT16, "EventsSupported")),
            tuple(r.array(DataType.AUINT16, "DevicePropertiesSupported")),
            tuple(r.array(DataType.AUINT16, "CaptureFormats")),
            tuple(r.array(DataType.AUINT16, "ImageFormats")),
            r.string("Manufacturer"), r.string("Model"), r.string("DeviceVersion"),
            r.string("SerialNumber"))

    def to_bytes(self) -> bytes:
        def a(v: tuple[int, ...]) -> bytes:
            return encode_array(DataType.UINT16, v)
        return b"".join((
            _U16.pack(self.standard_version), _U32.pack(self.vendor_extension_id),
            _U16.pack(self.vendor_extension_version), encode_string(self.vendor_extension_desc),
            _U16.pack(self.functional_mode), a(self.operations_supported), a(self.events_supported),
            a(self.device_properties_supported), a(self.capture_formats), a(self.image_formats),
            encode_string(self.manufacturer), encode_string(self.model),
            encode_string(self.device_version), encode_string(self.serial_number)))


@dataclass(frozen=True)
class StorageInfo:
    """StorageInfo dataset (PIMA 15740 5.5.3)."""

    storage_type: int = 0x0004        # removable RAM
    filesystem_type: int = 0x0002     # generic hierarchical
    access_capability: int = 0x0000   # read-write
    max_capacity: int = 0
    free_space_bytes: int = 0
    free_space_images: int = 0xFFFFFFFF
    description: str = ""
    volume_label: str = ""

    @classmethod
    def from_bytes(cls, data: Buffer) -> "StorageInfo":
        r = Reader(data, "StorageInfo")
        return cls(r.u16("StorageType"), r.u16("FilesystemType"), r.u16("AccessCapability"),
                   r.u64("MaxCapacity"), r.u64("FreeSpaceInBytes"), r.u32("FreeSpaceInImages"),
                   r.string("StorageDescription"), r.string("VolumeLabel"))

    def to_bytes(self) -> bytes:
        return (struct.pack("<HHHQQI", self.storage_type, self.filesystem_type,
                            self.access_capability, self.max_capacity, self.free_space_bytes,
                            self.free_space_images)
                + encode_string(self.description) + encode_string(self.volume_label))


@dataclass(frozen=True)
class ObjectInfo:
    """ObjectInfo dataset (PIMA 15740 5.5.2). ``filename`` is the camera's: untrusted."""

    storage_id: int = 0
    format: int = 0x3000
    protection_status: int = 0
    compressed_size: int = 0
    thumb_format: int = 0
    thumb_compressed_size: int = 0
    thumb_pix_width: int = 0
    thumb_pix_height: int = 0
    image_pix_width: int = 0
    image_pix_height: int = 0
    image_bit_depth: int = 0
    parent_object: int = 0
    association_type: int = 0
    association_desc: int = 0
    sequence_number: int = 0
    filename: str = ""
    capture_date: str = ""
    modification_date: str = ""
    keywords: str = ""

    _FIXED: ClassVar[struct.Struct] = struct.Struct("<IHHIHIIIIIIIHII")

    @classmethod
    def from_bytes(cls, data: Buffer) -> "ObjectInfo":
        r = Reader(data, "ObjectInfo")
        r.need(cls._FIXED.size, "fixed fields (52 bytes)")
        fixed = cls._FIXED.unpack_from(r.buf, 0)
        r.pos = cls._FIXED.size
        names = (r.string("Filename"), r.string("CaptureDate"), r.string("ModificationDate"),
                 r.string("Keywords"))
        return cls(*(tuple(fixed) + names))

    def to_bytes(self) -> bytes:
        size = min(self.compressed_size, 0xFFFFFFFF)  # > 4 GiB objects report 0xFFFFFFFF
        return (self._FIXED.pack(self.storage_id, self.format, self.protection_status, size,
                                 self.thumb_format, self.thumb_compressed_size,
                                 self.thumb_pix_width, self.thumb_pix_height,
                                 self.image_pix_width, self.image_pix_height,
                                 self.image_bit_depth, self.parent_object, self.association_type,
                                 self.association_desc, self.sequence_number)
                + encode_string(self.filename) + encode_string(self.capture_date)
                + encode_string(self.modification_date) + encode_string(self.keywords))


FORM_NONE, FORM_RANGE, FORM_ENUM = 0, 1, 2


@dataclass(frozen=True)
class DevicePropDesc:
    """DevicePropDesc dataset (PIMA 15740 5.5.4) with its range or enumeration form.

    ``form`` is ``FORM_NONE``, ``FORM_RANGE`` (``range = (min, max, step)``) or ``FORM_ENUM``
    (``enum = (v0, v1, …)``). ``get_set``: 0 read-only, 1 read-write.
    """

    code: int
    datatype: int
    get_set: int = 1
    factory_default: Any = 0      # int, str or list[int] by ``datatype``
    current: Any = 0
    form: int = FORM_NONE
    range: tuple[Any, ...] = ()
    enum: tuple[Any, ...] = ()

    @classmethod
    def from_bytes(cls, data: Buffer) -> "DevicePropDesc":
        r = Reader(data, "DevicePropDesc")
        code = r.u16("DevicePropertyCode")
        dtype = r.u16("DataType")
        get_set = r.u8("GetSet")
        default = r.value(dtype, "FactoryDefaultValue")
        current = r.value(dtype, "CurrentValue")
        form = r.u8("FormFlag")
        rng: tuple[Any, ...] = ()
        enum: tuple[Any, ...] = ()
        if form == FORM_RANGE:
            rng = (r.value(dtype, "MinimumValue"), r.value(dtype, "MaximumValue"),
                   r.value(dtype, "StepSize"))
        elif form == FORM_ENUM:
            n = r.u16("NumberOfValues")
            # each value takes ≥ 1 byte: a count the buffer cannot hold is rejected before the loop
            if n > r.remaining:
                raise PtpProtocolError(f"DevicePropDesc: enumeration claims {n} values, "
                                       f"only {r.remaining} bytes remain")
            enum = tuple(r.value(dtype, f"SupportedValue[{i}]") for i in range(n))
        elif form != FORM_NONE:
            raise PtpProtocolError(f"DevicePropDesc 0x{code:04X}: unknown form flag {form}")
        return cls(code, dtype, get_set, default, current, form, rng, enum)

    def to_bytes(self) -> bytes:
        out = [_U16.pack(self.code), _U16.pack(self.datatype), _U8.pack(self.get_set),
               encode_value(self.datatype, self.factory_default),
               encode_value(self.datatype, self.current), _U8.pack(self.form)]
        if self.form == FORM_RANGE:
            out += [encode_value(self.datatype, v) for v in self.range]
        elif self.form == FORM_ENUM:
            out.append(_U16.pack(len(self.enum)))
            out += [encode_value(self.datatype, v) for v in self.enum]
        return b"".join(out)

    def allowed(self, value: Any) -> bool:
        """Whether ``value`` is one the camera accepts per this descriptor's form."""
        if self.form == FORM_ENUM:
            return bool(value in self.enum)
        if self.form == FORM_RANGE:
            lo, hi, step = self.range
            return bool(lo <= value <= hi and (not step or (value - lo) % step == 0))
        return True


def decode_u32_array(data: Buffer, what: str) -> list[int]:
    """A dataset that is just a u32 array (GetStorageIDs, GetObjectHandles)."""
    return Reader(data, what).array(DataType.AUINT32, what)


def encode_u32_array(values: Iterable[int]) -> bytes:
    return encode_array(DataType.UINT32, values)
