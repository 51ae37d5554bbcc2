"""The voxel solve: every cell's render is an independent task per iteration, run on Dask.

:mod:`solve.voxels` splits the mesh into K cells that own whole UV charts, each with its own
texture page. An iteration of the voxel solve is K tasks, one per cell (:func:`run_cell`); each

1. builds (once per worker process, then cached within a byte budget) one Mitsuba scene per
   lighting: the cell's own triangles at full resolution with its texture page, plus the
   decimated proxies of the other K − 1 cells carrying the current albedo baked to their
   coarse textures (a proxy that could not be decimated is that cell's own mesh and page);
2. renders the cell's footprint in every photo that sees it — the pixels whose coverage
   touches one of its texels — as square render blocks of one size (:func:`render_blocks`;
   a footprint is more often a band across a photo than a box, and blocks of one size are
   one compiled kernel: each block is a window camera, its place in the principal point,
   not a film crop that Mitsuba compiles anew), with the monolithic solve's spp schedule and
   a sampler seed per iteration, photo and block;
3. returns the renders of the pixels it owns (those whose coverage is mostly its texels).

The driver (:func:`solve_voxels`) assembles every photo's render from its pixels' owners and
runs the monolithic solve's update on it (:func:`solve.iterate._ls_update`: one sparse least
squares over every seen texel — small, it is bounded by the photos' footprints, not by the
atlas), then the push-pull fill, the stopping rule, averaging and the final render, as
:func:`solve.iterate.solve_albedo` does. The update was per cell at first (each cell's
texels with the other cells' held fixed, a block-Jacobi step): on the small temple that was
+4 % per cell against the monolithic solve on the very same samples; one system is exactly
the monolithic update (tests/test_voxel_parity.py).

Memory (issue 19: a 16k × 16k atlas): the driver keeps the atlas as float32 and never sends
it; a task reads only its own page (≈ the atlas / K), the pages of undecimated proxies and the
proxies' bakes. :func:`estimate_voxel_memory` is the model of the driver and a worker.

Data paths: the geometry pass runs in the driver (:func:`solve.iterate.prepare_photo`); the
per-cell footprints, photo values and render blocks are written once to ``cell_XXX_data.npz``
in the voxel work folder beside the cell meshes, pages and proxies, and each iteration's task
inputs (pages, proxy bakes) to ``it_NNN/`` there (:func:`write_inputs`) — a **shared path** on
a cluster: every worker reads the same folder. Tasks are submitted with ``retries=``; a task
whose worker dies is rescheduled by Dask on another worker, and since a task is a pure
function of (cell, iteration, the iteration's files) — its sampler seeds included — the
albedo is the same.

Public objects
--------------
- :func:`solve_voxels` → :class:`solve.iterate.SolveResult`
- :func:`prepare_cells`, :func:`write_inputs`, :func:`run_cell`, :func:`render_blocks`
- :func:`choose_voxels`, :func:`estimate_voxel_memory`, :func:`compact_texels`, :func:`memory_now`
"""

from __future__ import annotations

import os
import time
from collections import OrderedDict, deque
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from solve import scene as msc
from solve.io import SolveInput
from solve.raycast import tile_camera
from solve.iterate import (MAX_SEED, SolveResult, SolveSettings, _diffuse, _ls_update, _residual, peak_rss_bytes,
                           photo_maps, rss_bytes, solve_timings, stop_rule, windowed_renders)
from solve.weights import render_valid
from solve.voxels import (VoxelPlan, auto_voxel_count, bake_proxy, build_voxels, cell_page, load_plan, mesh_triangles,
                          proxy_atlas)

TASK_RETRIES = 3
#: Mitsuba scenes a worker keeps between iterations (building one costs a JIT compile; each
#: holds its cell's mesh, the proxies and a full-size albedo bitmap); the driver sends a cell to
#: the same worker every iteration, so a worker needs about K / workers of them
SCENE_CACHE = int(os.environ.get("UNLIGHT_VOXEL_SCENE_CACHE", "32"))
#: … and at most about this many bytes of them (pages and triangles; the newest is always kept)
SCENE_CACHE_BYTES = int(float(os.environ.get("UNLIGHT_VOXEL_SCENE_CACHE_BYTES", str(1.5 * 2**30))))
#: the voxel solve's memory model (:func:`estimate_voxel_memory`), bytes per unit. The driver
#: keeps no atlas-sized array in its own memory: the albedo (float32) and the confidence are
#: memory-mapped files (file-backed pages the kernel writes back and drops under pressure,
#: :data:`MAPPED_PER_TEXEL`), the texel owners the plan's memory-mapped ``texel_cell.npy``, and
#: the update lives on the *seen* texels (compact ids, :func:`compact_texels`): ρ and its
#: update, the confidence, the atlas ids, the averaged iterates, the least squares' sparse
#: normal equations (three channels) and the CG's float64 vectors — the 10 M / 16k² run:
#: +1.0 GiB of anonymous memory during the update for 2.2 M seen texels (≈ 490 B each)
DRIVER_PER_SEEN_TEXEL = 560
#: seen texels per footprint sub-ray when the atlas is finer than the photos (the 10 M / 16k²
#: run: 2.2 M seen texels for 2.9 M sub-rays); never more than the atlas
SEEN_PER_SUBRAY = 1
#: the banded push-pull fill (:func:`solve.fill.push_pull_fill_banded`): per texel of a band of
#: the atlas (the band, its level-1 sums in float64 and their temporaries), plus the levels it
#: fills in memory (≤ ``SMALL_LEVEL`` texels, ≈ 200 B each: :func:`solve.fill._fill`'s pyramid)
FILL_PER_BAND_TEXEL = 64
FILL_SMALL_PER_TEXEL = 200
#: the plan (:func:`solve.voxels.build_voxels`, when the solve builds it): per triangle (the mesh
#: arrays, charts, four uv reads per face and their sort in ``_read_owners``, the cells' meshes)
#: and per atlas texel (the int32 owners, a band's raster and distance transform); the 10 M /
#: 16k² plan measured 9.2 GB (VmHWM, with the geometry pass's 2.2 GB before it)
PLAN_PER_TRIANGLE = 600
PLAN_PER_TEXEL = 4
PLAN_PER_BAND_TEXEL = 100
#: file-backed, memory-mapped per atlas texel: the albedo (12), the confidence (4), the owners (4)
MAPPED_PER_TEXEL = 20
#: a worker per texel of its cell's page: the page as loaded, its Dr.Jit tensor, Mitsuba's
#: bitmap and the transient of the next iteration's page
WORKER_PER_PAGE_TEXEL = 48
#: pages hold their charts' bounding rectangles: about this many texels per owned texel
PAGE_OVERHEAD = 2.0
#: a cell's render windows in a photo (:func:`render_blocks`): 0 = the bounding box of its
#: pixels grown to a multiple of BUCKET pixels (few sizes: few kernels); N > 0 = N × N blocks
BLOCK = int(os.environ.get("UNLIGHT_VOXEL_BLOCK", "0"))
BUCKET = 64
_SCENES: OrderedDict = OrderedDict()


