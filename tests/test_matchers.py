"""Pairwise matchers on synthetic pairs with a known homography; LoFTR family on random weights."""

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import OmegaConf
from skimage import data

from dfsfm.data.images import to_resized
from dfsfm.sfm.matchers import (AlikedLightGlueMatcher, DiskLightGlueMatcher, LoFTRMatcher, Matches,
                                XFeatStarMatcher)

CONF = Path(__file__).resolve().parents[1] / "conf" / "matcher"
H_TRUE = np.array([[0.96, 0.06, 10.0], [-0.05, 0.97, 6.0], [2e-5, -3e-5, 1.0]])


def homography_pair(height: int, width: int, H: np.ndarray = H_TRUE):
    """Two views of a textured image: view 1 = view 0 warped by H (x1 = H x0, pixel centres)."""
    texture = data.astronaut()
    view0 = np.ascontiguousarray(texture[:height, :width])
    view1 = cv2.warpPerspective(texture, H, (width, height), flags=cv2.INTER_LINEAR)
    return view0, view1


def transfer_errors(m: Matches, H: np.ndarray = H_TRUE) -> np.ndarray:
    pred = cv2.perspectiveTransform(m.kpts0[None].astype(np.float64), H)[0]
    return np.linalg.norm(pred - m.kpts1, axis=1)


def assert_well_formed(m: Matches, shape0, shape1, min_score: float):
    assert m.kpts0.dtype == m.kpts1.dtype == m.scores.dtype == np.float32
    assert m.kpts0.shape == m.kpts1.shape == (len(m), 2) and m.scores.shape == (len(m),)
    assert np.all((m.scores >= min_score) & (m.scores <= 1.0))
    for kpts, (h, w) in ((m.kpts0, shape0[:2]), (m.kpts1, shape1[:2])):
        assert np.all(kpts >= -0.5) and np.all(kpts[:, 0] <= w - 0.5) and np.all(kpts[:, 1] <= h - 0.5)


@pytest.fixture(scope="module", autouse=True)
def _threads():
    previous = torch.get_num_threads()
    torch.set_num_threads(os.cpu_count() or 1)
    yield
    torch.set_num_threads(previous)


def test_matches_type():
    m = Matches(np.zeros((3, 2), np.float64), np.ones((3, 2)), [0.1, 0.5, 1.0])
    assert len(m) == 3 and m.kpts0.dtype == np.float32 and m.scores.dtype == np.float32
    assert len(m.select(m.scores > 0.2)) == 2 and len(Matches.empty()) == 0
    with pytest.raises(ValueError, match="equal lengths"):
        Matches(np.zeros((3, 2)), np.zeros((2, 2)), np.zeros(3))


# ---- XFeat* ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def xfeat():
    return XFeatStarMatcher(resize_max=448)


def test_xfeat_star_agrees_with_homography_after_rescale(xfeat):
    view0, view1 = homography_pair(384, 512)  # 512 > resize_max: the network sees 448 x 352
    m = xfeat.match(view0, view1)
    assert_well_formed(m, view0.shape, view1.shape, xfeat.min_score)
    assert len(m) > 500
    err = transfer_errors(m)
    assert np.median(err) < 2.0
    assert np.mean(err < 3.0) > 0.8
    # points cover the original image, not the resized one
    assert m.kpts0[:, 0].max() > 448


def test_xfeat_star_offset_origin_removes_identity_bias(xfeat):
    view0, _ = homography_pair(256, 320)
    default = xfeat.match(view0, view0.copy())
    bias = np.median(default.kpts0 - default.kpts1, axis=0)
    assert np.all(np.abs(bias) < 0.5)
    upstream = XFeatStarMatcher(resize_max=448, offset_origin=4.0).match(view0, view0.copy())
    assert np.all(np.median(upstream.kpts0 - upstream.kpts1, axis=0) < -0.5)  # upstream's ~1 px bias


def test_match_batch_equals_single_matches(xfeat):
    a0, a1 = homography_pair(256, 320)
    b0, b1 = homography_pair(224, 288, np.array([[1, 0, 3.0], [0, 1, -2.0], [0, 0, 1]]))
    batch = xfeat.match_batch([(a0, a1), (b0, b1), (a1, a0)])
    singles = [xfeat.match(a0, a1), xfeat.match(b0, b1), xfeat.match(a1, a0)]
    for got, want in zip(batch, singles):
        assert len(got) == len(want) > 50
        np.testing.assert_allclose(got.kpts0, want.kpts0, atol=1e-3)
        np.testing.assert_allclose(got.kpts1, want.kpts1, atol=1e-3)
        np.testing.assert_allclose(got.scores, want.scores, atol=1e-4)


