"""What a session run is given besides the rig: its options and its hooks.

Public objects
--------------
- :class:`RunOptions` — how patient and how careful the runner is
- :class:`Hooks` — what the runner tells the outside world (:mod:`sim.rig` moves the virtual
  world along with it); :class:`FieldHooks` — a real rig: ask for ND filter changes
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass
class RunOptions:
    """How patient and how careful the runner is.

    hold_ms: how long the shutter box holds the release contacts closed.
    object_timeout_s: how long to wait for a camera's new object after the release.
    reconnect_timeout_s: how long to wait for a camera (or box) that went away.
    reconnect_poll_s: how often to try reopening it meanwhile.
    max_attempts: shots of one frame before the run gives up on it (a reshoot is an attempt).
    download_attempts: downloads of one object before the frame is shot again.
    analyze: decode every saved frame for the display's clipped/black fractions.
    max_object_bytes: the largest object downloaded (a hostile camera cannot fill the disk).
    min_free_bytes: free disk space to keep beyond each object being downloaded.
    """

    hold_ms: int = 100
    object_timeout_s: float = 20.0
    reconnect_timeout_s: float = 300.0
    reconnect_poll_s: float = 1.0
    max_attempts: int = 4
    download_attempts: int = 3
    analyze: bool = True
    max_object_bytes: int = 2 << 30
    min_free_bytes: int = 64 << 20


class Hooks:
    """What the runner tells the outside world; :mod:`sim.rig` uses these to move the
    virtual world along (ND filters, shot schedule, poses). The defaults do nothing."""

    def shot_info(self, shot: int) -> dict[str, Any]:
        """Extra fields for the shot's journal record (simulate: poses and lighting)."""
        return {}

    def before_frame(self, shot: int, frame: int, requested: dict[str, dict[str, Any]]) -> None:
        """Called before the exposures of a frame are set (also before a reshoot)."""

    def nd_change(self, camera: str, nd_from: float | None, nd_to: float) -> None:
        """A camera's bracket needs a different ND filter from this frame on (called before
        the frame's exposure is set; a field rig asks the operator to change the filter)."""


class FieldHooks(Hooks):
    """Real rigs: ask the operator to change ND filters when the bracket says so.

    Parameters
    ----------
    ask : callable(str) -> None
        Shows the request and returns once the filter is on (the display's ``prompt``);
        None: only journal and show a note (filters on motorised wheels, or unattended).
    """

    def __init__(self, ask: Callable[[str], None] | None = None):
        self.ask = ask

    def nd_change(self, camera: str, nd_from: float | None, nd_to: float) -> None:
        if self.ask is None:
            return
        what = "remove the ND filter from" if nd_to == 0 else f"put the ND {nd_to:g} filter on"
        self.ask(f"{what} camera {camera}, then press Enter")
