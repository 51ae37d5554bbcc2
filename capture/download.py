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

Public objects
--------------
- :func:`download_object` → :class:`Download`
- :func:`object_ext`
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from rigs.atomic import atomic_open

from capture.errors import is_link_error
from capture.hashing import HashingWriter
from capture.ptp.codes import FORMAT_EXTENSIONS

_EXTENSIONS: dict[int, str] = {int(k): v for k, v in FORMAT_EXTENSIONS.items()}


def object_ext(fmt: int) -> str:
    """The file extension for a PTP object format (``dng``, ``cr3``…; ``fmtXXXX`` if unknown)."""
    return _EXTENSIONS.get(int(fmt)) or f"fmt{int(fmt):04x}"


@dataclass(frozen=True)
class Download:
    """The outcome of :func:`download_object`.

    ok: the file is complete under its final name; size and sha256 describe it.
    reason: why not (``ok`` false); error: the last link error when the attempts ran out on
    lost links. download_s and fsync_s: time on the wire and making the file durable.
    """

    ok: bool
    size: int = 0
    sha256: str = ""
    download_s: float = 0.0
    fsync_s: float = 0.0
    reason: str = ""
    error: BaseException | None = None


class _GiveUp(Exception):
    def __init__(self, reason: str, error: BaseException | None = None):
        super().__init__(reason)
        self.reason, self.error = reason, error


def download_object(open_camera: Callable[[int], Any], handle: int, info: Any,
                    dest: str | os.PathLike[str], *, attempts: int,
                    progress: Callable[[int, int], None] | None = None,
                    lost: Callable[[BaseException, int], None] | None = None,
                    say: Callable[[str, str], None] | None = None) -> Download:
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

    Returns
    -------
    Download
        ``ok`` false (and ``dest`` untouched) when the attempts ran out or the object changed
        while the camera was away. Any other error of the camera is raised.
    """
    expected, fmt = int(info.compressed_size), int(info.format)
    tell = say or (lambda message, level: None)
    wire_s = 0.0
    try:
        with atomic_open(dest, "wb") as f:
            sink = HashingWriter(f)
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
                    if not is_link_error(exc):
                        raise
                    why, last = f"download of object {handle} failed {attempts} times", exc
                    if lost:
                        lost(exc, sink.written)
                    continue
                wire_s += time.perf_counter() - t0
                if sink.written != expected:
                    why = (f"object {handle}: downloaded {sink.written} bytes, the camera's "
                           f"ObjectInfo says {expected}")
                    tell(f"{why}; downloading again", "warning")
                    f.seek(0)
                    f.truncate()
                    sink, last = HashingWriter(f), None
                    continue
                break
            else:
                raise _GiveUp(why, last)
            t_done = time.perf_counter()
    except _GiveUp as g:
        return Download(False, download_s=wire_s, reason=g.reason, error=g.error)
    return Download(True, sink.written, sink.hexdigest(), wire_s, time.perf_counter() - t_done)
