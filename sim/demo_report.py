"""The demo's measurements against the virtual world's ground truth, and its report page.

Every number in the report is measured here, against :class:`sim.world.VirtualWorld`:

- **HDR**: each calibrated structure/probe HDR against the world's rendered radiance (relative
  error over photosites not clipped in every frame and above 1e-3 of the image's p99).
- **Sun**: the recovered direction (angle to the true one, degrees) and irradiance (relative
  error per channel); under the overcast sky the recovery must report no sun.
- **Sky**: the recovered env against the true one (median relative error over the measured,
  upper hemisphere, more than 10° from the sun).
- **Albedo**: the solved texture against the truth (box-filtered to the solve's resolution)
  over texels with confidence > 0 (median and p90 of the per-texel relative error, mean over
  channels), the coverage of the texels the photos see, and the same on the ``step`` and
  ``column`` parts where inter-reflection matters most.
- **Relight**: the sunset render of the recovered albedo against the same render of the true
  albedo.

Public objects: :func:`measure`, :func:`write_report`, :func:`print_summary`.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from calibrate.exr import read_exr
from calibrate.preview import false_colour, tonemap, write_png
from rigs.lighting import env_directions, load_sun, sample_env

# the accuracy targets the report marks pass/fail (from the issues; honest, not tuned)
TARGETS = {
    "hdr_median": 0.01, "hdr_p95": 0.04, "sun_angle_deg": 0.25, "sun_irradiance": 0.03,
    "sky_median": 0.03, "albedo_median": 0.02, "albedo_p90": 0.08, "coverage": 0.90,
}


def _rel(a: np.ndarray, b: np.ndarray, floor: float) -> np.ndarray:
    return np.abs(a - b) / np.maximum(np.abs(b), floor)


# --------------------------------------------------------------------------------------
# measurements
# --------------------------------------------------------------------------------------


def measure(out: Path, world, session: Path, calibrated: Path, solve_dir: Path, relight_dir: Path,
            scene_info: dict, profile: dict) -> dict[str, Any]:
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
    m["sun_angle_deg_max"] = max((r["sun_angle_deg"] for r in sunny if r.get("sun_angle_deg") is not None), default=None)
    m["sun_irradiance_err_max"] = max((max(r["sun_irradiance_err"]) for r in sunny if r.get("sun_irradiance_err")), default=None)
    m["overcast_no_sun"] = all(not r.get("sun_found") for r in m["shots"] if not r.get("sun_true"))
    m["sky_median_max"] = max((r["sky_median"] for r in m["shots"] if r.get("sky_median") is not None), default=None)
    m["albedo"] = _albedo_error(world, solve_dir, scene_info, out)
    m["relight"] = _relight_error(relight_dir)
    solve_json = solve_dir / "solve.json"
    m["solve"] = json.loads(solve_json.read_text()) if solve_json.exists() else {}
    m["verdicts"] = _verdicts(m)
    m["ok"] = True  # the demo ran end to end; the verdicts say how accurate it was
    return m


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
        try:
            rep = json.loads(lj.read_text())
            out["sun_sky_ratio"] = rep.get("sun_sky_ratio")
        except json.JSONDecodeError:
            pass
    return out


def _box_down(img: np.ndarray, w: int, h: int) -> np.ndarray:
    import cv2

    if img.shape[1] == w and img.shape[0] == h:
        return img
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def _albedo_error(world, solve_dir: Path, scene_info: dict, out: Path) -> dict[str, Any]:
    p = solve_dir / "albedo.exr"
    if not p.exists():
        return {"error": "no albedo.exr"}
    albedo, _ = read_exr(p)
    conf, _ = read_exr(solve_dir / "confidence.exr")
    conf = conf[..., 0]
    h, w = albedo.shape[:2]
    truth = _box_down(world.albedo.astype(np.float32), w, h)
    seen = conf > 0
    err = _rel(albedo, truth, 0.02).mean(axis=2)
    visible = _visible_texels(out / "scene" / "scene.json", w, h)
    firm = conf >= 1.0  # at least one pixel's worth of evidence (confidence is in pixels)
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
    }
    # texel part labels (steps and columns inter-reflect most), when the mesh has them
    parts = _texel_parts(world, w, h)
    if parts:
        res["parts"] = {}
        for name, mask in parts.items():
            sel = seen & mask
            if sel.sum() > 50:
                res["parts"][name] = {"median": float(np.median(err[sel])), "p90": float(np.percentile(err[sel], 90)),
                                      "texels": int(sel.sum())}
    res["_arrays"] = {"albedo": albedo, "truth": truth, "err": np.where(seen, err, np.nan), "seen": seen}
    return res


def _visible_texels(scene_json: Path, w: int, h: int) -> np.ndarray:
    """Texels hit by at least one photo's rays (front faces): what 'coverage' is out of."""
    from rigs.camera import load_camera
    from solve.raycast import cast_photo_rays

    doc = json.loads(scene_json.read_text())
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


