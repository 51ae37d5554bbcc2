"""A 30-run slice of the fault campaign (benchmarks/bench_faults.py runs the 1000-run one).

Each run is the real command line — `unlight capture run --simulate` with random faults of the
virtual devices (busy, slow, dropped link, unplug, full card, mute shutter box) and maybe
``kill -9`` of the runner or of its first resume, then `unlight capture resume` until the
session is complete — compared frame by frame, by (shot, frame, camera) and sha256, with an
undisturbed run of the same world seed: 0 lost, 0 duplicated, 0 corrupted, no traceback, no
hang. The checker itself is tested on damaged copies of a clean session, so a campaign that
reports zeros is one that would have seen a loss.
"""

from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SLICE_RUNS = 30
SLICE_SEED = 30     # a campaign seed whose 30 plans draw every fault kind and both kills
SLICE_SEEDS = 2     # world seeds: two undisturbed reference runs serve all 30
SLICE_JOBS = 4      # runs at once: most of a faulted run is waiting (timeouts, reconnects)


def _load_bench():
    spec = importlib.util.spec_from_file_location("bench_faults", ROOT / "benchmarks" / "bench_faults.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_faults"] = mod
    spec.loader.exec_module(mod)
    return mod


bf = _load_bench()


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("faults")


@pytest.fixture(scope="module")
def refs(workdir):
    return bf.References(workdir, shots=1)


@pytest.fixture(scope="module")
def clean(refs, workdir):
    """The undisturbed run of the slice's first world seed: (directory, reference hashes)."""
    seed = bf.plan_run(SLICE_SEED, 0, n_seeds=SLICE_SEEDS, shots=1)["seed"]
    return workdir / f"ref-{seed}", refs.get(seed)


def test_plans_are_a_function_of_the_seed_and_cover_every_fault():
    plans = [bf.plan_run(SLICE_SEED, i, n_seeds=SLICE_SEEDS, shots=1) for i in range(SLICE_RUNS)]
    assert plans == [bf.plan_run(SLICE_SEED, i, n_seeds=SLICE_SEEDS, shots=1) for i in range(SLICE_RUNS)]
    assert plans != [bf.plan_run(SLICE_SEED + 1, i, n_seeds=SLICE_SEEDS, shots=1)
                     for i in range(SLICE_RUNS)]
    kinds = {f["kind"] for p in plans for f in p["faults"]}
    assert kinds == set(bf.KINDS)
    assert sum(p["kill"] is not None for p in plans) >= 8
    assert any(p["kill_resume"] is not None for p in plans)
    assert {p["transport"] for p in plans} == {"virtual", "memory"}
    for p in plans:
        for f in p["faults"]:
            assert 0 <= f["frame"] < bf.FRAMES_PER_SHOT and f["shot"] == 0
            assert f["camera"] == "probe" or f["frame"] < 5  # the structure camera has 5 frames


def test_reference_is_deterministic_per_seed(clean, refs, workdir):
    """What makes hash-by-hash comparison exact: the same seed gives the same bytes."""
    _, ref = clean
    assert len(ref) == 14 and all(v["file"].startswith("raw/") for v in ref.values())
    again = workdir / "again"
    seed = bf.plan_run(SLICE_SEED, 0, n_seeds=SLICE_SEEDS, shots=1)["seed"]
    r = bf.run_process([sys.executable, "-m", "unlight_cli",
                        *bf.run_args(bf.rig_file("memory", workdir), again, seed, 1)],
                       session=again, kill=None)
    assert r["rc"] == 0, r["stderr"]
    assert bf.reference_hashes(again) == ref
    res = bf.check_session(again, ref)
    assert (res["lost"], res["duplicated"], res["corrupted"], res["complete"]) == (0, 0, 0, True)


def _damaged(clean, tmp_path) -> tuple[Path, dict]:
    ref_dir, ref = clean
    S = tmp_path / "S"
    shutil.copytree(ref_dir, S)
    return S, ref


def test_checker_sees_a_lost_frame(clean, tmp_path):
    S, ref = _damaged(clean, tmp_path)
    (S / "raw" / "probe" / "0000_03.dng").unlink()
    res = bf.check_session(S, ref)
    assert (res["lost"], res["duplicated"], res["corrupted"]) == (1, 0, 0)
    assert "lost (0, 3, 'probe')" in res["details"][0]


def test_checker_sees_a_corrupted_frame(clean, tmp_path):
    S, ref = _damaged(clean, tmp_path)
    p = S / "raw" / "structure" / "0000_01.dng"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x01
    p.write_bytes(bytes(data))
    res = bf.check_session(S, ref)
    assert (res["lost"], res["duplicated"], res["corrupted"]) == (0, 0, 1)


def test_checker_sees_duplicated_and_extra_frames(clean, tmp_path):
    S, ref = _damaged(clean, tmp_path)
    shutil.copy(S / "raw" / "probe" / "0000_00.dng", S / "raw" / "probe" / "0000_00.nef")
    shutil.copy(S / "raw" / "probe" / "0000_00.dng", S / "raw" / "probe" / "0001_00.dng")
    res = bf.check_session(S, ref)
    assert (res["lost"], res["duplicated"], res["corrupted"]) == (0, 2, 0)


def test_checker_sees_a_frame_journaled_twice_and_a_leftover_part(clean, tmp_path):
    S, ref = _damaged(clean, tmp_path)
    lines = (S / "journal.jsonl").read_bytes().splitlines(keepends=True)
    saved = next(ln for ln in lines if b'"type":"saved"' in ln or b'"type": "saved"' in ln)
    with open(S / "journal.jsonl", "ab") as f:
        f.write(saved)
    (S / "raw" / "probe" / ".0000_05.dng.x.part").write_bytes(b"half")
    res = bf.check_session(S, ref)
    assert res["duplicated"] == 1 and res["parts_left"] == 1


def test_fault_campaign_slice(refs, workdir):
    """30 randomized faulted runs: every one ends complete and equal to its undisturbed run."""
    rows = bf.campaign(SLICE_RUNS, SLICE_SEED, jobs=SLICE_JOBS, shots=1, n_seeds=SLICE_SEEDS,
                       workdir=workdir / "slice", refs=refs)
    assert len(rows) == SLICE_RUNS
    bad = [r for r in rows if not r["ok"]]
    summary = bf.table(rows)[-1]
    assert (summary["lost"], summary["duplicated"], summary["corrupted"]) == (0, 0, 0), bad
    assert summary["hangs"] == 0 and summary["tracebacks"] == 0, bad
    assert not bad, "\n".join(
        f"run {r['index']}: exits {r['exit_codes']} {r.get('details')} "
        f"{(r.get('stderr_tail') or [''])[-1][-400:]}\n  reproduce: benchmarks/bench_faults.py "
        f"--seed {SLICE_SEED} --seeds {SLICE_SEEDS} --only {r['index']} --keep /tmp/faults-{r['index']}"
        for r in bad)
    # the faults really happened: kills, each fault kind fired, resumes needed
    assert sum(r["killed"] for r in rows) >= 8
    fired = {f.split(" ", 1)[0] for r in rows for f in r["fired"]}
    assert fired == set(bf.KINDS), fired
    assert any(len(r["exit_codes"]) > 1 for r in rows)
