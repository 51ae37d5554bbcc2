"""``unlight scene …``: a real capture → scene.json (mesh unwrap, poses, imports, build)."""

from __future__ import annotations

import importlib

# the modules that own a sub-command each, in the order `unlight scene --help` lists them
OWNERS: tuple[str, ...] = ("scene.unwrap_cli", "scene.poses_cli", "scene.build_cli")


def register(sub):
    if not OWNERS:
        return
    p = sub.add_parser("scene", help="a real capture to scene.json: mesh, poses, alignment",
                       description="Assemble the solver's scene.json from a real capture: import and "
                       "unwrap the mesh, compute or import the camera poses, align them to the mesh, "
                       "and build the scene from a calibrated session.")
    s = p.add_subparsers(dest="scene_command", metavar="SUBCOMMAND")
    s.required = True
    for name in OWNERS:
        importlib.import_module(name).register(s)
