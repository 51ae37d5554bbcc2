"""The demo's report page and its terminal summary, from :func:`demo.accuracy.measure`'s numbers.

The page (``DIR/report.html``, images under ``DIR/report_files``): the accuracy table against
the targets, timings and the commands run; the structure photographs; the recovered skies
with the sun marked and the diffuse-sphere check; the albedo recovered vs the truth with its
error map, the whole texture's and each part's errors; the held-out ColorChecker's solved vs
true swatches and its ΔE2000 per patch (:func:`chart_section`); the convergence plot; the relit
building beside the same render of the true albedo.

Public objects: :func:`write_report`, :func:`print_summary`, :func:`chart_section`,
:func:`chart_rows`, :func:`chart_swatches`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from calibrate.exr import read_exr
from calibrate.preview import false_colour, tonemap, write_png


def _fmt(v, unit="") -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        if unit == "ΔE":
            return f"{v:.2f}"
        if unit == "°":
            return f"{v:.3f}°"
        if abs(v) < 1:
            return f"{100 * v:.2f} %"
        return f"{v:.3g}"
    return str(v)


def write_report(out: Path, world, m: dict, timings: dict, commands, profile, *, quick: bool) -> Path:
    """Write ``out/report.html`` (images in ``out/report_files``); returns its path.

    Parameters
    ----------
    out : Path
        The demo's output folder (the calibrated HDRs and lighting are read from it).
    world : sim.world.VirtualWorld
    m : dict
        :func:`demo.accuracy.measure`'s metrics.
    timings : dict of str to float
        Seconds per stage.
    commands : list of (stage, command line)
    profile : dict
        The demo profile (quality, the relight lighting).
    quick : bool
        Whether this was the quick demo (the subtitle says so).
    """
    from demo.html import Report, Verdict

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
    r.text(targets_line(m))
    if m.get("targets_note"):
        r.text("Why the quick demo's targets differ: " + m["targets_note"])
    if m.get("budget"):
        budget_section(r, m["budget"])
    if m.get("sfm"):
        sfm_section(r, m["sfm"])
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
        captions = (("sky_preview.png", f"shot {s} ({shot.lighting}): recovered sky, sun marked"),
                    ("diffuse_check.png", "diffuse sphere: observed | predicted"))
        items = [(ldir / n, c) for n, c in captions]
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
            r.table(["part", "texels seen", "median error", "p90 error"], part_rows(a["parts"]),
                    caption="per part of the temple (steps, columns and cella inter-reflect most)")
    if m.get("chart"):
        chart_section(r, m["chart"], a, assets)
    conv = _convergence_plot(m.get("solve", {}), assets / "convergence.png")
    if conv:
        r.figures([(conv, "per iteration: photo-vs-render residual and relative albedo change")], width=560)

    # 4. relight
    r.section(f"4 · Relighting under a new light ({profile['relight']})")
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
            err_png = write_png(assets / "relit_error.png",
                                false_colour(m["relight"]["_arrays"]["err"], vmin=0, vmax=0.10))
            items.append((err_png, f"relative difference (median {_fmt(m['relight']['median'])})"))
    r.figures(items, width=360)
    r.section("Method and honesty")
    r.text("Ground truth is rendered with the sun as a real 0.53° disk and more samples than the solver uses; "
           "the solver sees only what the pipeline recovered: the calibrated HDR photographs, the recovered "
           "skies and suns, and the known camera poses. Texels no photograph sees are reported, not counted.")
    return r.write()


def chart_rows(chart: dict[str, Any]) -> list[list[Any]]:
    """The chart table's rows: patch, interior texels seen, true and solved linear RGB, ΔE2000."""
    def rgb(v):
        return "—" if v is None else " ".join(f"{x:.3f}" for x in v)

    return [[i + 1, p["name"], p["texels"], rgb(p["true"]), rgb(p["solved"]), _fmt(p["delta_e"], "ΔE")]
            for i, p in enumerate(chart.get("patches", []))]


