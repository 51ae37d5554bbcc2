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

Each stage's scene is a ``scene.json`` beside the demo's (``DIR/budget/<stage>/scene.json``,
the photos' true radiance under ``DIR/budget/radiance/``, the true lighting under
``DIR/budget/lighting/<name>/``); each is measured like the demo's albedo
(:func:`demo.accuracy.albedo_accuracy`: median and p90 relative error on texels with
confidence > 0 and on texels with ≥ 1 px of evidence, and the coverage of the visible texels).
The photo of shot ``s`` is recognised by its image's file stem (``0003.exr`` → shot 3), as
the calibrated session names them.

Public objects: :func:`run_budget`, :data:`STAGES`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from rigs.errors import DemoError

#: stage → (photos, lighting, label)
STAGES: dict[str, tuple[str, str, str]] = {
    "a": ("true", "true", "true radiance + true lighting"),
    "b": ("true", "recovered", "true radiance + recovered lighting"),
    "c": ("calibrated", "true", "calibrated HDR + true lighting"),
    "d": ("calibrated", "recovered", "the pipeline as shipped (calibrated HDR + recovered lighting)"),
    "e": ("demosaiced", "true", "true radiance, mosaiced and demosaiced (no noise) + true lighting"),
}


def demosaiced_radiance(world, shot: int) -> np.ndarray:
    """The shot's true radiance as the structure sensor's CFA samples it (its colour matrix,
    no noise, no clipping) and calibrate demosaics it (:func:`calibrate.demosaic.demosaic_hue_Cok1987`,
    then camera → Rec.709): the demosaicing error alone."""
    from calibrate.color import apply_matrix, camera_to_rec709
    from calibrate.demosaic import demosaic_hue_Cok1987

    sensor = world.sensor("structure")
    mosaic = sensor.camera_signal(world.radiance("structure", shot)).astype(np.float32)
    rgb = demosaic_hue_Cok1987(mosaic, sensor.cfa_colors).astype(np.float32)
    apply_matrix(rgb, camera_to_rec709(sensor.color_matrix).astype(np.float32), out=rgb)
    return rgb


def _shot_of(photo: dict, k: int) -> int:
    stem = Path(str(photo.get("image", ""))).stem
    try:
        return int(stem)
    except ValueError:
        raise DemoError(f"demo budget: photo {k} ({photo.get('image')!r}) is not named after its shot "
                        "(NNNN.exr): cannot find its true radiance") from None


def write_stage_scenes(out: Path, world, scene_path: Path) -> dict[str, Path]:
    """Write ``out/budget/{a,b,c,e}/scene.json`` from the demo's ``scene_path``; returns
    stage → scene file (stage d is the demo's own scene)."""
    from calibrate.exr import write_exr
    from rigs.atomic import atomic_write_json
    from rigs.jsonio import read_json

    doc = read_json(scene_path, error=DemoError, what="scene")
    base = scene_path.parent
    root = out / "budget"
    rad_dir = root / "radiance"
    rad_dir.mkdir(parents=True, exist_ok=True)
    truth_photo: dict[int, Path] = {}
    demosaiced: dict[int, Path] = {}
    truth_light: dict[int, dict[str, Path | None]] = {}
    for k, ph in enumerate(doc["photos"]):
        s = _shot_of(ph, k)
        p = rad_dir / f"{s:04d}.exr"
        write_exr(p, world.radiance("structure", s).astype(np.float32),
                  attributes={"unlight_source": "sim.world true radiance (demo budget)"})
        truth_photo[k] = p
        q = rad_dir / f"{s:04d}_demosaiced.exr"
        write_exr(q, demosaiced_radiance(world, s),
                  attributes={"unlight_source": "sim.world true radiance → CFA → demosaic (demo budget)"})
        demosaiced[k] = q
        name = world.shots[s].lighting
        truth_light[k] = world.lighting(s).save(root / "lighting" / name)
    scenes = {}
    for stage, (photos, lighting, _) in STAGES.items():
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
            q["image"] = rel({"true": truth_photo, "demosaiced": demosaiced}[photos][k]) if photos != "calibrated" \
                else rel(base / ph["image"])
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


def run_budget(out: Path, world, scene_path: Path, solve_dir: Path, stages, profile: dict) -> dict[str, Any]:
    """Solve stages a–c and e (stage d is ``solve_dir``, the demo's own solve) and measure all four.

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

    Returns
    -------
    dict
        ``stages``: [{stage, label, photos, lighting, scene, albedo}] with ``albedo`` the
        numbers of :func:`demo.accuracy.albedo_accuracy` (no arrays); ``notes``.
    """
    from calibrate.exr import read_exr
    from demo.accuracy import _box_down, _visible_texels, albedo_accuracy
    from sim.building import texel_labels

    scenes = write_stage_scenes(out, world, scene_path)
    results = []
    visible = parts = truth = None
    for stage, (photos, lighting, label) in STAGES.items():
        sdir = solve_dir if stage == "d" else out / "budget" / stage / "solve"
        if stage != "d":
            stages.run(f"budget {stage}", ["solve", str(scenes[stage]), "-o", str(sdir), "--iterations",
                                           str(profile["iterations"]), "--spp", str(profile["spp"])])
        albedo, _ = read_exr(sdir / "albedo.exr")
        conf, _ = read_exr(sdir / "confidence.exr")
        h, w = albedo.shape[:2]
        if visible is None:
            visible = _visible_texels(scene_path, w, h)
            parts = texel_labels(world.mesh, w, h)
            truth = _box_down(world.albedo.astype(np.float32), w, h)
        acc = albedo_accuracy(albedo, conf[..., 0], truth, visible, parts)
        acc.pop("_arrays", None)
        results.append({"stage": stage, "label": label, "photos": photos, "lighting": lighting,
                        "scene": str(scenes[stage]), "albedo": acc})
    med = {r["stage"]: r["albedo"].get("median") for r in results}
    notes = []
    if all(v is not None for v in med.values()):
        notes.append(f"Median albedo error: the solver alone (a) {100 * med['a']:.2f} %; recovered lighting "
                     f"adds {100 * (med['b'] - med['a']):+.2f} points (b − a), the calibrated HDR "
                     f"{100 * (med['c'] - med['a']):+.2f} points (c − a), of which demosaicing alone "
                     f"{100 * (med['e'] - med['a']):+.2f} (e − a); as shipped (d) {100 * med['d']:.2f} %.")
    return {"stages": results, "notes": notes}
