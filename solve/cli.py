"""``unlight solve`` and ``unlight relight``.

``unlight solve scene.json -o OUT [--iterations N] [--spp N] [--variant V] [--json]``
recovers the albedo texture (writes OUT/albedo.exr, confidence.exr, solve.json, residual
maps) with a progress bar per iteration and photo.

``unlight relight scene.json --albedo A.exr --env E.exr [--sun S.json] --camera C.json
-o IMG.exr [--spp N]`` renders the recovered building under new light, plus IMG.png.

A bad option value of ``relight`` (no light given, an output that is not ``.exr``, a path
length out of range) is a :class:`rigs.errors.UsageError`: one line, exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from rigs.errors import UsageError


def _positive(v: str) -> int:
    try:
        n = int(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v!r}")
    return n


def register(sub) -> None:
    p = sub.add_parser("solve", help="recover the albedo texture from photos (inverse GI)",
                       description="Iterative inverse global illumination (Debevec et al. 2004): "
                       "render each photo's view with Mitsuba under its lighting, compare, update "
                       "the albedo, repeat.")
    p.add_argument("scene", help="scene.json (mesh, texture size, photos with cameras and lighting)")
    p.add_argument("-o", "--out", required=True, help="output folder")
    p.add_argument("--iterations", type=_positive, default=8, help="maximum iterations (default 8)")
    p.add_argument("--spp", type=_positive, default=64, help="samples per pixel per render (default 64)")
    p.add_argument("--max-depth", type=int, default=16,
                   help="path length (default 16: converged inter-reflection; 2 = direct only)")
    p.add_argument("--rays-per-pixel", type=_positive, default=2, metavar="S",
                   help="S×S sub-pixel rays per pixel in the geometry pass (default 2)")
    p.add_argument("--filter", choices=("nearest", "bilinear"), default="nearest",
                   help="albedo texture lookup (default nearest: a texel covers its uv square)")
    p.add_argument("--estimator", choices=("ls", "pooled", "pixel"), default="ls",
                   help="update (default ls: footprint least squares; pooled: the ratio "
                   "Σw·P/Σw·R; pixel: the paper's per-pixel ratio)")
    p.add_argument("--smoothing", type=float, default=3e-3,
                   help="ls: weight of the surface smoothness prior for texels with little "
                   "evidence (default 0.003; 0: none)")
    p.add_argument("--low-evidence-prior", type=float, default=0.0, metavar="S",
                   help="ls: extra smoothness prior on texels with little evidence, S × (1 px / (1 px + "
                   "confidence))² × the median data weight (default 0: the uniform --smoothing only; 1 helps "
                   "noisy photos, see docs/solve.md)")
    p.add_argument("--irradiance-denoise", choices=("off", "pool", "smooth"), default="off",
                   help="ls: denoise each render's irradiance (render / its albedo AOV) before the update: pool it "
                   "per texel over the photos under the same lighting (pool), and smooth it along the surface "
                   "(smooth); default off (docs/solve.md \"Render noise in the update's irradiance\")")
    p.add_argument("--irradiance-smoothing", type=float, default=2.0, metavar="S",
                   help="ls, --irradiance-denoise smooth: the surface membrane's strength (default 2)")
    p.add_argument("--olpf", type=float, default=0.0, metavar="PX",
                   help="the camera's optical low-pass filter: its 4-dot split distance in pixels, "
                   "modelled in each pixel's footprint (default 0: none; ≈1 on a Canon 5D Mark II)")
    p.add_argument("--lens-blur", type=float, default=0.0, metavar="PX",
                   help="the lens blur's Gaussian σ in pixels, modelled in each pixel's footprint "
                   "(default 0; ≈0.42·λ·N/pitch for a diffraction-limited lens)")
    p.add_argument("--no-falloff", action="store_true", help="disable the boundary falloff weights")
    p.add_argument("--indirect-predict", action="store_true",
                   help="ls: predict how each update's inter-reflected light changes with the albedo (one extra "
                   "direct-light render): faster convergence where the scene lights itself, e.g. a closed room "
                   "(default off: on the temple it helps the cella and the p90, not the median; docs/solve.md)")
    p.add_argument("--tile", type=_positive, default=1024, metavar="PX",
                   help="image tile side (pixels) of the geometry pass and the renders: memory is bounded by "
                   "a tile, not the photo (default 1024; docs/performance.md)")
    p.add_argument("--seed", type=int, default=0, help="base sampler seed")
    p.add_argument("--variant", default=None,
                   help="Mitsuba variant: llvm_ad_rgb, scalar_rgb, cuda_ad_rgb (default: auto)")
    p.add_argument("--json", action="store_true", help="print the solve summary as JSON on stdout")
    p.add_argument("--max-memory", metavar="SIZE", default=None,
                   help="refuse a solve whose memory estimate exceeds SIZE, e.g. 64G (default: "
                   "$UNLIGHT_MAX_MEMORY, else the memory available now; docs/solve.md, \"Memory\")")
    add_voxel_options(p)
    p.add_argument("--fit-lobe", action="store_true",
                   help="also fit the parametric lobe's parameters (scene.json bsdf \"lobe\" or "
                   "\"diffuse\") from the photos, alternating with the albedo; values and their "
                   "uncertainty go to solve.json (lobe_fit) and OUT/bsdf.json (docs/brdf.md)")
    p.add_argument("--fit-params", default="retro,forward", metavar="NAMES",
                   help="--fit-lobe: the lobe parameters to fit, comma-separated (default retro,forward)")
    p.add_argument("--fit-rounds", type=_positive, default=4, metavar="N",
                   help="--fit-lobe: at most N alternations of albedo solve and lobe step (default 4)")
    p.set_defaults(func=_solve)

    r = sub.add_parser("relight", help="render the recovered building under new light")
    r.add_argument("scene", help="scene.json (for the mesh)")
    r.add_argument("--albedo", required=True, help="albedo.exr from unlight solve")
    r.add_argument("--env", help="env.exr (Mitsuba envmap convention, sun removed)")
    r.add_argument("--sun", help="sun.json")
    r.add_argument("--camera", required=True, help="camera JSON (OpenCV convention)")
    r.add_argument("-o", "--out", required=True, help="output IMG.exr (IMG.png written beside it)")
    r.add_argument("--spp", type=_positive, default=256, help="samples per pixel (default 256)")
    r.add_argument("--max-depth", type=int, default=16,
                   help="path length (default 16; 2 = direct light only; -1 = unbounded)")
    r.add_argument("--filter", choices=("nearest", "bilinear"), default="nearest",
                   help="albedo texture lookup (default nearest: a texel covers its uv square)")
    r.add_argument("--variant", default=None, help="Mitsuba variant (default: auto)")
    r.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    r.add_argument("--max-memory", metavar="SIZE", default=None,
                   help="refuse a render whose memory estimate exceeds SIZE (default: "
                   "$UNLIGHT_MAX_MEMORY, else the memory available now)")
    r.set_defaults(func=_relight)


def _voxel_count(v: str) -> int | None:
    if v.strip().lower() == "auto":
        return None
    return _positive(v)


def _scheduler(v: str) -> str:
    from calibrate.cluster import scheduler_address

    try:
        return scheduler_address(v)
    except UsageError as exc:  # argparse reports it as its own one-line usage error (exit 2)
        raise argparse.ArgumentTypeError(str(exc).split(": ", 1)[-1]) from None


def add_voxel_options(p) -> None:
    """``--voxels``, ``--workers``, ``--scheduler`` (solve.distributed; docs/solve.md, "Voxels on Dask")."""
    p.add_argument("--voxels", type=_voxel_count, default=None, metavar="K",
                   help="split the mesh into K cells solved as Dask tasks (1 = the monolithic solve; "
                   "default auto: 1 up to 1 M triangles and a 4096² atlas, else one cell per 1 M "
                   "triangles or 4096² texels; with --workers/--scheduler at least 2 per worker)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=_positive, default=None, metavar="N",
                   help="worker processes of the local Dask cluster (default: the machine's cores)")
    g.add_argument("--scheduler", type=_scheduler, default=None, metavar="ADDR",
                   help="run the cells on an existing Dask cluster (tcp://HOST:8786, started with "
                   "'dask scheduler' and 'dask worker'); the scene and -o must be on a path every worker sees")


def _quiet_mitsuba() -> None:
    """Mitsuba logs warnings on stdout; with --json stdout must hold the JSON only."""
    import mitsuba as mi

    mi.set_log_level(mi.LogLevel.Error)


def _check_max_depth(cmd: str, v: int) -> None:
    if not (v >= 2 or v == -1):
        raise UsageError(f"{cmd}: --max-depth: expected an integer >= 2 (or -1), got {v}")


def check_memory(estimate, option: str | None, what: str) -> None:
    """Refuse (SolveError, one line) when ``estimate`` exceeds the memory limit."""
    from rigs.errors import SolveError
    from solve.memory import format_bytes, memory_limit

    limit, source = memory_limit(option)
    if limit is not None and estimate.total > limit:
        raise SolveError(f"{what} needs about {format_bytes(estimate.total)} of memory "
                         f"({estimate.describe()}), more than {format_bytes(limit)} ({source}); "
                         f"reduce the {estimate.largest()} term or raise --max-memory")


def _solve(args) -> int:
    import math

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from solve.io import load_scene_json
    from solve.iterate import SolveSettings
    from solve.memory import estimate_solve_memory, memory_limit
    from solve.outputs import check_output_dir, scene_inputs, solve_summary, write_outputs
    from solve.variant import use_variant

    # every option value first: a bad one costs no Mitsuba start and no scene load
    _check_max_depth("solve", args.max_depth)
    if not (math.isfinite(args.irradiance_smoothing) and args.irradiance_smoothing >= 0):
        raise UsageError("solve: --irradiance-smoothing: expected a finite number >= 0, "
                         f"got {args.irradiance_smoothing}")
    if not (math.isfinite(args.smoothing) and args.smoothing >= 0):
        raise UsageError(f"solve: --smoothing: expected a finite number >= 0, got {args.smoothing}")
    if not (math.isfinite(args.low_evidence_prior) and args.low_evidence_prior >= 0):
        raise UsageError(f"solve: --low-evidence-prior: expected a finite number >= 0, got {args.low_evidence_prior}")
    for flag, v in (("--olpf", args.olpf), ("--lens-blur", args.lens_blur)):
        if not (math.isfinite(v) and 0 <= v <= 4):
            raise UsageError(f"solve: {flag}: expected a number of pixels in [0, 4], got {v}")
    memory_limit(args.max_memory)  # a malformed --max-memory / UNLIGHT_MAX_MEMORY is a usage error
    fit = None
    if args.fit_lobe:
        from solve.fit_lobe import FitLobeError, FitSettings

        names = tuple(n.strip() for n in args.fit_params.split(",") if n.strip())
        try:
            fit = FitSettings(params=names, rounds=args.fit_rounds)
        except FitLobeError as exc:
            raise UsageError(f"solve: --fit-params: {exc}") from None
    # the scene's structure and the output folder before the photos are read and the work starts
    shallow = load_scene_json(args.scene, load_images=False)
    if fit is not None:
        from solve.fit_lobe import check_fittable

        check_fittable(shallow, fit)
    check_output_dir(args.out, scene_inputs(shallow))
    if args.tile < 8:
        raise UsageError(f"solve: --tile: expected at least 8 pixels, got {args.tile}")
    if args.estimator != "ls" and _voxels_for(args, shallow, None) > 1:
        raise UsageError(f"solve: the voxel solve runs only the ls estimator, got --estimator {args.estimator}")
    if args.irradiance_denoise != "off" and _voxels_for(args, shallow, None) > 1:
        raise UsageError("solve: --irradiance-denoise runs in the whole-scene solve, not in voxels: drop it or "
                         "--voxels/--workers/--scheduler")
    if fit is not None and _voxels_for(args, shallow, None) > 1:
        raise UsageError("solve: --fit-lobe runs on the whole scene, not in voxels: drop --voxels/--workers/"
                         "--scheduler, or fit the lobe on a sample first (docs/brdf.md)")
    n_cells = _voxels_for(args, shallow, None)
    if n_cells > 1:  # the voxel solve: the driver's atlas plus each local worker's cell (solve.distributed)
        from calibrate.cluster import default_workers
        from solve.distributed import estimate_voxel_memory

        local = 0 if args.scheduler is not None else (args.workers or default_workers())
        est = estimate_voxel_memory(shallow, max(n_cells, 2 * local), local, rays_per_axis=args.rays_per_pixel,
                                    spp=args.spp, tile=args.tile)["total"]
    else:
        est = estimate_solve_memory(shallow, rays_per_axis=args.rays_per_pixel, spp=args.spp, tile=args.tile)
    check_memory(est, args.max_memory, f"solve {args.scene}")
    variant = use_variant(args.variant)
    if args.json:
        _quiet_mitsuba()
    inp = load_scene_json(args.scene)
    settings = SolveSettings(iterations=args.iterations, spp=args.spp, max_depth=args.max_depth,
                             rays_per_axis=args.rays_per_pixel, filter_type=args.filter,
                             estimator=args.estimator, ls_smoothing=args.smoothing,
                             boundary_falloff=not args.no_falloff,
                             olpf_px=args.olpf, lens_sigma_px=args.lens_blur,
                             ls_low_evidence=args.low_evidence_prior,
                             irradiance_denoise=args.irradiance_denoise,
                             irradiance_smoothing=args.irradiance_smoothing,
                             seed=args.seed, tile=args.tile, indirect_predict=args.indirect_predict)
    console = Console(stderr=True)
    n = len(inp.photos)
    from solve.iterate import solve_albedo

    if _voxels_for(args, inp, None) > 1:
        return _solve_voxels(args, inp, settings, console)

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TextColumn("{task.fields[info]}"), console=console,
                  transient=False, disable=not console.is_terminal and args.json) as prog:
        t_geo = prog.add_task("geometry pass", total=n, info="")
        t_it = prog.add_task("iterations", total=settings.iterations, info="")
        t_ph = prog.add_task("  photos", total=n, info="")

        def note(ev: str, info: dict) -> None:
            if ev == "prepare":
                prog.update(t_geo, completed=info["photo"])
            elif ev == "render":
                if info["photo"] == 0:
                    prog.update(t_geo, completed=n)
                    prog.reset(t_ph, total=n)
                    prog.update(t_ph, description="  final render" if info["final"]
                                else f"  iteration {info['iteration'] + 1}: photos")
                prog.update(t_ph, completed=info["photo"])
            elif ev == "iteration":
                prog.update(t_ph, completed=n)
                if info.get("final"):
                    prog.update(t_it, total=prog.tasks[t_it].completed,
                                info=f"final residual {info['residual']:.4f}")
                else:
                    prog.update(t_it, advance=1, info=f"residual {info['residual']:.4f}  "
                                                      f"change {info['change']:.2e}")

        t0 = time.perf_counter()
        lobe_fit = None
        if fit is None:
            result = solve_albedo(inp, settings, progress=note)
        else:
            from solve.fit_lobe import fit_lobe

            t_fit = prog.add_task("lobe fit", total=fit.rounds, info="")

            def note_fit(ev: str, info: dict) -> None:
                if ev == "lobe":
                    vals = ", ".join(f"{k} {v:.3f}" for k, v in info["values"].items())
                    prog.update(t_fit, advance=1, info=vals)
                    prog.reset(t_it, total=settings.iterations)
                else:
                    note(ev, info)

            lobe_fit = fit_lobe(inp, settings, fit, progress=note_fit)
            prog.update(t_fit, total=len(lobe_fit.rounds), completed=len(lobe_fit.rounds))
            result = lobe_fit.result
    paths = write_outputs(result, inp, args.out)
    doc = solve_summary(result, inp)
    if lobe_fit is not None:
        from pathlib import Path

        from rigs.atomic import atomic_write_json

        doc["lobe_fit"] = lobe_fit.to_dict()
        sj = Path(args.out) / "solve.json"
        full = json.loads(sj.read_text())
        full["lobe_fit"] = doc["lobe_fit"]
        atomic_write_json(sj, full)
        atomic_write_json(Path(args.out) / "bsdf.json", lobe_fit.bsdf)
        paths["bsdf"] = Path(args.out) / "bsdf.json"
    if args.json:
        doc["outputs"] = {k: str(v) for k, v in paths.items()}
        print(json.dumps(doc, indent=1, allow_nan=False))
        return 0
    from rich.table import Table

    tab = Table(title=f"unlight solve — {variant}, {n} photos, texture {inp.texture_width}×{inp.texture_height}")
    for c in ("iteration", "residual", "change", "time (s)"):
        tab.add_column(c, justify="right")
    for h in result.history:
        tab.add_row("final" if h.get("final") else str(h["iteration"] + 1), f"{h['residual']:.4f}",
                    "" if h.get("final") else f"{h['change']:.2e}", f"{h['seconds']:.1f}")
    Console().print(tab)
    if lobe_fit is not None:
        ftab = Table(title=f"fitted lobe — {len(lobe_fit.rounds)} rounds, {lobe_fit.renders} renders, "
                           f"{lobe_fit.n_texels} texels compared")
        for c in ("parameter", "value", "± std"):
            ftab.add_column(c, justify="right")
        for k in lobe_fit.params:
            ftab.add_row(k, f"{lobe_fit.values[k]:.4f}", f"{lobe_fit.std[k]:.4f}")
        Console().print(ftab)
        for line in lobe_fit.notes:
            print(f"warning: lobe fit: {line}", file=sys.stderr)
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    seen = int((result.confidence > 0).sum())
    print(f"{result.stop_reason}; {seen} texels solved; {time.perf_counter() - t0:.1f} s; "
          f"wrote {args.out}/albedo.exr, confidence.exr, solve.json" + (", bsdf.json" if lobe_fit else ""))
    return 0


def _voxels_for(args, inp, n_workers: int | None) -> int:
    """The cell count (solve.distributed.choose_voxels); with --scheduler and no --voxels the
    cluster's worker count decides, so before connecting this says "more than one"."""
    from solve.distributed import choose_voxels
    from solve.voxels import mesh_triangles

    if args.scheduler is not None and args.voxels is None and n_workers is None:
        return 2
    if n_workers is None and args.workers is not None:
        n_workers = args.workers
    return choose_voxels(args.voxels, mesh_triangles(inp.mesh_path), inp.texture_width * inp.texture_height,
                         n_workers)


