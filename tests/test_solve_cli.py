"""``unlight solve`` and ``unlight relight`` end to end on a tiny corner scene, through the
real entry point: outputs on disk, the JSON summary, relighting under a lighting the solve
never saw, and one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibrate.exr import read_exr, write_exr
from rigs.lighting import save_sun
from test_solve_support import build_corner, corner_cameras, corner_lightings, render_truth, write_scene


@pytest.fixture(scope="module")
def solved(tmp_path_factory, mitsuba_variant):
    import unlight_cli

    tmp = tmp_path_factory.mktemp("cli")
    corner = build_corner(tmp)
    lights = corner_lightings()
    cams = corner_cameras(48, 36)[:2]
    scene = write_scene(tmp, corner, cams, [lights[0], lights[2]], spp=128)
    out = tmp / "out"
    return tmp, corner, scene, out, lights, cams, unlight_cli.main


def test_solve_cli_writes_outputs_and_json(solved, capfd):
    tmp, corner, scene, out, lights, cams, main = solved
    # 32 spp: Mitsuba's multijitter warns about it on (file-descriptor) stdout, which --json
    # must keep clean — capfd sees what the C++ side writes
    rc = main(["solve", str(scene), "-o", str(out), "--iterations", "4", "--spp", "32", "--json"])
    assert rc == 0
    doc = json.loads(capfd.readouterr().out)
    assert doc["variant"]["variant"] and doc["settings"]["spp"] == 32
    its = [h for h in doc["iterations"] if not h.get("final")]
    assert 2 <= len(its) <= 4 and all("residual" in h and "change" in h and "seconds" in h for h in its)
    assert its[-1]["residual"] < its[0]["residual"]
    assert doc["timings"]["render_mean_s"] > 0 and len(doc["timings"]["raycast_s"]) == 4
    for name in ("albedo.exr", "confidence.exr", "solve.json", "albedo.png",
                 "residuals/photo_000.exr", "residuals/photo_003.png", "renders/photo_001.exr"):
        assert (out / name).is_file(), name
    alb, meta = read_exr(out / "albedo.exr")
    conf, _ = read_exr(out / "confidence.exr")
    assert alb.shape == (corner.tex_h, corner.tex_w, 3) and np.all((alb >= 0) & (alb <= 1))
    seen = conf[..., 0] > 0
    assert seen.sum() > 300
    err = np.abs(alb[seen] - corner.albedo[seen]) / corner.albedo[seen]
    assert np.median(err) < 0.05
    on_disk = json.loads((out / "solve.json").read_text())
    assert on_disk["outputs"]["albedo"] == "albedo.exr" and on_disk["coverage"]["texels_seen"] == int(seen.sum())
    res, rmeta = read_exr(out / "residuals" / "photo_000.exr")
    assert "valid" in rmeta["channels"] and np.isfinite(res[rmeta["channels"]["valid"] > 0]).all()


def test_relight_cli_under_new_light(solved, capsys):
    tmp, corner, scene, out, lights, cams, main = solved
    if not (out / "albedo.exr").is_file():
        main(["solve", str(scene), "-o", str(out), "--iterations", "4", "--spp", "16", "--json"])
        capsys.readouterr()
    name, env, sun = lights[1]  # a sunny lighting the solve never saw
    write_exr(tmp / "new_env.exr", env)
    save_sun(tmp / "new_sun.json", sun)
    (tmp / "cam.json").write_text(json.dumps(cams[0].to_dict()))
    img_path = tmp / "relit.exr"
    rc = main(["relight", str(scene), "--albedo", str(out / "albedo.exr"), "--env", str(tmp / "new_env.exr"),
               "--sun", str(tmp / "new_sun.json"), "--camera", str(tmp / "cam.json"), "-o", str(img_path),
               "--spp", "64", "--json"])
    assert rc == 0
    info = json.loads(capsys.readouterr().out)
    assert (tmp / "relit.png").is_file() and info["width"] == 48
    relit, _ = read_exr(img_path)
    truth = render_truth(corner, cams[0], env, sun, spp=128)
    m = np.all(truth > 0, axis=-1) & (truth.mean(-1) > np.percentile(truth.mean(-1), 20))
    rel = np.abs(relit[m] - truth[m]).sum() / truth[m].sum()
    assert rel < 0.08, rel


@pytest.mark.parametrize("argv, message", [
    (["relight", "{scene}", "--albedo", "{tmp}/none.exr", "--env", "{tmp}/new_env.exr",
      "--camera", "{tmp}/cam.json", "-o", "{tmp}/x.exr"], "none.exr: no such EXR file"),
    (["relight", "{scene}", "--albedo", "{out}/albedo.exr", "--camera", "{tmp}/cam.json", "-o", "{tmp}/x.exr"],
     "give --env, --sun, or both"),
    (["solve", "{tmp}/missing.json", "-o", "{tmp}/o2"], "missing.json: no such scene file"),
    (["solve", "{scene}", "-o", "{tmp}/o3", "--variant", "nonsense_rgb"], "Mitsuba variant"),
    (["solve", "{scene}", "-o", "{tmp}/o4", "--smoothing", "-1"], "--smoothing: expected a finite number >= 0"),
    (["solve", "{scene}", "-o", "{tmp}/o5", "--smoothing", "nan"], "--smoothing: expected a finite number >= 0"),
    (["solve", "{scene}", "-o", "{tmp}/o6", "--smoothing", "inf"], "--smoothing: expected a finite number >= 0"),
    (["solve", "{scene}", "-o", "{tmp}/o7", "--max-depth", "-5"], "--max-depth: expected an integer >= 2"),
    (["solve", "{scene}", "-o", "{tmp}/o8", "--max-memory", "lots"], "--max-memory: expected a size"),
    (["relight", "{scene}", "--albedo", "{out}/albedo.exr", "--env", "{tmp}/new_env.exr",
      "--camera", "{tmp}/cam.json", "-o", "{tmp}/x.exr", "--max-depth", "0"], "--max-depth: expected an integer >= 2"),
])
def test_cli_errors_are_one_line(solved, capsys, argv, message):
    tmp, corner, scene, out, lights, cams, main = solved
    args = [a.format(scene=scene, tmp=tmp, out=out) for a in argv]
    rc = main(args)
    err = capsys.readouterr().err.strip()
    # a missing option or a bad option value is a usage error (exit 2)
    assert rc == (2 if message.startswith(("give --", "--")) else 1)
    assert err.startswith("unlight: error:") and message in err and "\n" not in err, err
