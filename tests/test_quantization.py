"""Match quantization: rounding, idempotence, one-to-one deduplication, per-image keypoint merging."""

import numpy as np
import pytest

from dfsfm.sfm.matchers import Matches
from dfsfm.sfm.quantization import (QuantizationStats, build_keypoints, quantize_matches, quantize_pairs,
                                    quantize_points)


def random_matches(rng, n, extent=64.0, score_levels=None):
    """`n` matches with points in ``[0, extent)^2``; dense enough that cells collide at r = 8.
    With `score_levels`, scores are drawn from that many values so that ties occur."""
    k0 = rng.uniform(0, extent, (n, 2))
    k1 = rng.uniform(0, extent, (n, 2))
    if score_levels:
        scores = rng.integers(0, score_levels, n) / score_levels
    else:
        scores = rng.uniform(0, 1, n)
    return Matches(k0, k1, scores)


def cell(xy, r):
    return tuple(int(v) for v in np.floor(np.asarray(xy, dtype=np.float64) / r + 0.5))


def as_rows(m: Matches) -> set:
    return {(tuple(a), tuple(b), float(s)) for a, b, s in zip(m.kpts0.tolist(), m.kpts1.tolist(), m.scores)}


# ---- points ----------------------------------------------------------------------------------------
def test_rounding_values_half_up():
    x = np.array([0.0, 3.99, 4.0, 11.9, 12.0, -4.0, -4.01, -0.5, 99.4])
    xy = np.stack([x, x[::-1]], axis=1)
    expected = np.array([0, 0, 8, 8, 16, 0, -8, 0, 96], dtype=np.float64)
    out = quantize_points(xy, 8)
    assert out.dtype == np.float64 and out.shape == xy.shape
    np.testing.assert_array_equal(out[:, 0], expected)
    np.testing.assert_array_equal(out[:, 1], expected[::-1])
    # a non-integer cell size: multiples of 2.5, halves go up
    out = quantize_points([[1.25, 3.74], [-1.25, 6.2]], 2.5)
    np.testing.assert_array_equal(out, [[2.5, 2.5], [0.0, 5.0]])


@pytest.mark.parametrize("r", [8, 2, 3, 0.5, 0.1, 7.3])
def test_quantize_points_is_idempotent(r):
    rng = np.random.default_rng(1)
    xy = rng.uniform(-500, 3000, (2000, 2))
    q = quantize_points(xy, r)
    np.testing.assert_array_equal(quantize_points(q, r), q)
    assert np.all(np.abs(q - xy) <= r / 2 + 1e-9)


def test_r_zero_returns_points_unchanged():
    xy = np.random.default_rng(2).uniform(-1, 500, (50, 2)).astype(np.float32)
    out = quantize_points(xy, 0)
    np.testing.assert_array_equal(out, xy.astype(np.float64))
    with pytest.raises(ValueError):
        quantize_points(xy, -1)
    with pytest.raises(ValueError):
        quantize_points(xy, float("nan"))


# ---- one pair --------------------------------------------------------------------------------------
def test_dedup_keeps_best_match_per_cell_on_both_sides():
    kpts0 = [[1, 1], [-2, 2],      # cell (0, 0) of image 0, to two different cells of image 1
             [8, 9], [15, 17],     # cells (1, 1) and (2, 2) of image 0, to one cell of image 1
             [39, 41], [41.5, 38]]  # both cell (5, 5), both to cell (5, 5): a duplicate
    kpts1 = [[0.5, 0], [17, 1],
             [9, 7], [7, 9],
             [40, 40], [38.5, 41]]
    scores = [0.5, 0.9, 0.3, 0.7, 0.2, 0.6]
    out = quantize_matches(Matches(kpts0, kpts1, scores), 8)
    assert out.kpts0.dtype == out.kpts1.dtype == out.scores.dtype == np.float32
    np.testing.assert_array_equal(out.kpts0, [[0, 0], [16, 16], [40, 40]])
    np.testing.assert_array_equal(out.kpts1, [[16, 0], [8, 8], [40, 40]])
    np.testing.assert_array_equal(out.scores, np.float32([0.9, 0.7, 0.6]))