def _solve_voxels(args, inp, settings, console) -> int:
    """The voxel solve on Dask (solve.distributed): geometry pass here, cells as tasks."""
    import shutil
    from pathlib import Path

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from calibrate.cluster import dask_client
    from solve.distributed import solve_voxels
    from solve.iterate import prepare_photo
    from solve.outputs import solve_summary, write_outputs

    t0 = time.perf_counter()
    n = len(inp.photos)

    def note(ev: str, info: dict) -> None:
        if ev == "iteration":
            what = "final render" if info.get("final") else f"iteration {info['iteration'] + 1}"
            extra = "" if info.get("final") else f"  change {info['change']:.2e}"
            print(f"{what}: residual {info['residual']:.4f}{extra}  ({info['seconds']:.1f} s)", file=sys.stderr)

    work = Path(args.out) / "voxels"
    # the cluster first: an unreachable scheduler costs no geometry pass
    with dask_client(args.workers, args.scheduler) as client:
        voxels = _voxels_for(args, inp, len(client.scheduler_info().get("workers", {})))
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=console, transient=False, disable=not console.is_terminal and args.json) as prog:
            t_geo = prog.add_task("geometry pass", total=n)
            prepared = []
            for ph in inp.photos:
                prepared.append(prepare_photo(inp, ph, settings))
                prog.advance(t_geo)
        try:
            result = solve_voxels(inp, settings, voxels=voxels, workdir=work, client=client, progress=note,
                                  prepared=prepared, show=console.is_terminal)
        finally:  # the cells' meshes and data: nothing of them stays in OUT, whatever happened
            shutil.rmtree(work, ignore_errors=True)
    paths = write_outputs(result, inp, args.out)
    doc = solve_summary(result, inp)
    if args.json:
        doc["outputs"] = {k: str(v) for k, v in paths.items()}
        print(json.dumps(doc, indent=1, allow_nan=False))
        return 0
    vx = result.timings["voxels"]
    seen = int((result.confidence > 0).sum())
    print(f"{result.stop_reason}; {seen} texels solved in {vx['cells']} cells on {vx['workers']} worker(s); "
          f"{time.perf_counter() - t0:.1f} s; wrote {args.out}/albedo.exr, confidence.exr, solve.json")
    return 0


