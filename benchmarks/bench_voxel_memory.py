#!/usr/bin/env python3
"""The voxel solve at the paper's scale: peak memory of the driver and of every Dask worker.

Runs :func:`solve.distributed.solve_voxels` on a scene (the 10 M-triangle temple with a
16k × 16k atlas in docs/performance.md, "The voxel solve") on a LocalCluster of ``--workers``
processes, or on a running cluster (``--scheduler tcp://HOST:8786``, e.g. a ``dask scheduler``
and two ``dask worker`` processes started by hand), and writes ``OUT/solve.json`` (settings,
iterations, timings, ``memory``: the driver's peak RSS, each worker process's peak RSS, the
estimate of :func:`solve.distributed.estimate_voxel_memory`) and ``OUT/albedo.exr``. A
sampling thread also records the largest RSS of the driver plus every process on this machine
that it started (``sampled_peak_bytes``).

Usage::

    benchmarks/bench_voxel_memory.py SCENE -o OUT [--workers N | --scheduler ADDR] [--voxels K]
                                     [--iterations 2] [--spp 4]
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT)]


def _sampler(stop: threading.Event, out: dict) -> None:
    import psutil

    me = psutil.Process()
    while not stop.is_set():
        try:
            procs = [me] + me.children(recursive=True)
            total = 0
            for p in procs:
                try:
                    r = p.memory_info().rss
                except psutil.Error:
                    continue
                total += r
                out["per_pid"][p.pid] = max(out["per_pid"].get(p.pid, 0), r)
            out["sum"] = max(out["sum"], total)
        except psutil.Error:
            pass
        stop.wait(0.5)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("-o", "--out", required=True)
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=2)
    g.add_argument("--scheduler", default=None)
    ap.add_argument("--voxels", type=int, default=None)
    ap.add_argument("--iterations", type=int, default=2)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--plan", default=None, help="a folder with a voxel plan of this scene to reuse (built there "
                    "when absent): the plan of a 10 M-triangle mesh and a 16k² atlas takes minutes")
    a = ap.parse_args()

    from calibrate.cluster import dask_client
    from calibrate.exr import write_exr
    from rigs.jsonio import to_jsonable
    from solve.distributed import choose_voxels, solve_voxels
    from solve.io import load_scene_json
    from solve.iterate import SolveSettings, peak_rss_bytes, prepare_photo
    from solve.variant import use_variant
    from solve.voxels import mesh_triangles

    use_variant()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    samples: dict = {"sum": 0, "per_pid": {}}
    stop = threading.Event()
    th = threading.Thread(target=_sampler, args=(stop, samples), daemon=True)
    th.start()
    t0 = time.perf_counter()
    inp = load_scene_json(a.scene)
    s = SolveSettings(iterations=a.iterations, min_iterations=a.iterations, spp=a.spp, final_render=True)
    workers = None if a.scheduler else a.workers
    with dask_client(workers, a.scheduler) as client:
        n_workers = len(client.scheduler_info().get("workers", {}))
        k = choose_voxels(a.voxels, mesh_triangles(inp.mesh_path), inp.texture_width * inp.texture_height, n_workers)
        t_geo = time.perf_counter()
        prepared = [prepare_photo(inp, ph, s) for ph in inp.photos]
        geo_s = time.perf_counter() - t_geo
        geo_rss = peak_rss_bytes()
        print(f"geometry pass {geo_s:.0f} s, peak RSS {geo_rss / 2**30:.2f} GiB; {k} cells", flush=True)

        def note(ev, info):
            if ev == "iteration":
                print(f"iteration {info['iteration']}: {info['seconds']:.0f} s, residual {info['residual']:.4f}",
                      flush=True)

        plan = None
        t_plan = time.perf_counter()
        if a.plan:
            from solve.voxels import build_voxels, load_plan

            try:
                plan = load_plan(a.plan)
            except Exception:  # noqa: BLE001 - no (or an old) plan there: build it
                plan = build_voxels(inp.mesh_path, inp.texture_size, k, a.plan)
            print(f"plan: {plan.n_cells} cells, {time.perf_counter() - t_plan:.0f} s", flush=True)
        r = solve_voxels(inp, s, voxels=k, workdir=out / "voxels", client=client, prepared=prepared,
                         progress=note, show=False, plan=plan)
    wall = time.perf_counter() - t0
    write_exr(out / "albedo.exr", r.albedo)
    stop.set()
    th.join()
    doc = {"scene": str(a.scene), "texture": list(inp.texture_size), "triangles": mesh_triangles(inp.mesh_path),
           "photos": [[p.camera.width, p.camera.height] for p in inp.photos], "engine": (
               f"scheduler {a.scheduler}" if a.scheduler else f"LocalCluster {a.workers}"),
           "settings": s.to_dict(), "iterations": r.history, "timings": r.timings, "wall_s": wall,
           "geometry_s": geo_s, "geometry_peak_rss_bytes": geo_rss,
           "memory": dict(r.memory, driver_peak_rss_bytes=peak_rss_bytes(),
                          sampled_peak_bytes=samples["sum"],
                          sampled_per_pid=samples["per_pid"])}
    (out / "solve.json").write_text(json.dumps(to_jsonable(doc), indent=1))
    m = doc["memory"]
    print(f"wall {wall:.0f} s; driver peak {m['driver_peak_rss_bytes'] / 2**30:.2f} GiB; workers "
          + ", ".join(f"{v / 2**30:.2f}" for v in m["workers_peak_rss_bytes"].values())
          + f" GiB; sampled sum {samples['sum'] / 2**30:.2f} GiB; estimate "
          + ", ".join(f"{k} {v / 2**30:.2f}" for k, v in m["estimate"].items()) + " GiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