def test_mutual_best_drops_a_match_whose_other_side_prefers_another():
    # image-0 cell B's only match goes to image-1 cell Y, whose best match is cell A (0.8 > 0.7)
    m = Matches([[0, 0], [0, 0], [32, 0]], [[0, 0], [32, 0], [32, 0]], [0.9, 0.8, 0.7])
    out = quantize_matches(m, 8)
    assert as_rows(out) == {((0.0, 0.0), (0.0, 0.0), float(np.float32(0.9)))}


def test_ties_are_broken_by_cells_not_by_input_order():
    # cell (0, 0) of image 0 to cells (3, 0) and (1, 0) of image 1 with equal scores
    m = Matches([[0, 0], [1, 1]], [[24, 0], [8, 0]], [0.5, 0.5])
    for order in ([0, 1], [1, 0]):
        out = quantize_matches(m.select(np.array(order)), 8)
        np.testing.assert_array_equal(out.kpts1, [[8, 0]])  # the smaller (y, x) cell wins
        np.testing.assert_array_equal(out.kpts0, [[0, 0]])


def mutual_best_oracle(m: Matches, r):
    """Slow reference: the set of mutually best (cell0, cell1, score) rows, by brute force."""
    c0 = [cell(p, r) for p in m.kpts0]
    c1 = [cell(p, r) for p in m.kpts1]
    rank = [(-float(s), a[1], a[0], b[1], b[0]) for a, b, s in zip(c0, c1, m.scores)]
    kept = set()
    for i in range(len(m)):
        best0 = all(rank[i] <= rank[j] for j in range(len(m)) if c0[j] == c0[i])
        best1 = all(rank[i] <= rank[j] for j in range(len(m)) if c1[j] == c1[i])
        if best0 and best1:
            kept.add((tuple(float(v * r) for v in c0[i]), tuple(float(v * r) for v in c1[i]),
                      float(m.scores[i])))
    return kept


@pytest.mark.parametrize("seed", range(5))
def test_one_to_one_property_on_random_matches(seed):
    rng = np.random.default_rng(seed)
    m = random_matches(rng, 300, extent=80, score_levels=6 if seed % 2 else None)
    out = quantize_matches(m, 8)
    cells0 = [cell(p, 8) for p in out.kpts0]
    cells1 = [cell(p, 8) for p in out.kpts1]
    assert len(set(cells0)) == len(cells0) == len(out)
    assert len(set(cells1)) == len(cells1)
    # every kept match carries the best score of its cells, on both sides
    in0 = np.array([cell(p, 8) for p in m.kpts0])
    in1 = np.array([cell(p, 8) for p in m.kpts1])
    for a, b, s in zip(cells0, cells1, out.scores):
        assert s == m.scores[np.all(in0 == a, axis=1)].max()
        assert s == m.scores[np.all(in1 == b, axis=1)].max()
    assert as_rows(out) == mutual_best_oracle(m, 8)
    # sorted by the (y, x) cell of image 0
    assert cells0 == sorted(cells0, key=lambda c: (c[1], c[0]))


@pytest.mark.parametrize("r", [8, 0])
def test_result_does_not_depend_on_match_order_and_is_symmetric(r):
    rng = np.random.default_rng(7)
    m = random_matches(rng, 400, extent=96, score_levels=4)
    if r == 0:  # make exact duplicates and shared points exist
        m = Matches(np.concatenate([m.kpts0, m.kpts0[:50], m.kpts0[50:80]]),
                    np.concatenate([m.kpts1, m.kpts1[:50], m.kpts1[100:130]]),
                    np.concatenate([m.scores, m.scores[:50][::-1], m.scores[:30]]))
    out = quantize_matches(m, r)
    perm = rng.permutation(len(m))
    shuffled = quantize_matches(m.select(perm), r)
    np.testing.assert_array_equal(shuffled.kpts0, out.kpts0)
    np.testing.assert_array_equal(shuffled.kpts1, out.kpts1)
    np.testing.assert_array_equal(shuffled.scores, out.scores)
    swapped = quantize_matches(Matches(m.kpts1, m.kpts0, m.scores), r)
    assert as_rows(Matches(swapped.kpts1, swapped.kpts0, swapped.scores)) == as_rows(out)