def render_blocks(pix: np.ndarray, width: int, height: int, block: int | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The render windows of a cell in one photo: (windows (n, 4) x0 y0 w h, the window of each
    of its pixels ``pix`` (flat indices)).

    ``block`` 0 (the default, :data:`BLOCK`): one window, the bounding box of the pixels grown
    to the next multiple of :data:`BUCKET` pixels a side (and moved inside the photo), so that
    the windows of all cells and photos fall into few sizes — a window is a camera with its
    principal point moved, and windows of one size share one compiled kernel, where a film
    crop is a literal that Mitsuba compiles anew. ``block`` > 0: the ``block`` × ``block``
    squares of a grid over the photo that hold one of the pixels, all of one size (for
    footprints that are compact on screen; on the temple the cells' pixels interleave across
    the whole photo and the squares render more than the box, see docs/performance.md).
    """
    b = BLOCK if block is None else int(block)
    rows, cols = pix // width, pix % width
    if b <= 0:
        x0, x1, y0, y1 = int(cols.min()), int(cols.max()) + 1, int(rows.min()), int(rows.max()) + 1
        w = min(width, -(-(x1 - x0) // BUCKET) * BUCKET)
        h = min(height, -(-(y1 - y0) // BUCKET) * BUCKET)
        x0, y0 = max(0, min(x0, width - w)), max(0, min(y0, height - h))
        return np.array([[x0, y0, w, h]], dtype=np.int64), np.zeros(len(pix), np.int64)
    bw, bh = min(b, width), min(b, height)
    nbx = -(-width // b)
    key = (rows // b) * nbx + cols // b
    blocks, which = np.unique(key, return_inverse=True)
    x0 = np.minimum((blocks % nbx) * b, width - bw)
    y0 = np.minimum((blocks // nbx) * b, height - bh)
    win = np.stack([x0, y0, np.full_like(x0, bw), np.full_like(x0, bh)], axis=1).astype(np.int64)
    return win, which.astype(np.int64)


def estimate_voxel_memory(inp: SolveInput, cells: int, workers: int, *, rays_per_axis: int, spp: int,
                          tile: int | None, plan: bool = True) -> dict:
    """The voxel solve's memory before it starts: ``{"driver", "worker", "total", "mapped"}``
    (:class:`solve.memory.MemoryEstimate` each; total: all processes on this machine at their
    peak — the driver's iterations with ``workers`` busy workers, or its plan with them idle —,
    ``workers`` = 0 with ``--scheduler`` elsewhere; ``mapped``: the driver's memory-mapped
    files, file-backed and not in the total).

    The driver's peak is the largest of its phases, beside the photos' state (``pixels``): the
    geometry pass (the whole mesh in Mitsuba, one tile's rays), the plan when it builds one
    (``plan``: triangles and atlas texels, :data:`PLAN_PER_TRIANGLE`), and the iterations (the
    seen texels' state and the banded fill; the atlas itself is on disk). A worker holds one
    cell's scene — its triangles, the other cells' proxies, its texture page (≈
    :data:`PAGE_OVERHEAD` × the atlas / cells texels) —, what its scene cache keeps beyond it,
    and its share of the photos' pixels.
    """
    from solve.fill import SMALL_LEVEL
    from solve.memory import BASE, PER_LANE, PER_PIXEL, PER_RAY, PER_TRIANGLE, MemoryEstimate, tile_pixels
    from solve.voxels import BAND_ROWS, PROXY_RATIO, mesh_triangles

    tw, th = inp.texture_size
    n_tex = int(tw) * int(th)
    tris = mesh_triangles(inp.mesh_path)
    k = max(1, int(cells))
    s2 = int(rays_per_axis) ** 2
    pixels = [int(p.camera.width) * int(p.camera.height) for p in inp.photos]
    tiles = [tile_pixels(p.camera.width, p.camera.height, tile) for p in inp.photos]
    band = min(BAND_ROWS, int(th)) * int(tw)
    phases = {
        "geometry pass": {"mesh": PER_TRIANGLE * tris, "rays": PER_RAY * max(tiles, default=0) * s2},
        "plan": {"plan": PLAN_PER_TRIANGLE * tris + PLAN_PER_TEXEL * n_tex + PLAN_PER_BAND_TEXEL * band}
        if plan else {},
        "iterations": {"seen texels": DRIVER_PER_SEEN_TEXEL * min(n_tex, SEEN_PER_SUBRAY * s2 * sum(pixels)),
                       "fill": FILL_PER_BAND_TEXEL * band + FILL_SMALL_PER_TEXEL * min(n_tex // 4, SMALL_LEVEL)},
    }
    fixed = {"base": BASE, "pixels": PER_PIXEL * sum(pixels)}
    driver = dict(fixed, **max(phases.values(), key=lambda t: sum(t.values())))
    # proxies: PROXY_RATIO of the triangles, up to 4× that where the tolerance asks for more
    cell_tris = tris / k + 4 * PROXY_RATIO * tris * (k - 1) / k
    page = int(WORKER_PER_PAGE_TEXEL * PAGE_OVERHEAD * n_tex / k)
    one_scene = int(PER_TRIANGLE * cell_tris) + page
    worker = {"base": BASE, "mesh": int(PER_TRIANGLE * cell_tris), "texture": page,
              "scene_cache": max(0, SCENE_CACHE_BYTES - one_scene),  # the cached scenes beyond the current one
              "pixels": PER_PIXEL * sum(pixels) // k * 2, "render": PER_LANE * max(pixels, default=0) * int(spp)}
    d = MemoryEstimate(sum(driver.values()), driver)
    w = MemoryEstimate(sum(worker.values()), worker)
    # all processes: the iterations (the workers busy) or the plan (the workers idle), the larger
    busy = dict(fixed, **max((phases["iterations"], phases["geometry pass"]), key=lambda t: sum(t.values())),
                workers=int(workers) * w.total)
    idle = dict(fixed, **phases["plan"], workers=int(workers) * BASE)
    terms = max((busy, idle), key=lambda t: sum(t.values()))
    mapped = {"albedo and confidence": 16 * n_tex, "texel owners": (MAPPED_PER_TEXEL - 16) * n_tex}
    return {"driver": d, "worker": w, "total": MemoryEstimate(sum(terms.values()), terms),
            "mapped": MemoryEstimate(sum(mapped.values()), mapped)}


def choose_voxels(requested: int | None, n_triangles: int, n_texels: int, n_workers: int | None = None) -> int:
    """The number of cells: ``requested`` if given, else :func:`solve.voxels.auto_voxel_count`
    (1 = the monolithic solve for meshes up to 1 M triangles and a 4096² atlas); when workers
    were asked for explicitly and the size rule says 1, two cells per worker."""
    if requested is not None:
        return int(requested)
    k = auto_voxel_count(n_triangles, n_texels)
    if k == 1 and n_workers is not None and n_workers > 1:
        k = 2 * n_workers
    return k


# --------------------------------------------------------------------------- driver side

def prepare_cells(inp: SolveInput, prepared: list, plan: VoxelPlan, settings: SolveSettings) -> dict:
    """Write each cell's render data (``cell_XXX_data.npz``) and return the pixel owners.

    A pixel is *owned* — rendered — by the cell with the largest share of its coverage (the
    cell whose triangles it mostly sees); a cell's data per photo are its owned pixels and
    their render blocks (:func:`render_blocks`). Returns ``{"owner": [per photo (P,) int
    (−1: no coverage)], "cells": [photo indices per cell]}``.
    """
    import io

    from rigs.atomic import atomic_write_bytes

    K = plan.n_cells
    tcell = plan.texel_cell
    per_cell: list[dict[str, np.ndarray]] = [{} for _ in range(K)]
    owners = []
    cells_photos: list[list[int]] = [[] for _ in range(K)]
    for k, pp in enumerate(prepared):
        cam = pp.photo.camera
        H, W = cam.height, cam.width
        cov = pp.coverage
        key = cov.pixel * K + np.asarray(tcell[cov.texel])
        uk, inv = np.unique(key, return_inverse=True)
        share = np.bincount(inv, weights=cov.weight)
        upix, ucell = uk // K, uk % K
        order = np.lexsort((-share, upix))
        first = np.ones(len(order), dtype=bool)
        first[1:] = upix[order][1:] != upix[order][:-1]
        owner = np.full(H * W, -1, dtype=np.int64)
        owner[upix[order][first]] = ucell[order][first]
        owners.append(owner)
        for c in np.unique(owner[owner >= 0]):
            pix = np.flatnonzero(owner == c)
            d = per_cell[c]
            d[f"k{k}_pix"] = pix
            d[f"k{k}_windows"], d[f"k{k}_win"] = render_blocks(pix, W, H)
            cells_photos[c].append(k)
    for c in range(K):
        d = per_cell[c]
        d["photos"] = np.array(cells_photos[c], dtype=np.int64)
        buf = io.BytesIO()
        np.savez(buf, **d)
        atomic_write_bytes(plan.workdir / f"cell_{c:03d}_data.npz", buf.getvalue())
    return {"owner": owners, "cells": cells_photos}


# --------------------------------------------------------------------------- worker side

def _cell_scenes(job: dict) -> dict:
    """The cell's Mitsuba scenes (one per lighting group), cached per worker process."""
    key = (job["workdir"], job["cell"], job["plan_id"])
    if key in _SCENES:
        _SCENES.move_to_end(key)
        return _SCENES[key]
    from solve.io import load_scene_json

    mi = msc._mi()
    plan = load_plan(job["workdir"])
    c = job["cell"]
    inp = load_scene_json(job["scene"], load_images=False)
    with np.load(plan.workdir / f"cell_{c:03d}_data.npz") as z:
        photos = [int(k) for k in z["photos"]]
        windows = {k: z[f"k{k}_windows"] for k in photos}
    def grey(j: int) -> np.ndarray:  # a placeholder of cell j's page size (the albedo comes per iteration)
        wp, hp = (int(v) for v in plan.pages[j])
        return np.full((hp, wp, 3), 0.5, dtype=np.float32)

    groups: dict[tuple, list[int]] = {}
    for k in photos:
        groups.setdefault(inp.photos[k].lighting.key, []).append(k)
    # room for the new scenes first: evicting after building them would hold both at the peak
    need = _scene_bytes(plan, c) * len(groups)
    if _SCENES and (len(_SCENES) >= SCENE_CACHE or sum(e["bytes"] for e in _SCENES.values()) + need
                    > SCENE_CACHE_BYTES):
        while _SCENES and (len(_SCENES) >= SCENE_CACHE
                           or sum(e["bytes"] for e in _SCENES.values()) + need > SCENE_CACHE_BYTES):
            _SCENES.popitem(last=False)
        _release_jit_memory()
    proxies = [j for j in range(plan.n_cells) if j != c]
    # a proxy that could not be decimated within its tolerance is the cell's own mesh: then it
    # carries the full-resolution albedo too (a coarse copy of the same triangles gains nothing)
    exact = {j for j in proxies if plan.cell_proxy_faces[j] >= plan.cell_faces[j]}
    entry: dict[str, Any] = {"scenes": [], "where": {}, "proxies": proxies, "exact": exact, "sensors": {}}
    filt = job["filter_type"]
    for g, ks in enumerate(groups.values()):
        light = inp.photos[ks[0]].lighting
        shapes = {"building": msc.mesh_dict(plan.cell_mesh(c), albedo=grey(c), filter_type=filt)}
        for j in proxies:
            if j in entry["exact"]:  # not decimated: the cell itself, with the albedo at full resolution
                shapes[f"proxy_{j:03d}"] = msc.mesh_dict(plan.cell_mesh(j), albedo=grey(j), filter_type=filt)
                continue
            pw, ph = proxy_atlas(int(plan.cell_proxy_faces[j]))
            shapes[f"proxy_{j:03d}"] = msc.mesh_dict(plan.proxy_mesh(j), albedo=np.full((ph, pw, 3), 0.5, np.float32),
                                                      filter_type="nearest")
        d = msc.scene_dict(shapes=shapes, cameras=[inp.photos[ks[0]].camera], env=light.env_path,
                           sun=light.sun, max_depth=job["max_depth"], spp=job["spp"], seed=0)
        for k in ks:  # one sensor per render block, all of one size (one kernel)
            entry["where"][k] = g
            for i, win in enumerate(windows[k]):
                entry["sensors"][(k, i)] = mi.load_dict(msc.sensor_dict(tile_camera(inp.photos[k].camera, win),
                                                                        spp=job.get("sensor_spp", job["spp"]),
                                                                        seed=0))
        sc = msc.load_scene(d)
        entry["scenes"].append((sc, mi.traverse(sc)))
    entry["mi"] = mi
    entry["bytes"] = need
    _SCENES[key] = entry
    return entry


def _scene_bytes(plan: VoxelPlan, c: int) -> int:
    """The bytes of one of cell ``c``'s cached scenes (one per lighting group): its page and the
    undecimated proxies' pages, its triangles and the proxies'."""
    proxies = [j for j in range(plan.n_cells) if j != c]
    exact = [j for j in proxies if plan.cell_proxy_faces[j] >= plan.cell_faces[j]]
    pix = sum(int(plan.pages[j][0]) * int(plan.pages[j][1]) for j in [c, *exact])
    tris = int(plan.cell_faces[c]) + sum(int(plan.cell_proxy_faces[j]) for j in proxies)
    return WORKER_PER_PAGE_TEXEL * pix + 200 * tris


def _release_jit_memory() -> None:
    """Hand Dr.Jit's cached allocations of evicted scenes back to the system."""
    import gc

    gc.collect()
    try:
        import drjit as dr

        dr.flush_malloc_cache()
    except Exception:  # noqa: BLE001 - an older Dr.Jit without it: the cache is reused instead
        pass


def _set_albedo(entry: dict, inputs: Path, c: int) -> None:
    """The iteration's albedo into the cell's scenes: its own page, the pages of the proxies that
    are the other cells' own meshes, the others' coarse bakes (all from the iteration's folder)."""
    mi = entry["mi"]
    t = mi.TensorXf(np.load(inputs / f"page_{c:03d}.npy"))
    proxy_tex = {j: mi.TensorXf(np.load(inputs / f"page_{j:03d}.npy")) for j in entry["exact"]}
    with np.load(inputs / "proxies.npz") as z:
        for j in entry["proxies"]:
            if j not in entry["exact"]:
                proxy_tex[j] = mi.TensorXf(z[f"p{j:03d}"])
    for _, p in entry["scenes"]:
        p["building.bsdf.reflectance.data"] = t
        for j, pt in proxy_tex.items():
            p[f"proxy_{j:03d}.bsdf.reflectance.data"] = pt
        p.update()


def write_inputs(rho: np.ndarray, plan: VoxelPlan, cells: list[int], folder: Path) -> None:
    """One iteration's task inputs in ``folder`` (on the shared work path): every cell's texture
    page (``page_XXX.npy``) and every proxy's coarse bake (``proxies.npz``). ``rho`` (texels, 3)
    is the atlas albedo (an array or a memory map). A page is copied from the atlas straight
    into its memory-mapped file (renamed into place when complete): no page-sized copy in memory."""
    import io

    from rigs.atomic import atomic_write_bytes

    folder.mkdir(parents=True, exist_ok=True)
    tw, th = plan.texture
    atlas = rho.reshape(th, tw, 3)
    exact = [j for j in range(plan.n_cells) if plan.cell_proxy_faces[j] >= plan.cell_faces[j]]
    for c in sorted(set(cells) | set(exact)):
        wp, hp = (int(v) for v in plan.pages[c])
        tmp = folder / f".page_{c:03d}.{os.getpid()}.part"
        try:
            page = np.lib.format.open_memmap(tmp, "w+", np.float32, (hp, wp, 3))
            cell_page(atlas, plan.page_rects(c), (wp, hp), out=page)
            page.flush()
            del page
            os.replace(tmp, folder / f"page_{c:03d}.npy")
        finally:
            tmp.unlink(missing_ok=True)
    bakes = {}
    for j in range(plan.n_cells):
        if j not in exact:
            g = np.load(plan.proxy_bake(j))
            bakes[f"p{j:03d}"] = bake_proxy(rho, g, proxy_atlas(len(g)))
    buf = io.BytesIO()
    np.savez(buf, **bakes)
    atomic_write_bytes(folder / "proxies.npz", buf.getvalue())


def run_cell(job: dict) -> dict:
    """One cell's task of one iteration (module docstring): render the pixels it owns.

    ``job``: workdir, scene, cell, iteration, inputs (the iteration's folder of
    :func:`write_inputs`), spp, sensor_spp, seeds (per photo), max_depth, filter_type,
    variant, widths (per photo), plan_id, passes. The task reads only its cell's page (and
    the undecimated proxies' pages), never the atlas. Returns ``renders`` {photo: (pixels,
    (n, 3) float32 render)}, the render time and pixels, the worker process's id and peak RSS.
    """
    from solve.iterate import peak_rss_bytes
    from solve.variant import use_variant

    use_variant(job["variant"])
    t0 = time.perf_counter()
    entry = _cell_scenes(job)
    c = job["cell"]
    _set_albedo(entry, Path(job["inputs"]), c)
    out: dict[str, Any] = {"cell": c, "renders": {}, "render_pixels": 0}
    with np.load(Path(job["workdir"]) / f"cell_{c:03d}_data.npz") as data:
        for k in (int(v) for v in data["photos"]):
            p = f"k{k}_"
            W = job["widths"][k]
            pix, wins, which = data[p + "pix"], data[p + "windows"], data[p + "win"]
            R = np.zeros((len(pix), 3), np.float32)
            for i, (x0, y0, w, h) in enumerate(wins):
                # an independent seed per block (the same seed would repeat one noise pattern);
                # one block of the whole photo renders the monolithic solve's samples
                img = msc.render(entry["scenes"][entry["where"][k]][0], sensor=entry["sensors"][(k, i)],
                                 spp=job["spp"], seed=job["seeds"][k] + MAX_SEED * i, passes=int(job.get("passes", 1)))
                sel = np.flatnonzero(which == i)
                R[sel] = img[pix[sel] // W - y0, pix[sel] % W - x0]
                out["render_pixels"] += int(w) * int(h)
            out["renders"][k] = (pix, R)
    out["render_s"] = time.perf_counter() - t0
    out["pid"] = os.getpid()
    out["peak_rss_bytes"] = peak_rss_bytes()
    out["seconds"] = time.perf_counter() - t0
    return out


# --------------------------------------------------------------------------- the iteration

class _InProcess:
    """Runs the cell tasks here, one after the other (``client=None``: tests, one core)."""

    def run(self, jobs: list[dict], description: str, show: bool):
        for j in jobs:
            yield run_cell(j)


class _OnDask:
    def __init__(self, client):
        self.client = client

    def run(self, jobs: list[dict], description: str, show: bool):
        from calibrate.cluster import as_completed

        # a cell prefers the same worker every iteration (its Mitsuba scene stays cached there);
        # any other worker may take it (a dead or busy one). A task's inputs are files on the
        # shared work path, so a retried task reads the same ones.
        names = sorted(self.client.scheduler_info().get("workers", {}))
        futs = []
        for j in jobs:
            pref = [names[j["cell"] % len(names)]] if names else None
            futs.append(self.client.submit(run_cell, j, retries=TASK_RETRIES, pure=False,
                                           workers=pref, allow_other_workers=True,
                                           key=f"unlight-cell-{j['iteration']}-{j['cell']}-{os.urandom(4).hex()}"))
        for _, res in as_completed(futs, description, show=show):
            yield res


def solve_voxels(inp: SolveInput, settings: SolveSettings | None = None, *, voxels: int,
                 workdir: str | os.PathLike, client=None, progress: Callable[[str, dict], None] | None = None,
                 prepared: list | None = None, show: bool = True, plan: VoxelPlan | None = None) -> SolveResult:
    """The voxel solve of ``inp`` in ``voxels`` cells (module docstring).

    Parameters
    ----------
    inp : SolveInput (images loaded)
    settings : SolveSettings (estimator "ls")
    voxels : number of cells (≥ 1; fewer come out when the mesh has fewer charts)
    workdir : folder for the cells' meshes, proxies and data (shared by every worker)
    client : distributed.Client, or None to run the cells here one after the other
    progress : callable(event, info): "prepare" (photo), "cell" (iteration, cell, n), "iteration"
    prepared : geometry passes from an earlier call
    show : progress bars of cells done (stderr)
    plan : a plan of this mesh and texture built earlier (:func:`solve.voxels.build_voxels`; its
        folder is then the work folder), else one of ``voxels`` cells is built in ``workdir``
    """
    import shutil

    from solve.fill import push_pull_fill_banded
    from solve.iterate import prepare_photo
    from solve.variant import use_variant, variant_info

    s = settings or SolveSettings()
    if s.estimator != "ls":
        raise msc.SceneError(f"voxel solve: estimator {s.estimator!r} is not supported (only 'ls')")
    note = progress or (lambda ev, info: None)
    variant = use_variant()
    t_all = time.perf_counter()
    steps: list[dict] = []

    def step(name: str) -> None:  # the driver's memory after each step (solve.json "memory.steps")
        steps.append(dict(memory_now(), step=name, t=round(time.perf_counter() - t_all, 1)))
        note("memory", steps[-1])

    tw, th = inp.texture_size
    n_tex = tw * th
    if any(ph.image is None for ph in inp.photos):
        raise msc.SceneError(f"{inp.path}: photos were not loaded (load_scene_json(load_images=True))")
    if prepared is None:
        prepared = []
        for ph in inp.photos:
            note("prepare", {"photo": ph.index, "n": len(inp.photos)})
            prepared.append(prepare_photo(inp, ph, s))
    step("geometry pass")
    t_b = time.perf_counter()
    built = plan is None
    if plan is None:
        plan = build_voxels(inp.mesh_path, (tw, th), voxels, workdir)  # serial: see docs/performance.md
        plan = load_plan(plan.workdir)  # the texel owners memory-mapped, not in memory
    elif tuple(plan.texture) != (tw, th) or len(plan.face_cell) != mesh_triangles(inp.mesh_path):
        raise msc.SceneError(f"{plan.workdir}: the voxel plan is of another mesh or texture size")
    step("plan")
    info = prepare_cells(inp, prepared, plan, s)
    pairs = None
    if s.ls_smoothing > 0:
        from solve.iterate import _surface_pairs

        pairs = _surface_pairs(prepared, tw, th)
    # only the seen texels' state in memory: the photos' footprints on compact texel ids
    seen, prepared, pairs = compact_texels(prepared, pairs)
    conf_c = np.zeros(len(seen))
    for pp in prepared:
        conf_c += pp.footprint.texel_weight()
    conf_c = conf_c.astype(np.float32)
    if not (conf_c > 0).any():
        raise msc.SceneError(f"{inp.path}: no photo sees the mesh (check the cameras and masks)")
    build_s = time.perf_counter() - t_b
    step("cells' data")
    plan_id = os.urandom(8).hex()  # a worker's cached scenes are of this plan only
    engine = _InProcess() if client is None else _OnDask(client)
    n = len(prepared)
    widths = [pp.photo.camera.width for pp in prepared]
    cells = [c for c in range(plan.n_cells) if info["cells"][c]]
    # the atlas albedo (float32; a 16k² atlas: 3.2 GB) and the confidence memory-mapped in a
    # scratch folder under the work folder, unlinked at the end (the returned maps stay valid)
    scratch = Path(workdir) / f"scratch-{os.getpid()}-{os.urandom(3).hex()}"
    scratch.mkdir(parents=True, exist_ok=True)
    rho = np.lib.format.open_memmap(scratch / "albedo.npy", "w+", np.float32, (n_tex, 3))
    for a in range(0, n_tex, 1 << 24):
        rho[a:a + (1 << 24)] = s.init_albedo
    rho_c = np.asarray(rho[seen])  # the seen texels' albedo, what the update works on

    def jobs(it: int, final: bool) -> list[dict]:
        spp = s.spp if final or it >= s.warmup_iterations else max(4, s.spp // 4)
        seeds = [(s.seed * 977 + it * n + k) % MAX_SEED for k in range(n)]
        folder = plan.workdir / f"it_{it:03d}"
        write_inputs(rho, plan, cells, folder)
        step(f"inputs {it}")
        return [{"workdir": str(plan.workdir), "scene": str(inp.path), "cell": c, "iteration": it,
                 "inputs": str(folder), "spp": spp, "sensor_spp": s.spp, "seeds": seeds, "max_depth": s.max_depth,
                 "filter_type": s.filter_type, "variant": variant, "final": final, "widths": widths,
                 "plan_id": plan_id, "passes": s.passes} for c in cells]

    def fill(known_ids: np.ndarray) -> None:
        """The push-pull fill of the atlas file from the texels ``known_ids`` (sorted), in bands."""
        rows = known_ids // tw

        def known(r0: int, r1: int) -> np.ndarray:
            a, b = np.searchsorted(rows, [r0, r1])
            m = np.zeros((r1 - r0) * tw, dtype=bool)
            m[known_ids[a:b] - r0 * tw] = True
            return m.reshape(r1 - r0, tw)

        push_pull_fill_banded(rho.reshape(th, tw, 3), known, scratch=scratch)

    seen_pos = np.flatnonzero(conf_c > 0)  # positions (in ``seen``) of the texels with confidence
    history: list[dict] = []
    iterates: deque[np.ndarray] = deque(maxlen=max(1, s.average_last))
    workers_rss: dict[int, int] = {}
    stop_reason, converged = "max_iterations", False

    def mean_res(res: list[float]) -> float:
        return float(np.nanmean(res)) if np.any(np.isfinite(res)) else float("nan")

    def assemble(results: list[dict]) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Every photo's render from its pixels' owner cells, and its render validity."""
        rs = [np.zeros((len(pp.values), 3), np.float32) for pp in prepared]
        for r in results:
            for k, (pix, R) in r["renders"].items():
                rs[k][pix] = R
        return rs, [render_valid(R, pp.pixel_seen, s.weights.noise_floor) for R, pp in zip(rs, prepared)]

    # the monolithic update's model: the sun split (diffuse scenes) and the irradiance window
    split = s.sun_split and _diffuse(inp)
    irr_hist: list[deque] = [deque(maxlen=max(1, s.irradiance_window)) for _ in prepared]
    try:
        for it in range(s.iterations):
            t_it = time.perf_counter()
            results = []
            for r in engine.run(jobs(it, False), f"iteration {it + 1}: cells", show):
                results.append(r)
                note("cell", {"iteration": it, "cell": r["cell"], "done": len(results), "n": len(cells)})
                workers_rss[r["pid"]] = max(workers_rss.get(r["pid"], 0), r["peak_rss_bytes"])
            _drop_inputs(plan, it)
            step(f"renders {it}")
            t1 = time.perf_counter()
            # the monolithic solve's update on the assembled renders: the cells rendered them
            # (their own triangles at full resolution, the rest as proxies), the least squares
            # is one system over every seen texel, as in solve.iterate, here on compact ids
            renders, r_oks = assemble(results)
            res = [_residual(pp, R, ok) for pp, R, ok in zip(prepared, renders, r_oks)]
            spp_it = s.spp if it >= s.warmup_iterations else max(4, s.spp // 4)
            renders = windowed_renders(prepared, rho_c, renders, irr_hist, spp_it, split)
            new, upd = _ls_update(rho_c, prepared, renders, r_oks, s.ls_damping, s.ls_smoothing, pairs, conf_c,
                                  s.ls_low_evidence, split)
            del renders, r_oks
            change = float(np.sum(np.abs(new[upd] - rho_c[upd])) / max(float(np.sum(rho_c[upd])), 1e-30))
            step(f"update {it}")
            # into the atlas file, then the fill of every texel not updated (seen ones included,
            # as the monolithic solve does), and the seen texels read back
            upd_ids = seen[upd]
            rho[upd_ids] = new[upd]
            del new
            fill(upd_ids)
            rho_c = np.asarray(rho[seen])
            n_upd = int(upd.sum())
            del upd, upd_ids
            step(f"fill {it}")
            iterates.append(rho_c[seen_pos])
            residual = mean_res(res)
            spp = s.spp if it >= s.warmup_iterations else max(4, s.spp // 4)
            rec = {"iteration": it, "residual": residual, "residual_per_photo": res, "change": change, "spp": spp,
                   "updated_texels": n_upd, "render_s": [r["render_s"] for r in results],
                   "cell_s": [r["seconds"] for r in results], "update_s": time.perf_counter() - t1,
                   "render_pixels": int(sum(r.get("render_pixels", 0) for r in results)),
                   "seconds": time.perf_counter() - t_it, "peak_rss_bytes": peak_rss_bytes()}
            history.append(rec)
            note("iteration", rec)
            last = results
            why = stop_rule(s, it, change, residual, history)
            if why is not None:
                stop_reason, converged = why, True
                break
        averaged = 1
        if stop_reason == "residual stopped improving" and s.average_last > 1:
            averaged = min(s.average_last, len(iterates))
            rho[seen[seen_pos]] = np.mean(list(iterates)[-averaged:], axis=0)
            if averaged > 1:  # the unseen texels: a fill of the averaged seen ones
                fill(seen[seen_pos])
        iterates.clear()
        if history:
            history[-1]["averaged_iterates"] = averaged
        renders = [np.zeros((pp.photo.camera.height * pp.photo.camera.width, 3), np.float32) for pp in prepared]
        valid = [np.zeros(pp.photo.camera.height * pp.photo.camera.width, dtype=bool) for pp in prepared]
        final_res = None
        if s.final_render:
            t_it = time.perf_counter()
            last = list(engine.run(jobs(len(history), True), "final render: cells", show))
            _drop_inputs(plan, len(history))
            for r in last:
                workers_rss[r["pid"]] = max(workers_rss.get(r["pid"], 0), r["peak_rss_bytes"])
            renders, valid = assemble(last)
            res = [_residual(pp, R, ok) for pp, R, ok in zip(prepared, renders, valid)]
            history.append({"iteration": len(history), "final": True, "residual": mean_res(res),
                            "residual_per_photo": res, "render_s": [r["render_s"] for r in last],
                            "seconds": time.perf_counter() - t_it})
            note("iteration", history[-1])
            final_res = history[-1]["residual"]
            step("final render")
        conf = np.lib.format.open_memmap(scratch / "confidence.npy", "w+", np.float32, (th, tw))
        conf.reshape(-1)[seen] = conf_c
    finally:
        # the scratch files are unlinked: the maps (the returned albedo and confidence) stay
        # valid until released, and nothing is left on disk
        shutil.rmtree(scratch, ignore_errors=True)
    residual_maps, out_renders = photo_maps(prepared, renders, valid)
    timings = solve_timings(prepared, history, t_all, build_s)
    timings["voxels"] = dict(plan.summary(), workers=_n_workers(client), engine="dask" if client else "in-process",
                             workdir=str(plan.workdir))
    albedo = rho.reshape(th, tw, 3)
    memory = {"peak_rss_bytes": peak_rss_bytes(), "rss_bytes": rss_bytes(),
              "workers_peak_rss_bytes": {str(k): v for k, v in sorted(workers_rss.items())},
              "photo_pixels": int(sum(len(pp.values) for pp in prepared)), "seen_texels": int(len(seen)),
              "steps": steps,
              "estimate": {k: v.total for k, v in estimate_voxel_memory(
                  inp, plan.n_cells, _n_workers(client), rays_per_axis=s.rays_per_axis, spp=s.spp,
                  tile=s.tile, plan=built).items()},
              "cells": {"faces": plan.cell_faces.tolist(), "proxy_faces": plan.cell_proxy_faces.tolist(),
                        "page_texels": [int(w) * int(h) for w, h in plan.pages]}}
    return SolveResult(albedo, conf, history, s, residual_maps, out_renders,
                       timings, variant_info(), converged, stop_reason, final_res, [], memory)


def compact_texels(prepared: list, pairs: tuple[np.ndarray, np.ndarray] | None = None
                   ) -> tuple[np.ndarray, list, tuple[np.ndarray, np.ndarray] | None]:
    """The photos' footprints on compact texel ids: (``seen`` — the sorted atlas ids of every
    texel some photo's footprint or coverage touches —, the photos with their footprint,
    coverage and model coverage re-indexed into ``seen``, the smoothness pairs re-indexed, those
    with a texel outside ``seen`` dropped). The update (:func:`solve.iterate._ls_update`) then
    lives on len(seen) texels, not on the atlas."""
    from dataclasses import replace as dc_replace

    def fps(pp) -> list:
        return [f for f in (pp.footprint, pp.coverage, pp.coverage_model) if f is not None]

    seen = np.unique(np.concatenate([f.texel for pp in prepared for f in fps(pp)])) if prepared \
        else np.zeros(0, np.int64)
    n = len(seen)
    out = []
    for pp in prepared:
        done: dict[int, np.ndarray] = {}  # footprint and coverage share their texel arrays

        def re(f):
            if f is None:
                return None
            t = done.get(id(f.texel))
            if t is None:
                t = done[id(f.texel)] = np.searchsorted(seen, f.texel)
            return dc_replace(f, texel=t, n_texels=n)

        out.append(dc_replace(pp, footprint=re(pp.footprint), coverage=re(pp.coverage),
                              coverage_model=re(pp.coverage_model), geometry=None, hits=None))
    if pairs is not None:
        a, b = (np.minimum(np.searchsorted(seen, p), max(n - 1, 0)) for p in pairs)
        ok = (seen[a] == pairs[0]) & (seen[b] == pairs[1]) if n else np.zeros(len(pairs[0]), bool)
        pairs = (a[ok], b[ok])
    return seen, out, pairs


def memory_now() -> dict:
    """This process's memory now, bytes: ``rss``, ``anon`` (its own heap: what counts against the
    machine) and ``file`` (file-backed pages, e.g. of the memory-mapped atlas: the kernel
    reclaims them under pressure), ``hwm`` (peak RSS); from /proc (Linux), else the RSS only."""
    out: dict[str, int] = {}
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                key, _, val = line.partition(":")
                name = {"VmRSS": "rss", "RssAnon": "anon", "RssFile": "file", "VmHWM": "hwm"}.get(key)
                if name:
                    out[name] = int(val.split()[0]) * 1024
    except OSError:
        out["rss"] = int(rss_bytes() or 0)
    return out


def _drop_inputs(plan: VoxelPlan, it: int) -> None:
    """Remove an iteration's task inputs once all its tasks are back."""
    import shutil

    shutil.rmtree(plan.workdir / f"it_{it:03d}", ignore_errors=True)


def _n_workers(client) -> int:
    if client is None:
        return 1
    try:
        return len(client.scheduler_info().get("workers", {}))
    except Exception:  # noqa: BLE001 - informational only: a lost scheduler is reported elsewhere
        return 0


def voxel_settings(settings: SolveSettings, **kw) -> SolveSettings:
    """``settings`` with fields replaced (a helper for the CLI and tests)."""
    return replace(settings, **kw)