def test_xfeat_feature_cache_extracts_each_image_once_with_the_same_matches():
    a0, a1 = homography_pair(256, 320)
    b0, b1 = homography_pair(256, 320, np.array([[1, 0, 3.0], [0, 1, -2.0], [0, 0, 1]]))
    pairs = [(a0, a1), (a0, b1), (a1, b1), (b0, a0), (a0.copy(), a1)]
    cached, plain = XFeatStarMatcher(resize_max=448, batch_size=2), XFeatStarMatcher(resize_max=448, feature_cache=0)
    extracted = []
    extract = cached._extract
    cached._extract = lambda x: extracted.append(len(x)) or extract(x)
    got = cached.match_batch(pairs)
    want = [plain.match(*p) for p in pairs]
    distinct = {im.tobytes() for pair in pairs for im in pair}  # a0.copy() (and b0 = a0) by content
    assert len(distinct) == 3 and sum(extracted) == 3  # each distinct image once
    assert len(cached._feature_cache) == 3 and len(plain._feature_cache) == 0
    for g, w in zip(got, want):
        assert len(g) == len(w) > 50
        np.testing.assert_allclose(g.kpts0, w.kpts0, atol=1e-3)
        np.testing.assert_allclose(g.kpts1, w.kpts1, atol=1e-3)
        np.testing.assert_allclose(g.scores, w.scores, atol=1e-4)
    small = XFeatStarMatcher(resize_max=448, feature_cache=2)
    small.match_batch(pairs)
    assert len(small._feature_cache) == 2
    assert cached.config_key() == plain.config_key()  # the cache does not change the matches
    with pytest.raises(ValueError, match="feature_cache"):
        XFeatStarMatcher(feature_cache=-1)


def test_mutual_nearest_equals_upstream_batch_match(xfeat):
    import torch

    from dfsfm.sfm.matchers.xfeat import mutual_nearest

    g = torch.Generator().manual_seed(0)
    d0, d1 = torch.randn(3, 500, 64, generator=g), torch.randn(3, 700, 64, generator=g)
    d1[:, :300] = d0[:, :300] + 0.1 * torch.randn(3, 300, 64, generator=g)  # 300 true pairs
    got, want = mutual_nearest(d0, d1), xfeat.xfeat.batch_match(d0, d1)
    for (g0, g1), (w0, w1) in zip(got, want):
        assert len(g0) >= 300 and torch.equal(g0, w0) and torch.equal(g1, w1)


def test_config_key_tracks_output_relevant_options(xfeat):
    same = XFeatStarMatcher(resize_max=448, batch_size=1, name="other", device="cpu")
    assert same.config_key() == xfeat.config_key() and len(xfeat.config_key()) == 12
    assert XFeatStarMatcher(resize_max=448, top_k=1000).config_key() != xfeat.config_key()
    assert XFeatStarMatcher(resize_max=512).config_key() != xfeat.config_key()


def test_matcher_rejects_non_rgb(xfeat):
    with pytest.raises(ValueError, match="uint8 RGB"):
        xfeat.match(np.zeros((64, 64, 3), np.float32), np.zeros((64, 64, 3), np.float32))


# ---- LoFTR (random weights) -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def loftr_checkpoint(tmp_path_factory):
    import kornia.feature as KF

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("weights") / "loftr_random.ckpt"
    torch.save({"state_dict": KF.LoFTR(pretrained=None).state_dict()}, path)
    return path


def on_grid(points: np.ndarray, scale_xy, stride: int = 8) -> np.ndarray:
    """Distance (resized-input pixels) of each point to the coarse grid ``stride * k - 0.5``."""
    q = to_resized(points.astype(np.float64), scale_xy) + 0.5
    return np.abs(q - stride * np.round(q / stride))


@pytest.mark.parametrize("coarse_only", [True, False])
def test_loftr_random_weights_shapes_and_grid(loftr_checkpoint, coarse_only):
    view0, view1 = homography_pair(152, 200)  # not multiples of 8, longer than resize_max
    matcher = LoFTRMatcher(weights=str(loftr_checkpoint), resize_max=160, min_score=0.0,
                           coarse_only=coarse_only)
    m = matcher.match(view0, view1)
    assert len(m) > 0
    assert_well_formed(m, view0.shape, view1.shape, 0.0)
    scale = np.array([160 / 200, 120 / 152])  # network input 160 x 120
    assert np.all(on_grid(m.kpts0, scale) < 1e-3)  # LoFTR keeps image 0 on the coarse grid
    if coarse_only:
        assert np.all(on_grid(m.kpts1, scale) < 1e-3)
    else:
        assert np.all(on_grid(m.kpts1, scale) <= 4.0 + 1e-3)  # fine offsets: within +-4 px


