"""Benchmark of the lighting recovery (issue 7): timings on a big probe image, and the
accuracy table per sky against sim/probe.py renders.

Timings: a probe view rendered at 1000×750 (Mitsuba) is upsampled ×4 to a 4000×3000 probe
image (camera K scaled alike) — the cost of the recovery does not depend on the content —
then timed: sphere finding, unwrapping the mirror to 1024×512 (one unwrap), the sun (black
highlight + mirror blob + diffuse least squares), and the whole ``recover_lighting`` (which
unwraps twice: the exported sky and the board-kept local sky).

Accuracy (``--accuracy``, default on; ``--quick`` skips it): for each sky preset a 512×384
render (4 spp + 100 on the spheres), recovered without hints; sun direction error (°), sun
irradiance error per channel, sky median relative error on the measured upper hemisphere
> 10° from the sun, and the closure: the diffuse sphere rendered under the recovered light.

    python benchmarks/bench_lighting.py [--quick] [--repeat 3]

Prints a table; writes benchmarks/results/lighting.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


CPU = {}


def best_of(fn, repeat, key=None):
    """Best wall time of ``repeat`` runs; the CPU time (process_time) of that run is kept in
    CPU[key] — on a shared machine wall time includes waiting for a core."""
    ts, cs = [], []
    out = None
    for _ in range(repeat):
        c, t = time.process_time(), time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    if key:
        CPU[key] = cs[int(np.argmin(ts))]
    return min(ts), out


def timings(rig, repeat):
    import cv2

    from calibrate.lighting import recover_lighting
    from calibrate.mirror import unwrap_mirror
    from calibrate.spheres import find_spheres
    from calibrate.sun import black_highlight, mirror_blob, solve_irradiance, sun_mask_image
    from sim.probe import default_probe_camera, render_probe
    from sim.sky import lighting

    L = lighting("sunny-afternoon", width=512, height=256)
    cam_small = default_probe_camera(1000, 750)
    t = time.perf_counter()
    small = render_probe(L.env, L.sun, camera=cam_small, board=rig.probe, spp=4, sphere_spp=16, seed=1)
    render_s = time.perf_counter() - t
    cam = cam_small.scaled(4.0)
    img = cv2.resize(small, (cam.width, cam.height), interpolation=cv2.INTER_LINEAR)
    rows = {"probe_image": f"{cam.width}x{cam.height}", "render_1000x750_s": render_s}
    find_spheres(img, rig.probe, cam)  # warm-up: imports (scipy), caches
    rows["find_spheres_s"], fits = best_of(lambda: find_spheres(img, rig.probe, cam), repeat, "find_spheres_s")
    mfit, bfit, dfit = fits
    spoilt, core = sun_mask_image(img, mfit, cam)
    rows["unwrap_1024x512_s"], mir = best_of(
        lambda: unwrap_mirror(img, mfit, cam, width=1024, other_spheres=[bfit, dfit], sun_mask_px=spoilt), repeat,
        "unwrap_1024x512_s")

    def sun():
        ob = black_highlight(img, bfit, cam)
        sp, co = sun_mask_image(img, mfit, cam)
        mirror_blob(img, mfit, cam, co)
        return solve_irradiance(img, dfit, cam, mir.env, albedo=(0.30, 0.31, 0.32), to_sun=ob.to_sun,
                                others=[mfit, bfit])

    rows["sun_s"], _ = best_of(sun, repeat, "sun_s")
    rows["recover_lighting_s"], _ = best_of(
        lambda: recover_lighting(img, board=rig.probe, camera=cam, env_width=1024), max(1, repeat - 1),
        "recover_lighting_s")
    rows["cpu_s"] = dict(CPU)
    return rows


def accuracy(rig):
    from calibrate.lighting import recover_lighting
    from calibrate.sun import angle_deg
    from rigs.lighting import env_directions, sample_env
    from sim.probe import default_probe_camera, probe_scene_dict, render_probe
    from sim.sky import lighting
    from solve.scene import load_scene, render

    cam = default_probe_camera(512, 384)
    table = {}
    for name in ("sunny-morning", "sunny-afternoon", "hazy", "sunset", "overcast"):
        L = lighting(name, width=512, height=256)
        img = render_probe(L.env, L.sun, camera=cam, board=rig.probe, spp=4, sphere_spp=100, seed=3)
        t = time.perf_counter()
        row = {}
        try:
            res = recover_lighting(img, board=rig.probe, camera=cam, env_width=512)
        except Exception as exc:  # noqa: BLE001 - report, do not hide: the table says what failed
            table[name] = {"error": str(exc)}
            continue
        row["recover_s"] = time.perf_counter() - t
        d = env_directions(512, 256)
        truth = sample_env(L.env, d)
        m = ~res.env_filled & (d[..., 1] > 0)
        if L.sun is not None:
            m &= d @ np.asarray(L.sun.to_sun) < np.cos(np.radians(10))
        row["sky_median_rel_err"] = np.median(np.abs(res.env[m] / truth[m] - 1), axis=0).tolist()
        row["sky_coverage_upper"] = float(m.sum() / (d[..., 1] > 0).sum())
        row["sun_elevation_deg"] = None if L.sun is None else L.sun.elevation_deg
        if L.sun is not None and res.sun is not None:
            row["sun_dir_err_deg"] = angle_deg(res.sun.to_sun, L.sun.to_sun)
            row["mirror_dir_err_deg"] = (angle_deg(res.observations["mirror"].to_sun, L.sun.to_sun)
                                         if res.observations["mirror"].detected else None)
            row["sun_irr_rel_err"] = (np.asarray(res.sun.irradiance) / np.asarray(L.sun.irradiance) - 1).tolist()
        row["detected_sun"] = res.sun is not None
        row["true_sun"] = L.sun is not None
        row["fit_residual_rel"] = res.irradiance_fit.residual_rel.tolist()
        row["sun_sky_ratio"] = res.sun_sky_ratio
        dd, layout, crops = probe_scene_dict(res.env, res.sun, camera=cam, board=rig.probe, spp=4,
                                             sphere_spp=144, seed=11)
        k = [i for i, s in enumerate(layout.spheres) if s.kind == "diffuse"][0]
        sensor, (x0, y0, x1, y1) = crops[k]
        crop = render(load_scene(dd), sensor=sensor, spp=144, seed=5)
        px = res.irradiance_fit.pixels.astype(int)
        obs = img[px[:, 1], px[:, 0]].astype(np.float64)
        ren = crop[px[:, 1] - y0, px[:, 0] - x0].astype(np.float64)
        row["closure_rel_err"] = (ren.mean(axis=0) / obs.mean(axis=0) - 1).tolist()
        table[name] = row
    return table


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="timings only, one repeat")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "lighting.json"))
    a = ap.parse_args(argv)
    from rigs.model import load_rig
    from solve.variant import use_variant, variant_info

    use_variant()
    rig = load_rig(ROOT / "rigs" / "virtual.toml")
    result = {"machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                          "platform": platform.platform(), "load_avg_1min": os.getloadavg()[0]},
              "variant": variant_info()}
    result["timings"] = timings(rig, 1 if a.quick else a.repeat)
    print("lighting timings (best of %d)" % (1 if a.quick else a.repeat))
    cpu = result["timings"].get("cpu_s", {})
    print(f"  {'step':24s} {'wall s':>8s} {'cpu s':>8s}")
    for k, v in result["timings"].items():
        if k == "cpu_s":
            continue
        c = f"{cpu[k]:8.3f}" if k in cpu else ""
        print(f"  {k:24s} {v if isinstance(v, str) else f'{v:8.3f}'} {c}")
    if not a.quick:
        result["accuracy"] = accuracy(rig)
        print("\naccuracy per sky (512×384 probe; sky: median rel. err., upper hemisphere > 10° from the sun)")
        print(f"  {'sky':16s} {'sun dir °':>9s} {'mirror °':>9s} {'irr err R/G/B %':>20s} {'sky err G %':>11s} "
              f"{'closure R/G/B %':>20s} {'resid %':>8s}")
        for name, r in result["accuracy"].items():
            if "error" in r:
                print(f"  {name:16s} ERROR {r['error']}")
                continue
            fmt = lambda v: "/".join(f"{100 * x:+.2f}" for x in v)  # noqa: E731
            sd = f"{r['sun_dir_err_deg']:.3f}" if "sun_dir_err_deg" in r else ("none" if not r["detected_sun"] else "?")
            md = f"{r['mirror_dir_err_deg']:.3f}" if r.get("mirror_dir_err_deg") is not None else "-"
            ir = fmt(r["sun_irr_rel_err"]) if "sun_irr_rel_err" in r else "-"
            print(f"  {name:16s} {sd:>9s} {md:>9s} {ir:>20s} {100 * r['sky_median_rel_err'][1]:11.2f} "
                  f"{fmt(r['closure_rel_err']):>20s} {100 * np.mean(r['fit_residual_rel']):8.2f}")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(result, indent=2))
    print(f"\nwrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
