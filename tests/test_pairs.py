"""Pair selection: counts, ordering, natural sort, retrieval of a near-duplicate (mean, GeM, VLAD),
the sparse-inlier pre-screen, configs."""

from pathlib import Path

import cv2
import numpy as np
import pytest
from hydra.utils import instantiate
from omegaconf import OmegaConf
from PIL import Image
from skimage import data

from dfsfm.sfm.pairs import (AutoPairs, ExhaustivePairs, GlobalDescriptor, RetrievalPairs, SequentialPairs,
                             SparseInliers, VLADDescriptors, exhaustive_pairs, folder_loader, global_descriptors,
                             pairs_from_similarity, prescreen_pairs, query_expansion, retrieval_pairs,
                             sequential_pairs, spherical_kmeans, vlad)

CONF = Path(__file__).resolve().parents[1] / "conf" / "pairs"
# similarities of four images a-d: each row's order of the others is what the retrieval tests rank by
SIM4 = np.array([[9, 5, 1, 0],
                 [5, 9, 4, 1],
                 [1, 4, 9, 2],
                 [0, 1, 2, 9]], float)


def assert_canonical(pairs, names):
    """i < j in input order, sorted by (i, j), unique."""
    index = {n: i for i, n in enumerate(names)}
    ij = [(index[a], index[b]) for a, b in pairs]
    assert all(i < j for i, j in ij)
    assert ij == sorted(set(ij))


@pytest.mark.parametrize("n", [0, 1, 2, 7])
def test_exhaustive_counts(n):
    names = [f"im{i}.jpg" for i in range(n)][::-1]
    pairs = exhaustive_pairs(names)
    assert len(pairs) == n * (n - 1) // 2
    assert_canonical(pairs, names)
    assert ExhaustivePairs()(names, None) == pairs


def test_duplicate_names_rejected():
    with pytest.raises(ValueError, match="unique"):
        exhaustive_pairs(["a", "b", "a"])


@pytest.mark.parametrize("n,window", [(10, 1), (10, 3), (5, 4), (5, 10)])
def test_sequential_counts(n, window):
    names = [f"frame{i}.png" for i in range(n)]
    pairs = sequential_pairs(names, window)
    w = min(window, n - 1)
    assert len(pairs) == sum(min(w, n - 1 - r) for r in range(n))
    assert_canonical(pairs, names)
    assert all(int(b[5:-4]) - int(a[5:-4]) <= window for a, b in pairs)
    if window >= n - 1:
        assert pairs == exhaustive_pairs(names)


def test_sequential_loop_closure():
    names = [f"{i}.jpg" for i in range(10)]
    pairs = sequential_pairs(names, 3, loop_closure=True)
    assert len(pairs) == 10 * 3
    assert ("0.jpg", "9.jpg") in pairs and ("1.jpg", "8.jpg") in pairs and ("0.jpg", "6.jpg") not in pairs
    assert_canonical(pairs, names)
    assert sequential_pairs(names[:3], 5, loop_closure=True) == exhaustive_pairs(names[:3])


def test_sequential_uses_natural_order_not_input_order():
    names = ["img10.jpg", "img2.jpg", "img1.jpg", "IMG3.jpg", "img11.jpg"]
    pairs = sequential_pairs(names, 1)
    # neighbours in natural order: 1-2, 2-3, 3-10, 10-11; tuples follow the input order
    assert set(pairs) == {("img2.jpg", "img1.jpg"), ("img2.jpg", "IMG3.jpg"), ("img10.jpg", "IMG3.jpg"),
                          ("img10.jpg", "img11.jpg")}
    assert_canonical(pairs, names)
    assert SequentialPairs(window=1)(names, None) == pairs
    with pytest.raises(ValueError):
        SequentialPairs(window=0)


def test_pairs_from_similarity_top_k_union_and_ties():
    names = ["a", "b", "c", "d"]
    sim = SIM4
    assert pairs_from_similarity(sim, names, 1) == [("a", "b"), ("b", "c"), ("c", "d")]
    assert pairs_from_similarity(sim, names, 10) == exhaustive_pairs(names)  # min(top_k, n - 1)
    ties = np.ones((4, 4))
    # ties go to the lowest index: a->b, b->a, c->a, d->a
    assert pairs_from_similarity(ties, names, 1) == [("a", "b"), ("a", "c"), ("a", "d")]
    assert pairs_from_similarity(np.ones((1, 1)), ["a"], 3) == []
    with pytest.raises(ValueError):
        pairs_from_similarity(sim, names[:3], 1)


