"""The reflectance iteration of "Unlighting the Parthenon" (Debevec et al. 2004, §4).

Given photos P_k of a diffuse building, each under its measured lighting (env + sun), find
the albedo texture ρ such that rendering with global illumination reproduces the photos:

1. **Geometry pass, once per photo** (:mod:`solve.raycast`, :mod:`solve.weights`,
   :mod:`solve.splat`): S×S sub-pixel camera rays → hit texels, view cosines, occlusion and
   sun-shadow boundaries → per-ray weights → a sparse pixel → texel footprint. It does not
   depend on ρ, so it is reused by every iteration.
2. **Render** each photo's view R_k with Mitsuba's path tracer (max depth ≥ 4: the
   inter-reflections are the point) under that photo's env map and ``directional`` sun,
   with the current ρ; an independent sampler seed per iteration and photo.
3. **Update** every texel some photo sees from the weighted photo/render comparison over all
   photos and all pixels that see it (the estimators below; the paper's is
   ρ ← clip(ρ × ratio, 0, 1)), clamped to [0, 1].
   Unseen texels keep confidence 0; they are filled (push-pull) only so that they still
   light the scene by inter-reflection.
4. Repeat until the relative change of ρ falls below ``tol_change`` or the photo-vs-render
   residual stops improving; both are reported per iteration.

Tiles and memory (issue 19)
---------------------------
Photos larger than ``SolveSettings.tile`` pixels a side are processed in image tiles: the
geometry pass casts each tile's sub-rays (with a halo for the boundary falloffs) and keeps
only its compact footprint (:mod:`solve.splat`: ≈ 20 bytes per pixel) and the pixel maps,
never the photo's rays; each render is one Mitsuba render per tile (a tile camera of one
size for all the photo's tiles — :func:`solve.raycast.tile_sensor_dict`, so that they share
one compiled kernel — its own seed), assembled into the photo-sized image. Memory is then
bounded by one tile's rays plus O(pixels) of compact state plus the texture, not by the
photo's rays (:mod:`solve.memory`). A photo no larger than a tile is one tile: the same
rays, seeds and numbers as without tiling. The peak resident set size at the end of each
stage is recorded in :attr:`SolveResult.memory` (and solve.json). The albedo state (ρ, its
update, the averaged iterates) is float32 (:data:`STATE_DTYPE`); the least-squares system
is solved in float64 on the covered texels.

Estimators (``SolveSettings.estimator``)
---------------------------------------
- ``"ls"`` (default): footprint least squares (:func:`_ls_update`). Each rendered pixel is
  modelled as its irradiance (taken from the render) times the share-weighted albedo of the
  texels its sub-rays hit, and the new ρ solves the weighted normal equations of
  photo ≈ model over all photos at once (sparse, conjugate gradients), with a weak
  pull toward the previous ρ and a weak membrane prior between texels that are neighbours on
  the surface (:mod:`solve.smooth`). On a pixel that sees one texel it *is* the pooled ratio
  below; where a pixel straddles texels (chart borders, texels smaller than a pixel) the
  residual goes to each texel in proportion to its share, so those texels converge in one
  step instead of creeping (the ratio update moves a texel that owns 10% of its pixels by
  ≈10% of its error per iteration). On the temple (tests/test_solve_temple.py) it takes the
  p90 error from 7.5–9.7% (pooled, seeds 0 and 1) to 6.4–6.6%, the median from 1.2–1.5% to 0.8%.
  With a sun (``sun_split``) the pixel model is Σ_t ρ_t (E_sun d_pt + c_pt I_p): the sun's
  direct term per sub-ray, one sky/inter-reflection irradiance I_p per pixel, averaged over the
  last ``irradiance_window`` renders (:func:`_first_bounce`).
- ``"pooled"``: ratio_t = Σ_k Σ_s w·P / Σ_k Σ_s w·R, with each photo's sums scaled
  by 1/mean(R_k) so that every photo counts alike. This is Σw'·(P/R)/Σw' with
  w' = w·R/mean(R_k): the path-tracing noise of R is averaged over every pixel and photo of
  a texel *before* dividing, so the bias of E[1/R] > 1/E[R] (Jensen) shrinks with the texel's
  sample count instead of staying at ≈ σ²_pixel — the converged ρ does not drift with spp
  (tests/test_solve_iterate.py).
- ``"pixel"``: the per-pixel ratio Σ w·(P/R) / Σ w of the paper; unbiased only when R is
  nearly noise-free (biased high by ≈ the relative variance of R).

Public objects
--------------
- :class:`SolveSettings`, :class:`SolveResult`, :class:`PreparedPhoto`
- :func:`prepare_photo`, :func:`solve_albedo`
- the indirect prediction (``SolveSettings.indirect_predict``), for both loops:
  :func:`sky_irradiance`, :class:`Neighbourhood`, :func:`predict_indirect`

Convergence (issue 15)
----------------------
The update holds each pixel's irradiance fixed for the step, so a texel lit mostly by light the
building inter-reflects converges only at the inter-reflection's rate and oscillates toward its
fixed point. With ``indirect_predict`` the loop renders every photo once with direct light only
(max depth 2): the first bounce E_p, independent of ρ; each update's result is then corrected
for the change of the rest, I_p − E_p, which scales with the albedo of the texels' surroundings
(:func:`predict_indirect`). No render is added per iteration (docs/solve.md, "Convergence").

References
----------
Debevec, P. et al. (2004). Estimating surface reflectance properties of a complex scene under
captured natural illumination. USC ICT Technical Report ICT-TR-06.2004.
Tchou, C., Stumpfel, J., Einarsson, P., Fajardo, M., Debevec, P. (2004). Unlighting the
Parthenon. SIGGRAPH 2004 Sketches. https://doi.org/10.1145/1186223.1186309
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from calibrate.color import REC709_LUMINANCE
from solve import scene as msc
from solve.denoise import denoise_renders
from solve.fill import push_pull_fill
from solve.io import PhotoInput, SolveInput
from solve.raycast import (RayHits, back_face_message, cast_photo_rays, geometry_scene, padded_window,
                           photo_tiles, render_window, tile_sensor_dict)
from solve.splat import Footprint, TexelGeometry, build_footprints, concat_footprints, build_footprint
from solve.weights import WeightSettings, photo_valid, ray_weights, render_valid

SHAPE_ID = "building"
TEXTURE_KEY = f"{SHAPE_ID}.bsdf.reflectance.data"
ESTIMATORS = ("ls", "pooled", "pixel")
MAX_SEED = 4000
LS_FLOOR = 1e-3  # the "ls" update's lower clamp (see _ls_update)
BACK_FACE_WARN = 0.5  # more than this share of ray hits on back faces: warn (all: the error says why)
DEFAULT_TILE = 1024  # photo pixels a side of a geometry-pass / render tile
#: dtype of the albedo state (ρ, its update, the averaged iterates): float32 (12 B a texel, as
#: Mitsuba's bitmap) — the least-squares system and its CG stay float64 on the covered texels
STATE_DTYPE = np.float32


def peak_rss_bytes() -> int:
    """The process's peak resident set size so far (``getrusage``; KiB on Linux, bytes on
    macOS)."""
    import resource
    import sys

    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(r) if sys.platform == "darwin" else int(r) * 1024


def rss_bytes() -> int | None:
    """The resident set size now (psutil; None without it)."""
    try:
        import psutil
    except ImportError:
        return None
    return int(psutil.Process().memory_info().rss)


@dataclass(frozen=True)
class SolveSettings:
    """Settings of :func:`solve_albedo` (all recorded in solve.json).

    iterations : maximum number of iterations (≥ 1)
    min_iterations : never stop before this many
    spp : samples per pixel of each render (multijitter: 16, 36, 64, 256 factor exactly)
    passes : independent render passes averaged per photo and iteration
    max_depth : path length of the path tracer (≥ 4 for GI; 2 = direct light only)
    rays_per_axis : S — S×S sub-pixel rays per photo pixel in the geometry pass
    filter_type : the albedo texture's lookup ("nearest": a texel covers its uv square, as
        docs/conventions.md says; "bilinear"); the splat is its adjoint
    init_albedo : the uniform initial albedo
    tol_change : stop when the relative change of ρ (L1 over seen texels) is below this
    residual_tol : stop when the residual improved by less than this fraction
    estimator : "ls", "pooled" or "pixel" (module docstring)
    seed : base sampler seed
    boundary_falloff : apply the occlusion/shadow falloffs (False: cos × valid only)
    weights : WeightSettings
    final_render : render once more after the last update (final residual maps)
    average_last : once the residual has stopped improving, the result is the mean of the
        last ``average_last`` iterates (all on the plateau): near the fixed point each
        iterate is ρ*·(1 + ε_k) with nearly independent render noise ε_k, so averaging
        them cuts the noise by ≈ √average_last without bias (1: no averaging)
    ls_damping : "ls": Tikhonov pull toward the previous ρ, × the median data weight of a
        texel (keeps texels with almost no evidence from amplifying noise)
    ls_smoothing : "ls": weight of the surface membrane prior (:mod:`solve.smooth`), × the
        median data weight: negligible for a well-seen texel, it decides a silent one
    ls_low_evidence : "ls": the prior's extra weight on texels with little evidence
        (:func:`solve.smooth.membrane`: × (1 px / (1 px + confidence))²; 0: uniform only)
    olpf_px, lens_sigma_px : the cameras' pixel response (:mod:`calibrate.optics`): each
        pixel's footprint is its photosite box ⊗ the 4-dot OLPF ⊗ the lens blur (0, 0: the box)
    warmup_iterations : the first iterations render with spp / 4 (≥ 4): far from the fixed
        point the update is dominated by the albedo error, not by render noise, and the
        (unbiased) noise of those iterations is corrected by the later ones
    sun_split : "ls", diffuse scenes with a sun: model each pixel as Σ_t ρ_t (E_sun d_pt + c_pt I_p),
        the sun's direct term exact per sub-ray (its cosθ·V/π from the geometry pass), only the
        sky and inter-reflection I_p one per pixel — a pixel across a shadow edge or a crease
        no longer mixes a sunlit texel's residual into a shadowed one (docs/solve.md)
    irradiance_window : "ls": the update's I_p is the spp-weighted mean over the last N
        iterations' renders, each re-lit by the current albedo (exact for the first bounce);
        1: this iteration's render only
    indirect_predict : "ls": before each update is taken, predict how the light the scene
        inter-reflects onto each texel changes with it (:func:`predict_indirect`: the first
        bounce from one direct-light render at the start, the rest scaled by the neighbourhood's
        albedo change), so that texels lit mostly by inter-reflection converge in a few
        iterations instead of oscillating toward the fixed point (docs/solve.md). Off by default:
        on the temple it helps the cella and the p90 but not the median (docs/solve.md)
    tile : side in photo pixels of the image tiles of the geometry pass and the renders
        (memory is bounded by a tile; None: whole photos). A photo that fits one tile is
        processed whole, exactly as without tiling
    irradiance_denoise : "ls": denoise each render before the update (:mod:`solve.denoise`):
        "off"; "pool": its irradiance R / albedo (the render's own albedo AOV) pooled per texel over
        every photo under the same lighting; "smooth": pooled, then an edge-aware membrane along
        the surface (never across creases; a range term keeps real edges)
    irradiance_smoothing : the "smooth" membrane's strength (× a median texel's evidence; ≈ the
        blur's area in texels)
    """

    iterations: int = 8
    min_iterations: int = 2
    spp: int = 64
    passes: int = 1
    max_depth: int = 16
    rays_per_axis: int = 2
    filter_type: str = "nearest"
    init_albedo: float = 0.5
    tol_change: float = 2e-3
    residual_tol: float = 2e-3
    estimator: str = "ls"
    seed: int = 0
    boundary_falloff: bool = True
    weights: WeightSettings = field(default_factory=WeightSettings)
    final_render: bool = True
    average_last: int = 3
    warmup_iterations: int = 2
    ls_damping: float = 1e-4
    ls_smoothing: float = 3e-3
    tile: int | None = DEFAULT_TILE
    ls_low_evidence: float = 0.0
    olpf_px: float = 0.0  # pixel response (calibrate.optics): the camera's OLPF split, pixels
    sun_split: bool = True  # "ls", diffuse: the sun's direct term per sub-ray (_ls_update)
    irradiance_window: int = 3  # "ls": the update's irradiance is the spp-weighted mean of the last N renders'
    lens_sigma_px: float = 0.0  # pixel response: the lens blur's Gaussian σ, pixels
    indirect_predict: bool = False  # "ls": scale the update's inter-reflected light with the albedo (predict_indirect)
    irradiance_denoise: str = "off"  # "ls": the renders' irradiance pooled per texel and lighting (solve.denoise)
    irradiance_smoothing: float = 2.0  # irradiance_denoise "smooth": the surface membrane's strength

    def __post_init__(self) -> None:
        def bad(k, v, why):
            return msc.SceneError(f"solve settings: {k}: {why}, got {v!r}")

        for k in ("iterations", "spp", "passes", "rays_per_axis", "irradiance_window"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise bad(k, v, "expected a positive integer")
        if not isinstance(self.max_depth, int) or not (self.max_depth >= 2 or self.max_depth == -1):
            raise bad("max_depth", self.max_depth, "expected an integer >= 2 (or -1)")
        if self.filter_type not in ("nearest", "bilinear"):
            raise bad("filter_type", self.filter_type, "expected 'nearest' or 'bilinear'")
        if self.estimator not in ESTIMATORS:
            raise bad("estimator", self.estimator, f"expected one of {', '.join(ESTIMATORS)}")
        for k in ("ls_damping", "ls_smoothing", "ls_low_evidence"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0 or v == float("inf"):
                raise bad(k, v, "expected a finite number >= 0")
        if not 0 < self.init_albedo <= 1:
            raise bad("init_albedo", self.init_albedo, "expected a value in (0, 1]")
        if self.tile is not None and (isinstance(self.tile, bool) or not isinstance(self.tile, int)
                                      or self.tile < 8):
            raise bad("tile", self.tile, "expected an integer >= 8 (pixels) or None")
        for k in ("olpf_px", "lens_sigma_px"):  # pixel response
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 4:
                raise bad(k, v, "expected a number of pixels in [0, 4]")
        if not isinstance(self.indirect_predict, bool):  # the indirect prediction
            raise bad("indirect_predict", self.indirect_predict, "expected True or False")
        from solve.denoise import MODES as DENOISE_MODES  # the update's irradiance (solve.denoise)

        if self.irradiance_denoise not in DENOISE_MODES:
            raise bad("irradiance_denoise", self.irradiance_denoise, f"expected one of {', '.join(DENOISE_MODES)}")
        v = self.irradiance_smoothing
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0 or v == float("inf"):
            raise bad("irradiance_smoothing", v, "expected a finite number >= 0")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class PreparedPhoto:
    """A photo with its geometry pass done (reused every iteration).

    ``hits`` and ``maps`` (the sub-ray grids) are kept only when asked (:func:`prepare_photo`'s
    ``keep_hits``); what the solve needs from them lives in ``geometry`` and ``back_faces``.
    """

    photo: PhotoInput
    hits: RayHits | None
    footprint: Footprint
    coverage: Footprint  # unweighted: the share of each pixel's sub-rays on each texel
    values: np.ndarray  # (P, 3) float32 photo values (0 where invalid)
    pixel_ok: np.ndarray  # (P,) bool photo validity (finite, unclipped, in mask)
    pixel_seen: np.ndarray  # (P,) bool some weighted sub-ray of the pixel hits the mesh
    pixel_full: np.ndarray  # (P,) bool every sub-ray hits a front face (residual pixels)
    maps: dict
    raycast_s: float
    splat_s: float
    geometry: TexelGeometry | None = None  # the texels' mean hit points (smoothness prior)
    back_faces: tuple[int, int] = (0, 0)  # (back-face hits, all hits) of the sub-rays
    tiles: int = 1

    @property
    def nbytes(self) -> int:
        """Bytes of the state kept across iterations (footprint and coverage share their
        index arrays; the rays, when kept, are not counted)."""
        fp, cov = self.footprint, self.coverage
        n = fp.nbytes + (cov.weight.nbytes if cov.pixel is fp.pixel else cov.nbytes)
        n += self.values.nbytes + self.pixel_ok.nbytes + self.pixel_seen.nbytes + self.pixel_full.nbytes
        n += self.sun_share.nbytes if self.sun_share is not None else 0
        return int(n + (self.geometry.nbytes if self.geometry is not None else 0))
    # pixel response (calibrate.optics, SolveSettings.olpf_px / lens_sigma_px): the unweighted
    # coverage of each pixel's whole response (its OLPF/lens footprint) and the response; None:
    # the bare pixel box, ``coverage`` is the model
    coverage_model: Footprint | None = None
    response: object | None = None
    channel_ok: np.ndarray | None = None  # (P, 3) bool: the channel was measured (None: all were)
    # the sun split (SolveSettings.sun_split): per coverage entry, Σ of its sub-rays' cosθ·V/π / S²
    # (the direct sun per unit irradiance and albedo; None: no sun or no split)
    sun_share: np.ndarray | None = None


@dataclass
class SolveResult:
    """What :func:`solve_albedo` found.

    albedo : (H, W, 3) float32 — solved texels, unseen ones filled for display
    confidence : (H, W) float32 — Σ weights per texel over all photos (0: never seen)
    history : per-iteration dicts (residual, change, timings)
    residual_maps : per photo, (H, W, 3) float32 P − R of the final render (NaN: unused pixel)
    renders : per photo, the final render R
    warnings : one line each: traps the solve ran into (most hits on back faces)
    memory : peak resident set size of the process (bytes) at the end of each stage
        ("geometry", "scene_build", "iterations", "final"), the bytes per photo pixel of the
        compact footprints and of all the per-photo state kept across iterations
    """

    albedo: np.ndarray
    confidence: np.ndarray
    history: list[dict]
    settings: SolveSettings
    residual_maps: list[np.ndarray]
    renders: list[np.ndarray]
    timings: dict
    variant: dict
    converged: bool
    stop_reason: str
    final_residual: float | None = None
    warnings: list[str] = field(default_factory=list)
    memory: dict = field(default_factory=dict)

    @property
    def seen(self) -> np.ndarray:
        return self.confidence > 0


def _halo(settings: SolveSettings) -> int:
    """Photo pixels around a tile that its boundary falloffs can see."""
    ws = settings.weights
    return int(math.ceil(max(ws.occlusion_px, ws.shadow_px, 0.0))) + 1


def prepare_photo(inp: SolveInput, photo: PhotoInput, settings: SolveSettings, *,
                  keep_hits: bool | None = None,
                  progress: Callable[[dict], None] | None = None) -> PreparedPhoto:
    """The geometry pass of one photo: rays → hits → weights → footprint, tile by tile.

    Parameters
    ----------
    keep_hits : keep the photo's :class:`RayHits` and weight maps in the result (None: when
        the photo is one tile). Only possible for a photo that is one tile.
    progress : callable(info), optional — after each tile: its index, the tile count, the
        window, the seconds so far and the peak RSS
    """
    S = settings.rays_per_axis
    cam = photo.camera
    H, W = cam.height, cam.width
    tiles = photo_tiles(W, H, settings.tile)
    whole = len(tiles) == 1
    keep = whole if keep_hits is None else bool(keep_hits)
    if keep and not whole:
        raise msc.SceneError(f"photo {photo.index}: keep_hits needs a photo of one tile "
                             f"({W}×{H} > tile {settings.tile})")
    seed = (settings.seed * 31 + photo.index) % MAX_SEED
    ws = settings.weights
    chan = np.isfinite(photo.image)  # a NaN channel was not measured there (a mosaic: one per photosite)
    part = bool((chan.any(axis=-1) & ~chan.all(axis=-1)).any())  # some pixel measured only some channels
    ok = photo_valid(np.where(chan, photo.image, 0.0) if part else photo.image, photo.mask, photo.clipped,
                     ws.clip_level) & (chan.any(axis=-1) if part else True)
    resp, cov_model = _response(settings), None  # pixel response: every sub-ray → the pixels it reaches
    if resp is not None:
        if not whole:
            raise msc.SceneError(f"photo {photo.index}: --olpf/--lens-blur model a photo of one tile "
                                 f"({W}×{H} > tile {settings.tile}): raise --tile")
        keep = True
    tw, th = inp.texture_size
    t0 = time.perf_counter()
    scene = geometry_scene(inp.mesh_path, cam, photo.lighting.sun, rays_per_axis=S, seed=seed)
    raycast_s = time.perf_counter() - t0
    splat_s = 0.0
    halo = _halo(settings)
    parts = []
    # the sun split of the ls model (_ls_update): a diffuse scene, a sun, the bare pixel box
    split = (settings.sun_split and settings.estimator == "ls" and resp is None and _diffuse(inp)
             and photo.lighting.sun is not None and max(photo.lighting.sun.irradiance) > 0)
    sun_parts: list[np.ndarray] = []
    geo = TexelGeometry(tw, th)
    full = np.zeros((H, W), dtype=bool)
    n_back = n_hit = 0
    hits = maps = None
    # every tile's rays are cast through one window size (one compiled kernel for the photo)
    pads = [padded_window(wn, halo, W, H) for wn in tiles]
    size = (max(p[2] for p in pads), max(p[3] for p in pads))
    for t, win in enumerate(tiles):
        pw = win if whole else render_window(pads[t], size, W, H)
        # one seed per tile (seam rays are cast twice, with different jitter: harmless)
        tseed = seed if whole else (seed + MAX_SEED * (t + 1)) % 2**31
        hits = cast_photo_rays(inp.mesh_path, cam, photo.lighting.sun, rays_per_axis=S, seed=tseed,
                               window=pw, scene=scene)
        raycast_s += hits.seconds
        t1 = time.perf_counter()
        x0, y0, w, h = pw
        wr, maps = ray_weights(hits, ws, ok[y0:y0 + h, x0:x0 + w], falloff=settings.boundary_falloff)
        if not whole:
            ix0, iy0, iw, ih = win
            r = slice((iy0 - y0) * S, (iy0 - y0 + ih) * S)
            c = slice((ix0 - x0) * S, (ix0 - x0 + iw) * S)
            hits, wr = hits.crop(*win), wr[r, c]
            x0, y0, w, h = win
        parts.append(build_footprints(hits.pixel_index.ravel(), hits.uv.reshape(-1, 2), wr.ravel(),
                                      hits.front.ravel(), tw, th, settings.filter_type, S * S,
                                      n_pixels=H * W))
        if split:  # the sun's direct term on the same (pixel, texel) entries as the coverage
            sun_parts.append(_sun_share(hits, parts[-1][1], tw, th, settings.filter_type, H * W))
        full[y0:y0 + h, x0:x0 + w] = hits.front.reshape(h, S, w, S).all(axis=(1, 3))
        geo.add(hits)
        hit = np.isfinite(hits.distance)
        n_hit += int(hit.sum())
        n_back += int((hit & ~hits.front).sum())
        splat_s += time.perf_counter() - t1
        if not keep:
            hits = maps = None
        if progress is not None:
            progress({"tile": t, "tiles": len(tiles), "window": win, "raycast_s": raycast_s,
                      "splat_s": splat_s, "peak_rss_bytes": peak_rss_bytes()})
    del scene
    t1 = time.perf_counter()
    fp, cov = concat_footprints(parts, tw * th)
    del parts
    if resp is not None and hits is not None:  # one tile (checked above): the response's footprints
        cell, pix, tap = resp.ray_taps(H, W, S)
        uv = hits.uv.reshape(-1, 2)[cell]
        fp = build_footprint(pix, uv, wr.ravel()[cell] * tap, tw, th, settings.filter_type, 1)
        cov_model = build_footprint(pix, uv, hits.front.ravel()[cell] * tap, tw, th, settings.filter_type, 1)
    sun_share = (np.concatenate(sun_parts) if len(sun_parts) > 1 else sun_parts[0]) if split and sun_parts else None
    okf = ok.ravel()
    P = photo.image.reshape(-1, 3)
    chan_ok = (chan.reshape(-1, 3) & okf[:, None]) if part else None
    P = (np.where(chan_ok, P, 0.0) if part else
         np.where(okf[:, None] & np.all(np.isfinite(P), axis=1, keepdims=True), P, 0.0)).astype(np.float32)
    seen = np.zeros(H * W, dtype=bool)
    seen[fp.pixel[fp.weight > 0]] = True
    splat_s += time.perf_counter() - t1
    return PreparedPhoto(photo, hits if keep else None, fp, cov, P, okf, seen, full.ravel() & okf,
                         maps if keep and maps is not None else {}, raycast_s, splat_s, geo,
                         (n_back, n_hit), len(tiles), coverage_model=cov_model, response=resp,
                         channel_ok=chan_ok, sun_share=sun_share)


def _diffuse(inp: SolveInput) -> bool:
    """The scene's BSDF is the plain diffuse one (the sun split's direct term is ρ·cosθ·V·E/π)."""
    return not inp.materials and (inp.bsdf or {}).get("type", "diffuse") == "diffuse"


def _sun_share(hits: RayHits, cov: Footprint, tw: int, th: int, filter_type: str, n_pixels: int) -> np.ndarray:
    """(M,) float32 aligned with the coverage ``cov`` of the same rays: Σ over a pixel's sub-rays
    on each texel of the sun's cosθ·V/π (per unit irradiance) / S² — the sun split's d_pt."""
    S = hits.rays_per_axis
    front = hits.front.ravel()
    direct = np.where(front, hits.sun_direct.ravel() if hits.sun_direct is not None else 0.0, 0.0)
    d, c = build_footprints(hits.pixel_index.ravel(), hits.uv.reshape(-1, 2), direct, front, tw, th,
                            filter_type, S * S, n_pixels=n_pixels)
    assert len(c.pixel) == len(cov.pixel) and np.array_equal(c.texel, cov.texel)  # same rays, same entries
    return d.weight


def _response(settings: SolveSettings):
    """The settings' pixel response (calibrate.optics.PixelResponse), None for the bare box."""
    if not (settings.olpf_px or settings.lens_sigma_px):
        return None
    from calibrate.optics import PixelResponse

    return PixelResponse(settings.olpf_px, settings.lens_sigma_px)


