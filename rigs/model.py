"""The rig model: cameras, shutter box, probe board and bracket plans, loaded from TOML.

A rig file (docs/conventions.md, "Rig file") describes the hardware a field team carries.
Loading validates every key and value (:mod:`rigs.validate`); a bad rig raises
:class:`rigs.errors.RigError` whose one-line message names the file, the key and the
reason, for example::

    rigs/parthenon.toml: camera[2].trigger: expected 'ptp' or 'shutterbox:<n>', got 'usb'

A session records the rig as :meth:`Rig.to_dict` (exposures as strings); :meth:`Rig.from_dict`
reads that snapshot back, through the same validator.

Public objects
--------------
- :func:`load_rig` (file), :func:`parse_rig` (already-parsed TOML dict), :func:`preset_path`,
  :func:`missing_intrinsics`
- :class:`Rig` (:meth:`Rig.to_dict`, :meth:`Rig.from_dict`), :class:`CameraSpec`,
  :class:`VirtualSpec`, :class:`ShutterBoxSpec`, :class:`ProbeBoard`, :class:`Sphere`,
  :class:`Fresnel`, :class:`BracketPlan`, :class:`Site`

Conventions
-----------
- ``nd`` in a bracket is the optical density of the neutral-density filter in front of the
  lens (ND 3.0 passes 10⁻³); :attr:`BracketPlan.nd_transmittance` gives T_nd per frame.
- Several ``[[bracket]]`` tables may share a ``name``: together they form one *plan*, each
  naming the ``camera`` it is for (one without ``camera`` applies to every camera that has no
  bracket of its own in that plan). :meth:`Rig.plan` returns the per-camera brackets.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from fractions import Fraction
from pathlib import Path
from typing import Any

from rigs.camera import CameraError, load_camera
from rigs.errors import RigError
from rigs.jsonio import to_jsonable
from rigs.validate import TRIGGER, read_rig_toml, validate_rig


@dataclass(frozen=True)
class Site:
    """Where the rig stands (for the solar ephemeris cross-check)."""

    latitude_deg: float
    longitude_deg: float
    elevation_m: float = 0.0
    utc_offset_h: float = 0.0


@dataclass(frozen=True)
class VirtualSpec:
    """How ``--simulate`` (or ``connection = "virtual"``) stands in for a camera."""

    vendor: str = "generic"
    transport: str = "memory"
    seed: int = 0


@dataclass(frozen=True)
class CameraSpec:
    """One camera of the rig."""

    id: str
    role: str
    connection: str
    trigger: str = "ptp"
    gain: float = 1.0
    usb_vendor: int | None = None
    usb_product: int | None = None
    usb_serial: str | None = None
    host: str | None = None
    port: int = 15740
    intrinsics: str | None = None
    delete_after_download: bool = False
    virtual: VirtualSpec = field(default_factory=VirtualSpec)

    @property
    def shutterbox_channel(self) -> int | None:
        """The shutter-box channel (0-based as written) or None for PTP triggering."""
        m = TRIGGER.match(self.trigger)
        return int(m.group(2)) if m and m.group(2) is not None else None

    @property
    def url(self) -> str:
        """The camera's address as a URL: ``ptpip://host:port``, ``usb://vvvv:pppp[/serial]``
        or ``virtual://id``."""
        if self.connection == "ptp-ip":
            return f"ptpip://{self.host}:{self.port}"
        if self.connection == "ptp-usb":
            base = f"usb://{self.usb_vendor:04x}:{self.usb_product:04x}"
            return base + (f"/{self.usb_serial}" if self.usb_serial else "")
        return f"virtual://{self.id}"


@dataclass(frozen=True)
class ShutterBoxSpec:
    """The serial shutter box: its port (or ``"virtual"``), baud rate and channel count."""

    port: str
    baud: int = 115200
    channels: int = 4


@dataclass(frozen=True)
class Fresnel:
    """Complex index of refraction per channel (n + i·k) for a Fresnel mirror."""

    n: tuple[float, float, float]
    k: tuple[float, float, float]