def _texel_parts(world, w: int, h: int) -> dict[str, np.ndarray]:
    try:
        from sim.building import texel_labels  # optional helper of the building module
    except ImportError:
        return {}
    try:
        labels = texel_labels(world.mesh, w, h)
    except Exception:
        return {}
    return labels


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

    def add(name, unit, value, target, lower_is_better=True):
        ok = None if value is None else (value <= target if lower_is_better else value >= target)
        rows.append((name, unit, value, target, ok))

    add("HDR structure: median relative error", "", (m["hdr"] or {}).get("median"), TARGETS["hdr_median"])
    add("HDR structure: p95 relative error", "", (m["hdr"] or {}).get("p95"), TARGETS["hdr_p95"])
    add("HDR structure, 2×2 binned: median error", "", (m["hdr"] or {}).get("median_2x2"), TARGETS["hdr_median"])
    add("HDR structure, 2×2 binned: p95 error", "", (m["hdr"] or {}).get("p95_2x2"), TARGETS["hdr_p95"])
    add("HDR probe: median relative error", "", (m["hdr_probe"] or {}).get("median"), TARGETS["hdr_median"])
    add("sun direction: worst angle error", "°", m["sun_angle_deg_max"], TARGETS["sun_angle_deg"])
    add("sun irradiance: worst channel error", "", m["sun_irradiance_err_max"], TARGETS["sun_irradiance"])
    add("sky: worst median relative error", "", m["sky_median_max"], TARGETS["sky_median"])
    a = m["albedo"]
    add("albedo: median relative error", "", a.get("median"), TARGETS["albedo_median"])
    add("albedo: p90 relative error", "", a.get("p90"), TARGETS["albedo_p90"])
    add("albedo: coverage of visible texels", "", a.get("coverage"), TARGETS["coverage"], lower_is_better=False)
    add("albedo (confidence ≥ 1 px): median error", "", a.get("median_firm"), TARGETS["albedo_median"])
    add("albedo (confidence ≥ 1 px): p90 error", "", a.get("p90_firm"), TARGETS["albedo_p90"])
    rows.append(("overcast: no sun reported", "", None, float("nan"), m["overcast_no_sun"]))
    return rows


# --------------------------------------------------------------------------------------
# the report
# --------------------------------------------------------------------------------------


def _fmt(v, unit="") -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        if unit == "°":
            return f"{v:.3f}°"
        if abs(v) < 1:
            return f"{100 * v:.2f} %"
        return f"{v:.3g}"
    return str(v)