@pytest.mark.parametrize("r", [8, 4, 0])
def test_quantize_matches_is_idempotent(r):
    m = random_matches(np.random.default_rng(3), 500, extent=200)
    once = quantize_matches(m, r, size0=(150, 120), size1=(200, 90))
    twice = quantize_matches(once, r, size0=(150, 120), size1=(200, 90))
    np.testing.assert_array_equal(twice.kpts0, once.kpts0)
    np.testing.assert_array_equal(twice.kpts1, once.kpts1)
    np.testing.assert_array_equal(twice.scores, once.scores)


def test_r_zero_collapses_only_exact_duplicates():
    rng = np.random.default_rng(4)
    k0 = rng.uniform(0, 100, (6, 2)).astype(np.float32)
    k1 = rng.uniform(0, 100, (6, 2)).astype(np.float32)
    # row 6 duplicates row 0 exactly (lower score); row 7 shares row 1's image-0 point only
    kpts0 = np.concatenate([k0, k0[[0]], k0[[1]]])
    kpts1 = np.concatenate([k1, k1[[0]], k1[[2]] + 0.25])
    scores = np.float32([0.5, 0.6, 0.7, 0.1, 0.2, 0.3, 0.4, 0.9])
    out = quantize_matches(Matches(kpts0, kpts1, scores), 0)
    assert len(out) == 7
    expected = as_rows(Matches(kpts0, kpts1, scores).select(np.array([0, 1, 2, 3, 4, 5, 7])))
    assert as_rows(out) == expected  # raw sub-pixel coordinates, bit for bit; row 0 keeps 0.5


def test_points_quantized_outside_the_image_are_dropped():
    # W = 101: x = 100.4 rounds to 104 > 100.5 (outside), x = 99 to 96 (inside); y = -5 to -8
    m = Matches([[99, 10], [100.4, 10], [10, -5], [-0.4, 47]], [[5, 5], [20, 5], [40, 5], [60, 30]],
                [0.5, 0.5, 0.5, 0.5])
    out = quantize_matches(m, 8, size0=(101, 50), size1=(70, 30))
    # (0, 48) is inside image 0, but its partner (64, 32) is outside image 1
    np.testing.assert_array_equal(out.kpts0, [[96, 8]])
    q = quantize_pairs({("a", "b"): m}, 8, sizes={"a": (101, 50), "b": (70, 30)})
    assert (q.stats.matches_in, q.stats.matches_inside, q.stats.matches_out) == (4, 1, 1)
    with pytest.raises(KeyError):
        quantize_pairs({("a", "b"): m}, 8, sizes={"a": (101, 50)})


def test_non_finite_input_is_rejected():
    with pytest.raises(ValueError, match="non-finite"):
        quantize_matches(Matches([[np.nan, 0]], [[0, 0]], [0.5]), 8)


def test_empty_matches():
    out = quantize_matches(Matches.empty(), 8)
    assert len(out) == 0 and out.kpts0.shape == (0, 2)
    kpts, idx = build_keypoints({("a", "b"): Matches.empty()}, 8)
    assert kpts["a"].shape == (0, 2) and kpts["b"].dtype == np.float64
    assert idx[("a", "b")].shape == (0, 2) and idx[("a", "b")].dtype == np.uint32


# ---- all pairs -------------------------------------------------------------------------------------
def test_points_of_one_cell_from_two_pairs_become_one_keypoint():
    ab = Matches([[16.2, 24.9]], [[100, 100]], [0.8])
    ac = Matches([[17.1, 23.6]], [[50, 60]], [0.6])
    kpts, idx = build_keypoints({("A", "B"): ab, ("A", "C"): ac}, 8)
    np.testing.assert_array_equal(kpts["A"], [[16, 24]])
    np.testing.assert_array_equal(idx[("A", "B")], [[0, 0]])
    np.testing.assert_array_equal(idx[("A", "C")], [[0, 0]])
    # raw points: two keypoints of A, unless the coordinates are identical
    kpts, idx = build_keypoints({("A", "B"): ab, ("A", "C"): ac}, 0)
    assert len(kpts["A"]) == 2
    np.testing.assert_array_equal(kpts["A"][idx[("A", "B")][:, 0]], ab.kpts0.astype(np.float64))
    np.testing.assert_array_equal(kpts["A"][idx[("A", "C")][:, 0]], ac.kpts0.astype(np.float64))
    same = Matches(ab.kpts0, [[50, 60]], [0.6])
    kpts, idx = build_keypoints({("A", "B"): ab, ("C", "A"): Matches(same.kpts1, same.kpts0, same.scores)}, 0)
    assert len(kpts["A"]) == 1
    np.testing.assert_array_equal(idx[("C", "A")], [[0, 0]])