class _Renderer:
    """One Mitsuba scene per distinct lighting, all photos of that lighting as sensors; the
    albedo bitmap is updated in place through ``mi.traverse`` each iteration. A photo larger
    than a tile is rendered tile by tile, each tile through its own sensor (a tile camera of
    one size for all the photo's tiles, :func:`solve.raycast.tile_sensor_dict`: made once and
    reused, and all of them share one compiled kernel).

    With non-Lambertian materials (scene.json ``bsdf``/``materials``, :mod:`solve.brdf`) the
    BSDF is albedo × lobe and the lobe stays inside the render: a pixel is still linear in the
    albedo it sees, R_p = ρ·(lobe-weighted irradiance toward this camera), so the updates'
    "irradiance" e_p = R_p / Σ c ρ (and the ratio P/R) act on the albedo multiplier unchanged.
    """

    def __init__(self, inp: SolveInput, settings: SolveSettings, albedo: np.ndarray):
        self.cameras = [ph.camera for ph in inp.photos]
        self.tile = settings.tile
        self.spp0, self.seed0 = settings.spp, settings.seed
        self.tile_sensors: dict[tuple[int, int], object] = {}
        self.groups: dict[tuple, int] = {}
        self.scenes = []
        self.params = []
        self.where: list[tuple[int, int]] = []
        cams: dict[int, list] = {}
        firsts: dict[int, PhotoInput] = {}
        for ph in inp.photos:
            g = self.groups.setdefault(ph.lighting.key, len(self.groups))
            cams.setdefault(g, []).append(ph.camera)
            firsts.setdefault(g, ph)
            self.where.append((g, len(cams[g]) - 1))
        mi = msc._mi()
        from solve import brdf

        for g in range(len(self.groups)):
            light = firsts[g].lighting
            d = msc.scene_dict(
                shapes={SHAPE_ID: brdf.mesh_dict(inp.mesh_path, albedo=albedo,
                                                 filter_type=settings.filter_type,
                                                 materials=inp.materials or None,
                                                 material_map=inp.material_map)},
                cameras=cams[g], env=light.env, sun=light.sun, max_depth=settings.max_depth,
                spp=settings.spp, seed=settings.seed, integrator=self.integrator(settings))
            sc = msc.load_scene(d)
            self.scenes.append(sc)
            self.params.append(mi.traverse(sc))
        self.mi = mi
        self.integrators: dict[int, object] = {}

    def integrator(self, settings: SolveSettings) -> dict | None:
        """The path tracer, wrapped in an ``aov`` integrator with the first hit's albedo when
        the update denoises the renders (:mod:`solve.denoise`: the same samples give both)."""
        self.aov = settings.irradiance_denoise != "off" and settings.estimator == "ls"
        self.albedos: dict[int, np.ndarray] = {}
        if not self.aov:
            return None
        return {"type": "aov", "aovs": "albedo:albedo",
                "integrator": {"type": "path", "max_depth": int(settings.max_depth), "hide_emitters": False}}

    def set_albedo(self, albedo: np.ndarray) -> None:
        t = self.mi.TensorXf(np.ascontiguousarray(albedo, dtype=np.float32))
        for p in self.params:
            p[TEXTURE_KEY] = t
            p.update()

    def set_lobe(self, params) -> None:
        """Change a single parametric material's lobe (solve.brdf.LobeParams) in place."""
        for p in self.params:
            for k in ("retro", "forward", "retro_exponent", "forward_exponent"):
                key = f"{SHAPE_ID}.bsdf.{k}"
                if key not in p:
                    raise msc.SceneError("set_lobe: the scene's BSDF is not one parametric lobe")
                p[key] = float(getattr(params, k))
            p.update()

    def render(self, k: int, spp: int, seed: int, passes: int, max_depth: int | None = None) -> np.ndarray:
        """(H, W, 3) float32 render of photo k (tile by tile when it is larger than a tile);
        ``max_depth``: another path length than the scenes' (2: direct light only)."""
        g, s = self.where[k]
        integ = None
        if max_depth is not None:
            integ = self.integrators.get(max_depth)
            if integ is None:
                integ = self.integrators[max_depth] = self.mi.load_dict({"type": "path", "max_depth": max_depth})
        cam = self.cameras[k]
        tiles = photo_tiles(cam.width, cam.height, self.tile)
        nc = 6 if self.aov and integ is None else 3  # RGB (and the albedo AOV, kept in self.albedos[k])
        if len(tiles) == 1:
            img = msc.render(self.scenes[g], sensor=s, spp=spp, seed=seed, passes=passes, channels=nc,
                             integrator=integ)
            return self._split(k, img)
        out = np.empty((cam.height, cam.width, nc), dtype=np.float32)
        size = (max(w for _, _, w, _ in tiles), max(h for _, _, _, h in tiles))
        for t, (x0, y0, w, h) in enumerate(tiles):
            rx, ry, _, _ = rw = render_window((x0, y0, w, h), size, cam.width, cam.height)
            sensor = self.tile_sensors.get((k, t))
            if sensor is None:  # one size per photo: one compiled kernel for all its tiles
                sensor = self.mi.load_dict(tile_sensor_dict(cam, rw, spp=self.spp0, seed=self.seed0))
                self.tile_sensors[(k, t)] = sensor
            # an independent seed per tile: the same seed would repeat one noise pattern
            tseed = seed + MAX_SEED * (t + 1)
            img = msc.render(self.scenes[g], sensor=sensor, spp=spp, seed=tseed, passes=passes, channels=nc,
                             integrator=integ)
            out[y0:y0 + h, x0:x0 + w] = img[y0 - ry:y0 - ry + h, x0 - rx:x0 - rx + w]
        return self._split(k, out)

    def _split(self, k: int, img: np.ndarray) -> np.ndarray:
        """The render's RGB; with the albedo AOV, its last three channels go to ``albedos[k]``."""
        if img.shape[-1] > 3:
            self.albedos[k] = np.ascontiguousarray(img[..., -3:]).reshape(-1, 3)
        return np.ascontiguousarray(img[..., :3])