def scene_images():
    """Six unrelated textured images and a near-duplicate (small homography + gain) of the first."""
    sources = [data.astronaut(), data.coffee(), data.chelsea(), data.rocket(), data.camera(), data.brick()]
    images = []
    for im in sources:
        if im.ndim == 2:
            im = np.repeat(im[..., None], 3, axis=2)
        images.append(cv2.resize(im, (320, 240), interpolation=cv2.INTER_AREA))
    H = np.array([[0.97, 0.03, 6.0], [-0.03, 0.97, 5.0], [0.0, 0.0, 1.0]])
    dup = cv2.warpPerspective(images[0], H, (320, 240), borderMode=cv2.BORDER_REFLECT)
    images.append(np.clip(dup.astype(np.float32) * 0.9 + 10, 0, 255).astype(np.uint8))
    return images


@pytest.fixture(scope="module")
def describe():
    return GlobalDescriptor(resize_max=320)


def test_retrieval_ranks_near_duplicate_first(describe):
    images = scene_images()
    desc = global_descriptors(images, describe)
    assert desc.shape == (7, 64) and desc.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    sim = desc @ desc.T
    np.fill_diagonal(sim, -np.inf)
    assert np.unravel_index(np.argmax(sim), sim.shape) in {(0, 6), (6, 0)}
    pairs = retrieval_pairs(images, top_k=1, describe=describe)
    assert ("0", "6") in pairs and len(pairs) <= 7
    assert_canonical(pairs, [str(i) for i in range(7)])
    assert len(retrieval_pairs(images, top_k=50, describe=describe)) == 21  # min(top_k, n - 1)


def test_retrieval_from_files_and_selector(tmp_path, describe):
    images = scene_images()
    names = [f"view{i}.png" for i in range(len(images))]
    for name, im in zip(names, images):
        Image.fromarray(im).save(tmp_path / name)
    paths = [tmp_path / n for n in names]
    by_path = retrieval_pairs(paths, top_k=2, describe=describe)
    assert (str(paths[0]), str(paths[6])) in by_path
    selector = RetrievalPairs(top_k=2, resize_max=320, descriptor="mean", query_expansion=0)  # as `describe`
    by_name = selector(names, folder_loader(tmp_path))
    assert by_name == [(Path(a).name, Path(b).name) for a, b in by_path]
    assert selector(names[:1], folder_loader(tmp_path)) == []
    with pytest.raises(ValueError, match="image_loader"):
        selector(names, None)


@pytest.mark.parametrize("pooling", ["mean", "gem"])
def test_descriptor_prefers_the_near_duplicate(pooling):
    g = GlobalDescriptor(resize_max=320, pooling=pooling)
    images = scene_images()
    same = g(images[0]) @ g(images[6])
    others = max(g(images[0]) @ g(im) for im in images[1:6])
    assert same > others


def test_pair_configs_instantiate():
    names = [f"{i:03d}.jpg" for i in range(6)]
    expected = {"exhaustive": 15, "sequential": sum(min(5, 5 - r) for r in range(6))}
    for config in ("exhaustive", "sequential", "retrieval"):
        selector = instantiate(OmegaConf.load(CONF / f"{config}.yaml"))
        if config in expected:
            assert len(selector(names, None)) == expected[config]
        else:
            assert isinstance(selector, RetrievalPairs) and selector.top_k == 10
            images = dict(zip(names, scene_images()))
            pairs = selector(names, images.__getitem__)
            assert len(pairs) == 15  # top_k = 10 >= n - 1: every pair


def test_auto_pairs_are_exhaustive_up_to_the_threshold_then_retrieval():
    images = scene_images()
    names = [f"view{i}.png" for i in range(len(images))]
    loader = dict(zip(names, images)).__getitem__
    small = AutoPairs(max_exhaustive=7, top_k=1, resize_max=320)
    assert small(names, loader) == exhaustive_pairs(names) and small.last == "exhaustive"
    large = AutoPairs(max_exhaustive=6, top_k=1, resize_max=320)
    pairs = large(names, loader)
    assert pairs == RetrievalPairs(top_k=1, resize_max=320)(names, loader)
    assert len(pairs) < 21 and ("view0.png", "view6.png") in pairs and large.last.startswith("retrieval")
    with pytest.raises(ValueError, match="max_exhaustive"):
        AutoPairs(max_exhaustive=1)
    auto = instantiate(OmegaConf.load(CONF / "auto.yaml"))
    assert isinstance(auto, AutoPairs) and auto.max_exhaustive >= 20
    assert auto.retrieval.options["descriptor"] == "vlad" and auto.retrieval.prescreen_min_inliers == 0


