"""The rig-file validator: a TOML document in, checked keyword arguments out.

A rig file (docs/conventions.md, "Rig file") describes the hardware a field team carries.
:func:`read_rig_toml` reads it and :func:`validate_rig` checks every key and value; a bad
rig raises :class:`rigs.errors.RigError` whose one-line message names the file, the key and
the reason, for example::

    rigs/parthenon.toml: camera[2].trigger: expected 'ptp' or 'shutterbox:<n>', got 'usb'

The validator knows nothing of the rig's classes: it returns plain dicts (defaults filled,
exposures parsed to exact :class:`~fractions.Fraction`, triples as tuples), the keyword
arguments :mod:`rigs.model` builds its dataclasses from. :func:`rigs.model.load_rig` and
:func:`rigs.model.parse_rig` are the entry points most code wants.

Public objects
--------------
- :func:`read_rig_toml` (file → TOML document), :func:`validate_rig` (document → dict)
- :data:`ROLES`, :data:`CONNECTIONS`, :data:`SPHERE_KINDS`, :data:`VIRTUAL_VENDORS`,
  :data:`VIRTUAL_TRANSPORTS`, :data:`TRIGGER`
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from fractions import Fraction
from typing import Any

from rigs.errors import RigError
from rigs.exposure import parse_exposure
from rigs.files import MAX_RIG_BYTES, read_input_bytes

ROLES = ("structure", "probe")
CONNECTIONS = ("ptp-usb", "ptp-ip", "virtual")
SPHERE_KINDS = ("mirror", "black", "diffuse")
VIRTUAL_VENDORS = ("generic", "canon", "nikon")
VIRTUAL_TRANSPORTS = ("memory", "usb", "ptpip")
#: a camera's ``trigger``: ``ptp`` or ``shutterbox:<channel>`` (group 2: the channel)
TRIGGER = re.compile(r"^(ptp|shutterbox:(\d+))$")
#: the exposure times a bracket may ask for (a camera's shortest is 1/32000 s; bulb up to an hour)
MIN_EXPOSURE_S = Fraction(1, 1_000_000)
MAX_EXPOSURE_S = Fraction(3600)
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")

_TOP_KEYS = {"name", "description", "camera", "shutterbox", "probe", "bracket", "site"}
_CAMERA_KEYS = {"id", "role", "connection", "trigger", "gain", "usb_vendor", "usb_product",
                "usb_serial", "host", "port", "intrinsics", "delete_after_download", "virtual"}
_SPHERE_KEYS = {"kind", "diameter_mm", "reflectance", "albedo", "fresnel", "center_px", "radius_px"}
_BRACKET_KEYS = {"name", "camera", "exposures_s", "f_number", "iso", "nd"}
_SITE_KEYS = {"latitude_deg", "longitude_deg", "elevation_m", "utc_offset_h"}

RGB = tuple[float, float, float]


def read_rig_toml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a rig file as a TOML document (not yet validated).

    Raises
    ------
    RigError
        A missing or unreadable file, not a regular file (``/dev/zero``, a FIFO), larger than
        :data:`rigs.files.MAX_RIG_BYTES`, not UTF-8, bad TOML or TOML nested too deeply (the
        message names the file).
    """
    source = os.fspath(path)
    data = read_input_bytes(path, error=RigError, what="rig file", max_bytes=MAX_RIG_BYTES)
    try:
        doc: dict[str, Any] = tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise RigError(f"{source}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise RigError(f"{source}: invalid TOML: {exc}") from None
    except RecursionError:
        raise RigError(f"{source}: invalid TOML: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer longer than Python's digit limit
        raise RigError(f"{source}: invalid TOML: {exc}") from None
    return doc


class _Ctx:
    """Where the document came from, and the checks; each raises RigError with a reason."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, reason: str) -> RigError:
        return RigError(f"{self.source}: {key}: {reason}")

    def table(self, value: Any, key: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(key, f"expected a table, got {_tname(value)}")
        return value

    def keys(self, table: dict[str, Any], key: str, allowed: set[str], required: set[str]) -> None:
        for k in table:
            if k not in allowed:
                raise self.fail(
                    f"{key}.{k}" if key else k,
                    f"unknown key (expected one of: {', '.join(sorted(allowed))})",
                )
        for k in sorted(required):
            if k not in table:
                raise self.fail(f"{key}.{k}" if key else k, "missing required key")

    def string(self, value: Any, key: str) -> str:
        if not isinstance(value, str):
            raise self.fail(key, f"expected a string, got {_tname(value)}")
        return value

    def number(self, value: Any, key: str, *, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(key, f"expected a number, got {_tname(value)}")
        try:
            v = float(value)
        except OverflowError:  # an integer beyond float range
            v = math.inf
        if not math.isfinite(v):
            raise self.fail(key, f"expected a finite number, got {value!r}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.fail(key, f"must be {'>' if lo_open else '>='} {lo:g}, got {value!r}")
        if hi is not None and v > hi:
            raise self.fail(key, f"must be <= {hi:g}, got {value!r}")
        return v

    def integer(self, value: Any, key: str, *, lo: int | None = None, hi: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, f"expected an integer, got {_tname(value)}")
        if lo is not None and value < lo:
            raise self.fail(key, f"must be >= {lo}, got {value}")
        if hi is not None and value > hi:
            raise self.fail(key, f"must be <= {hi}, got {value}")
        return value

    def boolean(self, value: Any, key: str) -> bool:
        if not isinstance(value, bool):
            raise self.fail(key, f"expected true or false, got {_tname(value)}")
        return value

    def choice(self, value: Any, key: str, choices: tuple[str, ...]) -> str:
        s = self.string(value, key)
        if s not in choices:
            raise self.fail(key, f"expected one of {', '.join(repr(c) for c in choices)}, got {s!r}")
        return s

    def rgb(self, value: Any, key: str, *, lo: float = 0.0, hi: float = 1.0) -> RGB:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            value = [value] * 3
        if not isinstance(value, list) or len(value) != 3:
            raise self.fail(key, f"expected [r, g, b], got {value!r}")
        out = []
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not _finite(v):
                raise self.fail(f"{key}[{i}]", f"expected a number, got {v!r}")
            if v < lo:
                raise self.fail(key, f"must be >= {lo:g} in every channel, got {value!r}")
            if v > hi:
                raise self.fail(key, f"must be <= {hi:g} in every channel, got {value!r}")
            out.append(float(v))
        return (out[0], out[1], out[2])

    def usb_id(self, value: Any, key: str) -> int:
        if isinstance(value, int) and not isinstance(value, bool):
            v = value
        elif isinstance(value, str):
            try:
                v = int(value, 16)
            except ValueError:
                raise self.fail(key, f"expected a hex USB id like '04a9', got {value!r}") from None
        else:
            raise self.fail(key, f"expected a hex USB id like '04a9', got {_tname(value)}")
        if not 0 <= v <= 0xFFFF:
            raise self.fail(key, f"USB ids are 16-bit, got {value!r}")
        return v


def _finite(v: float) -> bool:
    try:
        return math.isfinite(v)
    except OverflowError:  # an integer beyond float range
        return False


def _tname(v: Any) -> str:
    names = {str: "a string", int: "an integer", float: "a number", bool: "a boolean",
             list: "an array", dict: "a table"}
    return names.get(type(v), type(v).__name__)


def _channel(trigger: str) -> int | None:
    m = TRIGGER.match(trigger)
    return int(m.group(2)) if m and m.group(2) is not None else None


def validate_rig(doc: dict[str, Any], *, source: str = "<rig>") -> dict[str, Any]:
    """Check a parsed rig document and return its normalised form.

    Parameters
    ----------
    doc : dict
        The TOML document (``tomllib.loads`` of a rig file).
    source : str
        Where it came from, the prefix of every message.

    Returns
    -------
    dict
        ``name``, ``description``, ``source``; ``cameras`` and ``brackets`` (lists of dicts);
        ``probe`` (``camera`` and ``spheres``), ``shutterbox``, ``site`` (dicts or None): the
        keyword arguments of the :mod:`rigs.model` dataclasses, defaults filled in.

    Raises
    ------
    RigError
        The first unknown key, missing key or bad value, as ``source: key: reason``.
    """
    c = _Ctx(source)
    c.table(doc, "rig")
    c.keys(doc, "", _TOP_KEYS, {"name", "camera"})
    name = c.string(doc["name"], "name")
    if not name.strip():
        raise c.fail("name", "must not be empty")
    description = c.string(doc.get("description", ""), "description")

    cams_raw = doc["camera"]
    if not isinstance(cams_raw, list) or not cams_raw:
        raise c.fail("camera", "expected at least one [[camera]] table")
    ids: set[str] = set()
    cameras = [_camera(c, c.table(raw, f"camera[{i}]"), f"camera[{i}]", ids)
               for i, raw in enumerate(cams_raw)]
    roles = {cam["id"]: cam["role"] for cam in cameras}

    shutterbox: dict[str, Any] | None = None
    if "shutterbox" in doc:
        t = c.table(doc["shutterbox"], "shutterbox")
        c.keys(t, "shutterbox", {"port", "baud", "channels"}, {"port"})
        shutterbox = {
            "port": c.string(t["port"], "shutterbox.port"),
            "baud": c.integer(t.get("baud", 115200), "shutterbox.baud", lo=300, hi=4_000_000),
            "channels": c.integer(t.get("channels", 4), "shutterbox.channels", lo=1, hi=16),
        }
    chans: list[int] = []
    for i, cam in enumerate(cameras):
        ch = _channel(cam["trigger"])
        if ch is None:
            continue
        if shutterbox is None:
            raise c.fail(f"camera[{i}].trigger", f"{cam['trigger']!r} needs a [shutterbox] table")
        if ch >= shutterbox["channels"]:
            raise c.fail(
                f"camera[{i}].trigger",
                f"channel {ch} is out of range (the box has channels 0..{shutterbox['channels'] - 1})",
            )
        chans.append(ch)
    if len(chans) != len(set(chans)):
        dup = next(ch for ch in chans if chans.count(ch) > 1)
        raise c.fail("camera", f"two cameras share shutterbox channel {dup}")

    probe = None
    if "probe" in doc:
        probe = _probe(c, c.table(doc["probe"], "probe"), ids)
        if roles[probe["camera"]] != "probe":
            raise c.fail("probe.camera", f"camera {probe['camera']!r} does not have role 'probe'")

    brackets: list[dict[str, Any]] = []
    if "bracket" in doc:
        if not isinstance(doc["bracket"], list):
            raise c.fail("bracket", "expected [[bracket]] tables")
        seen: set[tuple[str, str | None]] = set()
        for i, raw in enumerate(doc["bracket"]):
            b = _bracket(c, c.table(raw, f"bracket[{i}]"), f"bracket[{i}]", ids)
            if (b["name"], b["camera"]) in seen:
                who = f"camera {b['camera']!r}" if b["camera"] else "all cameras"
                raise c.fail(f"bracket[{i}]", f"plan {b['name']!r} already has a bracket for {who}")
            seen.add((b["name"], b["camera"]))
            brackets.append(b)

    site = None
    if "site" in doc:
        t = c.table(doc["site"], "site")
        c.keys(t, "site", _SITE_KEYS, {"latitude_deg", "longitude_deg"})
        site = {
            "latitude_deg": c.number(t["latitude_deg"], "site.latitude_deg", lo=-90, hi=90),
            "longitude_deg": c.number(t["longitude_deg"], "site.longitude_deg", lo=-180, hi=180),
            "elevation_m": c.number(t.get("elevation_m", 0.0), "site.elevation_m", lo=-500, hi=9000),
            "utc_offset_h": c.number(t.get("utc_offset_h", 0.0), "site.utc_offset_h", lo=-14, hi=14),
        }

    return {"name": name, "description": description, "source": source, "cameras": cameras,
            "brackets": brackets, "probe": probe, "shutterbox": shutterbox, "site": site}


def _camera(c: _Ctx, t: dict[str, Any], key: str, ids: set[str]) -> dict[str, Any]:
    c.keys(t, key, _CAMERA_KEYS, {"id", "role", "connection"})
    cid = c.string(t["id"], f"{key}.id")
    if not _ID.match(cid):
        raise c.fail(f"{key}.id", f"expected letters, digits, '-' or '_' (at most 64), got {cid!r}")
    if cid in ids:
        raise c.fail(f"{key}.id", f"two cameras have the id {cid!r}")
    ids.add(cid)
    role = c.choice(t["role"], f"{key}.role", ROLES)
    conn = c.choice(t["connection"], f"{key}.connection", CONNECTIONS)
    trigger = c.string(t.get("trigger", "ptp"), f"{key}.trigger")
    if not TRIGGER.match(trigger):
        raise c.fail(f"{key}.trigger", f"expected 'ptp' or 'shutterbox:<n>', got {trigger!r}")
    gain = c.number(t.get("gain", 1.0), f"{key}.gain", lo=0.0, lo_open=True)
    out: dict[str, Any] = {"id": cid, "role": role, "connection": conn, "trigger": trigger,
                           "gain": gain}
    if conn == "ptp-usb":
        for k in ("usb_vendor", "usb_product"):
            if k not in t:
                raise c.fail(f"{key}.{k}", "missing required key for connection 'ptp-usb'")
            out[k] = c.usb_id(t[k], f"{key}.{k}")
        if "usb_serial" in t:
            out["usb_serial"] = c.string(t["usb_serial"], f"{key}.usb_serial")
    elif "usb_vendor" in t or "usb_product" in t:
        raise c.fail(f"{key}.usb_vendor", f"only for connection 'ptp-usb', not {conn!r}")
    if conn == "ptp-ip":
        if "host" not in t:
            raise c.fail(f"{key}.host", "missing required key for connection 'ptp-ip'")
        out["host"] = c.string(t["host"], f"{key}.host")
        if not out["host"]:
            raise c.fail(f"{key}.host", "must not be empty")
        out["port"] = c.integer(t.get("port", 15740), f"{key}.port", lo=1, hi=65535)
    elif "host" in t:
        raise c.fail(f"{key}.host", f"only for connection 'ptp-ip', not {conn!r}")
    if "intrinsics" in t:
        out["intrinsics"] = c.string(t["intrinsics"], f"{key}.intrinsics")
        if not out["intrinsics"] or "\0" in out["intrinsics"]:
            raise c.fail(f"{key}.intrinsics", f"expected a camera JSON path, got {out['intrinsics']!r}")
    if "delete_after_download" in t:
        out["delete_after_download"] = c.boolean(t["delete_after_download"],
                                                 f"{key}.delete_after_download")
    if "virtual" in t:
        v = c.table(t["virtual"], f"{key}.virtual")
        c.keys(v, f"{key}.virtual", {"vendor", "transport", "seed"}, set())
        out["virtual"] = {
            "vendor": c.choice(v.get("vendor", "generic"), f"{key}.virtual.vendor", VIRTUAL_VENDORS),
            "transport": c.choice(v.get("transport", "memory"), f"{key}.virtual.transport",
                                  VIRTUAL_TRANSPORTS),
            "seed": c.integer(v.get("seed", 0), f"{key}.virtual.seed", lo=0),
        }
    return out


def _probe(c: _Ctx, t: dict[str, Any], ids: set[str]) -> dict[str, Any]:
    c.keys(t, "probe", {"camera", "spheres"}, {"camera", "spheres"})
    cam = c.string(t["camera"], "probe.camera")
    if cam not in ids:
        raise c.fail("probe.camera", f"camera {cam!r} is not defined in [[camera]]")
    raw = t["spheres"]
    if not isinstance(raw, list) or not raw:
        raise c.fail("probe.spheres", "expected at least one [[probe.spheres]] table")
    spheres = []
    for i, item in enumerate(raw):
        k = f"probe.spheres[{i}]"
        s = c.table(item, k)
        c.keys(s, k, _SPHERE_KEYS, {"kind", "diameter_mm"})
        kind = c.choice(s["kind"], f"{k}.kind", SPHERE_KINDS)
        out: dict[str, Any] = {"kind": kind,
                               "diameter_mm": c.number(s["diameter_mm"], f"{k}.diameter_mm",
                                                       lo=0.0, lo_open=True)}
        if kind in ("mirror", "black"):
            if "albedo" in s:
                raise c.fail(f"{k}.albedo", f"a {kind} sphere has 'reflectance', not 'albedo'")
            if "reflectance" not in s:
                raise c.fail(f"{k}.reflectance", f"missing required key for a {kind} sphere")
            out["reflectance"] = c.rgb(s["reflectance"], f"{k}.reflectance")
            if "fresnel" in s:
                if kind != "mirror":
                    raise c.fail(f"{k}.fresnel", "only a mirror sphere takes 'fresnel'")
                f = c.table(s["fresnel"], f"{k}.fresnel")
                c.keys(f, f"{k}.fresnel", {"n", "k"}, {"n", "k"})
                out["fresnel"] = {"n": c.rgb(f["n"], f"{k}.fresnel.n", lo=0.0, hi=10.0),
                                  "k": c.rgb(f["k"], f"{k}.fresnel.k", lo=0.0, hi=20.0)}
        else:
            if "reflectance" in s:
                raise c.fail(f"{k}.reflectance", "a diffuse sphere has 'albedo', not 'reflectance'")
            if "albedo" not in s:
                raise c.fail(f"{k}.albedo", "missing required key for a diffuse sphere")
            albedo = c.rgb(s["albedo"], f"{k}.albedo")
            if min(albedo) <= 0:
                raise c.fail(f"{k}.albedo", f"must be > 0 in every channel, got {list(albedo)}")
            out["albedo"] = albedo
        if "center_px" in s:
            v = s["center_px"]
            if not isinstance(v, list) or len(v) != 2:
                raise c.fail(f"{k}.center_px", f"expected [x, y], got {v!r}")
            out["center_px"] = (c.number(v[0], f"{k}.center_px[0]"),
                                c.number(v[1], f"{k}.center_px[1]"))
        if "radius_px" in s:
            out["radius_px"] = c.number(s["radius_px"], f"{k}.radius_px", lo=0.0, lo_open=True)
        spheres.append(out)
    return {"camera": cam, "spheres": spheres}


def _bracket(c: _Ctx, t: dict[str, Any], key: str, ids: set[str]) -> dict[str, Any]:
    c.keys(t, key, _BRACKET_KEYS, {"name", "exposures_s", "f_number", "iso"})
    name = c.string(t["name"], f"{key}.name")
    if not name:
        raise c.fail(f"{key}.name", "must not be empty")
    cam = None
    if "camera" in t:
        cam = c.string(t["camera"], f"{key}.camera")
        if cam not in ids:
            raise c.fail(f"{key}.camera", f"camera {cam!r} is not defined in [[camera]]")
    ex = t["exposures_s"]
    if not isinstance(ex, list) or not ex:
        raise c.fail(f"{key}.exposures_s", "expected a non-empty array like [\"1/8000\", \"1/125\"]")
    exposures: list[Fraction] = []
    for i, e in enumerate(ex):
        if not isinstance(e, str):
            raise c.fail(f"{key}.exposures_s[{i}]",
                         f"expected a string like \"1/125\" (exact), got {_tname(e)}")
        try:
            t_s = parse_exposure(e)
        except ValueError as exc:
            raise c.fail(f"{key}.exposures_s[{i}]", str(exc)) from None
        if not MIN_EXPOSURE_S <= t_s <= MAX_EXPOSURE_S:
            raise c.fail(f"{key}.exposures_s[{i}]", f"must lie in 1/{1 / MIN_EXPOSURE_S} … "
                                                    f"{MAX_EXPOSURE_S} s, got {e[:40]!r}")
        exposures.append(t_s)
    f_number = c.number(t["f_number"], f"{key}.f_number", lo=0.5, hi=256)
    iso = c.integer(t["iso"], f"{key}.iso", lo=1, hi=1_000_000)
    nd_raw = t.get("nd", 0.0)
    if isinstance(nd_raw, list):
        if len(nd_raw) != len(exposures):
            raise c.fail(f"{key}.nd", f"has {len(nd_raw)} values for {len(exposures)} exposures")
        nd = tuple(c.number(v, f"{key}.nd[{i}]", lo=0.0, hi=20.0) for i, v in enumerate(nd_raw))
    else:
        nd = (c.number(nd_raw, f"{key}.nd", lo=0.0, hi=20.0),) * len(exposures)
    return {"name": name, "camera": cam, "exposures_s": tuple(exposures), "f_number": f_number,
            "iso": iso, "nd": nd}
