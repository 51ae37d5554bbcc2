"""``unlight rig …``: validate and summarise rig files."""

from __future__ import annotations

import argparse
import json
import sys

from rich.console import Console
from rich.table import Table

from rigs.exposure import format_exposure
from rigs.model import load_rig, missing_intrinsics


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("rig", help="validate and summarise rig files")
    rs = p.add_subparsers(dest="rig_command", metavar="SUBCOMMAND")
    rs.required = True
    c = rs.add_parser("check", help="validate a rig file and print a summary",
                      description="Validate a rig (TOML); exit 1 with the file, key and reason "
                      "on the first bad value.")
    c.add_argument("rig", help="rig file (TOML), e.g. rigs/parthenon.toml")
    c.add_argument("--json", action="store_true", help="print the validated rig as JSON")
    c.set_defaults(func=cmd_check)


def cmd_check(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig)
    for cam_id, p in missing_intrinsics(rig):
        print(f"note: {rig.source}: camera {cam_id!r}: intrinsics file {p} does not exist yet", file=sys.stderr)
    if args.json:
        print(json.dumps(rig.to_dict(), indent=2))
        return 0
    con = Console()
    con.print(f"[bold]{rig.name}[/bold] — {rig.description or 'no description'}  ({rig.source}: valid)")
    t = Table("camera", "role", "connection", "address", "trigger", "gain", title="cameras")
    for cam in rig.cameras:
        t.add_row(cam.id, cam.role, cam.connection, cam.url, cam.trigger, f"{cam.gain:g}")
    con.print(t)
    if rig.shutterbox:
        sb = rig.shutterbox
        con.print(f"shutter box: {sb.port} at {sb.baud} baud, {sb.channels} channels")
    if rig.probe:
        t = Table("#", "kind", "diameter (mm)", "reflectance / albedo",
                  title=f"probe board (camera {rig.probe.camera!r})")
        for i, s in enumerate(rig.probe.spheres):
            val = s.reflectance if s.reflectance is not None else s.albedo
            t.add_row(str(i), s.kind, f"{s.diameter_mm:g}", ", ".join(f"{v:.2f}" for v in val or ()))
        con.print(t)
    t = Table("plan", "camera", "frames", "exposures (s)", "f/", "ISO", "ND", title="bracket plans")
    for name in rig.plan_names:
        for cam_id, b in rig.plan(name).items():
            t.add_row(name, cam_id, str(b.frames), " ".join(format_exposure(e) for e in b.exposures_s),
                      f"{b.f_number:g}", str(b.iso), " ".join(f"{n:g}" for n in sorted(set(b.nd))))
    con.print(t)
    if rig.site:
        con.print(f"site: {rig.site.latitude_deg:.4f}°, {rig.site.longitude_deg:.4f}°, {rig.site.elevation_m:g} m")
    return 0
