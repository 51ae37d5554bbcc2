"""The banded push-pull fill (solve.fill.push_pull_fill_banded) against the monolithic one.

The voxel solve fills a 16k² atlas that lives in a memory-mapped file; the banded fill must
give push_pull_fill's result (the monolithic solve's fill) for odd and even sizes, sparse and
dense known texels, with the pyramid levels in memory or memory-mapped."""

from __future__ import annotations

import numpy as np
import pytest

from solve.fill import push_pull_fill, push_pull_fill_banded


@pytest.mark.parametrize("shape,density,band,small", [
    ((37, 53), 0.3, 4, 16),      # odd sizes, every level memory-mapped down to 16 texels
    ((64, 64), 0.02, 6, 64),     # sparse known texels, bands not dividing the rows
    ((101, 77), 0.7, 1024, 1 << 22),  # one band, levels in memory
    ((2, 129), 0.5, 2, 4),       # a thin strip
])
def test_banded_fill_equals_monolithic(tmp_path, shape, density, band, small):
    rng = np.random.default_rng(7)
    img = rng.random(shape + (3,)).astype(np.float32)
    known = rng.random(shape) < density
    ref = push_pull_fill(img, known)
    mm = np.lib.format.open_memmap(tmp_path / "atlas.npy", "w+", np.float32, img.shape)
    mm[:] = img
    push_pull_fill_banded(mm, known, scratch=tmp_path, band=band, small=small)
    np.testing.assert_allclose(np.asarray(mm), ref, rtol=1e-6, atol=1e-7)
    assert np.array_equal(np.asarray(mm)[known], img[known])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["atlas.npy"]  # the scratch levels are gone


def test_banded_fill_known_as_rows_callable():
    rng = np.random.default_rng(3)
    img = rng.random((40, 30, 3))
    known = rng.random((40, 30)) < 0.1
    ref = push_pull_fill(img, known)
    out = img.copy()
    push_pull_fill_banded(out, lambda r0, r1: known[r0:r1], band=8, small=8)
    np.testing.assert_allclose(out, ref, rtol=1e-12)


def test_banded_fill_all_or_nothing_known():
    img = np.random.default_rng(1).random((9, 11, 3))
    for known in (np.zeros((9, 11), bool), np.ones((9, 11), bool)):
        out = img.copy()
        push_pull_fill_banded(out, known, band=4, small=4)
        assert np.array_equal(out, img)
