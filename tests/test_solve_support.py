"""Ground truth for the solve tests: a small inter-reflecting "corner" scene, its albedo
atlas, lightings, and photos rendered at ground-truth quality.

The corner is a 2 m × 2 m floor (y = 0) with two 1.5 m walls (z = 0 facing +Z, x = 0 facing
+X) and a 0.5 m block on the floor: inside corners inter-reflect strongly (the GI test), the
block makes occlusion and shadow boundaries (the weights test). Every planar face is a
texel-aligned chart of a 3 × 3 atlas (docs/conventions.md texture convention: v up, a texel covers its
uv square). The photos are rendered the way sim renders ground truth, *not* with the
solver's settings (no inverse crime): the sun is a real 0.53° disk (``sun_disk_dict``), more
samples, longer paths, the true albedo looked up with ``filter_type="nearest"``.

Also a test of the support itself: the atlas charts are texel-aligned and disjoint.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calibrate.exr import write_exr
from rigs.camera import Camera, intrinsics, look_at
from rigs.lighting import Sun, save_sun

CELL = 3  # atlas grid


def write_ply(path: Path, vertices, faces, uvs, normals=None) -> Path:
    """Binary little-endian PLY with x y z [nx ny nz] u v and triangle faces."""
    V = np.asarray(vertices, dtype="<f4")
    UV = np.asarray(uvs, dtype="<f4")
    F = np.asarray(faces, dtype="<i4")
    props = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else []) + ["u", "v"]
    cols = [V] + ([np.asarray(normals, dtype="<f4")] if normals is not None else []) + [UV]
    hdr = ["ply", "format binary_little_endian 1.0", f"element vertex {len(V)}"]
    hdr += [f"property float {p}" for p in props]
    hdr += [f"element face {len(F)}", "property list uchar int vertex_indices", "end_header"]
    ftype = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
    fd = np.empty(len(F), ftype)
    fd["n"] = 3
    fd["i"] = F
    path.write_bytes(("\n".join(hdr) + "\n").encode() + np.concatenate(cols, 1).astype("<f4").tobytes()
                     + fd.tobytes())
    return path


@dataclass
class Corner:
    """The corner scene: mesh file, per-face charts, true albedo, texel → face map."""

    mesh_path: Path
    tex_w: int
    tex_h: int
    albedo: np.ndarray  # (H, W, 3) true albedo, texture convention (H = tex_h)
    face_of_texel: np.ndarray  # (H, W) int, −1 in gutters
    face_names: list
    texel_pos: np.ndarray  # (H, W, 3) world position of each texel centre (NaN in gutters)
    subdiv: int


def _faces(block=(1.05, 1.0, 0.5)):
    """(name, origin, edge_u, edge_v) of each planar quad; normal = edge_u × edge_v."""
    bx, bz, s = block
    h = 1.5
    q = [
        ("floor", (0, 0, 2), (2, 0, 0), (0, 0, -2)),          # normal +Y
        ("back", (0, 0, 0), (2, 0, 0), (0, h, 0)),            # z = 0, normal +Z
        ("left", (0, 0, 2), (0, 0, -2), (0, h, 0)),           # x = 0, normal +X
        ("top", (bx, s, bz + s), (s, 0, 0), (0, 0, -s)),      # +Y
        ("east", (bx + s, 0, bz + s), (0, 0, -s), (0, s, 0)),  # +X
        ("west", (bx, 0, bz), (0, 0, s), (0, s, 0)),          # −X
        ("south", (bx, 0, bz + s), (s, 0, 0), (0, s, 0)),      # +Z
        ("north", (bx + s, 0, bz), (-s, 0, 0), (0, s, 0)),     # −Z
    ]
    return q


def true_albedo_fn(name: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smooth, coloured albedo of face ``name`` at chart coordinates a, b ∈ [0, 1]."""
    k = {"floor": 0, "back": 1, "left": 2, "top": 3, "east": 4, "west": 5, "south": 6, "north": 7}[name]
    base = np.array([[0.62, 0.55, 0.45], [0.75, 0.72, 0.66], [0.55, 0.66, 0.72], [0.80, 0.45, 0.35],
                     [0.40, 0.60, 0.45], [0.70, 0.70, 0.50], [0.60, 0.50, 0.70], [0.50, 0.50, 0.50]])[k]
    var = 1 + 0.25 * np.sin(2 * np.pi * (a + 0.3 * k)) * np.cos(np.pi * (b - 0.2 * k))
    stripe = np.where((np.floor(a * 4) + np.floor(b * 4)) % 2 == 0, 1.0, 0.85)
    return np.clip(base[None, :] * (var * stripe)[:, None], 0.05, 0.95)


