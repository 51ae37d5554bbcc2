"""``--simulate``: a whole rig on virtual cameras and a virtual shutter box.

:class:`SimulatedRig` builds, for every camera of a rig, a virtual PTP camera
(:class:`sim.ptp_camera.VirtualPtpCamera`, vendor from the camera's ``virtual`` table)
reachable through the transport that table names — ``memory`` (capture's in-process
registry, ``virtual://<id>``), ``usb`` (a pyusb backend: the USB transport code runs
unchanged) or ``ptpip`` (a PTP/IP server on 127.0.0.1, ephemeral port) — and a
:class:`sim.shutterbox.VirtualShutterBox` on a pty whose channels press the cameras wired to
them (``trigger = "shutterbox:<n>"``). The cameras photograph one
:class:`sim.world.VirtualWorld`.

Determinism: a frame's bytes are a function of (seed, shot, frame, camera) only — the runner
tells the world which shot and frame it is taking (:meth:`SimHooks.before_frame`), the world
seeds the frame's noise from those, and the DNG's DateTimeOriginal comes from the shot's
scheduled time. A frame shot again after a crash is therefore byte-identical, and a session
resumed after ``kill -9`` equals an uninterrupted one.

Fault knobs for tests: :meth:`SimulatedRig.unplug` / :meth:`replug` (a camera disappears and
comes back), ``rig.cameras[id].faults`` (the virtual camera's own knobs), ``rig.box.mute``.

Public objects
--------------
:class:`SimulatedRig` (``connect``, ``open_box``, ``hooks``, ``close``), :class:`SimHooks`
"""

from __future__ import annotations

import datetime as _dt
import os
import threading
from typing import Any

from capture.runner import Hooks
from rigs.errors import SimError
from rigs.model import CameraSpec, Rig


class SimulationError(SimError):
    """The virtual rig cannot be built as the rig file asks."""


def _quality_from_env(quick: bool) -> str:
    q = os.environ.get("UNLIGHT_SIM_QUALITY")
    if q:
        return q
    return "quick" if quick else "default"


class SimHooks(Hooks):
    """Moves the virtual world along with the runner: shot, frame, ND per camera."""

    def __init__(self, sim: SimulatedRig):
        self.sim = sim

    def shot_info(self, shot: int) -> dict[str, Any]:
        w = self.sim.world
        ws = shot % w.n_shots
        self.sim.current = (shot, 0)
        # render (or load from the cache) this shot's radiance now, not inside a capture
        for spec in self.sim.rig.cameras:
            w.radiance(spec.role, ws)
        cams = {spec.id: w.camera(spec.role, ws).to_dict() for spec in self.sim.rig.cameras}
        info = {"cameras": cams, "lighting": w.shots[ws].lighting, "world_shot": ws,
                "simulated": True, "radiance": w.radiance_source}
        when = w.lighting(ws).meta.get("when")  # the virtual sun's time (ISO, site offset)
        if when:
            info["time_utc"] = _dt.datetime.fromisoformat(when).astimezone(_dt.timezone.utc).isoformat()
        return info

    def before_frame(self, shot: int, frame: int, requested: dict[str, dict[str, Any]]) -> None:
        with self.sim.lock:
            self.sim.current = (shot, frame)
            for cid, req in requested.items():
                self.sim.nd[cid] = float(req.get("nd_transmittance", 1.0))

    def nd_change(self, camera: str, nd_from, nd_to) -> None:
        pass  # the virtual filter changes itself (before_frame)


