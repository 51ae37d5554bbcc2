"""Hostile files (issue 17): rig files, scene.json, meshes, cameras, sun files, output folders
and option values an attacker (or an accident) hands the toolkit. Every case is a real file on
disk (``/dev/zero``, a FIFO made with ``os.mkfifo``, nested documents written here) through the
real entry point, and ends in one line naming the file, key or option, with a non-zero exit."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rigs.errors import RigError, UnlightError
from rigs.model import load_rig, preset_path

ROOT = Path(__file__).resolve().parents[1]
DEV_ZERO = Path("/dev/zero")
needs_dev_zero = pytest.mark.skipif(not DEV_ZERO.exists(), reason="no /dev/zero")
needs_fifo = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no os.mkfifo")


def _cli(*argv: str, timeout: float = 120, env: dict | None = None) -> subprocess.CompletedProcess:
    """``python -m unlight_cli ARGV`` in a child (a hang fails by the generous timeout)."""
    return subprocess.run([sys.executable, "-m", "unlight_cli", *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, **(env or {})})


def _one_line(r: subprocess.CompletedProcess, code: int, *needles: str) -> str:
    err = r.stderr.strip()
    assert r.returncode == code, (r.returncode, r.stdout[-2000:], err[-2000:])
    assert "Traceback" not in err and len(err.splitlines()) == 1, err[-2000:]
    for n in needles:
        assert n in err, (n, err)
    return err


def _rig_text(intrinsics: str | None = None) -> str:
    text = preset_path("virtual").read_text()
    if intrinsics is not None:
        # the first camera table gains an intrinsics key
        i = text.index("[[camera]]") + len("[[camera]]\n")
        text = text[:i] + f"intrinsics = {json.dumps(intrinsics)}\n" + text[i:]
    return text


# ------------------------------------------------------------------ rig files
@needs_dev_zero
def test_rig_check_dev_zero_is_refused_without_reading():
    r = _cli("rig", "check", "/dev/zero", timeout=60)
    _one_line(r, 1, "/dev/zero", "not a regular file")


@needs_fifo
def test_rig_check_fifo_does_not_hang(tmp_path):
    fifo = tmp_path / "rig.toml"
    os.mkfifo(fifo)
    r = _cli("rig", "check", str(fifo), timeout=60)
    _one_line(r, 1, str(fifo), "FIFO")


def test_rig_too_large_is_refused(tmp_path):
    from rigs.files import MAX_RIG_BYTES

    p = tmp_path / "big.toml"
    with open(p, "wb") as f:
        f.truncate(MAX_RIG_BYTES + 1)
    with pytest.raises(RigError, match="byte limit"):
        load_rig(p)


@pytest.mark.parametrize("text", ["a = " + "[" * 100_000 + "]" * 100_000,
                                  "a = " + "{b = " * 5000 + "1" + "}" * 5000])
def test_rig_nested_toml_is_one_line(tmp_path, text):
    p = tmp_path / "nested.toml"
    p.write_text(text)
    r = _cli("rig", "check", str(p))
    _one_line(r, 1, str(p), "nested too deeply")


def test_rig_huge_integer_is_one_line(tmp_path):
    p = tmp_path / "digits.toml"
    p.write_text('name = "x"\nseed = ' + "9" * 5000 + "\n")
    with pytest.raises(RigError, match="digits.toml"):
        load_rig(p)


@needs_dev_zero
def test_rig_intrinsics_dev_zero_is_refused_by_rig_check(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text(_rig_text("/dev/zero"))
    r = _cli("rig", "check", str(p), timeout=60)
    _one_line(r, 1, str(p), "camera[0].intrinsics", "/dev/zero", "not a regular file")


def test_rig_intrinsics_must_be_a_camera_json(tmp_path):
    (tmp_path / "cam.json").write_text('{"width": 4}')
    p = tmp_path / "rig.toml"
    p.write_text(_rig_text("cam.json"))  # relative to the rig file's folder
    with pytest.raises(RigError, match=r"camera\[0\]\.intrinsics: .*cam.json"):
        load_rig(p)


def test_rig_intrinsics_not_written_yet_is_a_note(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text(_rig_text("cameras/later.json"))
    assert load_rig(p).cameras[0].intrinsics == "cameras/later.json"
    r = _cli("rig", "check", str(p))
    assert r.returncode == 0 and "does not exist yet" in r.stderr


# ------------------------------------------------------------------ scene.json and its files
def _scene_dir(tmp: Path) -> dict:
    from test_solve_io import _scene

    return _scene(tmp)


def _write_scene(tmp: Path, doc: dict | str) -> Path:
    p = tmp / "scene.json"
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return p


def _main(capsys, *argv: str) -> tuple[int, str]:
    import unlight_cli

    rc = unlight_cli.main(list(argv))
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return rc, err


@needs_dev_zero
def test_solve_dev_zero_is_refused_without_reading(tmp_path):
    r = _cli("solve", "/dev/zero", "-o", str(tmp_path / "out"), timeout=60)
    _one_line(r, 1, "/dev/zero", "not a regular file")
    assert not (tmp_path / "out").exists()


@needs_fifo
def test_solve_fifo_scene_does_not_hang(tmp_path):
    fifo = tmp_path / "scene.json"
    os.mkfifo(fifo)
    r = _cli("solve", str(fifo), "-o", str(tmp_path / "out"), timeout=60)
    _one_line(r, 1, str(fifo), "not a regular file")


@needs_fifo
@pytest.mark.parametrize("key", ["mesh", "image", "env", "sun", "camera"])
def test_scene_fifo_inputs_do_not_hang(tmp_path, key):
    from solve.io import load_scene_json

    doc = _scene_dir(tmp_path)
    fifo = tmp_path / f"fifo.{ {'mesh': 'ply', 'sun': 'json', 'camera': 'json'}.get(key, 'exr') }"
    os.mkfifo(fifo)
    ph = doc["photos"][0]
    if key == "mesh":
        doc["mesh"] = fifo.name
    elif key == "image":
        ph["image"] = fifo.name
    elif key == "camera":
        ph["camera"] = fifo.name
    else:
        ph["lighting"][key] = fifo.name
    with pytest.raises(UnlightError, match="FIFO|not a regular file"):
        load_scene_json(_write_scene(tmp_path, doc))


@needs_dev_zero
def test_scene_mesh_dev_zero_is_refused(tmp_path, capsys):
    doc = _scene_dir(tmp_path)
    doc["mesh"] = "/dev/zero"
    rc, err = _main(capsys, "solve", str(_write_scene(tmp_path, doc)), "-o", str(tmp_path / "out"))
    assert rc == 1 and "mesh" in err and "not a regular file" in err


def test_scene_mesh_over_the_size_cap(tmp_path, monkeypatch):
    from solve.io import load_scene_json

    p = _write_scene(tmp_path, _scene_dir(tmp_path))
    monkeypatch.setenv("UNLIGHT_MAX_MESH_BYTES", "100")
    with pytest.raises(UnlightError, match=r"mesh: .*mesh.ply: mesh file is \d+ bytes, more than the 100-byte limit"):
        load_scene_json(p, load_images=False)
    monkeypatch.setenv("UNLIGHT_MAX_MESH_BYTES", "2 gigs")
    with pytest.raises(UnlightError, match="UNLIGHT_MAX_MESH_BYTES"):
        load_scene_json(p, load_images=False)
    monkeypatch.setenv("UNLIGHT_MAX_MESH_BYTES", "1G")
    load_scene_json(p, load_images=False)


@pytest.mark.parametrize("faces, message", [
    ([[0, 1, 3]], "face 0 has vertex index 3, outside 0..2"),
    ([[0, 1, 2], [0, 2, 1000000]], "face 1 has vertex index 1000000"),
    ([[0, -1, 2]], "face 0 has vertex index -1"),
])
def test_ply_face_index_beyond_the_vertex_count(tmp_path, capsys, faces, message):
    from test_solve_support import write_ply

    doc = _scene_dir(tmp_path)
    write_ply(tmp_path / "mesh.ply", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], faces, [[0, 0], [1, 0], [0, 1]])
    rc, err = _main(capsys, "solve", str(_write_scene(tmp_path, doc)), "-o", str(tmp_path / "out"))
    assert rc == 1 and "mesh" in err and message in err


def test_ply_truncated_and_ascii_faces(tmp_path):
    from solve.io import check_mesh
    from solve.scene import SceneError

    good = (tmp_path / "mesh.ply")
    _scene_dir(tmp_path)
    data = good.read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[:-3])
    with pytest.raises(SceneError, match="truncated"):
        check_mesh(tmp_path / "cut.ply")
    hdr = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
           "property float u\nproperty float v\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n")
    verts = "0 0 0 0 0\n1 0 0 1 0\n0 1 0 0 1\n"
    (tmp_path / "a.ply").write_text(hdr + verts + "3 0 1 2\n")
    check_mesh(tmp_path / "a.ply")
    (tmp_path / "a.ply").write_text(hdr + verts + "3 0 1 9\n")
    with pytest.raises(SceneError, match="face 0 has vertex index 9"):
        check_mesh(tmp_path / "a.ply")


def test_obj_face_index_beyond_the_vertex_count(tmp_path):
    from solve.io import check_mesh
    from solve.scene import SceneError

    p = tmp_path / "m.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\nf 1/1 2/2 4/3\n")
    with pytest.raises(SceneError, match=r"m.obj:8: face vertex index 4 is out of range"):
        check_mesh(p)
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/2 3/9\n")
    with pytest.raises(SceneError, match="face texture index"):
        check_mesh(p)


@pytest.mark.parametrize("edit, key", [
    (lambda d: d["photos"][0]["camera"]["K"][0].__setitem__(0, float("nan")), r"photos\[0\]\.camera\.K\[0\]\[0\]"),
    (lambda d: d["photos"][0]["camera"]["world_from_camera"][0].__setitem__(3, float("inf")),
     r"photos\[0\]\.camera\.world_from_camera\[0\]\[3\]"),
    (lambda d: d.__setitem__("notes", [1.0, float("-inf")]), r"notes\[1\]"),
])
def test_nan_and_infinity_in_scene_json(tmp_path, edit, key):
    from solve.io import load_scene_json

    doc = _scene_dir(tmp_path)
    edit(doc)
    p = _write_scene(tmp_path, json.dumps(doc))  # Python writes the non-standard NaN / Infinity
    assert "NaN" in p.read_text() or "Infinity" in p.read_text()
    with pytest.raises(UnlightError, match=key + ": expected a finite number"):
        load_scene_json(p, load_images=False)


def test_huge_integer_and_deep_nesting_in_scene_json_via_cli(tmp_path, capsys):
    p = _write_scene(tmp_path, '{"mesh": ' + "9" * 5000 + "}")
    rc, err = _main(capsys, "solve", str(p), "-o", str(tmp_path / "out"))
    assert rc == 1 and "scene.json" in err
    p = _write_scene(tmp_path, "[" * 50_000 + "]" * 50_000)
    rc, err = _main(capsys, "solve", str(p), "-o", str(tmp_path / "out"))
    assert rc == 1 and "nested too deeply" in err


@pytest.mark.parametrize("sun, message", [
    ({"to_sun": [0, 1, 0], "irradiance": [1, 1, 1], "angular_diameter_deg": float("nan")}, "angular_diameter_deg"),
    ({"to_sun": [0, 1, 0], "irradiance": [1, 1, 1], "angular_diameter_deg": float("inf")}, "angular_diameter_deg"),
    ({"to_sun": [0, 1, 0], "irradiance": [1, 1, 1], "angular_diameter_deg": -0.5}, "angular_diameter_deg"),
    ({"to_sun": [0, 1, 0], "irradiance": [1, 1, 1], "angular_diameter_deg": 0}, "angular_diameter_deg"),
    ({"to_sun": [0, 1, 0], "irradiance": [1, 1, 1], "angular_diameter_deg": 400}, "angular_diameter_deg"),
    ({"to_sun": [0, 1, 0], "irradiance": [1, 1, 1], "angular_diameter_deg": "0.53"}, "angular_diameter_deg"),
    ({"to_sun": [0, float("nan"), 0], "irradiance": [1, 1, 1]}, r"to_sun\[1\]"),
    ({"to_sun": [True, 1, 0], "irradiance": [1, 1, 1]}, r"to_sun\[0\]"),
    ({"to_sun": [0, 1, 0], "irradiance": [1, float("inf"), 1]}, r"irradiance\[1\]"),
    ({"to_sun": [0, 1, 0], "irradiance": [1, -1, 1]}, "irradiance must be"),
    ({"to_sun": [0, 10 ** 400, 0], "irradiance": [1, 1, 1]}, r"to_sun\[1\]: expected a finite number"),
    ({"to_sun": [0, 1, 0], "irradiance": [1, 1, 1], "angular_diameter_deg": 10 ** 400}, "angular_diameter_deg"),
    ({"to_sun": [0, 0, 0], "irradiance": [1, 1, 1]}, "to_sun must be"),
])
def test_sun_json_values(tmp_path, sun, message):
    from rigs.lighting import LightingError, load_sun

    p = tmp_path / "sun.json"
    p.write_text(json.dumps(sun))
    with pytest.raises(LightingError, match=f"sun.json: {message}"):
        load_sun(p)


def test_sun_json_nan_through_solve(tmp_path, capsys):
    doc = _scene_dir(tmp_path)
    (tmp_path / "sun.json").write_text('{"to_sun": [0, 1, 0], "irradiance": [1, 1, 1], "angular_diameter_deg": NaN}')
    rc, err = _main(capsys, "solve", str(_write_scene(tmp_path, doc)), "-o", str(tmp_path / "out"))
    assert rc == 1 and "photos[0].lighting.sun" in err and "angular_diameter_deg" in err


@pytest.mark.parametrize("text, message", [
    ('{"width": 8, "height": 6, "K": [[NaN, 0, 4], [0, 7, 3], [0, 0, 1]], "world_from_camera": %s}',
     "K: expected a finite"),
    ('{"width": 8, "height": 6, "K": [[Infinity, 0, 4], [0, 7, 3], [0, 0, 1]], "world_from_camera": %s}',
     "K: expected a finite"),
    ('{"width": 8, "height": 6, "K": [[1%s, 0, 4], [0, 7, 3], [0, 0, 1]], "world_from_camera": %%s}' % ("0" * 400),
     "K: expected a 3x3 array"),
    ('{"width": 8, "height": 6, "K": [[7, 0, 4], [0, 7, 3], [0, 0, 1]], "world_from_camera": %s}', "rigid"),
    ('{"width": 1000000, "height": 6, "K": [[7, 0, 4], [0, 7, 3], [0, 0, 1]], "world_from_camera": %s}',
     "width: expected a positive integer <= 65536"),
])
def test_camera_json_values(tmp_path, text, message):
    from rigs.camera import CameraError, load_camera

    pose = "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]]"
    if message == "rigid":
        pose = "[[2, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 2], [0, 0, 0, 1]]"  # a scale is not a pose
    p = tmp_path / "cam.json"
    p.write_text(text % pose)
    with pytest.raises(CameraError, match=message):
        load_camera(p)


def test_env_exr_with_too_many_pixels_is_refused_before_decoding(tmp_path, monkeypatch):
    import solve.io
    from solve.io import load_scene_json

    p = _write_scene(tmp_path, _scene_dir(tmp_path))
    monkeypatch.setattr(solve.io, "MAX_EXR_PIXELS", 16)  # env.exr is 8x4 = 32 pixels
    with pytest.raises(UnlightError, match=r"lighting.env: image is 8x4 = 32 pixels, more than the 16-pixel limit"):
        load_scene_json(p)


def test_photo_exr_size_from_the_header_must_match_the_camera(tmp_path):
    from calibrate.exr import write_exr
    from solve.io import load_scene_json

    doc = _scene_dir(tmp_path)
    write_exr(tmp_path / "photos" / "a.exr", np.ones((600, 800, 3), np.float32))
    with pytest.raises(UnlightError, match=r"photos\[0\]\.image: photo is 800x600, camera is 8x6"):
        load_scene_json(_write_scene(tmp_path, doc))


# ------------------------------------------------------------------ output folders
def test_solve_out_is_an_existing_file(tmp_path, capsys):
    p = _write_scene(tmp_path, _scene_dir(tmp_path))
    (tmp_path / "out").write_text("precious")
    rc, err = _main(capsys, "solve", str(p), "-o", str(tmp_path / "out"))
    assert rc == 2 and "out: exists and is not a folder" in err
    assert (tmp_path / "out").read_text() == "precious"


def test_solve_out_subfolder_is_an_existing_file(tmp_path, capsys):
    p = _write_scene(tmp_path, _scene_dir(tmp_path))
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "renders").write_text("x")
    rc, err = _main(capsys, "solve", str(p), "-o", str(tmp_path / "out"))
    assert rc == 2 and "renders exists and is not a folder" in err


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root writes anywhere")
def test_solve_out_not_writable(tmp_path, capsys):
    p = _write_scene(tmp_path, _scene_dir(tmp_path))
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        rc, err = _main(capsys, "solve", str(p), "-o", str(ro / "out"))
        assert rc == 1 and "cannot write there" in err
        rc, err = _main(capsys, "solve", str(p), "-o", str(ro))
        assert rc == 1 and "cannot write there" in err
    finally:
        ro.chmod(0o700)


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="no /proc")
def test_solve_out_cannot_be_created(tmp_path, capsys):
    # /proc takes no new folders, not even from root
    p = _write_scene(tmp_path, _scene_dir(tmp_path))
    rc, err = _main(capsys, "solve", str(p), "-o", "/proc/unlight-out")
    assert rc == 1 and "/proc/unlight-out: cannot write there" in err


def test_solve_out_would_overwrite_an_input(tmp_path, capsys):
    doc = _scene_dir(tmp_path)
    shutil.copy(tmp_path / "photos" / "a.exr", tmp_path / "photos" / "albedo.exr")
    doc["photos"][0]["image"] = "photos/albedo.exr"
    p = _write_scene(tmp_path, doc)
    before = (tmp_path / "photos" / "albedo.exr").read_bytes()
    rc, err = _main(capsys, "solve", str(p), "-o", str(tmp_path / "photos"))
    assert rc == 2 and "would overwrite its input" in err and "albedo.exr" in err
    assert (tmp_path / "photos" / "albedo.exr").read_bytes() == before
    from solve.io import load_scene_json
    from solve.outputs import check_output_dir, scene_inputs

    inputs = scene_inputs(load_scene_json(p, load_images=False))
    assert check_output_dir(tmp_path, inputs) == tmp_path  # photos/ is no output name: fine
    with pytest.raises(UnlightError, match="would overwrite its input"):
        check_output_dir(tmp_path / "photos" / ".." / "photos", inputs)


def test_relight_out_checked_before_rendering(tmp_path, capsys):
    doc = _scene_dir(tmp_path)
    p = _write_scene(tmp_path, doc)
    (tmp_path / "cam.json").write_text(json.dumps(doc["photos"][0]["camera"]))
    from calibrate.exr import write_exr

    write_exr(tmp_path / "albedo.exr", np.full((8, 16, 3), 0.5, np.float32))
    base = ["relight", str(p), "--albedo", str(tmp_path / "albedo.exr"), "--env", str(tmp_path / "env.exr"),
            "--camera", str(tmp_path / "cam.json")]
    rc, err = _main(capsys, *base, "-o", str(tmp_path / "env.exr"))
    assert rc == 2 and "would overwrite the input" in err
    (tmp_path / "dir.exr").mkdir()
    rc, err = _main(capsys, *base, "-o", str(tmp_path / "dir.exr"))
    assert rc == 2 and "is a folder" in err
    rc, err = _main(capsys, *base, "-o", str(tmp_path / "x.exr"), "--max-memory", "1M")
    assert rc == 1 and "needs about" in err and "more than 1.0 MiB (--max-memory)" in err


# ------------------------------------------------------------------ memory estimate
@pytest.mark.parametrize("edit, extra, term", [
    # the whole-scene solve (--voxels 1): its texture term; the voxel solve (picked by default for a
    # 16k² atlas) keeps the atlas on disk, its largest term is the workers' cells
    (lambda d: d.__setitem__("texture", {"width": 16384, "height": 16384}), ["--voxels", "1"], "texture"),
    (lambda d: d.__setitem__("texture", {"width": 16384, "height": 16384}), ["--workers", "2"], "workers"),
    (lambda d: [ph["camera"].update(width=4000, height=3000) for ph in d["photos"]], ["--rays-per-pixel", "100"],
     "rays"),
])
def test_solve_refuses_what_does_not_fit_with_the_estimate(tmp_path, capsys, edit, extra, term):
    doc = _scene_dir(tmp_path)
    edit(doc)  # photo sizes come from the cameras: the photo files are not read before the check
    p = _write_scene(tmp_path, doc)
    rc, err = _main(capsys, "solve", str(p), "-o", str(tmp_path / "out"), "--max-memory", "4G", *extra)
    assert rc == 1 and "needs about" in err and "more than 4.0 GiB (--max-memory)" in err
    assert f"reduce the {term} term" in err
    assert not (tmp_path / "out" / "albedo.exr").exists()


def test_solve_memory_limit_from_the_environment(tmp_path, capsys, monkeypatch):
    doc = _scene_dir(tmp_path)
    doc["texture"] = {"width": 16384, "height": 16384}
    p = _write_scene(tmp_path, doc)
    monkeypatch.setenv("UNLIGHT_MAX_MEMORY", "4G")
    rc, err = _main(capsys, "solve", str(p), "-o", str(tmp_path / "out"))
    assert rc == 1 and "(UNLIGHT_MAX_MEMORY)" in err
    monkeypatch.setenv("UNLIGHT_MAX_MEMORY", "-3")
    rc, err = _main(capsys, "solve", str(p), "-o", str(tmp_path / "out"))
    assert rc == 2 and "UNLIGHT_MAX_MEMORY" in err


def test_memory_estimate_formula():
    from types import SimpleNamespace

    from solve import memory

    cam = SimpleNamespace(width=100, height=50)
    inp = SimpleNamespace(texture_size=(64, 32), photos=[SimpleNamespace(camera=cam)] * 3)
    est = memory.estimate_solve_memory(inp, rays_per_axis=3, spp=16)
    assert est.terms == {"base": memory.BASE, "mesh": 0, "texture": memory.PER_TEXEL * 64 * 32,
                         "rays": memory.PER_RAY * 5000 * 9, "pixels": memory.PER_PIXEL * 3 * 5000,
                         "render": memory.PER_LANE * 5000 * 16}
    assert est.total == sum(est.terms.values())
    assert memory.parse_size("64G") == 64 * 2**30 and memory.parse_size("1.5GiB") == 3 * 2**29
    for bad in ("nan", "-1G", "0", "", "inf"):
        with pytest.raises(UnlightError):
            memory.parse_size(bad)


@needs_fifo
@pytest.mark.parametrize("which", ["--albedo", "--env", "--sun", "--camera"])
def test_relight_fifo_inputs_do_not_hang(tmp_path, which):
    doc = _scene_dir(tmp_path)
    p = _write_scene(tmp_path, doc)
    (tmp_path / "cam.json").write_text(json.dumps(doc["photos"][0]["camera"]))
    from calibrate.exr import write_exr

    write_exr(tmp_path / "albedo.exr", np.full((8, 16, 3), 0.5, np.float32))
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    opts = {"--albedo": str(tmp_path / "albedo.exr"), "--env": str(tmp_path / "env.exr"),
            "--sun": str(tmp_path / "sun.json"), "--camera": str(tmp_path / "cam.json"), which: str(fifo)}
    argv = ["relight", str(p), *[x for kv in opts.items() for x in kv], "-o", str(tmp_path / "x.exr")]
    r = _cli(*argv, timeout=120)
    _one_line(r, 1, "fifo")


@pytest.mark.parametrize("path, value, message", [
    (("camera", 0, "gain"), 10 ** 400, r"camera\[0\]\.gain: expected a finite number"),
    (("probe", "spheres", 0, "reflectance"), [10 ** 400, 0, 0], r"reflectance\[0\]: expected a number"),
    (("bracket", 0, "f_number"), 10 ** 400, r"f_number: expected a finite number"),
    (("bracket", 0, "exposures_s"), ["1/" + "9" * 400], r"exposures_s\[0\]: must lie in 1/1000000 … 3600 s"),
    (("bracket", 0, "exposures_s"), ["7200"], r"exposures_s\[0\]: must lie in"),
])
def test_rig_values_beyond_float_range_and_exposure_limits(tmp_path, path, value, message):
    import tomllib

    from rigs.model import parse_rig

    doc = tomllib.loads(preset_path("virtual").read_text())
    t = doc
    for k in path[:-1]:
        t = t[k]
    t[path[-1]] = value
    if path[-1] == "exposures_s":
        t.pop("nd", None)
    with pytest.raises(RigError, match=message):
        parse_rig(doc, source="hostile.toml")
