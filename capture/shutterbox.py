"""The shutter box client: fire several cameras' remote releases at one instant over serial.

The wire protocol (version 1) is specified in ``docs/shutterbox.md``. This module has a
sans-IO core — :func:`encode_command` builds command lines, :func:`parse_reply` turns a
reply line into a :class:`Reply` or raises — and a thin client, :class:`ShutterBox`, that
moves those lines over any pyserial port (``serial.serial_for_url``: ``/dev/ttyUSB0``,
``/dev/pts/5``, ``loop://``, ``socket://host:port``).

Public objects
--------------
- :class:`ShutterBox` — ``open(url)``, ``hello()``, ``fire(channels, hold_ms)``,
  ``bulb(channels, duration_ms)``, ``status()``, ``release()``, ``close()``
- :func:`find_shutterboxes` — which serial ports have a box on them (``capture devices``)
- :class:`BoxInfo`, :class:`FireResult`, :class:`BoxStatus`, :class:`Reply`
- :func:`encode_command`, :func:`parse_reply`, :func:`channel_mask`
- errors: :class:`ShutterBoxError` (base), :class:`ShutterBoxTimeout` (no answer),
  :class:`ShutterBoxVersionError`, :class:`ShutterBoxProtocolError` (the box said something
  that is not protocol), :class:`ShutterBoxRemoteError` (an ``ERR`` reply, with ``code``)
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field

from rigs.errors import UnlightError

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


class ShutterBoxError(UnlightError):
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


def _int_field(reply: Reply, key: str) -> int:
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


# ---------------------------------------------------------------------------------------
# the client
# ---------------------------------------------------------------------------------------


class ShutterBox:
    """A shutter box on a serial port.

    Parameters
    ----------
    port : serial.SerialBase
        An open pyserial port (see :meth:`open`).
    name : str
        How messages name the box (its URL).
    timeout_s : float
        How long to wait for each reply.

    Examples
    --------
    >>> box = ShutterBox.open("/dev/ttyUSB0")          # doctest: +SKIP
    >>> box.fire([0, 1], hold_ms=100).box_us            # doctest: +SKIP
    {0: 81234567, 1: 81234567}
    """

    def __init__(self, port, name: str, *, timeout_s: float = 1.0):
        self._port = port
        self.name = name
        self.timeout_s = float(timeout_s)
        self._buf = bytearray()
        self.info: BoxInfo | None = None
        self._closed = False

    # -- opening --------------------------------------------------------------------
    @classmethod
    def open(cls, url: str, *, baud: int = 115200, timeout_s: float = 1.0,
             open_timeout_s: float = 3.0, hello: bool = True) -> "ShutterBox":
        """Open the box at ``url`` (a device path or any pyserial URL) and check ``HELLO``.

        Raises
        ------
        ShutterBoxError
            The port cannot be opened; :class:`ShutterBoxTimeout` when nothing answers
            within ``open_timeout_s``; :class:`ShutterBoxVersionError` for another protocol
            version; :class:`ShutterBoxProtocolError` for something that is not a box.
        """
        import serial

        try:
            port = serial.serial_for_url(url, baudrate=baud, timeout=0.05, write_timeout=timeout_s)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise ShutterBoxError(f"shutter box {url}: cannot open: {exc}") from None
        box = cls(port, url, timeout_s=timeout_s)
        if hello:
            try:
                box.hello(retry_for_s=open_timeout_s)
            except BaseException:
                box.close()
                raise
        return box

    # -- commands -------------------------------------------------------------------
    def hello(self, *, retry_for_s: float = 0.0) -> BoxInfo:
        """Send ``HELLO`` (repeating every 0.25 s for up to ``retry_for_s`` while the box
        boots) and check the identity and version."""
        deadline = time.monotonic() + max(retry_for_s, 0.0)
        while True:
            per_try = min(self.timeout_s, 0.25) if retry_for_s > 0 else self.timeout_s
            try:
                # a leading LF ends any partial line the box holds (docs: "Empty lines")
                reply = self._transact(b"\n" + encode_command("HELLO"), "HELLO", timeout_s=per_try)
                break
            except ShutterBoxTimeout:
                if time.monotonic() + per_try > deadline:
                    raise ShutterBoxTimeout(
                        f"shutter box on {self.name}: no answer to HELLO within "
                        f"{retry_for_s if retry_for_s > 0 else self.timeout_s:.1f} s (is it plugged in, "
                        f"on this port, at this baud rate?)") from None
        if not reply.args or reply.args[0] != IDENT:
            raise ShutterBoxProtocolError(
                f"shutter box on {self.name}: not an unlight shutter box (HELLO said {reply.line!r})")
        if len(reply.args) < 2 or not reply.args[1].isdigit():
            raise ShutterBoxProtocolError(
                f"shutter box on {self.name}: HELLO has no protocol version ({reply.line!r})")
        version = int(reply.args[1])
        if version != PROTOCOL_VERSION:
            raise ShutterBoxVersionError(
                f"shutter box on {self.name} speaks shutter-box protocol {version}, "
                f"this unlight speaks {PROTOCOL_VERSION} (update the firmware or unlight)")
        channels = _int_field(reply, "channels")
        if not 1 <= channels <= 32:
            raise ShutterBoxProtocolError(f"shutter box on {self.name}: channels={channels}")
        self.info = BoxInfo(version, channels, reply.fields.get("fw", "?"), dict(reply.fields))
        return self.info

    def fire(self, channels: Iterable[int] | int, hold_ms: int = 100) -> FireResult:
        """Close the channels' contacts together for ``hold_ms``; returns the box times."""
        return self._fire("FIRE", channels, hold_ms, HOLD_MS_RANGE)

    def bulb(self, channels: Iterable[int] | int, duration_ms: int) -> FireResult:
        """Hold the channels closed ``duration_ms`` (the box releases them on its own)."""
        return self._fire("BULB", channels, duration_ms, BULB_MS_RANGE)

    def status(self) -> BoxStatus:
        t0 = time.time_ns()
        r = self._transact(encode_command("STATUS"), "STATUS")
        t1 = time.time_ns()
        return BoxStatus(_int_field(r, "t"), _int_field(r, "active"), _int_field(r, "fires"), t0, t1)

    def release(self) -> int:
        """Open every channel now; returns the box time."""
        return _int_field(self._transact(encode_command("RELEASE"), "RELEASE"), "t")

    def _fire(self, verb: str, channels, ms: int, rng: tuple[int, int]) -> FireResult:
        mask = channel_mask(channels)
        if not rng[0] <= int(ms) <= rng[1]:
            raise ShutterBoxError(f"{verb} time {ms} ms out of range {rng[0]}..{rng[1]}")
        if self.info is not None and mask >> self.info.channels:
            raise ShutterBoxError(
                f"shutter box on {self.name}: mask {mask:#x} names channels the box does not "
                f"have (it has 0..{self.info.channels - 1})")
        t0 = time.time_ns()
        r = self._transact(encode_command(verb, mask, ms), verb)
        t1 = time.time_ns()
        box_us: dict[int, int] = {}
        for bit in range(32):
            if mask >> bit & 1:
                box_us[bit] = _int_field(r, f"ch{bit}")
        return FireResult(mask, int(ms), box_us, t0, t1)

    # -- I/O --------------------------------------------------------------------------
    def _transact(self, data: bytes, verb: str, *, timeout_s: float | None = None) -> Reply:
        """Write one command and read lines until its reply (skipping ``#`` lines and late
        ``OK`` replies to earlier commands)."""
        import serial

        if self._closed:
            raise ShutterBoxError(f"shutter box on {self.name}: closed")
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        try:
            self._port.write(data)
            self._port.flush()
        except (serial.SerialException, OSError) as exc:
            raise ShutterBoxError(f"shutter box on {self.name}: write failed: {exc}") from None
        deadline = time.monotonic() + timeout_s
        while True:
            line = self._readline(deadline, verb, timeout_s)
            if line.startswith(b"#") or not line.strip():
                continue
            reply = parse_reply(line)
            if reply.ok and reply.verb != verb:
                continue  # a late answer to an earlier command that timed out
            if not reply.ok:
                what = ERROR_CODES.get(reply.code, "error")
                raise ShutterBoxRemoteError(
                    f"shutter box on {self.name} refused {verb}: ERR {reply.code} "
                    f"{reply.message or what}", reply.code, reply.message)
            return reply

    def _readline(self, deadline: float, verb: str, timeout_s: float) -> bytes:
        import serial

        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line = bytes(self._buf[:nl])
                del self._buf[:nl + 1]
                return line.rstrip(b"\r")
            if len(self._buf) > 4 * MAX_LINE:
                bad = bytes(self._buf[:40])
                self._buf.clear()
                raise ShutterBoxProtocolError(
                    f"shutter box on {self.name}: reply line too long ({bad!r}…)")
            if time.monotonic() >= deadline:
                raise ShutterBoxTimeout(
                    f"shutter box on {self.name}: no answer to {verb} within {timeout_s:.1f} s")
            try:
                chunk = self._port.read(max(1, self._port.in_waiting))
            except (serial.SerialException, OSError) as exc:
                raise ShutterBoxError(f"shutter box on {self.name}: read failed: {exc}") from None
            if chunk:
                self._buf += chunk

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self._port.close()
            except Exception:
                pass

    def __enter__(self) -> "ShutterBox":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def find_shutterboxes(ports: Iterable[str] | None = None, *, baud: int = 115200,
                      open_timeout_s: float = 2.5) -> list[tuple[str, BoxInfo]]:
    """The serial ports that answer ``HELLO`` as an unlight shutter box.

    Parameters
    ----------
    ports : iterable of str, optional
        Ports or URLs to try; default: every USB serial port pyserial lists (ports without a
        USB vendor id — built-in UARTs, Bluetooth — are not probed: they may be other
        devices that a stray ``HELLO`` would confuse).
    open_timeout_s : float
        Per port; an Arduino needs 1-2 s after the port opens (DTR reset).

    Returns
    -------
    list of (port, BoxInfo)
    """
    if ports is None:
        from serial.tools import list_ports

        ports = [p.device for p in list_ports.comports() if getattr(p, "vid", None) is not None]
    found = []
    for port in ports:
        try:
            with ShutterBox.open(port, baud=baud, open_timeout_s=open_timeout_s) as box:
                if box.info is not None:
                    found.append((port, box.info))
        except ShutterBoxError:
            continue
    return found
