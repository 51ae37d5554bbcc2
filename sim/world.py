"""The virtual world: the temple, its lightings, the rig's cameras, and their photographs.

A :class:`VirtualWorld` is what the virtual cameras, the capture runner (``--simulate``), the
demo and the tests photograph. It holds

- the ground truth: the temple mesh (:mod:`sim.building`, written as PLY), its albedo
  texture (:mod:`sim.texture`), the lightings (:mod:`sim.sky`: env map with the sun removed
  + the sun);
- a **schedule** of shots: shot *i* → structure viewpoint *k* and a lighting name. The
  default is every viewpoint under each of ``("sunny-morning", "sunny-afternoon",
  "overcast")`` (lighting-major: 3 views × 3 lightings = 9 shots), as the field team would
  shoot the same views at different times of day;
- the cameras: ``structure`` views on a 19 m circle around the temple (azimuths 135°, 225°,
  20°, 310°, …, from north toward east; 1.6 m high, 55° horizontal field of view) and the
  ``probe`` camera looking at the probe board (:func:`sim.probe.default_probe_camera`);
- radiance per (role, shot), rendered once at the quality's settings and cached on disk
  (:class:`sim.render.RadianceCache`; the probe view comes from
  :func:`sim.probe.render_probe`) — or, where Mitsuba or OpenEXR is not installed (a field
  laptop has only the core dependencies), the procedural test pattern of :mod:`sim.pattern`,
  said once on stderr and named by :attr:`VirtualWorld.radiance_source`;
- the sensors (:func:`sim.sensor.structure_sensor`, :func:`sim.sensor.probe_sensor`) that
  expose that radiance into DNG bytes: :meth:`VirtualWorld.frame_source` returns the callable
  a virtual camera calls per frame, with the ND filter set by :meth:`VirtualWorld.set_nd`
  and noise seeded per frame (same world seed and call order → identical bytes).

Quality presets are :data:`sim.render.QUALITY` (``"test"``, ``"quick"``, ``"default"``,
``"reference"``).

The marble is Lambertian by default. ``VirtualWorld(..., material=MARBLE_LOBE)`` (or any
scene.json ``bsdf``) gives it a non-Lambertian BRDF: the albedo texture × the material's
angular lobe (:mod:`solve.brdf`; the published measurements behind :data:`sim.texture.MARBLE_LOBE`
are in docs/brdf.md). The truth albedo is then the lobe's multiplier, and
:meth:`VirtualWorld.write_ground_truth` also writes ``material.json`` (the true ``bsdf``).

Public objects
--------------
:class:`VirtualWorld`, :class:`Shot`, :data:`DEFAULT_LIGHTINGS`, :data:`VIEW_AZIMUTHS_DEG`,
:func:`structure_camera`, :class:`WorldError`.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from rigs.camera import Camera, intrinsics, look_at
from rigs.errors import SimError

DEFAULT_LIGHTINGS = ("sunny-morning", "sunny-afternoon", "overcast")
VIEW_AZIMUTHS_DEG = (135.0, 225.0, 20.0, 310.0, 80.0, 170.0, 260.0, 350.0)
VIEW_DISTANCE_M = 19.0
VIEW_HEIGHT_M = 1.6
VIEW_TARGET = (0.0, 3.6, 0.0)
VIEW_HFOV_DEG = 55.0
PROBE_POSITION = (-14.0, 1.2, 16.0)  # in the open, south-west of the temple
OVERCAST_TIME = "2004-06-16T11:00:00"
ROLES = ("structure", "probe")
RENDERERS = ("auto", "mitsuba", "pattern")


class WorldError(SimError):
    """Bad use of the virtual world (unknown role, shot out of range, bad settings)."""


@dataclass(frozen=True)
class Shot:
    """One shot of the schedule: the structure viewpoint and the lighting."""

    index: int
    view: int
    lighting: str


def structure_camera(view: int, width: int, height: int, *, n_views: int | None = None) -> Camera:
    """The ``view``-th structure viewpoint (see the module docstring)."""
    az = math.radians(VIEW_AZIMUTHS_DEG[view % len(VIEW_AZIMUTHS_DEG)])
    eye = np.array([VIEW_DISTANCE_M * math.sin(az), VIEW_HEIGHT_M, -VIEW_DISTANCE_M * math.cos(az)])
    return Camera(int(width), int(height), intrinsics(width, height, VIEW_HFOV_DEG),
                  look_at(eye, np.asarray(VIEW_TARGET, np.float64)))


def _code_tag(*modules: str) -> str:
    """A short hash of sim modules' source: cached meshes and textures follow code changes."""
    import hashlib

    h = hashlib.sha256()
    for m in modules:
        h.update((Path(__file__).with_name(f"{m}.py")).read_bytes())
    return h.hexdigest()[:10]