def chart_swatches(chart: dict[str, Any], cell: int = 48) -> np.ndarray:
    """(4·cell, 6·cell, 3) uint8 sRGB: each patch's true colour (left half) beside its solved
    colour (right half), in the chart's layout; a patch not seen shows a dark grey right half
    with a cross."""
    from calibrate.preview import srgb_encode

    rows, cols = 4, 6
    img = np.full((rows * cell, cols * cell, 3), 0.035, np.float64)
    g = max(1, cell // 12)
    for i, p in enumerate(chart.get("patches", [])[:rows * cols]):
        r, c = divmod(i, cols)
        y0, x0 = r * cell + g, c * cell + g
        y1, x1, xm = (r + 1) * cell - g, (c + 1) * cell - g, c * cell + cell // 2
        img[y0:y1, x0:xm] = np.clip(p["true"], 0, 1)
        if p["solved"] is not None:
            img[y0:y1, xm:x1] = np.clip(p["solved"], 0, 1)
        else:
            img[y0:y1, xm:x1] = 0.02
            d = np.arange(min(y1 - y0, x1 - xm))
            img[y0 + d, xm + d] = img[y0 + d, x1 - 1 - d] = 0.5
    return (srgb_encode(np.clip(img, 0, 1)) * 255 + 0.5).astype(np.uint8)


def chart_section(r, chart: dict[str, Any], albedo: dict[str, Any], assets: Path) -> None:
    """The held-out ColorChecker on the report page: swatches, ΔE2000 per patch, beside the
    relative texel error on the chart's texels."""
    r.section("3b · The held-out ColorChecker: solved albedo in colour terms")
    if chart.get("error"):
        r.text(f"Not measured: {chart['error']}.")
        return
    part = (albedo.get("parts") or {}).get("chart") or {}

    def pct(v):
        return "—" if v is None else f"{100 * v:.1f} %"

    r.figures([(write_png(assets / "chart_swatches.png", chart_swatches(chart)),
                "each patch: true reflectance (left) | solved albedo (right), sRGB; crossed: not seen")],
              width=432)
    if chart.get("delta_e_mean") is None:
        r.text(f"No patch of the chart was seen by a photo (0 of {chart.get('patches_total', 24)}): "
               "ΔE2000 not measured.")
    else:
        r.text(f"Mean ΔE2000 {_fmt(chart['delta_e_mean'], 'ΔE')}, max {_fmt(chart['delta_e_max'], 'ΔE')} "
               f"({chart['worst']}), over {chart['patches_seen']} of {chart['patches_total']} patches seen; "
               f"the relative texel error on the chart's texels (frame included): median {pct(part.get('median'))}, "
               f"p90 {pct(part.get('p90'))}. Heritage imaging grades colour by mean ΔE2000 (FADGI 4-star: < 2). "
               "The chart is held out: no calibration fits to it; each patch is the median of the solved "
               "albedo over its interior texels (those at the patch borders dropped), as CIE Lab (D65, "
               "white Y = 1) against its true reflectance (colour-science's BabelColor spectra under D65).")
    r.table(["#", "patch", "texels seen", "true RGB (linear)", "solved RGB (linear)", "ΔE2000"],
            chart_rows(chart))
    if chart.get("note"):
        r.text(chart["note"] + " The chart's texels are left out of the whole-texture albedo numbers above "
               "(they keep their row, 'chart', in the per-part table).")


def targets_line(m: dict) -> str:
    """"k of n targets met" (and whether that is all of them)."""
    t = m.get("targets_met") or {}
    k, n = t.get("met", 0), t.get("of", 0)
    return f"{k} of {n} targets met" + ("." if k == n else f": {n - k} not met (demo.json's ok is false).")


def budget_rows(budget: dict) -> list[list[Any]]:
    """The error budget's rows: stage, what it feeds the solver, median, p90, coverage, and the
    same on texels with ≥ 1 px of evidence."""
    rows = []
    for st in budget.get("stages", []):
        a = st.get("albedo") or {}
        rows.append([st["stage"], st["label"], _fmt(a.get("median")), _fmt(a.get("p90")), _fmt(a.get("coverage")),
                     _fmt(a.get("median_firm")), _fmt(a.get("p90_firm"))])
    return rows


def budget_section(r, budget: dict) -> None:
    """The error budget table (:mod:`demo.budget`) on the report page."""
    r.section("Error budget: where the albedo error enters")
    r.table(["stage", "the solver is given", "median error", "p90 error", "coverage", "median (≥ 1 px)",
             "p90 (≥ 1 px)"], budget_rows(budget),
            caption="the same photographs and cameras, solved with the same command and settings, in the same run")
    if budget.get("notes"):
        r.text(" ".join(budget["notes"]))


def sfm_albedo_rows(sfm: dict) -> list[list[Any]]:
    """The albedo error with the true poses and with the SfM poses: run, photos, median, p90,
    coverage, and the same on texels with ≥ 1 px of evidence."""
    rows = []
    for label, a, n in (("true poses", sfm.get("albedo_true_poses") or {}, sfm.get("n_photos_true")),
                        ("SfM poses", sfm.get("albedo") or {}, sfm.get("n_photos"))):
        rows.append([label, "—" if n is None else n, _fmt(a.get("median")), _fmt(a.get("p90")),
                     _fmt(a.get("coverage")), _fmt(a.get("median_firm")), _fmt(a.get("p90_firm"))])
    return rows


def sfm_pose_rows(sfm: dict) -> list[list[Any]]:
    """The SfM pose errors after alignment: photo set, registered, folded, rotation and centre errors."""
    p = sfm.get("poses") or {}
    rows = []
    for label, e, n in (("all SfM photos", p.get("all") or {}, p.get("photos")),
                        ("structure photos", p.get("structure") or {}, None)):
        reg = e.get("n")
        folded = e.get("folded") or []
        rows.append([label, f"{reg}/{n if n is not None else reg + len(e.get('missing') or [])}", len(folded),
                     _fmt(e.get("rotation_deg_median"), "°"), _fmt(e.get("rotation_deg_max"), "°"),
                     "—" if e.get("centre_m_median") is None else f"{1000 * e['centre_m_median']:.0f} mm",
                     "—" if e.get("centre_m_max") is None else f"{1000 * e['centre_m_max']:.0f} mm"])
    return rows


def sfm_text(sfm: dict) -> str:
    """One paragraph: how the SfM poses were made and what scene build refused."""
    p = sfm.get("poses") or {}
    ref = p.get("refused") or {}
    folded = (p.get("all") or {}).get("folded_deg")
    parts = [f"{p.get('photos')} photos ({p.get('views')} ring views and the session's structure photos, "
             f"{p.get('size', ['?', '?'])[0]}×{p.get('size', ['?', '?'])[1]}) went to `unlight scene poses` "
             f"(sequential matching in walking order, overlap {p.get('overlap')}); the structure photos' poses were "
             f"aligned by `scene build --gcp` ({'then ICP' if p.get('similarity_from') == 'icp' else 'no ICP'}) "
             f"and solved like the true-pose run. Errors are after that alignment; a photo more than "
             f"{folded}° off is counted as folded (mirrored by the temple's symmetry) and left out of the medians."]
    if ref:
        parts.append("scene build refused " + "; ".join(f"{k}: {v}" for k, v in sorted(ref.items())) + ".")
    else:
        parts.append("scene build refused no photo.")
    if p.get("unregistered"):
        parts.append(f"Not registered by SfM: {', '.join(p['unregistered'])}.")
    return " ".join(parts)


def sfm_section(r, sfm: dict) -> None:
    """The true-pose vs SfM-pose comparison on the report page."""
    r.section("Poses from structure-from-motion: the albedo with poses nobody gave")
    r.table(["run", "photos solved", "median error", "p90 error", "coverage", "median (≥ 1 px)", "p90 (≥ 1 px)"],
            sfm_albedo_rows(sfm), caption="the same session, calibration, mesh, solve command and settings")
    r.table(["photos", "registered", "folded", "rotation median", "rotation max", "centre median", "centre max"],
            sfm_pose_rows(sfm), caption="SfM cameras after the GCP alignment, against the true ones")
    r.text(sfm_text(sfm))


def part_rows(parts: dict[str, dict[str, Any]]) -> list[list[Any]]:
    """The per-part table's rows: part, seen texels, median and p90 relative error."""
    return [[k, v["texels"], _fmt(v["median"]), _fmt(v["p90"])] for k, v in parts.items()]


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


def _print_table(con, title: str, columns, rows) -> None:
    """A rich table of ``rows`` (each cell printed with str) under ``title``."""
    from rich.table import Table

    t = Table(title=title)
    for c in columns:
        t.add_column(c)
    for row in rows:
        t.add_row(*[str(v) for v in row])
    con.print(t)


def print_summary(con, m: dict, timings: dict, report: Path, check: dict | None) -> None:
    """Print the accuracy and timing tables and the report's path on a rich console."""
    from rich.table import Table

    t = Table(title="unlight demo: accuracy against the ground truth")
    for c in ("metric", "measured", "target", ""):
        t.add_column(c)
    for name, unit, value, target, ok in m["verdicts"]:
        tgt = "" if target != target else _fmt(target, unit)
        t.add_row(name, _fmt(value, unit) if value is not None else ("yes" if ok else "no"), tgt,
                  "[green]pass[/green]" if ok else ("[red]fail[/red]" if ok is not None else "n/a"))
    con.print(t)
    con.print(targets_line(m))
    if m.get("budget"):
        _print_table(con, "error budget: albedo error per stage",
                     ("stage", "the solver is given", "median", "p90", "coverage", "median ≥1px", "p90 ≥1px"),
                     budget_rows(m["budget"]))
    if m.get("sfm"):
        _print_table(con, "albedo error: true poses vs structure-from-motion poses",
                     ("run", "photos", "median", "p90", "coverage", "median ≥1px", "p90 ≥1px"),
                     sfm_albedo_rows(m["sfm"]))
        _print_table(con, "SfM pose errors after alignment",
                     ("photos", "posed", "folded", "rot median", "rot max", "centre med", "centre max"),
                     sfm_pose_rows(m["sfm"]))
        con.print(sfm_text(m["sfm"]), highlight=False)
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
