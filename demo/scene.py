"""The demo's scene.json: the calibrated structure HDRs, their known cameras and recovered
lighting, in the solver's scene format (docs/conventions.md).

The virtual rig knows every camera's pose (the session's shot records carry them), so the
demo writes the scene the solver reads directly from the calibrated session; a field session
would get its poses from a photogrammetry tool instead. This is the demo's own writer until
the scene stage has a command of its own (``unlight scene build``), which will replace it.

Public objects: :func:`write_scene`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from rigs.errors import DemoError


def write_scene(out: Path, session: Path, calibrated: Path, world, profile: dict[str, Any]
                ) -> tuple[Path, dict[str, Any]]:
    """Write ``out/scene/scene.json`` (and one camera JSON per photo).

    Parameters
    ----------
    out : Path
        The demo's output folder; the scene goes to ``out/scene``, and it names the ground
        truth's mesh ``out/truth/mesh.ply`` (written by the world beforehand).
    session, calibrated : Path
        The captured session and its ``unlight calibrate session`` output.
    world : sim.world.VirtualWorld
        The world the session photographed (its shot count and albedo size).
    profile : dict
        The demo profile; ``texture_scale`` sizes the solved texture against the truth's.

    Returns
    -------
    (Path, dict)
        The scene file, and ``{"texture": (w, h), "photos": n, "calibration": {...}}``.

    Raises
    ------
    DemoError
        A shot has no calibrated HDR, no known structure camera or no recovered sky.
    """
    from rigs.atomic import atomic_write_json
    from rigs.jsonio import read_json
    from rigs.session import load_session

    state = load_session(session)
    cal = read_json(calibrated / "calibration.json", error=DemoError, what="calibration report")
    scene_dir = out / "scene"
    (scene_dir / "cameras").mkdir(parents=True, exist_ok=True)
    photos = []
    for s in range(world.n_shots):
        hdr = calibrated / "hdr" / "structure" / f"{s:04d}.exr"
        if not hdr.exists():
            raise DemoError(f"demo: calibrate produced no {hdr}")
        cam = (state.shots.get(s, {}).get("cameras") or {}).get("structure")
        if cam is None:
            raise DemoError(f"demo: the session has no known structure camera for shot {s}")
        cpath = scene_dir / "cameras" / f"{s:04d}.json"
        atomic_write_json(cpath, cam)
        light = calibrated / "lighting" / f"{s:04d}"
        env = light / "env.exr"
        sun = light / "sun.json"
        if not env.exists():
            raise DemoError(f"demo: calibrate recovered no sky for shot {s} ({env})")
        sun_rel = None
        if sun.exists():
            doc = read_json(sun, error=DemoError, what="sun file")
            if max(doc.get("irradiance", [0])) > 0:
                sun_rel = os.path.relpath(sun, scene_dir)
        photos.append({"image": os.path.relpath(hdr, scene_dir), "mask": None,
                       "camera": os.path.relpath(cpath, scene_dir),
                       "lighting": {"env": os.path.relpath(env, scene_dir), "sun": sun_rel}})
    tw = max(8, int(round(world.albedo.shape[1] * profile["texture_scale"])))
    th = max(8, int(round(world.albedo.shape[0] * profile["texture_scale"])))
    scene = {"mesh": os.path.relpath(out / "truth" / "mesh.ply", scene_dir),
             "texture": {"width": tw, "height": th}, "bsdf": {"type": "diffuse"}, "photos": photos}
    path = scene_dir / "scene.json"
    atomic_write_json(path, scene)
    return path, {"texture": (tw, th), "photos": len(photos), "calibration": cal}