@dataclass(frozen=True)
class Sphere:
    """One calibration sphere of the probe board (listed left to right as the camera sees)."""

    kind: str
    diameter_mm: float
    reflectance: tuple[float, float, float] | None = None
    albedo: tuple[float, float, float] | None = None
    fresnel: Fresnel | None = None
    center_px: tuple[float, float] | None = None
    radius_px: float | None = None

    @property
    def radius_m(self) -> float:
        """Radius in metres."""
        return self.diameter_mm / 2000.0


@dataclass(frozen=True)
class ProbeBoard:
    """The probe board: the camera that photographs it and its spheres, left to right."""

    camera: str
    spheres: tuple[Sphere, ...]

    def sphere(self, kind: str) -> Sphere:
        """The first sphere of ``kind`` ('mirror', 'black' or 'diffuse')."""
        for s in self.spheres:
            if s.kind == kind:
                return s
        raise RigError(f"probe board has no {kind!r} sphere")


@dataclass(frozen=True)
class BracketPlan:
    """One bracket: exposures (exact fractions of a second), aperture, ISO, ND per frame."""

    name: str
    exposures_s: tuple[Fraction, ...]
    f_number: float
    iso: int
    nd: tuple[float, ...]
    camera: str | None = None

    @property
    def frames(self) -> int:
        """Number of frames in the bracket."""
        return len(self.exposures_s)

    def nd_transmittance(self, frame: int) -> float:
        """T_nd of frame ``frame``: 10^−nd."""
        return float(10.0 ** (-self.nd[frame]))


@dataclass(frozen=True)
class Rig:
    """A validated rig: its cameras, bracket plans, probe board, shutter box and site.

    ``source`` is the rig file it was read from (relative ``intrinsics`` paths are relative
    to that file's folder).
    """

    name: str
    cameras: tuple[CameraSpec, ...]
    brackets: tuple[BracketPlan, ...]
    probe: ProbeBoard | None = None
    shutterbox: ShutterBoxSpec | None = None
    site: Site | None = None
    description: str = ""
    source: str = "<rig>"

    def camera(self, camera_id: str) -> CameraSpec:
        for c in self.cameras:
            if c.id == camera_id:
                return c
        raise RigError(f"{self.source}: no camera with id {camera_id!r}")

    def cameras_with_role(self, role: str) -> tuple[CameraSpec, ...]:
        return tuple(c for c in self.cameras if c.role == role)

    @property
    def plan_names(self) -> tuple[str, ...]:
        seen: dict[str, None] = {}
        for b in self.brackets:
            seen.setdefault(b.name, None)
        return tuple(seen)

    def plan(self, name: str | None = None) -> dict[str, BracketPlan]:
        """Per-camera brackets of plan ``name`` (the first plan when None)."""
        if not self.plan_names:
            raise RigError(f"{self.source}: the rig has no [[bracket]] plan")
        name = name or self.plan_names[0]
        if name not in self.plan_names:
            raise RigError(
                f"{self.source}: no bracket plan {name!r} (plans: {', '.join(self.plan_names)})"
            )
        own = {b.camera: b for b in self.brackets if b.name == name and b.camera}
        common = next((b for b in self.brackets if b.name == name and not b.camera), None)
        out: dict[str, BracketPlan] = {}
        for cam in self.cameras:
            b = own.get(cam.id, common)
            if b is not None:
                out[cam.id] = b
        return out

    def to_dict(self) -> dict[str, Any]:
        """A JSON-friendly snapshot (exposures as strings), recorded in session.json."""
        return {
            "name": self.name,
            "description": self.description,
            "source": self.source,
            "cameras": to_jsonable(self.cameras),
            "brackets": to_jsonable(self.brackets),
            "probe": to_jsonable(self.probe),
            "shutterbox": to_jsonable(self.shutterbox),
            "site": to_jsonable(self.site),
        }

    @classmethod
    def from_dict(cls, d: Any, *, where: str | None = None) -> Rig:
        """The rig of a :meth:`to_dict` snapshot, checked as a rig file is.

        Parameters
        ----------
        d : dict
            A snapshot, e.g. ``session.json``'s ``"rig"`` (after a JSON round trip).
        where : str, optional
            Names the snapshot in messages (default: its ``source`` plus " (snapshot)").

        Returns
        -------
        Rig
            Equal to the rig that wrote the snapshot; ``source`` is the snapshot's.

        Raises
        ------
        RigError
            A snapshot that is not an object, or any key or value a rig file may not have.
        """
        if not isinstance(d, dict):
            raise RigError(f"{where or '<rig snapshot>'}: expected a rig object, got {type(d).__name__}")
        source = d["source"] if isinstance(d.get("source"), str) else "<rig>"
        doc = _snapshot_to_toml(d)
        return replace(parse_rig(doc, source=where or f"{source} (snapshot)"), source=source)


