"""Benchmark: RAW bracket → HDR EXR, unlight vs colour-hdri vs a naive numpy merge, per stage.

A 7-frame bracket (default 6000×4000 = 24 MP, 2-stop steps 1/8000 … 1/2 s, f/8, ISO 100) is
made by the sensor model (sim.sensor, Canon-like, shot + read noise, 14-bit) from a known
synthetic radiance map (1 … 5·10⁵ HDR units, textured, a clipped "sun" disk) and written
as real DNG files to a temporary directory. Each pipeline then runs in its own subprocess
(so that its peak resident memory, ``ru_maxrss``, is its own) on the same files:

- **unlight**: ``calibrate.hdr.hdr_from_files`` — decode (rawpy raw_image_visible), merge in
  the mosaic domain (Granados 2010 weights, exposure-ratio check), Malvar 2004 + Cok 1987
  demosaic, camera → Rec.709, EXR write (float32, the default codec: none), on every core
  (threads); **unlight-1thread** the same on one thread; **unlight-zip** with ZIP.
- **baseline** (with ``--baseline-root DIR``): ``hdr_from_files`` of another checkout (e.g.
  the main branch before a change), to measure a speed-up in the same run.
- **colour-hdri**: rawpy ``postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16,
  use_camera_wb=True, output_color=sRGB, user_flip=0)`` per frame (LibRaw AHD demosaic, its
  16-bit integer pipeline), scaled to [0, 1], ``colour_hdri.image_stack_to_HDRI`` with its
  default Debevec 1997 weights, EXR write — as colour-hdri's users feed it.
- **naive**: the mosaic-domain merge a user writes in numpy: the whole stack as float64, hat
  weights, ``(raw − black)/span/scale`` averaged, bilinear demosaic, colour matrix, EXR write.

Accuracy: relative error against the ground-truth Rec.709 radiance over pixels well exposed
(every channel within 5–90 % of full scale) in at least one frame, median and p95. unlight
and naive are in absolute HDR units (no fit); colour-hdri's output has its own units and
white balance, so it gets a per-channel least-squares scale to the ground truth first
(which can only flatter it).

Each pipeline reports wall seconds per stage (decode, merge, demosaic + colour, write), its
CPU seconds (user + system: what it costs on a loaded machine; per stage too for unlight),
and its peak RSS; the summary gives every pipeline's speed relative to the naive merge
measured in the same run (timings on a shared machine vary with its load; ratios within one
run much less). One bracket at a time, one pipeline after the other.

The 1-minute load average is recorded before and after every pipeline run. A run is
**clean** when it stayed below half the cores the pipelines may use (``--cpus``, else all)
before every run: then walls are the machine's, not its neighbours'; the JSON says
``"clean_run"`` and the table is marked otherwise. ``--repeat N`` runs every pipeline N times
and keeps the fastest (by total wall; all totals are kept); ``--cpus 0,1`` pins every pipeline
to those cores (e.g. "2 cores" on a bigger machine; the pipelines' thread counts follow).

Usage::

    python benchmarks/bench_hdr.py [--quick] [--keep DIR] [--baseline-root DIR] [--repeat N]
        [--cpus 0,1] [--pipelines unlight,unlight-1thread,unlight-zip,naive,colour-hdri]

A clean measurement of the target (≤ 3 s per 7 × 24-MP bracket on 2 cores)::

    python benchmarks/bench_hdr.py --keep /tmp/hdr-bench --cpus 0,1 --repeat 3 \
        --pipelines unlight,unlight-1thread,naive

Prints a table and writes benchmarks/results/hdr.json (hdr_quick.json with --quick).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# the 'baseline' child imports another checkout's modules (UNLIGHT_BENCH_ROOT) instead of this one's
sys.path.insert(0, os.environ.get("UNLIGHT_BENCH_ROOT", str(ROOT)))

EXPOSURES = [Fraction(1, 8000), Fraction(1, 2000), Fraction(1, 500), Fraction(1, 125),
             Fraction(1, 30), Fraction(1, 8), Fraction(1, 2)]
F_NUMBER, ISO = 8.0, 100


def radiance_rows(h: int, w: int, r0: int, r1: int) -> np.ndarray:
    """Rows r0:r1 of the ground-truth radiance (deterministic, made in bands)."""
    y, x = np.mgrid[r0:r1, 0:w].astype(np.float32)
    u = x / w
    lum = np.exp(np.log(1.0) + u * np.log(5e5)) * (1 + 0.25 * np.sin(y / 7.0) * np.cos(x / 11.0))
    lum *= 1 + 0.1 * np.sin((x + 2 * y) / 3.0)
    col = np.stack([1 + 0.25 * np.sin(y / (h / 7)), np.ones_like(u), 1 + 0.25 * np.cos(x / (w / 5))], -1)
    rad = (lum[..., None] * col).astype(np.float32)
    cy, cx, rr = h * 0.3, w * 0.85, max(3, h // 200)
    sun = (y - cy) ** 2 + (x - cx) ** 2 < rr * rr
    rad[sun] = 5e9
    return rad


def make_bracket(d: Path, h: int, w: int, seed: int = 7) -> list[Path]:
    from sim.sensor import structure_sensor

    s = structure_sensor(w, h)
    sig = np.empty((h, w), np.float32)
    band = 512
    for r0 in range(0, h, band):
        r1 = min(h, r0 + band)
        sub = structure_sensor(w, r1 - r0 + (r1 - r0) % 2)
        sig[r0:r1] = sub.camera_signal(radiance_rows(h, w, r0, r1))
    rng = np.random.default_rng(seed)
    paths = []
    for i, t in enumerate(EXPOSURES):
        p = d / f"IMG_{i:02d}.dng"
        p.write_bytes(s.capture(sig, exposure_s=t, f_number=F_NUMBER, iso=ISO, rng=rng))
        paths.append(p)
    return paths


# --------------------------------------------------------------------------------------
# pipelines (run in a child process)
# --------------------------------------------------------------------------------------

def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def _rss_mb(field: str = "VmRSS") -> float:
    """This process's resident memory (``VmRSS``) or its high-water mark (``VmHWM``), MiB.

    VmHWM, not ``ru_maxrss``: on Linux a child's ru_maxrss starts at its parent's high-water
    mark at fork (it survives exec), so pipelines run after a large accuracy check in the
    parent would all report the parent's peak.
    """
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    return 0.0


def run_unlight(paths, out, **kw):
    from calibrate.hdr import hdr_from_files

    t0 = time.perf_counter()
    res = hdr_from_files(paths, out, **kw)
    total = time.perf_counter() - t0
    tm = res["timings"]
    r = {"decode_s": tm["decode_s"], "merge_s": tm["merge_s"],
         "demosaic_s": tm["demosaic_color_s"], "write_s": tm["write_s"], "total_s": total}
    for stage, key in (("decode", "decode"), ("merge", "merge"), ("demosaic", "demosaic_color"),
                       ("write", "write")):
        if f"{key}_cpu_s" in tm:  # a baseline checkout may not report them
            r[f"{stage}_cpu_s"] = tm[f"{key}_cpu_s"]
    return r


def run_unlight_1thread(paths, out):
    return run_unlight(paths, out, threads=1)


def run_unlight_zip(paths, out):
    return run_unlight(paths, out, compression="zip")


def run_colour_hdri(paths, out):
    import rawpy
    from colour_hdri import Image, ImageStack, image_stack_to_HDRI
    from colour_hdri.utilities.image import Metadata

    from calibrate.exr import write_exr
    from calibrate.raw import read_exif

    t0 = time.perf_counter()
    stack = ImageStack()
    for p in paths:
        ex = read_exif(p)
        with rawpy.imread(str(p)) as raw:
            rgb = raw.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16,
                                  use_camera_wb=True, output_color=rawpy.ColorSpace.sRGB,
                                  user_flip=0)
        stack.append(Image(str(p), rgb / 65535.0,
                           Metadata(float(ex["f_number"]), float(ex["exposure_s"]), float(ex["iso"]))))
        del rgb
    t1 = time.perf_counter()
    hdr = image_stack_to_HDRI(stack)
    t2 = time.perf_counter()
    write_exr(out, hdr.astype(np.float32))
    t3 = time.perf_counter()
    return {"decode_s": t1 - t0, "merge_s": t2 - t1, "demosaic_s": 0.0, "write_s": t3 - t2,
            "total_s": t3 - t0, "note": "decode includes LibRaw's demosaic and colour (postprocess)"}


def run_naive(paths, out):
    from calibrate.color import camera_to_rec709
    from calibrate.demosaic import demosaic_bilinear
    from calibrate.exr import write_exr
    from calibrate.raw import read_raw

    t0 = time.perf_counter()
    frames = [read_raw(p) for p in paths]
    t1 = time.perf_counter()
    h, w = frames[0].shape
    num = np.zeros((h, w))
    den = np.zeros((h, w))
    for f in frames:
        bl = np.tile(f.black, (h // 2, w // 2))
        y = (f.mosaic.astype(np.float64) - bl) / (f.white - bl)
        wgt = np.clip(np.minimum(y, 1 - y), 0, None) * (y < 0.97)
        num += wgt * y / f.scale()
        den += wgt
    mos = (num / np.maximum(den, 1e-12)).astype(np.float32)
    t2 = time.perf_counter()
    rgb = demosaic_bilinear(mos, frames[0].cfa)
    rgb = rgb @ camera_to_rec709(frames[0].color_matrix).T.astype(np.float32)
    t3 = time.perf_counter()
    write_exr(out, rgb)
    t4 = time.perf_counter()
    return {"decode_s": t1 - t0, "merge_s": t2 - t1, "demosaic_s": t3 - t2, "write_s": t4 - t3,
            "total_s": t4 - t0}


PIPELINES = {"unlight": run_unlight, "unlight-1thread": run_unlight_1thread, "unlight-zip": run_unlight_zip,
             "baseline": run_unlight, "colour-hdri": run_colour_hdri, "naive": run_naive}


def child(name: str, d: Path, out: Path) -> None:
    import warnings

    warnings.filterwarnings("ignore")
    paths = sorted(d.glob("IMG_*.dng"))
    # import everything first: the baseline excludes interpreter + libraries
    import OpenEXR  # noqa: F401
    import rawpy  # noqa: F401

    import calibrate.hdr  # noqa: F401
    if name == "colour-hdri":
        import colour_hdri  # noqa: F401
    base = _rss_mb()
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    res = PIPELINES[name](paths, out)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    res["cpu_s"] = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    res["peak_rss_mb"] = _rss_mb("VmHWM")
    res["exr_mib"] = out.stat().st_size / 2 ** 20
    res["baseline_rss_mb"] = base
    print("RESULT " + json.dumps(res))


# --------------------------------------------------------------------------------------

def accuracy(out: Path, h: int, w: int, fit: bool) -> dict:
    from calibrate.color import rec709_to_camera
    from calibrate.exr import read_exr
    from sim.sensor import structure_sensor

    img, _ = read_exr(out)
    s = structure_sensor(w, h)
    m = rec709_to_camera(s.color_matrix).astype(np.float32)
    errs, num, den = [], np.zeros(3), np.zeros(3)
    band = 500
    masks = []
    for r0 in range(0, h, band):
        r1 = min(h, r0 + band)
        gt = radiance_rows(h, w, r0, r1)
        cam = gt @ m.T
        ok = np.zeros(gt.shape[:2], bool)
        for t in EXPOSURES:
            e = cam * s.exposure_factor(t, F_NUMBER, ISO)
            ok |= (e.min(-1) >= 0.05) & (e.max(-1) <= 0.9)
        ok[:, :4] = ok[:, -4:] = False
        if r0 == 0:
            ok[:4] = False
        if r1 == h:
            ok[-4:] = False
        o = img[r0:r1]
        if fit:
            num += (o[ok] * gt[ok]).sum(0)
            den += (o[ok] ** 2).sum(0)
        masks.append((r0, r1, ok))
    k = num / den if fit else np.ones(3)
    for r0, r1, ok in masks:
        gt = radiance_rows(h, w, r0, r1)
        rel = np.abs(img[r0:r1] * k.astype(np.float32) - gt) / gt
        errs.append(rel[ok].reshape(-1))
    e = np.concatenate(errs)
    return {"median_rel_err": float(np.median(e)), "p95_rel_err": float(np.percentile(e, 95)),
            "pixels": int(sum(ok.sum() for _, _, ok in masks)), "fitted_scale": k.tolist() if fit else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2000×1500 (3 MP) instead of 24 MP")
    ap.add_argument("--keep", metavar="DIR", help="write (or reuse) the bracket here")
    ap.add_argument("--pipelines", default="unlight,unlight-1thread,unlight-zip,naive,colour-hdri",
                    help="comma-separated: " + ", ".join(PIPELINES))
    ap.add_argument("--baseline-root", metavar="DIR",
                    help="another checkout whose calibrate.hdr runs as the 'baseline' pipeline (added first)")
    ap.add_argument("--repeat", type=int, default=1, metavar="N",
                    help="run every pipeline N times and keep the fastest (default 1)")
    ap.add_argument("--cpus", metavar="LIST",
                    help="pin every pipeline to these cores, e.g. 0,1 (default: all this process may use)")
    ap.add_argument("--child", nargs=3, metavar=("NAME", "DIR", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], Path(args.child[1]), Path(args.child[2]))
        return 0
    h, w = (1500, 2000) if args.quick else (4000, 6000)
    tmp = tempfile.TemporaryDirectory(prefix="bench_hdr_")
    d = Path(args.keep) if args.keep else Path(tmp.name)
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    paths = sorted(d.glob("IMG_*.dng"))
    if len(paths) != len(EXPOSURES):
        paths = make_bracket(d, h, w)
    gen_s = time.perf_counter() - t0
    raw_mb = len(EXPOSURES) * h * w * 2 / 2 ** 20
    print(f"bracket: {len(paths)} DNG frames, {w}×{h} ({w * h / 1e6:.1f} MP), raw mosaics "
          f"{raw_mb:.0f} MiB, made in {gen_s:.1f} s → {d}", flush=True)
    cpus = sorted({int(c) for c in args.cpus.split(",")}) if args.cpus else None
    n_cores = len(cpus) if cpus else len(os.sched_getaffinity(0))
    clean_below = 0.5 * n_cores
    load_start = os.getloadavg()[0]
    print(f"load average (1 min) {load_start:.2f} on {os.cpu_count()} CPUs; pipelines on "
          f"{n_cores} cores{' ' + str(cpus) if cpus else ''}; clean below {clean_below:.1f}", flush=True)
    results = {}
    names = args.pipelines.split(",")
    if args.baseline_root and "baseline" not in names:
        names.insert(0, "baseline")
    for name in names:
        out = d / f"out_{name}.exr"
        env = dict(os.environ)
        if name == "baseline":
            if not args.baseline_root:
                print("baseline: needs --baseline-root", flush=True)
                continue
            env["UNLIGHT_BENCH_ROOT"] = str(Path(args.baseline_root).resolve())
        runs = []
        for rep in range(max(1, args.repeat)):
            load0 = os.getloadavg()[0]
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, __file__, "--child", name, str(d), str(out)],
                                  capture_output=True, text=True, env=env,
                                  preexec_fn=(lambda: os.sched_setaffinity(0, cpus)) if cpus else None)
            wall = time.perf_counter() - t0
            line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
            if proc.returncode != 0 or line is None:
                runs = [{"error": (proc.stderr or proc.stdout).strip().splitlines()[-1:]}]
                break
            r = json.loads(line[7:])
            r["process_wall_s"] = wall
            r["load_average_1min_before"], r["load_average_1min_after"] = load0, os.getloadavg()[0]
            if rep < args.repeat - 1:
                out.unlink(missing_ok=True)
            runs.append(r)
        if "error" in runs[0]:
            results[name] = runs[0]
            print(f"{name}: FAILED {results[name]['error']}", flush=True)
            continue
        r = min(runs, key=lambda x: x["total_s"])
        r["all_total_s"] = [x["total_s"] for x in runs]
        r["max_load_average_1min"] = max(max(x["load_average_1min_before"], x["load_average_1min_after"])
                                         for x in runs)
        r.update(accuracy(out, h, w, fit=(name == "colour-hdri")))
        results[name] = r
        cpu_st = "".join(f" {k[:-6]} {r[k]:.2f}" for k in ("decode_cpu_s", "merge_cpu_s", "demosaic_cpu_s",
                                                            "write_cpu_s") if k in r)
        print(f"{name}: {r['total_s']:.2f} s (CPU {r['cpu_s']:.2f} s{';' + cpu_st if cpu_st else ''}), "
              f"peak {r['peak_rss_mb']:.0f} MiB, median {r['median_rel_err'] * 100:.2f}% "
              f"p95 {r['p95_rel_err'] * 100:.2f}%, load {r['load_average_1min_before']:.2f}"
              + (f", runs {', '.join(f'{t:.2f}' for t in r['all_total_s'])}" if len(runs) > 1 else ""),
              flush=True)
        out.unlink(missing_ok=True)
    # table
    cols = ["decode_s", "merge_s", "demosaic_s", "write_s", "total_s", "cpu_s", "peak_rss_mb", "exr_mib",
            "median_rel_err", "p95_rel_err"]
    naive = results.get("naive", {})
    print()
    print(f"{'pipeline':<16}" + "".join(f"{c:>15}" for c in cols) + f"{'peak/raw':>10}{'vs naive':>10}")
    for name, r in results.items():
        if "error" in r:
            print(f"{name:<16} failed")
            continue
        vals = []
        for c in cols:
            v = r[c]
            vals.append(f"{v * 100:14.2f}%" if "err" in c else f"{v:15.2f}")
        r["peak_over_raw"] = (r["peak_rss_mb"] - r["baseline_rss_mb"]) / raw_mb
        if "total_s" in naive:
            r["speedup_vs_naive"] = naive["total_s"] / r["total_s"]
            r["cpu_ratio_vs_naive"] = naive["cpu_s"] / r["cpu_s"]
        sp = f"{r['speedup_vs_naive']:9.2f}x" if "speedup_vs_naive" in r else f"{'':>10}"
        print(f"{name:<16}" + "".join(vals) + f"{r['peak_over_raw']:10.2f}" + sp)
    max_load = max([load_start] + [r["max_load_average_1min"] for r in results.values() if "error" not in r])
    summary = {"width": w, "height": h, "frames": len(EXPOSURES),
               "exposures": [str(t) for t in EXPOSURES], "raw_mib": raw_mb, "generate_s": gen_s,
               "cpu_count": os.cpu_count(), "cpu": _cpu_name(), "cores_used": n_cores, "cpus": cpus,
               "repeat": args.repeat, "load_average_1min_at_start": load_start,
               "load_average_1min_at_end": os.getloadavg()[0], "max_load_average_1min": max_load,
               "clean_run": max_load < clean_below, "baseline_root": args.baseline_root, "results": results}
    ok = {k: v for k, v in results.items() if "error" not in v}
    if "unlight" in ok and "colour-hdri" in ok:
        summary["speedup_vs_colour_hdri"] = ok["colour-hdri"]["total_s"] / ok["unlight"]["total_s"]
        print(f"\nunlight is {summary['speedup_vs_colour_hdri']:.1f}× faster than colour-hdri end to end")
    if "unlight" in ok:
        summary["unlight_peak_over_raw"] = ok["unlight"]["peak_over_raw"]
    if "unlight" in ok and "baseline" in ok:
        summary["speedup_vs_baseline"] = ok["baseline"]["total_s"] / ok["unlight"]["total_s"]
        print(f"unlight is {summary['speedup_vs_baseline']:.2f}× faster than the baseline checkout")
    if "unlight" in ok:
        u = ok["unlight"]
        print(f"unlight: {u['total_s']:.2f} s wall, {u['cpu_s']:.2f} CPU s per {len(EXPOSURES)}-frame "
              f"{w * h / 1e6:.0f}-MP bracket on {n_cores} cores (target ≤ 3 s on 2 cores)")
    print("clean run" if summary["clean_run"] else
          f"NOT a clean run: the load average reached {max_load:.1f} (clean below {clean_below:.1f}): "
          "walls include other jobs' time; compare CPU seconds and the ratios within this run")
    res_dir = ROOT / "benchmarks" / "results"
    res_dir.mkdir(parents=True, exist_ok=True)
    name = "hdr_quick.json" if args.quick else "hdr.json"
    (res_dir / name).write_text(json.dumps(summary, indent=2))
    print(f"wrote {res_dir / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
