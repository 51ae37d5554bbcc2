"""The field display of a capture run (rich), its quiet twin, and the quick RAW check.

:class:`Display` shows, live, one row per camera (and the shutter box): connection state,
the current shot and frame with its exposure, download progress, and after each frame the
fractions of clipped and black photosites; warnings underneath (a camera gone, the bracket
not reaching the sun or the shadows). :meth:`Display.summary` prints the final table.
:class:`QuietDisplay` has the same methods and prints nothing (``--json`` and tests).

:func:`analyze_raw` decodes a RAW's mosaic with rawpy (``raw_image_visible`` against the
file's own white and per-channel black levels; no demosaic) in a few milliseconds.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any


def analyze_raw(path: str | Path) -> dict[str, Any]:
    """Clipped and black fractions of a RAW file's visible photosites.

    Returns
    -------
    dict
        ``clipped``: fraction of photosites at or above the white level; ``black``: fraction
        within 0.05 % of the range above their channel's black level (no signal);
        ``white``, ``black_levels``, ``max`` (DN), ``photosites``.
    """
    import numpy as np
    import rawpy

    with rawpy.imread(str(path)) as raw:
        mosaic = raw.raw_image_visible
        white = int(raw.white_level)
        bl = np.asarray(raw.black_level_per_channel, dtype=np.int32)
        colors = raw.raw_colors_visible
        black = bl[colors]
        span = max(white - int(bl.max()), 1)
        thresh = max(2, int(0.0005 * span))
        m = mosaic.astype(np.int32)
        clipped = float(np.count_nonzero(m >= white)) / m.size
        dark = float(np.count_nonzero(m - black <= thresh)) / m.size
        return {"clipped": clipped, "black": dark, "white": white,
                "black_levels": [int(v) for v in bl], "max": int(m.max()), "photosites": int(m.size)}


class QuietDisplay:
    """The display's interface; prints nothing."""

    def start(self, runner: Any) -> None: ...
    def stop(self) -> None: ...
    def camera_state(self, camera: str, state: str, message: str = "") -> None: ...
    def shot_started(self, shot: int, shots: int, frames: int) -> None: ...
    def frame_started(self, shot: int, frame: int, cameras: list[str], requested: dict) -> None: ...
    def download_progress(self, camera: str, done: int, total: int) -> None: ...
    def frame_done(self, shot: int, frame: int, analysis: dict[str, Any]) -> None: ...
    def message(self, level: str, text: str) -> None: ...

    def prompt(self, text: str) -> None:
        """Ask the operator to do something and wait for Enter."""
        import sys

        print(f"unlight: {text}", file=sys.stderr, flush=True)
        sys.stdin.readline()


