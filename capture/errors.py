"""Errors of the tethering layer (PTP, transports), each naming who is at fault.

As h11 separates ``LocalProtocolError`` (our fault) from
``RemoteProtocolError`` (the peer's), so do these:

- :class:`PtpLocalError` — we asked for something invalid (bad argument, wrong state,
  a value the camera cannot take); nothing went on the wire, or the session is unusable.
- :class:`PtpRemoteError` — the camera answered with a response code other than OK
  (``code`` holds it and the message names it).
- :class:`PtpProtocolError` — the camera (or whatever is on the wire) sent bytes that are
  not valid PTP: truncated, oversized, inconsistent lengths, wrong transaction id. A subclass
  of :class:`PtpRemoteError` with ``code = None``: the peer is at fault.
- :class:`DeviceBusyError` (0x2019 after the retry deadline), :class:`StoreFullError` (0x200C
  or a StoreFull event) — :class:`PtpRemoteError` subclasses a caller may want to catch.
- :class:`TransportError` — the link failed (USB, TCP, in-memory);
  :class:`DisconnectedError` when the peer went away (mid-transfer: ``received`` bytes of
  ``expected`` arrived, so a download can resume with GetPartialObject);
  :class:`TransportTimeout` when a read did not complete in time.
- :class:`CameraUrlError` — a camera URL is malformed.
- The session runner's: :class:`BracketError` (a frame could not be captured),
  :class:`CameraLostError` (a camera or the box did not come back in time),
  :class:`CardFullError` (a camera's card is full).
- :func:`is_link_error` — whether an error means the link went away (wait for the camera
  and reopen it) rather than that the camera refused.

All subclass :class:`rigs.errors.CaptureError` (an :class:`~rigs.errors.UnlightError`), so
the command line prints them as one line.
"""

from __future__ import annotations

from rigs.errors import CaptureError, UnlightError  # noqa: F401 - UnlightError: sim imports it here


class PtpError(CaptureError):
    """Base of PTP-layer errors."""


class PtpLocalError(PtpError):
    """We (the initiator) did something invalid: bad argument, wrong state, closed camera."""


class PtpRemoteError(PtpError):
    """The responder answered with a non-OK response code (``code``, named in the message)."""

    def __init__(self, message: str, code: int | None = None, operation: int | None = None):
        super().__init__(message)
        self.code = code
        self.operation = operation

    @classmethod
    def from_response(cls, code: int, operation: int, params: tuple[int, ...] = ()) -> "PtpRemoteError":
        from capture.ptp.codes import op_name, response_name

        msg = f"camera answered {response_name(code)} (0x{code:04X}) to {op_name(operation)} (0x{operation:04X})"
        if params:
            msg += " params " + ",".join(f"0x{p:X}" for p in params)
        kind = {0x2019: DeviceBusyError, 0x200C: StoreFullError}.get(code, cls)
        return kind(msg, code=code, operation=operation)


class PtpProtocolError(PtpRemoteError):
    """The peer sent bytes that are not valid PTP (truncated, oversized, inconsistent)."""

    def __init__(self, message: str):
        super().__init__(message, code=None)


class DeviceBusyError(PtpRemoteError):
    """The camera kept answering DeviceBusy (0x2019) until the retry deadline passed."""


class StoreFullError(PtpRemoteError):
    """The camera's storage is full (StoreFull 0x200C response or StoreFull event)."""


class TransportError(CaptureError):
    """The link to the camera failed (USB, TCP, in-memory)."""


class DisconnectedError(TransportError):
    """The camera went away. ``received``/``expected``: bytes of the interrupted data phase."""

    def __init__(self, message: str, received: int | None = None, expected: int | None = None):
        super().__init__(message)
        self.received = received
        self.expected = expected


class TransportTimeout(TransportError):
    """A read or write did not complete within its timeout."""


class CameraUrlError(CaptureError):
    """A camera URL is malformed (the message states the expected forms)."""


class BracketError(CaptureError):
    """A frame could not be captured (after its retries)."""


class CameraLostError(CaptureError):
    """A camera (or the shutter box) went away and did not come back in time."""


class CardFullError(CaptureError):
    """A camera's card is full: the run stops; free space or swap the card, then resume."""


def is_link_error(exc: BaseException) -> bool:
    """The camera (or its link) went away: wait for it and reopen, rather than reshoot.

    A :class:`TransportTimeout` is not: the camera is there but slow (the PTP session is
    reset by the layer below)."""
    if isinstance(exc, TransportTimeout):
        return False
    return isinstance(exc, (TransportError, ConnectionError))
