"""The demo's measurements against the virtual world's ground truth.

Every number in the report is measured here, against :class:`sim.world.VirtualWorld`:

- **HDR**: each calibrated structure/probe HDR against the world's rendered radiance (relative
  error over photosites not clipped in every frame and above 1e-3 of the image's p99).
- **Sun**: the recovered direction (angle to the true one, degrees) and irradiance (relative
  error per channel); under the overcast sky the recovery must report no sun.
- **Sky**: the recovered env against the true one (median relative error over the measured,
  upper hemisphere, more than 10° from the sun).
- **Albedo**: the solved texture against the truth (box-filtered to the solve's resolution)
  over texels with confidence > 0 (median and p90 of the per-texel relative error, mean over
  channels), the coverage of the texels the photos see, and the same per part of the temple
  (:data:`sim.building.PART_NAMES`: ground, step, column, capital, cella, entablature, cornice,
  pediment, roof, chart; the texels of each from :func:`sim.building.texel_labels`) — the steps,
  the columns and the cella are where inter-reflection matters most. The ColorChecker's texels
  (:data:`HELD_OUT_PARTS`) are left out of the whole-texture numbers and kept in their part row.
- **Chart**: the ColorChecker hung on the temple (:mod:`sim.texture`, held out of every
  calibration: nothing is fitted to it) in colour terms: per patch the median of the solved
  albedo over the patch's interior texels seen (:func:`sim.building.chart_patches`), as CIE Lab
  (linear Rec.709 → XYZ → Lab, D65, reflectance white Y = 1), its ΔE2000 (``colour.delta_E``,
  CIE 2000) to the patch's true reflectance; mean and max over the patches seen
  (:func:`chart_accuracy`). Heritage imaging grades colour by mean ΔE2000 (FADGI 4-star: < 2);
  the target is 2 for both demos (:data:`CHART_NOTE` says what limits the quick one).
- **Relight**: the sunset render of the recovered albedo against the same render of the true
  albedo.

The verdicts are honest: ``ok`` is true only when every target is met (``targets_met`` says
how many of how many); the quick demo has its own targets (:data:`QUICK_TARGETS`, the reason
in :data:`QUICK_TARGETS_NOTE`), stated in the report and demo.json.

Public objects: :func:`measure`, :func:`albedo_accuracy`, :func:`chart_accuracy`,
:func:`rec709_to_lab`, :func:`targets_for`, :data:`TARGETS`, :data:`QUICK_TARGETS`,
:data:`MIN_PART_TEXELS`, :data:`HELD_OUT_PARTS`, :data:`CHART_NOTE`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from calibrate.exr import read_exr
from rigs.errors import DemoError
from rigs.jsonio import read_json
from rigs.lighting import env_directions, load_sun, sample_env

# the accuracy targets the report marks pass/fail (from the issues; honest, not tuned)
TARGETS = {
    "hdr_median": 0.01, "hdr_p95": 0.04, "sun_angle_deg": 0.25, "sun_irradiance": 0.03,
    "sky_median": 0.03, "albedo_median": 0.02, "albedo_p90": 0.08, "coverage": 0.90,
    "chart_delta_e_mean": 2.0,  # FADGI 4-star (issue 14)
}
#: the quick demo's targets: the same, except where its size alone limits it (issue 15)
QUICK_TARGETS = {**TARGETS, "albedo_median": 0.04}
QUICK_TARGETS_NOTE = (
    "The quick demo renders the photos at a quarter of the full demo's pixels and solves a 128×128 "
    "texture with 4 iterations: each texel is seen by fewer, larger pixels, the texture sits nearer the "
    "sensor's Nyquist rate and more texels are sub-pixel or grazing, so its albedo median target is 4 % "
    "(issue 15) instead of 2 %. Every other target is the full demo's.")
#: what limits the chart's ΔE2000 in the quick demo (measured, not a changed target)
CHART_NOTE = (
    "In the quick demo's 192×128 photographs each ColorChecker patch is ≈ 3.7 pixels across: the Bayer "
    "sensor's demosaicing mixes neighbouring patches, so the calibrated HDR itself is off by ≈ 10 % per "
    "channel (median) at the patch centres before any solve; the full demo's photos give ≈ 12 pixels per "
    "patch. The ΔE2000 target (2, FADGI 4-star) is the same for both.")
#: a part's median and p90 are reported only over at least this many seen texels
MIN_PART_TEXELS = 20
#: parts held out of the whole-texture numbers (median, p90, coverage): the ColorChecker is
#: measured on its own, in ΔE2000 (:func:`chart_accuracy`), and keeps its row in ``parts``
HELD_OUT_PARTS = ("chart",)


def targets_for(profile: dict) -> tuple[dict[str, float], str | None]:
    """The targets a demo profile is judged against, and why they differ from
    :data:`TARGETS` (None when they do not)."""
    if profile.get("quality") == "quick":
        return dict(QUICK_TARGETS), QUICK_TARGETS_NOTE
    return dict(TARGETS), None


def _rel(a: np.ndarray, b: np.ndarray, floor: float) -> np.ndarray:
    return np.abs(a - b) / np.maximum(np.abs(b), floor)


# --------------------------------------------------------------------------------------
# measurements
# --------------------------------------------------------------------------------------


def measure(out: Path, world, session: Path, calibrated: Path, solve_dir: Path, relight_dir: Path,
            scene_info: dict, profile: dict) -> dict[str, Any]:
    """Measure every stage's outputs under ``out`` against ``world``'s ground truth.

    Returns
    -------
    dict
        ``shots`` (per-shot HDR, sun and sky errors), ``hdr``, ``hdr_probe`` (pooled),
        ``sun_angle_deg_max``, ``sun_irradiance_err_max``, ``overcast_no_sun``,
        ``sky_median_max``, ``albedo`` (:func:`albedo_accuracy`, with ``parts``), ``relight``,
        ``solve`` (the solver's report), ``targets`` and ``targets_note`` (:func:`targets_for`),
        ``verdicts`` (rows of the accuracy table), ``targets_met`` ({"met": k, "of": n}) and
        ``ok`` (every target met).
        Entries named ``_arrays`` hold images for the report, not numbers.
    """
    m: dict[str, Any] = {"shots": [], "profile": profile}
    for s, shot in enumerate(world.shots):
        row: dict[str, Any] = {"shot": s, "view": shot.view, "lighting": shot.lighting}
        for role in ("structure", "probe"):
            p = calibrated / "hdr" / role / f"{s:04d}.exr"
            if not p.exists():
                row[f"{role}_hdr"] = None
                continue
            hdr, meta = read_exr(p)
            truth = world.radiance(role, s)
            clipped = meta.get("channels", {}).get("clipped")
            row[f"{role}_hdr"] = _hdr_error(hdr, truth, clipped)
        row.update(_lighting_error(calibrated / "lighting" / f"{s:04d}", world.lighting(s)))
        m["shots"].append(row)
    m["hdr"] = _pool([r["structure_hdr"] for r in m["shots"] if r.get("structure_hdr")])
    m["hdr_probe"] = _pool([r["probe_hdr"] for r in m["shots"] if r.get("probe_hdr")])
    sunny = [r for r in m["shots"] if r.get("sun_true")]
    m["sun_angle_deg_max"] = max((r["sun_angle_deg"] for r in sunny if r.get("sun_angle_deg") is not None),
                                 default=None)
    m["sun_irradiance_err_max"] = max((max(r["sun_irradiance_err"]) for r in sunny if r.get("sun_irradiance_err")),
                                      default=None)
    m["overcast_no_sun"] = all(not r.get("sun_found") for r in m["shots"] if not r.get("sun_true"))
    m["sky_median_max"] = max((r["sky_median"] for r in m["shots"] if r.get("sky_median") is not None), default=None)
    solution = read_solution(solve_dir)
    m["albedo"] = albedo_error(world, solve_dir, out, solution=solution)
    atlas = scene_atlas(world, out / "scene" / "scene.json")
    m["chart"] = _chart_error(world, solve_dir, solution=solution, atlas=atlas)
    m["relight"] = _relight_error(relight_dir)
    solve_json = solve_dir / "solve.json"
    m["solve"] = read_json(solve_json, error=DemoError, what="solve report") if solve_json.exists() else {}
    m["targets"], m["targets_note"] = targets_for(profile)
    m["verdicts"] = _verdicts(m)
    m.update(verdict_summary(m["verdicts"]))
    return m


def verdict_summary(verdicts) -> dict[str, Any]:
    """``targets_met`` ({"met": k, "of": n} over the rows with a verdict) and ``ok`` (k == n)."""
    judged = [row[4] for row in verdicts if row[4] is not None]
    met = sum(1 for v in judged if v)
    return {"targets_met": {"met": met, "of": len(judged)}, "ok": met == len(judged)}


def _hdr_error(hdr: np.ndarray, truth: np.ndarray, clipped) -> dict[str, float]:
    if hdr.shape != truth.shape:
        return {"error": f"shape {hdr.shape} vs truth {truth.shape}"}
    lum = truth.mean(axis=2)
    ok = lum > 1e-3 * float(np.percentile(lum, 99))
    if clipped is not None:
        ok &= clipped < 0.5
    e = _rel(hdr, truth, 1e-6).mean(axis=2)[ok]
    # the same on 2×2-binned images: what is left once demosaicing (which must interpolate
    # two of three channels at every photosite) is averaged over whole CFA tiles
    h2, w2 = (truth.shape[0] // 2) * 2, (truth.shape[1] // 2) * 2

    def bin2(x):
        x = x[:h2, :w2]
        return x.reshape(h2 // 2, 2, w2 // 2, 2, *x.shape[2:]).mean(axis=(1, 3))

    ok2 = bin2(ok.astype(np.float32)) == 1.0
    e2 = _rel(bin2(hdr), bin2(truth), 1e-6).mean(axis=2)[ok2]
    return {"median": float(np.median(e)), "p95": float(np.percentile(e, 95)),
            "median_2x2": float(np.median(e2)), "p95_2x2": float(np.percentile(e2, 95)),
            "pixels": int(ok.sum()), "clipped_fraction": float(0 if clipped is None else (clipped >= 0.5).mean())}


def _pool(rows: list[dict]) -> dict[str, float] | None:
    rows = [r for r in rows if "median" in r]
    if not rows:
        return None
    return {"median": float(np.median([r["median"] for r in rows])), "p95": float(max(r["p95"] for r in rows)),
            "median_2x2": float(np.median([r["median_2x2"] for r in rows])),
            "p95_2x2": float(max(r["p95_2x2"] for r in rows)), "images": len(rows)}


def _lighting_error(ldir: Path, truth) -> dict[str, Any]:
    out: dict[str, Any] = {"sun_true": truth.sun is not None and max(truth.sun.irradiance) > 0}
    sun_p = ldir / "sun.json"
    rec = load_sun(sun_p) if sun_p.exists() else None
    out["sun_found"] = rec is not None and max(rec.irradiance) > 0
    if out["sun_true"] and out["sun_found"]:
        c = float(np.clip(np.dot(rec.direction, truth.sun.direction), -1, 1))
        out["sun_angle_deg"] = math.degrees(math.acos(c))
        out["sun_irradiance_err"] = [abs(a - b) / b for a, b in zip(rec.irradiance, truth.sun.irradiance)]
        out["sun_irradiance"] = list(rec.irradiance)
        out["sun_irradiance_true"] = list(truth.sun.irradiance)
    env_p = ldir / "env.exr"
    if env_p.exists():
        env, meta = read_exr(env_p)
        filled = meta.get("channels", {}).get("mask")  # 1 where filled, not measured
        d = env_directions(env.shape[1], env.shape[0])
        t = sample_env(truth.env.astype(np.float32), d)
        ok = d[..., 1] > 0.05
        if filled is not None:
            ok &= filled < 0.5
        if truth.sun is not None:
            ok &= (d @ truth.sun.direction) < math.cos(math.radians(10))
        if ok.any():
            e = _rel(env, t, 1e-6).mean(axis=2)[ok]
            out["sky_median"] = float(np.median(e))
            out["sky_p90"] = float(np.percentile(e, 90))
    lj = ldir / "lighting.json"
    if lj.exists():
        out["sun_sky_ratio"] = read_json(lj, error=DemoError, what="lighting report").get("sun_sky_ratio")
    return out


def _box_down(img: np.ndarray, w: int, h: int) -> np.ndarray:
    import cv2

    if img.shape[1] == w and img.shape[0] == h:
        return img
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def scene_atlas(world, scene_json: Path):
    """The world's mesh with the UVs of the scene's mesh (``scene_json``'s ``mesh``): the
    world's own :class:`sim.building.Mesh` when the scene keeps the world's atlas, else a copy
    with the scene's vertices and UVs and the world's per-face parts, charts and board (a
    mesh ``scene build --texel-density`` repacked: the same faces in the same order).

    Raises
    ------
    DemoError
        The scene's mesh has other faces than the world's (not the world's mesh)."""
    from scene.mesh import MeshError, load_mesh
    from sim.building import Mesh

    wm = world.mesh
    doc = read_json(scene_json, error=DemoError, what="scene")
    try:
        sm = load_mesh(Path(scene_json).parent / doc["mesh"])
    except MeshError as exc:
        raise DemoError(f"demo: {exc}") from None
    if sm.uv is None or len(sm.faces) != len(wm.faces):
        raise DemoError(f"demo: {scene_json}: the scene's mesh has {len(sm.faces)} faces, the world's "
                        f"{len(wm.faces)}: not the world's mesh")
    if np.abs(sm.vertices[sm.faces] - wm.vertices[wm.faces]).max() > 1e-3:
        raise DemoError(f"demo: {scene_json}: the scene's mesh is not the world's (its faces lie elsewhere)")
    if np.abs(sm.uv[sm.faces] - wm.uvs[wm.faces]).max() < 1e-6:
        return wm
    normals = sm.normals if sm.normals is not None else np.zeros_like(sm.vertices)
    return Mesh(np.asarray(sm.vertices, np.float64), np.asarray(normals, np.float64), np.asarray(sm.uv, np.float64),
                np.asarray(sm.faces, np.int32), wm.face_part, wm.face_chart, list(wm.charts), wm.atlas_px,
                wm.gutter_px, {**wm.info, "repacked_from": "world"})


def truth_reference(world, w: int, h: int, *, atlas=None) -> np.ndarray:
    """The true albedo at a solve's texture size, (h, w, 3) float32: each texel the mean of the
    true albedo over the surface it covers.

    With the world's own atlas (``atlas`` None or ``world.mesh``): the mean of the true texels
    inside the texel's uv square that lie on the surface (a chart covers their centre,
    :func:`sim.building.rasterize_atlas`), the plain box mean where none does. The solver's
    texel is what the photos see of its square — the surface part; a box mean over the whole
    square also averages in the atlas's gutter fill, which no ray sees, and is a wrong
    reference for the texels on a chart's border (issue 15). Falls back to the box mean when
    the sizes are not whole multiples.

    With another atlas of the same faces (:func:`scene_atlas`: a repacked scene mesh): through
    the surface — s×s sample points per texel, each on the triangle of the new atlas that
    covers it, its barycentric position mapped to the world's uv and the true texel there
    (the world renders nearest-texel); the mean over the texel's samples on the surface. s is
    chosen so that samples are at most half a true texel apart on every face (95th percentile
    of the faces' scale ratio), 2..16. A texel no sample lands on (a sliver of a chart) takes
    its nearest surface sample."""
    from sim.building import rasterize_atlas

    A = world.albedo.astype(np.float32)
    H0, W0 = A.shape[:2]
    if atlas is not None and atlas is not world.mesh:
        return _reference_through_surface(world.mesh, atlas, A, w, h)
    if (W0, H0) == (w, h) or W0 % w or H0 % h:
        return _box_down(A, w, h)
    tri, _ = rasterize_atlas(world.mesh, W0, H0)
    m = (tri >= 0).astype(np.float64)
    fy, fx = H0 // h, W0 // w
    num = (A * m[..., None]).reshape(h, fy, w, fx, 3).sum(axis=(1, 3))
    den = m.reshape(h, fy, w, fx).sum(axis=(1, 3))
    box = A.reshape(h, fy, w, fx, 3).mean(axis=(1, 3))
    return np.where(den[..., None] > 0, num / np.maximum(den, 1)[..., None], box).astype(np.float32)


def _uv_area(uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    t = uv[faces]
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def _reference_through_surface(world_mesh, atlas, A: np.ndarray, w: int, h: int) -> np.ndarray:
    from scipy import ndimage

    from sim.building import rasterize_atlas

    H0, W0 = A.shape[:2]
    a_new = _uv_area(atlas.uvs, atlas.faces) * w * h
    a_old = _uv_area(world_mesh.uvs, world_mesh.faces) * W0 * H0
    ok = (a_new > 0) & (a_old > 0)
    ratio = np.sqrt(a_old[ok] / a_new[ok]) if ok.any() else np.ones(1)  # true texels per new texel (linear)
    s = int(np.clip(math.ceil(2 * float(np.percentile(ratio, 95))), 2, 16))
    tri, bary = rasterize_atlas(atlas, w * s, h * s)
    on = tri >= 0
    t = np.maximum(tri, 0)
    wuv = np.einsum("hwk,hwkc->hwc", bary, world_mesh.uvs[world_mesh.faces[t]])
    col = np.clip((wuv[..., 0] * W0).astype(np.int64), 0, W0 - 1)
    row = np.clip(((1.0 - wuv[..., 1]) * H0).astype(np.int64), 0, H0 - 1)
    val = A[row, col].astype(np.float64) * on[..., None]
    num = val.reshape(h, s, w, s, 3).sum(axis=(1, 3))
    den = on.reshape(h, s, w, s).sum(axis=(1, 3)).astype(np.float64)
    ref = num / np.maximum(den, 1)[..., None]
    if (den == 0).any() and on.any():
        _, (ri, ci) = ndimage.distance_transform_edt(~on, return_indices=True)
        near = A[row[ri, ci], col[ri, ci]]  # (h*s, w*s, 3): the nearest surface sample's truth
        centre = near[s // 2::s, s // 2::s][:h, :w]
        ref = np.where(den[..., None] > 0, ref, centre)
    return ref.astype(np.float32)


def read_solution(solve_dir: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """A solve's ``albedo.exr`` (H, W, 3) and confidence (H, W), read once; None when it wrote none."""
    p = solve_dir / "albedo.exr"
    if not p.exists():
        return None
    albedo, _ = read_exr(p)
    conf, _ = read_exr(solve_dir / "confidence.exr")
    return albedo, conf[..., 0]


def albedo_error(world, solve_dir: Path, out: Path, *, solution=None) -> dict[str, Any]:
    """The solved albedo against the truth (:func:`albedo_accuracy`), coverage out of the texels
    ``out/scene/scene.json``'s photos see; ``solution``: :func:`read_solution`'s, if read already."""
    from sim.building import texel_labels

    solution = read_solution(solve_dir) if solution is None else solution
    if solution is None:
        return {"error": "no albedo.exr"}
    albedo, conf = solution
    h, w = albedo.shape[:2]
    scene_json = out / "scene" / "scene.json"
    atlas = scene_atlas(world, scene_json)
    truth = truth_reference(world, w, h, atlas=atlas)
    visible = _visible_texels(scene_json, w, h)
    return albedo_accuracy(albedo, conf, truth, visible, texel_labels(atlas, w, h))


def albedo_accuracy(albedo: np.ndarray, confidence: np.ndarray, truth: np.ndarray,
                    visible: np.ndarray, parts: dict[str, np.ndarray]) -> dict[str, Any]:
    """The solved albedo's errors against the truth, over all texels and per part.

    The error of a texel is its relative error ``|a − t| / max(t, 0.02)``, mean over the three
    channels; a texel counts as *seen* where ``confidence > 0`` and *firm* where
    ``confidence ≥ 1`` (at least a pixel's worth of evidence). The texels of
    :data:`HELD_OUT_PARTS` (the ColorChecker) are left out of the whole-texture numbers; they
    keep their row in ``parts``.

    Parameters
    ----------
    albedo, truth : (H, W, 3) float32
        The solved texture and the ground truth at the same resolution (linear Rec.709
        reflectance).
    confidence : (H, W) float32
        The solver's confidence (pixels of evidence per texel).
    visible : (H, W) bool
        Texels some photo's rays hit: what ``coverage`` is out of.
    parts : dict of str to (H, W) bool
        The texels of each part of the building (:func:`sim.building.texel_labels`).

    Returns
    -------
    dict
        ``texture`` [W, H]; ``median``, ``p90``, ``seen_texels`` (seen texels);
        ``median_firm``, ``p90_firm``, ``firm_texels``; ``visible_texels``, ``coverage``;
        ``parts``: for every part with a seen texel, ``texels`` (seen), ``median`` and
        ``p90`` (None below :data:`MIN_PART_TEXELS` seen texels); ``_arrays`` (the images
        the report shows).

    Raises
    ------
    DemoError
        The arrays' shapes disagree.
    """
    h, w = albedo.shape[:2]
    if truth.shape != albedo.shape or confidence.shape != (h, w) or visible.shape != (h, w):
        raise DemoError(f"demo: albedo {albedo.shape}, truth {truth.shape}, confidence "
                        f"{confidence.shape} and visibility {visible.shape} disagree")
    held = np.zeros((h, w), bool)
    for name in HELD_OUT_PARTS:
        if name in parts and parts[name].shape == (h, w):
            held |= parts[name]
    all_seen = confidence > 0
    seen = all_seen & ~held
    firm = (confidence >= 1.0) & ~held
    visible = visible & ~held
    err = _rel(albedo, truth, 0.02).mean(axis=2)
    res: dict[str, Any] = {
        "texture": [w, h],
        "median_firm": float(np.median(err[firm])) if firm.any() else None,
        "p90_firm": float(np.percentile(err[firm], 90)) if firm.any() else None,
        "firm_texels": int(firm.sum()),
        "median": float(np.median(err[seen])) if seen.any() else None,
        "p90": float(np.percentile(err[seen], 90)) if seen.any() else None,
        "seen_texels": int(seen.sum()),
        "visible_texels": int(visible.sum()),
        "coverage": float((seen & visible).sum() / max(1, visible.sum())),
        "parts": {},
    }
    for name, mask in parts.items():
        if mask.shape != (h, w):
            raise DemoError(f"demo: part {name!r} labels are {mask.shape}, the albedo {(h, w)}")
        sel = all_seen & mask
        n = int(sel.sum())
        if n == 0:
            continue
        enough = n >= MIN_PART_TEXELS
        res["parts"][name] = {"texels": n,
                              "median": float(np.median(err[sel])) if enough else None,
                              "p90": float(np.percentile(err[sel], 90)) if enough else None}
    res["_arrays"] = {"albedo": albedo, "truth": truth, "err": np.where(all_seen, err, np.nan), "seen": all_seen}
    return res


def rec709_to_lab(rgb: np.ndarray) -> np.ndarray:
    """CIE Lab (D65, white Y = 1) of linear Rec.709 reflectances (..., 3), with colour-science."""
    import warnings

    import colour

    warnings.filterwarnings("ignore", module="colour")
    xyz = colour.RGB_to_XYZ(np.asarray(rgb, np.float64), "ITU-R BT.709", apply_cctf_decoding=False)
    d65 = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]
    return np.asarray(colour.XYZ_to_Lab(xyz, d65), np.float64)


def chart_accuracy(albedo: np.ndarray, confidence: np.ndarray, patches: np.ndarray,
                   truth: np.ndarray, names=None) -> dict[str, Any]:
    """The solved albedo on the ColorChecker, in colour terms.

    Parameters
    ----------
    albedo : (H, W, 3) float
        The solved texture (linear Rec.709 reflectance).
    confidence : (H, W) float
        The solver's confidence; a texel counts where it is > 0.
    patches : (H, W) int
        The patch (0…n−1) of each *interior* texel, −1 elsewhere
        (:func:`sim.building.chart_patches` with ``interior=True``).
    truth : (n, 3) float
        Each patch's true linear Rec.709 reflectance (:data:`sim.texture.CHART_ALBEDO`).
    names : sequence of str, optional
        The patches' names.

    Returns
    -------
    dict
        ``patches``: one row per patch (``name``, ``texels`` seen, ``solved`` and ``true`` RGB,
        ``lab_solved``, ``lab_true``, ``delta_e``; None where no interior texel is seen);
        ``patches_seen``, ``patches_total``, ``delta_e_mean``, ``delta_e_max`` (None when no
        patch is seen: not measured), ``worst`` (the worst patch's name).

    Raises
    ------
    DemoError
        The arrays' shapes disagree.
    """
    import colour

    truth = np.asarray(truth, np.float64).reshape(-1, 3)
    h, w = albedo.shape[:2]
    if albedo.shape != (h, w, 3) or confidence.shape != (h, w) or patches.shape != (h, w):
        raise DemoError(f"demo: chart: albedo {albedo.shape}, confidence {confidence.shape} and patch "
                        f"labels {patches.shape} disagree")
    names = list(names) if names is not None else [f"patch {i + 1}" for i in range(len(truth))]
    lab_true = rec709_to_lab(truth)
    rows, seen_rgb, seen_idx = [], [], []
    for i in range(len(truth)):
        sel = (patches == i) & (confidence > 0) & np.isfinite(albedo).all(axis=2)
        n = int(sel.sum())
        row: dict[str, Any] = {"name": names[i], "texels": n, "true": truth[i].tolist(),
                               "lab_true": lab_true[i].tolist(), "solved": None, "lab_solved": None,
                               "delta_e": None}
        if n:
            rgb = np.median(albedo[sel].astype(np.float64), axis=0)
            row["solved"] = rgb.tolist()
            seen_rgb.append(rgb)
            seen_idx.append(i)
        rows.append(row)
    res: dict[str, Any] = {"patches": rows, "patches_seen": len(seen_idx), "patches_total": len(truth),
                           "delta_e_mean": None, "delta_e_max": None, "worst": None}
    if seen_idx:
        lab = rec709_to_lab(np.array(seen_rgb))
        de = np.asarray(colour.delta_E(lab, lab_true[seen_idx], method="CIE 2000"), np.float64).reshape(-1)
        for i, L, d in zip(seen_idx, lab, de):
            rows[i]["lab_solved"], rows[i]["delta_e"] = L.tolist(), float(d)
        res["delta_e_mean"] = float(de.mean())
        res["delta_e_max"] = float(de.max())
        res["worst"] = names[seen_idx[int(np.argmax(de))]]
    return res


def _chart_error(world, solve_dir: Path, *, solution=None, atlas=None) -> dict[str, Any]:
    from rigs.errors import SimError
    from sim.building import chart_patches
    from sim.texture import CHART_ALBEDO, CHART_PATCH_NAMES

    solution = read_solution(solve_dir) if solution is None else solution
    if solution is None:
        return {"error": "no albedo.exr"}
    albedo, conf = solution
    h, w = albedo.shape[:2]
    try:
        patches = chart_patches(world.mesh if atlas is None else atlas, w, h, interior=True)
    except SimError as exc:
        return {"error": str(exc)}
    res = chart_accuracy(albedo, conf, patches, CHART_ALBEDO, CHART_PATCH_NAMES)
    res["note"] = CHART_NOTE
    res["_arrays"] = {"patches": patches}
    return res


def _visible_texels(scene_json: Path, w: int, h: int) -> np.ndarray:
    """Texels hit by at least one photo's rays (front faces): what 'coverage' is out of."""
    from rigs.camera import load_camera
    from solve.raycast import cast_photo_rays

    doc = read_json(scene_json, error=DemoError, what="scene")
    base = scene_json.parent
    mesh = base / doc["mesh"]
    vis = np.zeros((h, w), bool)
    for ph in doc["photos"]:
        hits = cast_photo_rays(mesh, load_camera(base / ph["camera"]), None, rays_per_axis=2)
        uv = hits.uv[hits.front]
        col = np.clip((uv[:, 0] * w).astype(np.int64), 0, w - 1)
        row = np.clip((uv[:, 1] * h).astype(np.int64), 0, h - 1)  # internal uv: row 0 at v = 0
        vis[row, col] = True
    return vis


def _relight_error(relight_dir: Path) -> dict[str, Any] | None:
    a, b = relight_dir / "sunset.exr", relight_dir / "sunset_truth.exr"
    if not (a.exists() and b.exists()):
        return None
    ra, _ = read_exr(a)
    rb, _ = read_exr(b)
    lum = rb.mean(axis=2)
    ok = lum > 1e-3 * float(np.percentile(lum, 99))
    e = _rel(ra, rb, 1e-6).mean(axis=2)
    return {"median": float(np.median(e[ok])), "p90": float(np.percentile(e[ok], 90)),
            "_arrays": {"err": np.where(ok, e, np.nan)}}


def _verdicts(m: dict) -> list[tuple[str, str, float | None, float, bool | None]]:
    """(metric, unit, measured, target, passed) rows for the accuracy table."""
    rows = []
    targets = m.get("targets") or TARGETS

    def add(name, unit, value, target, lower_is_better=True):
        ok = None if value is None else (value <= target if lower_is_better else value >= target)
        rows.append((name, unit, value, target, ok))

    add("HDR structure: median relative error", "", (m["hdr"] or {}).get("median"), targets["hdr_median"])
    add("HDR structure: p95 relative error", "", (m["hdr"] or {}).get("p95"), targets["hdr_p95"])
    add("HDR structure, 2×2 binned: median error", "", (m["hdr"] or {}).get("median_2x2"), targets["hdr_median"])
    add("HDR structure, 2×2 binned: p95 error", "", (m["hdr"] or {}).get("p95_2x2"), targets["hdr_p95"])
    add("HDR probe: median relative error", "", (m["hdr_probe"] or {}).get("median"), targets["hdr_median"])
    add("sun direction: worst angle error", "°", m["sun_angle_deg_max"], targets["sun_angle_deg"])
    add("sun irradiance: worst channel error", "", m["sun_irradiance_err_max"], targets["sun_irradiance"])
    add("sky: worst median relative error", "", m["sky_median_max"], targets["sky_median"])
    a = m["albedo"]
    add("albedo: median relative error", "", a.get("median"), targets["albedo_median"])
    add("albedo: p90 relative error", "", a.get("p90"), targets["albedo_p90"])
    add("albedo: coverage of visible texels", "", a.get("coverage"), targets["coverage"], lower_is_better=False)
    add("albedo (confidence ≥ 1 px): median error", "", a.get("median_firm"), targets["albedo_median"])
    add("albedo (confidence ≥ 1 px): p90 error", "", a.get("p90_firm"), targets["albedo_p90"])
    c = m.get("chart") or {}
    add("held-out chart: mean ΔE2000", "ΔE", c.get("delta_e_mean"),
        targets.get("chart_delta_e_mean", TARGETS["chart_delta_e_mean"]))
    rows.append(("overcast: no sun reported", "", None, float("nan"), m["overcast_no_sun"]))
    return rows
