"""The shutter box's wire protocol, sans IO: command lines out, reply lines in.

The protocol (version 1) is specified in ``docs/shutterbox.md``. :func:`encode_command`
builds a command line, :func:`parse_reply` turns a reply line into a :class:`Reply` or
raises; :class:`capture.shutterbox.ShutterBox` moves those lines over a serial port.

Public objects
--------------
- :func:`encode_command`, :func:`parse_reply`, :func:`channel_mask`, :func:`box_delta_us`,
  :func:`int_field`
- :class:`Reply`, :class:`BoxInfo`, :class:`FireResult`, :class:`BoxStatus`
- errors: :class:`ShutterBoxError` (base, a :class:`rigs.errors.CaptureError`),
  :class:`ShutterBoxTimeout` (no answer), :class:`ShutterBoxVersionError`,
  :class:`ShutterBoxProtocolError` (the box said something that is not protocol),
  :class:`ShutterBoxRemoteError` (an ``ERR`` reply, with ``code``)
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from rigs.errors import CaptureError

PROTOCOL_VERSION = 1
IDENT = "unlight-shutterbox"
MAX_LINE = 64  # bytes before the LF (docs/shutterbox.md, "Framing")
HOLD_MS_RANGE = (1, 10_000)
BULB_MS_RANGE = (1, 3_600_000)
CLOCK_WRAP = 1 << 32  # box timestamps are unsigned 32-bit microseconds

ERROR_CODES = {
    1: "unknown command or bad byte",
    2: "line too long",
    3: "bad argument",
    4: "bad channel mask",
    5: "busy",
}


class ShutterBoxError(CaptureError):
    """Anything wrong with the shutter box or the conversation with it."""


class ShutterBoxTimeout(ShutterBoxError):
    """The box did not answer in time (unplugged, wrong port, wrong baud, hung)."""


class ShutterBoxProtocolError(ShutterBoxError):
    """The box sent something that is not a valid reply (the peer is at fault)."""


class ShutterBoxVersionError(ShutterBoxError):
    """The box speaks a protocol version this client does not."""


class ShutterBoxRemoteError(ShutterBoxError):
    """The box answered ``ERR <code> <message>``."""

    def __init__(self, message: str, code: int, box_message: str):
        super().__init__(message)
        self.code = code
        self.box_message = box_message


# ---------------------------------------------------------------------------------------
# sans-IO core
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Reply:
    """One parsed reply line: ``ok``, the command it answers (``OK`` only), positional
    arguments and ``key=value`` fields (in order), or the error code and message."""

    ok: bool
    verb: str = ""
    args: tuple[str, ...] = ()
    fields: dict[str, str] = field(default_factory=dict)
    code: int = 0
    message: str = ""
    line: str = ""


def channel_mask(channels: Iterable[int] | int) -> int:
    """A channel mask from channel numbers (``[0, 1]`` → 3); an int is taken as a mask."""
    if isinstance(channels, int):
        mask = channels
    else:
        mask = 0
        for ch in channels:
            if not isinstance(ch, int) or not 0 <= ch < 32:
                raise ShutterBoxError(f"channel {ch!r}: expected an integer 0..31")
            mask |= 1 << ch
    if not 0 < mask < CLOCK_WRAP:
        raise ShutterBoxError(f"channel mask {mask}: expected at least one channel (1..2^32-1)")
    return mask


def encode_command(verb: str, *args: int) -> bytes:
    """One command line, LF-terminated: ``encode_command("FIRE", 3, 100) == b"FIRE 3 100\\n"``."""
    verb = verb.upper()
    if verb not in ("HELLO", "FIRE", "BULB", "STATUS", "RELEASE"):
        raise ShutterBoxError(f"unknown shutter-box command {verb!r}")
    line = " ".join([verb, *(str(int(a)) for a in args)])
    if len(line) > MAX_LINE:
        raise ShutterBoxError(f"command {line!r} is longer than {MAX_LINE} bytes")
    return line.encode("ascii") + b"\n"


def parse_reply(raw: bytes | str) -> Reply:
    """Parse one reply line (terminator optional).

    Raises
    ------
    ShutterBoxProtocolError
        Not ASCII, not ``OK …`` or ``ERR <code> <message>``, or a malformed field.
    """
    if isinstance(raw, bytes):
        try:
            text = raw.decode("ascii")
        except UnicodeDecodeError:
            raise ShutterBoxProtocolError(f"reply is not ASCII: {raw[:80]!r}") from None
    else:
        text = raw
    text = text.rstrip("\r\n")
    if any(not (0x20 <= ord(c) <= 0x7E) for c in text):
        raise ShutterBoxProtocolError(f"reply has a control byte: {text[:80]!r}")
    tokens = text.split()
    if not tokens:
        raise ShutterBoxProtocolError("empty reply line")
    if tokens[0] == "ERR":
        if len(tokens) < 2 or not tokens[1].isdigit():
            raise ShutterBoxProtocolError(f"malformed ERR reply: {text!r}")
        return Reply(ok=False, code=int(tokens[1]), message=" ".join(tokens[2:]), line=text)
    if tokens[0] != "OK" or len(tokens) < 2:
        raise ShutterBoxProtocolError(f"not a shutter-box reply: {text[:80]!r}")
    args: list[str] = []
    fields: dict[str, str] = {}
    for tok in tokens[2:]:
        if "=" in tok:
            k, _, v = tok.partition("=")
            if not k:
                raise ShutterBoxProtocolError(f"malformed field {tok!r} in {text!r}")
            fields[k] = v
        elif fields:
            raise ShutterBoxProtocolError(f"positional {tok!r} after fields in {text!r}")
        else:
            args.append(tok)
    return Reply(ok=True, verb=tokens[1].upper(), args=tuple(args), fields=fields, line=text)


def int_field(reply: Reply, key: str) -> int:
    """The reply's ``key=`` field as an unsigned 32-bit number."""
    v = reply.fields.get(key)
    if v is None:
        raise ShutterBoxProtocolError(f"reply {reply.line!r} lacks {key}=")
    try:
        n = int(v, 0)
    except ValueError:
        raise ShutterBoxProtocolError(f"reply {reply.line!r}: {key}={v!r} is not a number") from None
    if not 0 <= n < CLOCK_WRAP:
        raise ShutterBoxProtocolError(f"reply {reply.line!r}: {key}={v} out of 32-bit range")
    return n


def box_delta_us(a: int, b: int) -> int:
    """``b − a`` in box microseconds, across a clock wrap (result in −2³¹ … 2³¹)."""
    d = (b - a) % CLOCK_WRAP
    return d - CLOCK_WRAP if d >= CLOCK_WRAP // 2 else d


# ---------------------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BoxInfo:
    """What ``HELLO`` said."""

    version: int
    channels: int
    firmware: str
    fields: dict[str, str]


@dataclass(frozen=True)
class FireResult:
    """A ``FIRE``/``BULB``: the mask, the hold, box time (µs) per channel closed, and the
    host's ``time.time_ns()`` just before the command was written and when the reply came."""

    mask: int
    hold_ms: int
    box_us: dict[int, int]
    host_send_ns: int
    host_reply_ns: int

    @property
    def skew_us(self) -> int:
        """The spread of the channels' closing times in box µs (0 for a one-port box)."""
        ts = list(self.box_us.values())
        if len(ts) < 2:
            return 0
        ref = ts[0]
        ds = [box_delta_us(ref, t) for t in ts]
        return max(ds) - min(ds)


@dataclass(frozen=True)
class BoxStatus:
    t_us: int
    active_mask: int
    fires: int
    host_send_ns: int
    host_reply_ns: int
