"""``unlight scene build``: a calibrated session + a mesh + poses → a validated ``scene.json``.

The last step before the solve (docs/field-guide.md). In order, each input checked before
anything is written:

1. **the session** — ``SESSION/session.json`` (the journal's snapshot) and its calibration
   (``--calibrated``, default ``SESSION/calibrated``: ``calibration.json``, the structure HDRs
   ``hdr/<camera>/<shot>.exr``, the lighting ``lighting/<shot>/env.exr`` + ``sun.json``);
2. **the photos** — each poses stem (``POSES/<stem>.json``) is matched to one structure shot
   of the session (:func:`photo_index`): the shot's HDR stem (``0004``, when the rig has one
   structure camera), the stem of one of the shot's RAW frames (``0004_02``, or
   ``structure_0004_02`` naming the camera), or the stem of the camera-supplied file name the
   journal recorded for a frame (``IMG_0042`` for ``IMG_0042.CR2``; the name the photos had
   on the card, which is what an SfM tool run on a copy of the card sees). A stem that
   matches nothing, or two shots, is refused by name;
3. **the mesh** — :func:`_import_mesh` (:func:`scene.mesh.load_mesh`: PLY/OBJ/GLB, units, up axis, with UVs, finite
   vertices) → ``SCENE/mesh.<ext>``;
4. **alignment** — poses in the world frame (``poses.json`` ``"frame": "world"``) are used as
   they are; poses in a reconstruction's frame are aligned with ``--gcp`` (:mod:`scene.align`),
   optionally refined by ``--icp`` (the sparse points onto the mesh). A photo whose GCP
   reprojection error (or the reconstruction's own, ``reprojection_px``) is over
   ``--max-reprojection-px`` is refused by name (left out, reported);
5. **photos** — each calibrated HDR is resampled to a square-pixel, distortion-free pinhole
   camera (the solver's renderer has no other; fx ≠ fy resampled too) into
   ``SCENE/photos/<stem>.exr``, every channel (``clipped`` by nearest neighbour); pixels the
   photo did not cover become NaN (the solver skips them). Masks (``--masks DIR``:
   ``DIR/<stem>.png``, non-zero = use) follow the same map;
6. **lighting** — per shot, the env and sun in the world frame (:mod:`scene.probe`) →
   ``SCENE/lighting/<shot>/env.exr`` + ``sun.json``;
7. **scene.json** — mesh, texture size (``--texture``, else from the mesh's UV density and
   the photos' ground resolution), photos; then ``build.json`` (everything measured). With
   ``--texel-density keep|footprint`` the mesh's charts are first repacked for that texture
   (:func:`scene.texel.repack`; docs/scene.md) and ``mesh.ply`` gets the new UVs.

It is all written in a temporary folder beside ``SCENE`` and validated by the solver's own
loader (``solve.io.load_scene_json``, in a child process: ``scene`` does not import
``solve``) before it is renamed into place: a failure leaves ``SCENE`` as it was.

Public objects: :func:`build_scene`, :func:`photo_index`, :func:`undistort_photo`,
:func:`orient_lighting`, :class:`BuildError`, :data:`BUILD_REPORT`.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from rigs.camera import Camera
from rigs.errors import UnlightError
from scene.similarity import Similarity

BUILD_REPORT = "build.json"
DEFAULT_MAX_REPROJECTION_PX = 3.0


class BuildError(UnlightError):
    """``scene build`` cannot make a scene from these inputs (the input and the reason)."""


# --------------------------------------------------------------------------------------
# the session's photos
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SessionPhoto:
    """One structure shot of the session: where its calibrated HDR is."""

    shot: int
    camera: str
    hdr: Path


def photo_index(state, rig, calibrated: Path) -> tuple[dict[str, SessionPhoto], set[str]]:
    """Every name a poses stem may use for a structure shot (module docstring, step 2).

    Returns
    -------
    ({name: SessionPhoto}, ambiguous names)
    """
    structure = [c.id for c in rig.cameras if c.role == "structure"] if rig is not None else []
    if not structure:
        structure = sorted({f.camera for f in state.saved()} - ({rig.probe.camera} if rig and rig.probe else set()))
    index: dict[str, SessionPhoto] = {}
    ambiguous: set[str] = set()

    def add(name: str, ph: SessionPhoto) -> None:
        if not name:
            return
        old = index.get(name)
        if old is not None and (old.shot, old.camera) != (ph.shot, ph.camera):
            ambiguous.add(name)
        index[name] = ph

    shots = sorted({f.shot for f in state.saved() if f.camera in structure})
    for cam in structure:
        for shot in shots:
            hdr = calibrated / "hdr" / cam / f"{shot:04d}.exr"
            ph = SessionPhoto(shot, cam, hdr)
            if len(structure) == 1:
                add(f"{shot:04d}", ph)
            add(f"{cam}_{shot:04d}", ph)
            for fs in state.frames_of(cam, shot):
                if not fs.state.on_disk or not fs.file:
                    continue
                add(Path(fs.file).stem, ph)
                add(f"{cam}_{Path(fs.file).stem}", ph)
                name = (fs.object or {}).get("filename")
                if isinstance(name, str) and name.strip():
                    add(Path(name.strip().replace("\\", "/")).stem, ph)
    for a in ambiguous:
        index.pop(a, None)
    return index, ambiguous


# --------------------------------------------------------------------------------------
# the mesh
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImportedMesh:
    """The mesh as the scene holds it: the file, its geometry (world frame) and the transform
    from the mesh file's coordinates to the world's (for the GCPs, which are given in it)."""

    path: Path
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None
    to_world: Similarity


def _import_mesh(path: str | os.PathLike[str], out_dir: Path, **opts: Any) -> ImportedMesh:
    """Import the field mesh with :func:`scene.mesh.load_mesh` and write it for the solver.

    ``opts`` are :func:`scene.mesh.load_mesh`'s keywords (``units``, ``up``, ``double_sided``,
    ``merge_pages``). The mesh is written as ``out_dir/mesh.ply`` (world frame, per-vertex
    UVs: :func:`scene.mesh.write_mesh_ply`). ``to_world`` is the rotation of the file's up
    axis: the GCPs, given in the mesh file's frame, are moved with it (their unit is
    converted by :func:`scene.gcp.read_gcp_csv`).

    Raises
    ------
    BuildError
        The loader's one line (unreadable, NaN vertices, no faces, bad UVs, several pages…),
        or a mesh without UVs (``scene unwrap`` first).
    """
    from scene.mesh import Z_UP_TO_Y_UP, MeshError, load_mesh, write_mesh_ply

    src = Path(path)
    try:
        mesh = load_mesh(src, **opts)
    except MeshError as exc:
        raise BuildError(str(exc)) from None
    if mesh.uv is None:
        raise BuildError(f"{src}: the mesh has no UVs (the solver needs a texture atlas): "
                         f"run 'unlight scene unwrap {src} -o MESH_UV.ply --texel-size M' first")
    out_dir.mkdir(parents=True, exist_ok=True)
    dst = write_mesh_ply(mesh, out_dir / "mesh.ply",
                         comments=(f"unlight scene build from {src.name}",))
    R = Z_UP_TO_Y_UP if opts.get("up", "y") == "z" else np.eye(3)
    return ImportedMesh(Path(dst), mesh.vertices, mesh.faces, mesh.uv, Similarity(1.0, R, np.zeros(3)))


def _run_solve_check(kind: str, p: Path) -> None:
    """Run the solver's own validator on ``p`` in a child process (``scene`` does not import
    ``solve``); its one-line SceneError becomes a BuildError."""
    code = ("import sys\nfrom pathlib import Path\nfrom solve.scene import SceneError\n"
            "from solve.io import check_mesh, load_scene_json\n"
            "p = Path(sys.argv[2])\n"
            "try:\n"
            "    check_mesh(p, str(p), 'mesh') if sys.argv[1] == 'mesh' else load_scene_json(p)\n"
            "except SceneError as exc:\n"
            "    print(exc, file=sys.stderr); sys.exit(3)\n")
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    r = subprocess.run([sys.executable, "-c", code, kind, str(p)], capture_output=True, text=True,
                       env=env, cwd=str(root))
    if r.returncode == 3:
        raise BuildError((r.stderr.strip().splitlines() or ["invalid"])[-1])
    if r.returncode != 0:
        tail = (r.stderr.strip().splitlines() or [f"exit {r.returncode}"])[-1]
        raise BuildError(f"{p}: the solver's check could not run: {tail}")


# --------------------------------------------------------------------------------------
# photos: resampled to the solver's camera
# --------------------------------------------------------------------------------------


def solver_camera(cam: Camera) -> Camera:
    """The square-pixel, zero-skew, distortion-free camera a photo of ``cam`` is resampled to:
    the same width and fx; the height and cy stretched by fx/fy (the pixel-centre convention
    kept), so the field of view is the photo's."""
    r = cam.fx / cam.fy
    h = max(1, int(round(cam.height * r)))
    K = np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fx, (cam.cy + 0.5) * h / cam.height - 0.5], [0.0, 0.0, 1.0]])
    return Camera(cam.width, h, K, cam.world_from_camera.copy())


