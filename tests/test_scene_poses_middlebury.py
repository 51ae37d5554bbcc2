"""`unlight scene poses` on real photos: the Middlebury temple ring against its gantry calibration.

The 16 views of templeSparseRing (640×480) come with K, R, t per view (P = K[R|t], world →
camera, image origin top-left; pixel centres taken at integer coordinates, the usual reading
of the Middlebury files). SfM runs with the given K held fixed (fx 1520.4 ≠ fy 1525.9: the
camera JSON keeps both); after a similarity alignment of the camera centres (Umeyama) each
rotation must be within 1° of the gantry's and each centre within 2 % of the ring's diameter.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pycolmap")

from scene.poses import read_poses, read_report  # noqa: E402
from scene.similarity import umeyama  # noqa: E402
from unlight_cli import main  # noqa: E402

_ROOT = Path(__file__).resolve().parents[1]
# ../shared from the main checkout; ../../shared from a worktree one level further down
_SHARED = next((d for d in (_ROOT.parent / "shared", _ROOT.parent.parent / "shared") if d.is_dir()),
               _ROOT.parent / "shared")
RING = _SHARED / "fixtures" / "real2" / "multiview" / "middlebury_templeSparseRing"

pytestmark = pytest.mark.skipif(not (RING / "templeSR_par.txt").is_file(), reason="Middlebury fixture absent")


def _gantry() -> tuple[np.ndarray, dict[str, np.ndarray]]:
    poses = {}
    K = None
    for line in (RING / "templeSR_par.txt").read_text().splitlines()[1:]:
        t = line.split()
        if len(t) != 22:
            continue
        v = np.array(t[1:], np.float64)
        K = v[:9].reshape(3, 3)
        R, tt = v[9:18].reshape(3, 3), v[18:21]
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R.T, -R.T @ tt
        poses[Path(t[0]).stem] = M
    assert K is not None
    return K, poses


def _camera_json(tmp_path: Path) -> Path:
    K, _ = _gantry()
    p = tmp_path / "camera.json"
    p.write_text(json.dumps({"width": 640, "height": 480, "K": K.tolist(),
                             "world_from_camera": np.eye(4).tolist()}))
    return p


def errors(cams, truth) -> tuple[float, float, float]:
    """(max rotation error °, max centre error / ring diameter, ring diameter) after Umeyama."""
    st = sorted(set(cams) & set(truth))
    A = np.array([cams[s].position for s in st])
    B = np.array([truth[s][:3, 3] for s in st])
    S = umeyama(A, B)
    diam = 2 * float(np.max(np.linalg.norm(B - B.mean(axis=0), axis=1)))
    rot = []
    for s in st:
        dR = S.apply_pose(cams[s].world_from_camera)[:3, :3].T @ truth[s][:3, :3]
        rot.append(float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))))
    return max(rot), float(np.linalg.norm(S.apply(A) - B, axis=1).max()) / diam, diam


@pytest.mark.slow  # ~20 s alone, 40 s on a loaded machine
def test_middlebury_ring_sfm_matches_gantry(tmp_path, capsys):
    photos = sorted(str(p) for p in RING.glob("templeSR*.png"))
    assert len(photos) == 16
    out = tmp_path / "poses"
    assert main(["scene", "poses", *photos, "--camera", str(_camera_json(tmp_path)), "-o", str(out),
                 "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    cams = read_poses(out)
    _, truth = _gantry()
    assert len(cams) == 16, rep["unregistered"]
    rot, centre, diam = errors(cams, truth)
    print(f"Middlebury templeSparseRing: 16/16 registered, rotation max {rot:.3f}°, centre max "
          f"{100 * centre:.2f}% of the {diam:.3f} m ring, mean reprojection {rep['mean_reprojection_px']:.3f} px")
    assert rot < 1.0
    assert centre < 0.02
    # intrinsics stayed fixed, non-square pixels exactly as given
    K, _ = _gantry()
    for c in cams.values():
        assert np.abs(c.K - K).max() < 1e-9
    assert read_report(out)["frame"] == "sfm"
    assert 0 < rep["mean_reprojection_px"] < 1.0