# ---- VLAD ----------------------------------------------------------------------------------------
def test_spherical_kmeans_is_seeded_and_finds_separated_clusters():
    rng = np.random.default_rng(3)
    axes = np.eye(8, dtype=np.float32)[:3]
    x = np.concatenate([a + 0.05 * rng.standard_normal((40, 8)).astype(np.float32) for a in axes])
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    c = spherical_kmeans(x, 3, seed=0)
    assert c.shape == (3, 8) and c.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(c, axis=1), 1.0, atol=1e-5)
    assert sorted(np.argmax(c @ axes.T, axis=1)) == [0, 1, 2]  # one centre per cluster
    np.testing.assert_array_equal(c, spherical_kmeans(x, 3, seed=0))
    assert spherical_kmeans(x[:2], 5).shape == (2, 8)  # k' = min(k, N)
    assert spherical_kmeans(np.zeros((0, 8), np.float32), 4).shape == (0, 8)


def test_vlad_normalisation():
    centres = np.eye(4, dtype=np.float32)[:2]  # (2, 4)
    local = np.array([[1, 0, 0, 0], [0.8, 0.6, 0, 0], [0, 0.6, 0.8, 0]], np.float32)
    v = vlad(local, centres, power=1.0)
    assert v.shape == (8,) and v.dtype == np.float32 and abs(np.linalg.norm(v) - 1) < 1e-6
    # centre 0 gets the residuals of the first two, centre 1 the third's; each block is intra-normalised
    r0 = (local[0] - centres[0]) + (local[1] - centres[0])
    r1 = local[2] - centres[1]
    expected = np.concatenate([r0 / np.linalg.norm(r0), r1 / np.linalg.norm(r1)]) / np.sqrt(2)
    np.testing.assert_allclose(v, expected, atol=1e-6)
    root = vlad(local, centres, power=0.5)
    np.testing.assert_allclose(root, np.sign(expected) * np.sqrt(np.abs(expected)) /
                               np.linalg.norm(np.sqrt(np.abs(expected))), atol=1e-6)
    assert not vlad(np.zeros((0, 4), np.float32), centres).any()  # no local descriptor: zeros


def test_query_expansion():
    desc = np.array([[1, 0, 0], [0.8, 0.6, 0], [0, 0.6, 0.8], [0, 0, 1]], np.float32)
    np.testing.assert_array_equal(query_expansion(desc, 0), desc)  # 0: unchanged
    one = query_expansion(desc, 1)
    np.testing.assert_allclose(np.linalg.norm(one, axis=1), 1.0, atol=1e-6)
    # row 0's nearest other row is row 1: their normalised sum
    np.testing.assert_allclose(one[0], (desc[0] + desc[1]) / np.linalg.norm(desc[0] + desc[1]), atol=1e-6)
    assert query_expansion(desc, 10).shape == (4, 3)  # m = min(m, n - 1)
    np.testing.assert_allclose(query_expansion(desc, 3), np.tile(desc.sum(0) / np.linalg.norm(desc.sum(0)), (4, 1)),
                               atol=1e-6)  # everything: every row the collection's mean
    assert query_expansion(desc[:1], 3).shape == (1, 3)


@pytest.fixture(scope="module")
def vlad_describe():
    return VLADDescriptors(resize_max=320, keypoints=512, centres=8)


def test_vlad_descriptors_rank_the_near_duplicate_first_and_are_deterministic(vlad_describe):
    images = scene_images()
    desc = global_descriptors(images, vlad_describe)
    assert desc.shape == (7, 8 * 64) and desc.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    sim = desc @ desc.T
    np.fill_diagonal(sim, -np.inf)
    assert np.argmax(sim[0]) == 6 and np.argmax(sim[6]) == 0
    again = VLADDescriptors(resize_max=320, keypoints=512, centres=8).describe(images)
    np.testing.assert_array_equal(desc, again)  # a fresh instance: the same vocabulary and rows
    pairs = retrieval_pairs(images, top_k=1, describe=vlad_describe)
    assert ("0", "6") in pairs
    assert vlad_describe.describe([]).shape == (0, 8 * 64)
    with pytest.raises(ValueError, match="centres"):
        VLADDescriptors(centres=0)