def _residual(pp: PreparedPhoto, R: np.ndarray, r_ok: np.ndarray) -> float:
    m = pp.pixel_full & r_ok
    if not m.any():
        return float("nan")
    P = pp.values[m].astype(np.float64)
    Rm = R[m].astype(np.float64)
    if pp.channel_ok is not None:
        Rm = Rm * pp.channel_ok[m]
    return float(np.sum(np.abs(P - Rm)) / max(np.sum(np.abs(P)), 1e-30))


def _photo_norm(pp: PreparedPhoto, R: np.ndarray, r_ok: np.ndarray) -> float:
    """n_k: the photo's mean rendered luminance over the pixels that see the mesh."""
    m = r_ok & pp.pixel_seen
    return float(np.mean(R[m] @ REC709_LUMINANCE)) if m.any() else 1.0


def _ratio_update(rho: np.ndarray, prepared: list[PreparedPhoto], renders: list[np.ndarray],
                  r_oks: list[np.ndarray], estimator: str) -> tuple[np.ndarray, np.ndarray]:
    """ρ ← clip(ρ × ratio, 0, 1) with the "pooled" or "pixel" ratio (module docstring);
    returns the new ρ and the mask of updated texels."""
    n_tex = rho.shape[0]
    num = np.zeros((n_tex, 3))
    den = np.zeros((n_tex, 3))
    wsum = np.zeros(n_tex)
    for pp, R, r_ok in zip(prepared, renders, r_oks):
        fp = pp.footprint
        R = np.asarray(R, dtype=np.float64)
        scale = r_ok[fp.pixel].astype(np.float64)
        W = fp.texel_weight(scale)
        wsum += W
        if estimator == "pooled":
            norm = _photo_norm(pp, R, r_ok)
            num += fp.texel_sum(pp.values, scale) / norm
            den += fp.texel_sum(R, scale) / norm
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(r_ok[:, None], pp.values / R, 0.0)
            num += fp.texel_sum(ratio, scale)
            den += W[:, None]
    upd = (wsum > 0) & np.all(den > 0, axis=1)
    new = rho.copy()
    new[upd] = np.clip(rho[upd] * num[upd] / den[upd], 0.0, 1.0)
    return new, upd


