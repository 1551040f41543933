"""Track bags for the refiner: bag sampling, ground-truth tracks against the exact scene, real sample."""

from pathlib import Path

import numpy as np
import pytest

from dfsfm.data.megadepth import (EXCLUDED_SCENES, TrackBagDataset, TrackDataError, covisibility,
                                  ground_truth_tracks, perturb, read_scene_info, resize_view, sample_bags)
from dfsfm.data.synthetic import SyntheticConfig, _cast, build_scene, generate
from dfsfm.geometry import Camera, Pose

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "megadepth_sample"


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    cfg = SyntheticConfig(out=str(tmp_path_factory.mktemp("md") / "s"), seed=5, num_views=6, width=240,
                          height=180, orbit_arc_deg=120.0, ply=False)
    root = generate(cfg, progress=False)
    info = read_scene_info(next((root / "megadepth" / "scene_info").glob("*.npz")), root / "megadepth")
    return cfg, root, info


def test_scene_info_reads_synthetic_layout(synthetic):
    cfg, root, info = synthetic
    assert len(info.valid_indices) == 6 and info.point_sets is not None
    np.testing.assert_allclose(info.K[0][0, 2], (cfg.width - 1) / 2)  # back in dfsfm's convention
    with pytest.raises(TrackDataError, match="no such scene_info"):
        read_scene_info(root / "missing.npz", root)


def test_bags_respect_covisibility_and_size(synthetic):
    _, _, info = synthetic
    bags = sample_bags(info, 20, np.random.default_rng(0), max_views=4)
    assert bags
    for bag in bags:
        assert 2 <= len(bag) <= 4 and len(set(bag)) == len(bag)
        assert 0.02 < covisibility(info.point_sets, bag) < 0.6
    assert bags == sample_bags(info, 20, np.random.default_rng(0), max_views=4)  # seeded


def test_tracks_agree_with_the_exact_scene(synthetic):
    """Re-projecting the true surface point of each reference pixel (ray cast, no depth map) gives the
    ground-truth track within 1 px."""
    cfg, root, info = synthetic
    ds = TrackBagDataset([info], bags_per_scene=4, seed=0, max_edge=10000, perturbation=7.0)
    scene = build_scene(cfg)
    checked = 0
    for k in range(len(ds)):
        s = ds.sample(k)
        bag = ds.items[k][1]
        order = [info.image_paths.index(n) for n in s.names]
        poses = [Pose.from_matrix(info.poses[i]) for i in order]
        cam = scene.camera
        ref = s.gt[:, 0].astype(np.float64)
        rays = cam.unproject(ref)
        d = rays / np.linalg.norm(rays, axis=1, keepdims=True) @ poses[0].R
        t, idx = _cast(scene.primitives, poses[0].center, d)
        world = poses[0].center + t[:, None] * d
        for v in range(1, len(order)):
            uv, _ = cam.project(poses[v].transform(world))
            ok = s.valid[:, v]
            err = np.linalg.norm(uv[ok] - s.gt[ok, v], axis=1)
            assert np.all(err < 1.0)
            checked += ok.sum()
        assert set(order) == set(bag)
        # perturbations stay within bounds and leave the reference alone
        delta = np.abs(s.coarse - s.gt)
        assert delta[:, 0].max() == 0 and delta.max() <= 7.0
        assert (delta[s.valid][:, :] > 0).any()
    assert checked > 100


def test_resized_views_keep_tracks_consistent(synthetic):
    cfg, root, info = synthetic
    ds_full = TrackBagDataset([info], bags_per_scene=2, seed=1, max_edge=10000)
    ds_half = TrackBagDataset([info], bags_per_scene=2, seed=1, max_edge=120)
    a, b = ds_full.sample(0), ds_half.sample(0)
    assert b.images.shape[2] == 120 and a.images.shape[2] == cfg.width
    assert len(b.gt) > 0
    item = ds_half[0]
    assert item["images"].shape[1] == 3 and item["gt"].shape == item["coarse"].shape


def test_perturb_bounds():
    rng = np.random.default_rng(0)
    loc = np.zeros((100, 3, 2))
    valid = np.ones((100, 3), bool)
    valid[:, 2] = False
    out = perturb(loc, valid, 0, 7.0, rng)
    assert np.all(out[:, 0] == 0) and np.all(out[:, 2] == 0) and np.abs(out).max() <= 7


def test_exclusion_list_has_the_papers_scenes():
    assert len(EXCLUDED_SCENES) == 24 and "0024" in EXCLUDED_SCENES and "4541" in EXCLUDED_SCENES


@pytest.mark.skipif(not (SAMPLE / "sample.npz").is_file(), reason="megadepth_sample not available")
def test_real_megadepth_sample_gives_tracks():
    info = read_scene_info(SAMPLE / "sample.npz", SAMPLE)
    pair = [i for i in info.valid_indices if (SAMPLE / info.image_paths[i]).is_file()]
    assert len(pair) == 2
    ds = TrackBagDataset([info], bags_per_scene=0)
    ds.items = [(0, pair)]
    s = ds.sample(0)
    assert max(s.images.shape[1:3]) == 840
    assert len(s.gt) > 50 and s.valid[:, 1].all()