def _pack(sizes, width: int, gutter: int = 1) -> tuple[list, int]:
    """Shelf-pack (w, h) texel rectangles left to right; return origins and the height."""
    x, y, shelf, out = gutter, gutter, 0, []
    for w, h in sizes:
        if x + w + gutter > width:
            x, y, shelf = gutter, y + shelf + gutter, 0
        out.append((x, y))
        x += w + gutter
        shelf = max(shelf, h)
    return out, y + shelf + gutter


def build_corner(tmp: Path, texels_per_m: float = 8.0, tex_w: int = 56, subdiv: int = 2,
                 block=(1.05, 1.0, 0.5), quads=None, albedo_fn=None) -> Corner:
    """Write the corner mesh (``subdiv``² quads per face) and return its ground truth.

    Each face is a texel-aligned chart of ``texels_per_m`` texels per metre (uniform texel
    density, as the temple's atlas), shelf-packed into a ``tex_w``-wide atlas. ``quads`` and
    ``albedo_fn`` (name, a, b) → (N, 3) build another scene of planar faces the same way.
    """
    quads = _faces(block) if quads is None else quads
    true_albedo = true_albedo_fn if albedo_fn is None else albedo_fn
    sizes = [(max(2, round(np.linalg.norm(q[2]) * texels_per_m)),
              max(2, round(np.linalg.norm(q[3]) * texels_per_m))) for q in quads]
    origins, tex_h = _pack(sizes, tex_w)
    tex_h += tex_h % 2
    tex = (tex_h, tex_w)
    V, UV, N, F = [], [], [], []
    face_of = -np.ones(tex, dtype=np.int64)
    pos = np.full(tex + (3,), np.nan)
    alb = np.zeros(tex + (3,))
    for k, (name, o, eu, ev) in enumerate(quads):
        o, eu, ev = (np.asarray(x, dtype=np.float64) for x in (o, eu, ev))
        n = np.cross(eu, ev)
        n /= np.linalg.norm(n)
        (c0, r0), (w, h) = origins[k], sizes[k]
        # texel-aligned chart rectangle: cols [c0, c0+w), rows [r0, r0+h) (rows down, v up)
        u0, u1 = c0 / tex_w, (c0 + w) / tex_w
        v1, v0 = 1 - r0 / tex_h, 1 - (r0 + h) / tex_h
        base = len(V)
        g = subdiv + 1
        for i in range(g):
            for j in range(g):
                a, b = j / subdiv, i / subdiv
                V.append(o + a * eu + b * ev)
                UV.append((u0 + a * (u1 - u0), v0 + b * (v1 - v0)))
                N.append(n)
        for i in range(subdiv):
            for j in range(subdiv):
                p00 = base + i * g + j
                F.append((p00, p00 + 1, p00 + g + 1))
                F.append((p00, p00 + g + 1, p00 + g))
        rr, cc = np.meshgrid(np.arange(r0, r0 + h), np.arange(c0, c0 + w), indexing="ij")
        a = (cc + 0.5 - c0) / w
        b = ((r0 + h) - (rr + 0.5)) / h  # the chart's bottom row is b ≈ 0 (v up)
        face_of[rr, cc] = k
        pos[rr, cc] = o + a[..., None] * eu + b[..., None] * ev
        alb[rr, cc] = true_albedo(name, a.ravel(), b.ravel()).reshape(h, w, 3)
    # gutters: a smooth fill (never looked up with nearest filtering)
    from solve.fill import push_pull_fill

    alb = push_pull_fill(alb, face_of >= 0)
    mesh = write_ply(tmp / "corner.ply", V, F, UV, N)
    return Corner(mesh, tex_w, tex_h, alb.astype(np.float32), face_of, [q[0] for q in quads], pos, subdiv)


