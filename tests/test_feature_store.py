"""The refiner's features on disk (`refine.feature_store`): each image's map computed once whatever
the memory, read back exactly, keyed by the image and the refiner, safe against partial files; and
chunks scheduled by image."""

import numpy as np
import pytest
import torch

from dfsfm.models.refiner import FeatureMap, build_refiner
from dfsfm.sfm.feature_store import FeatureStore, image_digest, refiner_fingerprint
from dfsfm.sfm.refinement import (FeatureMemo, by_reference_image, build_segments, refine_observations,
                                  select_references, track_starts)


@pytest.fixture(scope="module")
def problem():
    """Six random images and 40 tracks of 2-5 views over them (a track sees distinct images)."""
    torch.manual_seed(0)
    net = build_refiner("cnn", dim=16, patch=9, search=3).eval()
    rng = np.random.default_rng(3)
    images = {f"{k}.png": (rng.random((60, 80, 3)) * 255).astype(np.uint8) for k in range(6)}
    names = {k + 1: f"{k}.png" for k in range(6)}
    lengths = rng.integers(2, 6, size=40)
    image_id = np.concatenate([rng.choice(np.arange(1, 7), n, replace=False) for n in lengths])
    point_id = np.repeat(np.arange(40), lengths)
    loc = rng.uniform(5, 55, size=(len(image_id), 2))
    starts = track_starts(point_id)
    seg = build_segments(starts, select_references(rng.random(len(image_id)), starts), 3)
    return net, images, names, image_id, loc, seg


def counting(images):
    loads = []

    def load(name):
        loads.append(name)
        return images[name]
    return load, loads


def test_each_image_is_computed_once_whatever_the_memory(problem, tmp_path):
    net, images, names, image_id, loc, seg = problem
    plain, var = refine_observations(net, images.__getitem__, names, image_id, loc, seg, progress=False,
                                     feature_memo=FeatureMemo(1 << 30))
    # no memory at all, small chunks: without a store every chunk computes its images again
    memo = FeatureMemo(0)
    refine_observations(net, images.__getitem__, names, image_id, loc, seg, chunk_observations=10,
                        progress=False, feature_memo=memo)
    assert memo.report()["max_computed_per_image"] > 1
    # with a store: computed once each, then read back, and the result is the same
    memo = FeatureMemo(0, store=tmp_path / "features")
    for _ in range(2):  # two iterations
        out, v = refine_observations(net, images.__getitem__, names, image_id, loc, seg, chunk_observations=10,
                                     progress=False, feature_memo=memo)
        np.testing.assert_allclose(out, plain, atol=1e-5)
        np.testing.assert_allclose(v, var, rtol=1e-5, atol=1e-8)
    report = memo.report()
    assert report["computed"] == report["images"] == 6 and report["max_computed_per_image"] == 1
    assert report["read_from_store"] > 6 and report["store_mb"] > 0
    # a rerun (a new memo on the same folder) computes nothing
    rerun = FeatureMemo(1 << 30, store=tmp_path / "features")
    again, _ = refine_observations(net, images.__getitem__, names, image_id, loc, seg, progress=False,
                                   feature_memo=rerun)
    np.testing.assert_allclose(again, plain, atol=1e-5)
    assert rerun.report()["computed"] == 0 and rerun.report()["read_from_store"] == 6


def test_a_computed_map_is_used_through_its_file(problem, tmp_path):
    """With a store a computed map is not held on the heap: what the memo and a chunk hold is the
    file, memory-mapped (resident only where patches are read); without one it is in memory."""
    net, images, names, *_ = problem
    memo = FeatureMemo(1 << 30, store=tmp_path)
    fmap, s = memo.features(net, images.__getitem__, "0.png", 40, "cpu")
    (path,) = next(tmp_path.iterdir()).glob("*.npy")
    assert fmap.file == str(path) and memo.get("0.png")[0] is fmap and s == pytest.approx(0.5)
    assert memo.report()["computed"] == 1 and memo.report()["read_from_store"] == 0
    plain, _ = FeatureMemo(1 << 30).features(net, images.__getitem__, "0.png", 40, "cpu")
    assert plain.file is None and torch.equal(plain.rows, fmap.rows)


def test_stored_maps_are_exact_and_keyed_by_image_and_refiner(problem, tmp_path):
    net, images, *_ = problem
    for dtype in (torch.float16, torch.bfloat16):
        fmap = FeatureMap(torch.randn(1, 16, 7, 9), dtype)
        store = FeatureStore(tmp_path, net, 40, "float32", "cpu")
        store.save("abc", fmap)
        back = store.load("abc", 7, 9, "cpu")
        assert back.rows.dtype == dtype and torch.equal(back.rows, fmap.rows)
        torch.testing.assert_close(back.patches(torch.tensor([[3.3, 2.7]]), 5), fmap.patches(torch.tensor([[3.3, 2.7]]), 5))
        assert store.load("abc", 8, 9, "cpu") is None  # another size: not this map
        (store.folder / f"abc.{'bf16' if dtype == torch.bfloat16 else 'f16'}.npy").unlink()
    assert not list(store.folder.glob(".*.tmp"))  # nothing half-written left
    # what decides the features decides the folder: weights, max_edge, precision, device
    other = build_refiner("cnn", dim=16, patch=9, search=3)
    folders = {FeatureStore(tmp_path, net, 40, "float32", "cpu").folder,
               FeatureStore(tmp_path, other, 40, "float32", "cpu").folder,
               FeatureStore(tmp_path, net, 0, "float32", "cpu").folder,
               FeatureStore(tmp_path, net, 40, "mixed", "cpu").folder,
               FeatureStore(tmp_path, net, 40, "float32", "cuda").folder}
    assert len(folders) == 5
    assert refiner_fingerprint(net) == refiner_fingerprint(net)
    a = images["0.png"]
    assert image_digest(a) == image_digest(a.copy()) != image_digest(a[::-1])
    assert image_digest(a) != image_digest(a[:, :-1])


