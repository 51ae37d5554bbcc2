"""Structure-from-motion with pycolmap: photos + a calibrated camera → one pose per photo.

``unlight scene poses`` runs COLMAP's pipeline (Schönberger & Frahm 2016, "Structure-from-
Motion Revisited") through pycolmap 4.x: SIFT features (``extract_features``), exhaustive or
sequential matching with geometric verification (``match_exhaustive`` / ``match_sequential``),
then incremental mapping (``incremental_mapping``). The camera's intrinsics come from the
camera JSON (``unlight calibrate intrinsics``) and stay fixed unless asked to be refined:
with a good calibration, fixed intrinsics keep the poses from trading focal length for
depth. COLMAP works in a temporary folder (its database, the 8-bit images it reads, its
model), never in the output folder; the model is then read back through
:func:`scene.reconstruction.read_colmap`, so the same conversion — COLMAP's (0.5, 0.5)
pixel centre, ``cam_from_world`` → ``world_from_camera``, the camera model → K + ``dist`` —
serves computed and imported poses alike.

Photos: JPEG and PNG are given to COLMAP as they are; 16-bit or float TIFF, RAW/DNG and EXR
are turned into full-resolution 8-bit previews first (RAW: the visible mosaic through
:func:`calibrate.raw.read_raw`, black/white levels, bilinear demosaic, the as-shot white
balance; EXR/float: linear → an exposure that puts the 99th percentile of luminance at 0.9,
sRGB encoding). SIFT only needs the structure, not the colorimetry.

Each registered photo gets its mean reprojection error in pixels (over the sparse points it
sees); a photo above ``max_reprojection_px`` is refused by name, like the photos the mapper
could not register.

Public objects: :func:`run_sfm`, :class:`SfmResult`, :func:`load_preview`, :func:`to_srgb8`, :class:`SfmError`,
:data:`PHOTO_SUFFIXES`, :data:`MATCHERS`.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rigs.camera import Camera
from rigs.errors import UnlightError

MATCHERS = ("exhaustive", "sequential")
JPEG_PNG = (".jpg", ".jpeg", ".png")
TIFF = (".tif", ".tiff")
EXR = (".exr",)
RAW = (".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw", ".kdc", ".raw", ".3fr",
       ".iiq", ".erf", ".mef", ".mos", ".nrw", ".x3f")
PHOTO_SUFFIXES = JPEG_PNG + TIFF + EXR + RAW


class SfmError(UnlightError):
    """Structure-from-motion cannot run or found nothing: the photo or stage, and the reason."""


@dataclass
class SfmResult:
    """What :func:`run_sfm` found.

    Attributes
    ----------
    cameras : {photo stem: Camera} — the accepted photos, SfM frame
    info : {stem: dict} — per photo: ``reprojection_px``, ``points``, ``image``, ``model``, ``source``
    points, colors : (N, 3) — the sparse points (SfM frame) and their colours
    unregistered : [photo file names] the mapper could not place
    refused : {photo file name: reason} — registered but over the reprojection limit
    timings : {stage: seconds}
    notes : list of str
    """

    cameras: dict[str, Camera]
    info: dict[str, dict[str, Any]]
    points: np.ndarray | None
    colors: np.ndarray | None
    unregistered: list[str] = field(default_factory=list)
    refused: dict[str, str] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    mean_reprojection_px: float | None = None


def to_srgb8(linear: np.ndarray) -> np.ndarray:
    """Linear RGB (≥ 0) → 8-bit sRGB, exposed so the 99th percentile of luminance is ~0.9
    (a robust white point: a dark background or a few specular pixels do not move it)."""
    x = np.nan_to_num(np.asarray(linear, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    x = np.maximum(x, 0)
    lum = x @ np.array([0.2126, 0.7152, 0.0722], np.float32) if x.ndim == 3 else x
    sample = lum[:: max(1, lum.shape[0] // 512), :: max(1, lum.shape[1] // 512)]
    p = float(np.percentile(sample, 99.0))
    if p > 0:
        x *= np.float32(0.9 / p)
    np.clip(x, 0, 1, out=x)
    enc = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4, dtype=np.float32) - 0.055)
    return np.round(enc * 255).astype(np.uint8)


def load_preview(path: str | os.PathLike[str]) -> np.ndarray:
    """An 8-bit RGB (H, W, 3) preview of any photo SfM takes (see the module docstring)."""
    import cv2

    p = Path(path)
    suf = p.suffix.lower()
    if suf in RAW:
        from calibrate.demosaic import demosaic_bilinear
        from calibrate.raw import read_raw

        fr = read_raw(p)
        black = np.tile(fr.black, (fr.mosaic.shape[0] // 2 + 1, fr.mosaic.shape[1] // 2 + 1))
        black = black[: fr.mosaic.shape[0], : fr.mosaic.shape[1]]
        m = (fr.mosaic.astype(np.float32) - black.astype(np.float32)) / np.float32(fr.white - fr.black.max())
        rgb = demosaic_bilinear(np.maximum(m, 0), fr.cfa)
        if fr.as_shot_neutral is not None:
            rgb /= fr.as_shot_neutral.astype(np.float32)
        return to_srgb8(rgb)
    if suf in EXR:
        from calibrate.exr import read_exr

        rgb, _ = read_exr(p, extra_channels=False)
        return to_srgb8(rgb)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SfmError(f"{p}: cannot read the photo (not a {suf.lstrip('.').upper() or 'image'} file OpenCV "
                       "decodes, or corrupt)")
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = img[:, :, :3][:, :, ::-1]  # BGR(A) → RGB
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    if img.dtype == np.uint16:
        return np.round(img.astype(np.float32) / 257.0).astype(np.uint8)
    return to_srgb8(img.astype(np.float32))


def _image_size(p: Path) -> tuple[int, int]:
    """(width, height) of a JPEG/PNG from its header (PIL; nothing decoded)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(p) as im:
            return int(im.width), int(im.height)
    except (UnidentifiedImageError, OSError) as exc:
        raise SfmError(f"{p}: cannot read the photo ({exc})") from None


