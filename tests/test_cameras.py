"""Camera set-up of the coarse stage: EXIF focal priors, camera.mode, the focal sanity guard."""

from pathlib import Path

import numpy as np
import pycolmap
import pytest
from helpers import sfm_config as cfg
from PIL import Image

from dfsfm.sfm.colmap import camera_to_colmap, outer_fraction
from dfsfm.geometry import Camera
from dfsfm.sfm.cameras import CameraSettings, build_cameras, distortion_choice, distortion_mode, focal_warnings
from dfsfm.sfm.inputs import ImageSet
from dfsfm.sfm.pipeline import SfMError, validate_config


def camera(**overrides):
    """The checked `camera` settings of conf/sfm.yaml with `camera.key=value` overrides."""
    return CameraSettings.from_config(cfg(**overrides).camera)


def write(path: Path, size, focal_35mm=None, model=None):
    img = Image.fromarray(np.full((size[1], size[0], 3), 128, np.uint8))
    exif = Image.Exif()
    if model:
        exif[0x010F] = "Maker"
        exif[0x0110] = model
    if focal_35mm:
        sub = exif.get_ifd(0x8769)
        sub[0xA405] = focal_35mm
    img.save(path, exif=exif)
    return path


def image_set(tmp_path, specs):
    paths = {}
    for name, size, f35, model in specs:
        paths[name] = write(tmp_path / name, size, f35, model)
    return ImageSet(tmp_path, list(paths), {n: s for n, s, _, _ in specs}, paths)


def test_exif_35mm_focal_becomes_a_prior(tmp_path):
    images = image_set(tmp_path, [("a.jpg", (600, 400), 28, "X1"), ("b.jpg", (600, 400), None, None)])
    cameras, image_camera, info = build_cameras(camera(**{"camera.mode": "per_image"}), images)
    cam_a, prior_a = cameras[image_camera["a.jpg"]]
    cam_b, prior_b = cameras[image_camera["b.jpg"]]
    assert prior_a and cam_a.model == "SIMPLE_RADIAL"
    np.testing.assert_allclose(float(cam_a.focal[0]), 28 / 36 * 600)
    assert not prior_b  # no EXIF: the documented size prior, not marked as a prior
    np.testing.assert_allclose(float(cam_b.focal[0]), 1.2 * 600)
    assert info["exif"] == 1 and info["prior"] == 1
    # the prior reaches COLMAP's camera
    c = camera_to_colmap(cam_a, 1)
    c.has_prior_focal_length = prior_a
    assert c.has_prior_focal_length


def test_camera_mode_auto(tmp_path):
    same = image_set(tmp_path, [("a.jpg", (600, 400), 28, "X1"), ("b.jpg", (600, 400), 28, "X1")])
    cameras, image_camera, info = build_cameras(camera(), same)
    assert info["mode"] == "single" and len(cameras) == 1
    (tmp_path / "mixed").mkdir()
    mixed = image_set(tmp_path / "mixed", [("a.jpg", (600, 400), 28, "X1"), ("b.jpg", (600, 400), 28, "X1"),
                                           ("c.jpg", (400, 300), 28, "X1")])
    cameras, image_camera, info = build_cameras(camera(), mixed)
    assert info["mode"] == "per_image" and len(cameras) == 3
    (tmp_path / "bodies").mkdir()
    bodies = image_set(tmp_path / "bodies", [("a.jpg", (600, 400), 28, "X1"), ("b.jpg", (600, 400), 28, "Y2")])
    assert build_cameras(camera(), bodies)[2]["mode"] == "per_image"
    # single with mixed sizes: one camera per size
    cameras, _, info = build_cameras(camera(**{"camera.mode": "single"}), mixed)
    assert info["mode"] == "single" and len(cameras) == 2
    with pytest.raises(ValueError, match="camera.mode='shared' must be one of auto, single, per_image"):
        camera(**{"camera.mode": "shared"})
    with pytest.raises(SfMError, match="camera.mode='shared'"):  # checked before a run starts
        validate_config(cfg(**{"camera.mode": "shared"}))


def test_focal_guard_flags_collapsed_and_runaway_focals():
    """A focal too long also says what field of view it would mean: a long lens (13.6 x the side,
    the hard benchmark's) is the other explanation."""
    rec = pycolmap.Reconstruction()
    for cid, f in ((1, 700.0), (2, 60.0), (3, 2e6), (4, 13.6 * 640)):
        rec.add_camera_with_trivial_rig(camera_to_colmap(Camera("SIMPLE_RADIAL", 640, 480, np.array([f, 319.5, 239.5, 0])), cid))
    warnings = focal_warnings(rec, (0.25, 6.0))
    assert len(warnings) == 3
    assert warnings[0].startswith("camera 2") and "0.09 x" in warnings[0] and "field of view" not in warnings[0]
    assert warnings[1].startswith("camera 3")
    assert warnings[2].startswith("camera 4") and "13.60 x" in warnings[2] and "under 4.2 deg" in warnings[2]


