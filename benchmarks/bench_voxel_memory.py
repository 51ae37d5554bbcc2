#!/usr/bin/env python3
"""The voxel solve at the paper's scale: peak memory of the driver and of every Dask worker.

Runs :func:`solve.distributed.solve_voxels` on a scene (the 10 M-triangle temple with a
16k × 16k atlas in docs/performance.md, "The voxel solve") on a LocalCluster of ``--workers``
processes, or on a running cluster (``--scheduler tcp://HOST:8786``, e.g. a ``dask scheduler``
and two ``dask worker`` processes started by hand), and writes ``OUT/solve.json`` (settings,
iterations, timings, ``memory``: the driver's peak RSS, each worker process's peak RSS, the
estimate of :func:`solve.distributed.estimate_voxel_memory`) and ``OUT/albedo.exr``. A
sampling thread also records the largest RSS of the driver plus every process on this machine
that it started or was told to watch (``--watch PIDS``: the hand-started scheduler and workers),
``sampled_peak_bytes``, and their anonymous memory (``sampled_peak_anon_bytes``: without the
file-backed pages of the memory-mapped atlas, which the kernel reclaims under pressure); the
driver's memory after each step is printed and kept in ``memory.steps``.

Usage::

    benchmarks/bench_voxel_memory.py SCENE -o OUT [--workers N | --scheduler ADDR] [--voxels K]
                                     [--iterations 2] [--spp 4] [--plan DIR] [--watch PIDS]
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
            procs = [me] + me.children(recursive=True) + [p for p in out["extra"] if p.is_running()]
            total = total_anon = 0
            for p in procs:
                try:
                    mi = p.memory_info()
                except psutil.Error:
                    continue
                anon = mi.rss - getattr(mi, "shared", 0)  # Linux: RssAnon (shared = file-backed + shmem)
                total += mi.rss
                total_anon += anon
                out["per_pid"][p.pid] = max(out["per_pid"].get(p.pid, 0), mi.rss)
                out["per_pid_anon"][p.pid] = max(out["per_pid_anon"].get(p.pid, 0), anon)
            out["sum"] = max(out["sum"], total)
            out["sum_anon"] = max(out["sum_anon"], total_anon)
            out["now"], out["now_anon"] = total, total_anon
        except psutil.Error:
            pass
        stop.wait(0.5)


def _workers_here(pids: str) -> list:
    """psutil processes of ``--watch`` (pids, and their children: a `dask worker` nanny's worker)."""
    import psutil

    out = []
    for p in (int(v) for v in pids.split(",") if v.strip()):
        try:
            proc = psutil.Process(p)
        except psutil.Error:
            continue
        out += [proc] + proc.children(recursive=True)
    return out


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
    ap.add_argument("--watch", default="", help="comma-separated pids of processes on this machine to sample too "
                    "(the `dask scheduler` and `dask worker` processes started by hand for --scheduler)")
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
    samples: dict = {"sum": 0, "per_pid": {}, "sum_anon": 0, "per_pid_anon": {}, "extra": _workers_here(a.watch),
                     "now": 0, "now_anon": 0}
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
            if ev == "memory":
                print(f"[{time.perf_counter() - t0:7.0f} s] {info['step']}: driver RSS {info.get('rss', 0) / 2**30:.2f}"
                      f" GiB (anon {info.get('anon', 0) / 2**30:.2f}, file {info.get('file', 0) / 2**30:.2f}, peak "
                      f"{info.get('hwm', 0) / 2**30:.2f}); all processes now {samples['now'] / 2**30:.2f} GiB "
                      f"(anon {samples['now_anon'] / 2**30:.2f}), peak {samples['sum'] / 2**30:.2f} "
                      f"(anon {samples['sum_anon'] / 2**30:.2f})", flush=True)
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
                          sampled_peak_bytes=samples["sum"], sampled_per_pid=samples["per_pid"],
                          sampled_peak_anon_bytes=samples["sum_anon"],
                          sampled_per_pid_anon=samples["per_pid_anon"])}
    (out / "solve.json").write_text(json.dumps(to_jsonable(doc), indent=1))
    m = doc["memory"]
    print(f"wall {wall:.0f} s; driver peak {m['driver_peak_rss_bytes'] / 2**30:.2f} GiB; workers "
          + ", ".join(f"{v / 2**30:.2f}" for v in m["workers_peak_rss_bytes"].values())
          + f" GiB; sampled sum {samples['sum'] / 2**30:.2f} GiB; estimate "
          + ", ".join(f"{k} {v / 2**30:.2f}" for k, v in m["estimate"].items()) + " GiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
