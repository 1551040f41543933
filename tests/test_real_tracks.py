"""Ground-truth SIFT tracks of calibrated scenes (COLMAP triangulation with fixed GT cameras) and
the refiner bags cut from them."""

import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from dfsfm.data import real_tracks as rt
from dfsfm.data.real_tracks import RealTrackBagDataset, RealTracksError, cache_path
from dfsfm.sfm import real_tracks as real_tracks_builder
from dfsfm.sfm.real_tracks import build_real_tracks
from dfsfm.data.scene import read_scene
from dfsfm.data.synthetic import SyntheticConfig, depth_at, generate, read_depth_h5

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MAX_ERROR = 0.7


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    cfg = SyntheticConfig(out=str(tmp_path_factory.mktemp("rt") / "s"), seed=5, num_views=6, width=320,
                          height=240, orbit_arc_deg=120.0, texture="textured", ply=False, megadepth=False)
    return generate(cfg, progress=False)


@pytest.fixture(scope="module")
def tracks(scene_dir):
    return build_real_tracks(scene_dir, max_edge=1024, progress=False, num_threads=2)


def _check_projection(t, scene_dir, max_edge=None):
    """obs_xy == projection of `points` with the scene's GT cameras (rescaled to the working size)."""
    scene = read_scene(scene_dir)
    for i, view in enumerate(scene.views):
        sel = np.flatnonzero(t.obs_image == i)
        if not len(sel):
            continue
        K = view.K.copy()
        if max_edge is not None:  # original -> working scale, dfsfm convention
            W, H = 320, 240
            sx, sy = t.sizes[i, 0] / W, t.sizes[i, 1] / H
            K[0, 0] *= sx
            K[1, 1] *= sy
            K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
            K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        np.testing.assert_allclose(t.K[i], K, atol=1e-9)
        pc = view.cam_from_world.transform(t.points[t.obs_track[sel]])
        uv = pc[:, :2] / pc[:, 2:] @ K[:2, :2].T + K[:2, 2]
        np.testing.assert_allclose(uv, t.obs_xy[sel], atol=1e-6)


def test_tracks_against_exact_geometry(tracks, scene_dir):
    t = tracks
    assert t.num_tracks >= 30, t.num_tracks
    assert t.names == [f"{i:03d}.png" for i in range(6)]
    assert t.sizes.tolist() == [[320, 240]] * 6 and np.all(t.scale == 1.0)
    L = np.diff(t.track_start)
    assert L.min() >= 3 and L.sum() == t.num_observations == len(t.obs_xy) == len(t.obs_keypoint)
    assert t.points.shape == (t.num_tracks, 3)
    for k in range(t.num_tracks):  # one observation per image, sorted
        imgs, _ = t.track(k)
        assert np.all(np.diff(imgs) > 0)
    # every observation's GT location is within max_error of its SIFT keypoint, and is not the keypoint
    err = np.linalg.norm(t.obs_xy - t.obs_keypoint, axis=1)
    assert err.max() <= MAX_ERROR and err.mean() > 1e-3
    _check_projection(t, scene_dir)
    # the 3D points lie on the true surface: their depth agrees with each view's depth map
    rel = []
    for i in range(t.num_images):
        sel = t.obs_image == i
        if not sel.any():
            continue
        uv, z = t.project(t.points[t.obs_track[sel]], i)
        d = depth_at(read_depth_h5(scene_dir / "depths" / f"{i:03d}.h5"), uv)
        ok = d > 0
        assert ok.mean() > 0.95
        rel.append(np.abs(d[ok] - z[ok]) / z[ok])
    rel = np.concatenate(rel)
    assert np.median(rel) < 3e-3 and np.quantile(rel, 0.95) < 2e-2, (np.median(rel), np.quantile(rel, 0.95))
    # images at the working scale
    im = t.load_image(2)
    assert im.shape == (240, 320, 3) and im.dtype == np.uint8


def test_smaller_max_edge_scales_K_and_tracks(scene_dir):
    t = build_real_tracks(scene_dir, max_edge=200, min_views=2, progress=False, num_threads=2)
    assert t.sizes.tolist() == [[200, 150]] * 6 and np.allclose(t.scale, 200 / 320)
    assert t.num_tracks > 0 and t.max_edge == 200
    _check_projection(t, scene_dir, max_edge=200)
    assert np.linalg.norm(t.obs_xy - t.obs_keypoint, axis=1).max() <= MAX_ERROR
    assert t.load_image(0).shape == (150, 200, 3)


def test_max_tracks_cap(scene_dir, tracks):
    t = build_real_tracks(scene_dir, max_tracks=10, progress=False, num_threads=2)
    assert t.num_tracks == 10 and t.track_start[-1] == t.num_observations
    # the kept tracks are a subset of the full set
    full = {tuple(np.round(p, 9)) for p in tracks.points}
    assert all(tuple(np.round(p, 9)) in full for p in t.points)
    none = build_real_tracks(scene_dir, min_views=7, progress=False, num_threads=2)  # 6 views only
    assert none.num_tracks == 0 and none.track_start.tolist() == [0] and none.points.shape == (0, 3)
    assert len(RealTrackBagDataset([none], bags_per_scene=2)) == 0