class SimulatedRig:
    """Virtual devices for every camera and the shutter box of ``rig``.

    Parameters
    ----------
    rig : Rig
    plan : str or None
    seed : int
        The world's seed (texture, noise).
    quick : bool
        The world's ``"quick"`` quality (small images); ``UNLIGHT_SIM_QUALITY`` overrides
        (tests use ``"test"``).
    quality : str, optional
        The world's quality preset, overriding ``quick``.
    shots : int
        How many shots the session has (the world gets enough viewpoints for each to be a
        different (view, lighting); 9 or fewer: the world's default 3 views × 3 lightings).
    """

    def __init__(self, rig: Rig, *, plan: str | None = None, seed: int = 0, quick: bool = False,
                 quality: str | None = None, shots: int = 9):
        from sim.ptp_camera import VirtualPtpCamera
        from sim.shutterbox import VirtualShutterBox
        from sim.world import VirtualWorld

        self.rig = rig
        self.seed = int(seed)
        self.lock = threading.RLock()
        self.current = (0, 0)
        self.nd: dict[str, float] = {}
        # the world's default schedule is views × 3 lightings, lighting-major: enough views
        # that every shot of the session is its own (view, lighting)
        from sim.world import DEFAULT_LIGHTINGS

        views = max(3, -(-int(shots) // len(DEFAULT_LIGHTINGS)))
        self.world = VirtualWorld(quality or _quality_from_env(quick), rig=rig, seed=self.seed,
                                  views=views)
        self.cameras: dict[str, VirtualPtpCamera] = {}
        self.urls: dict[str, str] = {}
        self._servers: dict[str, Any] = {}
        self._usb: dict[str, Any] = {}
        self._usb_devs: dict[str, list] = {}
        self._endpoints: dict[str, list] = {}
        self._unplugged: set[str] = set()
        for spec in rig.cameras:
            cam = VirtualPtpCamera(spec.virtual.vendor, frame_source=self._frame_source(spec),
                                   serial=f"UNL{spec.virtual.seed:04d}{spec.id[:4].upper()}",
                                   name=f"unlight virtual {spec.role} ({spec.id})")
            self.cameras[spec.id] = cam
            self._expose_transport(spec, cam)
        self.box = None
        if any(c.shutterbox_channel is not None for c in rig.cameras):
            channels = rig.shutterbox.channels if rig.shutterbox else 4
            self.box = VirtualShutterBox(channels=channels).start()
            for spec in rig.cameras:
                if spec.shutterbox_channel is not None:
                    self.box.wire(spec.shutterbox_channel, self.cameras[spec.id])
        self.hooks = SimHooks(self)

    # -- frames -------------------------------------------------------------------------
    def _frame_source(self, spec: CameraSpec):
        def source(settings: dict) -> tuple[bytes, str]:
            with self.lock:
                shot, frame = self.current
                nd = self.nd.get(spec.id, 1.0)
            w = self.world
            data = w.expose(spec.role, {**settings, "nd_transmittance": nd},
                            shot=shot % w.n_shots, frame=frame)
            return data, "dng"
        return source

    # -- transports ---------------------------------------------------------------------
    def _expose_transport(self, spec: CameraSpec, cam) -> None:
        t = spec.virtual.transport
        if t == "memory":
            self._register_memory(spec.id, cam)
            self.urls[spec.id] = f"virtual://{spec.id}"
        elif t == "ptpip":
            from sim.ptpip_server import PtpIpServer

            srv = PtpIpServer(cam, host="127.0.0.1", port=0)
            srv.start()
            self._servers[spec.id] = srv
            self.urls[spec.id] = f"ptpip://127.0.0.1:{srv.port}"
        elif t == "usb":
            from sim.usb_backend import VirtualUsbBackend

            backend = VirtualUsbBackend(cam)
            self._usb[spec.id] = backend
            dev = backend.devs[0]
            self.urls[spec.id] = f"usb://{dev.vid:04x}:{dev.pid:04x}"
        else:  # pragma: no cover - the rig model validates the transport
            raise SimulationError(f"camera {spec.id}: unknown virtual transport {t!r}")

    def _register_memory(self, cid: str, cam) -> None:
        from capture.transport.memory import register_responder
        from sim.ptp_camera import UsbEndpoint

        eps = self._endpoints.setdefault(cid, [])

        def factory():
            ep = UsbEndpoint(cam)
            eps.append(ep)
            return ep

        register_responder(cid, factory)

    # -- what the runner calls ------------------------------------------------------------
    def connect(self, spec: CameraSpec):
        """Open the virtual camera of ``spec`` through its transport (a real PtpCamera)."""
        from capture.camera import PtpCamera
        from capture.errors import DisconnectedError

        if spec.id in self._unplugged:
            raise DisconnectedError(f"camera {spec.id}: not connected (unplugged)")
        usb = self._usb.get(spec.id)
        return PtpCamera.open(self.urls[spec.id], usb_backend=usb, timeout_s=5.0)

    def open_box(self):
        from capture.shutterbox import ShutterBox

        if self.box is None:
            raise SimulationError("the rig has no shutter-box-triggered camera")
        baud = self.rig.shutterbox.baud if self.rig.shutterbox else 115200
        return ShutterBox.open(self.box.path, baud=baud, timeout_s=1.0, open_timeout_s=1.0)

    # -- fault knobs ------------------------------------------------------------------------
    def unplug(self, cid: str) -> None:
        """The camera's cable is pulled: open links die, new opens fail until :meth:`replug`."""
        from capture.transport.memory import unregister_responder

        self._unplugged.add(cid)
        if cid in self._endpoints:
            unregister_responder(cid)
            for ep in self._endpoints[cid]:
                ep.dead = True
                self.cameras[cid].disconnect(ep.conn)
        srv = self._servers.get(cid)
        if srv is not None:  # the network goes away: listener and connections
            srv.stop()
        usb = self._usb.get(cid)
        if usb is not None:  # the device leaves the bus
            self._usb_devs[cid] = list(usb.devs)
            for dev in usb.devs:
                if dev.endpoint is not None:
                    dev.endpoint.dead = True
                    self.cameras[cid].disconnect(dev.endpoint.conn)
            usb.devs.clear()

    def replug(self, cid: str) -> None:
        self._unplugged.discard(cid)
        if cid in self._endpoints:
            self._register_memory(cid, self.cameras[cid])
        if cid in self._usb_devs:
            self._usb[cid].devs[:] = self._usb_devs.pop(cid)
        if cid in self._servers:
            from sim.ptpip_server import PtpIpServer

            old = self._servers[cid]
            srv = PtpIpServer(self.cameras[cid], host="127.0.0.1", port=old.port)
            srv.start()
            self._servers[cid] = srv

    def close(self) -> None:
        from capture.transport.memory import unregister_responder

        if self.box is not None:
            self.box.stop()
            self.box = None
        for srv in self._servers.values():
            try:
                srv.stop()
            except Exception:  # noqa: BLE001 - shutting down: one server's failure must not keep the others up
                pass
        for cid in self._endpoints:
            unregister_responder(cid)
