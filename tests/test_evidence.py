"""The final model's checks: a focal length the tracks do not determine (a long lens) is flagged,
a normal lens is not (the verified-pair check is in test_sfm.py, on a real coarse run)."""

import numpy as np
import pycolmap
import pytest

from dfsfm.data.colmap_model import read_model
from dfsfm.data.synthetic import SyntheticConfig, generate
from dfsfm.sfm import colmap
from dfsfm.sfm.evidence import CheckSettings, focal_determination, model_evidence, sampson_px
from dfsfm.sfm.options import SfMError
from dfsfm.sfm.pipeline import validate_config
from helpers import sfm_config


def _unknown_focal_model(tmp_path, **scene):
    """A synthetic scene's exact tracks with 0.3 px noise, seen by a SIMPLE_RADIAL camera whose
    focal starts 5 % off, bundle adjusted."""
    out = generate(SyntheticConfig(out=str(tmp_path / "scene"), num_views=5, width=320, height=240, seed=5,
                                   object_spread=1.5, ply=False, **scene), progress=False)
    rec = colmap.model_to_reconstruction(read_model(next((out / "megadepth").glob("*/sparse"))))
    true = float(np.array(rec.cameras[1].params)[0])
    rec.cameras[1] = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", true * 1.05, 320, 240)
    rng = np.random.default_rng(0)
    for iid in rec.images:
        for p in rec.images[iid].points2D:
            p.xy = p.xy + rng.normal(scale=0.3, size=2)
    rec.update_point_3d_errors()
    colmap.bundle_adjust(rec)
    return rec, true


@pytest.mark.parametrize("lens", ["long", "normal", "very_long"])
def test_a_long_lens_focal_is_flagged_as_undetermined(tmp_path, lens):
    """A focal of 10 x the image width (5.7 deg field of view, 15 deg of orbit from 40 m) is left
    uncertain by ~7 % by exact tracks with 0.3 px of noise: flagged, naming the option and the
    way out; a 60 deg lens on the same kind of scene is fixed to 0.2 % and not flagged. At 38 x
    the width (1.5 deg, 4 deg of orbit from 150 m) the problem is rank-deficient and the
    covariance cannot be estimated at all: flagged as well, not passed over."""
    scene = {"long": {"fov_deg": 5.7, "orbit_radius": 40.0, "orbit_arc_deg": 15.0},
             "normal": {"fov_deg": 60.0, "orbit_radius": 4.5, "orbit_arc_deg": 60.0},
             "very_long": {"fov_deg": 1.5, "orbit_radius": 150.0, "orbit_arc_deg": 4.0}}[lens]
    rec, true = _unknown_focal_model(tmp_path, **scene)
    if lens == "very_long":
        assert true / 320 > 30 and focal_determination(rec)[1]["rel_sigma"] is None
        _, warnings = model_evidence(rec, None, CheckSettings())
        assert len(warnings) == 1 and "cannot be estimated" in warnings[0] and "rank-deficient" in warnings[0]
        assert "camera.known_intrinsics=true" in warnings[0]
        return
    focal = focal_determination(rec)[1]
    assert focal["observations"] > 1000
    evidence, warnings = model_evidence(rec, None, CheckSettings())
    assert "verified_pairs" not in evidence  # no database: that check is not made
    if lens == "long":
        assert true / 320 > 9.5 and focal["rel_sigma"] > 0.05
        assert len(warnings) == 1 and "checks.focal_max_rel_sigma" in warnings[0]
        assert "camera.known_intrinsics=true" in warnings[0]
    else:
        assert focal["rel_sigma"] < 0.01 and warnings == []
    _, known = model_evidence(rec, None, CheckSettings(), intrinsics_known=True)
    assert known == []  # given intrinsics are not checked


def test_sampson_distance_in_pixels():
    """A correspondence 2 px off its epipolar line (a sideways camera motion: horizontal lines)
    is 2 / sqrt(2) px from the epipolar geometry in Sampson's first-order sense (both points
    share the error)."""
    E = np.array([[0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # [t]x with t = x axis, R = I
    f = 500.0
    x1 = np.array([[0.1, 0.2]])
    x2 = np.array([[0.3, 0.2 + 2 / f]])
    np.testing.assert_allclose(sampson_px(E, x1, x2, f), [2 / np.sqrt(2)], rtol=1e-6)
    np.testing.assert_allclose(sampson_px(E, x1, x1 + [0.1, 0], f), [0.0], atol=1e-9)


def test_a_model_of_few_observations_per_image_is_flagged(tmp_path):
    """The same right model thinned to a tenth of its points: fewer than 100 observations per
    image (a texture-poor scene's model: 44) is flagged, the full one is not."""
    rec, _ = _unknown_focal_model(tmp_path, fov_deg=60.0, orbit_radius=4.5, orbit_arc_deg=60.0)
    evidence, warnings = model_evidence(rec, None, CheckSettings(), intrinsics_known=True)
    assert evidence["observations_per_image"] > 500 and warnings == []
    for pid in [p for k, p in enumerate(sorted(rec.points3D)) if k % 10]:
        rec.delete_point3D(pid)
    evidence, warnings = model_evidence(rec, None, CheckSettings(), intrinsics_known=True)
    assert evidence["observations_per_image"] < 100
    assert len(warnings) == 1 and "checks.min_observations_per_image=100" in warnings[0]


def test_an_image_resting_on_few_points_is_flagged(tmp_path):
    """One image of a right model left with 10 of its points (the global mapper places an image by
    its pairs, whatever its tracks): flagged by name and count; with 15 or more, or the bar lowered,
    not."""
    rec, _ = _unknown_focal_model(tmp_path, fov_deg=60.0, orbit_radius=4.5, orbit_arc_deg=60.0)
    iid = sorted(rec.reg_image_ids())[2]
    image = rec.images[iid]
    seen = [k for k, p in enumerate(image.points2D) if p.has_point3D()]
    for k in seen[15:]:
        rec.delete_observation(iid, k)
    evidence, warnings = model_evidence(rec, None, CheckSettings(), intrinsics_known=True)
    assert rec.images[iid].num_points3D == 15 and evidence["images_below_min_points"] == [] and warnings == []
    for k in seen[10:15]:
        rec.delete_observation(iid, k)
    evidence, warnings = model_evidence(rec, None, CheckSettings(), intrinsics_known=True)
    assert evidence["images_below_min_points"] == [{"image": image.name, "points": 10}]
    assert len(warnings) == 1 and f"{image.name} (10)" in warnings[0] and "checks.min_image_points" in warnings[0]
    _, lowered = model_evidence(rec, None, CheckSettings(min_image_points=10), intrinsics_known=True)
    assert lowered == []


@pytest.mark.parametrize("key,value", [("min_observations_per_image", 1.5), ("min_image_points", -1), ("focal_max_rel_sigma", 0), ("pair_max_error_px", -1),
                                       ("pair_min_explained", 1.5), ("min_explained_pairs", "all"),
                                       ("min_explained_inliers", -0.1), ("strongest_pairs", "maybe")])
def test_bad_check_options(key, value):
    with pytest.raises(SfMError, match=f"checks.{key}="):
        validate_config(sfm_config(**{f"checks.{key}": value}))