def test_distortion_is_refined_only_when_the_matches_reach_the_outer_image():
    w, h = 640, 480
    xs, ys = np.meshgrid(np.arange(0, w, 4.0), np.arange(0, h, 4.0))
    uniform = [(np.stack([xs.ravel(), ys.ravel()], 1), w, h)]
    assert outer_fraction(uniform) == pytest.approx(0.41, abs=0.01)  # outside 0.6 x the half-diagonal
    rng = np.random.default_rng(0)
    centred = [(np.array([w / 2, h / 2]) + rng.normal(0, 60, (500, 2)), w, h) for _ in range(3)]
    assert outer_fraction(centred) < 0.01 and outer_fraction([]) is None
    # a camera per image of another size: the radius is each image's own
    assert outer_fraction([(np.array([[0.0, 0.0], [50.0, 40.0]]), 100, 80)]) == 0.5

    auto = distortion_choice(camera(), uniform)
    assert auto == {"refined": True, "outer_fraction": pytest.approx(0.41, abs=0.01)}
    assert distortion_choice(camera(), centred)["refined"] is False
    assert distortion_choice(camera(), [])["refined"] is False  # nothing to observe it with
    # mapping has its own, lower bar; raw (not quantized) keypoints keep COLMAP's free k there
    fifteen = [(np.array([[0.0, 0.0]] * 15 + [[w / 2, h / 2]] * 85), w, h)]  # 15 % in the outer image
    assert distortion_choice(camera(), fifteen)["refined"] is False
    assert distortion_choice(camera(), fifteen, "mapping")["refined"] is True
    assert distortion_choice(camera(), centred, "mapping")["refined"] is False
    assert distortion_choice(camera(), centred, "mapping", quantized=False)["refined"] is True
    with pytest.raises(ValueError, match="stage='coarse'"):
        distortion_choice(camera(), centred, "coarse")
    assert distortion_choice(camera(**{"camera.distortion_min_outer": 0.0}), centred)["refined"] is True
    assert distortion_choice(camera(**{"camera.distortion": "refine"}), centred)["refined"] is True
    assert distortion_choice(camera(**{"camera.distortion": "fixed"}), uniform, "mapping", False)["refined"] is False
    known = camera(**{"camera.known_intrinsics": True})
    assert distortion_mode(known) == "known" and distortion_mode(camera()) == "auto"
    assert distortion_choice(known, uniform, "mapping", False)["refined"] is False


@pytest.fixture(scope="module")
def pp_scenes(tmp_path_factory):
    """Small synthetic scenes, a decentred camera (a crop: 14 / -9 px off on 320x240), a slightly
    decentred one (4 / -1.5 px) and a centred one, rendered once for the tests below."""
    from dfsfm.data.synthetic import SyntheticConfig, generate

    root = tmp_path_factory.mktemp("pp")
    return {(dx, dy): generate(SyntheticConfig(out=str(root / f"scene_{dx}_{dy}"), num_views=8, width=320,
                                               height=240, seed=5, orbit_arc_deg=120, principal_dx=dx,
                                               principal_dy=dy, ply=False), progress=False)
            for dx, dy in [(14.0, -9.0), (0.0, 0.0), (4.0, -1.5)]}


def _noisy_model(scenes, dx, dy, noise=0.3):
    """A synthetic scene's exact sparse model as an unknown-intrinsics reconstruction: a
    SIMPLE_RADIAL camera with the principal point at the image centre and the focal 5 % off,
    keypoints with `noise` px of Gaussian noise, bundle adjusted with the principal point held."""
    from dfsfm.data.colmap_model import read_model
    from dfsfm.sfm import colmap

    rec = colmap.model_to_reconstruction(read_model(next((scenes[(dx, dy)] / "megadepth").glob("*/sparse"))))
    true = np.array(rec.cameras[1].params)  # a copy: PINHOLE fx fy cx cy (COLMAP pixels)
    rec.cameras[1] = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", true[0] * 1.05, 320, 240)
    rng = np.random.default_rng(0)
    for iid in rec.images:
        for p in rec.images[iid].points2D:
            p.xy = p.xy + rng.normal(scale=noise, size=2)
    rec.update_point_3d_errors()
    colmap.bundle_adjust(rec)
    return rec, true[2:4]


