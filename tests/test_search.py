"""Coarse-to-fine pyramid search (pedlog.perception.search): where the fine levels are scored, and that what they
score is exactly what the full pyramid scores there."""

from __future__ import annotations

import functools
import itertools
from pathlib import Path

import numpy as np
import pytest
from test_detector import model, scene  # noqa: F401  (model is a fixture)

from pedlog.perception import geometry, search
from pedlog.perception.detector import Candidates, Detector
from pedlog.tools.bench import SIZES, fit_frame, sample_frames
from pedlog.types import Mounting


def _keyed(c: Candidates) -> dict[tuple[int, int, int], float]:
    return {(int(lv), int(r), int(col)): float(s) for lv, (r, col), s in zip(c.level, c.cell, c.score, strict=True)}


def test_regions_grow_each_seed_by_the_margin_and_merge_close_ones() -> None:
    m = search.MARGIN_CELLS
    one = search.regions(np.array([[10, 20]]), (0, 99), 200)
    assert one == [(10 - m, 10 + m, 20 - m, 20 + m)]
    # Two seeds whose neighbourhoods come within the merging gap are one rectangle; far ones stay two.
    close = search.regions(np.array([[10, 20], [10, 20 + 2 * m + search.MERGE_CELLS]]), (0, 99), 200)
    assert close == [(10 - m, 10 + m, 20 - m, 20 + 3 * m + search.MERGE_CELLS)]
    far = search.regions(np.array([[10, 20], [60, 150]]), (0, 99), 200)
    assert sorted(far) == [(10 - m, 10 + m, 20 - m, 20 + m), (60 - m, 60 + m, 150 - m, 150 + m)]


def test_regions_stay_inside_the_band_and_ignore_seeds_far_from_it() -> None:
    assert search.regions(np.array([[5 - search.MARGIN_CELLS - 1, 0]]), (5, 30), 40) == []
    clipped = search.regions(np.array([[5, 0], [30, 39]]), (5, 30), 40)
    for r0, r1, c0, c1 in clipped:
        assert 5 <= r0 <= r1 <= 30 and 0 <= c0 <= c1 <= 39
    assert search.regions(np.array([[100, 10]]), (5, 30), 40) == []
    assert search.regions(np.zeros((0, 2), np.int64), (5, 30), 40) == []


def test_regions_covering_most_of_the_band_become_the_whole_band() -> None:
    cells = np.array([[r, c] for r in range(0, 10, 3) for c in range(0, 12, 3)])
    assert search.regions(cells, (0, 9), 12) == [(0, 9, 0, 11)]


def test_a_seed_maps_to_its_own_window_on_its_own_level() -> None:
    # A window's centre, mapped back onto the level it came from, is that window's cell (the mapping is consistent).
    sx, sy, pad, stride = 0.8, 0.8, (10, 20), 8
    rows, cols = np.array([3, 7]), np.array([5, 11])
    lx = cols * stride - pad[1] + 20.0
    ly = rows * stride - pad[0] + 36.0
    centres = np.stack([(lx + 0.5) / sx - 0.5, (ly + 0.5) / sy - 0.5], axis=1)
    cells = search.seed_cells(centres, (sx, sy), pad, (72, 40), stride)
    assert cells.tolist() == [[3, 5], [7, 11]]


def test_levels_are_coarse_every_few_levels_from_the_smallest() -> None:
    assert search.level_index(50.0, 50.0, 1.25) == 0 and search.level_index(50.0 * 1.25**4, 50.0, 1.25) == 4
    coarse = [k for k in range(10) if search.is_coarse(k)]
    assert coarse[0] == 0 and all(b - a == search.COARSE_EVERY for a, b in itertools.pairwise(coarse))
    assert 2 <= search.COARSE_EVERY <= 3  # every fine level is next to a coarse one (seeds come from distance 1)


def test_coarse_to_fine_scores_a_subset_of_the_full_pyramid_exactly(model: Path) -> None:  # noqa: F811
    img = scene([(60, 20, 150), (200, 40, 90), (270, 150, 60)])
    full = Detector(model, threshold=0.3, verifier=None, coarse_threshold=None)
    c2f = Detector(model, threshold=0.3, verifier=None, coarse_threshold=0.1)
    a, b = _keyed(full.candidates(img)), _keyed(c2f.candidates(img))
    assert b and set(b) <= set(a)
    assert all(b[k] == pytest.approx(a[k], abs=1e-6) for k in b)
    # Every person the full pyramid finds, coarse to fine finds too (the toy bar scores far above 0.1 a level off).
    assert len(c2f.detect(img)) == len(full.detect(img)) == 3


def test_coarse_to_fine_with_every_window_a_seed_is_the_full_pyramid() -> None:
    # The shipped first stage on a real frame: with threshold 0 every coarse window seeds its neighbours, so the fine
    # levels are scored whole and nothing may differ, not even the order.
    img = sample_frames()[0]
    full = Detector(threshold=0.3, verifier=None, threads=1, coarse_threshold=None)
    everything = Detector(threshold=0.3, verifier=None, threads=1, coarse_threshold=0.0)
    a, b = full.candidates(img), everything.candidates(img)
    assert np.array_equal(a.level, b.level) and np.array_equal(a.cell, b.cell)
    assert np.allclose(a.score, b.score, atol=1e-6)
    # At the working threshold: a subset with the same scores, and the fine levels' windows near people kept.
    c2f = _keyed(Detector(threshold=0.3, verifier=None, threads=1, coarse_threshold=search.COARSE_THRESHOLD).candidates(img))
    ref = _keyed(a)
    assert set(c2f) <= set(ref) and all(c2f[k] == pytest.approx(ref[k], abs=1e-5) for k in c2f)
    assert len(c2f) >= 0.8 * len(ref)


def test_with_the_ground_plane_a_coarse_level_seeds_people_below_its_own_band() -> None:
    # The bench's 1242x375 camera at 1.65 m and frame 56 of its log: the one person there is best found at a fine
    # level, and stands lower in the frame than the band of its nearest coarse level reaches (that band holds the
    # feet of people of the coarse level's own height). Only the coarse level's wider seeding band scores the window
    # that seeds the person's level. The first version lacked it and lost this person (and 40 of the bench log's
    # 165 detections); the full pyramid and coarse to fine now detect the same.
    camera, height = SIZES["1242x375"]
    feet_rows = functools.partial(geometry.feet_rows, camera, Mounting(height))
    img = fit_frame(sample_frames()[56], camera.width, camera.height)
    full = Detector(threads=1, coarse_threshold=None)
    c2f = Detector(threads=1)
    want, got = full.detect(img, feet_rows), c2f.detect(img, feet_rows)
    assert len(want) == 1 and len(got) == 1
    assert np.allclose(got.xyxy, want.xyxy, atol=1e-3) and np.allclose(got.score, want.score, atol=1e-5)
    a, b = _keyed(full.candidates(img, feet_rows)), _keyed(c2f.candidates(img, feet_rows))
    assert set(b) <= set(a) and all(b[k] == pytest.approx(a[k], abs=1e-5) for k in b)
