"""The indirect prediction (issue 15): texels lit mostly by inter-reflection converge in fewer
iterations, against ground truth.

The scene is a "court" — a 2 m × 2.5 m floor with four 1.6 m inward-facing walls, its back
1.2 m roofed — bright (albedo 0.7–0.85), so that the roofed part (the *cella*: the temple's
is the demo's slowest part) is lit mostly by light the court inter-reflects. Photos are
rendered at ground-truth quality (disk sun, 128 spp, max depth 16: test_solve_support); the
solver starts from the uniform 0.5 and renders at 32 spp.

- after 2 iterations the predicted loop is much closer to the truth in the cella than the
  plain one (which over-shoots there: 17 % median against 11 %), within a few points of the
  floor (2 iterations started at the truth: render noise and the footprint model, 8.8 %);
- started at the truth, the prediction changes nothing: the same median and p90;
- the parts: :class:`solve.iterate.Neighbourhood` gives the ratio of a uniform scaling
  everywhere, and :func:`solve.iterate.predict_indirect` leaves an update alone when the
  albedo did not change (g = 1).
"""

from __future__ import annotations

import numpy as np
import pytest

from rigs.camera import Camera, intrinsics, look_at
from test_solve_support import build_corner, rel_error, write_scene

W, H = 48, 36
CW, CD, CH, ROOF = 2.0, 2.5, 1.6, 1.2  # court width (x), depth (z), wall height, roofed depth


def court_quads():
    """(name, origin, edge_u, edge_v) of the court's faces; normal = edge_u × edge_v, inward."""
    return [
        ("floor", (0, 0, CD), (CW, 0, 0), (0, 0, -CD)),    # +Y
        ("back", (0, 0, 0), (CW, 0, 0), (0, CH, 0)),       # +Z
        ("front", (CW, 0, CD), (-CW, 0, 0), (0, CH, 0)),   # −Z
        ("left", (0, 0, CD), (0, 0, -CD), (0, CH, 0)),     # +X
        ("right", (CW, 0, 0), (0, 0, CD), (0, CH, 0)),     # −X
        ("roof", (0, CH, 0), (CW, 0, 0), (0, 0, ROOF)),    # −Y (its underside)
    ]


