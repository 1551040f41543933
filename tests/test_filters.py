"""Match filters between matching and quantization."""

import numpy as np
from omegaconf import OmegaConf

from dfsfm.sfm.filters import FilterSettings, apply_filters, background_mask, mutual_mask
from dfsfm.sfm.matchers import Matches


def settings(**kw):
    base = {"min_score": 0.0, "mutual": False, "mutual_tolerance": 4.0,
            "background": {"enabled": False, "dark": 30.0, "flat": 4.0, "window": 9}}
    return FilterSettings.from_config(OmegaConf.merge(base, kw))


def test_background_mask_hits_only_dark_uniform_regions():
    rng = np.random.default_rng(0)
    img = np.zeros((100, 200, 3), np.uint8)
    img[:, 100:] = rng.integers(0, 255, (100, 100, 3))  # textured right half
    img[:50, :100] = 200  # bright uniform top-left
    kpts = np.array([[20.0, 80], [150, 50], [20, 20]])  # dark flat, textured, bright flat
    np.testing.assert_array_equal(background_mask(img, kpts, 30, 4, 9), [True, False, False])


def test_mutual_mask():
    fwd = Matches(np.array([[10.0, 10], [50, 50]]), np.array([[12.0, 11], [90, 90]]), np.ones(2))
    bwd = Matches(np.array([[12.5, 11.0], [0, 0]]), np.array([[10.5, 9.5], [50, 50]]), np.ones(2))
    np.testing.assert_array_equal(mutual_mask(fwd, bwd, 2.0), [True, False])
    assert mutual_mask(fwd, Matches.empty(), 2.0).sum() == 0


def test_apply_filters_counts_each_filter():
    img = np.zeros((64, 64, 3), np.uint8)
    img[:, 32:] = np.random.default_rng(1).integers(0, 255, (64, 32, 3))
    k0 = np.array([[5.0, 5], [40, 40], [45, 20], [50, 50]])
    m = Matches(k0, k0 + 1, np.array([0.9, 0.1, 0.8, 0.9]))
    bwd = Matches(m.kpts1[[0, 1, 2]], m.kpts0[[0, 1, 2]], np.ones(3))
    kept, removed = apply_filters(settings(min_score=0.5, mutual=True, background={"enabled": True}), m, img, img,
                                  bwd)
    assert removed == {"min_score": 1, "background": 1, "mutual": 1}
    np.testing.assert_allclose(kept.kpts0, [[45, 20]])
