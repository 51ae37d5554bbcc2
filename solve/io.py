"""Load and validate the solver's input, ``scene.json`` (docs/conventions.md, "Solve input").

``{"mesh": "mesh.ply", "texture": {"width": W, "height": H}, "bsdf": {"type": "diffuse"},
"photos": [{"image": "photos/000.exr", "mask": null | path, "camera": {camera JSON} | path,
"lighting": {"env": "env.exr", "sun": "sun.json" | null}}]}``

Relative paths are relative to scene.json. Everything is checked here, in Python, before
anything reaches Mitsuba (``mi.load_dict`` can crash the process on a malformed dict): every
failure is a one-line :class:`SceneError` naming the file and the key, e.g.
``scene.json: photos[1].lighting.env: no such file 'env_noon.exr'``.

Public objects
--------------
- :func:`load_scene_json` → :class:`SolveInput` (validated, images loaded)
- :class:`PhotoInput`, :class:`Lighting`
- :func:`check_mesh` (PLY/OBJ header check: UVs and faces present)
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibrate.exr import ExrError, read_exr
from rigs.camera import Camera, CameraError, camera_from_dict, load_camera
from rigs.jsonio import read_json
from rigs.lighting import LightingError, Sun, load_sun
from solve.scene import SceneError

MAX_TEXTURE = 16384
TOP_KEYS = {"mesh", "texture", "bsdf", "photos"}
OPTIONAL_TOP_KEYS = {"name", "description", "version", "units", "ground_truth", "notes"}
PHOTO_KEYS = {"image", "mask", "camera", "lighting", "name"}
LIGHTING_KEYS = {"env", "sun"}


@dataclass(frozen=True)
class Lighting:
    """One photo's lighting: the sky env map (sun removed) and the sun (or None: overcast).

    Attributes
    ----------
    env_path : Path or None
    env : (He, 2He, 3) float32 or None — radiance, Mitsuba envmap convention
    sun : rigs.lighting.Sun or None
    sun_path : Path or None
    """

    env_path: Path | None
    env: np.ndarray | None
    sun: Sun | None
    sun_path: Path | None = None

    @property
    def key(self) -> tuple:
        """Photos with equal keys share one Mitsuba scene."""
        return (str(self.env_path), str(self.sun_path), self.sun)


@dataclass(frozen=True)
class PhotoInput:
    """One calibrated photo with its camera, mask and lighting.

    Attributes
    ----------
    index : int
    image_path : Path
    image : (H, W, 3) float32, linear HDR (non-finite values are kept: they are invalid)
    mask : (H, W) bool or None — True = use the pixel
    clipped : (H, W) bool or None — from the EXR's ``clipped`` channel (True = saturated)
    camera : rigs.camera.Camera
    lighting : Lighting
    """

    index: int
    image_path: Path
    image: np.ndarray
    mask: np.ndarray | None
    clipped: np.ndarray | None
    camera: Camera
    lighting: Lighting
    name: str = ""


@dataclass(frozen=True)
class SolveInput:
    """A validated scene.json."""

    path: Path
    mesh_path: Path
    texture_size: tuple[int, int]  # (width, height)
    bsdf: dict
    photos: tuple[PhotoInput, ...]
    extra: dict = field(default_factory=dict)

    @property
    def texture_width(self) -> int:
        return self.texture_size[0]

    @property
    def texture_height(self) -> int:
        return self.texture_size[1]


def _fail(src: str, key: str, reason: str) -> SceneError:
    return SceneError(f"{src}: {key}: {reason}" if key else f"{src}: {reason}")


def _path(base: Path, value: Any, src: str, key: str, *, must_exist: bool = True) -> Path:
    if not isinstance(value, str) or not value:
        raise _fail(src, key, f"expected a file path (string), got {value!r}")
    p = Path(value)
    if not p.is_absolute():
        p = base / p
    if must_exist and not p.is_file():
        raise _fail(src, key, f"no such file {value!r}")
    return p


def check_mesh(path: Path, src: str = "mesh", key: str = "mesh") -> None:
    """Check a PLY/OBJ file has faces and per-vertex UVs, without loading it into Mitsuba.

    Raises
    ------
    SceneError
        Unknown extension, unreadable or malformed header, no faces, no UVs.
    """
    ext = path.suffix.lower()
    if ext == ".ply":
        try:
            with open(path, "rb") as fh:
                head = fh.read(65536)
        except OSError as exc:
            raise _fail(src, key, f"cannot read {path}: {exc}") from None
        if not head.startswith(b"ply"):
            raise _fail(src, key, f"{path.name} is not a PLY file (no 'ply' magic)")
        end = head.find(b"end_header")
        if end < 0:
            raise _fail(src, key, f"{path.name}: PLY header has no end_header")
        lines = head[:end].decode("ascii", "replace").splitlines()
        element, counts, vprops = None, {}, []
        for ln in lines:
            parts = ln.split()
            if not parts:
                continue
            if parts[0] == "element" and len(parts) == 3:
                element = parts[1]
                try:
                    counts[element] = int(parts[2])
                except ValueError:
                    raise _fail(src, key, f"{path.name}: bad PLY element line {ln!r}") from None
            elif parts[0] == "property" and element == "vertex":
                vprops.append(parts[-1])
        if counts.get("vertex", 0) <= 0 or counts.get("face", 0) <= 0:
            raise _fail(src, key, f"{path.name}: PLY needs vertices and faces "
                                  f"(has vertex={counts.get('vertex', 0)}, face={counts.get('face', 0)})")
        uv_names = ({"u", "v"}, {"s", "t"}, {"texture_u", "texture_v"}, {"texture_s", "texture_t"})
        if not any(n <= set(vprops) for n in uv_names):
            raise _fail(src, key, f"{path.name}: PLY vertices have no UVs "
                                  f"(properties: {', '.join(vprops)}; need u, v)")
    elif ext == ".obj":
        has_vt = has_face = False
        face_uv = True
        try:
            with open(path, encoding="utf-8", errors="replace") as fh:
                for ln in fh:
                    if ln.startswith("vt "):
                        has_vt = True
                    elif ln.startswith("f "):
                        has_face = True
                        toks = ln.split()[1:]
                        if any(t.count("/") == 0 or t.split("/")[1] == "" for t in toks):
                            face_uv = False
        except OSError as exc:
            raise _fail(src, key, f"cannot read {path}: {exc}") from None
        if not has_face:
            raise _fail(src, key, f"{path.name}: OBJ has no faces")
        if not has_vt or not face_uv:
            raise _fail(src, key, f"{path.name}: OBJ faces have no texture coordinates (need f v/vt)")
    else:
        raise _fail(src, key, f"mesh must be .ply or .obj, got {path.name!r}")


def _load_rgb(path: Path, src: str, key: str) -> tuple[np.ndarray, dict]:
    try:
        return read_exr(path)
    except ExrError as exc:
        raise _fail(src, key, str(exc)) from None


def _load_mask(path: Path, shape: tuple[int, int], src: str, key: str) -> np.ndarray:
    if path.suffix.lower() == ".exr":
        rgb, _ = _load_rgb(path, src, key)
        m = np.any(rgb != 0, axis=-1)
    else:
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise _fail(src, key, f"cannot read mask image {path.name}")
        m = img != 0 if img.ndim == 2 else np.any(img != 0, axis=-1)
    if m.shape != shape:
        raise _fail(src, key, f"mask is {m.shape[1]}x{m.shape[0]}, photo is {shape[1]}x{shape[0]}")
    return m


def load_env(path: Path, src: str = "env", key: str = "env") -> np.ndarray:
    """Read and check an env map (2:1, finite, non-negative, not all black)."""
    env, _ = _load_rgb(path, src, key)
    if env.shape[1] != 2 * env.shape[0] or env.shape[0] < 2:
        raise _fail(src, key, f"env map must be 2:1 equirectangular, got {env.shape[1]}x{env.shape[0]}")
    if not np.all(np.isfinite(env)):
        raise _fail(src, key, "env map contains NaN or infinite values")
    if np.any(env < 0):
        raise _fail(src, key, "env map contains negative radiance")
    if not np.any(env > 0):
        raise _fail(src, key, "env map is all black")
    return env


def _camera(base: Path, value: Any, src: str, key: str) -> Camera:
    try:
        if isinstance(value, str):
            cam = load_camera(_path(base, value, src, key))
        else:
            cam = camera_from_dict(value, f"{src}: {key}")
    except CameraError as exc:
        raise SceneError(str(exc)) from None
    if abs(cam.fx - cam.fy) > 1e-6 * cam.fx:
        raise _fail(src, key, f"fx ({cam.fx:g}) != fy ({cam.fy:g}): Mitsuba needs square pixels")
    if abs(cam.K[0, 1]) > 1e-9:
        raise _fail(src, key, "K has skew: Mitsuba's perspective sensor cannot express it")
    if np.any(cam.dist):
        raise _fail(src, key, "dist is non-zero: undistort the photo first (the solver's "
                              "renderer is a pinhole camera)")
    return cam


def load_scene_json(path: str | os.PathLike, *, load_images: bool = True) -> SolveInput:
    """Load and validate scene.json (see module docstring).

    Parameters
    ----------
    path : path-like
        The scene.json file; its relative paths are relative to its folder.
    load_images : bool
        Read the photos, masks and env maps (the solver needs them). ``False`` only checks
        that the files exist (and the mesh header).

    Returns
    -------
    SolveInput

    Raises
    ------
    SceneError
        One line naming the file and key: missing keys, wrong types, missing files, a mesh
        without UVs, a photo whose size differs from its camera, a bad env or sun.
    """
    p = Path(path)
    src = os.fspath(path)
    doc = read_json(p, error=SceneError, what="scene file")
    base = p.resolve().parent
    for k in ("mesh", "texture", "photos"):
        if k not in doc:
            raise _fail(src, k, "missing required key")
    for k in doc:
        if k not in TOP_KEYS | OPTIONAL_TOP_KEYS:
            raise _fail(src, k, f"unknown key (expected: {', '.join(sorted(TOP_KEYS))})")

    mesh = _path(base, doc["mesh"], src, "mesh")
    check_mesh(mesh, src, "mesh")

    tex = doc["texture"]
    if not isinstance(tex, dict):
        raise _fail(src, "texture", f"expected {{\"width\": W, \"height\": H}}, got {tex!r}")
    for k in tex:
        if k not in ("width", "height"):
            raise _fail(src, f"texture.{k}", "unknown key (expected width, height)")
    size = []
    for k in ("width", "height"):
        v = tex.get(k)
        if isinstance(v, bool) or not isinstance(v, int) or not 2 <= v <= MAX_TEXTURE:
            raise _fail(src, f"texture.{k}", f"expected an integer in [2, {MAX_TEXTURE}], got {v!r}")
        size.append(v)

    bsdf = doc.get("bsdf", {"type": "diffuse"})
    if not isinstance(bsdf, dict) or bsdf.get("type") != "diffuse" or set(bsdf) - {"type"}:
        raise _fail(src, "bsdf", f"only {{\"type\": \"diffuse\"}} is supported, got {bsdf!r}")

    photos_doc = doc["photos"]
    if not isinstance(photos_doc, list) or not photos_doc:
        raise _fail(src, "photos", "expected a non-empty list of photos")
    env_cache: dict[Path, np.ndarray] = {}
    sun_cache: dict[Path, Sun] = {}
    photos = []
    for i, ph in enumerate(photos_doc):
        key = f"photos[{i}]"
        if not isinstance(ph, dict):
            raise _fail(src, key, f"expected a JSON object, got {type(ph).__name__}")
        for k in ph:
            if k not in PHOTO_KEYS:
                raise _fail(src, f"{key}.{k}", f"unknown key (expected: {', '.join(sorted(PHOTO_KEYS))})")
        for k in ("image", "camera", "lighting"):
            if k not in ph:
                raise _fail(src, f"{key}.{k}", "missing required key")
        img_path = _path(base, ph["image"], src, f"{key}.image")
        if img_path.suffix.lower() != ".exr":
            raise _fail(src, f"{key}.image", f"expected a linear HDR .exr, got {img_path.name!r}")
        cam = _camera(base, ph["camera"], src, f"{key}.camera")
        mask_path = None
        if ph.get("mask") is not None:
            mask_path = _path(base, ph["mask"], src, f"{key}.mask")
        light = ph["lighting"]
        if not isinstance(light, dict):
            raise _fail(src, f"{key}.lighting", f"expected {{\"env\": ..., \"sun\": ...}}, got {light!r}")
        for k in light:
            if k not in LIGHTING_KEYS:
                raise _fail(src, f"{key}.lighting.{k}", "unknown key (expected env, sun)")
        env_path = sun_path = None
        if light.get("env") is not None:
            env_path = _path(base, light["env"], src, f"{key}.lighting.env")
        if light.get("sun") is not None:
            sun_path = _path(base, light["sun"], src, f"{key}.lighting.sun")
        if env_path is None and sun_path is None:
            raise _fail(src, f"{key}.lighting", "needs an env map, a sun, or both")
        sun = None
        if sun_path is not None:
            if sun_path not in sun_cache:
                try:
                    sun_cache[sun_path] = load_sun(sun_path)
                except LightingError as exc:
                    raise _fail(src, f"{key}.lighting.sun", str(exc)) from None
            sun = sun_cache[sun_path]
        env = image = mask = clipped = None
        if load_images:
            if env_path is not None:
                if env_path not in env_cache:
                    env_cache[env_path] = load_env(env_path, src, f"{key}.lighting.env")
                env = env_cache[env_path]
            image, meta = _load_rgb(img_path, src, f"{key}.image")
            if image.shape[:2] != (cam.height, cam.width):
                raise _fail(src, f"{key}.image", f"photo is {image.shape[1]}x{image.shape[0]}, "
                                                 f"camera is {cam.width}x{cam.height}")
            if not np.any(np.isfinite(image) & (image > 0)):
                raise _fail(src, f"{key}.image", "photo has no finite positive pixel")
            cl = meta.get("channels", {}).get("clipped")
            clipped = None if cl is None else (cl != 0)
            if mask_path is not None:
                mask = _load_mask(mask_path, image.shape[:2], src, f"{key}.mask")
        photos.append(PhotoInput(i, img_path, image, mask, clipped, cam,
                                 Lighting(env_path, env, sun, sun_path), str(ph.get("name", ""))))
    extra = {k: doc[k] for k in doc if k in OPTIONAL_TOP_KEYS}
    return SolveInput(p, mesh, (size[0], size[1]), dict(bsdf), tuple(photos), extra)

