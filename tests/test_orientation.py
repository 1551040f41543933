"""Quarter-turn orientation: point bookkeeping, and the estimate on a scene with turned images."""

import numpy as np
import pytest

from dfsfm.data.images import load_image
from dfsfm.data.synthetic import SyntheticConfig, generate
from dfsfm.sfm.orientation import (OrientationSettings, estimate_rotations, rotate_image, rotate_points,
                                   turns_from_poses, unrotate_points)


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


def _ring(yaws_deg, rolls_deg):
    """cam_from_world rotations of cameras looking horizontally (world up = +z) at `yaws`, each
    rolled about its optical axis by `rolls` (the image's up then points along (sin r, -cos r))."""
    out = []
    for yaw, roll in zip(np.radians(yaws_deg), np.radians(rolls_deg)):
        z = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        y = np.array([0.0, 0.0, -1.0])
        R = np.stack([np.cross(y, z), y, z])
        c, s = np.cos(roll), np.sin(roll)
        out.append(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R)
    return np.stack(out)


def test_turns_from_known_poses():
    yaws = np.linspace(0, 150, 8)
    rolls = [0, 0, 180, 0, 90, 0, -90, 12]  # up pointing down / right / left; a small tilt stays
    assert turns_from_poses(_ring(yaws, rolls)).tolist() == [0, 0, 2, 0, 1, 0, 3, 0]
    # turning an image by its turn makes its up direction point up, in rotate_points' convention
    R = _ring([0.0], [90.0])
    up = R[0] @ np.array([0.0, 0.0, 1.0])
    k = int(turns_from_poses(np.concatenate([_ring([10.0, 20.0], [0, 0]), R]))[-1])
    a, b = rotate_points(np.array([[50.0, 50.0], [50 + up[0], 50 + up[1]]]), k, (100, 100))
    assert np.allclose(b - a, [0, -1], atol=1e-9)
    # a rig mounted all upside down is mutually upright already
    assert turns_from_poses(_ring(yaws, [180] * 8)).tolist() == [0] * 8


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