def test_loftr_plain_state_dict_and_batch(loftr_checkpoint, tmp_path):
    plain = tmp_path / "plain.pth"
    torch.save(torch.load(loftr_checkpoint, weights_only=True)["state_dict"], plain)
    a = LoFTRMatcher(weights=str(loftr_checkpoint), resize_max=160, min_score=0.0)
    b = LoFTRMatcher(weights=str(plain), resize_max=160, min_score=0.0)
    assert a.config_key() != b.config_key()  # the key hashes the checkpoint's content
    pair = homography_pair(120, 160)
    ma, mb = a.match(*pair), b.match(*pair)
    np.testing.assert_allclose(ma.kpts1, mb.kpts1, atol=1e-4)
    batch = a.match_batch([pair, pair[::-1]])
    np.testing.assert_allclose(batch[0].kpts1, ma.kpts1, atol=1e-3)
    np.testing.assert_allclose(batch[1].kpts0, a.match(*pair[::-1]).kpts0, atol=1e-3)


def test_loftr_weights_errors(tmp_path):
    with pytest.raises(ValueError, match="matcher.weights"):
        LoFTRMatcher(weights=None)
    missing = tmp_path / "nowhere" / "loftr_outdoor.ckpt"
    with pytest.raises(FileNotFoundError, match="matcher.weights") as info:
        LoFTRMatcher(weights=str(missing))
    assert str(missing) in str(info.value)
    bad = tmp_path / "bad.ckpt"
    torch.save({"state_dict": {"backbone.conv1.weight": torch.zeros(3)}}, bad)
    with pytest.raises(ValueError, match="do not fit LoFTR"):
        LoFTRMatcher(weights=str(bad))


# ---- EfficientLoFTR (random weights) -------------------------------------------------------------
@pytest.fixture(scope="module")
def eloftr_checkpoint(tmp_path_factory):
    from dfsfm.sfm.matchers import register_kornia_grid_alias

    register_kornia_grid_alias()  # as EfficientLoFTRMatcher does before importing the package
    eloftr = pytest.importorskip("efficientloftr_inference")
    LoFTR, full_config = eloftr.LoFTR, eloftr.full_config

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("weights") / "eloftr_random.ckpt"
    torch.save({"state_dict": LoFTR(config=full_config()).state_dict()}, path)
    return path


@pytest.mark.parametrize("coarse_only", [True, False])
def test_eloftr_random_weights_shapes_and_grid(eloftr_checkpoint, coarse_only):
    from dfsfm.sfm.matchers import EfficientLoFTRMatcher

    view0, view1 = homography_pair(180, 240)
    matcher = EfficientLoFTRMatcher(weights=str(eloftr_checkpoint), resize_max=224, min_score=0.0,
                                    coarse_only=coarse_only)
    m = matcher.match(view0, view1)
    assert len(m) > 0
    assert_well_formed(m, view0.shape, view1.shape, 0.0)
    scale = np.array([224 / 240, 160 / 180])  # network input 224 x 160 (multiples of 32)
    dist0, dist1 = on_grid(m.kpts0, scale), on_grid(m.kpts1, scale)
    if coarse_only:
        assert np.all(dist0 < 1e-3) and np.all(dist1 < 1e-3)
    else:
        assert np.all(dist0 <= 4.0 + 1e-3) and np.all(dist1 <= 5.0 + 1e-3)
    with pytest.raises(ValueError, match="matcher.weights"):
        EfficientLoFTRMatcher(weights=None)


# ---- detector-based baselines ---------------------------------------------------------------------
@pytest.mark.parametrize("cls", [AlikedLightGlueMatcher, DiskLightGlueMatcher])
def test_lightglue_baselines_agree_with_homography(cls):
    view0, view1 = homography_pair(288, 384)
    matcher = cls(resize_max=320, max_num_keypoints=1024)
    m = matcher.match(view0, view1)
    assert_well_formed(m, view0.shape, view1.shape, matcher.min_score)
    assert len(m) > 100
    err = transfer_errors(m)
    assert np.median(err) < 1.5 and np.mean(err < 3.0) > 0.9