def write_report(out: Path, world, m: dict, timings: dict, commands, profile, *, quick: bool) -> Path:
    from sim.report import Report, Verdict

    assets = out / "report_files"
    assets.mkdir(exist_ok=True)
    r = Report(out, "unlight — the virtual Parthenon, unlit",
               f"{'quick' if quick else 'full'} demo · {len(world.shots)} shots · world quality "
               f"'{profile['quality']}' · seed {world.seed}")
    r.text("Photographs of a virtual temple under three skies were captured by two virtual cameras "
           "over PTP (USB and PTP/IP), merged to HDR, the sky and sun recovered from the probe spheres, "
           "and the surface albedo solved by iterative inverse global illumination (Debevec et al. 2004). "
           "Every number below is measured against the virtual world's ground truth.")
    r.section("Accuracy")
    rows = []
    for name, unit, value, target, ok in m["verdicts"]:
        tgt = "" if target != target else ("≥ " if "coverage" in name else "≤ ") + _fmt(target, unit)
        rows.append([name, _fmt(value, unit) if value is not None else ("yes" if ok else "no"), tgt,
                     Verdict("pass" if ok else ("fail" if ok is not None else "n/a"), bool(ok))])
    r.table(["metric", "measured", "target", ""], rows)
    r.section("Timings")
    r.table(["stage", "seconds"], [[k, round(v, 1)] for k, v in timings.items()])
    r.html("<p class='note'>Commands run:</p><pre>" + "\n".join(c for _, c in commands) + "</pre>")

    # 1. photos
    r.section("1 · Capture: the structure photographs (calibrated HDR, tonemapped)")
    figs = []
    for s, shot in enumerate(world.shots):
        p = out / "calibrated" / "hdr" / "structure" / f"{s:04d}.exr"
        if p.exists():
            img, _ = read_exr(p)
            figs.append((write_png(assets / f"photo_{s:02d}.png", tonemap(img)),
                         f"shot {s}: view {shot.view}, {shot.lighting}"))
    r.figures(figs, width=360)
    rows = []
    for row in m["shots"]:
        hs, hp = row.get("structure_hdr") or {}, row.get("probe_hdr") or {}
        rows.append([row["shot"], row["lighting"], _fmt(hs.get("median")), _fmt(hs.get("p95")),
                     _fmt(hs.get("median_2x2")), _fmt(hs.get("p95_2x2")),
                     _fmt(hp.get("median")), _fmt(hs.get("clipped_fraction"))])
    r.table(["shot", "lighting", "structure HDR median err", "p95", "2×2 binned median", "p95",
             "probe HDR median err", "clipped"], rows)
    r.text("HDR errors are per pixel against the rendered radiance, over pixels not clipped in every "
           "frame. The structure views are full of texture near the sensor's Nyquist rate, and a Bayer "
           "sensor measures one channel per photosite: the 2×2-binned columns show how much of the "
           "per-pixel error is demosaicing.")

    # 2. lighting
    r.section("2 · Lighting: the sky from the mirror sphere, the sun from the black and grey spheres")
    for s, shot in enumerate(world.shots):
        if s >= 1 and shot.view != 0:
            continue  # one per lighting (the probe sees the same sky for every view of a lighting)
        ldir = out / "calibrated" / "lighting" / f"{s:04d}"
        items = [(ldir / n, c) for n, c in (("sky_preview.png", f"shot {s} ({shot.lighting}): recovered sky, sun marked"),
                                               ("diffuse_check.png", "diffuse sphere: observed | predicted"))]
        r.figures([(p, c) for p, c in items if p.exists()], width=520)
    rows = []
    for row in m["shots"]:
        rows.append([row["shot"], row["lighting"], "yes" if row.get("sun_true") else "no",
                     "yes" if row.get("sun_found") else "no", _fmt(row.get("sun_angle_deg"), "°"),
                     _fmt(max(row["sun_irradiance_err"])) if row.get("sun_irradiance_err") else "—",
                     _fmt(row.get("sky_median")), _fmt(row.get("sun_sky_ratio"))])
    r.table(["shot", "lighting", "true sun", "sun found", "direction error", "irradiance error (worst channel)",
             "sky median error", "sun:sky"], rows)

    # 3. albedo
    a = m["albedo"]
    r.section("3 · Solve: the albedo recovered vs the truth")
    if "_arrays" in a:
        arr = a["_arrays"]
        from calibrate.preview import srgb_encode

        def albedo_png(name, x):
            return write_png(assets / name, (srgb_encode(np.clip(x, 0, 1)) * 255 + 0.5).astype(np.uint8))

        shown = np.where(arr["seen"][..., None], arr["albedo"], arr["albedo"] * 0.35)
        r.figures([(albedo_png("albedo_recovered.png", shown), "recovered albedo (texels no photo sees dimmed)"),
                   (albedo_png("albedo_truth.png", arr["truth"]), "ground-truth albedo"),
                   (write_png(assets / "albedo_error.png", false_colour(arr["err"], vmin=0, vmax=0.10)),
                    "relative error, 0 (black) … 10 % (yellow); grey: not seen")], width=360)
        r.table(["texels", "seen (confidence > 0)", "coverage of visible", "median error", "p90 error",
                 "confidence ≥ 1 px", "median error", "p90 error"],
                [[f"{a['texture'][0]}×{a['texture'][1]}", a["seen_texels"], _fmt(a["coverage"]),
                  _fmt(a["median"]), _fmt(a["p90"]), a["firm_texels"], _fmt(a["median_firm"]),
                  _fmt(a["p90_firm"])]])
        if a.get("parts"):
            r.table(["part", "texels", "median error", "p90 error"],
                    [[k, v["texels"], _fmt(v["median"]), _fmt(v["p90"])] for k, v in a["parts"].items()])
    conv = _convergence_plot(m.get("solve", {}), assets / "convergence.png")
    if conv:
        r.figures([(conv, "per iteration: photo-vs-render residual and relative albedo change")], width=560)

    # 4. relight
    r.section(f"4 · Relighting under a new light ({RELIGHT_NAME})")
    rd = out / "relight"
    items = []
    if (rd / "sunset.exr").exists() and (rd / "sunset_truth.exr").exists():
        ra, _ = read_exr(rd / "sunset.exr")
        rb, _ = read_exr(rd / "sunset_truth.exr")
        lum = rb.mean(axis=2)
        exposure = 1.0 / max(float(np.percentile(lum[lum > 0], 99)), 1e-9) if (lum > 0).any() else 1.0
        items = [(write_png(assets / "relit.png", tonemap(ra, exposure=exposure)), "recovered albedo, relit"),
                 (write_png(assets / "relit_truth.png", tonemap(rb, exposure=exposure)), "true albedo, same light")]
        if m.get("relight"):
            items.append((write_png(assets / "relit_error.png", false_colour(m["relight"]["_arrays"]["err"], vmin=0, vmax=0.10)),
                          f"relative difference (median {_fmt(m['relight']['median'])})"))
    r.figures(items, width=360)
    r.section("Method and honesty")
    r.text("Ground truth is rendered with the sun as a real 0.53° disk and more samples than the solver uses; "
           "the solver sees only what the pipeline recovered: the calibrated HDR photographs, the recovered "
           "skies and suns, and the known camera poses. Texels no photograph sees are reported, not counted.")
    return r.write()