def test_a_decentred_principal_point_is_refined(pp_scenes):
    """`camera.principal_point=auto` on a decentred camera (a crop: 14 / -9 px off on 320x240)
    frees the principal point, and bundle adjustment finds it within a pixel; held, it stays at
    the centre."""
    from dfsfm.sfm import colmap
    from dfsfm.sfm.cameras import PrincipalPointSettings, principal_point_choice

    rec, true_pp = _noisy_model(pp_scenes, 14.0, -9.0)
    assert principal_point_choice(rec, PrincipalPointSettings("fixed")) == {"mode": "fixed", "refined": False}
    choice = principal_point_choice(rec, PrincipalPointSettings("auto"))
    assert choice["refined"], choice
    e = choice["cameras"][1]
    assert e["significance"] > 10 and e["observations"] > 1000
    np.testing.assert_allclose(e["shift_px"], [14.0, -9.0], atol=1.5)
    colmap.bundle_adjust(rec, refine_principal_point=True)
    np.testing.assert_allclose([rec.cameras[1].principal_point_x, rec.cameras[1].principal_point_y], true_pp, atol=1.0)


def test_a_centred_principal_point_is_held(pp_scenes):
    """On a centred camera the free solution stays within a pixel of the centre, below
    `principal_point_min_shift`: held, and the choice says why."""
    from dfsfm.sfm.cameras import PrincipalPointSettings, principal_point_choice

    rec, _ = _noisy_model(pp_scenes, 0.0, 0.0)
    choice = principal_point_choice(rec, PrincipalPointSettings("auto"))
    assert not choice["refined"] and "shift" in choice["why"], choice
    assert np.hypot(*choice["cameras"][1]["shift_px"]) < 1.0
    assert principal_point_choice(rec, PrincipalPointSettings("refine"))["refined"]


def test_a_slightly_decentred_principal_point_is_refined_by_its_effect(pp_scenes):
    """4.3 px off on 320x240 is 1.3 % of the side, under `principal_point_min_shift`; but the free
    point explains a residual of several noise standard deviations per coordinate (its effect), so
    `auto` refines it. The centred camera's effect stays far below the bar."""
    from dfsfm.sfm.cameras import PrincipalPointSettings, principal_point_choice

    rec, _ = _noisy_model(pp_scenes, 4.0, -1.5)
    choice = principal_point_choice(rec, PrincipalPointSettings("auto"))
    assert choice["refined"], choice
    e = choice["cameras"][1]
    assert np.hypot(*e["shift_px"]) < 0.015 * 320 and e["effect"] > 0.25
    np.testing.assert_allclose(e["shift_px"], [4.0, -1.5], atol=1.0)
    assert e["mahalanobis"] == pytest.approx(e["effect"] * np.sqrt(2 * e["observations"]), rel=1e-2)
    held = principal_point_choice(rec, PrincipalPointSettings("auto", min_effect=1e3))
    assert not held["refined"] and "effect" in held["why"], held
    centred, _ = _noisy_model(pp_scenes, 0.0, 0.0)
    assert principal_point_choice(centred, PrincipalPointSettings("auto"))["cameras"][1]["effect"] < 0.1


def test_principal_point_is_held_when_the_tracks_do_not_determine_it(pp_scenes):
    """Keypoints 10 px off: the shift is within the noise (too few standard deviations), so `auto`
    holds it and says why; a shift beyond `principal_point_max_shift` is held as well."""
    from dfsfm.sfm.cameras import PrincipalPointSettings, principal_point_choice

    rec, _ = _noisy_model(pp_scenes, 14.0, -9.0, noise=10.0)
    choice = principal_point_choice(rec, PrincipalPointSettings("auto", min_shift=0.0))
    assert not choice["refined"] and "standard deviations" in choice["why"], choice
    rec, _ = _noisy_model(pp_scenes, 14.0, -9.0)
    choice = principal_point_choice(rec, PrincipalPointSettings("auto", max_shift=0.02))
    assert not choice["refined"] and "shift" in choice["why"] and ">" in choice["why"], choice


def test_principal_point_options_are_checked():
    for key, value in [("principal_point", "free"), ("principal_point_min_significance", -1),
                       ("principal_point_max_shift", 0.7), ("principal_point_min_shift", "big"),
                       ("principal_point_min_effect", 0)]:
        with pytest.raises(SfMError, match=f"camera.{key}="):
            validate_config(cfg(**{f"camera.{key}": value}))
