"""``unlight scene unwrap MESH -o MESH_UV.ply --texel-size METRES``: a UV atlas with xatlas.

Reads a PLY/OBJ/GLB (``--units``, ``--up``, ``--double-sided`` as every mesh-reading
command), builds a new atlas at a uniform texel size (:func:`scene.unwrap.unwrap`; existing
UVs are replaced, with a note) and writes the solver's PLY (:func:`scene.mesh.write_mesh_ply`).
It prints the atlas size (the ``texture`` size for scene.json), the charts, the
utilisation and the measured texel-size spread; ``--json`` prints the same as JSON.

Bad input (NaN vertices, no faces, an unreadable file, an atlas over 16384 texels) is one
line and exit status 1; a texel size ≤ 0 or a bad padding is a command-line error (exit 2).
Nothing is written unless the unwrap succeeded.
"""

from __future__ import annotations

import json
import math
import os
import sys
from contextlib import nullcontext
from pathlib import Path

from rigs.errors import UsageError


def register(sub) -> None:
    from scene.mesh import add_mesh_options

    p = sub.add_parser("unwrap", help="UV atlas (xatlas) for a mesh without UVs",
                       description="Cut the mesh into charts and pack them into one UV atlas with "
                       "xatlas, at a uniform texel size on the surface; write the solver's PLY "
                       "(metres, +Y up, u v per vertex). Existing UVs are replaced. See docs/mesh.md.")
    p.add_argument("mesh", help="the mesh: .ply, .obj (with its .mtl) or .glb")
    p.add_argument("-o", "--out", required=True, help="the unwrapped mesh to write (.ply)")
    p.add_argument("--texel-size", type=float, required=True, metavar="METRES",
                   help="texel edge on the surface in metres (about the photos' pixel footprint "
                   "at the working distance, docs/mesh.md); the atlas size follows")
    p.add_argument("--padding", type=int, default=2, metavar="PX",
                   help="empty texels between charts (default 2)")
    add_mesh_options(p, merge_pages=False)
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.set_defaults(func=_unwrap)


def _unwrap(args) -> int:
    from rich.console import Console

    from scene.mesh import MeshError, load_mesh, make_double_sided, write_mesh_ply
    from scene.unwrap import BIG_MESH_FACES, unwrap

    if not (math.isfinite(args.texel_size) and args.texel_size > 0):
        raise UsageError(f"scene unwrap: --texel-size: expected a positive number of metres, got {args.texel_size:g}")
    if not 0 <= args.padding <= 64:
        raise UsageError(f"scene unwrap: --padding: expected an integer in 0..64, got {args.padding}")
    out = Path(args.out)
    if out.suffix.lower() != ".ply":
        raise UsageError(f"scene unwrap: -o/--out: the unwrapped mesh is a .ply file, got {out.name!r}")
    if os.path.lexists(args.mesh) and os.path.lexists(out) and os.path.samefile(args.mesh, out):
        raise UsageError(f"scene unwrap: -o/--out {out} is the input mesh; write to a new file")
    if out.is_dir():
        raise MeshError(f"{out}: is a directory, not a .ply file to write")

    console = Console(stderr=True)
    show = console.is_terminal
    with console.status(f"reading {args.mesh}", spinner="dots") if show else nullcontext():
        mesh = load_mesh(args.mesh, units=args.units, up=args.up, double_sided=False, drop_uv=True)
    notes = [n for n in mesh.notes() if n != "the file's UVs were ignored"]
    if "the file's UVs were ignored" in mesh.notes():
        notes.append("the mesh already had UVs: re-unwrapped (the old UVs are replaced)")

    def note(msg: str) -> None:
        if not args.json or show:
            console.print(f"[dim]{msg}[/dim]")

    if mesh.n_faces >= BIG_MESH_FACES:
        note(f"{args.mesh}: {mesh.n_faces} faces, {mesh.face_areas().sum():.4g} m²: xatlas may take minutes")
    with console.status("unwrapping (xatlas: charts, parametrisation, packing)", spinner="dots") if show \
            else nullcontext():
        uvmesh, rep = unwrap(mesh, args.texel_size, padding_px=args.padding, progress=None)
    if args.double_sided:
        uvmesh = make_double_sided(uvmesh)
        notes.append(f"double-sided: {uvmesh.n_faces} faces (each face twice, the copies "
                     f"{uvmesh.info['double_sided_offset_m']:.2g} m apart)")
    notes += rep.notes
    write_mesh_ply(uvmesh, out, comments=(f"unlight scene unwrap texel_size_m {args.texel_size:g} "
                                          f"atlas {rep.width}x{rep.height} charts {rep.charts}",))
    doc = {"out": str(out), "mesh": str(args.mesh), **rep.to_dict(), "notes": notes,
           "faces": uvmesh.n_faces, "vertices_out": uvmesh.n_vertices,
           "texture": {"width": rep.width, "height": rep.height},
           "units": args.units, "up": args.up, "double_sided": bool(args.double_sided)}
    if args.json:
        json.dump(doc, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(f"{out}: {rep.width} x {rep.height} atlas, {rep.charts} charts, utilisation "
          f"{100 * rep.utilisation:.0f} % of the texels on the surface, {uvmesh.n_faces} faces, "
          f"{uvmesh.n_vertices} vertices "
          f"({rep.seconds:.1f} s)")
    print(f"texel size: asked {rep.texel_size_m:g} m; measured median {rep.texel_m_median:.3g} m "
          f"(p5 {rep.texel_m_p5:.3g} m, p95 {rep.texel_m_p95:.3g} m) over {rep.surface_m2:.4g} m²")
    print(f"scene.json: \"texture\": {{\"width\": {rep.width}, \"height\": {rep.height}}}")
    for n in notes:
        print(f"note: {n}")
    return 0
