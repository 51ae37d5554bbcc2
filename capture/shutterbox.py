"""The shutter box client: fire several cameras' remote releases at one instant over serial.

The wire protocol (version 1) is specified in ``docs/shutterbox.md``; its sans-IO core —
command lines out, reply lines in, the results and the errors — is
:mod:`capture.shutterbox_protocol`. :class:`ShutterBox` moves those lines over any pyserial
port (``serial.serial_for_url``: ``/dev/ttyUSB0``, ``/dev/pts/5``, ``loop://``,
``socket://host:port``).

Public objects
--------------
- :class:`ShutterBox` — ``open(url)``, ``hello()``, ``fire(channels, hold_ms)``,
  ``bulb(channels, duration_ms)``, ``status()``, ``release()``, ``close()``
- :func:`find_shutterboxes` — which serial ports have a box on them (``capture devices``)
- re-exported from :mod:`capture.shutterbox_protocol` for callers of the client: the
  results (:class:`BoxInfo`, :class:`FireResult`, :class:`BoxStatus`), the errors
  (:class:`ShutterBoxError` and its subclasses) and the codec functions
"""

from __future__ import annotations

import time
from collections.abc import Iterable

from capture.shutterbox_protocol import (
    BULB_MS_RANGE,
    ERROR_CODES,
    HOLD_MS_RANGE,
    IDENT,
    MAX_LINE,
    PROTOCOL_VERSION,
    BoxInfo,
    BoxStatus,
    FireResult,
    Reply,
    ShutterBoxError,
    ShutterBoxProtocolError,
    ShutterBoxRemoteError,
    ShutterBoxTimeout,
    ShutterBoxVersionError,
    box_delta_us,
    channel_mask,
    encode_command,
    int_field,
    parse_reply,
)

__all__ = [
    "BoxInfo", "BoxStatus", "FireResult", "Reply", "ShutterBox", "ShutterBoxError",
    "ShutterBoxProtocolError", "ShutterBoxRemoteError", "ShutterBoxTimeout",
    "ShutterBoxVersionError", "box_delta_us", "channel_mask", "encode_command",
    "find_shutterboxes", "parse_reply",
]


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
        # a command timed out: its reply may still come, so the next command first resyncs
        # (STATUS; the box answers in order, so every line before its reply is stale)
        self._stale = False
        self.discarded: list[str] = []   # late replies skipped (for diagnostics and tests)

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
        channels = int_field(reply, "channels")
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
        return BoxStatus(int_field(r, "t"), int_field(r, "active"), int_field(r, "fires"), t0, t1)

    def release(self) -> int:
        """Open every channel now; returns the box time."""
        return int_field(self._transact(encode_command("RELEASE"), "RELEASE"), "t")

    def _fire(self, verb: str, channels, ms: int, rng: tuple[int, int]) -> FireResult:
        mask = channel_mask(channels)
        if not rng[0] <= int(ms) <= rng[1]:
            raise ShutterBoxError(f"{verb} time {ms} ms out of range {rng[0]}..{rng[1]}")
        if self.info is not None and mask >> self.info.channels:
            raise ShutterBoxError(
                f"shutter box on {self.name}: mask {mask:#x} names channels the box does not "
                f"have (it has 0..{self.info.channels - 1})")
        t0 = time.time_ns()
        r = self._transact(encode_command(verb, mask, ms), verb, args=(mask, int(ms)))
        t1 = time.time_ns()
        box_us: dict[int, int] = {}
        for bit in range(32):
            if mask >> bit & 1:
                box_us[bit] = int_field(r, f"ch{bit}")
        return FireResult(mask, int(ms), box_us, t0, t1)

    # -- I/O --------------------------------------------------------------------------
    def _transact(self, data: bytes, verb: str, *, timeout_s: float | None = None,
                  args: tuple[int, ...] | None = None) -> Reply:
        """Write one command and read lines until its reply (skipping ``#`` lines and late
        replies to earlier commands). ``args``: the numbers a reply must echo (FIRE and BULB
        echo their mask and time): a late ``OK FIRE`` of an earlier FIRE is never taken for
        this one's answer. After a timeout the next command first resyncs (:meth:`_resync`).
        """
        if self._closed:
            raise ShutterBoxError(f"shutter box on {self.name}: closed")
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        if self._stale and verb != "HELLO":
            self._resync(timeout_s)
        try:
            reply = self._exchange(data, verb, timeout_s, args)
        except ShutterBoxTimeout:
            self._stale = True
            raise
        if verb == "HELLO":
            self._stale = False   # HELLO is answered after every stale line (in order)
        return reply

    def _resync(self, timeout_s: float) -> None:
        """Skip the replies of commands that timed out: send ``STATUS`` and drop every line
        up to its answer (the box answers in order, docs/shutterbox.md)."""
        self._exchange(encode_command("STATUS"), "STATUS", timeout_s, None)
        self._stale = False

    def _exchange(self, data: bytes, verb: str, timeout_s: float,
                  args: tuple[int, ...] | None) -> Reply:
        import serial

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
            if (reply.ok and (reply.verb != verb or not _echoes(reply, args))) or (
                    not reply.ok and self._stale):
                # a late answer (or refusal, in order) of an earlier command that timed out
                self.discarded = [*self.discarded[-15:], reply.line]
                continue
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
            except Exception:  # noqa: BLE001 - closing a dead port must not mask why it died
                pass

    def __enter__(self) -> "ShutterBox":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _echoes(reply: Reply, args: tuple[int, ...] | None) -> bool:
    """Whether the reply's leading arguments are the request's numbers (``args`` None: any)."""
    if args is None:
        return True
    if len(reply.args) < len(args):
        return False
    try:
        return all(int(a, 16 if a[:2].lower() == "0x" else 10) == b for a, b in zip(reply.args, args))
    except ValueError:
        return False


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
