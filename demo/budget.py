"""The demo's albedo error budget: the same photographs solved in stages, each fed one more
measured input instead of the virtual world's truth.

Stages (issue 15), all on the demo's own scene (its mesh, cameras, texture size and BSDF),
solved with the same ``unlight solve`` command and settings, in the same run:

- **a** — true radiance + true lighting: the solver's own error (the world's rendered
  radiance as the photos, the world's env and sun);
- **b** — true radiance + recovered lighting: what the probe calibration adds;
- **c** — calibrated HDR + true lighting: what the RAW → HDR calibration adds (demosaicing,
  noise, clipping, exposure);
- **d** — the pipeline as shipped: the demo's own solve;
- **e** (a diagnostic for the HDR term) — true radiance through the sensor's Bayer CFA and
  colour matrix and back through calibrate's demosaicing, noise-free and unclipped, + true
  lighting: how much of c − a is demosaicing texture near the sensor's Nyquist rate.

Diagnostics for the demosaicing term (issue 15's two remedies, measured side by side):

- **m** — a mosaic-domain solve: the true radiance with each photosite's own CFA channel
  only (the others NaN: not measured), so nothing is demosaiced; in the diagonal-colour
  approximation (the exact form couples R, G, B through the colour matrix);
- **o** — stage e's photos with the camera's OLPF modelled in the solver's pixel footprint
  (``solve --olpf``, :mod:`calibrate.optics`);
- **a1**, **e1** — stages a and e with the photos through the structure camera's OLPF
  (:data:`sim.sensor.STRUCTURE_OPTICS`, the 5D Mark II's 4-dot filter; the virtual world's
  sensor has none unless asked, so its texture aliases at Nyquist).

Each stage's scene is a ``scene.json`` beside the demo's (``DIR/budget/<stage>/scene.json``,
the photos' true radiance under ``DIR/budget/radiance/``, the true lighting under
``DIR/budget/lighting/<name>/``); each is measured like the demo's albedo
(:func:`demo.accuracy.albedo_accuracy`: median and p90 relative error on texels with
confidence > 0 and on texels with ≥ 1 px of evidence, and the coverage of the visible texels).
The photo of shot ``s`` is recognised by its image's file stem (``0003.exr`` → shot 3), as
the calibrated session names them.

Where the HDR term sits in a photo (issue 15): :func:`hdr_error_parts` splits the demo's HDR
structure error (:func:`demo.accuracy._hdr_error`'s pixels and measure) by the true image's
log-gradient, its luminance and the channel — run it on a calibrated photo and on stage e's
(noise-free demosaic) to see which part is demosaicing.

Public objects: :func:`run_budget`, :func:`write_stage_scenes`, :func:`budget_notes`, :data:`STAGES`,
:func:`demosaiced_radiance`, :func:`mosaic_radiance`, :func:`olpf_radiance`, :func:`calibrated_demosaic`,
:func:`hdr_error_parts`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from rigs.errors import DemoError

#: stage → (photos, lighting, label, extra ``unlight solve`` options)
STAGES: dict[str, tuple[str, str, str, tuple[str, ...]]] = {
    "a": ("true", "true", "true radiance + true lighting", ()),
    "b": ("true", "recovered", "true radiance + recovered lighting", ()),
    "c": ("calibrated", "true", "calibrated HDR + true lighting", ()),
    "d": ("calibrated", "recovered", "the pipeline as shipped (calibrated HDR + recovered lighting)", ()),
    "e": ("demosaiced", "true", "true radiance, mosaiced and demosaiced (no noise) + true lighting", ()),
    "m": ("mosaic", "true", "true radiance at the photosites, each with its own CFA channel only "
          "(a mosaic-domain solve, diagonal colour) + true lighting", ()),
    "o": ("olpf-demosaiced", "true", "as e1, the camera's OLPF modelled in the solver's footprint (solve --olpf)",
          ("--olpf", "OLPF")),
    "a1": ("olpf", "true", "as a, the photos through the structure camera's OLPF (sim.sensor.STRUCTURE_OPTICS)", ()),
    "e1": ("olpf-demosaiced", "true", "as e, through the camera's OLPF", ()),
}
#: the stages a plain ``--budget`` solves: all but "o" (measured worse than e, docs/solve.md; one
#: solve less), which ``run_budget(which=...)`` still runs
DEFAULT_STAGES = ("a", "b", "c", "d", "e", "a1", "e1")


def olpf_radiance(world, shot: int, optics=None, supersample: int = 2) -> np.ndarray:
    """The shot's true radiance on the photosites through the structure camera's OLPF
    (``optics``, default :data:`sim.sensor.STRUCTURE_OPTICS`): the temple rendered at
    ``supersample`` × the sensor's resolution (the same samples per photo pixel), then
    :meth:`calibrate.optics.PixelResponse.downsample` d."""
    from sim.render import render_structure
    from sim.sensor import STRUCTURE_OPTICS

    st = world.settings
    L = world.lighting(shot)
    cam = world.camera("structure", shot).scaled(supersample)
    hr = render_structure(world.mesh_path, world.albedo, cam, L.env, L.sun, spp=max(1, st.spp // supersample ** 2),
                          max_depth=st.max_depth, seed=world._render_seed(world.shots[shot].view), cache=world.cache)
    return (optics or STRUCTURE_OPTICS).downsample(hr, supersample).astype(np.float32)


def mosaic_radiance(world, shot: int) -> np.ndarray:
    """The shot's true radiance with only each photosite's own CFA channel kept (NaN: not
    measured there): what a mosaic-domain solve sees, in the diagonal-colour approximation
    (each Rec.709 channel stands for its camera channel; the exact form couples the three
    through the colour matrix)."""
    img = world.radiance("structure", shot).astype(np.float32).copy()
    sensor = world.sensor("structure")
    col = np.tile(sensor.cfa_colors, (sensor.height // 2, sensor.width // 2))
    for c in range(3):
        img[..., c][col != c] = np.nan
    return img


def demosaiced_radiance(world, shot: int, radiance: np.ndarray | None = None,
                        method: str | None = None) -> np.ndarray:
    """The shot's true radiance (or ``radiance``) as the structure sensor's CFA samples it (its
    colour matrix, no noise, no clipping) and calibrate demosaics it (``method``, default
    :data:`calibrate.demosaic.DEFAULT_METHOD`; :func:`write_stage_scenes` passes the one the
    demo's calibrated photos were made with; then camera → Rec.709): the demosaicing error
    alone."""
    from calibrate.color import apply_matrix, camera_to_rec709
    from calibrate.demosaic import DEFAULT_METHOD, demosaic

    sensor = world.sensor("structure")
    if radiance is None:
        radiance = world.radiance("structure", shot)
    mosaic = sensor.camera_signal(radiance).astype(np.float32)
    rgb = demosaic(mosaic, sensor.cfa_colors, method or DEFAULT_METHOD).astype(np.float32)
    apply_matrix(rgb, camera_to_rec709(sensor.color_matrix).astype(np.float32), out=rgb)
    return rgb


#: :func:`hdr_error_parts`' bands: log-gradient quantiles and luminance / median luminance
GRADIENT_QUANTILES = (0.0, 0.5, 0.8, 0.9, 0.95, 0.99, 1.0)
LUMINANCE_BANDS = (0.0, 0.3, 0.7, 1.5, 3.0, float("inf"))


def hdr_error_parts(hdr: np.ndarray, truth: np.ndarray, clipped: np.ndarray | None = None) -> dict[str, Any]:
    """The demo's HDR structure error of one photo, split by where it is.

    The pixels and the per-pixel error are :func:`demo.accuracy._hdr_error`'s (relative error,
    mean over R, G, B, on pixels brighter than 10⁻³ of the 99th-percentile luminance and not
    clipped). Returns ``all`` (median, p95, pixels) and the same for each part:
    ``channel`` (R, G, B separately), ``gradient`` (bands of :data:`GRADIENT_QUANTILES` of the
    true image's log-luminance gradient magnitude, per pixel: texture and edges),
    ``luminance`` (bands of :data:`LUMINANCE_BANDS` × the median luminance: shadows vs sun)
    and ``near_clipped`` (within 2 px of a clipped pixel; None without ``clipped``).
    """
    import cv2

    if hdr.shape != truth.shape or truth.ndim != 3 or truth.shape[2] != 3:
        raise DemoError(f"hdr_error_parts: image {hdr.shape} and truth {truth.shape} must be the same (H, W, 3)")
    lum = truth.mean(axis=2)
    ok = lum > 1e-3 * float(np.percentile(lum, 99))
    if clipped is not None:
        ok &= clipped < 0.5
    per = np.abs(hdr - truth) / np.maximum(np.abs(truth), 1e-6)
    e = per.mean(axis=2)

    def stats(mask) -> dict[str, float | int]:
        v = e[mask] if mask is not None else e[ok]
        if not v.size:
            return {"median": float("nan"), "p95": float("nan"), "pixels": 0}
        return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "pixels": int(v.size)}

    ll = np.log(np.maximum(lum, 1e-6)).astype(np.float32)
    grad = np.hypot(cv2.Sobel(ll, cv2.CV_32F, 1, 0), cv2.Sobel(ll, cv2.CV_32F, 0, 1)) / 8
    edges = np.quantile(grad[ok], GRADIENT_QUANTILES) if ok.any() else np.zeros(len(GRADIENT_QUANTILES))
    rel = lum / max(float(np.median(lum[ok])) if ok.any() else 1.0, 1e-30)
    out: dict[str, Any] = {"all": stats(None)}
    out["channel"] = {name: {"median": float(np.median(per[..., c][ok])) if ok.any() else float("nan"),
                             "p95": float(np.percentile(per[..., c][ok], 95)) if ok.any() else float("nan")}
                      for c, name in enumerate("RGB")}
    out["gradient"] = [{"quantiles": [q0, q1], "range": [float(g0), float(g1)],
                        **stats(ok & (grad >= g0) & ((grad < g1) if q1 < 1 else (grad <= g1)))}
                       for q0, q1, g0, g1 in zip(GRADIENT_QUANTILES, GRADIENT_QUANTILES[1:], edges, edges[1:])]
    out["luminance"] = [{"range": [b0, b1], **stats(ok & (rel >= b0) & (rel < b1))}
                        for b0, b1 in zip(LUMINANCE_BANDS, LUMINANCE_BANDS[1:])]
    if clipped is None:
        out["near_clipped"] = None
    else:
        near = cv2.dilate((clipped >= 0.5).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        out["near_clipped"] = stats(ok & near)
    return out


def _shot_of(photo: dict, k: int) -> int:
    stem = Path(str(photo.get("image", ""))).stem
    try:
        return int(stem)
    except ValueError:
        raise DemoError(f"demo budget: photo {k} ({photo.get('image')!r}) is not named after its shot "
                        "(NNNN.exr): cannot find its true radiance") from None


def calibrated_demosaic(scene_path: Path) -> str:
    """The demosaicing method the scene's calibrated photos were made with (their EXR header's
    ``demosaic``, :data:`calibrate.demosaic.DESCRIPTIONS`), so stage e measures the same one;
    :data:`calibrate.demosaic.DEFAULT_METHOD` when no photo says."""
    from calibrate.demosaic import DEFAULT_METHOD, DESCRIPTIONS
    from calibrate.exr import ExrError, read_exr
    from rigs.jsonio import read_json

    doc = read_json(scene_path, error=DemoError, what="scene")
    names = {v: k for k, v in DESCRIPTIONS.items()}
    for ph in doc.get("photos", [])[:1]:
        try:
            _, attrs = read_exr(scene_path.parent / ph["image"], extra_channels=False)
        except (OSError, ValueError, KeyError, ExrError):  # a missing photo is reported where it is used
            break
        return names.get(str(attrs.get("demosaic", "")), DEFAULT_METHOD)
    return DEFAULT_METHOD


_PHOTOS = {
    "true": (lambda world, s, method: world.radiance("structure", s), "sim.world true radiance (demo budget)", ""),
    "demosaiced": (lambda world, s, method: demosaiced_radiance(world, s, method=method),
                   "sim.world true radiance → CFA → demosaic (demo budget)", "_demosaiced"),
    "mosaic": (lambda world, s, method: mosaic_radiance(world, s),
               "sim.world true radiance, each photosite's own CFA channel (NaN: not measured; demo budget)",
               "_mosaic"),
    "olpf": (lambda world, s, method: olpf_radiance(world, s), "sim.world true radiance through the OLPF (demo budget)",
             "_olpf"),
    "olpf-demosaiced": (lambda world, s, method: demosaiced_radiance(world, s, olpf_radiance(world, s), method),
                        "sim.world true radiance through the OLPF → CFA → demosaic (demo budget)",
                        "_olpf_demosaiced"),
}


def write_stage_scenes(out: Path, world, scene_path: Path, stages=DEFAULT_STAGES) -> dict[str, Path]:
    """Write ``out/budget/<stage>/scene.json`` for each of ``stages`` from the demo's
    ``scene_path``; returns stage → scene file (stage d is the demo's own scene)."""
    from calibrate.exr import write_exr
    from rigs.atomic import atomic_write_json
    from rigs.jsonio import read_json

    unknown = [st for st in stages if st not in STAGES]
    if unknown:
        raise DemoError(f"demo budget: unknown stage(s) {', '.join(unknown)} (expected {', '.join(STAGES)})")
    doc = read_json(scene_path, error=DemoError, what="scene")
    base = scene_path.parent
    root = out / "budget"
    rad_dir = root / "radiance"
    rad_dir.mkdir(parents=True, exist_ok=True)
    kinds = {STAGES[st][0] for st in stages} - {"calibrated"}
    method = calibrated_demosaic(scene_path)
    photo_files: dict[str, dict[int, Path]] = {k: {} for k in kinds}
    truth_light: dict[int, dict[str, Path | None]] = {}
    for k, ph in enumerate(doc["photos"]):
        s = _shot_of(ph, k)
        for kind in kinds:
            make, source, suffix = _PHOTOS[kind]
            p = rad_dir / f"{s:04d}{suffix}.exr"
            write_exr(p, np.ascontiguousarray(make(world, s, method), np.float32),
                      attributes={"unlight_source": source, "demosaic": method})
            photo_files[kind][k] = p
        name = world.shots[s].lighting
        truth_light[k] = world.lighting(s).save(root / "lighting" / name)
    scenes = {}
    for stage in stages:
        photos, lighting, _, _ = STAGES[stage]
        if stage == "d":
            scenes[stage] = scene_path
            continue
        sdir = root / stage
        sdir.mkdir(parents=True, exist_ok=True)

        def rel(p, sdir=sdir) -> str:
            return os.path.relpath(p, sdir)

        new_photos = []
        for k, ph in enumerate(doc["photos"]):
            q = dict(ph)
            q["image"] = rel(base / ph["image"]) if photos == "calibrated" else rel(photo_files[photos][k])
            q["camera"] = ph["camera"] if isinstance(ph["camera"], dict) else rel(base / ph["camera"])
            if ph.get("mask"):
                q["mask"] = rel(base / ph["mask"])
            if lighting == "true":
                tl = truth_light[k]
                q["lighting"] = {"env": rel(tl["env"]), "sun": rel(tl["sun"]) if tl["sun"] else None}
            else:
                lt = ph["lighting"]
                q["lighting"] = {"env": rel(base / lt["env"]), "sun": rel(base / lt["sun"]) if lt.get("sun") else None}
            new_photos.append(q)
        new = dict(doc)
        new["mesh"] = rel(base / doc["mesh"])
        for key in ("bsdf",):
            b = doc.get(key) or {}
            if isinstance(b, dict) and isinstance(b.get("lobe"), str):
                new[key] = {**b, "lobe": rel(base / b["lobe"])}
        new["photos"] = new_photos
        atomic_write_json(sdir / "scene.json", new)
        scenes[stage] = sdir / "scene.json"
    return scenes


def _stage_options(stage: str, world) -> list[str]:
    optics = world.sensor("structure").optics
    olpf = str(optics.olpf_px if optics is not None else 0.0)
    return [olpf if a == "OLPF" else a for a in STAGES[stage][3]]


def run_budget(out: Path, world, scene_path: Path, solve_dir: Path, stages, profile: dict,
               which=DEFAULT_STAGES) -> dict[str, Any]:
    """Solve the budget's stages (stage d is ``solve_dir``, the demo's own solve) and measure them.

    Parameters
    ----------
    out : Path
        The demo's output folder (the budget goes to ``out/budget``).
    world : sim.world.VirtualWorld
    scene_path : Path
        The demo's scene.json (stage d's).
    solve_dir : Path
        The demo's solve output (stage d).
    stages : demo.pipeline._Stages
        Runs ``unlight solve`` as a subprocess (timed and logged like the demo's stages).
    profile : dict
        The demo profile (iterations, spp: the same as the demo's solve).
    which : stage names (default all of :data:`STAGES`)

    Returns
    -------
    dict
        ``stages``: [{stage, label, photos, lighting, options, scene, albedo}] with ``albedo``
        the numbers of :func:`demo.accuracy.albedo_accuracy` (no arrays); ``notes``.
    """
    from calibrate.exr import read_exr
    from demo.accuracy import _box_down, _visible_texels, albedo_accuracy, scene_atlas, truth_reference
    from sim.building import texel_labels

    scenes = write_stage_scenes(out, world, scene_path, which)
    results = []
    visible = parts = truth = box = None
    for stage in which:
        photos, lighting, label, _ = STAGES[stage]
        options = _stage_options(stage, world)
        sdir = solve_dir if stage == "d" else out / "budget" / stage / "solve"
        if stage != "d":
            stages.run(f"budget {stage}", ["solve", str(scenes[stage]), "-o", str(sdir), "--iterations",
                                           str(profile["iterations"]), "--spp", str(profile["spp"]),
                                           "--low-evidence-prior", str(profile.get("low_evidence_prior", 0.0)),
                                           *options])
        albedo, _ = read_exr(sdir / "albedo.exr")
        conf, _ = read_exr(sdir / "confidence.exr")
        h, w = albedo.shape[:2]
        if visible is None:
            visible = _visible_texels(scene_path, w, h)
            atlas = scene_atlas(world, scene_path)  # the scene's UVs (scene build --texel-density)
            parts = texel_labels(atlas, w, h)
            truth = truth_reference(world, w, h, atlas=atlas)
            box = _box_down(world.albedo.astype(np.float32), w, h) if atlas is world.mesh else truth
        acc = albedo_accuracy(albedo, conf[..., 0], truth, visible, parts)
        acc.pop("_arrays", None)
        # the same solve against the plain box-filtered truth (the reference before issue 15's fix)
        acc_box = albedo_accuracy(albedo, conf[..., 0], box, visible, parts)
        acc["box_reference"] = {"median": acc_box.get("median"), "p90": acc_box.get("p90")}
        results.append({"stage": stage, "label": label, "photos": photos, "lighting": lighting,
                        "options": options, "scene": str(scenes[stage]), "albedo": acc})
    return {"stages": results, "notes": budget_notes(results)}


def budget_notes(results: list[dict]) -> list[str]:
    """One line per comparison the measured stages allow (points of median albedo error)."""
    med = {r["stage"]: r["albedo"].get("median") for r in results if r["albedo"].get("median") is not None}

    def pts(x: str, y: str) -> str:
        return f"{100 * (med[x] - med[y]):+.2f}"

    notes = []
    if {"a", "b", "c", "d", "e"} <= set(med):
        notes.append(f"Median albedo error: the solver alone (a) {100 * med['a']:.2f} %; recovered lighting "
                     f"adds {pts('b', 'a')} points (b − a), the calibrated HDR {pts('c', 'a')} points (c − a), "
                     f"of which demosaicing alone {pts('e', 'a')} (e − a); as shipped (d) {100 * med['d']:.2f} %.")
    if {"a1", "e1", "a", "e"} <= set(med):
        notes.append(f"The camera's OLPF: demosaicing costs {pts('e', 'a')} points without it (e − a) and "
                     f"{pts('e1', 'a1')} with it (e1 − a1); the blur itself costs the solver "
                     f"{pts('a1', 'a')} (a1 − a).")
    if {"m", "e", "a"} <= set(med):
        notes.append(f"A mosaic-domain solve (m) instead of demosaicing: {100 * med['m']:.2f} % against "
                     f"{100 * med['e']:.2f} % (e) and {100 * med['a']:.2f} % (a).")
    if {"o", "e1"} <= set(med):
        notes.append(f"Modelling the OLPF in the solver's footprint (o): {100 * med['o']:.2f} % against "
                     f"{100 * med['e1']:.2f} % without (e1).")
    return notes
