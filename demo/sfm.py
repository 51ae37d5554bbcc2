"""The demo's poses from structure-from-motion: pycolmap on the virtual photos, aligned by GCPs.

``unlight demo --poses sfm`` solves the albedo a second time, with camera poses that nobody
gave it: the virtual world photographs the temple for photogrammetry
(:func:`sim.sfm_views.render_sfm_views`: a ring of views around it), the session's own
structure photos join them (8-bit previews of their HDRs, upsampled to the ring views'
size so one intrinsic calibration serves all), and ``unlight scene poses`` runs pycolmap on
the lot. The photos are named in walking order around the temple (their azimuth), so that
``--matcher sequential --overlap N`` only pairs a photo with its neighbours on the ring: the
virtual temple is mirror-symmetric, and exhaustive matching pairs views from opposite sides
and folds part of the ring (docs/poses.md). The order is the walk's, taken from the rig's
shot records, as a field team knows where it walked; the poses themselves come from
pycolmap alone.

The structure photos' poses (renamed to their shot stems ``0000`` …, scaled back to the HDRs'
size) form the poses folder ``scene build --gcp`` aligns with the temple's ground control
points (``unlight sim gcp``: the targets picked in the structure photos). The true poses are
used only to measure: :func:`pose_errors` compares the aligned cameras with the truth
(rotation angle, centre distance) and counts the photos that came out folded.

Public objects: :func:`sfm_poses`, :func:`pose_errors`, :func:`walk_name`,
:func:`azimuth_deg`, :func:`write_previews`, :func:`subset_poses`, :data:`FOLDED_DEG`,
:data:`SFM_VIEWS`, :data:`MIN_SFM_WIDTH`.
"""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from rigs.camera import Camera
from rigs.errors import DemoError

#: photogrammetry views on the ring (15° apart), the sequential matcher's overlap
SFM_VIEWS = 24
SFM_OVERLAP = 12
#: the SfM photos are at least this wide (the structure photos are upsampled to their size)
MIN_SFM_WIDTH = 1152
#: a photo whose aligned rotation is this far from the truth counts as folded (mirrored)
FOLDED_DEG = 10.0


def azimuth_deg(cam: Camera) -> float:
    """The camera centre's azimuth around the temple, degrees in [0, 360) (from −Z toward +X,
    the convention of :func:`sim.sfm_views.ring_cameras`)."""
    c = cam.position
    return float(math.degrees(math.atan2(c[0], -c[2])) % 360.0)