def _is_solver_camera(cam: Camera) -> bool:
    return (not np.any(cam.dist) and abs(cam.K[0, 1]) <= 1e-9 and abs(cam.fx - cam.fy) <= 1e-9 * cam.fx)


def _source_map(src: Camera, dst: Camera, rows: slice) -> tuple[np.ndarray, np.ndarray]:
    """For the destination pixels of ``rows``, the source pixel coordinates (float32 maps)."""
    jj, ii = np.meshgrid(np.arange(dst.width, dtype=np.float64),
                         np.arange(rows.start, rows.stop, dtype=np.float64))
    x = (jj - dst.cx) / dst.fx
    y = (ii - dst.cy) / dst.fy
    pc = np.stack([x.ravel(), y.ravel(), np.ones(x.size)], axis=1)
    uv = src.project_camera_frame(pc)  # distortion and skew of the source camera
    return (uv[:, 0].reshape(x.shape).astype(np.float32), uv[:, 1].reshape(x.shape).astype(np.float32))


def undistort_photo(src_exr: Path, cam: Camera, dst_exr: Path, *, mask: np.ndarray | None = None,
                    band_rows: int = 512) -> tuple[Camera, np.ndarray | None, dict[str, Any]]:
    """Resample one calibrated HDR from ``cam`` to :func:`solver_camera` (``cam``) into ``dst_exr``.

    ``cam`` must be at the HDR's resolution. When it is already the solver's camera, the
    file is copied byte for byte. An HDR that ``calibrate session`` already undistorted
    (header ``undistorted = 1``) is taken as distortion-free (its K is ``cam``'s).

    Returns
    -------
    (Camera, mask or None, info) — the photo's camera in the scene, the resampled mask
    (non-zero = use) and ``{"resampled", "size", "invalid_fraction"}``.
    """
    import cv2

    from calibrate.exr import read_exr, write_exr

    if _is_solver_camera(cam):
        dst_exr.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src_exr, dst_exr)
        return cam, mask, {"resampled": False, "size": [cam.width, cam.height], "invalid_fraction": 0.0}
    rgb, meta = read_exr(src_exr)
    if rgb.shape[:2] != (cam.height, cam.width):
        raise BuildError(f"{src_exr}: HDR is {rgb.shape[1]}x{rgb.shape[0]}, its camera {cam.width}x{cam.height}")
    chans = dict(meta.pop("channels", {}) or {})
    if int(meta.get("undistorted", 0) or 0):
        cam = Camera(cam.width, cam.height, cam.K.copy(), cam.world_from_camera.copy())
    dst = solver_camera(cam)
    out = np.empty((dst.height, dst.width, 3), np.float32)
    out_ch = {k: np.empty((dst.height, dst.width), np.float32) for k in chans}
    out_mask = None if mask is None else np.empty((dst.height, dst.width), np.uint8)
    valid = np.ones(rgb.shape[:2], np.float32)
    invalid = 0
    for r0 in range(0, dst.height, band_rows):
        rows = slice(r0, min(dst.height, r0 + band_rows))
        mx, my = _source_map(cam, dst, rows)
        band = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        # a pixel is valid only where every bilinear tap lies inside the photo
        ok = cv2.remap(valid, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 1 - 1e-4
        band[~ok] = np.nan
        invalid += int((~ok).sum())
        out[rows] = band
        for k, ch in chans.items():
            interp = cv2.INTER_NEAREST if k in ("clipped", "mask") else cv2.INTER_LINEAR
            out_ch[k][rows] = cv2.remap(np.asarray(ch, np.float32), mx, my, interp,
                                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if mask is not None and out_mask is not None:
            out_mask[rows] = cv2.remap((np.asarray(mask) != 0).astype(np.uint8) * 255, mx, my,
                                       cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    channels: dict[str, np.ndarray] = {}
    for k, ch in out_ch.items():
        channels[k] = ch > 0.5 if k in ("clipped", "mask") else ch
    attrs = {k: v for k, v in meta.items() if k != "chromaticities"}  # write_exr sets Rec.709
    attrs["undistorted"] = 1
    attrs["unlight_resampled_from"] = (f"{cam.width}x{cam.height} fx={cam.fx:.6g} fy={cam.fy:.6g} "
                                       f"dist={[round(float(d), 8) for d in cam.dist]}")
    write_exr(dst_exr, out, attributes=attrs, channels=channels or None)
    return dst, out_mask, {"resampled": True, "size": [dst.width, dst.height],
                           "invalid_fraction": invalid / float(dst.width * dst.height)}


def _read_mask(masks: Path, stem: str, shape: tuple[int, int]) -> tuple[np.ndarray | None, Path | None]:
    import cv2

    for ext in (".png", ".tif", ".tiff", ".jpg"):
        p = masks / f"{stem}{ext}"
        if p.is_file():
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise BuildError(f"{p}: cannot read the mask image")
            m = img != 0 if img.ndim == 2 else np.any(img != 0, axis=-1)
            if m.shape != shape:
                raise BuildError(f"{p}: mask is {m.shape[1]}x{m.shape[0]}, the photo {shape[1]}x{shape[0]}")
            return m, p
    return None, None


# --------------------------------------------------------------------------------------
# lighting in the world frame
# --------------------------------------------------------------------------------------


def _circular_mean_deg(values: list[float]) -> float:
    a = np.radians(values)
    return float(np.degrees(math.atan2(np.sin(a).mean(), np.cos(a).mean())))


def orient_lighting(shots: list[int], *, state, rig, session: Path, calibrated: Path,
                    probe_yaw_deg: float | None = None) -> dict[int, dict[str, Any]]:
    """Per shot: where its env and sun come from, and the yaw that puts them in the world frame.

    Returns
    -------
    {shot: {"env": Path, "sun": Path or None, "mode": "pose" | "sun" | "sunny-shot" |
    "explicit", "yaw_deg": float or None, "residual_deg": float or None, ...}}

    Raises
    ------
    BuildError
        A shot with no recovered sky; a shot whose probe pose is unknown and whose yaw
        nothing fixes (no sun, no sunny shot, no ``--probe-yaw``; no site or time).
    """
    from rigs.jsonio import read_json
    from rigs.lighting import load_sun
    from scene.probe import ProbeOrientationError, yaw_from_sun

    cal = read_json(calibrated / "calibration.json", error=BuildError, what="calibration report")
    probe_id = None
    if rig is not None:
        probe_id = rig.probe.camera if rig.probe else next((c.id for c in rig.cameras if c.role == "probe"), None)
    out: dict[int, dict[str, Any]] = {}
    pending: list[int] = []
    for shot in shots:
        key = f"{shot:04d}"
        d = calibrated / "lighting" / key
        env = d / "env.exr"
        if not env.is_file():
            why = (cal.get("lighting", {}) or {}).get(key, {}) if isinstance(cal, dict) else {}
            reason = why.get("error") or why.get("skipped") or "not recovered"
            raise BuildError(f"{env}: no sky for shot {key} ({reason}): the photo cannot be lit")
        sun_p: Path | None = d / "sun.json"
        sun = None
        if sun_p is not None and sun_p.is_file():
            sun = load_sun(sun_p)
            if max(sun.irradiance) <= 0:
                sun, sun_p = None, None
        else:
            sun_p = None
        rec = state.shots.get(shot) or {}
        entry: dict[str, Any] = {"env": env, "sun": sun_p, "yaw_deg": None, "residual_deg": None}
        if probe_id is not None and probe_id in (rec.get("cameras") or {}):
            entry["mode"] = "pose"
            out[shot] = entry
            continue
        if probe_yaw_deg is not None:
            entry.update(mode="explicit", yaw_deg=float(probe_yaw_deg))
        if sun is not None:
            world = _ephemeris(d, shot, rig, state, session, probe_id)
            if world is None and probe_yaw_deg is None:
                raise BuildError(f"shot {key}: the probe's heading is unknown and the sun cannot fix it: "
                                 f"no site in the rig or no time for the shot: give --probe-yaw DEG")
            if world is not None:
                try:
                    yaw, resid = yaw_from_sun(np.asarray(sun.to_sun), world)
                except ProbeOrientationError as exc:
                    raise BuildError(f"shot {key}: {exc}: give --probe-yaw DEG") from None
                if probe_yaw_deg is None:
                    entry.update(mode="sun", yaw_deg=yaw, residual_deg=resid)
                else:
                    from scene.probe import rotation_y

                    q = rotation_y(float(probe_yaw_deg)) @ np.asarray(sun.to_sun)
                    entry["residual_deg"] = math.degrees(math.acos(max(-1.0, min(1.0, float(q @ world)))))
                entry["sun_yaw_deg"] = yaw
        out[shot] = entry
        if entry.get("yaw_deg") is None:
            pending.append(shot)
    sunny = [e["yaw_deg"] for e in out.values() if e.get("mode") == "sun"]
    for shot in pending:
        if not sunny:
            raise BuildError(f"shot {shot:04d}: overcast and the probe's heading is unknown: no sunny shot "
                             f"of the session gives its yaw: give --probe-yaw DEG")
        out[shot].update(mode="sunny-shot", yaw_deg=_circular_mean_deg(sunny))
    return out


def _ephemeris(light_dir: Path, shot: int, rig, state, session: Path, probe_id) -> np.ndarray | None:
    """The sun's world direction at the shot: calibrate's ephemeris (lighting.json), else the
    ephemeris at the shot's time (journal, else the probe frame's EXIF) and the rig's site."""
    from calibrate.ephemeris import solar_direction
    from rigs.jsonio import read_json
    from scene.probe import shot_time

    rec = state.shots.get(shot) or {}
    lj = light_dir / "lighting.json"
    if lj.is_file():
        doc = read_json(lj, error=BuildError, what="lighting report")
        e = doc.get("ephemeris_to_sun") if isinstance(doc, dict) else None
        if isinstance(e, list) and len(e) == 3:
            return np.asarray(e, np.float64)
    site = getattr(rig, "site", None)
    if site is None:
        return None
    exif_dt = None
    frames = state.frames_of(probe_id, shot) if probe_id is not None else []
    for fs in frames:
        if fs.state.on_disk and fs.file and (session / fs.file).is_file():
            from calibrate.raw import read_exif

            try:
                exif_dt = read_exif(session / fs.file).get("datetime")
            except UnlightError:
                exif_dt = None
            if exif_dt:
                break
    when = shot_time(rec, utc_offset_h=site.utc_offset_h, exif_datetime=exif_dt)
    if when is None:
        return None
    return solar_direction(when, site.latitude_deg, site.longitude_deg, elevation_m=site.elevation_m)


def _write_lighting(entry: dict[str, Any], dst: Path) -> dict[str, Any]:
    """The shot's env (+ sun) into ``dst``, rotated by its yaw when it has one."""
    from calibrate.exr import read_exr, write_exr
    from rigs.lighting import Sun, load_sun, save_sun
    from scene.probe import rotate_env, rotation_y

    dst.mkdir(parents=True, exist_ok=True)
    env_src, sun_src, yaw = entry["env"], entry["sun"], entry.get("yaw_deg")
    if yaw is None:
        shutil.copyfile(env_src, dst / "env.exr")
        if sun_src is not None:
            shutil.copyfile(sun_src, dst / "sun.json")
    else:
        R = rotation_y(float(yaw))
        env, meta = read_exr(env_src)
        chans = dict(meta.pop("channels", {}) or {})
        rot = rotate_env(env, R)
        out_ch = {k: rotate_env(np.asarray(v, np.float32)[..., None], R)[..., 0] for k, v in chans.items()}
        out_ch = {k: (v > 0.5 if k == "mask" else v) for k, v in out_ch.items()}
        attrs = {k: v for k, v in meta.items() if k != "chromaticities"}  # write_exr sets Rec.709
        attrs["unlight_probe_yaw_deg"] = float(yaw)
        write_exr(dst / "env.exr", np.maximum(rot, 0), attributes=attrs, channels=out_ch or None)
        if sun_src is not None:
            s = load_sun(sun_src)
            to_sun = R @ np.asarray(s.to_sun)
            save_sun(dst / "sun.json", Sun(tuple(float(v) for v in to_sun), s.irradiance, s.angular_diameter_deg),
                     probe_yaw_deg=float(yaw))
    return {"env": dst / "env.exr", "sun": (dst / "sun.json") if sun_src is not None else None}


# --------------------------------------------------------------------------------------
# texture size
# --------------------------------------------------------------------------------------


def texture_from_mesh(mesh: ImportedMesh, cameras: list[Camera], *, lo: int = 256, hi: int = 8192,
                      texels_per_footprint: float = 0.5) -> int:
    """A texture side at which a texel is about twice the photos' finest footprint.

    The mesh's UV density (surface area per unit of UV area) and the median distance from
    each camera to the mesh's vertices over its focal length give metres per pixel; a texel
    spans 1/``texels_per_footprint`` pixels (default 2: each texel seen head-on gathers about
    four pixels, as docs/mesh.md advises — at one pixel per texel the least-squares update
    is left with single noisy samples and many texels that no pixel centre reaches). The
    side is rounded up to a multiple of 256 within [lo, hi].
    """
    if mesh.uv is None or len(mesh.uv) != len(mesh.vertices):
        return 4096
    t3 = mesh.vertices[mesh.faces]
    a3 = 0.5 * np.linalg.norm(np.cross(t3[:, 1] - t3[:, 0], t3[:, 2] - t3[:, 0]), axis=1).sum()
    t2 = mesh.uv[mesh.faces]
    e1, e2 = t2[:, 1] - t2[:, 0], t2[:, 2] - t2[:, 0]
    a2 = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    if a2 <= 0 or a3 <= 0:
        return 4096
    rng = np.random.default_rng(0)
    V = mesh.vertices[rng.choice(len(mesh.vertices), size=min(len(mesh.vertices), 20000), replace=False)]
    gsd = min(float(np.median(np.linalg.norm(V - c.position, axis=1))) / c.fx for c in cameras)
    side = texels_per_footprint * math.sqrt(a3 / a2) / max(gsd, 1e-9)
    return int(min(hi, max(lo, 256 * math.ceil(side / 256))))


# --------------------------------------------------------------------------------------
# the whole build
# --------------------------------------------------------------------------------------


def _match(stems: list[str], index: dict[str, SessionPhoto], ambiguous: set[str], poses: Path,
           session: Path) -> dict[str, SessionPhoto]:
    unknown = [s for s in stems if s not in index]
    if unknown:
        amb = [s for s in unknown if s in ambiguous]
        if amb:
            raise BuildError(f"{poses}: {', '.join(amb)} name more than one shot of {session}: rename the "
                             f"camera files to the shot's HDR stem (0004) or frame file stem (0004_02)")
        shown = ", ".join(unknown[:8]) + (f" and {len(unknown) - 8} more" if len(unknown) > 8 else "")
        raise BuildError(f"{poses}: {len(unknown)} of {len(stems)} photos are not structure photos of the "
                         f"session {session}: {shown} (a poses stem must be a shot's HDR stem 0004, a frame "
                         f"file stem 0004_02, or the camera's file name IMG_0042 the journal recorded)")
    out: dict[str, SessionPhoto] = {}
    seen: dict[tuple[int, str], str] = {}
    for s in stems:
        ph = index[s]
        k = (ph.shot, ph.camera)
        if k in seen:
            raise BuildError(f"{poses}: {seen[k]} and {s} are the same photo (shot {ph.shot:04d}, camera "
                             f"{ph.camera}): keep one camera file per photo")
        seen[k] = s
        out[s] = ph
    return out


#: ``scene build --texel-density``: "mesh" keeps the mesh's UVs; "keep" and "footprint" repack
#: its charts for the texture (:func:`scene.texel.repack`)
TEXEL_DENSITIES = ("mesh", "keep", "footprint")


def _repack_mesh(m: ImportedMesh, side: int, density: str, cameras: list[Camera]) -> dict[str, Any]:
    """Repack the written ``m.path`` for a ``side``² texture (:func:`scene.texel.repack`) and
    write it over itself; returns the report's ``texels`` entry."""
    from scene.mesh import MeshError, load_mesh, write_mesh_ply
    from scene.texel import repack

    try:
        mesh = load_mesh(m.path)
        new, rep = repack(mesh, side, density=density, cameras=cameras)
    except MeshError as exc:
        raise BuildError(str(exc)) from None
    write_mesh_ply(new, m.path, comments=(f"unlight scene build: charts repacked for {side}x{side}, "
                                          f"texel density {density}",))
    out = rep.to_dict()
    out.pop("texel_m", None)
    out["texel_m"] = {"median": float(np.median(list(rep.texel_m.values()))), "min": min(rep.texel_m.values()),
                      "max": max(rep.texel_m.values())}
    return out


def _texture_arg(texture: int | None) -> int | None:
    if texture is None:
        return None
    if isinstance(texture, bool) or not 2 <= int(texture) <= 16384:
        raise BuildError(f"--texture: expected a size in [2, 16384], got {texture!r}")
    return int(texture)


def build_scene(session: str | os.PathLike[str], *, mesh: str | os.PathLike[str],
                poses: str | os.PathLike[str], out: str | os.PathLike[str],
                gcp: str | os.PathLike[str] | None = None, gcp_units: str = "m", icp: bool = False,
                texture: int | None = None, calibrated: str | os.PathLike[str] | None = None,
                masks: str | os.PathLike[str] | None = None,
                max_reprojection_px: float = DEFAULT_MAX_REPROJECTION_PX, probe_yaw_deg: float | None = None,
                mesh_options: dict[str, Any] | None = None, texel_density: str = "mesh",
                progress: Callable[[str, int, int], None] | None = None) -> dict[str, Any]:
    """Build ``out/scene.json`` (see the module docstring); returns the report (``build.json``).

    Raises
    ------
    BuildError (and the loaders' UnlightErrors)
        One line naming the input and the reason; ``out`` is left as it was.
    """
    from rigs.atomic import atomic_write_json
    from rigs.jsonio import read_json, to_jsonable
    from rigs.model import Rig
    from rigs.session import load_session
    from scene.poses import POINTS, read_poses, read_report

    s_dir, poses_dir, out_dir = Path(session), Path(poses), Path(out)
    tick = progress or (lambda label, done, total: None)
    if not (s_dir / "session.json").is_file() and not (s_dir / "journal.jsonl").is_file():
        raise BuildError(f"{s_dir}: not a capture session (no session.json or journal.jsonl)")
    state = load_session(s_dir)
    rig = Rig.from_dict(state.rig, where=f"{s_dir}: session rig") if state.rig else None
    cal_dir = Path(calibrated) if calibrated is not None else s_dir / "calibrated"
    if not (cal_dir / "calibration.json").is_file():
        raise BuildError(f"{s_dir}: not calibrated ({cal_dir / 'calibration.json'} is missing): run "
                         f"'unlight calibrate session {s_dir}' first")
    read_json(cal_dir / "calibration.json", error=BuildError, what="calibration report")
    tex = _texture_arg(texture)
    if texel_density not in TEXEL_DENSITIES:
        raise BuildError(f"--texel-density: expected one of {', '.join(TEXEL_DENSITIES)}, got {texel_density!r}")
    if not (isinstance(max_reprojection_px, (int, float)) and max_reprojection_px > 0):
        raise BuildError(f"--max-reprojection-px: expected a number > 0, got {max_reprojection_px!r}")
    if masks is not None and not Path(masks).is_dir():
        raise BuildError(f"{masks}: --masks: no such folder")

    cams = read_poses(poses_dir)
    rep = read_report(poses_dir)
    frame = rep.get("frame")
    index, ambiguous = photo_index(state, rig, cal_dir)
    matched = _match(sorted(cams), index, ambiguous, poses_dir, s_dir)
    for stem, ph in matched.items():
        if not ph.hdr.is_file():
            raise BuildError(f"{ph.hdr}: photo {stem} (shot {ph.shot:04d}) has no calibrated HDR "
                             f"(see {cal_dir / 'calibration.json'})")
    gcps = None
    if gcp is not None:
        from scene.gcp import read_gcp_csv

        gcps = read_gcp_csv(gcp, units=gcp_units)
    elif frame != "world":
        raise BuildError(f"{poses_dir}: the poses are in a reconstruction's own frame (poses.json frame "
                         f"{frame!r}, not 'world'): give --gcp gcp.csv to align them to the mesh")
    if icp and not (poses_dir / POINTS).is_file():
        raise BuildError(f"{poses_dir}: --icp needs the sparse points {POINTS}")

    _check_out(out_dir, [s_dir, cal_dir, poses_dir, Path(mesh).parent] + ([Path(masks)] if masks else []))
    parent = out_dir.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.building-", dir=parent))
    try:
        report = _build_into(tmp, state=state, rig=rig, s_dir=s_dir, cal_dir=cal_dir, poses_dir=poses_dir,
                             cams=cams, rep=rep, matched=matched, index=index, mesh=Path(mesh), gcps=gcps,
                             gcp_src=os.fspath(gcp) if gcp else None, icp=icp, tex=tex,
                             masks=Path(masks) if masks is not None else None,
                             max_px=float(max_reprojection_px), probe_yaw_deg=probe_yaw_deg,
                             mesh_options=mesh_options or {}, texel_density=texel_density, tick=tick)
        _run_solve_check("scene", tmp / "scene.json")
        report["output"] = str(out_dir)
        atomic_write_json(tmp / BUILD_REPORT, to_jsonable(report))
        _replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report


def _check_out(out_dir: Path, inputs: list[Path]) -> None:
    """``out_dir`` may be replaced: it is not an input (or holds one), and it is absent, empty
    or a scene folder of an earlier build (its scene.json)."""
    o = out_dir.resolve()
    for p in inputs:
        r = p.resolve()
        if r == o or o in r.parents:
            raise BuildError(f"{out_dir}: -o must not be (or contain) an input ({p}): it is replaced")
    if out_dir.exists():
        if not out_dir.is_dir():
            raise BuildError(f"{out_dir}: exists and is not a folder")
        if any(out_dir.iterdir()) and not (out_dir / "scene.json").is_file():
            raise BuildError(f"{out_dir}: exists and is not a scene folder (no scene.json): refusing to "
                             f"replace it")


def _replace_dir(tmp: Path, out_dir: Path) -> None:
    """``tmp`` renamed to ``out_dir``; an existing ``out_dir`` is moved aside first and removed
    after (the only moment ``out_dir`` is missing is between two renames)."""
    old = None
    if out_dir.exists() or out_dir.is_symlink():
        if not out_dir.is_dir():
            raise BuildError(f"{out_dir}: exists and is not a folder")
        old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=tmp.parent))
        os.rename(out_dir, old / "scene")
    os.rename(tmp, out_dir)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _picks_by_pose_stem(g, matched: dict[str, SessionPhoto], index: dict[str, SessionPhoto]):
    """``g``'s picks with each photo named by its poses stem: a pick may name the photo by any
    of the session's names for it (``0004``, ``0004_02``, ``IMG_0042``); unknown names stay."""
    from scene.gcp import Pick

    by_shot = {(ph.shot, ph.camera): stem for stem, ph in matched.items()}
    out = []
    for p in g.picks:
        if p.photo not in matched and p.photo in index:
            ph = index[p.photo]
            p = Pick(by_shot.get((ph.shot, ph.camera), p.photo), p.u, p.v)
        out.append(p)
    return tuple(out)


def _build_into(tmp: Path, *, state, rig, s_dir: Path, cal_dir: Path, poses_dir: Path, cams: dict[str, Camera],
                rep: dict, matched: dict[str, SessionPhoto], index: dict[str, SessionPhoto], mesh: Path, gcps,
                gcp_src, icp: bool,
                tex: int | None, masks: Path | None, max_px: float, probe_yaw_deg: float | None,
                mesh_options: dict, tick, texel_density: str = "mesh") -> dict[str, Any]:
    from rigs.atomic import atomic_write_json
    from rigs.jsonio import to_jsonable
    from scene.poses import read_points_ply

    report: dict[str, Any] = {"session": str(s_dir), "calibrated": str(cal_dir), "poses": str(poses_dir),
                              "frame": rep.get("frame"), "mesh": str(mesh)}
    m = _import_mesh(mesh, tmp, **mesh_options)
    report["mesh_faces"] = int(len(m.faces))
    # alignment ---------------------------------------------------------------------------
    refused: dict[str, str] = {}
    if gcps is not None:
        from scene.align import photo_errors, align_refusing, icp_refine
        from scene.gcp import GroundControlPoint

        world_gcps = [GroundControlPoint(g.name, m.to_world.apply(g.world)[0], _picks_by_pose_stem(g, matched, index),
                                         g.line) for g in gcps]
        al, over = align_refusing(cams, world_gcps, max_px, source=str(gcp_src))
        sim = al.similarity
        report["alignment"] = al.to_dict()
        if icp:
            pts, _ = read_points_ply(poses_dir / "points.ply")
            res = icp_refine(sim, pts, m.vertices, m.faces)
            sim = res.similarity
            report["icp"] = res.to_dict()
            after = photo_errors({k: sim.apply_camera(c) for k, c in cams.items()}, world_gcps)
            report["alignment"]["photos_after_icp"] = after
            over = {k: v["rms_px"] for k, v in after.items() if v["rms_px"] > max_px}
        cams = {k: sim.apply_camera(c) for k, c in cams.items()}
        photo_err = report["alignment"].get("photos_after_icp", al.photos)
        for stem in over:
            if stem in cams:
                e = photo_err[stem]
                refused[stem] = (f"GCP reprojection RMS {e['rms_px']:.2f} px over {e['picks']} picks > "
                                 f"--max-reprojection-px {max_px:g}")
    for stem, info in (rep.get("photos") or {}).items():
        v = info.get("reprojection_px") if isinstance(info, dict) else None
        if stem in cams and isinstance(v, (int, float)) and v > max_px and stem not in refused:
            refused[stem] = f"reconstruction reprojection error {v:.2f} px > --max-reprojection-px {max_px:g}"
    keep = [s for s in sorted(matched) if s not in refused]
    report["refused"] = refused
    if not keep:
        raise BuildError(f"{poses_dir}: every photo was refused ({'; '.join(f'{k}: {v}' for k, v in refused.items())})")
    # lighting ----------------------------------------------------------------------------
    shots = sorted({matched[s].shot for s in keep})
    lights = orient_lighting(shots, state=state, rig=rig, session=s_dir, calibrated=cal_dir,
                             probe_yaw_deg=probe_yaw_deg)
    written = {}
    for shot in shots:
        written[shot] = _write_lighting(lights[shot], tmp / "lighting" / f"{shot:04d}")
    report["lighting"] = {f"{k:04d}": {kk: (str(vv) if isinstance(vv, Path) else vv) for kk, vv in e.items()}
                          for k, e in lights.items()}
    # photos ------------------------------------------------------------------------------
    (tmp / "cameras").mkdir()
    photos, scene_cams, info = [], [], {}
    for k, stem in enumerate(keep):
        ph = matched[stem]
        tick(f"photo {stem}", k, len(keep))
        cam = cams[stem]
        w, h = _hdr_size(ph.hdr)
        if (cam.width, cam.height) != (w, h):
            if round(cam.height * w / cam.width) != h:
                raise BuildError(f"{poses_dir / (stem + '.json')}: camera is {cam.width}x{cam.height}, the HDR "
                                 f"{ph.hdr} is {w}x{h} (a different aspect: not the same photo?)")
            cam = cam.scaled(w / cam.width)
        mask = mask_src = None
        if masks is not None:
            mask, mask_src = _read_mask(masks, stem, (h, w))
        new_cam, new_mask, inf = undistort_photo(ph.hdr, cam, tmp / "photos" / f"{stem}.exr", mask=mask)
        mask_rel = None
        if new_mask is not None:
            import cv2

            (tmp / "masks").mkdir(exist_ok=True)
            mp = tmp / "masks" / f"{stem}.png"
            if not cv2.imwrite(str(mp), (np.asarray(new_mask) != 0).astype(np.uint8) * 255):
                raise BuildError(f"{mp}: cannot write the mask")
            mask_rel = f"masks/{stem}.png"
        atomic_write_json(tmp / "cameras" / f"{stem}.json", new_cam.to_dict())
        lw = written[ph.shot]
        photos.append({"name": stem, "image": f"photos/{stem}.exr", "mask": mask_rel,
                       "camera": f"cameras/{stem}.json",
                       "lighting": {"env": os.path.relpath(lw["env"], tmp),
                                    "sun": None if lw["sun"] is None else os.path.relpath(lw["sun"], tmp)}})
        scene_cams.append(new_cam)
        info[stem] = {"shot": ph.shot, "camera": ph.camera, "hdr": str(ph.hdr),
                      "mask": None if mask_src is None else str(mask_src), **inf}
    tick("photos", len(keep), len(keep))
    side = tex if tex is not None else texture_from_mesh(m, scene_cams)
    if texel_density != "mesh":
        report["texels"] = _repack_mesh(m, side, texel_density, scene_cams)
    doc = {"name": Path(s_dir).name, "mesh": m.path.name, "texture": {"width": side, "height": side},
           "bsdf": {"type": "diffuse"}, "photos": photos}
    atomic_write_json(tmp / "scene.json", to_jsonable(doc))
    report.update({"texture": [side, side], "texture_from": "--texture" if tex is not None else "mesh",
                   "photos": info, "n_photos": len(photos)})
    return report


def _hdr_size(p: Path) -> tuple[int, int]:
    """(width, height) of an EXR from its header."""
    import OpenEXR

    try:
        dw = OpenEXR.File(str(p), header_only=True).header()["dataWindow"]
        (x0, y0), (x1, y1) = (tuple(int(v) for v in dw[0]), tuple(int(v) for v in dw[1]))
    except Exception as exc:  # noqa: BLE001 - the OpenEXR binding raises bare RuntimeError/TypeError/KeyError
        raise BuildError(f"{p}: not a readable EXR file ({exc})") from None
    return x1 - x0 + 1, y1 - y0 + 1