def test_lightglue_feature_cache_extracts_each_image_once_with_the_same_matches():
    a0, a1 = homography_pair(288, 384)
    pairs = [(a0, a1), (a1, a0), (a0.copy(), a1)]
    cached = AlikedLightGlueMatcher(resize_max=320, max_num_keypoints=512)
    plain = AlikedLightGlueMatcher(resize_max=320, max_num_keypoints=512, feature_cache=0)
    extracted = []
    features = cached._features
    cached._features = lambda x: extracted.append(len(x)) or features(x)
    got = cached.match_batch(pairs)
    assert sum(extracted) == 2 and len(cached._feature_cache) == 2 and len(plain._feature_cache) == 0
    for g, w in zip(got, [plain.match(*p) for p in pairs]):
        assert len(g) == len(w) > 50
        np.testing.assert_allclose(g.kpts0, w.kpts0, atol=1e-3)
        np.testing.assert_allclose(g.scores, w.scores, atol=1e-4)
    assert cached.config_key() == plain.config_key()
    with pytest.raises(ValueError, match="feature_cache"):
        DiskLightGlueMatcher(feature_cache=-1)


# ---- configs ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("config", ["xfeat_star", "aliked_lightglue", "disk_lightglue", "loftr", "eloftr"])
def test_matcher_configs_instantiate(config, loftr_checkpoint, tmp_path):
    cfg = OmegaConf.load(CONF / f"{config}.yaml")
    assert cfg.name == config and cfg._target_.startswith("dfsfm.sfm.matchers.")
    if config == "loftr":
        cfg.weights = str(loftr_checkpoint)
    if config == "eloftr":
        cfg.weights = str(tmp_path / "absent.ckpt")  # no checkpoint: the error names the option
        with pytest.raises(InstantiationException, match="matcher.weights"):  # wraps FileNotFoundError
            instantiate(cfg)
        return
    matcher = instantiate(cfg)
    assert matcher.name == config and matcher.resize_max == cfg.resize_max
    assert matcher.min_score == cfg.min_score


# ---- ensembles -------------------------------------------------------------------------------------
def test_ensemble_holds_every_members_matches_and_composes_from_the_group_configs():
    from hydra import compose, initialize_config_dir

    from dfsfm.sfm.matchers import EnsembleMatcher

    with initialize_config_dir(str(CONF.parent), version_base=None):
        cfg = compose("sfm", ["matcher=xfeat_aliked", "matcher.members.xfeat_star.resize_max=320",
                              "matcher.members.aliked_lightglue.resize_max=320",
                              "matcher.members.aliked_lightglue.max_num_keypoints=1024"])
    ensemble = instantiate(cfg.matcher)
    assert isinstance(ensemble, EnsembleMatcher) and ensemble.name == "xfeat_star+aliked_lightglue"
    assert not ensemble.detector_based and ensemble.batch_size == 4  # a semi-dense member: its cell applies
    xfeat, aliked = ensemble.members
    assert isinstance(xfeat, XFeatStarMatcher) and isinstance(aliked, AlikedLightGlueMatcher)
    view0, view1 = homography_pair(288, 384)
    (m,) = ensemble.match_batch([(view0, view1)])
    a, b = xfeat.match(view0, view1), aliked.match(view0, view1)
    assert len(a) > 50 and len(b) > 50 and len(m) == len(a) + len(b)
    assert np.array_equal(m.kpts0, np.concatenate([a.kpts0, b.kpts0]))
    assert np.array_equal(m.scores, np.concatenate([a.scores, b.scores]))
    assert np.median(transfer_errors(m)) < 2.0
    # the cache key follows every member
    other = instantiate(OmegaConf.merge(cfg.matcher, {"members": {"aliked_lightglue": {"max_num_keypoints": 512}}}))
    assert other.config_key() != ensemble.config_key()
    assert EnsembleMatcher([aliked]).detector_based
    with pytest.raises(ValueError, match="at least one member"):
        EnsembleMatcher({})
    with pytest.raises(ValueError, match="is not a matcher"):
        EnsembleMatcher([object()])
    # an engine's worker puts every member on its device
    from dfsfm.sfm.pipeline import chunk_matcher

    worker = chunk_matcher(OmegaConf.to_container(cfg.matcher, resolve=True), {}, {}, {}, "cpu")
    assert [str(m.device) for m in worker.matcher.members] == ["cpu", "cpu"] and worker.batch_size == 4
    spec = OmegaConf.to_container(cfg.matcher, resolve=True)
    spec["members"] = [{**m, "device": "cuda"} for m in spec["members"].values()]  # members given as a list
    worker = chunk_matcher(spec, {}, {}, {}, "cpu")
    assert [str(m.device) for m in worker.matcher.members] == ["cpu", "cpu"]
