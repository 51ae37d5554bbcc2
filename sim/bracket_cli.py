"""``unlight sim bracket``: one bracket of DNG (``--format jpeg``: JPEG) files of the virtual world.

Writes into ``-o/--out``::

    frame_00.dng … frame_NN.dng   the bracket (the rig's plan for that camera: "sunny" when
                                  the shot's lighting has a sun, else "cloudy")
    radiance.exr                  the ground-truth scene radiance the frames expose
    camera.json                   the camera (camera JSON, docs/conventions.md)
    bracket.json                  manifest: shot, lighting, camera, per-frame file, sha256,
                                  exposure (exact rational), f-number, ISO, ND transmittance

With ``--format jpeg`` the frames are frame_NN.jpg through sim.ldr's known tone curve, plus
truth.exr and response.json (the true inverse response); see sim/ldr.py.

Renders are cached (``--cache``, default ``~/.cache/unlight/sim``), so a second bracket of
the same shot only re-exposes.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
from pathlib import Path

from rigs.errors import SimError, UsageError


class BracketCliError(UsageError):
    """Bad arguments to ``unlight sim bracket``."""


def register(s):
    p = s.add_parser("bracket", help="a DNG bracket of the virtual world",
                     description="Render (or reuse) one shot of the virtual world and expose it "
                                 "through the virtual camera's sensor into a bracket of DNG files.")
    p.add_argument("-o", "--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--camera", choices=("structure", "probe"), default="structure",
                   help="which camera of the virtual rig (default: structure)")
    p.add_argument("--seed", type=int, default=0, help="world seed: texture and noise (default 0)")
    p.add_argument("--shot", type=int, default=0,
                   help="shot of the default schedule: 3 views × (sunny-morning, sunny-afternoon, "
                        "overcast) → 0..8 (default 0)")
    p.add_argument("--lighting", default=None,
                   help="a lighting preset instead of the schedule (sunny-morning, sunny-afternoon, "
                        "hazy, overcast, sunset); --shot then picks the structure view")
    p.add_argument("--quick", action="store_true", help="small images, fewer samples")
    p.add_argument("--quality", choices=("test", "quick", "default", "reference"), default=None,
                   help="render quality (default: default; --quick means quick)")
    p.add_argument("--rig", default=None, help="rig TOML (default: rigs/virtual.toml)")
    p.add_argument("--cache", default=None, help="render cache directory")
    p.add_argument("--json", action="store_true", help="print the manifest as JSON")
    p.add_argument("--format", choices=("dng", "jpeg"), default="dng",
                   help="dng (default: the rig's RAW bracket) or jpeg (a phone-like JPEG bracket "
                        "through a known tone curve, with auto ISO: sim.ldr)")
    p.add_argument("--hand-held", type=int, default=0, metavar="PX",
                   help="jpeg: shift each frame by up to PX pixels (default 0)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import Progress

    from sim.world import DEFAULT_LIGHTINGS, VirtualWorld

    if importlib.util.find_spec("OpenEXR") is None:
        raise SimError("sim bracket: writing radiance.exr needs OpenEXR, which is not installed "
                       "(pip install 'unlight[calibrate]')")
    quality = args.quality or ("quick" if args.quick else "default")
    rig = None
    if args.rig:
        from rigs.model import load_rig

        rig = load_rig(args.rig)
    schedule = None
    if args.lighting is not None:
        if args.shot < 0:
            raise BracketCliError(f"--shot: must be >= 0, got {args.shot}")
        schedule = [(args.shot, args.lighting)]
        shot = 0
    else:
        n = 3 * len(DEFAULT_LIGHTINGS)
        if not 0 <= args.shot < n:
            raise BracketCliError(f"--shot: must be in 0..{n - 1} for the default schedule, got {args.shot}")
        shot = args.shot
    world = VirtualWorld(quality, rig=rig, seed=args.seed, schedule=schedule, cache_dir=args.cache)
    out = Path(args.out)
    console = Console(stderr=True)
    s = world.shots[shot]
    with Progress(console=console, transient=True) as prog:
        prog.add_task(f"rendering the {args.camera} view (shot {shot}, {s.lighting}, {quality})", total=None)
        world.radiance(args.camera, shot)
    if args.format == "jpeg":
        from sim.ldr import write_jpeg_bracket

        if args.hand_held < 0:
            raise BracketCliError(f"--hand-held: must be >= 0, got {args.hand_held}")
        manifest = write_jpeg_bracket(world, args.camera, shot, out, hand_held_px=args.hand_held)
    else:
        manifest = write_bracket(world, args.camera, shot, out)
    manifest.update({"quality": quality, "seed": args.seed})
    from rigs.atomic import atomic_write_json

    atomic_write_json(out / "bracket.json", manifest)
    if args.json:
        print(json.dumps(manifest, indent=2))
    else:
        console.print(f"{len(manifest['frames'])} {args.format.upper()} frames of the {args.camera} camera "
                      f"(shot {shot}, "
                      f"{s.lighting}) → {out}", highlight=False)
    return 0


def write_bracket(world, role: str, shot: int, out: str | Path) -> dict:
    """Write one bracket of ``world`` (frames, radiance.exr, camera.json, bracket.json) into
    ``out`` and return the manifest (see the module docstring)."""
    from calibrate.exr import write_exr
    from rigs.atomic import atomic_write_bytes, atomic_write_json
    from rigs.exposure import format_exposure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    s = world.shots[shot]
    cam = world.camera(role, shot)
    radiance = world.radiance(role, shot)
    frames = world.bracket(role, shot=shot)
    write_exr(out / "radiance.exr", radiance, attributes={
        "unlight_truth": "scene radiance (sim ground truth)", "unlight_lighting": s.lighting,
        "unlight_camera": role, "unlight_shot": shot})
    atomic_write_json(out / "camera.json", cam.to_dict())
    L = world.lighting(shot)
    sensor = world.sensor(role)
    manifest = {
        "camera": role, "shot": shot, "view": s.view, "lighting": s.lighting,
        "quality": world.quality, "seed": world.seed, "rig": world.rig.name,
        "sun": L.sun.to_dict() if L.sun else None,
        "lighting_meta": {k: v for k, v in L.meta.items() if isinstance(v, (str, int, float, list, dict))},
        "radiance": "radiance.exr", "camera_json": "camera.json",
        "sensor": {"make": sensor.make, "model": sensor.model, "cfa": sensor.cfa,
                   "black_level": list(sensor.black_levels), "white_level": sensor.white_level},
        "frames": [],
    }
    for i, (st, blob) in enumerate(frames):
        name = f"frame_{i:02d}.dng"
        atomic_write_bytes(out / name, blob)
        manifest["frames"].append({
            "file": name, "frame": i, "sha256": hashlib.sha256(blob).hexdigest(),
            "exposure_s": format_exposure(st["exposure_s"]), "f_number": st["f_number"],
            "iso": st["iso"], "nd_transmittance": st["nd_transmittance"]})
    atomic_write_json(out / "bracket.json", manifest)
    return manifest