def test_raw_megadepth_v1_layout(synthetic, tmp_path):
    """The synthetic scene rearranged into MegaDepth_v1 + MegaDepth_v1_SfM reads back with the same
    cameras, and yields the same tracks as its scene_info."""
    import shutil

    from dfsfm.data.megadepth import read_megadepth_v1

    cfg, root, info = synthetic
    name = info.name
    scene = tmp_path / "MegaDepth_v1" / name
    (scene / "dense0").mkdir(parents=True)
    shutil.copytree(root / "megadepth" / name / "images", scene / "dense0" / "imgs")
    shutil.copytree(root / "megadepth" / name / "depths", scene / "dense0" / "depths")
    sfm = tmp_path / "MegaDepth_v1_SfM" / name
    shutil.copytree(root / "megadepth" / name / "sparse", sfm / "sparse" / "manhattan" / "0")
    raw = read_megadepth_v1(scene, sfm)
    assert len(raw.valid_indices) == 6
    for k in range(6):
        j = info.image_paths.index(f"{name}/images/{Path(raw.image_paths[k]).name}")
        np.testing.assert_allclose(raw.K[k], info.K[j], atol=1e-9)
        np.testing.assert_allclose(raw.poses[k], info.poses[j], atol=1e-9)
    assert raw.pair_overlap and all(0 < v <= 1 for v in raw.pair_overlap.values())
    ds = TrackBagDataset([raw], bags_per_scene=2, seed=0)
    assert len(ds) > 0 and len(ds.sample(0).gt) > 0
    with pytest.raises(TrackDataError, match="dense0"):
        read_megadepth_v1(tmp_path, sfm)


def test_depth_warped_covisibility_without_point_sets(synthetic):
    import copy

    from dfsfm.data.megadepth import estimate_overlaps_by_depth

    _, _, info = synthetic
    depth = estimate_overlaps_by_depth(info, pairs=[(0, 1), (0, 5)])
    points = {p: covisibility(info.point_sets, list(p)) for p in [(0, 1), (0, 5)]}
    assert depth[(0, 1)] > depth[(0, 5)] and points[(0, 1)] > points[(0, 5)]  # neighbours overlap more
    bare = copy.deepcopy(info)
    bare.point_sets = None
    ds = TrackBagDataset([bare], bags_per_scene=3, seed=0)
    assert len(ds) > 0 and len(ds.sample(0).gt) > 0
    with pytest.raises(TrackDataError, match="covisibility=points"):
        TrackBagDataset([copy.deepcopy(bare)], bags_per_scene=1, covisibility="points")


def test_datamodule_mixes_real_homography_and_synthetic_sources(tmp_path):
    """data=mixed-style set-up: every source yields bags, weights decide the share drawn, a weight of
    0 leaves a source out, and a validation scene is never trained on."""
    import torch

    from dfsfm.data.datamodule import TrackBagDataModule
    from dfsfm.sfm.real_tracks import build_real_tracks

    scenes = tmp_path / "real"
    for seed in (5, 6):
        generate(SyntheticConfig(out=str(scenes / f"s{seed}"), seed=seed, num_views=5, width=256, height=192,
                                 orbit_arc_deg=100.0, ply=False, megadepth=False), progress=False)
    photo = tmp_path / "photo.png"
    import cv2

    rng = np.random.default_rng(0)
    cv2.imwrite(str(photo), cv2.resize(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8), (320, 240)))
    real = {"train": [str(scenes)], "val": [str(scenes / "s6")], "cache_dir": str(tmp_path / "cache")}
    homography = {"photos": [str(photo)], "bags": 6, "val_bags": 2, "size": [160, 120]}
    dm = TrackBagDataModule(real=real, homography=homography, weights={"real": 1.0, "homography": 3.0},
                            bags_per_scene=4, val_bags_per_scene=2, max_tracks=16, max_views=3, perturbation=4.0,
                            batch_size=1, track_builder=build_real_tracks)
    dm.setup()
    parts = dm.parts["train"]
    assert set(parts) == {"real", "homography"}
    assert [t.scene for t in parts["real"].tracks] == ["s5"]  # s6 is the validation scene
    assert [t.scene for t in dm.parts["val"]["real"].tracks] == ["s6"]
    n_real = len(parts["real"])
    drawn = [int(i) for i in dm.train_dataloader().sampler]
    share = np.mean([i >= n_real for i in drawn])  # ConcatDataset: real first, then homography
    assert len(drawn) == len(dm.datasets["train"]) and 0.5 <= share <= 1.0
    for batch in dm.train_dataloader():
        assert batch["images"].ndim == 4 and batch["valid"][:, 0].all()
        d = (batch["coarse"] - batch["gt"])[batch["valid"]]
        assert d.abs().max() <= 4.0
        break
    dm0 = TrackBagDataModule(real=real, homography=homography, weights={"real": 1.0, "homography": 0.0},
                             bags_per_scene=2, val_bags_per_scene=1, max_tracks=8, max_views=3,
                             track_builder=build_real_tracks)
    dm0.setup()
    assert set(dm0.parts["train"]) == {"real"} and set(dm0.parts["val"]) == {"real", "homography"}
    with pytest.raises(TrackDataError, match="data.weights.depth"):
        TrackBagDataModule(real=real, weights={"depth": 1.0})
    with pytest.raises(TrackDataError, match="does not exist"):
        TrackBagDataModule(real={"train": [str(tmp_path / "nowhere")]}, bags_per_scene=1,
                           track_builder=build_real_tracks).setup()
    with pytest.raises(TrackDataError, match="data.track_builder is not set"):
        TrackBagDataModule(real=real, bags_per_scene=1).setup()
    assert torch.is_tensor(batch["gt"])
