"""The classical NCC refiner: known sub-pixel shifts are recovered, through the refinement's
batching and track segments as well as directly."""

import cv2
import numpy as np
import pytest
import torch

from dfsfm.models.ncc import NCCRefiner
from dfsfm.sfm.refinement import build_segments, refine_observations


def _texture(h=160, w=200, seed=0):
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (h // 4, w // 4, 3)).astype(np.float32)
    return cv2.GaussianBlur(cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC), (0, 0), 1.5)


def _shifted(image, dx, dy):
    """`image` moved by (dx, dy): the content at x in `image` is at x + (dx, dy) in the result."""
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(image, M, image.shape[1::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


SHIFTS = [(1.3, -2.6), (-3.45, 0.8), (0.0, 0.0)]


def test_recovers_known_subpixel_shifts():
    ref = _texture()
    net = NCCRefiner(template=15, radius=7)
    views = [ref] + [_shifted(ref, dx, dy) for dx, dy in SHIFTS]
    images = torch.from_numpy(np.stack(views)).permute(0, 3, 1, 2) / 255
    feats = net.features(images)
    pts = np.array([[60.0, 50.0], [120.5, 90.25], [100.0, 70.0]])
    T, V = len(pts), len(views)
    loc = torch.as_tensor(np.repeat(pts[:, None], V, 1), dtype=torch.float32)  # coarse: no shift known
    index = torch.arange(V).expand(T, V)
    out = net(feats, index, loc, torch.ones(T, V, dtype=torch.bool))
    got = (out.locations - loc).numpy()
    np.testing.assert_array_equal(got[:, 0], 0)  # the reference stays
    for v, (dx, dy) in enumerate(SHIFTS, start=1):
        err = np.abs(got[:, v] - [dx, dy])
        assert err.max() < 0.15, (v, got[:, v])
    # a shift beyond the search radius is not found
    far = torch.from_numpy(_shifted(ref, 11.0, 0.0)).permute(2, 0, 1)[None] / 255
    feats2 = net.features(torch.cat([images[:1], far]))
    out2 = net(feats2, torch.arange(2).expand(T, 2), loc[:, :2], torch.ones(T, 2, dtype=torch.bool))
    assert np.all(np.abs((out2.locations - loc[:, :2])[:, 1, 0].numpy() - 11.0) > 3)


def test_through_refinement_segments_and_padding():
    """refine_observations: tracks of different lengths, segments of at most 3 views, padded batches."""
    ref = _texture(seed=1)
    views = {0: ref, 1: _shifted(ref, 2.2, 1.1), 2: _shifted(ref, -1.6, 3.3), 3: _shifted(ref, 0.4, -0.7)}
    shift = {0: (0, 0), 1: (2.2, 1.1), 2: (-1.6, 3.3), 3: (0.4, -0.7)}
    rng = np.random.default_rng(0)
    image_id, gt, starts = [], [], [0]
    for t in range(12):
        x = rng.uniform(30, 170, 2) * [1, 0.75]
        ids = [0] + sorted(rng.choice([1, 2, 3], int(rng.integers(1, 4)), replace=False).tolist())
        for i in ids:
            image_id.append(i)
            gt.append(x + shift[i])
        starts.append(len(image_id))
    image_id, gt, starts = np.array(image_id), np.array(gt), np.array(starts)
    refs = starts[:-1]  # image 0 is each track's reference
    coarse = gt + rng.uniform(-3, 3, gt.shape) * (image_id != 0)[:, None]
    segments = build_segments(starts, refs, max_views=3)
    xy, var = refine_observations(NCCRefiner(), lambda n: views[int(n)].astype(np.uint8),
                                  {i: str(i) for i in views}, image_id, coarse, segments, max_edge=0,
                                  batch_tracks=4, progress=False)
    err = np.linalg.norm(xy - gt, axis=1)
    assert err.max() < 0.25, err
    assert np.all(var[refs] == 0) and np.all(var[image_id != 0] > 0)


@pytest.mark.parametrize("kwargs", [{"template": 14}, {"template": 1}, {"radius": 0}])
def test_bad_options(kwargs):
    with pytest.raises(ValueError, match="ncc template"):
        NCCRefiner(**kwargs)
