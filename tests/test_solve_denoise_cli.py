"""``unlight solve --irradiance-denoise``: through the real entry point, on a tiny corner scene."""

from __future__ import annotations

import json

import pytest

from test_solve_support import build_corner, corner_cameras, corner_lightings, write_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory, mitsuba_variant):
    tmp = tmp_path_factory.mktemp("denoise_cli")
    corner = build_corner(tmp)
    lights = corner_lightings()
    return tmp, write_scene(tmp, corner, corner_cameras(40, 30)[:2], [lights[0]], spp=32)


def test_solve_with_pooled_irradiance_writes_outputs(scene, capfd):
    import unlight_cli

    tmp, path = scene
    out = tmp / "out"
    rc = unlight_cli.main(["solve", str(path), "-o", str(out), "--iterations", "2", "--spp", "16",
                           "--irradiance-denoise", "smooth", "--irradiance-smoothing", "1", "--json"])
    assert rc == 0
    doc = json.loads((out / "solve.json").read_text())
    assert doc["settings"]["irradiance_denoise"] == "smooth" and doc["settings"]["irradiance_smoothing"] == 1.0
    assert (out / "albedo.exr").is_file()


@pytest.mark.parametrize("extra, message", [
    (["--irradiance-smoothing", "-1"], "--irradiance-smoothing: expected a finite number >= 0"),
    (["--irradiance-smoothing", "nan"], "--irradiance-smoothing: expected a finite number >= 0"),
    (["--irradiance-denoise", "pool", "--voxels", "2"], "--irradiance-denoise runs in the whole-scene solve"),
])
def test_bad_denoise_options_are_one_line(scene, capsys, extra, message):
    import unlight_cli

    tmp, path = scene
    bad = tmp / f"bad{len(extra)}{extra[-1]}"
    rc = unlight_cli.main(["solve", str(path), "-o", str(bad), *extra])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.startswith("unlight: error:") and message in err and "\n" not in err, err
    assert not (bad / "albedo.exr").exists() and not (bad / "solve.json").exists()  # nothing written


def test_bad_denoise_mode_is_a_usage_error(scene, capsys):
    import unlight_cli

    tmp, path = scene
    with pytest.raises(SystemExit) as e:
        unlight_cli.main(["solve", str(path), "-o", str(tmp / "bad2"), "--irradiance-denoise", "median"])
    assert e.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_tiled_renders_keep_the_albedo_aov(scene):
    """A photo rendered in tiles gives the same (P, 3) albedo AOV as a whole one (values in [0, 1],
    the tiles assembled where they belong: equal to the whole photo's within the sampling noise)."""
    import numpy as np

    from solve.io import load_scene_json
    from solve.iterate import SolveSettings, _Renderer

    tmp, path = scene
    inp = load_scene_json(path)
    albedo = np.full((inp.texture_height, inp.texture_width, 3), 0.5, np.float32)
    albedo[..., 0] = 0.25
    out = {}
    for tile in (None, 16):
        ren = _Renderer(inp, SolveSettings(irradiance_denoise="pool", tile=tile), albedo)
        R = ren.render(0, 16, 3, 1)
        out[tile] = ren.albedos[0]
        assert R.shape[-1] == 3 and out[tile].shape == (R.shape[0] * R.shape[1], 3)
    full = out[None][:, 1] > 0.499  # pixels wholly on the mesh (the rest see the sky in part)
    assert full.mean() > 0.2
    assert np.allclose(out[None][full], [0.25, 0.5, 0.5], atol=1e-3)
    # the same pixels, tiled (other sample positions: a silhouette pixel may lose a sample or two)
    assert float(np.mean(np.abs(out[16][full] - [0.25, 0.5, 0.5]))) < 0.005
