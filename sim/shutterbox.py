"""A virtual shutter box on a real pty, speaking protocol version 1 (docs/shutterbox.md).

:class:`BoxResponder` is the box side of the protocol with no I/O: bytes go in
(:meth:`BoxResponder.receive`), reply bytes and the channels to close come out.
:class:`VirtualShutterBox` serves it on a pseudo-terminal (``os.openpty``) from a thread,
so a client opens ``box.path`` (``/dev/pts/N``) exactly as it would open ``/dev/ttyUSB0``.
When a channel fires, the camera wired to it (anything with ``external_release()``, e.g.
the virtual PTP camera of ``sim/ptp_camera.py``) is released, each in its own thread, as a
real box's opto-coupler would press every camera's remote at once.

Public objects
--------------
- :class:`VirtualShutterBox` — ``start()``, ``path``, ``wire(channel, camera)``, ``stop()``;
  fault knobs ``mute`` (stop answering, still fire nothing), ``reply_delay_s`` (every reply
  late) and ``late_reply_s`` (one-shot: the next reply late, as a USB-serial adapter that
  stalls once; the box still fires at once)
- :class:`BoxResponder` — the sans-IO protocol responder (shared by nothing else: the
  client in ``capture/shutterbox.py`` and the firmware in ``rigs/shutterbox/`` are
  independent implementations of the same spec)
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field

PROTOCOL_VERSION = 1
FIRMWARE = "sim-1.0.0"
MAX_LINE = 64
WRAP = 1 << 32


@dataclass
class Fired:
    """One FIRE/BULB the box executed: the mask, box µs per channel, hold, host time."""

    verb: str
    mask: int
    hold_ms: int
    box_us: dict[int, int]
    host_ns: int


@dataclass
class BoxResponder:
    """The protocol state machine of the box (no I/O).

    Parameters
    ----------
    channels : int
        Channels 0 … channels−1.
    clock_us : callable
        Returns the box clock in µs (any integer; reported mod 2³²).
    """

    channels: int = 4
    clock_us: Callable[[], int] = field(default=lambda: time.monotonic_ns() // 1000)
    fires: int = 0
    _buf: bytearray = field(default_factory=bytearray)
    _overlong: bool = False
    _bad: bool = False
    _held_until_us: dict[int, int] = field(default_factory=dict)

    def receive(self, data: bytes) -> tuple[bytes, list[Fired]]:
        """Feed received bytes; returns (reply bytes, the fires to carry out)."""
        out = bytearray()
        fired: list[Fired] = []
        for b in data:
            if b == 0x0A:  # LF ends a line
                line, overlong, bad = bytes(self._buf), self._overlong, self._bad
                self._buf.clear()
                self._overlong = self._bad = False
                if overlong:
                    out += b"ERR 2 line too long\r\n"
                elif bad:
                    out += b"ERR 1 bad byte\r\n"
                else:
                    reply, f = self._command(line.decode("ascii"))
                    if reply is not None:
                        out += reply.encode("ascii") + b"\r\n"
                    if f is not None:
                        fired.append(f)
            elif b == 0x0D:
                continue
            elif self._overlong:
                continue
            elif len(self._buf) >= MAX_LINE:
                self._overlong = True
            else:
                if not 0x20 <= b <= 0x7E:
                    self._bad = True
                self._buf.append(b)
        return bytes(out), fired

    def tick(self) -> int:
        """Release channels whose hold has passed; returns the mask still active."""
        now = self.clock_us()
        for ch, until in list(self._held_until_us.items()):
            if now >= until:
                del self._held_until_us[ch]
        return self.active_mask

    @property
    def active_mask(self) -> int:
        m = 0
        for ch in self._held_until_us:
            m |= 1 << ch
        return m

    def _command(self, line: str) -> tuple[str | None, Fired | None]:
        tokens = line.split()
        if not tokens:
            return None, None
        verb, args = tokens[0].upper(), tokens[1:]
        self.tick()
        if verb == "HELLO":
            if args:
                return "ERR 3 HELLO takes no arguments", None
            return (f"OK HELLO unlight-shutterbox {PROTOCOL_VERSION} channels={self.channels} "
                    f"clock=us fw={FIRMWARE}"), None
        if verb == "STATUS":
            if args:
                return "ERR 3 STATUS takes no arguments", None
            return f"OK STATUS t={self.clock_us() % WRAP} active={self.active_mask} fires={self.fires}", None
        if verb == "RELEASE":
            self._held_until_us.clear()
            return f"OK RELEASE t={self.clock_us() % WRAP}", None
        if verb in ("FIRE", "BULB"):
            lo, hi = (1, 10_000) if verb == "FIRE" else (1, 3_600_000)
            name = "hold_ms" if verb == "FIRE" else "duration_ms"
            if len(args) != 2:
                return f"ERR 3 {verb} takes <mask> <{name}>", None
            mask, ms = _number(args[0]), _number(args[1])
            if mask is None or ms is None:
                return "ERR 3 not a number", None
            if not lo <= ms <= hi:
                return f"ERR 3 {name} {lo}..{hi}", None
            if mask == 0 or mask >> self.channels:
                return f"ERR 4 bad mask (channels 0..{self.channels - 1})", None
            for ch in range(self.channels):
                if mask >> ch & 1 and ch in self._held_until_us:
                    return f"ERR 5 busy ch{ch}", None
            box_us: dict[int, int] = {}
            now = self.clock_us()
            for ch in range(self.channels):
                if mask >> ch & 1:
                    box_us[ch] = now % WRAP
                    self._held_until_us[ch] = now + ms * 1000
            self.fires += 1
            stamps = " ".join(f"ch{ch}={t}" for ch, t in box_us.items())
            return (f"OK {verb} {mask} {ms} {stamps}",
                    Fired(verb, mask, ms, box_us, time.time_ns()))
        return "ERR 1 unknown command", None


def _number(tok: str) -> int | None:
    try:
        n = int(tok, 16) if tok[:2].lower() == "0x" else int(tok, 10)
    except ValueError:
        return None
    if not tok.isascii() or n < 0 or n >= WRAP:
        return None
    return n


class VirtualShutterBox:
    """The virtual box on a pty, served by a daemon thread.

    Parameters
    ----------
    channels : int
        How many channels the box reports.
    boot_banner : bool
        Send ``# unlight-shutterbox 1 ready`` first, as the firmware does after a reset.

    Examples
    --------
    >>> box = VirtualShutterBox().start()        # doctest: +SKIP
    >>> box.wire(0, camera)                      # doctest: +SKIP
    >>> ShutterBox.open(box.path).fire([0])     # doctest: +SKIP
    """

    def __init__(self, channels: int = 4, *, boot_banner: bool = True):
        self.responder = BoxResponder(channels=channels, clock_us=self._clock_us)
        self._t0 = time.monotonic_ns()
        self._wiring: dict[int, object] = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._master: int | None = None
        self._slave: int | None = None
        self.path: str = ""
        self.fired: list[Fired] = []
        self.release_errors: list[str] = []
        self.mute = False            # fault knob: read commands, answer nothing, fire nothing
        self.reply_delay_s = 0.0     # fault knob: a slow box
        self.late_reply_s = 0.0      # fault knob (one-shot): the next reply comes this late
        self._banner = boot_banner
        self._lock = threading.Lock()

    def _clock_us(self) -> int:
        # microseconds since the box "powered on", offset so that tests see a wrap-safe
        # 32-bit clock that is not trivially zero
        return (time.monotonic_ns() - self._t0) // 1000 + 1_000_000

    def wire(self, channel: int, camera: object) -> None:
        """Connect ``camera.external_release()`` to ``channel``."""
        if not 0 <= channel < self.responder.channels:
            raise ValueError(f"channel {channel} out of range 0..{self.responder.channels - 1}")
        self._wiring[channel] = camera

    def start(self) -> "VirtualShutterBox":
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: bytes as a UART would carry them
        self._master, self._slave = master, slave
        self.path = os.ttyname(slave)
        if self._banner:
            os.write(master, f"# unlight-shutterbox {PROTOCOL_VERSION} ready\r\n".encode())
        self._thread = threading.Thread(target=self._serve, name="virtual-shutterbox", daemon=True)
        self._thread.start()
        return self

    def _serve(self) -> None:
        assert self._master is not None
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([self._master], [], [], 0.02)
            except (OSError, ValueError):
                return
            with self._lock:
                self.responder.tick()
            if not r:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                time.sleep(0.01)  # the client side closed; our slave fd keeps the pty alive
                continue
            if not data:
                continue
            if self.mute:
                continue
            with self._lock:
                out, fires = self.responder.receive(data)
            self.fired.extend(fires)   # recorded before the reply: a client reading it sees them
            if self.reply_delay_s:
                time.sleep(self.reply_delay_s)
            if out and self.late_reply_s:   # the contacts close now, the reply comes late
                late, self.late_reply_s = self.late_reply_s, 0.0
                for f in fires:
                    self._release(f)
                fires = []
                time.sleep(late)
            if out:
                try:
                    os.write(self._master, out)
                except OSError:
                    pass
            for f in fires:
                self._release(f)

    def _release(self, f: Fired) -> None:
        # every wired camera is pressed in its own thread and the box does not wait for
        # them: a real box's contacts do not wait for the cameras either
        for ch in f.box_us:
            cam = self._wiring.get(ch)
            if cam is None:
                continue
            t = threading.Thread(target=self._press, args=(ch, cam), daemon=True,
                                 name=f"release-ch{ch}")
            t.start()

    def _press(self, ch: int, cam: object) -> None:
        try:
            cam.external_release()  # type: ignore[attr-defined]
        except Exception as exc:  # noqa: BLE001 - a camera that refuses a release must not kill the box
            self.release_errors.append(f"ch{ch}: {type(exc).__name__}: {exc}")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def __enter__(self) -> "VirtualShutterBox":
        return self.start() if self._thread is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()
