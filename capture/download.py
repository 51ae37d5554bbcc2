"""Download one object from a camera into a file, hashed on the way, never half-written.

Both ``unlight capture shoot`` and the session runner download through
:func:`download_object`: the bytes go through :func:`rigs.atomic.atomic_open` (a temporary
file beside the target; fsync, rename, fsync of the directory on success; removed on
failure) and a :class:`capture.hashing.HashingWriter`. When the link drops mid-transfer the
camera is reopened (by the caller's ``open_camera``), the handle is checked to still name the
same object (size and format), and the download continues from the bytes already written
(GetPartialObject). A download shorter or longer than the camera's ObjectInfo announced is
started again. The target name is always ours (:func:`object_ext` picks the extension from
the object format): the camera's file name is never a path.

A hostile or broken camera cannot fill the disk: an object that announces more than
``max_bytes`` (default :data:`MAX_OBJECT_BYTES`, 2 GiB: a RAW is tens of MB) is refused
before a byte moves, one whose size is "unknown" (ObjectInfo's ``0xFFFFFFFF``) is read until
the camera sends a short chunk but never past ``max_bytes``, and an empty object (0 bytes) is
no frame. Before each download the free space of the target's disk is checked against the
object's size plus ``min_free_bytes`` (default :data:`MIN_FREE_BYTES`); a disk that fills
anyway (``ENOSPC``, ``EFBIG`` from a file-size limit, ``EDQUOT``) raises
:class:`DiskFullError`, one line, with the temporary file removed and nothing under the
final name: the session runner leaves the frame ``matched`` for ``capture resume``.

Public objects
--------------
- :func:`download_object` → :class:`Download`
- :func:`object_ext`
- :class:`DiskFullError`; :data:`MAX_OBJECT_BYTES`, :data:`MIN_FREE_BYTES`, :data:`UNKNOWN_SIZE`
"""

from __future__ import annotations

import errno
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from rigs.atomic import atomic_open
from rigs.errors import CaptureError

from capture.errors import is_link_error
from capture.hashing import HashingWriter
from capture.ptp.codes import FORMAT_EXTENSIONS

#: the most one object may be (a RAW is tens of MB); ``--max-object-mb`` changes it
MAX_OBJECT_BYTES = 2 << 30
#: free space to leave on the disk beyond the object itself; ``--min-free-mb`` changes it
MIN_FREE_BYTES = 64 << 20
#: ObjectInfo's ObjectCompressedSize when the camera cannot say (objects ≥ 4 GiB)
UNKNOWN_SIZE = 0xFFFFFFFF
_DISK_FULL = {errno.ENOSPC, errno.EFBIG, getattr(errno, "EDQUOT", errno.ENOSPC)}


class DiskFullError(CaptureError):
    """The disk a download goes to is (or would be) full, or a file-size limit was hit.
    Nothing is left under the final name; the caller's session stays resumable."""


class _TooBig(Exception):
    pass


class _CappedSink:
    """A :class:`HashingWriter` that refuses to grow past ``cap`` bytes. ``error``: why a
    write failed (kept here: the PTP layer may wrap what its sink raised)."""

    def __init__(self, sink: HashingWriter, cap: int):
        self.sink, self.cap = sink, cap
        self.error: BaseException | None = None

    @property
    def written(self) -> int:
        return self.sink.written

    def write(self, data: Any) -> int:
        if self.sink.written + len(memoryview(data)) > self.cap:
            self.error = _TooBig()
            raise self.error
        try:
            return self.sink.write(data)
        except OSError as exc:
            self.error = exc
            raise

    def flush(self) -> None:
        self.sink.flush()


def _mib(n: int) -> str:
    return f"{n / (1 << 20):.1f} MiB"


def check_free_space(dest: str | os.PathLike[str], need: int, min_free: int) -> None:
    """Raise :class:`DiskFullError` unless the disk of ``dest``'s folder has ``need`` +
    ``min_free`` bytes free."""
    folder = os.path.dirname(os.path.abspath(os.fspath(dest)))
    while folder and not os.path.isdir(folder):   # the frame's folder may not exist yet
        folder = os.path.dirname(folder)
    try:
        free = shutil.disk_usage(folder or ".").free
    except OSError as exc:
        raise DiskFullError(f"{folder}: cannot read its free space: {exc.strerror or exc}") from None
    if free < need + min_free:
        raise DiskFullError(f"{folder}: only {_mib(free)} free; the download needs {_mib(need)} "
                            f"plus a margin of {_mib(min_free)} (--min-free-mb)")


_EXTENSIONS: dict[int, str] = {int(k): v for k, v in FORMAT_EXTENSIONS.items()}


def object_ext(fmt: int) -> str:
    """The file extension for a PTP object format (``dng``, ``cr3``…; ``fmtXXXX`` if unknown)."""
    return _EXTENSIONS.get(int(fmt)) or f"fmt{int(fmt):04x}"


@dataclass(frozen=True)
class Download:
    """The outcome of :func:`download_object`.

    ok: the file is complete under its final name; size and sha256 describe it.
    reason: why not (``ok`` false); error: the last link error when the attempts ran out on
    lost links; aborted: the transfer was cut off by us mid-transaction (reopen the camera).
    download_s and fsync_s: time on the wire and making the file durable.
    """

    ok: bool
    size: int = 0
    sha256: str = ""
    download_s: float = 0.0
    fsync_s: float = 0.0
    reason: str = ""
    error: BaseException | None = None
    aborted: bool = False   # stopped mid-transfer: the camera's transaction is unfinished (reopen it)


