"""Homographic track bags from photos: exact ground truth, coarse perturbation, determinism, format."""

import re
import socket

import cv2
import numpy as np
import pytest
import torch

from dfsfm.data.homography import SKIMAGE_PHOTOS, HomographyBagDataset, load_photo, resolve_photos
from dfsfm.data.megadepth import TrackDataError
from dfsfm.data.synthetic import bilinear
from dfsfm.data.megadepth import collate_bags


@pytest.fixture(scope="module")
def texture(tmp_path_factory):
    """A smooth random colour texture (values well above 0, so black means "outside the photo")."""
    rng = np.random.default_rng(7)
    noise = rng.normal(size=(480, 640, 3)).astype(np.float32)
    smooth = cv2.GaussianBlur(noise, (0, 0), sigmaX=4.0)
    smooth = (smooth - smooth.mean()) / smooth.std()
    img = np.clip(128 + 40 * smooth, 30, 225).astype(np.uint8)
    path = tmp_path_factory.mktemp("photos") / "texture.png"
    cv2.imwrite(str(path), img[..., ::-1])
    return path


def test_ground_truth_is_exact(texture):
    """Without photometric changes, the reference at gt[:, 0] and each query at gt[:, q] see the same
    intensities; a 1 px shift of the query locations breaks that. Valid queries have no black border
    within `margin`, and some queries inside the image are invalid because of it."""
    margin = 12
    ds = HomographyBagDataset([texture], bags=6, seed=3, photometric=False, strength=0.4, margin=margin,
                             max_tracks=10_000)
    errors, shifted, border_dropped = [], [], 0
    for k in range(len(ds)):
        b = ds.sample(k)
        ref = np.stack([bilinear(b.images[0, ..., c], b.gt[:, 0]) for c in range(3)], -1)
        for q in range(1, len(b.images)):
            v = b.valid[:, q]
            query = b.images[q]
            at = np.stack([bilinear(query[..., c], b.gt[v, q]) for c in range(3)], -1)
            off = np.stack([bilinear(query[..., c], b.gt[v, q] + [1.0, 0.0]) for c in range(3)], -1)
            errors.append(np.abs(at - ref[v]).ravel())
            shifted.append(np.abs(off - ref[v]).ravel())
            for x, y in np.rint(b.gt[v, q]).astype(int):
                window = query[y - margin + 1:y + margin, x - margin + 1:x + margin]
                assert (window.max(-1) > 0).all(), "a valid query sees the black border"
            g = b.gt[:, q]
            inside = ((g >= -0.5 + margin) & (g < np.array(ds.size) - 0.5 - margin)).all(1)
            border_dropped += int((inside & ~v).sum())  # inside the image, dropped for the black border
    errors, shifted = np.concatenate(errors), np.concatenate(shifted)
    assert len(errors) > 1000
    assert errors.mean() < 1.0 and np.percentile(errors, 99) < 4.0, (errors.mean(), np.percentile(errors, 99))
    assert shifted.mean() > 4 * errors.mean() and shifted.mean() > 3.0, (shifted.mean(), errors.mean())
    assert border_dropped > 0


def test_coarse_is_gt_perturbed_within_bounds(texture):
    ds = HomographyBagDataset([texture], bags=4, seed=0, perturbation=4.0)
    for k in range(len(ds)):
        b = ds.sample(k)
        d = np.abs(b.coarse - b.gt)
        assert (d[:, 0] == 0).all()
        assert (d[:, 1:] <= 4.0 + 1e-4).all()
        assert (d[:, 1:][b.valid[:, 1:]] > 0).mean() > 0.99
        assert d[:, 1:][b.valid[:, 1:]].max() > 2.0