def walk_name(cam: Camera, stem: str) -> str:
    """A photo name that sorts in walking order around the temple: ``a0225_0004``."""
    return f"a{int(round(10 * azimuth_deg(cam))) % 3600:04d}_{stem}"


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle of the rotation between two 3×3 rotations, degrees."""
    dR = np.asarray(a, np.float64).T @ np.asarray(b, np.float64)
    return float(math.degrees(math.acos(float(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0)))))


def pose_errors(estimated: dict[str, Camera], truth: dict[str, Camera], *,
                folded_deg: float = FOLDED_DEG) -> dict[str, Any]:
    """Aligned cameras against the true ones (both in the world frame).

    Returns
    -------
    dict
        ``photos`` {stem: {"rotation_deg", "centre_m"}}, ``n``, ``rotation_deg_median``,
        ``rotation_deg_max``, ``centre_m_median``, ``centre_m_max`` (over the photos that are
        not folded), ``folded`` (stems whose rotation error exceeds ``folded_deg``),
        ``missing`` (true stems without an estimate).

    Raises
    ------
    DemoError
        An estimated stem has no true camera.
    """
    unknown = sorted(set(estimated) - set(truth))
    if unknown:
        raise DemoError(f"demo: poses {', '.join(unknown[:5])} have no true camera to compare with")
    rows = {}
    for stem in sorted(estimated):
        e, t = estimated[stem], truth[stem]
        rows[stem] = {"rotation_deg": rotation_error_deg(e.world_from_camera[:3, :3], t.world_from_camera[:3, :3]),
                      "centre_m": float(np.linalg.norm(e.position - t.position))}
    folded = [s for s, r in rows.items() if r["rotation_deg"] > folded_deg]
    good = [r for s, r in rows.items() if s not in folded]
    rot = np.array([r["rotation_deg"] for r in good])
    cen = np.array([r["centre_m"] for r in good])
    return {"photos": rows, "n": len(rows), "folded": folded, "folded_deg": folded_deg,
            "missing": sorted(set(truth) - set(estimated)),
            "rotation_deg_median": float(np.median(rot)) if len(rot) else None,
            "rotation_deg_max": float(rot.max()) if len(rot) else None,
            "centre_m_median": float(np.median(cen)) if len(cen) else None,
            "centre_m_max": float(cen.max()) if len(cen) else None}


def write_previews(hdrs: dict[str, Path], names: dict[str, str], out_dir: Path, factor: int) -> dict[str, Path]:
    """8-bit previews of HDR photos (:func:`scene.sfm.load_preview`), upsampled ``factor``×
    (bicubic, OpenCV's pixel-centre convention, as :meth:`rigs.camera.Camera.scaled`), written
    as ``out_dir/<names[stem]>.png``; returns {stem: path}."""
    import cv2

    from scene.sfm import load_preview

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    for stem, hdr in hdrs.items():
        img = load_preview(hdr)
        if factor != 1:
            img = cv2.resize(img, (img.shape[1] * factor, img.shape[0] * factor), interpolation=cv2.INTER_CUBIC)
        p = out_dir / f"{names[stem]}.png"
        if not cv2.imwrite(str(p), img[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 3]):
            raise DemoError(f"{p}: cannot write the SfM preview")
        paths[stem] = p
    return paths


def subset_poses(src: Path, dst: Path, rename: dict[str, str], factor: float) -> dict[str, Any]:
    """The poses of ``rename``'s photos from the poses folder ``src`` into ``dst``, each renamed
    (SfM name → session stem) and scaled by ``factor`` (to the HDRs' size), with the sparse
    points and the report (frame ``"sfm"``); returns ``{"written": [...], "missing": [...]}``."""
    from scene.poses import read_points_ply, read_poses, read_report, write_poses

    cams = read_poses(src)
    rep = read_report(src)
    got = {new: cams[old].scaled(factor) for old, new in rename.items() if old in cams}
    missing = sorted(new for old, new in rename.items() if old not in cams)
    if not got:
        raise DemoError(f"demo: structure-from-motion ({src}) registered none of the session's structure photos")
    info = {}
    for old, new in rename.items():
        d = (rep.get("photos") or {}).get(old)
        if old in cams and isinstance(d, dict) and isinstance(d.get("reprojection_px"), (int, float)):
            # the reprojection error in pixels of the HDR, not of the upsampled preview
            info[new] = {"reprojection_px": float(d["reprojection_px"]) * factor}
    pts = cols = None
    if (src / "points.ply").is_file():
        pts, cols = read_points_ply(src / "points.ply")
    if dst.exists():
        shutil.rmtree(dst)
    write_poses(dst, got, points=pts, colors=cols, info=info,
                report={"frame": "sfm", "source": f"unlight scene poses ({src}), the session's structure photos",
                        "sfm_names": {new: old for old, new in rename.items()}, "unregistered": missing})
    return {"written": sorted(got), "missing": missing}


def sfm_poses(session: Path, out: Path, world, *, stages, calibrated: Path, views: int = SFM_VIEWS,
              overlap: int = SFM_OVERLAP, min_width: int = MIN_SFM_WIDTH) -> dict[str, Any]:
    """Poses of the session's structure photos by pycolmap, and the GCP picks to align them.

    Writes ``out/views`` (the SfM photos), ``out/camera.json`` (their intrinsics),
    ``out/reconstruction`` (``scene poses``' folder, every photo), ``out/poses`` (the
    structure photos only, at their HDRs' size) and ``out/gcp.csv`` (``sim gcp``).

    Returns
    -------
    dict
        ``poses``, ``gcp`` (``scene build`` arguments), ``reconstruction``, ``truth`` ({SfM
        name: true Camera} of every photo, for :func:`pose_errors`), ``structure`` ({session
        stem: SfM name}), ``views``, ``size``, ``overlap``, ``missing``.

    Raises
    ------
    DemoError
        A shot without a known structure camera or calibrated HDR, or a stage failed.
    """
    from rigs.atomic import atomic_write_json
    from rigs.camera import camera_from_dict
    from rigs.session import load_session
    from sim.sfm_views import render_sfm_views

    state = load_session(session)
    struct: dict[str, Camera] = {}
    hdrs: dict[str, Path] = {}
    for s in range(world.n_shots):
        c = (state.shots.get(s, {}).get("cameras") or {}).get("structure")
        if c is None:
            raise DemoError(f"demo: the session has no known structure camera for shot {s}")
        stem = f"{s:04d}"
        struct[stem] = c if isinstance(c, Camera) else camera_from_dict(c, f"{session}: shot {s}")
        hdrs[stem] = calibrated / "hdr" / "structure" / f"{stem}.exr"
        if not hdrs[stem].is_file():
            raise DemoError(f"demo: {hdrs[stem]}: no calibrated HDR for shot {s}")
    w0, h0 = next(iter(struct.values())).width, next(iter(struct.values())).height
    factor = max(1, math.ceil(min_width / w0))
    W, H = w0 * factor, h0 * factor
    out.mkdir(parents=True, exist_ok=True)
    vdir = out / "views"
    if vdir.exists():
        shutil.rmtree(vdir)
    with stages.timed("sfm views"):
        raw = out / "render"
        ring = render_sfm_views(world, views, width=W, height=H, out_dir=raw, spp=4)
        vdir.mkdir()
        truth: dict[str, Camera] = {}
        for stem, cam in ring.items():
            name = walk_name(cam, stem)
            os.replace(raw / f"{stem}.png", vdir / f"{name}.png")
            truth[name] = cam
        shutil.rmtree(raw, ignore_errors=True)
        names = {stem: walk_name(cam, stem) for stem, cam in struct.items()}
        write_previews(hdrs, names, vdir, factor)
        for stem, cam in struct.items():
            truth[names[stem]] = cam.scaled(factor)
    cam_json = out / "camera.json"
    K = next(iter(ring.values()))
    atomic_write_json(cam_json, {**Camera(W, H, K.K, np.eye(4)).to_dict(), "source": "the virtual structure camera's "
                                 "intrinsics (a field team's 'calibrate intrinsics')"})
    rec = out / "reconstruction"
    photos = sorted(str(p) for p in vdir.glob("*.png"))
    stages.run("sfm poses", ["scene", "poses", *photos, "--camera", str(cam_json), "-o", str(rec),
                             "--matcher", "sequential", "--overlap", str(overlap)])
    poses_dir = out / "poses"
    sub = subset_poses(rec, poses_dir, {v: k for k, v in names.items()}, 1.0 / factor)
    gcp = out / "gcp.csv"
    stages.run("sfm gcp", ["sim", "gcp", str(session), "-o", str(gcp)])
    return {"poses": poses_dir, "gcp": gcp, "reconstruction": rec, "truth": truth, "structure": names,
            "views": views, "size": [W, H], "factor": factor, "overlap": overlap, "missing": sub["missing"]}


def _similarity(d: dict[str, Any]):
    from scene.similarity import Similarity

    return Similarity(float(d["scale"]), np.asarray(d["R"], np.float64), np.asarray(d["t"], np.float64))


def sfm_pose_report(sfm: dict[str, Any], build: dict[str, Any]) -> dict[str, Any]:
    """The SfM run's pose errors after ``scene build``'s alignment (its ICP similarity where it
    ran, else the GCP one) against the truth: every photo of the reconstruction, and the
    structure photos the solve used (named by their shot stems).

    Returns
    -------
    dict
        ``photos`` (how many were given to SfM), ``registered``, ``unregistered`` (SfM names),
        ``all`` and ``structure`` (:func:`pose_errors` summaries; ``structure.photos`` per
        stem), ``refused`` (scene build's refusals, stem → reason), ``alignment_rms_m``,
        ``icp`` (RMS distance before → after, m, or None), ``similarity_from``.
    """
    from scene.poses import read_poses

    al = build.get("alignment") or {}
    icp = build.get("icp")
    if not al and not icp:
        raise DemoError("demo: the SfM scene's build report has no alignment")
    sim = _similarity((icp or al)["similarity"])
    rec = read_poses(sfm["reconstruction"])
    truth = sfm["truth"]
    aligned = {k: sim.apply_camera(c) for k, c in rec.items() if k in truth}
    every = pose_errors(aligned, truth)
    by_stem = {stem: aligned[name] for stem, name in sfm["structure"].items() if name in aligned}
    struct_truth = {stem: truth[name] for stem, name in sfm["structure"].items()}
    structure = pose_errors(by_stem, struct_truth)
    return {"photos": len(truth), "registered": len(aligned), "views": sfm["views"], "size": sfm["size"],
            "matcher": "sequential", "overlap": sfm["overlap"],
            "unregistered": sorted(set(truth) - set(aligned)),
            "all": {k: v for k, v in every.items() if k != "photos"}, "structure": structure,
            "refused": dict(build.get("refused") or {}), "alignment_rms_m": al.get("rms_m"),
            "icp": None if not icp else [icp.get("rms_before_m"), icp.get("rms_after_m")],
            "similarity_from": "icp" if icp else "gcp"}
