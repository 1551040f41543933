"""Quarter-turn orientation: point bookkeeping, and the estimate on a scene with turned images."""

import numpy as np
import pytest

from dfsfm.data.images import load_image
from dfsfm.data.synthetic import SyntheticConfig, generate
from dfsfm.sfm.orientation import (OrientationSettings, estimate_rotations, rotate_image, rotate_points,
                                   unrotate_points)


@pytest.mark.parametrize("k", [0, 1, 2, 3, 5, -1])
def test_points_follow_the_pixels(k):
    rng = np.random.default_rng(k % 4)
    image = rng.integers(0, 255, (7, 11, 3), dtype=np.uint8)  # H=7, W=11
    pts = np.stack([rng.integers(0, 11, 20), rng.integers(0, 7, 20)], axis=1).astype(float)
    turned = rotate_image(image, k)
    q = rotate_points(pts, k, (11, 7))
    qi = q.round().astype(int)
    assert np.allclose(q, qi)
    assert np.array_equal(turned[qi[:, 1], qi[:, 0]], image[pts[:, 1].astype(int), pts[:, 0].astype(int)])
    assert np.allclose(unrotate_points(q, k, (11, 7)), pts)


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    root = generate(SyntheticConfig(out=str(tmp_path_factory.mktemp("orient") / "s"), seed=3, num_views=5,
                                    width=480, height=360, orbit_arc_deg=60.0, megadepth=False, ply=False),
                    progress=False)
    return [load_image(p) for p in sorted((root / "images").iterdir())]


def _estimate(images, **settings):
    names = [f"{i}.png" for i in range(len(images))]
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    lookup = dict(zip(names, images))
    return estimate_rotations(names, lookup.__getitem__, pairs, OrientationSettings(**settings), progress=False)


def test_upright_collection_is_left_alone(views):
    result = _estimate(views)
    assert result.rotations == {f"{i}.png": 0 for i in range(5)}
    assert len(result.votes) == 4  # a spanning tree of the five views, every vote for "no turn"
    assert all(k == 0 for *_, k, _ in result.votes)


def test_turned_images_are_found(views):
    # image 1 stored upside down, image 3 turned a quarter counter-clockwise (its size changes)
    images = [views[0], rotate_image(views[1], 2), views[2], rotate_image(views[3], 1), views[4]]
    result = _estimate(images)
    assert result.rotations == {"0.png": 0, "1.png": 2, "2.png": 0, "3.png": 3, "4.png": 0}
    assert (result.rotations["3.png"] - result.rotations["1.png"]) % 4 == 1  # 3 relative to 1
    assert _estimate(images, mode="upright").rotations == {f"{i}.png": 0 for i in range(5)}


@pytest.mark.parametrize("option, value", [("mode", "sideways"), ("min_inliers", 3), ("margin", 0.5),
                                           ("resize_max", 10)])
def test_bad_settings_name_the_option(option, value):
    with pytest.raises(ValueError, match=f"orientation.{option}"):
        OrientationSettings.from_config({option: value})
