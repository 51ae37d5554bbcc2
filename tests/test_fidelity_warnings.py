"""Silent traps become one-line warnings (issue 15, item 6): a bracket whose frames share one
exposure with no ND recorded (``calibrate hdr``: stderr and ``--json`` warnings), and a solve
where most ray hits are back faces (``solve``: the error says why; a warning in solve.json and
``--json`` when some texels are still seen)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibrate.exr import read_exr
from test_solve_support import build_corner, corner_cameras, corner_lightings, write_ply, write_scene

ROOT = Path(__file__).resolve().parents[1]


def unlight(*args, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "unlight_cli", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def probe_bracket(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("bracket")
    r = unlight("sim", "bracket", "--out", d, "--camera", "probe", "--quality", "test")
    assert r.returncode == 0, r.stderr
    return d


def test_bracket_without_nd_warns_once(probe_bracket):
    frames = sorted(probe_bracket.glob("frame_*.dng"))
    assert len(frames) == 9  # the virtual rig's probe plan: 3 frames through ND 3, then 6 without
    r = unlight("calibrate", "hdr", *frames, "-o", probe_bracket / "no_nd.exr", "--json")
    assert r.returncode == 0, r.stderr
    w = [x for x in json.loads(r.stdout)["warnings"] if "share an exposure" in x]
    assert len(w) == 1 and "no ND filter recorded" in w[0] and "frame_00.dng = frame_03.dng" in w[0], w
    assert "\n" not in w[0]
    r = unlight("calibrate", "hdr", *frames, "-o", probe_bracket / "no_nd.exr")
    assert sum("share an exposure" in line for line in r.stderr.splitlines()) == 1
    # with the ND recorded: no warning, and the radiance is right
    r = unlight("calibrate", "hdr", *frames, "-o", probe_bracket / "nd.exr", "--nd", *"3 3 3 0 0 0 0 0 0".split(),
                "--json")
    assert r.returncode == 0 and not any("share an exposure" in x for x in json.loads(r.stdout)["warnings"])
    truth, _ = read_exr(probe_bracket / "radiance.exr")
    good, _ = read_exr(probe_bracket / "nd.exr")
    bad, _ = read_exr(probe_bracket / "no_nd.exr")
    ok = truth.mean(axis=2) > np.percentile(truth.mean(axis=2), 50)
    e_good = np.median(np.abs(good / truth - 1)[ok])
    e_bad = np.median(np.abs(bad / truth - 1)[ok])
    assert e_good < 0.05 and e_bad > e_good, (e_good, e_bad)


def _flipped_corner(tmp: Path, keep_block: bool):
    import trimesh

    corner = build_corner(tmp)
    cams = corner_cameras(32, 24)[:2]
    lights = corner_lightings(32)
    scene = write_scene(tmp, corner, cams, [lights[0]], spp=16)
    m = trimesh.load(corner.mesh_path, process=False)
    F = np.asarray(m.faces)
    uv = np.asarray(m.visual.uv)
    flip = np.ones(len(F), bool)
    if keep_block:  # the small block's faces stay outward: a few texels are still seen
        c = uv[F].mean(axis=1)
        col = np.clip((c[:, 0] * corner.tex_w).astype(int), 0, corner.tex_w - 1)
        row = np.clip(((1 - c[:, 1]) * corner.tex_h).astype(int), 0, corner.tex_h - 1)
        flip = corner.face_of_texel[row, col] < 3
    F2 = np.where(flip[:, None], F[:, ::-1], F)
    N = np.asarray(m.vertex_normals)
    write_ply(corner.mesh_path, np.asarray(m.vertices), F2, uv, N)
    return scene


def test_all_back_faces_is_one_clear_error(tmp_path, mitsuba_variant):
    scene = _flipped_corner(tmp_path, keep_block=False)
    r = unlight("solve", scene, "-o", tmp_path / "out", "--iterations", 1, "--spp", 4)
    assert r.returncode != 0
    line = r.stderr.strip().splitlines()[-1]
    assert "no photo sees the mesh: 100 % of hits were back faces — check the normals" in line, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "out" / "albedo.exr").exists()


def test_mostly_back_faces_warns(tmp_path, mitsuba_variant):
    scene = _flipped_corner(tmp_path, keep_block=True)
    r = unlight("solve", scene, "-o", tmp_path / "out", "--iterations", 1, "--spp", 4, "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert len(doc["warnings"]) == 1 and "% of hits were back faces" in doc["warnings"][0], doc["warnings"]
    share = float(doc["warnings"][0].split(":")[1].split("%")[0])
    assert 50 < share < 100
    assert json.loads((tmp_path / "out" / "solve.json").read_text())["warnings"] == doc["warnings"]