def _check_relight_files(args) -> None:
    """Before the render: the output is writable and no input; the memory estimate fits."""
    from pathlib import Path

    from rigs.camera import CameraError, load_camera
    from solve.io import exr_dimensions
    from solve.memory import PER_LANE, PER_PIXEL, PER_TEXEL, MemoryEstimate
    from solve.memory import BASE as MEM_BASE
    from solve.outputs import check_output_file
    from solve.scene import SceneError

    inputs = [Path(p) for p in (args.scene, args.albedo, args.env, args.sun, args.camera) if p]
    check_output_file(args.out, inputs)
    try:
        cam = load_camera(args.camera)
    except CameraError as exc:
        raise SceneError(str(exc)) from None
    if not Path(args.albedo).is_file():
        return  # relight names the missing albedo
    tw, th = exr_dimensions(Path(args.albedo), "relight", "--albedo")
    px = cam.width * cam.height
    terms = {"base": MEM_BASE, "texture": PER_TEXEL * tw * th, "pixels": PER_PIXEL * px,
             "render": PER_LANE * px * min(args.spp, 64)}
    check_memory(MemoryEstimate(sum(terms.values()), terms), args.max_memory, f"relight {args.camera}")


def _relight(args) -> int:
    from solve.api import relight

    if args.env is None and args.sun is None:
        raise UsageError("relight: give --env, --sun, or both")
    if not str(args.out).lower().endswith(".exr"):
        raise UsageError(f"relight: -o must name an .exr file, got {args.out!r}")
    _check_max_depth("relight", args.max_depth)
    from solve.memory import memory_limit

    memory_limit(args.max_memory)
    _check_relight_files(args)
    if args.json:
        from solve.variant import use_variant

        use_variant(args.variant)
        _quiet_mitsuba()
    t0 = time.perf_counter()
    img = relight(args.scene, albedo=args.albedo, env=args.env, sun=args.sun, camera=args.camera,
                  spp=args.spp, max_depth=args.max_depth, filter_type=args.filter, out=args.out,
                  variant=args.variant)
    png = str(args.out)[:-4] + ".png"
    if args.json:
        print(json.dumps({"image": str(args.out), "preview": png, "width": img.shape[1],
                          "height": img.shape[0], "seconds": time.perf_counter() - t0}))
    else:
        print(f"wrote {args.out} and {png} ({img.shape[1]}×{img.shape[0]}, "
              f"{time.perf_counter() - t0:.1f} s)", file=sys.stdout)
    return 0
