"""The error hierarchy shared by every stage.

Every error a user can cause (a bad rig, a corrupt RAW, a camera that stops answering)
derives from :class:`UnlightError`; the command line catches it and prints its message as
one line, exiting non-zero. Each layer adds its own subclass naming who is at fault
(as h11's ``LocalProtocolError`` / ``RemoteProtocolError`` do):

- :class:`RigError` — a rig file is wrong (file, key and reason in the message).
- :class:`SessionError` — a session directory or journal is wrong.
- :class:`UsageError` — the command line itself is wrong (an option's value, a missing
  argument): the user's typing, not a file or a device.
- One base per stage, each stage's own errors below it in their modules:
  :class:`CaptureError` (``PtpLocalError``/``PtpRemoteError``, ``TransportError``,
  ``ShutterBoxError``, ``BracketError``), :class:`CalibrateError` (``RawError``,
  ``MergeError``, ``ProbeError``, ...), :class:`SolveError` (``SceneError``, ...),
  :class:`SimError` (the virtual world and devices), :class:`DemoError`.
"""

from __future__ import annotations


class UnlightError(Exception):
    """Base of every error unlight reports to the user as one line."""


class RigError(UnlightError):
    """A rig file (TOML) is invalid: the message names the file, the key and the reason."""


class SessionError(UnlightError):
    """A session directory, its ``session.json`` or its journal is invalid."""


class UsageError(UnlightError):
    """The command line is wrong: an option's value or a missing argument (exit status 2)."""


class CaptureError(UnlightError):
    """Base of the tethering stage's errors (cameras, transports, shutter box, runner)."""


class CalibrateError(UnlightError):
    """Base of the calibration stage's errors (RAW, HDR merge, probe, lighting)."""


class SolveError(UnlightError):
    """Base of the solve stage's errors (scene, renderer, iteration, relighting)."""


class SimError(UnlightError):
    """Base of the virtual world's and the virtual devices' errors."""


class DemoError(UnlightError):
    """Base of the demo's errors."""