def court_albedo(name: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    k = ["floor", "back", "front", "left", "right", "roof"].index(name)
    base = np.array([[0.66, 0.60, 0.50], [0.70, 0.66, 0.58], [0.58, 0.64, 0.70], [0.68, 0.56, 0.52],
                     [0.62, 0.68, 0.56], [0.70, 0.70, 0.66]])[k]
    var = 1 + 0.08 * np.sin(2 * np.pi * (a + 0.3 * k)) * np.cos(np.pi * (b - 0.2 * k))
    return np.clip(base[None, :] * var[:, None], 0.05, 0.95)


def court_cameras() -> list[Camera]:
    eyes = [((1.0, 1.3, 2.35), (1.0, 0.45, 0.0)), ((0.3, 1.25, 2.3), (1.6, 0.4, 0.2)),
            ((1.0, 1.2, 0.3), (1.0, 0.3, 2.5))]
    return [Camera(W, H, intrinsics(W, H, 80.0), look_at(e, t)) for e, t in eyes]


def court_lightings():
    from sim.sky import clear_lighting, overcast_sky

    to_sun = np.array([0.35, 0.9, 0.5])
    L = clear_lighting(to_sun / np.linalg.norm(to_sun), width=64, height=32, name="sunny")
    return [("sunny", L.env.astype(np.float32), L.sun),
            ("overcast", overcast_sky(width=64, height=32).astype(np.float32), None)]


@pytest.fixture(scope="module")
def court(tmp_path_factory, mitsuba_variant):
    from solve.io import load_scene_json

    tmp = tmp_path_factory.mktemp("court")
    c = build_corner(tmp, texels_per_m=8.0, tex_w=64, quads=court_quads(), albedo_fn=court_albedo)
    path = write_scene(tmp, c, court_cameras(), court_lightings(), spp=64)
    return c, load_scene_json(path)


def settings(iterations: int, predict: bool):
    from solve.iterate import SolveSettings

    # no early stop, no warm-up, no averaging: the error after exactly ``iterations`` updates
    return SolveSettings(iterations=iterations, spp=16, warmup_iterations=0, average_last=1, tol_change=0.0,
                         residual_tol=-1e9, final_render=False, indirect_predict=predict)


@pytest.fixture(scope="module")
def solves(court):
    """2 iterations from the uniform 0.5 and from the truth, plain and predicted."""
    from solve.iterate import prepare_photos, solve_albedo

    c, inp = court
    prepared, _ = prepare_photos(inp, settings(1, False))
    out = {}
    for start, init in (("0.5", None), ("truth", c.albedo)):
        for predict in (False, True):
            out[start, predict] = solve_albedo(inp, settings(2, predict), prepared=prepared, initial=init)
    return out


def errors(c, r, sel=None) -> tuple[float, float]:
    seen = r.confidence > 0
    if sel is not None:
        seen = seen & sel
    e = rel_error(r.albedo, c.albedo, seen)
    return float(np.median(e)), float(np.percentile(e, 90))


def cella(c) -> np.ndarray:
    """The roofed part: texels with z < the roof's depth (its underside included)."""
    return (c.face_of_texel >= 0) & (c.texel_pos[..., 2] < ROOF)


def test_prediction_converges_in_fewer_iterations(court, solves):
    c, _ = court
    m = {k: errors(c, r, cella(c)) for k, r in solves.items()}
    print("cella median/p90:", m)
    print("indirect", [h.get("indirect") for h in solves["0.5", True].history])
    plain, pred, floor = m["0.5", False][0], m["0.5", True][0], m["truth", False][0]
    # the plain loop over-shoots where the court lights itself (the cella), the predicted one is
    # within a few points of where the plain loop gets when it starts at the truth
    # measured (48×36 photos): cella median plain 17.0 %, predicted 11.0 %, from the truth 8.8 %
    assert pred < 0.75 * plain, (pred, plain)
    assert pred < floor + 0.035, (pred, floor)


def test_prediction_does_not_change_the_fixed_point(court, solves):
    """Started at the truth, the prediction's g ≈ 1: the same median and p90 (no extra noise)."""
    c, _ = court
    plain, pred = errors(c, solves["truth", False]), errors(c, solves["truth", True])
    print("from the truth: plain", plain, "predicted", pred)
    assert pred[0] < plain[0] * 1.15 + 0.003, (pred, plain)
    assert pred[1] < plain[1] * 1.15 + 0.005, (pred, plain)


def test_neighbourhood_ratio_of_a_uniform_scaling(court):
    from solve.iterate import Neighbourhood, prepare_photos

    c, inp = court
    prepared, conf = prepare_photos(inp, settings(1, False))
    n = c.tex_w * c.tex_h
    hood = Neighbourhood(prepared, n)
    rho = c.albedo.reshape(n, 3).astype(np.float64)
    g = hood.ratio(1.3 * rho, rho)
    assert np.allclose(g, 1.3, rtol=1e-6)
    assert np.allclose(hood.ratio(rho, rho), 1.0)
    # a change on the cella only: its texels see it, the court's far (front) wall hardly
    near = cella(c).reshape(-1)
    g = hood.ratio(np.where(near[:, None], 1.5 * rho, rho), rho)
    seen = conf > 0
    front = (c.face_of_texel.reshape(-1) == 2) & seen
    assert np.median(g[near & seen, 0]) > 1.3 and np.median(g[front, 0]) < 1.1


def test_prediction_leaves_an_unchanged_update_alone(court):
    """g = 1 (the update did not change ρ): the correction is exactly none."""
    from solve.iterate import Neighbourhood, _first_bounce, predict_indirect, prepare_photos

    c, inp = court
    prepared, _ = prepare_photos(inp, settings(1, False))
    n = c.tex_w * c.tex_h
    rho = np.full((n, 3), 0.5, dtype=np.float32)
    renders = []
    for pp in prepared:  # a render of irradiance 1 per pixel, half of it "inter-reflected"
        d, mix = _first_bounce(pp, rho, True)
        renders.append(d + mix)
    sky = [np.full((len(pp.values), 3), 0.5, dtype=np.float32) for pp in prepared]
    oks = [pp.pixel_seen for pp in prepared]
    upd = np.zeros(n, dtype=bool)
    upd[np.unique(np.concatenate([pp.coverage.texel for pp in prepared]))] = True
    out, info = predict_indirect(prepared, rho, rho.copy(), renders, oks, sky, Neighbourhood(prepared, n),
                                 True, upd)
    assert np.allclose(out, rho) and info["gain"] == 0.0
    # a uniform step ×1.2: the predicted inter-reflection is brighter, so the texels come back down
    out, info = predict_indirect(prepared, rho, 1.2 * rho, renders, oks, sky, Neighbourhood(prepared, n),
                                 True, upd)
    assert np.median(out[upd, 0]) < 0.6 * 0.999 and np.median(out[upd, 0]) > 0.5


def test_setting_is_checked():
    from solve.iterate import SolveSettings
    from solve.scene import SceneError

    assert SolveSettings().indirect_predict is False  # opt-in (docs/solve.md)
    with pytest.raises(SceneError, match="indirect_predict"):
        SolveSettings(indirect_predict="yes")  # type: ignore[arg-type]