RELIGHT_NAME = "sunset"


def _convergence_plot(solve: dict, path: Path) -> Path | None:
    iters = [h for h in solve.get("iterations", []) if not h.get("final")]
    if not iters:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.2), dpi=100)
    it = [h["iteration"] for h in iters]
    ax.semilogy(it, [max(h.get("residual") or 1e-9, 1e-9) for h in iters], "o-", label="residual (photo vs render)")
    ch = [h.get("change") for h in iters]
    if any(c is not None for c in ch):
        ax.semilogy([i for i, c in zip(it, ch) if c], [c for c in ch if c], "s--", label="relative albedo change")
    ax.set_xlabel("iteration")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def print_summary(con, m: dict, timings: dict, report: Path, check: dict | None) -> None:
    from rich.table import Table

    t = Table(title="unlight demo: accuracy against the ground truth")
    for c in ("metric", "measured", "target", ""):
        t.add_column(c)
    for name, unit, value, target, ok in m["verdicts"]:
        tgt = "" if target != target else _fmt(target, unit)
        t.add_row(name, _fmt(value, unit) if value is not None else ("yes" if ok else "no"), tgt,
                  "[green]pass[/green]" if ok else ("[red]fail[/red]" if ok is not None else "n/a"))
    con.print(t)
    tt = Table(title="timings (s)")
    tt.add_column("stage")
    tt.add_column("seconds", justify="right")
    for k, v in timings.items():
        tt.add_row(k, f"{v:.1f}")
    con.print(tt)
    if check is not None:
        if check.get("loaded") and not check.get("broken") and not check.get("errors"):
            con.print(f"browser check: loaded in headless Chromium, {check['images']} images, no errors")
        else:
            con.print(f"[red]browser check failed[/red]: {check}")
    con.print(f"report: [bold]{report}[/bold]")