def test_a_damaged_file_is_computed_again(problem, tmp_path):
    net, images, names, image_id, loc, seg = problem
    memo = FeatureMemo(1 << 30, store=tmp_path)
    first, _ = refine_observations(net, images.__getitem__, names, image_id, loc, seg, progress=False,
                                   feature_memo=memo)
    files = sorted(next(tmp_path.iterdir()).glob("*.npy"))
    assert len(files) == 6
    files[0].write_bytes(files[0].read_bytes()[:200])  # a file cut short (a full disk, a copy stopped)
    rerun = FeatureMemo(1 << 30, store=tmp_path)
    again, _ = refine_observations(net, images.__getitem__, names, image_id, loc, seg, progress=False,
                                   feature_memo=rerun)
    np.testing.assert_allclose(again, first, atol=1e-5)
    assert rerun.report()["computed"] == 1 and rerun.report()["read_from_store"] == 5


def test_tracks_are_scheduled_by_reference_image(problem):
    _, _, _, image_id, _, seg = problem
    ordered = by_reference_image(seg, image_id)
    # the same segments, tracks whole and renumbered in order
    assert sorted(map(tuple, ordered.obs.tolist())) == sorted(map(tuple, seg.obs.tolist()))
    assert (np.diff(ordered.track) >= 0).all() and ordered.track[0] == 0
    assert len(np.unique(ordered.track)) == len(np.unique(seg.track))
    for t in np.unique(ordered.track):
        rows = ordered.obs[ordered.track == t]
        assert len(set(rows[:, 0])) == 1  # one reference per track
    ref_img = image_id[ordered.obs[:, 0]]
    assert (np.diff(ref_img) >= 0).all()  # grouped by the reference's image


def test_chunks_hold_the_images_the_feature_memory_holds(problem, tmp_path):
    """With a store a chunk takes the images whose maps fit the feature memory (whole tracks always),
    and refining in such chunks gives the same result."""
    from dfsfm.sfm.refinement import _chunks

    net, images, names, image_id, loc, seg = problem
    seg = by_reference_image(seg, image_id)
    spans = list(_chunks(seg, 10 ** 6, image_id, 3))
    assert len(spans) > 1 and spans[0][0] == 0 and spans[-1][1] == len(seg.obs)
    for s0, s1 in spans:
        assert s1 == len(seg.obs) or seg.track[s1] != seg.track[s1 - 1]  # never inside a track
        first = [s for s in range(s0, s1) if s == s0 or seg.track[s] != seg.track[s - 1]]
        held = set(image_id[seg.obs[s0:s1][seg.valid[s0:s1]]].tolist())
        assert len(held) <= 3 or len(first) == 1, (s0, s1, held)
    assert list(_chunks(seg, 10 ** 6)) == [(0, len(seg.obs))]  # observations alone: one chunk
    plain, var = refine_observations(net, images.__getitem__, names, image_id, loc, seg, progress=False,
                                     feature_memo=FeatureMemo(1 << 30))
    one = FeatureMemo(1 << 30).features(net, images.__getitem__, "0.png", 1024, "cpu")[0].nbytes
    memo = FeatureMemo(2 * one, store=tmp_path)  # two maps: chunks of the segments' 3 images
    out, v = refine_observations(net, images.__getitem__, names, image_id, loc, seg, progress=False,
                                 feature_memo=memo)
    np.testing.assert_allclose(out, plain, atol=1e-5)
    np.testing.assert_allclose(v, var, rtol=1e-5, atol=1e-8)
    assert memo.report()["computed"] == 6 and memo.report()["max_computed_per_image"] == 1


def test_a_chunk_asks_for_the_kept_maps_first(problem, tmp_path):
    """A chunk's images the memo holds are taken first, so a map read after them pushes out one the
    chunk does not need: no map is read twice for one chunk."""
    from dfsfm.sfm.refinement import chunk_features

    net, images, names, *_ = problem
    one = FeatureMemo(1 << 30).features(net, images.__getitem__, "0.png", 1024, "cpu")[0].nbytes
    memo = FeatureMemo(2 * one, store=tmp_path)
    for n in ("0.png", "1.png", "2.png"):  # the memo keeps 1 and 2 (0 pushed out)
        memo.features(net, images.__getitem__, n, 1024, "cpu")
    assert list(memo.items) == ["1.png", "2.png"]
    image_id = np.array([1, 2])  # image ids 1 and 2 are 0.png and 1.png
    maps, _ = chunk_features(net, images.__getitem__, names, image_id, np.array([[0, 1]]), memo, 1024, "cpu")
    assert set(maps) == {1, 2} and list(memo.items) == ["1.png", "0.png"]  # 2.png, unneeded, went
    assert memo.from_store["0.png"] == 1 and memo.from_store["1.png"] == 0
