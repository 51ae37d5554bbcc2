"""Benchmark of the solve stage: render, ray-cast, splat and iteration times, variants, scaling.

Scene: the virtual world's temple (sim.world) photographed from 3 viewpoints under 3
lightings (the demo's schedule), at the demo's default sizes (600×400 photos, 512² albedo
texture, ``detail="default"`` ≈ 95 k triangles, 32 spp per solver render, 6 iterations) or,
with ``--quick``, small ones. The photos are rendered once (disk sun, cached on disk); their
quality does not change the timings.

Measured (each Mitsuba variant in its own subprocess: the variant is per process):

1. ``scalar_rgb`` vs ``llvm_ad_rgb``: time per render, per ray-cast (geometry pass: sub-pixel
   rays + sun visibility), per splat (weights + footprint), per iteration (all photos), and
   for llvm_ad_rgb the whole solve to convergence (target: < 5 min on 2 cores);
2. how one iteration's time grows with photo resolution, texture resolution and triangle
   count (3 sizes each, llvm_ad_rgb, 3 photos; the second iteration, after the JIT warm-up).

Prints a table and writes benchmarks/results/solve.json.

    python benchmarks/bench_solve.py [--quick] [--skip-scalar] [--out benchmarks/results/solve.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CONFIGS = {
    # the demo's default sizes; under 2 shared cores a full llvm solve is estimated from the
    # measured steady-state iteration (the quick config runs it to convergence)
    "default": {"size": (600, 400), "texture": 512, "detail": "default", "spp": 32, "iterations": 6,
                "photo_spp": 64, "env": (256, 128), "run_iterations": {"llvm_ad_rgb": 2, "scalar_rgb": 1},
                "sweep_base": (300, 200),
                "sweep_size": [(150, 100), (300, 200), (600, 400)],
                "sweep_texture": [128, 256, 512], "sweep_detail": [1, 2, 4]},
    "quick": {"size": (192, 128), "texture": 256, "detail": "low", "spp": 16, "iterations": 4,
              "photo_spp": 36, "env": (128, 64), "run_iterations": {"llvm_ad_rgb": 4, "scalar_rgb": 1},
              "sweep_base": (192, 128),
              "sweep_size": [(96, 64), (192, 128), (384, 256)],
              "sweep_texture": [64, 128, 256], "sweep_detail": [1, 2, 3]},
}


def make_scene(directory: Path, size, texture: int, detail, photo_spp: int, env, shots=None) -> Path:
    """Write scene.json + photos of the virtual temple (renders cached in directory/cache)."""
    from calibrate.exr import write_exr
    from sim.render import RenderSettings
    from sim.world import VirtualWorld

    directory.mkdir(parents=True, exist_ok=True)
    st = RenderSettings(tuple(size), photo_spp, (96, 72), 4, 16, 6, int(texture), tuple(env), detail)
    world = VirtualWorld(st, cache_dir=directory.parent / "cache")
    gt = world.write_ground_truth(directory)
    photos = []
    (directory / "photos").mkdir(exist_ok=True)
    use = world.shots if shots is None else [world.shots[i] for i in shots]
    for s in use:
        img = world.radiance("structure", s.index)
        rel = f"photos/{s.index:03d}.exr"
        write_exr(directory / rel, img)
        L = gt["lighting"][s.lighting]
        photos.append({"image": rel, "mask": None, "camera": world.camera("structure", s.index).to_dict(),
                       "lighting": {"env": str(Path(L["env"]).relative_to(directory)),
                                    "sun": str(Path(L["sun"]).relative_to(directory)) if L["sun"] else None}})
    doc = {"mesh": "mesh.ply", "texture": {"width": int(texture), "height": int(texture)},
           "bsdf": {"type": "diffuse"}, "photos": photos}
    p = directory / "scene.json"
    p.write_text(json.dumps(doc, indent=1))
    return p


def worker(args) -> None:
    """In a subprocess: time the pieces (and optionally a full solve) for one variant."""
    from solve.variant import use_variant

    variant = use_variant(args.variant)
    import numpy as np

    from solve.io import load_scene_json
    from solve.iterate import SolveSettings, prepare_photo, solve_albedo

    inp = load_scene_json(args.scene)
    s = SolveSettings(iterations=args.iterations, spp=args.spp, final_render=False,
                      min_iterations=min(2, args.iterations))
    out = {"variant": variant, "photos": len(inp.photos), "size": [inp.photos[0].camera.width,
                                                                     inp.photos[0].camera.height],
           "texture": inp.texture_size[0]}
    with open(inp.mesh_path, "rb") as fh:
        head = fh.read(4096).decode("ascii", "replace")
    out["triangles"] = int(head.split("element face ")[1].split()[0])
    t0 = time.perf_counter()
    prepared = [prepare_photo(inp, ph, s) for ph in inp.photos]
    out["geometry_pass_s"] = time.perf_counter() - t0
    out["raycast_s"] = float(np.mean([p.raycast_s for p in prepared]))
    out["splat_s"] = float(np.mean([p.splat_s for p in prepared]))
    t0 = time.perf_counter()
    r = solve_albedo(inp, s, prepared=prepared)
    out["solve_s"] = time.perf_counter() - t0 + out["geometry_pass_s"]
    its = [h for h in r.history if not h.get("final")]
    out["iterations"] = len(its)
    # the first iteration includes the JIT compilation of the render kernels (llvm/cuda):
    # steady-state times are the mean over the later iterations when there are any
    warm = its[1:] if len(its) > 1 else its
    out["first_iteration_s"] = its[0]["seconds"]
    out["iteration_s"] = float(np.mean([h["seconds"] for h in warm]))
    out["render_s"] = float(np.mean([t for h in warm for t in h["render_s"]]))
    out["update_s"] = float(np.mean([h["update_s"] for h in warm]))
    out["residual"] = [h["residual"] for h in its]
    out["change"] = [h["change"] for h in its]
    out["converged"] = r.converged
    out["stop_reason"] = r.stop_reason
    print("RESULT " + json.dumps(out))


def run_worker(scene: Path, variant: str, spp: int, iterations: int, timeout: float = 3000) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--scene", str(scene),
           "--variant", variant, "--spp", str(spp), "--iterations", str(iterations)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)
    for line in p.stdout.splitlines():
        # Mitsuba's coloured log lines can leave an ANSI reset code in front of ours
        if "RESULT " in line:
            return json.loads(line.split("RESULT ", 1)[1])
    tail = [ln for ln in (p.stderr + p.stdout).strip().splitlines() if "WARN" not in ln]
    return {"variant": variant, "error": f"exit {p.returncode}: {(tail or ['no output'])[-1]}"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (a few minutes)")
    ap.add_argument("--skip-scalar", action="store_true", help="only llvm_ad_rgb")
    ap.add_argument("--skip-sweeps", action="store_true")
    ap.add_argument("--work", default=None, help="scratch folder for scenes and cached photo renders "
                    "(default: $TMPDIR/unlight-bench-solve)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "solve.json"))
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--scene", help=argparse.SUPPRESS)
    ap.add_argument("--variant", help=argparse.SUPPRESS)
    ap.add_argument("--spp", type=int, default=32, help=argparse.SUPPRESS)
    ap.add_argument("--iterations", type=int, default=6, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(args)
        return 0
    from solve.variant import use_variant

    use_variant()  # renders the photos (sim) in this process
    cfg = CONFIGS["quick" if args.quick else "default"]
    work = Path(args.work) if args.work else Path(tempfile.gettempdir()) / "unlight-bench-solve"
    results = {"config": "quick" if args.quick else "default", "settings": cfg, "machine": {
        "cpus": os.cpu_count(), "load_avg_start": os.getloadavg()}, "variants": [], "sweeps": {}}
    t0 = time.perf_counter()
    demo = make_scene(work / "demo", cfg["size"], cfg["texture"], cfg["detail"], cfg["photo_spp"], cfg["env"])
    results["photo_render_s"] = time.perf_counter() - t0
    variants = ["llvm_ad_rgb"] + ([] if args.skip_scalar else ["scalar_rgb"])
    for v in variants:
        # scalar is only timed for 1 iteration (the per-piece times are what we compare)
        its = cfg["run_iterations"][v]
        print(f"[bench_solve] {v}: {its} iteration(s) on the demo scene ...", flush=True)
        row = run_worker(demo, v, cfg["spp"], its)
        if "error" not in row:
            # a solve of cfg["iterations"] iterations + the final render, from measured pieces
            row["estimated_solve_s"] = (row["geometry_pass_s"] + row["first_iteration_s"]
                                        + (cfg["iterations"] - 1) * row["iteration_s"]
                                        + row["photos"] * row["render_s"])
            row["estimated_iterations"] = cfg["iterations"]
        results["variants"].append(row)
    if not args.skip_sweeps:
        w0, h0 = cfg["size"]
        for kind, values in (("photo_size", cfg["sweep_size"]), ("texture", cfg["sweep_texture"]),
                             ("detail", cfg["sweep_detail"])):
            rows = []
            for val in values:
                size = val if kind == "photo_size" else cfg["sweep_base"]
                tex = val if kind == "texture" else cfg["texture"]
                det = val if kind == "detail" else cfg["detail"]
                d = work / f"{kind}-{val if not isinstance(val, (list, tuple)) else 'x'.join(map(str, val))}"
                # 3 photos: one viewpoint under each lighting
                sc = make_scene(d, size, tex, det, min(cfg["photo_spp"], 36), cfg["env"], shots=[0, 3, 6])
                print(f"[bench_solve] sweep {kind}={val} ...", flush=True)
                rows.append({"value": val, **run_worker(sc, "llvm_ad_rgb", cfg["spp"], 2)})
            results["sweeps"][kind] = rows
    results["machine"]["load_avg_end"] = os.getloadavg()
    results["stage"] = "solve"
    results["rows"] = flat_rows(results)
    results["total_s"] = time.perf_counter() - t0
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))
    print_table(results)
    print(f"wrote {out}")
    return 0


def flat_rows(r: dict) -> list[dict]:
    """One flat dict per measurement (benchmarks/run gathers these into its summary table)."""
    rows = []
    keys = ("photos", "triangles", "render_s", "raycast_s", "splat_s", "iteration_s", "iterations", "solve_s",
            "estimated_solve_s")
    for v in r["variants"]:
        rows.append({"what": f"demo scene, {v['variant']}", **{k: v.get(k) for k in keys},
                     **({"error": v["error"]} if "error" in v else {})})
    for kind, items in r.get("sweeps", {}).items():
        for row in items:
            val = row["value"]
            val = "x".join(map(str, val)) if isinstance(val, (list, tuple)) else val
            rows.append({"what": f"sweep {kind}={val}", **{k: row.get(k) for k in keys},
                         **({"error": row["error"]} if "error" in row else {})})
    return rows


def print_table(r: dict) -> None:
    print(f"\nsolve benchmark ({r['config']}): {r['settings']['size'][0]}×{r['settings']['size'][1]} photos, "
          f"texture {r['settings']['texture']}², detail {r['settings']['detail']}, spp {r['settings']['spp']}, "
          f"load avg {r['machine']['load_avg_start'][0]:.1f}")
    hdr = f"{'variant':<12} {'photos':>6} {'tris':>7} {'render s':>9} {'raycast s':>9} {'splat s':>8} " \
          f"{'iter s':>8} {'iters':>5} {'solve s':>8} {'est. solve s':>12}"
    print(hdr)
    print("-" * len(hdr))
    for v in r["variants"]:
        if "error" in v:
            print(f"{v['variant']:<12} error: {v['error']}")
            continue
        print(f"{v['variant']:<12} {v['photos']:>6} {v['triangles']:>7} {v['render_s']:>9.2f} {v['raycast_s']:>9.2f} "
              f"{v['splat_s']:>8.3f} {v['iteration_s']:>8.1f} {v['iterations']:>5} {v['solve_s']:>8.1f} "
              f"{v.get('estimated_solve_s', float('nan')):>12.1f}")
    for kind, rows in r.get("sweeps", {}).items():
        print(f"\niteration time vs {kind} (llvm_ad_rgb, 3 photos, 2nd iteration: JIT warm; "
              f"base {'x'.join(map(str, r['settings']['sweep_base']))}, texture {r['settings']['texture']}, "
              f"detail {r['settings']['detail']})")
        print(f"{kind:>12} {'tris':>7} {'render s':>9} {'raycast s':>9} {'splat s':>8} {'iter s':>8}")
        for row in rows:
            if "error" in row:
                print(f"{str(row['value']):>12} error: {row['error']}")
                continue
            val = "x".join(map(str, row["value"])) if isinstance(row["value"], (list, tuple)) else str(row["value"])
            print(f"{val:>12} {row['triangles']:>7} {row['render_s']:>9.2f} {row['raycast_s']:>9.2f} "
                  f"{row['splat_s']:>8.3f} {row['iteration_s']:>8.2f}")


if __name__ == "__main__":
    sys.exit(main())
