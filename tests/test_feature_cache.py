"""Cached backbone features: windows around real tracks give the same patches and loss as the
full feature maps, the cache is reused, and the training task runs on it."""

from pathlib import Path

import numpy as np
import pytest
import torch

from dfsfm.data.feature_cache import (CachedTrackDataset, build_feature_windows, collate_patches,
                                      window_radius)
from dfsfm.data.megadepth import TrackDataError
from dfsfm.sfm.real_tracks import build_real_tracks
from dfsfm.data.synthetic import SyntheticConfig, generate
from dfsfm.models.refiner import build_refiner, extract_patches, refinement_loss
from dfsfm.models.train import train
from test_train import ROOT

P = 4.0


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("fc")
    out = []
    for seed in (5, 6):
        cfg = SyntheticConfig(out=str(root / f"s{seed}"), seed=seed, num_views=5, width=256, height=192,
                              orbit_arc_deg=100.0, texture="textured", ply=False, megadepth=False)
        out.append(generate(cfg, progress=False))
    return out


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    # random DISK weights: the test is about the cache, not the features
    return build_refiner("disk", dim=128, pretrained=False, train_backbone=False, fusion="linear", patch=9,
                         search=1, temperature=0.05, readout_radius=2, pos_scale=0.0, blocks=1).eval()


def test_cached_windows_give_the_full_map_loss(scenes, net, tmp_path):
    rt = build_real_tracks(scenes[0], progress=False, num_threads=2)
    assert rt.num_tracks >= 10
    win = build_feature_windows(net, rt, tmp_path, perturbation=P, progress=False)
    assert win.radius == window_radius(9, P) and win.windows.dtype == np.float16
    ds = CachedTrackDataset([win], items=3, patch=9, tracks_per_item=16, perturbation=P)
    item = ds[0]
    valid, obs = item["valid"], item["obs"].numpy()
    assert torch.all(valid[:, 0]) and valid[:, 1:].any()
    d = (item["coarse"] - item["gt"])[valid]
    assert d.abs().max() <= P and d.abs().max() > 0.5
    assert torch.all(item["coarse"][:, 0] == item["gt"][:, 0])  # the reference is not perturbed
    np.testing.assert_allclose(item["gt"][valid].numpy(), rt.obs_xy[obs[valid.numpy()]], atol=1e-4)
    # the same patches from the full feature maps of the images
    images = torch.stack([torch.from_numpy(np.array(rt.load_image(i))).permute(2, 0, 1).float() / 255
                          for i in range(rt.num_images)])
    with torch.inference_mode():
        feats = net.features(images)
    index = torch.as_tensor(np.where(obs >= 0, rt.obs_image[np.maximum(obs, 0)], 0))
    full = extract_patches(feats, index, item["coarse"], 9) * valid[..., None, None, None]
    cached = item["patches"]
    scale = full.abs().max()
    assert (cached - full).abs().max() <= 2e-3 * scale  # float16 storage
    with torch.inference_mode():
        a = refinement_loss(net.match(cached, item["coarse"], valid), item["gt"], valid)
        b = refinement_loss(net(feats, index, item["coarse"], valid), item["gt"], valid)
    assert torch.isfinite(a) and abs(float(a) - float(b)) <= 1e-2 * abs(float(b))
    # a shifted window origin would not give the same patches: the check has power
    off = extract_patches(feats, index, item["coarse"] + 1.0, 9) * valid[..., None, None, None]
    assert (cached - off).abs().max() > 0.1 * scale
    # reused, not rebuilt: the memory-mapped file stays the same object on disk
    mtime = next(tmp_path.glob("*.windows.npy")).stat().st_mtime_ns
    again = build_feature_windows(net, rt, tmp_path, perturbation=P, progress=False)
    assert next(tmp_path.glob("*.windows.npy")).stat().st_mtime_ns == mtime
    np.testing.assert_array_equal(again.windows[:5], win.windows[:5])
    batch = collate_patches([ds[1], ds[2]])
    assert batch["patches"].shape[0] == batch["valid"].shape[0] == 32


def test_cache_needs_a_frozen_backbone(scenes, tmp_path):
    rt = build_real_tracks(scenes[0], progress=False, num_threads=2)
    cnn = build_refiner("cnn", dim=16, patch=9, search=1)
    with pytest.raises(TrackDataError, match="frozen backbone"):
        build_feature_windows(cnn, rt, tmp_path)
    net = build_refiner("disk", dim=128, pretrained=False, train_backbone=False, fusion="linear", patch=9, search=1)
    win = build_feature_windows(net, rt, tmp_path, perturbation=1.0, progress=False)
    with pytest.raises(TrackDataError, match="too small"):
        CachedTrackDataset([win], items=1, patch=9, perturbation=P)


def test_training_task_on_cached_real_tracks(scenes, tmp_path):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="train", overrides=[
            "experiment=refiner_disk", f"output={tmp_path}/run", f"data.train=[{scenes[0].parent}]",
            f"data.val=[{scenes[1]}]", f"data.cache_dir={tmp_path}/cache", "data.items=4", "data.val_items=1",
            "data.tracks_per_item=8", "model.net.patch=9",
            "trainer.max_steps=3", "trainer.val_check_interval=3", "model.heatmap_every=1"])
    out = train(cfg)
    assert out["metrics"]["train/before_median"] > 0 and "val/after_median" in out["metrics"]
    assert Path(out["checkpoints"]["last"]).is_file()
    # the validation scene was held out of training
    ds = out["trainer"].datamodule.datasets
    assert [s.tracks.scene for s in ds["train"].sources] == [scenes[0].name]
    assert [s.tracks.scene for s in ds["val"].sources] == [scenes[1].name]


def test_homography_bags_cached_like_the_images(net, tmp_path):
    import cv2

    from dfsfm.data.feature_cache import build_homography_windows
    from dfsfm.data.homography import HomographyBagDataset

    rng = np.random.default_rng(1)
    photo = tmp_path / "photo.png"
    cv2.imwrite(str(photo), cv2.resize(rng.integers(0, 255, (40, 50, 3), dtype=np.uint8), (300, 240)))
    ds = HomographyBagDataset([str(photo)], bags=2, size=(160, 128), max_tracks=12, max_views=3)
    win = build_homography_windows(net, ds, tmp_path / "cache", perturbation=P, progress=False)
    # the observations in cache order: bag, track, valid view
    rows = [(b, t, v) for b in range(len(ds)) for t, valid in enumerate(ds.sample(b).valid)
            for v in np.flatnonzero(valid)]
    assert win.tracks.num_observations == len(rows) == len(win.windows)
    item = CachedTrackDataset([win], items=1, patch=9, tracks_per_item=8, perturbation=P)[0]
    feats = {}
    for k in range(2):
        images = torch.from_numpy(ds.sample(k).images).permute(0, 3, 1, 2).float() / 255
        with torch.inference_mode():
            feats[k] = net.features(images)
    valid, obs = item["valid"], item["obs"]
    for t, v in zip(*np.nonzero(valid.numpy())):
        b, _, view = rows[int(obs[t, v])]
        ref = extract_patches(feats[b][view:view + 1], torch.zeros(1, 1, dtype=torch.long),
                              item["coarse"][t:t + 1, v:v + 1], 9)[0, 0]
        assert (item["patches"][t, v] - ref).abs().max() <= 2e-3 * ref.abs().max()
    again = build_homography_windows(net, ds, tmp_path / "cache", perturbation=P, progress=False)
    np.testing.assert_array_equal(again.tracks.obs_xy, win.tracks.obs_xy)