def colmap_camera_params(cam: Camera) -> tuple[str, list[float]]:
    """(COLMAP model name, parameters) of our camera's intrinsics (COLMAP pixel centres)."""
    if cam.K[0, 1] != 0:
        raise SfmError("camera: skew is not supported by COLMAP")
    fx, fy, cx, cy = cam.fx, cam.fy, cam.cx + 0.5, cam.cy + 0.5
    k1, k2, p1, p2, k3 = (float(v) for v in cam.dist)
    if not np.any(cam.dist):
        return "PINHOLE", [fx, fy, cx, cy]
    if k3 == 0:
        return "OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2]
    return "FULL_OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]


Stage = Callable[[str, int, int], None]


def run_sfm(photos: list[str | os.PathLike[str]], camera: Camera, *, refine_intrinsics: bool = False,
            max_reprojection_px: float | None = None, matcher: str = "exhaustive",
            max_features: int = 8192, threads: int = -1, overlap: int = 10, progress: Stage | None = None,
            workdir: str | os.PathLike[str] | None = None, seed: int = 0) -> SfmResult:
    """Structure-from-motion of ``photos`` taken with ``camera`` (its intrinsics; pose ignored).

    Parameters
    ----------
    photos : paths — JPEG/PNG/TIFF, RAW/DNG, EXR; file stems must be unique
    camera : Camera — intrinsics (K, dist) and the image size the photos must have
    refine_intrinsics : bool — let bundle adjustment refine focal length(s) and distortion (the
        principal point stays: refining it on a ring of narrow views drifts)
    max_reprojection_px : float, optional — refuse photos whose mean reprojection error is larger
    matcher : ``"exhaustive"`` (every pair; best up to ~200 photos) or ``"sequential"`` (photos
        in the order given, each with its ``overlap`` successors; for walks around a building, and
        for symmetric buildings whose opposite faces look alike)
    overlap : successors each photo is matched with (sequential matcher)
    max_features : SIFT features per image
    threads : CPU threads (-1 = all)
    progress : callable(stage, done, total), optional — called as each stage starts and ends
    workdir : folder for COLMAP's database and model (default: a temporary folder, removed)
    seed : random seed of COLMAP's RANSAC and mapper (reproducible runs)

    Raises
    ------
    SfmError
        No photos, an unknown suffix, duplicate stems, a size that disagrees with the camera,
        unreadable photos, or a reconstruction that registered fewer than two photos.
    """
    import pycolmap

    from scene.reconstruction import read_colmap

    pycolmap.logging.minloglevel = int(os.environ.get("UNLIGHT_COLMAP_LOG", "2"))  # COLMAP's glog: errors only
    if matcher not in MATCHERS:
        raise SfmError(f"matcher must be one of {', '.join(MATCHERS)}, got {matcher!r}")
    paths = [Path(p) for p in photos]
    if len(paths) < 2:
        raise SfmError(f"structure-from-motion needs at least 2 photos, got {len(paths)}")
    stems: dict[str, Path] = {}
    for p in paths:
        if p.suffix.lower() not in PHOTO_SUFFIXES:
            raise SfmError(f"{p}: not a photo this reads (suffix {p.suffix or 'none'}; expected JPEG, PNG, TIFF, "
                           "RAW/DNG or EXR)")
        if not p.is_file():
            raise SfmError(f"{p}: no such photo")
        if p.stem in stems:
            raise SfmError(f"{stems[p.stem]} and {p}: two photos with the same file stem {p.stem!r} (the camera files "
                           "are named <stem>.json): rename one")
        stems[p.stem] = p
    say = progress or (lambda stage, done, total: None)
    timings: dict[str, float] = {}
    own_tmp = workdir is None
    work = Path(tempfile.mkdtemp(prefix="unlight-sfm-")) if own_tmp else Path(workdir)  # type: ignore[arg-type]
    try:
        img_dir = work / "images"
        img_dir.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        names: dict[str, str] = {}
        for i, p in enumerate(paths):
            say("photos", i, len(paths))
            suf = p.suffix.lower()
            if suf in JPEG_PNG:
                w, h = _image_size(p)
                name = p.stem + suf
                dst = img_dir / name
                try:
                    os.symlink(p.resolve(), dst)
                except OSError:
                    shutil.copyfile(p, dst)
            else:
                import cv2

                img = load_preview(p)
                h, w = img.shape[:2]
                name = p.stem + ".png"
                if not cv2.imwrite(str(img_dir / name), img[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1]):
                    raise SfmError(f"{img_dir / name}: cannot write the preview for COLMAP")
            if (w, h) != (camera.width, camera.height):
                raise SfmError(f"{p}: the photo is {w}×{h} but the camera is {camera.width}×{camera.height} "
                               "(photograph at the calibrated size, or calibrate at this one)")
            names[name] = p.name
        say("photos", len(paths), len(paths))
        timings["photos"] = time.perf_counter() - t0

        db = work / "database.db"
        if db.exists():
            db.unlink()
        model, params = colmap_camera_params(camera)
        notes: list[str] = []
        ro = pycolmap.ImageReaderOptions()
        ro.camera_model = model
        ro.camera_params = ",".join(repr(float(v)) for v in params)
        eo = pycolmap.FeatureExtractionOptions()
        eo.num_threads = threads
        eo.sift.max_num_features = int(max_features)
        t0 = time.perf_counter()
        say("features", 0, 1)
        pycolmap.extract_features(db, img_dir, image_names=sorted(names), camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=ro, extraction_options=eo, device=pycolmap.Device.cpu)
        say("features", 1, 1)
        timings["features"] = time.perf_counter() - t0

        mo = pycolmap.FeatureMatchingOptions()
        mo.num_threads = threads
        mo.guided_matching = True
        vo = pycolmap.TwoViewGeometryOptions()
        vo.ransac.random_seed = seed
        t0 = time.perf_counter()
        say("matching", 0, 1)
        if matcher == "exhaustive":
            pycolmap.match_exhaustive(db, matching_options=mo, verification_options=vo, device=pycolmap.Device.cpu)
        else:
            po = pycolmap.SequentialPairingOptions()
            po.overlap = int(overlap)
            po.quadratic_overlap = False
            pycolmap.match_sequential(db, matching_options=mo, pairing_options=po, verification_options=vo,
                                      device=pycolmap.Device.cpu)
        say("matching", 1, 1)
        timings["matching"] = time.perf_counter() - t0

        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = threads
        opts.random_seed = seed
        opts.min_model_size = 2
        opts.multiple_models = False
        opts.ba_refine_focal_length = refine_intrinsics
        opts.ba_refine_principal_point = False  # COLMAP's own advice: ill-conditioned, it drifts
        opts.ba_refine_extra_params = refine_intrinsics
        opts.mapper.abs_pose_refine_focal_length = refine_intrinsics
        opts.mapper.abs_pose_refine_extra_params = refine_intrinsics
        sparse = work / "sparse"
        if sparse.exists():
            shutil.rmtree(sparse)
        sparse.mkdir()
        t0 = time.perf_counter()
        say("mapping", 0, 1)
        recs = pycolmap.incremental_mapping(db, img_dir, sparse, options=opts)
        say("mapping", 1, 1)
        timings["mapping"] = time.perf_counter() - t0
        if not recs:
            raise SfmError(f"structure-from-motion: no reconstruction from {len(paths)} photos (too few matches "
                           "between them: more overlap, more texture, or --matcher exhaustive)")
        best = max(recs.values(), key=lambda r: r.num_reg_images())
        if best.num_reg_images() < 2:
            raise SfmError("structure-from-motion: fewer than 2 photos registered")
        text = work / "model"
        text.mkdir(exist_ok=True)
        best.write_text(str(text))
        rec = read_colmap(text)
    finally:
        if own_tmp:
            shutil.rmtree(work, ignore_errors=True)

    by_name = {Path(info["image"]).stem: names.get(info["image"], info["image"]) for info in rec.info.values()}
    cameras: dict[str, Camera] = {}
    info: dict[str, dict[str, Any]] = {}
    refused: dict[str, str] = {}
    for stem, cam in rec.cameras.items():
        d = dict(rec.info[stem])
        original = by_name.get(stem, stem)
        d["image"] = original
        d["source"] = "unlight scene poses (pycolmap " + getattr(pycolmap, "__version__", "?") + ")"
        d["model"] = "refined " + d.get("model", "") if refine_intrinsics else d.get("model", "")
        err = d.get("reprojection_px")
        if max_reprojection_px is not None and (err is None or err > max_reprojection_px):
            why = ("no sparse points seen" if err is None else
                   f"mean reprojection error {err:.2f} px > {max_reprojection_px:g} px")
            refused[original] = why
            continue
        cameras[stem] = cam
        info[stem] = d
    registered = set(rec.cameras)
    unregistered = [p.name for p in paths if p.stem not in registered]
    errs = [v["reprojection_px"] for v in info.values() if "reprojection_px" in v]
    if refine_intrinsics:
        notes.append("intrinsics refined by bundle adjustment (each camera file holds the refined K and dist)")
    return SfmResult(cameras, info, rec.points, rec.colors, unregistered, refused, timings, notes,
                     float(np.mean(errs)) if errs else None)
