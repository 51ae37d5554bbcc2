"""Writing a solve's results (docs/conventions.md, "Solve input" → output folder).

``OUT/``
- ``albedo.exr`` — the solved albedo texture (linear, [0, 1]); texels no photo sees are
  filled for display (their confidence is 0); ``albedo.png`` a preview
- ``confidence.exr`` — Σ weights per texel over all photos (same value in R, G, B; 0 = never
  seen); ``confidence.png`` a preview
- ``solve.json`` — settings, variant, per-iteration residual and change, timings, coverage
- ``residuals/photo_NNN.exr`` — photo − final render (RGB, HDR units; NaN where unused) and
  ``residuals/photo_NNN.png`` — relative residual (R − P)/P, blue −25 % … red +25 %
- ``renders/photo_NNN.exr`` — the final render of each photo's view

Public objects
--------------
- :func:`write_outputs`, :func:`solve_summary`
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from calibrate.color import REC709_LUMINANCE
from calibrate.exr import write_exr
from calibrate.preview import false_colour, srgb_encode, write_png
from rigs.atomic import atomic_write_json
from rigs.jsonio import to_jsonable
from solve.io import SolveInput
from solve.iterate import SolveResult

RESIDUAL_RANGE = 0.25


def solve_summary(result: SolveResult, inp: SolveInput) -> dict:
    """The solve.json document (without the output paths)."""
    iters = [h for h in result.history if not h.get("final")]
    seen = result.confidence > 0
    return to_jsonable({
        "scene": str(inp.path),
        "mesh": str(inp.mesh_path),
        "texture": {"width": inp.texture_width, "height": inp.texture_height},
        "variant": result.variant,
        "settings": result.settings.to_dict(),
        "photos": [{"index": p.index, "image": str(p.image_path), "size": [p.camera.width, p.camera.height],
                    "env": str(p.lighting.env_path) if p.lighting.env_path else None,
                    "sun": str(p.lighting.sun_path) if p.lighting.sun_path else None}
                   for p in inp.photos],
        "iterations": result.history,
        "n_iterations": len(iters),
        "converged": result.converged,
        "stop_reason": result.stop_reason,
        "final_residual": result.final_residual,
        "coverage": {"texels_seen": int(seen.sum()), "texels_total": int(seen.size),
                     "fraction_of_atlas": float(seen.mean())},
        "timings": result.timings,
    })


def write_outputs(result: SolveResult, inp: SolveInput, out: str | os.PathLike) -> dict[str, Path]:
    """Write every output of a solve into ``out`` (created); return the paths written."""
    o = Path(out)
    o.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    attrs = {"unlight_stage": "solve", "unlight_variant": str(result.variant.get("variant")),
             "unlight_texels_seen": int((result.confidence > 0).sum())}
    paths["albedo"] = write_exr(o / "albedo.exr", result.albedo, attributes=attrs)
    write_png(o / "albedo.png", (srgb_encode(result.albedo) * 255 + 0.5).astype(np.uint8))
    c = result.confidence.astype(np.float32)
    paths["confidence"] = write_exr(o / "confidence.exr", np.repeat(c[..., None], 3, axis=2),
                                    attributes={"unlight_stage": "solve", "unlight_quantity": "sum of weights"})
    cmax = float(np.percentile(c[c > 0], 99)) if np.any(c > 0) else 1.0
    write_png(o / "confidence.png", false_colour(np.where(c > 0, c, np.nan), vmin=0, vmax=cmax,
                                                 cmap="viridis"))
    (o / "residuals").mkdir(exist_ok=True)
    (o / "renders").mkdir(exist_ok=True)
    for p, diff, R in zip(inp.photos, result.residual_maps, result.renders):
        stem = f"photo_{p.index:03d}"
        valid = np.all(np.isfinite(diff), axis=-1)
        write_exr(o / "residuals" / f"{stem}.exr", diff,
                  attributes={"unlight_quantity": "photo minus render"},
                  channels={"valid": valid.astype(np.float32)})
        P = np.nan_to_num(p.image.astype(np.float64))
        lumP = P @ REC709_LUMINANCE
        lumD = np.nan_to_num(diff.astype(np.float64)) @ REC709_LUMINANCE
        with np.errstate(divide="ignore", invalid="ignore"):
            relres = np.where(valid & (lumP > 0), -lumD / lumP, np.nan)  # (R − P) / P
        write_png(o / "residuals" / f"{stem}.png",
                  false_colour(relres, vmin=-RESIDUAL_RANGE, vmax=RESIDUAL_RANGE, cmap="RdBu_r"))
        write_exr(o / "renders" / f"{stem}.exr", R, attributes={"unlight_stage": "solve final render"})
    doc = solve_summary(result, inp)
    doc["outputs"] = {"albedo": "albedo.exr", "confidence": "confidence.exr",
                      "residuals": [f"residuals/photo_{p.index:03d}.exr" for p in inp.photos],
                      "renders": [f"renders/photo_{p.index:03d}.exr" for p in inp.photos]}
    atomic_write_json(o / "solve.json", doc)
    paths["solve_json"] = o / "solve.json"
    return paths
