"""How much memory a solve will need, estimated before it starts (docs/solve.md, "Memory").

``unlight solve`` refuses a scene whose estimate exceeds the limit (``--max-memory``, else
``UNLIGHT_MAX_MEMORY``, else the memory the system reports available) with the estimate and
its largest term, instead of starting a solve that the kernel kills an hour later.

The estimate is linear in five quantities, with coefficients fitted to the peak RSS of small
solves (benchmarks/bench_solve_memory.py, a CPU ``llvm_ad_rgb`` run; the per-pixel term to
benchmarks/bench_scale.py's photo-size sweep) and rounded up, so that every measured solve
stays below its estimate::

    bytes = BASE
          + PER_TRIANGLE  · mesh triangles                           (Mitsuba's mesh and BVH)
          + PER_TEXEL     · texture width · height
          + PER_RAY       · max_photos (tile pixels) · S²            (S = --rays-per-pixel)
          + PER_PIXEL     · Σ_photos width · height
          + PER_LANE      · max_photos (tile pixels) · spp           (one render in flight)

where a photo's tile pixels are ``min(W, tile + 2·halo) · min(H, tile + 2·halo)`` (``--tile``,
default 1024; the whole photo when it fits one tile):

- texels: the albedo and its update (float32, ``solve.iterate.STATE_DTYPE``; the last
  iterates averaged at the end), confidence, the fill's pyramid, the least-squares normal
  equations (float64, on the covered texels) and the Mitsuba bitmap;
- rays: the geometry pass of *one tile* at a time — hits (uv, normal, position, distance,
  cosine, flags), weights and falloff maps, the AOV film (issue 19: before tiling, every
  photo's rays were kept, 240 B per ray for all of them);
- pixels: what is kept per photo across iterations — the compact footprint and coverage
  (int32 indices, float32 weights: ≈ 20 B per pixel, :mod:`solve.splat`), the photo, its
  values and validity maps, the render, the final render and residual, and the update's
  sparse system while it is assembled;
- lanes: Mitsuba renders all ``tile pixels · spp`` samples of a tile at once.

Public objects
--------------
- :func:`estimate_solve_memory` → :class:`MemoryEstimate`, :func:`tile_pixels`, :func:`mesh_triangles`
- :func:`memory_limit` (``--max-memory`` / ``UNLIGHT_MAX_MEMORY`` / available), :func:`parse_size`
- :func:`format_bytes`
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from rigs.errors import UsageError

#: Python, numpy, Mitsuba's LLVM JIT and a tiny scene: 196–217 MiB measured
BASE = 256 * 2**20
#: 129–130 B per texel measured from 1024² to 4096² with the float32 albedo state
#: (benchmarks/bench_solve_memory.py --texels; 149–152 B with the float64 state before it,
#: 290–311 B before the least-squares system moved to the covered texels and the averaged
#: iterates to the seen ones): the albedo and its update (float32), Mitsuba's bitmap and the
#: tensor it is set from, the push-pull pyramid, the confidence
PER_TEXEL = 150
#: ≈ 350 B per sub-ray of the tile in flight, measured on a 1030 × 816-pixel tile at S = 2
#: (AOV film, hits, float64 boundary tests, weights and falloffs, the splat's sort keys)
PER_RAY = 400
#: the per-photo state kept across iterations and the update's transients, per photo pixel
#: (benchmarks/bench_scale.py's photo-size sweep; see docs/performance.md)
PER_PIXEL = 200
#: Mitsuba's mesh and BVH per triangle: 154 B measured from 101 k to 3.58 M triangles
#: (benchmarks/bench_scale.py's triangle sweep)
PER_TRIANGLE = 200
#: the default ``--tile`` and the halo (pixels) a tile is cast with
DEFAULT_TILE = 1024
TILE_HALO = 3
#: no growth measured from 16 to 256 spp on llvm_ad_rgb (Mitsuba loops over samples); one
#: byte per sample keeps absurd requests (65536 spp on a 100-megapixel view) visible
PER_LANE = 1


@dataclass(frozen=True)
class MemoryEstimate:
    """The estimate in bytes: ``total`` and its ``terms`` (base, texture, rays, pixels, render)."""

    total: int
    terms: dict[str, int] = field(default_factory=dict)

    def largest(self) -> str:
        """The name of the largest term other than the fixed base."""
        rest = {k: v for k, v in self.terms.items() if k != "base"}
        return max(rest, key=lambda k: rest[k]) if rest else "base"

    def describe(self) -> str:
        """``texture 3.0 GiB + rays 1.2 GiB + …`` (largest first)."""
        items = sorted(self.terms.items(), key=lambda kv: -kv[1])
        return " + ".join(f"{k} {format_bytes(v)}" for k, v in items)


def tile_pixels(width: int, height: int, tile: int | None = DEFAULT_TILE) -> int:
    """Pixels of the largest tile of a ``width`` × ``height`` photo (with its halo)."""
    w, h = int(width), int(height)
    if tile is None or (tile >= w and tile >= h):
        return w * h
    t = int(tile) + 2 * TILE_HALO
    return min(w, t) * min(h, t)


def mesh_triangles(path) -> int:
    """The face count of a PLY (its header's ``element face N``) or OBJ (its ``f`` lines);
    0 when there is no path or it cannot be read (the mesh's checks say why elsewhere)."""
    if path is None:
        return 0
    try:
        with open(path, "rb") as f:
            if str(path).lower().endswith(".ply"):
                for _ in range(200):
                    ln = f.readline()
                    if not ln or ln.strip() == b"end_header":
                        break
                    parts = ln.split()
                    if parts[:2] == [b"element", b"face"] and len(parts) == 3:
                        return int(parts[2])
                return 0
            return sum(1 for ln in f if ln.startswith(b"f "))
    except (OSError, ValueError):
        return 0


def estimate_solve_memory(inp, *, rays_per_axis: int, spp: int,
                          tile: int | None = DEFAULT_TILE) -> MemoryEstimate:
    """The peak memory of solving ``inp`` (a :class:`solve.io.SolveInput`, images need not be
    loaded: the sizes come from the cameras) with ``rays_per_axis``, ``spp`` and ``tile``."""
    tw, th = inp.texture_size
    pixels = [int(p.camera.width) * int(p.camera.height) for p in inp.photos]
    tiles = [tile_pixels(p.camera.width, p.camera.height, tile) for p in inp.photos]
    s2 = int(rays_per_axis) ** 2
    terms = {
        "base": BASE,
        "mesh": PER_TRIANGLE * mesh_triangles(getattr(inp, "mesh_path", None)),
        "texture": PER_TEXEL * tw * th,
        "rays": PER_RAY * max(tiles, default=0) * s2,
        "pixels": PER_PIXEL * sum(pixels),
        "render": PER_LANE * max(tiles, default=0) * int(spp),
    }
    return MemoryEstimate(sum(terms.values()), terms)


def format_bytes(n: float) -> str:
    """``1.5 GiB``, ``640 MiB``."""
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} B"


def parse_size(text: str, what: str = "--max-memory") -> int:
    """Bytes of ``"16G"``, ``"512M"``, ``"1.5T"``, ``"2000000000"``; UsageError otherwise."""
    raw = str(text).strip()
    mult = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}
    body = raw.upper().removesuffix("IB").removesuffix("B")
    unit = body[-1:] if body[-1:] in mult else ""
    num = body[:-1] if unit else body
    try:
        value = float(num) * mult.get(unit, 1)
    except ValueError:
        raise UsageError(f"{what}: expected a size such as 16G or 512M, got {raw!r}") from None
    if not (value > 0 and value < float(2**62)):
        raise UsageError(f"{what}: expected a positive size such as 16G, got {raw!r}")
    return int(value)


def _available_bytes() -> int | None:
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for ln in f:
                if ln.startswith("MemAvailable:"):
                    return int(ln.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def memory_limit(option: str | None) -> tuple[int | None, str]:
    """The limit in bytes and where it came from: ``--max-memory``, ``UNLIGHT_MAX_MEMORY``, or
    the memory available now (None when the system does not say)."""
    if option is not None:
        return parse_size(option, "--max-memory"), "--max-memory"
    env = os.environ.get("UNLIGHT_MAX_MEMORY", "").strip()
    if env:
        return parse_size(env, "UNLIGHT_MAX_MEMORY"), "UNLIGHT_MAX_MEMORY"
    return _available_bytes(), "the available memory"