def test_bags_are_deterministic_per_seed_and_index(texture):
    ds = HomographyBagDataset([texture], bags=4, seed=11)
    a = ds.sample(2)
    ds.sample(1)  # drawing another bag in between changes nothing
    b = HomographyBagDataset([texture], bags=4, seed=11).sample(2)
    for x, y in ((a.images, b.images), (a.gt, b.gt), (a.coarse, b.coarse), (a.valid, b.valid)):
        np.testing.assert_array_equal(x, y)
    c = HomographyBagDataset([texture], bags=4, seed=12).sample(2)
    d = ds.sample(3)
    for other in (c, d):
        assert other.images.shape != a.images.shape or not np.array_equal(other.images, a.images)
        assert other.gt.shape != a.gt.shape or not np.array_equal(other.gt, a.gt)


def test_photometric_changes_only_query_pixels(texture):
    plain = HomographyBagDataset([texture], bags=2, seed=5, min_views=3, photometric=False).sample(1)
    look = HomographyBagDataset([texture], bags=2, seed=5, min_views=3, photometric=True).sample(1)
    for x, y in ((plain.gt, look.gt), (plain.coarse, look.coarse), (plain.valid, look.valid),
                 (plain.images[0], look.images[0])):
        np.testing.assert_array_equal(x, y)
    for q in range(1, len(plain.images)):
        diff = np.abs(plain.images[q].astype(float) - look.images[q].astype(float))
        assert diff.mean() > 2.0


def test_item_format_and_collate(texture):
    W, H = 160, 120
    ds = HomographyBagDataset([texture, texture.parent], bags=30, seed=1, size=(W, H), min_views=2,
                              max_views=4, max_tracks=40, grid_step=6, margin=8)
    assert len(ds) == 30
    views = set()
    for k in range(len(ds)):
        b = ds.sample(k)
        V, T = len(b.images), len(b.gt)
        views.add(V)
        assert b.images.shape == (V, H, W, 3) and b.images.dtype == np.uint8
        assert b.gt.shape == b.coarse.shape == (T, V, 2) and b.gt.dtype == b.coarse.dtype == np.float32
        assert b.valid.shape == (T, V) and b.valid.dtype == bool
        assert 0 < T <= 40 and b.valid[:, 0].all() and b.valid[:, 1:].any(1).all()
        assert len(b.names) == V
    assert views == {2, 3, 4}
    items = [ds[0], ds[1]]
    for it in items:
        assert set(it) == {"images", "gt", "coarse", "valid"}
        assert it["images"].dtype == torch.float32 and it["images"].shape[1:] == (3, H, W)
        assert 0 <= it["images"].min() and it["images"].max() <= 1
        assert it["gt"].dtype == it["coarse"].dtype == torch.float32 and it["valid"].dtype == torch.bool
    batch = collate_bags(items)
    n = sum(it["images"].shape[0] for it in items)
    T = sum(it["gt"].shape[0] for it in items)
    Vmax = max(it["images"].shape[0] for it in items)
    assert batch["images"].shape == (n, 3, H, W)
    assert batch["gt"].shape == batch["coarse"].shape == (T, Vmax, 2) and batch["valid"].shape == (T, Vmax)
    assert batch["index"].max() == n - 1


def test_bad_photo_sources_name_the_path(tmp_path):
    missing = tmp_path / "nope.jpg"
    with pytest.raises(TrackDataError, match=re.escape(str(missing))):
        HomographyBagDataset([missing], bags=1)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("not an image")
    with pytest.raises(TrackDataError, match=re.escape(str(empty))):
        HomographyBagDataset(empty, bags=1)
    with pytest.raises(TrackDataError, match="no photos"):
        HomographyBagDataset([], bags=1)


def test_skimage_photos_load_offline(monkeypatch):
    def no_network(*args, **kwargs):
        raise AssertionError("skimage photos must not touch the network")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    sources = resolve_photos("skimage")
    assert len(sources) == len(SKIMAGE_PHOTOS) >= 8
    for s in sources:
        img = load_photo(s)
        assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8 and min(img.shape[:2]) >= 256
    ds = HomographyBagDataset("skimage", bags=6, seed=0)
    for k in range(len(ds)):
        b = ds.sample(k)
        assert len(b.gt) >= 100
        assert b.valid[:, 1:].mean() > 0.5