def _response_irradiance(pp: PreparedPhoto, R: np.ndarray, mix: np.ndarray) -> np.ndarray:
    """e over each pixel's response: the box render's irradiance R / (C ρ), averaged over the
    response's pixel-level kernel (the irradiance is smooth next to the albedo), over the pixels
    where it is known."""
    H, W = pp.photo.camera.height, pp.photo.camera.width
    known = mix > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.where(known, R / mix, 0.0)
    num = pp.response.downsample(e.reshape(H, W), 1)  # type: ignore[attr-defined]
    den = pp.response.downsample(known.reshape(H, W).astype(np.float64), 1)  # type: ignore[attr-defined]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, num / den, 0.0).ravel()


def photo_maps(prepared: list[PreparedPhoto], renders: list[np.ndarray],
               valid: list[np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Each photo's (H, W, 3) float32 residual map (photo − render on pixels that see the mesh,
    are usable and rendered validly; NaN elsewhere) and its final render, for the solve's
    outputs. Used by the monolithic and the voxel solve alike."""
    residual_maps, out_renders = [], []
    for pp, R, ok in zip(prepared, renders, valid):
        H, W = pp.photo.camera.height, pp.photo.camera.width
        m = pp.pixel_seen & pp.pixel_ok & ok
        diff = np.where(m[:, None], pp.values - R, np.nan)
        residual_maps.append(diff.reshape(H, W, 3).astype(np.float32))
        out_renders.append(R.reshape(H, W, 3).astype(np.float32))
    return residual_maps, out_renders


def solve_timings(prepared: list[PreparedPhoto], history: list[dict], t_all: float, build_s: float) -> dict:
    """The solve.json ``timings`` both solves share: total, per-photo ray casting and splat,
    the scene build, the mean render and the mean iteration (the final render excluded)."""
    all_render = [t for h in history for t in h["render_s"]]
    its = [h["seconds"] for h in history if not h.get("final")]
    return {
        "total_s": time.perf_counter() - t_all,
        "raycast_s": [pp.raycast_s for pp in prepared],
        "splat_s": [pp.splat_s for pp in prepared],
        "scene_build_s": build_s,
        "render_mean_s": float(np.mean(all_render)) if all_render else None,
        "iteration_mean_s": float(np.mean(its)) if its else None,
    }


def windowed_renders(prepared: list[PreparedPhoto], rho: np.ndarray, renders: list[np.ndarray],
                     history: list[deque], spp: int, split: bool) -> list[np.ndarray]:
    """The renders the "ls" update sees (:attr:`SolveSettings.irradiance_window`): each photo's
    remaining irradiance I = (R − direct) / mix of this iteration's render is appended to
    ``history[k]`` (a deque of the window's length, with its ``spp`` as weight), and the update
    gets direct + mean(I) · mix, re-lit by the current ``rho``. A window of 1 gives the renders
    back as they are. Used by the monolithic and the voxel solve alike."""
    out = []
    for k, pp in enumerate(prepared):
        if history[k].maxlen is not None and history[k].maxlen <= 1:
            out.append(renders[k])
            continue
        direct, mix = _first_bounce(pp, rho, split)
        with np.errstate(divide="ignore", invalid="ignore"):
            irr = np.where(mix > 0, (renders[k] - direct) / mix, 0.0)
        history[k].append((irr, spp))
        wsum = sum(w for _, w in history[k])
        mean_irr = sum(w * e for e, w in history[k]) / wsum
        out.append(np.where(mix > 0, direct + mean_irr * mix, renders[k]))
    return out


def _first_bounce(pp: PreparedPhoto, rho: np.ndarray, sun_split: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(direct, mix), each (P, 3) float64, of photo ``pp`` under albedo ``rho`` ((H·W, 3)): the
    sun's direct term Σ_t ρ_t E_sun d_pt of the sun split (0 without it) and the albedo mix
    Σ_t c_pt ρ_t of the coverage. A render R then splits as R = direct + I · mix, I the pixel's
    remaining irradiance (sky and inter-reflection), nearly independent of ρ near the fixed point."""
    cov = pp.coverage
    n_pix = len(pp.values)
    mix = np.stack([np.bincount(cov.pixel, weights=cov.weight * rho[cov.texel, c], minlength=n_pix)
                    for c in range(3)], axis=1)
    direct = np.zeros_like(mix)
    if sun_split and pp.sun_share is not None:
        e = pp.photo.lighting.sun.irradiance  # type: ignore[union-attr]
        for c in range(3):
            direct[:, c] = np.bincount(cov.pixel, weights=pp.sun_share * e[c] * rho[cov.texel, c], minlength=n_pix)
    return direct, mix


def _ls_update(rho: np.ndarray, prepared: list[PreparedPhoto], renders: list[np.ndarray],
               r_oks: list[np.ndarray], damping: float, smoothing: float = 0.0,
               pairs: tuple[np.ndarray, np.ndarray] | None = None, evidence: np.ndarray | None = None,
               low_evidence: float = 0.0, sun_split: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The footprint least-squares update (estimator "ls"; see the module docstring).

    Each rendered pixel is modelled as R_p = e_p · Σ_t c_pt ρ_t: c_pt the share of the pixel's
    sub-rays on texel t (:attr:`PreparedPhoto.coverage`), e_p = R_p / Σ_t c_pt ρ_t its
    irradiance/π under the current ρ (direct + inter-reflected, held fixed for the step). The
    new ρ solves, per channel, the weighted normal equations

        Σ_p (w_p/n_k) c_pt (P_p − e_p Σ_s c_ps ρ_s) = 0  for every seen texel t,

    i.e. (Cᵀ diag(w·e/n) C + λ D) ρ = Cᵀ (w/n · P) + λ D ρ_old, a sparse symmetric positive
    definite system (scipy's conjugate gradients, Jacobi preconditioner). w_p is the pixel's
    mean ray weight (cos × falloffs × validity), n_k the photo's mean rendered luminance.
    On a pixel that sees one texel this is exactly the pooled ratio Σw·P / Σw·R; on a pixel
    that straddles texels the residual goes to the texels in proportion to their shares, so a
    texel that owns 10% of its pixels converges in one step, where the ratio update moves it
    by ≈10% of its error per iteration. λ D (D = λ × the median diagonal, ``damping``) keeps
    texels with almost no evidence near their previous value instead of amplifying noise.

    Returns the new ρ (clipped to [LS_FLOOR, 1]) and the mask of updated texels.
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import cg

    n_tex = rho.shape[0]
    # the system lives on the texels some photo covers (sorted atlas ids): its size is bounded
    # by the photos' footprints, not by the atlas (a 16k² atlas has 268 M texels)
    tex = np.unique(np.concatenate([pp.coverage.texel for pp in prepared]
                                   + [pp.coverage_model.texel for pp in prepared
                                      if pp.coverage_model is not None])) if prepared \
        else np.zeros(0, dtype=np.int64)
    n = len(tex)
    rho_c = rho[tex]
    Ms = [None, None, None]
    bs = [np.zeros(n) for _ in range(3)]
    for pp, R, r_ok in zip(prepared, renders, r_oks):
        cov, fp = pp.coverage, pp.footprint
        cm = cov if pp.coverage_model is None else pp.coverage_model  # pixel response: the model's coverage
        n_pix = len(pp.values)
        wsum = np.bincount(fp.pixel, weights=fp.weight * r_ok[fp.pixel], minlength=n_pix)
        csum = np.bincount(cm.pixel, weights=cm.weight, minlength=n_pix)
        with np.errstate(divide="ignore", invalid="ignore"):
            w_p = np.where(csum > 0, wsum / csum, 0.0)
        if cm is not cov:  # pixel response: a pixel whose response reaches off the mesh is not modelled
            w_p = np.where(csum > 1 - 1e-6, w_p, 0.0)
        norm = _photo_norm(pp, R, r_ok)
        C = sp.csr_matrix((cm.weight.astype(np.float64), (cm.pixel, np.searchsorted(tex, cm.texel))),
                          shape=(n_pix, n))
        Cb = C if cm is cov else sp.csr_matrix((cov.weight.astype(np.float64),
                                                (cov.pixel, np.searchsorted(tex, cov.texel))), shape=(n_pix, n))
        w_all = w_p
        split = sun_split and pp.sun_share is not None and cm is cov
        if split:
            col = np.searchsorted(tex, cov.texel)
            sun_e = pp.photo.lighting.sun.irradiance  # type: ignore[union-attr]
        for c in range(3):
            w_p = w_all if pp.channel_ok is None else w_all * pp.channel_ok[:, c]  # measured channels only
            mix = Cb @ rho_c[:, c]
            if split:  # R_p = Σ_t ρ_t (E_sun d_pt + c_pt I_p): the sun exact per sub-ray, the rest per pixel
                dsun = pp.sun_share.astype(np.float64) * sun_e[c]  # type: ignore[union-attr]
                direct = np.bincount(cov.pixel, weights=dsun * rho_c[col, c], minlength=n_pix)
                with np.errstate(divide="ignore", invalid="ignore"):
                    ind = np.where(mix > 0, np.maximum(R[:, c] - direct, 0.0) / mix, 0.0)
                    model = direct + ind * mix
                    q = np.where((mix > 0) & (w_p > 0) & (model > 0), w_p / (norm * model / mix), 0.0)
                A = sp.csr_matrix((dsun + cov.weight * ind[cov.pixel], (cov.pixel, col)), shape=(n_pix, n))
                Mc = (A.T.multiply(q)) @ A
                Ms[c] = Mc if Ms[c] is None else Ms[c] + Mc
                bs[c] += A.T @ (q * pp.values[:, c])
                continue
            with np.errstate(divide="ignore", invalid="ignore"):
                e = np.where((mix > 0) & (w_p > 0), R[:, c] / mix, 0.0)
            if cm is not cov:  # pixel response: the irradiance over the response (R is box-filtered)
                e = _response_irradiance(pp, R[:, c], mix) * (w_p > 0)
            Mc = (C.T.multiply(w_p * e / norm)) @ C
            Ms[c] = Mc if Ms[c] is None else Ms[c] + Mc
            bs[c] += C.T @ (w_p * pp.values[:, c] / norm)
    new = rho.copy()
    upd = np.zeros(n_tex, dtype=bool)
    if n == 0:
        return new, upd
    diag = np.stack([M.diagonal() for M in Ms], axis=1)
    upd_c = np.all(diag > 0, axis=1)
    upd[tex[upd_c]] = True
    if not upd_c.any():
        return new, upd
    idx = np.flatnonzero(upd_c)  # compact positions, in atlas order
    prior = smoothing > 0 and pairs is not None and len(pairs[0]) > 0
    if prior:
        from solve.smooth import membrane

        pos = np.full(n, -1)
        pos[idx] = np.arange(len(idx))

        def compact(t: np.ndarray) -> np.ndarray:
            j = np.minimum(np.searchsorted(tex, t), n - 1)
            return np.where(tex[j] == t, pos[j], -1)

        pa, pb = compact(pairs[0]), compact(pairs[1])
        k = (pa >= 0) & (pb >= 0)
        pa, pb = pa[k], pb[k]
    for c in range(3):
        A = Ms[c].tocsr()[idx][:, idx]
        d = diag[idx, c]
        lam = damping * float(np.median(d))
        A = A + sp.diags(np.full(len(idx), lam))
        if prior:  # the (confidence-aware) membrane prior
            L = membrane(pa, pb, len(idx), float(np.median(d)), smoothing,
                         None if evidence is None else evidence[tex[idx]], low=low_evidence)
            A = A + L
            d = d + L.diagonal()
        rhs = bs[c][idx] + lam * rho_c[idx, c]
        pre = sp.diags(1.0 / (d + lam))
        x, _ = cg(A, rhs, x0=rho_c[idx, c], M=pre, rtol=1e-7, maxiter=1000)
        # a small floor, not 0: a texel rendered black says nothing about its irradiance, so
        # it could never come back
        new[tex[idx], c] = np.clip(x, LS_FLOOR, 1.0)
    return new, upd


def _surface_pairs(prepared: list[PreparedPhoto], tw: int, th: int) -> tuple[np.ndarray, np.ndarray]:
    """The smoothness prior's texel pairs from the photos' :class:`TexelGeometry` (or, for
    photos prepared elsewhere without it, :func:`solve.smooth.surface_neighbours` of their rays)."""
    if any(pp.geometry is None for pp in prepared):
        from solve.smooth import surface_neighbours

        return surface_neighbours([pp.hits for pp in prepared], tw, th)
    geo = TexelGeometry(tw, th)
    for pp in prepared:
        assert pp.geometry is not None
        geo.merge(pp.geometry)
    return geo.neighbours()


def stop_rule(s: SolveSettings, it: int, change: float, residual: float, history: list[dict]) -> str | None:
    """Why the iteration stops after iteration ``it`` (its record is ``history[-1]``), or None:
    past the warm-up and ``min_iterations``, ρ changed less than ``tol_change``, or the residual
    stopped improving by ``residual_tol``. Shared by :func:`solve_albedo` and the voxel solve."""
    if it + 1 < max(s.min_iterations, s.warmup_iterations + 1):
        return None
    if change < s.tol_change:
        return f"relative change {change:.2e} < {s.tol_change:g}"
    if len(history) >= 2 and np.isfinite(residual) and residual > history[-2]["residual"] * (1 - s.residual_tol):
        return "residual stopped improving"
    return None


def prepare_photos(inp: SolveInput, settings: SolveSettings, prepared: list[PreparedPhoto] | None = None,
                   note: Callable[[str, dict], None] | None = None) -> tuple[list[PreparedPhoto], np.ndarray]:
    """Every photo's geometry pass (or ``prepared``, from an earlier call) and each texel's
    confidence, Σ of its ray weights over all photos ((H·W,) float); ``note("prepare", …)`` per photo.
    Shared by :func:`solve_albedo` and the voxel solve (:mod:`solve.distributed`)."""
    if any(ph.image is None for ph in inp.photos):
        raise msc.SceneError(f"{inp.path}: photos were not loaded (load_scene_json(load_images=True))")
    if prepared is None:
        prepared = []
        for ph in inp.photos:
            if note is not None:
                note("prepare", {"photo": ph.index, "n": len(inp.photos)})
            prepared.append(prepare_photo(inp, ph, settings))
    tw, th = inp.texture_size
    conf = np.zeros(tw * th)
    for pp in prepared:
        conf += pp.footprint.texel_weight()
    return prepared, conf


# -- the indirect prediction (issue 15: convergence of the inter-reflection fixed point) ---------------
#: the neighbourhood of the indirect prediction: a grid of this many cells along the scene's longest
#: side, smoothed by a Gaussian of INDIRECT_SIGMA cells (what a texel's hemisphere mostly sees)
INDIRECT_GRID = 16
INDIRECT_SIGMA = 1.0
#: safeguards: the neighbourhood's albedo ratio and a texel's correction factor are clipped to
#: [1/INDIRECT_CLIP, INDIRECT_CLIP] (far from the fixed point the prediction only has to point the way)
INDIRECT_CLIP = 2.0


class Neighbourhood:
    """How the albedo a texel's surroundings reflect changes between two albedo states.

    The texels' mean hit points (:class:`solve.splat.TexelGeometry` of every photo) are binned
    into a grid of :data:`INDIRECT_GRID` cells along the scene's longest side; a state's per-cell
    mean albedo is smoothed by a Gaussian of :data:`INDIRECT_SIGMA` cells. :meth:`ratio` is then,
    per texel and channel, smoothed(ρ_new) / smoothed(ρ_old) at its cell: the factor by which the
    light inter-reflected onto it scales to first order (one bounce off its surroundings). Texels
    without a hit point (never seen) get the ratio of all seen texels.
    """

    def __init__(self, prepared: list[PreparedPhoto], n_tex: int, grid: int = INDIRECT_GRID,
                 sigma: float = INDIRECT_SIGMA):
        tw = th = 0
        geo = None
        for pp in prepared:
            if pp.geometry is None:
                continue
            if geo is None:
                tw, th = pp.geometry.width, pp.geometry.height
                geo = TexelGeometry(tw, th)
            geo.merge(pp.geometry)
        self.n_tex, self.sigma = n_tex, float(sigma)
        if geo is None or len(geo.keys) == 0:
            self.texels = np.zeros(0, dtype=np.int64)
            self.cells = np.zeros(0, dtype=np.int64)
            self.shape = (1, 1, 1)
            return
        pos = geo.sums[:, :3] / np.maximum(geo.sums[:, 6:7], 1)
        lo, hi = pos.min(axis=0), pos.max(axis=0)
        step = max(float((hi - lo).max()), 1e-9) / grid
        ijk = np.minimum(((pos - lo) / step).astype(np.int64), grid - 1)
        self.shape = tuple(int(v) for v in ijk.max(axis=0) + 1)
        self.texels = geo.keys.astype(np.int64)
        self.cells = np.ravel_multi_index(ijk.T, self.shape)
        self.count = np.bincount(self.cells, minlength=int(np.prod(self.shape))).astype(np.float64)

    def _smoothed(self, rho: np.ndarray) -> np.ndarray:
        from scipy.ndimage import gaussian_filter

        n = int(np.prod(self.shape))
        w = gaussian_filter(self.count.reshape(self.shape), self.sigma, mode="constant")
        out = np.empty((len(self.cells), 3))
        for c in range(3):
            s = np.bincount(self.cells, weights=rho[self.texels, c].astype(np.float64), minlength=n)
            s = gaussian_filter(s.reshape(self.shape), self.sigma, mode="constant")
            with np.errstate(divide="ignore", invalid="ignore"):
                out[:, c] = (s / w).ravel()[self.cells]
        return out

    def ratio(self, rho_new: np.ndarray, rho_old: np.ndarray) -> np.ndarray:
        """(n_tex, 3) float64: the neighbourhood's albedo ratio new / old per texel (clipped)."""
        g = np.ones((self.n_tex, 3))
        if len(self.texels):
            a, b = self._smoothed(rho_new), self._smoothed(rho_old)
            with np.errstate(divide="ignore", invalid="ignore"):
                gt = np.where(b > 0, a / b, 1.0)
            glob = rho_new[self.texels].astype(np.float64).mean(axis=0) / \
                np.maximum(rho_old[self.texels].astype(np.float64).mean(axis=0), 1e-30)
            g[:] = glob
            g[self.texels] = np.where(np.isfinite(gt), gt, glob)
        return np.clip(g, 1 / INDIRECT_CLIP, INDIRECT_CLIP)


def _pixel_ratio(cov: Footprint, g: np.ndarray, n_pix: int) -> np.ndarray:
    """(P, 3): the coverage-weighted mean of the texels' ratios ``g`` ((n_tex, 3)) per pixel (1: none)."""
    cw = np.bincount(cov.pixel, weights=cov.weight, minlength=n_pix)
    gp = np.stack([np.bincount(cov.pixel, weights=cov.weight * g[cov.texel, c], minlength=n_pix)
                   for c in range(3)], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(cw[:, None] > 0, gp / cw[:, None], 1.0)


def sky_irradiance(prepared: list[PreparedPhoto], rho: np.ndarray, direct_renders: list[np.ndarray],
                   split: bool) -> list[np.ndarray]:
    """Each photo's first-bounce irradiance E_p ((P, 3) float32, 0 where the pixel sees no albedo):
    its direct-light render (max depth 2) under ``rho`` split as R₂ = direct + E · mix
    (:func:`_first_bounce`; with the sun split E is the sky's direct light, without it sky and sun).
    E does not depend on the albedo: whatever else a render's irradiance I_p holds, I_p − E_p, is
    light inter-reflected by the scene, which scales with its albedo (:func:`predict_indirect`)."""
    out = []
    for pp, R2 in zip(prepared, direct_renders):
        direct, mix = _first_bounce(pp, rho, split)
        with np.errstate(divide="ignore", invalid="ignore"):
            e = np.where(mix > 0, (R2.reshape(-1, 3) - direct) / mix, 0.0)
        out.append(np.maximum(e, 0.0).astype(np.float32))
    return out


def predict_indirect(prepared: list[PreparedPhoto], rho_old: np.ndarray, rho_step: np.ndarray,
                     upd_renders: list[np.ndarray], r_oks: list[np.ndarray], sky: list[np.ndarray],
                     hood: Neighbourhood, split: bool, updated: np.ndarray,
                     passes: int = 6) -> tuple[np.ndarray, dict]:
    """Correct an update for the change of the light it inter-reflects (issue 15).

    The update (``rho_step``, from ``rho_old`` and the renders ``upd_renders`` it saw) holds each
    pixel's irradiance I_p (sky and inter-reflection) fixed, so a texel lit mostly by
    inter-reflection converges only at the inter-reflection's rate (an albedo too dark makes the
    surroundings light it too little, so the next update overshoots, and so on). Here
    I_p = E_p + (I_p − E_p): the first bounce E_p (:func:`sky_irradiance`) does not depend on ρ,
    the inter-reflected rest scales with the albedo of what the texel sees, predicted by the
    neighbourhood's ratio g (:class:`Neighbourhood`) of the new state to the old. Each texel's
    update is then rescaled by D_t / D'_t, its update's weighted model irradiance under the old
    I_p over that under the predicted I'_p = E_p + (I_p − E_p)·g_p (the ls update's pooled form:
    exact on a pixel that sees one texel), and g re-evaluated at the corrected state, ``passes``
    times. No render is added; near the fixed point g → 1 and the correction vanishes, so the
    converged albedo and its noise are the plain update's.

    Returns the corrected albedo ((n_tex, 3), STATE_DTYPE, only ``updated`` texels changed) and
    {"indirect_share": the mean I−E share of I over the pixels, "gain": median |g − 1|}.
    """
    n_tex = rho_old.shape[0]
    old = rho_old.astype(np.float64)
    # per photo: the coverage entries' weights (the ls update's w_p / n_k on each pixel's share)
    terms = []
    share_num = share_den = 0.0
    for pp, R, r_ok, E in zip(prepared, upd_renders, r_oks, sky):
        cov, fp = pp.coverage, pp.footprint
        n_pix = len(pp.values)
        wsum = np.bincount(fp.pixel, weights=fp.weight * r_ok[fp.pixel], minlength=n_pix)
        csum = np.bincount(cov.pixel, weights=cov.weight, minlength=n_pix)
        with np.errstate(divide="ignore", invalid="ignore"):
            w_p = np.where(csum > 0, wsum / csum, 0.0) / _photo_norm(pp, R, r_ok)
        direct, mix = _first_bounce(pp, old, split)
        with np.errstate(divide="ignore", invalid="ignore"):
            irr = np.where(mix > 0, (R.reshape(-1, 3) - direct) / mix, 0.0)
        ind = np.maximum(irr - E, 0.0)
        m = w_p > 0
        with np.errstate(divide="ignore", invalid="ignore"):  # all the pixel's irradiance, the sun's included
            total = np.where(mix > 0, R.reshape(-1, 3) / mix, 0.0)
        share_num += float(np.sum(ind[m]))
        share_den += float(np.sum(np.maximum(total[m], 0.0)))
        dsun = None
        if split and pp.sun_share is not None:
            dsun = pp.sun_share.astype(np.float64)[:, None] * np.asarray(pp.photo.lighting.sun.irradiance)[None, :]  # type: ignore[union-attr]
        terms.append((cov, w_p, irr, ind, dsun, n_pix))

    def denominators(g: np.ndarray | None) -> np.ndarray:
        den = np.zeros((n_tex, 3))
        for cov, w_p, irr, ind, dsun, n_pix in terms:
            i_p = irr if g is None else irr + ind * (_pixel_ratio(cov, g, n_pix) - 1.0)
            e = cov.weight[:, None] * i_p[cov.pixel] + (dsun if dsun is not None else 0.0)
            for c in range(3):
                den[:, c] += np.bincount(cov.texel, weights=w_p[cov.pixel] * e[:, c], minlength=n_tex)
        return den

    share = share_num / share_den if share_den > 0 else 0.0
    d0 = denominators(None)
    step = rho_step.astype(np.float64)
    cur = step
    gain = 0.0
    # the corrected state is itself a fixed point, cur = step · k(g(cur)), as slow as the loop's
    # own where a texel lights itself: damped (half steps in log ρ), which contracts it by
    # |1 − (1 + d)/2| a pass where the plain one contracts by d = d ln k / d ln g ∈ (−2, 0]
    for _ in range(max(1, passes)):
        g = hood.ratio(cur, old)
        d1 = denominators(g)
        with np.errstate(divide="ignore", invalid="ignore"):
            k = np.where((d0 > 0) & (d1 > 0), d0 / d1, 1.0)
        k = np.clip(k, 1 / INDIRECT_CLIP, INDIRECT_CLIP)
        target = np.clip(step * k, LS_FLOOR, 1.0)
        nxt = cur.copy()
        nxt[updated] = np.sqrt(cur[updated] * target[updated])
        cur = nxt
        gain = float(np.median(np.abs(g[updated] - 1.0))) if updated.any() else 0.0
    return cur.astype(STATE_DTYPE), {"indirect_share": share, "gain": gain}


def solve_albedo(inp: SolveInput, settings: SolveSettings | None = None, *,
                 progress: Callable[[str, dict], None] | None = None,
                 prepared: list[PreparedPhoto] | None = None,
                 initial: np.ndarray | None = None) -> SolveResult:
    """Run the iteration (module docstring) on a validated scene.

    Parameters
    ----------
    inp : SolveInput from :func:`solve.io.load_scene_json` (images loaded)
    settings : SolveSettings
    progress : callable(event, info), optional — events "prepare" (photo), "render"
        (iteration, photo), "iteration" (the iteration's record)
    prepared : geometry passes from an earlier call with the same geometry settings
    initial : (H, W, 3) or (H·W, 3) albedo to start from instead of ``init_albedo`` (a warm
        start: solve.fit_lobe's later rounds)

    Returns
    -------
    SolveResult
    """
    from solve.variant import variant_info

    s = settings or SolveSettings()
    note = progress or (lambda ev, info: None)
    msc._mi()
    t_all = time.perf_counter()
    tw, th = inp.texture_size
    n_tex = tw * th
    prepared, conf = prepare_photos(inp, s, prepared, note)
    if s.estimator != "ls" and any(pp.channel_ok is not None for pp in prepared):  # mosaic photos
        raise msc.SceneError(f"{inp.path}: photos with unmeasured (NaN) channels need the ls estimator, "
                             f"not {s.estimator!r}")
    seen = conf > 0
    # the sun split's direct term is ρ·cosθ·V·E/π: a diffuse scene only (photos prepared for
    # another scene may carry it: it is ignored then)
    split = s.sun_split and _diffuse(inp)
    pairs = None
    if s.estimator == "ls" and (s.ls_smoothing > 0 or s.irradiance_denoise == "smooth"):
        pairs = _surface_pairs(prepared, tw, th)
    n_back = sum(pp.back_faces[0] for pp in prepared)
    n_hit = sum(pp.back_faces[1] for pp in prepared)
    back = n_back / n_hit if n_hit else 0.0
    stages = {"geometry": peak_rss_bytes()}
    if not seen.any():
        why = f": {back_face_message(back)}" if back > BACK_FACE_WARN else " (check the cameras and masks)"
        raise msc.SceneError(f"{inp.path}: no photo sees the mesh{why}")
    warnings = [f"most of what the photos see is the mesh's back: {back_face_message(back)}"] \
        if back > BACK_FACE_WARN else []

    rho = np.full((n_tex, 3), s.init_albedo, dtype=STATE_DTYPE)
    if initial is not None:
        rho = np.clip(np.asarray(initial, STATE_DTYPE).reshape(n_tex, 3), LS_FLOOR, 1.0)
    t_r0 = time.perf_counter()
    renderer = _Renderer(inp, s, np.asarray(rho.reshape(th, tw, 3), dtype=np.float32))
    build_s = time.perf_counter() - t_r0
    stages["scene_build"] = peak_rss_bytes()
    history: list[dict] = []
    stop_reason = "max_iterations"
    converged = False
    n = len(prepared)
    renders: list[np.ndarray] = [np.zeros((0, 3))] * n
    r_oks: list[np.ndarray] = [np.zeros(0, dtype=bool)] * n

    def render_all(it: int, final: bool) -> tuple[list[float], list[float]]:
        """Render every photo with the current ρ; return residuals and render times."""
        render_s, res = [], []
        spp = s.spp if final or it >= s.warmup_iterations else max(4, s.spp // 4)
        for k, pp in enumerate(prepared):
            note("render", {"iteration": it, "photo": k, "n": n, "final": final})
            t0 = time.perf_counter()
            # an independent sampler seed per iteration and photo (decorrelated noise)
            seed = (s.seed * 977 + it * n + k) % MAX_SEED
            R = renderer.render(k, spp, seed, s.passes).reshape(-1, 3)
            render_s.append(time.perf_counter() - t0)
            r_ok = render_valid(R, pp.pixel_seen, s.weights.noise_floor)
            renders[k], r_oks[k] = R, r_ok
            res.append(_residual(pp, R, r_ok))
        return res, render_s

    def mean_res(res: list[float]) -> float:
        return float(np.nanmean(res)) if np.any(np.isfinite(res)) else float("nan")

    # only the last ``average_last`` iterates can be averaged: keep no more, and only their
    # seen texels (the unseen ones are a fill of the seen ones, recomputed at the end)
    iterates: deque[np.ndarray] = deque(maxlen=max(1, s.average_last))
    seen_idx = np.flatnonzero(seen)
    irr_hist: list[deque] = [deque(maxlen=max(1, s.irradiance_window)) for _ in prepared]
    # the indirect prediction: the first-bounce irradiance from one direct-light render (max depth 2)
    sky, hood, direct_s, pinfo = None, None, 0.0, {}
    if s.indirect_predict and s.estimator == "ls" and (s.max_depth > 2 or s.max_depth == -1):
        t0 = time.perf_counter()
        spp_d = max(4, s.spp // 4)  # its noise enters the prediction × (g − 1) only, → 0 at the fixed point
        r2 = []
        for k, pp in enumerate(prepared):
            note("render", {"iteration": -1, "photo": k, "n": n, "final": False})
            r2.append(renderer.render(k, spp_d, (s.seed * 977 + MAX_SEED // 2 + k) % MAX_SEED, s.passes,
                                      max_depth=2).reshape(-1, 3))
        sky = sky_irradiance(prepared, rho, r2, split)
        del r2
        hood = Neighbourhood(prepared, n_tex)
        direct_s = time.perf_counter() - t0
    for it in range(s.iterations):
        t_it = time.perf_counter()
        res, render_s = render_all(it, False)
        t1 = time.perf_counter()
        if s.estimator == "ls":
            spp_it = s.spp if it >= s.warmup_iterations else max(4, s.spp // 4)
            upd_in = renders  # solve.denoise: each render's irradiance pooled per texel (the outputs keep R)
            if s.irradiance_denoise != "off":
                upd_in = denoise_renders(prepared, renders, [renderer.albedos[k] for k in range(n)], r_oks,
                                         pairs, s.irradiance_denoise, s.irradiance_smoothing)
            upd_renders = windowed_renders(prepared, rho, upd_in, irr_hist, spp_it, split)
            new, upd = _ls_update(rho, prepared, upd_renders, r_oks, s.ls_damping, s.ls_smoothing,
                                  pairs, conf, s.ls_low_evidence, split)
            if sky is not None and hood is not None:
                new, pinfo = predict_indirect(prepared, rho, new, upd_renders, r_oks, sky, hood, split, upd)
        else:
            new, upd = _ratio_update(rho, prepared, renders, r_oks, s.estimator)
        # unseen texels: a smooth guess from the seen ones, so they inter-reflect plausibly
        new = push_pull_fill(new.reshape(th, tw, 3), upd.reshape(th, tw), inplace=True).reshape(-1, 3)
        change = float(np.sum(np.abs(new[upd] - rho[upd])) / max(np.sum(rho[upd]), 1e-30))
        rho = new
        iterates.append(rho[seen_idx])
        residual = mean_res(res)
        rec = {"iteration": it, "residual": residual, "residual_per_photo": res, "change": change,
               "spp": s.spp if it >= s.warmup_iterations else max(4, s.spp // 4),
               "updated_texels": int(upd.sum()), "render_s": render_s,
               "update_s": time.perf_counter() - t1, "seconds": time.perf_counter() - t_it,
               "peak_rss_bytes": peak_rss_bytes()}
        if sky is not None and s.estimator == "ls":
            rec["indirect"] = pinfo
        history.append(rec)
        note("iteration", rec)
        why = stop_rule(s, it, change, residual, history)
        if why is not None:
            stop_reason, converged = why, True
            break
        renderer.set_albedo(rho.reshape(th, tw, 3))
    averaged = 1
    if stop_reason == "residual stopped improving" and s.average_last > 1:
        averaged = min(s.average_last, len(iterates))
        rho = rho.copy()
        rho[seen_idx] = np.mean(list(iterates)[-averaged:], axis=0, dtype=np.float64)
        if averaged > 1:  # the unseen texels: a fill of the averaged seen ones
            rho = push_pull_fill(rho.reshape(th, tw, 3), seen.reshape(th, tw), inplace=True).reshape(-1, 3)
    if history:
        history[-1]["averaged_iterates"] = averaged
    renderer.set_albedo(rho.reshape(th, tw, 3))
    if s.final_render:
        t_it = time.perf_counter()
        res, render_s = render_all(len(history), True)
        history.append({"iteration": len(history), "final": True, "residual": mean_res(res),
                        "residual_per_photo": res, "render_s": render_s,
                        "seconds": time.perf_counter() - t_it, "peak_rss_bytes": peak_rss_bytes()})
        note("iteration", history[-1])

    residual_maps, out_renders = photo_maps(prepared, renders, r_oks)
    albedo = rho.reshape(th, tw, 3).astype(np.float32, copy=False)
    timings = solve_timings(prepared, history, t_all, build_s)
    timings["direct_render_s"] = direct_s  # the indirect prediction's direct-light render (0: none)
    final_res = history[-1]["residual"] if history and history[-1].get("final") else None
    stages["iterations"] = max([h.get("peak_rss_bytes", 0) for h in history if not h.get("final")],
                               default=stages["scene_build"])
    stages["final"] = peak_rss_bytes()
    n_pix = sum(len(pp.values) for pp in prepared)
    kept = sum(pp.nbytes for pp in prepared)
    fp_bytes = sum(pp.footprint.nbytes + pp.coverage.weight.nbytes for pp in prepared)
    memory = {"peak_rss_bytes": stages["final"], "stages_peak_rss_bytes": stages, "rss_bytes": rss_bytes(),
              "photo_pixels": n_pix, "tiles": [pp.tiles for pp in prepared], "tile": s.tile,
              "footprint_bytes": fp_bytes, "footprint_bytes_per_pixel": fp_bytes / max(n_pix, 1),
              "kept_bytes_per_pixel": kept / max(n_pix, 1)}
    return SolveResult(albedo, conf.reshape(th, tw).astype(np.float32), history, s, residual_maps,
                       out_renders, timings, variant_info(), converged, stop_reason, final_res, warnings,
                       memory)