@pytest.mark.parametrize("r", [8, 2, 0])
def test_index_matches_point_at_the_quantized_coordinates(r):
    rng = np.random.default_rng(5)
    names = ["im0", "im1", "sub/im2", "im3"]
    pairs = [(names[i], names[j]) for i in range(4) for j in range(i + 1, 4)]
    pair_matches = {p: random_matches(rng, 150, extent=120) for p in pairs}
    sizes = {n: (110, 100) for n in names}
    q = quantize_pairs(pair_matches, r, sizes)
    for name, k in q.keypoints.items():
        assert k.dtype == np.float64 and k.ndim == 2 and k.shape[1] == 2
        assert len(np.unique(k, axis=0)) == len(k)
        order = np.lexsort((k[:, 0], k[:, 1]))
        np.testing.assert_array_equal(order, np.arange(len(k)))  # sorted by (y, x)
        assert q.keypoint_scores[name].shape == (len(k),)
    for pair, m in pair_matches.items():
        expected = quantize_matches(m, r, sizes[pair[0]], sizes[pair[1]])
        idx = q.matches[pair]
        assert idx.dtype == np.uint32 and idx.shape == (len(expected), 2)
        assert len(np.unique(idx, axis=0)) == len(idx)
        np.testing.assert_array_equal(q.keypoints[pair[0]][idx[:, 0]], expected.kpts0.astype(np.float64))
        np.testing.assert_array_equal(q.keypoints[pair[1]][idx[:, 1]], expected.kpts1.astype(np.float64))
        np.testing.assert_array_equal(q.match_scores[pair], expected.scores)
    # a keypoint's score is the best score of the matches touching it
    best = {n: np.full(len(k), -1.0) for n, k in q.keypoints.items()}
    for pair, idx in q.matches.items():
        for side in (0, 1):
            np.maximum.at(best[pair[side]], idx[:, side].astype(np.int64), q.match_scores[pair])
    for name in names:
        np.testing.assert_array_equal(q.keypoint_scores[name], best[name].astype(np.float32))
    kpts, idx = build_keypoints(pair_matches, r, sizes)
    assert kpts.keys() == q.keypoints.keys() and idx.keys() == q.matches.keys()


def test_fragmentation_statistics_r8_vs_raw():
    """A sees the same 20 scene points in B and C, but at jittered places in each pair."""
    rng = np.random.default_rng(6)
    grid = np.stack(np.meshgrid(np.arange(5) * 16 + 8, np.arange(4) * 16 + 8), axis=-1).reshape(-1, 2)
    jitter = lambda: rng.uniform(-1, 1, grid.shape)  # noqa: E731
    ab = Matches(grid + jitter(), grid + 3 + jitter(), np.full(20, 0.9))
    ac = Matches(grid + jitter(), grid - 3 + jitter(), np.full(20, 0.8))
    coarse = quantize_pairs({("A", "B"): ab, ("A", "C"): ac}, 8).stats
    raw = quantize_pairs({("A", "B"): ab, ("A", "C"): ac}, 0).stats
    assert isinstance(coarse, QuantizationStats)
    assert coarse.keypoints_per_image == {"A": 20, "B": 20, "C": 20}
    assert raw.keypoints_per_image == {"A": 40, "B": 20, "C": 20}
    assert coarse.mean_keypoints_per_image == 20 < raw.mean_keypoints_per_image == pytest.approx(80 / 3)
    assert coarse.mean_matches_per_keypoint == pytest.approx(80 / 60)
    assert coarse.as_dict()["num_keypoints"] == 60 and coarse.matches_out == raw.matches_out == 40


def test_invalid_pair_sets_are_rejected():
    m = Matches([[0, 0]], [[1, 1]], [1.0])
    with pytest.raises(ValueError, match="both orders"):
        build_keypoints({("a", "b"): m, ("b", "a"): m}, 8)
    with pytest.raises(ValueError, match="self-pair"):
        build_keypoints({("a", "a"): m}, 8)
