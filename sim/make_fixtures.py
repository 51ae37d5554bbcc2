"""Regenerate ``fixtures/sim/``: small DNG brackets of the virtual world and their ground truth.

Run ``python -m sim.make_fixtures [--out fixtures/sim]``. It renders (fresh, in a temporary
cache) shot 0 of the default schedule — structure view 0 under ``sunny-morning`` — at the
:data:`FIXTURE_SETTINGS` below, and writes

- ``structure/``: the structure camera's 5-frame "sunny" bracket (1/4000 … 1/15 s, f/8,
  ISO 100; Canon-like RGGB sensor), ``radiance.exr``, ``camera.json``, ``bracket.json``;
- ``probe/``: the probe camera's 9-frame bracket (ND 3.0 on the first three; Nikon-like BGGR),
  same files;
- ``lighting/``: ``env.exr`` (sun removed) and ``sun.json`` of that lighting;
- ``manifest.json``: the settings, the Mitsuba variant, and every file's sha256.

The DNG noise is seeded (world seed 0): re-exposing ``radiance.exr`` gives the same bytes
(tests/test_sim_fixtures.py checks this). The renders themselves are reproducible on the
same machine and Mitsuba version; elsewhere they agree within Monte Carlo noise.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

from sim.render import RenderSettings

FIXTURE_SETTINGS = RenderSettings(structure_size=(120, 80), spp=64, probe_size=(160, 120),
                                  probe_spp=16, probe_sphere_spp=256, max_depth=6,
                                  texture_px=256, env_size=(256, 128), detail="low")
DEFAULT_OUT = Path(__file__).resolve().parents[1] / "fixtures" / "sim"


def make_fixtures(out: str | Path = DEFAULT_OUT, *, seed: int = 0) -> dict:
    """Render and write the fixture set into ``out`` (replacing it); returns the manifest."""
    from rigs.atomic import atomic_write_json
    from sim.bracket_cli import write_bracket
    from sim.world import VirtualWorld
    from solve.variant import variant_info

    out = Path(out)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="unlight-fixtures-") as cache:
        world = VirtualWorld(FIXTURE_SETTINGS, seed=seed, cache_dir=cache)
        if out.exists():
            shutil.rmtree(out)
        out.mkdir(parents=True)
        write_bracket(world, "structure", 0, out / "structure")
        write_bracket(world, "probe", 0, out / "probe")
        world.lighting(0).save(out / "lighting")
    files = sorted(p for p in out.rglob("*") if p.is_file() and p.name != "manifest.json")
    manifest = {
        "made_by": "python -m sim.make_fixtures",
        "seed": seed, "shot": 0, "lighting": "sunny-morning",
        "settings": {k: (list(v) if isinstance(v, tuple) else v)
                     for k, v in FIXTURE_SETTINGS.__dict__.items()},
        "mitsuba": variant_info(),
        "seconds": round(time.perf_counter() - t0, 1),
        "files": {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files},
    }
    atomic_write_json(out / "manifest.json", manifest)
    return manifest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.make_fixtures", description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--out", default=str(DEFAULT_OUT), help="output folder (default fixtures/sim)")
    ap.add_argument("--seed", type=int, default=0, help="the virtual world's seed (default 0)")
    args = ap.parse_args(argv)
    m = make_fixtures(args.out, seed=args.seed)
    total = sum((Path(args.out) / f).stat().st_size for f in m["files"])
    print(json.dumps({"files": len(m["files"]), "bytes": total, "seconds": m["seconds"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