class _GiveUp(Exception):
    def __init__(self, reason: str, error: BaseException | None = None):
        super().__init__(reason)
        self.reason, self.error = reason, error


def download_object(open_camera: Callable[[int], Any], handle: int, info: Any,
                    dest: str | os.PathLike[str], *, attempts: int,
                    progress: Callable[[int, int], None] | None = None,
                    lost: Callable[[BaseException, int], None] | None = None,
                    say: Callable[[str, str], None] | None = None,
                    max_bytes: int = MAX_OBJECT_BYTES, min_free_bytes: int = MIN_FREE_BYTES) -> Download:
    """Download object ``handle`` (whose ObjectInfo is ``info``) to ``dest``.

    Parameters
    ----------
    open_camera : callable(attempt) -> camera
        The camera to download from on the given attempt (1, 2, …); after a lost link it
        reopens the camera (waiting for it as long as the caller wants) or raises.
    attempts : int
        Downloads before giving up (a lost link or a wrong size uses one).
    progress : callable(done, total), optional
    lost : callable(error, bytes_on_disk), optional
        Called when the link went away mid-transfer (close the camera, tell the user).
    say : callable(message, level), optional
        Notes for the user: ``level`` is ``"info"`` or ``"warning"``.
    max_bytes : int
        The largest object accepted (announced, or read from an object of unknown size).
    min_free_bytes : int
        Free space to leave on the disk besides the object.

    Returns
    -------
    Download
        ``ok`` false (and ``dest`` untouched) when the attempts ran out, the object changed
        while the camera was away, is empty or larger than ``max_bytes``. Any other error of
        the camera is raised.

    Raises
    ------
    DiskFullError
        Not enough free space before the download, or the disk filled during it.
    """
    expected, fmt = int(info.compressed_size), int(info.format)
    unknown = expected == UNKNOWN_SIZE
    if expected == 0:
        return Download(False, reason=f"object {handle} is empty (0 bytes): not a frame")
    if expected > max_bytes and not unknown:
        return Download(False, reason=f"object {handle} announces {expected} bytes, more than the "
                        f"{max_bytes} accepted (--max-object-mb)")
    check_free_space(dest, 0 if unknown else expected, min_free_bytes)
    tell = say or (lambda message, level: None)
    wire_s = 0.0
    sink: Any = None
    try:
        with atomic_open(dest, "wb") as f:
            sink = _CappedSink(HashingWriter(f), max_bytes)
            why, last = f"download of object {handle} failed {attempts} times", None
            for attempt in range(1, attempts + 1):
                cam = open_camera(attempt)
                if attempt > 1 and last is not None:  # a reconnect: still the same object?
                    again = cam.object_info(handle)
                    if (int(again.compressed_size), int(again.format)) != (expected, fmt):
                        raise _GiveUp(f"object {handle} changed while the camera was away "
                                      f"(size/format)")
                    if sink.written:
                        tell(f"continuing the download of object {handle} at byte "
                             f"{sink.written} of {expected}", "info")
                if progress:
                    progress(sink.written, expected)
                t0 = time.perf_counter()
                try:
                    cam.download(handle, sink, offset=sink.written, progress=progress, size=expected)
                except Exception as exc:  # noqa: BLE001 - a lost link is retried, others raised
                    wire_s += time.perf_counter() - t0
                    if sink.error is not None:  # our file (or the size cap), not the camera
                        raise sink.error from None
                    if not is_link_error(exc):
                        raise
                    why, last = f"download of object {handle} failed {attempts} times", exc
                    if lost:
                        lost(exc, sink.written)
                    continue
                wire_s += time.perf_counter() - t0
                if unknown and sink.written == 0:
                    raise _GiveUp(f"object {handle} (size unknown) sent 0 bytes: not a frame")
                if sink.written != expected and not unknown:
                    why = (f"object {handle}: downloaded {sink.written} bytes, the camera's "
                           f"ObjectInfo says {expected}")
                    tell(f"{why}; downloading again", "warning")
                    f.seek(0)
                    f.truncate()
                    sink, last = _CappedSink(HashingWriter(f), max_bytes), None
                    continue
                break
            else:
                raise _GiveUp(why, last)
            t_done = time.perf_counter()
    except _GiveUp as g:
        return Download(False, download_s=wire_s, reason=g.reason, error=g.error)
    except _TooBig:
        return Download(False, download_s=wire_s, reason=f"object {handle} "
                        f"{'of unknown size ' if unknown else ''}sent more than the {max_bytes} "
                        f"bytes accepted (--max-object-mb): refused", aborted=True)
    except OSError as exc:
        if exc.errno not in _DISK_FULL:
            raise
        at = sink.written if sink is not None else 0
        raise DiskFullError(f"{dest}: {exc.strerror or exc} (errno "
                            f"{errno.errorcode.get(exc.errno or 0, exc.errno)}) with {at} bytes of "
                            f"object {handle} received; the partial download was removed") from None
    return Download(True, sink.written, sink.sink.hexdigest(), wire_s, time.perf_counter() - t_done)
