"""After the release, per camera: match the new object, download it, save it, maybe delete it.

The new object is the one whose handle was not on the card right before the release (never
matched by file name). It is downloaded through :func:`capture.download.download_object` to
``raw/<camera>/<shot:04d>_<frame:02d>.<ext>`` and journaled ``saved`` with its sha256; with
``delete_after_download`` it is deleted from the card only after the file on disk has been
read back and matches. A frame left ``matched`` by an earlier run or attempt is downloaded if
its object is still on the camera (:meth:`Collector.recover`) rather than shot again.

Public objects
--------------
- :class:`Collector` — ``collect``, ``save``, ``delete``, ``recover``
"""

from __future__ import annotations

from typing import Any

from rigs.errors import SessionError
from rigs.jsonio import to_jsonable
from rigs.session import FrameStatus, raw_path

from capture.download import DiskFullError, download_object, object_ext
from capture.errors import CameraLostError, CardFullError, is_link_error
from capture.hashing import sha256_file
from capture.links import CameraLink, Connections
from capture.options import RunOptions
from capture.reach import analyze_quietly, reach_warning
from capture.recorder import Key


class Collector:
    """Brings fired frames to disk. ``conn``: the run's connections; ``opt``: its options."""

    def __init__(self, conn: Connections, opt: RunOptions):
        self.conn = conn
        self.rec = conn.rec
        self.metrics = conn.metrics
        self.opt = opt

    def collect(self, shot: int, frame: int, cid: str, known: set[int]) -> int:
        """Wait for the camera's new object, journal the match, download it. Returns the
        host time of the object event (ns)."""
        link, key = self.conn.links[cid], (shot, frame, cid)
        cam = link.cam
        with self.metrics.timed("event_wait"):
            obj = cam.wait_object(timeout_s=self.opt.object_timeout_s, known_handles=known)
        info = obj.info
        try:
            cam_time = to_jsonable(cam.camera_time())
        except Exception:  # noqa: BLE001 - a camera without a clock property still captures
            cam_time = None
        obj_rec = {"format": int(info.format), "size": int(info.compressed_size),
                   "filename": str(getattr(info, "filename", "")),
                   "capture_date": str(getattr(info, "capture_date", "")),
                   "storage_id": int(getattr(info, "storage_id", 0)),
                   "event_time_ns": int(obj.event_time_ns) if obj.event_time_ns else None,
                   "camera_time": cam_time}
        self.rec.frame(FrameStatus.MATCHED, key, handle=int(obj.handle), object=obj_rec)
        self.save(link, key, int(obj.handle), info)
        return int(obj.event_time_ns or 0)

    def save(self, link: CameraLink, key: Key, handle: int, info: Any) -> bool:
        """Download ``handle`` to the frame's path, journal ``saved`` (or ``failed``: shoot it
        again), analyse it, delete it from the card when the rig says so."""
        shot, frame, cid = key
        ext = object_ext(int(info.format))
        rel = raw_path(cid, shot, frame, ext)
        dest = self.rec.dir / rel

        def progress(done: int, total: int | None = None, *_: Any) -> None:
            self.rec.display.download_progress(cid, int(done), int(total or info.compressed_size))

        def lost(exc: BaseException, on_disk: int) -> None:
            self.conn.drop(link, f"disconnected during download: {exc}")
            self.rec.note(f"camera {cid}: disconnected while downloading shot {shot} frame {frame} "
                          f"({on_disk} of {info.compressed_size} bytes on disk: {exc}); will "
                          f"continue when it is back", "warning", camera=cid)

        def say(message: str, level: str) -> None:
            self.rec.note(f"camera {cid}: {message}", level, camera=cid)

        try:
            d = download_object(lambda attempt: self.conn.camera(link), handle, info, dest,
                                attempts=self.opt.download_attempts, progress=progress, lost=lost,
                                say=say, max_bytes=self.opt.max_object_bytes,
                                min_free_bytes=self.opt.min_free_bytes)
        except DiskFullError as exc:  # the frame stays matched: resume downloads it
            self.rec.note(f"camera {cid}: shot {shot} frame {frame} not downloaded: {exc}",
                          "warning", camera=cid)
            raise DiskFullError(f"{exc}; the session is safe: free space, then `unlight capture "
                                f"resume {self.rec.dir}`") from None
        self.metrics.add("download", d.download_s)
        if not d.ok:
            self.rec.frame(FrameStatus.FAILED, key, error=d.reason, reshoot=True)
            if d.aborted:  # its GetPartialObject was left half-read: start a clean session
                self.conn.drop(link, d.reason)
            return False
        self.metrics.add("fsync", d.fsync_s)
        self.rec.frame(FrameStatus.SAVED, key, file=rel, sha256=d.sha256, size=d.size, ext=ext)
        self.metrics.frames_this_run += 1
        progress(d.size, d.size)
        if self.opt.analyze:
            with self.metrics.timed("analyze"):
                a = self.metrics.analysis[f"{shot}/{frame}/{cid}"] = analyze_quietly(dest)
            w = reach_warning(link, shot, frame, a)
            if w:
                self.rec.note(w, "warning", camera=cid, shot=shot, frame=frame, check="bracket-reach")
        if link.spec.delete_after_download:
            self.delete(link, key)
        return True

    def delete(self, link: CameraLink, key: Key) -> None:
        """Delete a saved frame's object from the card, only after checking the file on disk
        against the journaled size and sha256."""
        fs = self.rec.frames[key]
        path = self.rec.dir / (fs.file or "")
        try:
            digest, size = sha256_file(path)
        except OSError as exc:
            raise SessionError(f"{path}: cannot verify before deleting from the card: {exc}") from None
        if digest != fs.sha256 or size != fs.size:
            raise SessionError(f"{path}: does not match its journaled sha256/size; "
                               f"not deleting object {fs.handle} from camera {key[2]}")
        cam = self.conn.camera(link)
        try:
            cam.delete(fs.handle)
        except Exception as exc:  # noqa: BLE001 - keep the object; note it
            if is_link_error(exc):
                self.conn.drop(link, str(exc))
            self.rec.note(f"camera {key[2]}: could not delete object {fs.handle} from the card "
                          f"({exc}); it stays there", "warning", camera=key[2])
            return
        self.rec.frame(FrameStatus.DELETED, key, handle=fs.handle)

    def recover(self, link: CameraLink, key: Key) -> bool:
        """A matched frame from an earlier run or attempt: download its object if the camera
        still has it (same handle, size, format and capture date); else fail it (→ reshoot)."""
        fs = self.rec.frames[key]
        if fs.handle is None:
            self.rec.frame(FrameStatus.FAILED, key, reshoot=True, error="matched without a handle")
            return False
        handle = fs.handle
        while True:
            cam = self.conn.camera(link)
            try:
                info = cam.object_info(handle)
                break
            except Exception as exc:  # noqa: BLE001 - any answer but the object: not there
                if is_link_error(exc):
                    self.conn.drop(link, f"{type(exc).__name__}: {exc}")
                    continue  # wait for the camera, then ask again
                self.rec.frame(FrameStatus.FAILED, key, reshoot=True,
                               error=f"object {fs.handle} no longer on the camera ({exc})")
                return False
        want = fs.object or {}
        if (getattr(info, "compressed_size", None) != want.get("size")
                or getattr(info, "format", None) != want.get("format")
                or str(getattr(info, "capture_date", "")) != str(want.get("capture_date", ""))):
            self.rec.frame(FrameStatus.FAILED, key, reshoot=True, error=f"object {fs.handle} on "
                           f"the camera is not the one matched (size/format/date differ)")
            return False
        self.rec.note(f"shot {key[0]} frame {key[1]} {key[2]}: object {fs.handle} still on the "
                      f"camera: downloading it instead of shooting again", camera=key[2])
        try:
            return self.save(link, key, handle, info)
        except (CameraLostError, CardFullError, DiskFullError, SessionError):
            raise
        except Exception as exc:  # noqa: BLE001 - the camera refused: shoot the frame again
            if self.rec.status(key) is FrameStatus.MATCHED:
                self.rec.frame(FrameStatus.FAILED, key, reshoot=True, error=f"downloading object "
                               f"{fs.handle}: {type(exc).__name__}: {exc}")
            if is_link_error(exc):
                self.conn.drop(link, str(exc))
            return False