def test_cache_reuse_and_corruption(scene_dir, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    a = build_real_tracks(scene_dir, cache_dir=cache, progress=False, num_threads=2)
    files = list(cache.glob("*.npz"))
    assert len(files) == 1 and files[0].name.startswith("s-")

    def boom(*args, **kwargs):
        raise AssertionError("SIFT extraction ran although the cache holds the result")

    with monkeypatch.context() as m:
        m.setattr(real_tracks_builder, "_sift_database", boom)
        b = build_real_tracks(scene_dir, cache_dir=cache, progress=False)
        for k in rt._ARRAYS:
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
        assert a.names == b.names and a.scene == b.scene and b.root == Path(scene_dir)
        with pytest.raises(AssertionError, match="SIFT extraction ran"):  # other arguments: another key
            build_real_tracks(scene_dir, cache_dir=cache, max_error=0.5, progress=False)
    files[0].write_bytes(files[0].read_bytes()[:100])  # truncated
    with pytest.warns(UserWarning, match="unreadable track cache"):
        c = build_real_tracks(scene_dir, cache_dir=cache, progress=False, num_threads=2)
    assert c.num_tracks == a.num_tracks and c.num_tracks > 0
    b = build_real_tracks(scene_dir, cache_dir=cache, progress=False)  # rewritten: loads cleanly
    np.testing.assert_array_equal(b.points, c.points)


def test_cache_key_follows_content(scene_dir, tmp_path):
    copy = tmp_path / "s"
    shutil.copytree(scene_dir, copy)
    key = rt.cache_key("s", rt.scene_signature(copy, read_scene(copy).names), 1024, 3, 0.7, None)
    pose = copy / "poses" / "001.txt"
    m = np.loadtxt(pose)
    m[0, 3] += 0.01
    np.savetxt(pose, m)
    key2 = rt.cache_key("s", rt.scene_signature(copy, read_scene(copy).names), 1024, 3, 0.7, None)
    assert cache_path(tmp_path, "s", key) != cache_path(tmp_path, "s", key2)


def test_missing_poses_is_a_clear_error(scene_dir, tmp_path):
    copy = tmp_path / "noposes"
    shutil.copytree(scene_dir / "images", copy / "images")
    shutil.copytree(scene_dir / "intrins", copy / "intrins")
    with pytest.raises(RealTracksError, match=re.escape(str(copy)) + ".*poses/"):
        build_real_tracks(copy, progress=False)
    shutil.rmtree(copy / "intrins")
    with pytest.raises(RealTracksError, match="intrins/"):
        build_real_tracks(copy, progress=False)


def test_bag_dataset(tracks):
    import torch

    from dfsfm.data.megadepth import collate_bags

    ds = RealTrackBagDataset([tracks], bags_per_scene=6, seed=3, max_views=4, max_tracks=20,
                             perturbation=4.0, min_shared=8)
    assert len(ds) == 6
    shared = RealTrackBagDataset.shared_tracks(tracks)
    for k in range(len(ds)):
        s, bag = ds.items[k]
        assert 2 <= len(bag) <= 4 and len(set(bag)) == len(bag)
        assert all(shared[bag[0], q] >= 8 for q in bag[1:])
        b = ds.sample(k)
        T, V = b.gt.shape[:2]
        assert V == len(bag) and 0 < T <= 20 and b.coarse.shape == (T, V, 2) and b.valid.shape == (T, V)
        assert b.images.shape == (V, 240, 320, 3) and b.images.dtype == np.uint8
        assert b.names[0] == f"{tracks.scene}/{tracks.names[bag[0]]}"  # reference first
        assert b.valid[:, 0].all() and b.valid[:, 1:].any(1).all()
        delta = np.abs(b.coarse - b.gt)
        assert delta[:, 0].max() == 0 and delta.max() <= 4.0 and delta[b.valid[:, 1:].nonzero()[0]].max() > 0
        assert np.all(delta[~b.valid] == 0)
        # gt is the tracks' ground truth for the bag's images
        for t_i in range(T):
            for v in range(V):
                if b.valid[t_i, v]:
                    sel = (tracks.obs_image == bag[v])
                    d = np.linalg.norm(tracks.obs_xy[sel] - b.gt[t_i, v], axis=1)
                    assert d.min() < 1e-3
    # determinism: same seed -> same bags and items
    ds2 = RealTrackBagDataset([tracks], bags_per_scene=6, seed=3, max_views=4, max_tracks=20)
    assert ds2.items == ds.items
    a, b = ds[1], ds2[1]
    for key in ("images", "gt", "coarse", "valid"):
        assert torch.equal(a[key], b[key])
    assert a["images"].shape[1] == 3 and a["images"].dtype == torch.float32 and a["images"].max() <= 1
    batch = collate_bags([ds[0], ds[1]])
    assert batch["images"].shape[0] == ds[0]["images"].shape[0] + ds[1]["images"].shape[0]
    assert batch["gt"].shape[0] == ds[0]["gt"].shape[0] + ds[1]["gt"].shape[0]


def test_bag_dataset_without_covisible_pairs(tracks):
    ds = RealTrackBagDataset([tracks], bags_per_scene=3, min_shared=10 ** 6)
    assert len(ds) == 0


@pytest.mark.skipif(not (DATA / "mobilebrick" / "poses").is_dir(), reason="mobilebrick scene not available")
def test_real_mobilebrick_tracks():
    start = time.perf_counter()
    t = build_real_tracks(DATA / "mobilebrick", max_edge=1024, progress=False, num_threads=2)
    seconds = time.perf_counter() - start
    print(f"mobilebrick: {t.num_tracks} tracks, {t.num_observations} observations in {seconds:.1f} s")
    assert t.num_tracks >= 100
    assert int(t.sizes.max()) == 1024
    assert np.linalg.norm(t.obs_xy - t.obs_keypoint, axis=1).max() <= MAX_ERROR
    ds = RealTrackBagDataset([t], bags_per_scene=2, max_views=3, max_tracks=64)
    b = ds.sample(0)
    assert b.gt.shape[0] == 64 and b.images.shape[0] == 3