class Display(QuietDisplay):
    """The live field display (rich.live.Live on stderr)."""

    def __init__(self, console=None):
        from rich.console import Console

        self.console = console or Console(stderr=True)
        self._rows: dict[str, dict[str, Any]] = {}
        self._messages: list[tuple[str, str]] = []
        self._shot = (0, 0, 0)
        self._lock = threading.Lock()
        self._live = None
        self._t0 = time.monotonic()

    def _row(self, camera: str) -> dict[str, Any]:
        return self._rows.setdefault(camera, {"state": "…", "msg": "", "frame": "", "done": 0,
                                              "total": 0, "clipped": None, "black": None,
                                              "role": ""})

    def start(self, runner: Any) -> None:
        from rich.live import Live

        for cid, link in runner.links.items():
            self._row(cid)["role"] = link.spec.role
        if any(lk.spec.shutterbox_channel is not None for lk in runner.links.values()):
            self._row("shutterbox")["role"] = "box"
        self._live = Live(self._render(), console=self.console, refresh_per_second=4,
                          transient=False, get_renderable=self._render)
        self._live.start()

    def stop(self) -> None:
        if self._live is not None:
            self._live.stop()
            self._live = None

    def _render(self):
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text

        with self._lock:
            shot, shots, frames = self._shot
            t = Table(title=f"unlight capture — shot {shot + 1}/{shots}, {frames} frames"
                      f"  ({time.monotonic() - self._t0:.0f} s)", expand=False)
            t.add_column("camera", no_wrap=True, min_width=9)
            t.add_column("state", no_wrap=True, min_width=9)
            t.add_column("shot/frame exposure", no_wrap=True, overflow="ellipsis")
            t.add_column("download", no_wrap=True, overflow="ellipsis")
            t.add_column("clip%", justify="right", no_wrap=True)
            t.add_column("black%", justify="right", no_wrap=True)
            for cid, r in self._rows.items():
                st = {"connected": "[green]connected[/]", "waiting": "[bold red]WAITING[/]",
                      "error": "[red]error[/]", "connecting": "[yellow]connecting[/]"}.get(
                    r["state"], r["state"])
                if r["total"]:
                    frac = r["done"] / r["total"]
                    bar = "█" * int(frac * 6) + "·" * (6 - int(frac * 6))
                    size = (f"{r['total'] / 1e6:.1f}MB" if r["total"] >= 1e6
                            else f"{r['total'] / 1e3:.0f}kB")
                    dl = f"{bar} {size}"
                else:
                    dl = ""
                c = "" if r["clipped"] is None else f"{100 * r['clipped']:.1f}"
                b = "" if r["black"] is None else f"{100 * r['black']:.1f}"
                name = "box" if cid == "shutterbox" else cid
                t.add_row(name, st, r["frame"], dl, c, b)
            parts: list[Any] = [t]
            for cid, r in self._rows.items():
                if r["state"] == "waiting" and r["msg"]:
                    parts.append(Text(f"⚠ {r['msg']}", style="bold red"))
            for level, text in self._messages[-6:]:
                parts.append(Text(("⚠ " if level == "warning" else "· ") + text,
                                  style="yellow" if level == "warning" else "dim"))
            return Group(*parts)

    def camera_state(self, camera: str, state: str, message: str = "") -> None:
        with self._lock:
            r = self._row(camera)
            r["state"], r["msg"] = state, message

    def shot_started(self, shot: int, shots: int, frames: int) -> None:
        with self._lock:
            self._shot = (shot, shots, frames)

    def frame_started(self, shot: int, frame: int, cameras: list[str], requested: dict) -> None:
        with self._lock:
            for cid in cameras:
                q = requested.get(cid, {})
                nd = f" ND{q['nd']:g}" if q.get("nd") else ""
                self._row(cid)["frame"] = (f"{shot}/{frame} {q.get('exposure_s', '?')}s "
                                           f"f/{q.get('f_number', 0):g} {q.get('iso', '?')}{nd}")
                self._row(cid)["done"] = self._row(cid)["total"] = 0

    def download_progress(self, camera: str, done: int, total: int) -> None:
        r = self._row(camera)
        r["done"], r["total"] = done, total

    def frame_done(self, shot: int, frame: int, analysis: dict[str, Any]) -> None:
        with self._lock:
            for cid, a in analysis.items():
                if a and "clipped" in a:
                    self._row(cid)["clipped"] = a["clipped"]
                    self._row(cid)["black"] = a["black"]

    def message(self, level: str, text: str) -> None:
        with self._lock:
            self._messages.append((level, text))

    def prompt(self, text: str) -> None:
        """Pause the live table, ask, wait for Enter, carry on."""
        live = self._live
        if live is not None:
            live.stop()
        try:
            self.console.print(f"[bold yellow]▶ {text}[/]")
            input()
        finally:
            if live is not None:
                live.start()
        self.message("info", f"operator: {text.split(',')[0]} — done")

    def summary(self, summary: Any) -> None:
        """The final table (after :meth:`stop`)."""
        from rich.table import Table

        s = summary
        self.console.print()
        t = Table(title=f"session {s.session_dir}: {'complete' if s.complete else 'INCOMPLETE'}")
        t.add_column("")
        t.add_column("", justify="right")
        t.add_row("shots", str(s.shots))
        t.add_row("frames saved / planned", f"{s.frames_saved} / {s.frames_planned}")
        t.add_row("frames shot this run", str(s.frames_this_run))
        t.add_row("reshoots", str(s.reshoots))
        t.add_row("downloads recovered", str(s.downloads_recovered))
        if s.per_frame_s:
            t.add_row("time per synchronized frame", f"{sum(s.per_frame_s) / len(s.per_frame_s) * 1000:.0f} ms")
        if s.trigger_skew_us:
            t.add_row("trigger skew (max)", f"{max(s.trigger_skew_us):.0f} µs")
        if s.event_skew_ms:
            t.add_row("object event skew (max)", f"{max(s.event_skew_ms):.1f} ms")
        for k, v in s.timings_s.items():
            if v:
                t.add_row(f"time in {k}", f"{v:.2f} s")
        self.console.print(t)
        for w in s.warnings:
            self.console.print(f"[yellow]⚠ {w}[/]")