def _role(role: str) -> str:
    if role not in ROLES:
        raise WorldError(f"virtual world: unknown camera role {role!r} (expected structure or probe)")
    return role


class VirtualWorld:
    """The virtual world photographed by the virtual rig.

    Parameters
    ----------
    quality : str or sim.render.RenderSettings
        ``"test"``, ``"quick"``, ``"default"`` or ``"reference"`` (image sizes, samples).
    rig : rigs.model.Rig, optional
        Defaults to ``rigs/virtual.toml`` (its probe board, site, camera gains and seeds).
    seed : int
        Seeds the texture and every frame's noise.
    views : int
        Number of structure viewpoints (≥ 1).
    lightings : sequence of str
        Lighting preset names (:func:`sim.sky.preset_names`), one block of shots each.
    schedule : sequence of (view, lighting), optional
        An explicit schedule instead of views × lightings.
    cache_dir : path-like, optional
        Where renders, the mesh and the texture are cached (default
        :func:`sim.render.default_cache_dir`).
    renderer : {"auto", "mitsuba", "pattern"}
        How radiance is made: ``"mitsuba"`` renders the temple; ``"pattern"`` computes the
        procedural test pattern (:mod:`sim.pattern`); ``"auto"`` (default) renders when
        Mitsuba and OpenEXR are installed, else uses the pattern and says so once on stderr.
    material : dict, optional
        The temple's BSDF in scene.json form (e.g. :data:`sim.texture.MARBLE_LOBE`); None
        (default): Lambertian.

    Raises
    ------
    WorldError
        A bad schedule, views or renderer; ``"mitsuba"`` when it is not installed.
    """

    def __init__(self, quality="default", *, rig=None, seed: int = 0, views: int = 3,
                 lightings=DEFAULT_LIGHTINGS, schedule=None, cache_dir: str | os.PathLike | None = None,
                 renderer: str = "auto", material: dict | None = None):
        from sim.render import RadianceCache, quality_settings, renderer_missing
        from sim.sky import PRESETS

        if renderer not in RENDERERS:
            raise WorldError(f"virtual world: renderer must be one of {', '.join(RENDERERS)}, got {renderer!r}")
        missing = renderer_missing() if renderer != "pattern" else ""
        if renderer == "mitsuba" and missing:
            verb = "are" if " and " in missing else "is"
            raise WorldError(f"virtual world: the renderer needs {missing}, which {verb} not installed "
                             "(pip install 'unlight[solve]')")
        if material is not None and not (isinstance(material, dict) and isinstance(material.get("type"), str)):
            raise WorldError(f"virtual world: material must be a scene.json bsdf object, got {material!r}")
        self.material = None if material in (None, {"type": "diffuse"}) else dict(material)
        self._pattern_reason = "asked for" if renderer == "pattern" else (missing or None)
        self._pattern_said = False

        self.quality = quality if isinstance(quality, str) else "custom"
        self.settings = quality_settings(quality)
        if rig is None:
            from rigs.model import load_rig, preset_path

            rig = load_rig(preset_path("virtual"))
        self.rig = rig
        self.seed = int(seed)
        if schedule is None:
            if not isinstance(views, int) or views < 1:
                raise WorldError(f"virtual world: views must be a positive integer, got {views!r}")
            schedule = [(v, name) for name in lightings for v in range(views)]
        shots = []
        for i, item in enumerate(schedule):
            try:
                v, name = item
            except (TypeError, ValueError):
                raise WorldError(f"virtual world: schedule[{i}]: expected (view, lighting), got {item!r}") from None
            if name not in PRESETS:
                raise WorldError(f"virtual world: schedule[{i}]: unknown lighting {name!r} "
                                 f"(known: {', '.join(PRESETS)})")
            if not isinstance(v, int) or v < 0:
                raise WorldError(f"virtual world: schedule[{i}]: view must be an integer >= 0, got {v!r}")
            shots.append(Shot(i, v, name))
        if not shots:
            raise WorldError("virtual world: the schedule is empty")
        self.shots: tuple[Shot, ...] = tuple(shots)
        self.cache = RadianceCache(cache_dir)
        self._lock = threading.RLock()
        self._shot = 0
        self._nd = {r: 1.0 for r in ROLES}
        self._frame_counter: dict[tuple[str, int], int] = {}
        self._mesh = None
        self._mesh_path: Path | None = None
        self._albedo: np.ndarray | None = None
        self._albedo_path: Path | None = None
        self._lightings: dict = {}
        self._signals: dict = {}
        self._sensors: dict = {}
        self.renders = {"structure": 0, "probe": 0}  # renders actually made (cache misses)

    # ------------------------------------------------------------------ schedule / state
    @property
    def n_shots(self) -> int:
        return len(self.shots)

    def _shot_obj(self, shot: int | None) -> Shot:
        i = self._shot if shot is None else shot
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < len(self.shots):
            raise WorldError(f"virtual world: shot {i!r} out of range (0..{len(self.shots) - 1})")
        return self.shots[int(i)]

    def set_shot(self, shot: int) -> None:
        """Make ``shot`` the current one (what the frame sources photograph next)."""
        with self._lock:
            self._shot = self._shot_obj(shot).index

    @property
    def current_shot(self) -> int:
        return self._shot

    def set_nd(self, role: str, transmittance: float) -> None:
        """The ND filter now on ``role``'s lens (transmittance in (0, 1]; 1 = none)."""
        t = float(transmittance)
        if not 0 < t <= 1:
            raise WorldError(f"virtual world: ND transmittance must be in (0, 1], got {transmittance!r}")
        with self._lock:
            self._nd[_role(role)] = t

    def nd(self, role: str) -> float:
        return self._nd[_role(role)]

    # ------------------------------------------------------------------ ground truth
    @property
    def mesh(self):
        if self._mesh is None:
            from sim.building import build_temple

            self._mesh = build_temple(self.settings.detail, seed=0)
        return self._mesh

    @property
    def mesh_path(self) -> Path:
        """The temple PLY (written once into the cache directory)."""
        with self._lock:
            if self._mesh_path is None:
                from sim.building import labels_path, write_ply

                p = self.cache.dir / f"temple-{self.settings.detail}-{_code_tag('building')}.ply"
                if not (p.is_file() and labels_path(p).is_file()):
                    write_ply(self.mesh, p)
                self._mesh_path = p
            return self._mesh_path

    @property
    def albedo(self) -> np.ndarray:
        """The ground-truth albedo texture (T, T, 3) float32 (cached as EXR)."""
        with self._lock:
            if self._albedo is None:
                from calibrate.exr import read_exr, write_exr
                from sim.texture import albedo_texture

                px = self.settings.texture_px
                tag = _code_tag("building", "texture")
                p = self.cache.dir / f"albedo-{self.settings.detail}-{px}-s{self.seed}-{tag}.exr"
                if p.is_file():
                    self._albedo, _ = read_exr(p, extra_channels=False)
                else:
                    self._albedo = albedo_texture(self.mesh, px, seed=self.seed)
                    write_exr(p, self._albedo, attributes={"unlight_albedo": "sim.texture ground truth"})
                self._albedo_path = p
            return self._albedo

    @property
    def albedo_path(self) -> Path:
        _ = self.albedo
        return self._albedo_path

    def lighting(self, shot: int | None = None):
        """The :class:`sim.sky.Lighting` of a shot (env sun-removed, Sun or None, meta)."""
        return self.lighting_named(self._shot_obj(shot).lighting)

    def lighting_named(self, name: str):
        with self._lock:
            if name not in self._lightings:
                from sim.sky import lighting

                w, h = self.settings.env_size
                self._lightings[name] = lighting(name, width=w, height=h, site=self._site())
            return self._lightings[name]

    def _site(self) -> dict | None:
        s = getattr(self.rig, "site", None)
        if s is None:
            return None
        out = {}
        for k in ("latitude_deg", "longitude_deg", "elevation_m", "utc_offset_h"):
            v = getattr(s, k, None)
            if v is not None:
                out[k] = float(v)
        return out

    def write_ground_truth(self, directory: str | os.PathLike) -> dict:
        """Copy the ground truth into ``directory``: mesh.ply, albedo.exr, and for each
        lighting ``lighting/<name>/env.exr`` (+ ``sun.json``); returns the paths."""
        import shutil

        from calibrate.exr import write_exr
        from sim.building import labels_path

        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(self.mesh_path, out / "mesh.ply")
        shutil.copyfile(labels_path(self.mesh_path), labels_path(out / "mesh.ply"))
        write_exr(out / "albedo.exr", self.albedo)
        paths = {"mesh": out / "mesh.ply", "albedo": out / "albedo.exr", "lighting": {}}
        if self.material is not None:
            from rigs.atomic import atomic_write_json

            atomic_write_json(out / "material.json", self.material)
            paths["material"] = out / "material.json"
        for name in dict.fromkeys(s.lighting for s in self.shots):
            paths["lighting"][name] = self.lighting_named(name).save(out / "lighting" / name)
        return paths

    # ------------------------------------------------------------------ cameras
    def camera(self, role: str, shot: int | None = None) -> Camera:
        """The camera (intrinsics + pose) of ``role`` at ``shot`` (current shot by default)."""
        s = self._shot_obj(shot)
        if _role(role) == "structure":
            w, h = self.settings.structure_size
            return structure_camera(s.view, w, h)
        from sim.probe import default_probe_camera

        w, h = self.settings.probe_size
        return default_probe_camera(w, h, position=PROBE_POSITION)

    def sensor(self, role: str):
        """The role's :class:`sim.sensor.SensorModel`, sized to its camera."""
        from sim.sensor import probe_sensor, structure_sensor

        with self._lock:
            if role not in self._sensors:
                w, h = (self.settings.structure_size if _role(role) == "structure"
                        else self.settings.probe_size)
                self._sensors[role] = (structure_sensor if role == "structure" else probe_sensor)(w, h)
            return self._sensors[role]

    def _rig_camera(self, role: str):
        cams = self.rig.cameras_with_role(role)
        return cams[0] if cams else None

    # ------------------------------------------------------------------ radiance
    @property
    def radiance_source(self) -> str:
        """What :meth:`radiance` returns: ``"rendered"`` (Mitsuba) or ``"test pattern"``."""
        return "rendered" if self._pattern_reason is None else "test pattern"

    def radiance(self, role: str, shot: int | None = None) -> np.ndarray:
        """Scene radiance (H, W, 3) float32 seen by ``role`` at ``shot`` (rendered once,
        cached on disk; the test pattern of :mod:`sim.pattern` where the renderer is
        missing, see :attr:`radiance_source`)."""
        s = self._shot_obj(shot)
        role = _role(role)
        L = self.lighting(s.index)
        cam = self.camera(role, s.index)
        st = self.settings
        with self._lock:
            if self._pattern_reason is not None:
                return self._pattern(cam, L)
            if role == "structure":
                from sim.render import render_structure

                before = self.cache.misses
                sensor = self.sensor(role)  # its optics (OLPF): render S× finer, the same samples per photo pixel
                S = sensor.render_supersample
                img = render_structure(self.mesh_path, self.albedo, cam.scaled(S) if S > 1 else cam, L.env, L.sun,
                                       spp=max(1, st.spp // (S * S)), max_depth=st.max_depth,
                                       seed=self._render_seed(s.view), cache=self.cache, material=self.material)
                self.renders["structure"] += self.cache.misses - before
                return sensor.form_image(img)
            return self._probe_radiance(cam, L)

    def _pattern(self, cam: Camera, L) -> np.ndarray:
        from sim.pattern import pattern_radiance

        if self._pattern_reason != "asked for" and not self._pattern_said:
            # a designed fallback: said once, and recorded (radiance_source, the shot records)
            verb = "are" if " and " in self._pattern_reason else "is"
            print(f"unlight: warning: {self._pattern_reason} {verb} not installed: the virtual cameras "
                  "photograph a procedural test pattern (sky over a checkered ground), not the "
                  "rendered temple (pip install 'unlight[solve]' for the rendered world)",
                  file=sys.stderr, flush=True)
            self._pattern_said = True
        return pattern_radiance(cam, L)

    def _render_seed(self, k: int) -> int:
        # solve.scene.render seeds pass p with seed·1000003 + p, which must fit 32 bits
        return (self.seed * 131 + k) % 4093

    def _probe_radiance(self, cam: Camera, L) -> np.ndarray:
        from sim.probe import render_probe
        from sim.render import RENDER_VERSION
        from solve.variant import use_variant

        st = self.settings
        board = self.rig.probe
        if board is None:
            raise WorldError(f"{self.rig.source}: the rig has no [probe] board to photograph")
        key = self.cache.key("probe", RENDER_VERSION, use_variant(), L.env, L.sun.to_dict() if L.sun else None,
                             cam.to_dict(), repr(board), st.probe_spp, st.probe_sphere_spp,
                             st.max_depth, self.seed, *(("sun disk on the board",) if L.sun else ()))
        img = self.cache.get(key)
        if img is None:
            img = render_probe(L.env, L.sun, camera=cam, board=board, spp=st.probe_spp,
                               sphere_spp=st.probe_sphere_spp, seed=self._render_seed(0),
                               max_depth=max(st.max_depth, 8))
            self.cache.put(key, img, {"kind": "probe", "lighting": L.name, "spp": st.probe_spp,
                                      "sphere_spp": st.probe_sphere_spp})
            self.renders["probe"] += 1
        return img

    def _signal(self, role: str, shot: int) -> np.ndarray:
        """The sensor's CFA signal of a shot's radiance (kept in memory for its frames)."""
        k = (role, shot)
        with self._lock:
            if k not in self._signals:
                sig = self.sensor(role).camera_signal(self.radiance(role, shot))
                # keep only the latest few shots per role in memory
                for old in [x for x in self._signals if x[0] == role][:-2]:
                    del self._signals[old]
                self._signals[k] = sig
            return self._signals[k]

    # ------------------------------------------------------------------ exposure
    def frame_time(self, shot: int | None = None, frame: int = 0) -> _dt.datetime:
        """DateTimeOriginal of a frame: the shot's local time (+ 1 s per frame)."""
        s = self._shot_obj(shot)
        L = self.lighting(s.index)
        when = L.meta.get("when") or OVERCAST_TIME
        t = _dt.datetime.fromisoformat(when).replace(tzinfo=None)
        return t + _dt.timedelta(minutes=2 * s.view, seconds=frame)

    def expose(self, role: str, settings: dict, *, shot: int | None = None,
               nd_transmittance: float | None = None, frame: int | None = None,
               radiance: np.ndarray | None = None) -> bytes:
        """One DNG frame of ``role`` at ``shot`` with ``settings`` (exposure_s, f_number, iso;
        optionally nd_transmittance). ``frame`` picks the noise stream (default: the next
        frame of that role and shot); ``radiance`` exposes a given (H, W, 3) image instead
        of the shot's render (e.g. a stored ground truth)."""
        role = _role(role)
        try:
            t = Fraction(settings["exposure_s"])
            n = float(settings["f_number"])
            iso = float(settings["iso"])
        except (KeyError, TypeError, ValueError) as exc:
            raise WorldError(f"virtual world: exposure settings need exposure_s, f_number and iso "
                             f"({exc})") from None
        with self._lock:
            s = self._shot_obj(shot)
            nd = float(settings.get("nd_transmittance", self._nd[role])
                       if nd_transmittance is None else nd_transmittance)
            if frame is None:
                frame = self._frame_counter.get((role, s.index), 0)
                self._frame_counter[(role, s.index)] = frame + 1
            spec = self._rig_camera(role)
            cam_seed = int(spec.virtual.seed) if spec is not None and spec.virtual is not None else 0
            gain = float(spec.gain) if spec is not None else 1.0
            rng = np.random.default_rng(np.random.SeedSequence(
                [self.seed, ROLES.index(role), cam_seed, s.index, int(frame)]))
            sig = (self._signal(role, s.index) if radiance is None
                   else self.sensor(role).camera_signal(radiance))
            return self.sensor(role).capture(sig, exposure_s=t, f_number=n, iso=iso,
                                             nd_transmittance=nd, gain=gain, rng=rng,
                                             datetime=self.frame_time(s.index, int(frame)))

    def frame_source(self, role: str) -> Callable[[dict], tuple[bytes, str]]:
        """The callable a virtual camera of ``role`` takes a picture with:
        ``source(settings) -> (dng_bytes, "dng")`` for the current shot and ND."""
        role = _role(role)

        def source(settings: dict) -> tuple[bytes, str]:
            return self.expose(role, settings), "dng"

        return source

    def bracket(self, role: str, plan=None, *, shot: int | None = None,
                radiance: np.ndarray | None = None) -> list[tuple[dict, bytes]]:
        """Expose a whole bracket (a :class:`rigs.model.BracketPlan`, default: the rig's
        first plan for that role): [(settings, dng_bytes)] in plan order."""
        role = _role(role)
        if plan is None:
            spec = self._rig_camera(role)
            if spec is None:
                raise WorldError(f"virtual world: the rig has no {role} camera")
            s = self._shot_obj(shot)
            sunny = self.lighting(s.index).sun is not None
            names = self.rig.plan_names
            name = ("sunny" if sunny else "cloudy") if {"sunny", "cloudy"} <= set(names) else None
            plan = self.rig.plan(name)[spec.id]
        out = []
        for i, t in enumerate(plan.exposures_s):
            st = {"exposure_s": t, "f_number": plan.f_number, "iso": plan.iso,
                  "nd_transmittance": plan.nd_transmittance(i)}
            out.append((st, self.expose(role, st, shot=shot, frame=i, radiance=radiance)))
        return out