def corner_cameras(width: int = 64, height: int = 48, hfov: float = 62.0, shift_px: float = 0.0,
                   cx_offset: float = 0.0) -> list[Camera]:
    """Three views of the corner (from the open +X/+Z side)."""
    eyes = [((3.4, 1.9, 3.6), (0.7, 0.35, 0.7)), ((3.9, 1.3, 1.6), (0.6, 0.4, 1.0)),
            ((1.7, 2.2, 4.0), (0.9, 0.3, 0.7))]
    cams = []
    for eye, tgt in eyes:
        K = intrinsics(width, height, hfov)
        K[0, 2] += cx_offset + shift_px
        cams.append(Camera(width, height, K, look_at(eye, tgt)))
    return cams


def corner_lightings(env_w: int = 64) -> list[tuple[str, np.ndarray, Sun | None]]:
    """Two sunny lightings (sun from the open side at two times) and one overcast."""
    from sim.sky import clear_lighting, overcast_sky

    out = []
    for name, to_sun in (("sunny-a", (0.75, 0.75, 0.45)), ("sunny-b", (0.25, 0.55, 0.85))):
        L = clear_lighting(np.asarray(to_sun) / np.linalg.norm(to_sun), width=env_w, height=env_w // 2,
                           name=name)
        out.append((name, L.env.astype(np.float32), L.sun))
    out.append(("overcast", overcast_sky(width=env_w, height=env_w // 2).astype(np.float32), None))
    return out


def render_truth(corner: Corner, camera: Camera, env, sun, *, spp: int = 256, max_depth: int = 16,
                 seed: int = 7, albedo: np.ndarray | None = None) -> np.ndarray:
    """A ground-truth photo: disk sun, more samples and bounces than the solver."""
    from solve import scene as msc

    a = corner.albedo if albedo is None else albedo
    d = msc.scene_dict(shapes={"m": msc.mesh_dict(corner.mesh_path, albedo=a, filter_type="nearest")},
                       cameras=[camera], env=env, sun=sun, sun_as_disk=True, max_depth=max_depth,
                       spp=64)
    sc = msc.load_scene(d)
    return msc.render(sc, sensor=0, spp=64, seed=seed, passes=max(1, spp // 64))


def write_scene(tmp: Path, corner: Corner, cameras_true: list[Camera], lightings, *, spp: int = 256,
                cameras_given: list[Camera] | None = None, max_depth: int = 16) -> Path:
    """Render every (camera, lighting) photo at ground-truth quality and write scene.json."""
    photos = []
    (tmp / "photos").mkdir(exist_ok=True)
    given = cameras_given or cameras_true
    for li, (name, env, sun) in enumerate(lightings):
        ld = tmp / "light" / name
        ld.mkdir(parents=True, exist_ok=True)
        write_exr(ld / "env.exr", env)
        if sun is not None:
            save_sun(ld / "sun.json", sun)
        for ci, cam in enumerate(cameras_true):
            img = render_truth(corner, cam, env, sun, spp=spp, max_depth=max_depth, seed=11 + 7 * li + ci)
            rel = f"photos/{name}_{ci}.exr"
            write_exr(tmp / rel, img)
            photos.append({"image": rel, "mask": None, "camera": given[ci].to_dict(),
                           "lighting": {"env": f"light/{name}/env.exr",
                                        "sun": f"light/{name}/sun.json" if sun is not None else None}})
    doc = {"mesh": corner.mesh_path.name, "texture": {"width": corner.tex_w, "height": corner.tex_h},
           "bsdf": {"type": "diffuse"}, "photos": photos}
    p = tmp / "scene.json"
    p.write_text(json.dumps(doc, indent=1))
    return p


def rel_error(solved: np.ndarray, truth: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """Per-texel, per-channel relative error on the selected texels (flattened)."""
    return (np.abs(solved[sel] - truth[sel]) / truth[sel]).ravel()


def test_corner_atlas_is_texel_aligned(tmp_path):
    c = build_corner(tmp_path, texels_per_m=8.0)
    assert set(np.unique(c.face_of_texel)) == set(range(-1, 8))
    # each chart a full rectangle at 8 texels/m (floor 2 m × 2 m, walls 2 m × 1.5 m, block
    # faces 0.5 m), disjoint from the others
    counts = [(c.face_of_texel == k).sum() for k in range(8)]
    assert counts == [256, 192, 192, 16, 16, 16, 16, 16]
    assert np.all((c.albedo > 0.04) & (c.albedo < 0.96))