def test_vlad_loads_each_image_once_and_can_learn_on_a_subset(vlad_describe):
    images = scene_images()
    calls = []

    def image(i):
        calls.append(i)
        return images[i]

    full = vlad_describe.describe_indexed(len(images), image)
    assert sorted(calls) == list(range(7))  # each image once, the vocabulary's first
    np.testing.assert_array_equal(full, vlad_describe.describe(images))
    subset = VLADDescriptors(resize_max=320, keypoints=512, centres=8, vocabulary_images=3)
    calls.clear()
    part = subset.describe_indexed(len(images), image)
    assert calls[:3] == [0, 3, 6] and sorted(calls) == list(range(7))  # spread over the collection
    np.testing.assert_allclose(np.linalg.norm(part, axis=1), 1.0, atol=1e-5)
    sim = part @ part.T
    np.fill_diagonal(sim, -np.inf)
    assert np.argmax(sim[0]) == 6


def test_smallest_top_k():
    from dfsfm.eval.pair_recall import smallest_top_k

    names = ["a", "b", "c", "d"]
    sim = SIM4
    used = {frozenset(p) for p in [("a", "b"), ("c", "d"), ("a", "d")]}
    # a-b and c-d at top 1 (b's first is a, d's first is c); a-d needs top 3 (d's list: c, b, a)
    assert smallest_top_k(sim, names, used, 0.6) == 1
    assert smallest_top_k(sim, names, used, 0.95) == 3
    for k in (1, 3):
        selected = {frozenset(p) for p in pairs_from_similarity(sim, names, k)}
        assert len(used & selected) == (2 if k == 1 else 3)
    assert smallest_top_k(sim, names, set()) == 0


@pytest.mark.parametrize("descriptor", ["vlad", "mean"])
def test_retrieval_selector_descriptors(descriptor):
    images = scene_images()
    names = [f"view{i}.png" for i in range(len(images))]
    loader = dict(zip(names, images)).__getitem__
    # the descriptor alone (query_expansion=0): on 7 images, 3 expansion neighbours average half the collection
    selector = RetrievalPairs(top_k=1, descriptor=descriptor, resize_max=320, vlad_centres=8, vlad_keypoints=512,
                              query_expansion=0)
    assert ("view0.png", "view6.png") in selector(names, loader)
    sim = selector.similarity(names, loader)
    assert sim.shape == (7, 7) and np.allclose(np.diag(sim), 1.0, atol=1e-5)


def test_retrieval_selector_options():
    assert RetrievalPairs().options["descriptor"] == "vlad"
    assert RetrievalPairs(pooling="gem").options["descriptor"] == "gem"  # the old option's name
    with pytest.raises(ValueError, match="descriptor"):
        RetrievalPairs(descriptor="netvlad")
    with pytest.raises(ValueError, match="prescreen_min_inliers"):
        RetrievalPairs(prescreen_min_inliers=-1)
    with pytest.raises(ValueError, match="query_expansion"):
        RetrievalPairs(query_expansion=-1)


# ---- pre-screen ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sparse_inliers():
    return SparseInliers()


def test_prescreen_keeps_overlapping_pairs_at_any_quarter_turn(sparse_inliers):
    images = scene_images()
    images = [images[0], images[1], images[3], images[6], np.ascontiguousarray(np.rot90(images[6], 1))]
    names = ["a.png", "b.png", "c.png", "a_dup.png", "a_dup_turned.png"]
    loader = dict(zip(names, images)).__getitem__
    pairs = exhaustive_pairs(names)
    counts = {p: sparse_inliers(*p, loader) for p in pairs}
    overlapping = {("a.png", "a_dup.png"), ("a.png", "a_dup_turned.png"), ("a_dup.png", "a_dup_turned.png")}
    low = min(counts[p] for p in overlapping)
    high = max(v for p, v in counts.items() if p not in overlapping)
    assert low > 3 * high  # the turned duplicate too: the best quarter turn counts
    t = (low + high) // 2
    kept = prescreen_pairs(pairs, loader, t, sparse_inliers)
    assert kept == [p for p in pairs if p in overlapping]  # in their order
    assert prescreen_pairs(pairs, loader, 0) == pairs  # 0: off
    auto = AutoPairs(max_exhaustive=10, prescreen_min_inliers=t)
    auto.retrieval._inliers = sparse_inliers
    assert auto(names, loader) == kept and "pre-screened" in auto.last