def _drop_none(x: Any) -> Any:
    """TOML has no null: the snapshot's ``None`` fields are the rig file's absent keys."""
    if isinstance(x, dict):
        return {k: _drop_none(v) for k, v in x.items() if v is not None}
    if isinstance(x, (list, tuple)):
        return [_drop_none(v) for v in x]
    return x


def _snapshot_to_toml(d: dict[str, Any]) -> dict[str, Any]:
    doc: dict[str, Any] = _drop_none({k: v for k, v in d.items() if k != "source"})
    for snap_key, toml_key in (("cameras", "camera"), ("brackets", "bracket")):
        if snap_key in doc:
            doc[toml_key] = doc.pop(snap_key)
    if not doc.get("bracket"):
        doc.pop("bracket", None)
    return doc


def parse_rig(doc: dict[str, Any], *, source: str = "<rig>", base_dir: Path | None = None) -> Rig:
    """Validate an already-parsed rig document (see :func:`load_rig`).

    ``base_dir`` is accepted and ignored: relative paths (``intrinsics``) are kept as
    written, and their users resolve them against the rig file's folder.
    """
    v = validate_rig(doc, source=source)
    cameras = tuple(CameraSpec(**{**cam, "virtual": VirtualSpec(**cam.get("virtual", {}))})
                    for cam in v["cameras"])
    probe = None
    if v["probe"] is not None:
        spheres = tuple(Sphere(**{**s, "fresnel": Fresnel(**s["fresnel"]) if "fresnel" in s else None})
                        for s in v["probe"]["spheres"])
        probe = ProbeBoard(camera=v["probe"]["camera"], spheres=spheres)
    return Rig(name=v["name"], description=v["description"], cameras=cameras,
               brackets=tuple(BracketPlan(**b) for b in v["brackets"]), probe=probe,
               shutterbox=ShutterBoxSpec(**v["shutterbox"]) if v["shutterbox"] else None,
               site=Site(**v["site"]) if v["site"] else None, source=source)


def load_rig(path: str | os.PathLike[str]) -> Rig:
    """Load and validate a rig file.

    Parameters
    ----------
    path : path-like
        A TOML rig file (docs/conventions.md, "Rig file").

    Returns
    -------
    Rig

    Raises
    ------
    RigError
        On a missing or unreadable file, bad TOML, or any invalid key or value; the message
        names the file, the key and the reason. A camera's ``intrinsics`` file (relative to
        the rig file's folder) must be a valid camera JSON (:func:`rigs.camera.load_camera`:
        a regular file below the JSON size cap) when it exists; one not written yet (the
        field team measures intrinsics later) is accepted here and refused by its users.
    """
    rig = parse_rig(read_rig_toml(path), source=os.fspath(path))
    for i, cam in enumerate(rig.cameras):
        if cam.intrinsics:
            p = Path(cam.intrinsics)
            if not p.is_absolute():
                p = Path(path).parent / p
            if not os.path.lexists(p):
                continue
            try:
                load_camera(p)
            except CameraError as exc:
                raise RigError(f"{rig.source}: camera[{i}].intrinsics: {exc}") from None
    return rig


def missing_intrinsics(rig: Rig) -> list[tuple[str, Path]]:
    """(camera id, path) of each camera whose ``intrinsics`` file does not exist (yet)."""
    out = []
    for cam in rig.cameras:
        if cam.intrinsics:
            p = Path(cam.intrinsics)
            if not p.is_absolute() and not rig.source.startswith("<"):
                p = Path(rig.source).parent / p
            if not os.path.lexists(p):
                out.append((cam.id, p))
    return out


def preset_path(name: str) -> Path:
    """The path of a preset rig shipped in ``rigs/`` (``parthenon`` or ``virtual``)."""
    return Path(__file__).with_name(f"{name}.toml")
