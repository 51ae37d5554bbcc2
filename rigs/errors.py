"""The error hierarchy shared by every stage.

Every error a user can cause (a bad rig, a corrupt RAW, a camera that stops answering)
derives from :class:`UnlightError`; the command line catches it and prints its message as
one line, exiting non-zero. Each layer adds its own subclass naming who is at fault
(STYLE.md, "Errors"):

- :class:`RigError` — a rig file is wrong (file, key and reason in the message).
- :class:`SessionError` — a session directory or journal is wrong.
- ``capture``: ``PtpLocalError``/``PtpRemoteError``, ``TransportError``, ``ShutterBoxError``,
  ``BracketError`` subclass :class:`UnlightError` in their own modules.
- ``calibrate``: ``RawError``, ``MergeError``, ``ProbeError``; ``solve``: ``SceneError``.
"""

from __future__ import annotations


class UnlightError(Exception):
    """Base of every error unlight reports to the user as one line."""


class RigError(UnlightError):
    """A rig file (TOML) is invalid: the message names the file, the key and the reason."""


class SessionError(UnlightError):
    """A session directory, its ``session.json`` or its journal is invalid."""


class NotBuiltError(UnlightError):
    """A command whose stage is not built yet."""
