"""The synthetic generator against its own exact ground truth."""

import json
import subprocess
import sys

import numpy as np
import pytest

from dfsfm.data.files import load_npz_plain
from dfsfm.data.ply import read_ply
from dfsfm.data.scene import SceneFormatError, read_scene
from dfsfm.data.synthetic import (SyntheticConfig, SyntheticError, bilinear, generate, parse_cli,
                                  read_depth_h5)
from dfsfm.geometry import Camera, relative_pose, relative_pose_error
from dfsfm.data.colmap_model import read_model

SMALL = dict(num_views=6, width=200, height=150, seed=3)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    out = {}
    for texture in ("textured", "texture_poor"):
        cfg = SyntheticConfig(out=str(root / texture), texture=texture, **SMALL)
        out[texture] = generate(cfg, progress=False)
    return out


def _depth(path, view):
    return read_depth_h5(path / "depths" / f"{view.stem}.h5")


def test_layout_and_outputs(scenes):
    root = scenes["textured"]
    scene = read_scene(root)
    assert len(scene.views) == SMALL["num_views"]
    assert scene.has_poses and scene.has_intrinsics
    manifest = json.loads((root / "scene.json").read_text())
    assert manifest["config"]["num_views"] == SMALL["num_views"]
    xyz, rgb = read_ply(root / "gt_points.ply")
    assert len(xyz) == manifest["stats"]["gt_points"] > 1000 and rgb.shape == xyz.shape
    assert (root / "preview.png").is_file()
    assert not any(p.name.startswith(".") for p in root.parent.iterdir())  # no temp folder left


@pytest.mark.parametrize("texture", ["textured", "texture_poor"])
def test_depth_is_consistent_across_views(scenes, texture):
    """A pixel back-projected with its depth in view A lands where view B's depth says the surface is."""
    root = scenes[texture]
    scene = read_scene(root)
    cam = Camera.from_K(scene.views[0].K, SMALL["width"], SMALL["height"])
    checked = 0
    for a, b in [(0, 1), (1, 2), (0, 5)]:
        va, vb = scene.views[a], scene.views[b]
        da, db = _depth(root, va), _depth(root, vb)
        ys, xs = np.mgrid[0:da.shape[0]:2, 0:da.shape[1]:2]
        pix = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)
        z = da[ys, xs].ravel().astype(np.float64)
        ok = z > 0
        world = va.cam_from_world.inv().transform(cam.unproject(pix[ok], z[ok]))
        pb = vb.cam_from_world.transform(world)
        uv, front = cam.project(pb)
        inside = front & cam.in_image(uv, margin=1.0)
        rel = np.abs(bilinear(db, uv[inside]) - pb[inside, 2]) / pb[inside, 2]
        visible = rel < 0.01  # the rest is occluded in B
        assert visible.mean() > 0.5
        assert np.median(rel[visible]) < 1e-4
        assert np.percentile(rel[visible], 95) < 1e-3
        checked += visible.sum()
    assert checked > 1000


def test_megadepth_layout_reads_back(scenes):
    root = scenes["textured"]
    scene = read_scene(root)
    md = root / "megadepth"
    infos = list((md / "scene_info").glob("*.npz"))
    assert len(infos) == 1
    info = load_npz_plain(infos[0])
    assert len(info["image_paths"]) == len(scene.views)
    for k, view in enumerate(scene.views):
        assert (md / info["image_paths"][k]).is_file()
        np.testing.assert_allclose(info["poses"][k], view.cam_from_world.matrix(), atol=1e-12)
        np.testing.assert_allclose(info["intrinsics"][k], view.K + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]))
        np.testing.assert_array_equal(read_depth_h5(md / info["depth_paths"][k]), _depth(root, view))
    pairs = info["pair_infos"]
    assert pairs.shape[1] == 3 and all(0 < p[1] <= 1 for p in pairs)
    # the COLMAP sparse model: same poses, observations agree with projections
    model = read_model(md / infos[0].stem / "sparse")
    assert len(model.images) == len(scene.views)
    for iid, im in model.images.items():
        gt = scene.view(im.name).cam_from_world
        err_R, err_t = relative_pose_error(gt, im.cam_from_world)
        assert err_R < 1e-6 and np.allclose(gt.t, im.cam_from_world.t)
    cam = model.cameras[1]
    for pid, pt in list(model.points3D.items())[:200]:
        assert len(pt.track) >= 2
        for iid, k in pt.track:
            im = model.images[int(iid)]
            uv, _ = cam.project(im.cam_from_world.transform(pt.xyz[None]))
            np.testing.assert_allclose(uv[0], im.keypoints[k], atol=1e-6)
    # D2-Net style per-image visibility
    id_to_2d = info["points3D_id_to_2D"]
    assert sum(len(d) for d in id_to_2d) == sum(len(p.track) for p in model.points3D.values())


def test_texture_poor_has_far_less_gradient_energy(scenes):
    import cv2

    def energy(root):
        vals = []
        for p in sorted((root / "images").glob("*.png")):
            g = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2GRAY).astype(np.float64)
            gx, gy = cv2.Sobel(g, cv2.CV_64F, 1, 0), cv2.Sobel(g, cv2.CV_64F, 0, 1)
            vals.append(np.median(gx ** 2 + gy ** 2))  # median: surfaces, not silhouettes
        return np.mean(vals)

    # same seed, same geometry: only the surfaces differ
    assert energy(scenes["textured"]) > 10 * energy(scenes["texture_poor"])


def test_deterministic_and_rerun_reuses(tmp_path, scenes):
    cfg = SyntheticConfig(out=str(tmp_path / "again"), texture="textured", **SMALL)
    out = generate(cfg, progress=False)
    for name in ("000.png", "005.png"):
        assert (out / "images" / name).read_bytes() == (scenes["textured"] / "images" / name).read_bytes()
    stamp = (out / "scene.json").stat().st_mtime_ns
    generate(cfg, progress=False)  # same config: nothing rewritten
    assert (out / "scene.json").stat().st_mtime_ns == stamp
    other = SyntheticConfig(out=str(out), texture="textured", **{**SMALL, "seed": 4})
    with pytest.raises(SyntheticError, match="different synthetic scene"):
        generate(other, progress=False)


def test_other_seed_other_scene(tmp_path, scenes):
    cfg = SyntheticConfig(out=str(tmp_path / "s4"), **{**SMALL, "seed": 4, "num_views": 2}, megadepth=False, ply=False)
    out = generate(cfg, progress=False)
    assert (out / "images" / "000.png").read_bytes() != (scenes["textured"] / "images" / "000.png").read_bytes()


def test_forward_trajectory_moves_forward(tmp_path):
    cfg = SyntheticConfig(out=str(tmp_path / "fwd"), trajectory="forward", num_views=4, width=160, height=120,
                          megadepth=False, ply=False)
    scene = read_scene(generate(cfg, progress=False))
    centres = np.stack([v.cam_from_world.center for v in scene.views])
    steps = np.diff(centres[:, 1])
    assert np.all(steps > 0)
    rel = relative_pose(scene.views[0].cam_from_world, scene.views[1].cam_from_world)
    # camera 1 is ahead of camera 0: camera-0 coordinates of centre 1 have positive z
    c1_in_0 = rel.inv().t
    assert c1_in_0[2] > 0


def test_bad_options(tmp_path):
    with pytest.raises(SyntheticError, match="unknown option 'num_view'"):
        parse_cli([f"out={tmp_path}/x", "num_view=3"])
    with pytest.raises(SyntheticError, match="texture='shiny'"):
        generate(parse_cli([f"out={tmp_path}/x", "texture=shiny"]), progress=False)
    with pytest.raises(SyntheticError, match="num_views"):
        generate(SyntheticConfig(out=str(tmp_path / "x"), num_views=1), progress=False)
    with pytest.raises(SyntheticError, match="out=DIR is required"):
        generate(SyntheticConfig(), progress=False)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    with pytest.raises(SyntheticError, match="exists and has other content"):
        generate(SyntheticConfig(out=str(busy), num_views=2), progress=False)
    assert (busy / "notes.txt").read_text() == "mine"


def test_cli_exit_codes(tmp_path):
    bad = subprocess.run([sys.executable, "-m", "dfsfm.data.synthetic", f"out={tmp_path}/c", "colour=red"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "unknown option 'colour'" in bad.stderr
    ok = subprocess.run([sys.executable, "-m", "dfsfm.data.synthetic", f"out={tmp_path}/c", "num_views=2",
                         "width=64", "height=48", "megadepth=false", "ply=false"], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert len(read_scene(tmp_path / "c").views) == 2


@pytest.mark.parametrize("texture", ["textured", "texture_poor"])
def test_background_textures_do_not_repeat_about_the_centre(texture):
    """A background plane's albedo at a point and at its mirror image about the plane's centre are
    unrelated (a full orbit would otherwise see each wall's texture twice, mirrored: false matches
    that agree with a wrong geometry); and no two background surfaces share a texture."""
    from dfsfm.data.synthetic import Plane, build_scene

    scene = build_scene(SyntheticConfig(out="unused", texture=texture, seed=1))
    backgrounds = [p for p in scene.primitives if isinstance(p, Plane) and not p.occluder]
    assert len(backgrounds) == 6 and len({p.texture for p in backgrounds}) == 6
    rng = np.random.default_rng(0)
    for plane in backgrounds:
        a = rng.uniform(-0.95, 0.95, (4000, 2)) * [plane.hu, plane.hv]
        pts = plane.p + a[:, :1] * plane.u + a[:, 1:] * plane.v
        mirrored = plane.p - a[:, :1] * plane.u - a[:, 1:] * plane.v
        d = np.broadcast_to(-plane.n, pts.shape)
        tex = scene.textures[plane.texture]
        footprint = np.full(len(pts), 1e-3)
        here = tex.sample(plane.surface(pts, d)[1], footprint).mean(-1)
        there = tex.sample(plane.surface(mirrored, d)[1], footprint).mean(-1)
        assert abs(np.corrcoef(here, there)[0, 1]) < 0.3, plane
        uv = plane.surface(pts, d)[1]
        assert uv.min() >= 0 and (uv.max(0) <= [2 * plane.hu, 2 * plane.hv]).all()


def test_shiny_objects_have_highlights_that_move_with_the_view(tmp_path):
    """`specular` adds a white highlight: the same depth maps, no pixel darker, some much brighter,
    and where the highlights sit changes with the view (view-dependent appearance)."""
    from dfsfm.data.synthetic import build_scene, render_view

    opts = dict(out="unused", seed=2, width=160, height=120, num_views=3, orbit_arc_deg=90.0, background="sky",
                texture="texture_poor", noise_std=0.0, supersample=1)
    matte, shiny = build_scene(SyntheticConfig(**opts)), build_scene(SyntheticConfig(**opts, specular=0.8))
    rng = np.random.default_rng(0)
    lifts = []
    for pose in shiny.poses:
        a, da = render_view(matte, pose, 1, True, rng, 0.0)
        b, db = render_view(shiny, pose, 1, True, rng, 0.0)
        np.testing.assert_array_equal(da, db)
        lift = b.astype(int).sum(-1) - a.astype(int).sum(-1)
        assert lift.min() >= 0 and lift.max() > 150  # a highlight, never darker
        lifts.append(lift > 30)
    assert not np.array_equal(lifts[0], lifts[-1])


def test_hard_case_options_are_checked(tmp_path):
    for bad in (dict(specular=1.5), dict(shininess=0), dict(principal_dx=400), dict(object_spread=-1)):
        with pytest.raises(SyntheticError):
            generate(SyntheticConfig(out=str(tmp_path / "x"), **SMALL, **bad), progress=False)


def test_grain_adds_faint_fine_texture_to_texture_poor_surfaces():
    """`grain` gives texture-poor surfaces a fine texture at pixel scale, far fainter than the
    textured scene's, with the same geometry (depth) and without changing scenes that do not set it."""
    import cv2

    from dfsfm.data.synthetic import build_scene, render_view

    opts = dict(out="unused", seed=2, width=200, height=150, num_views=2, orbit_arc_deg=60.0, background="sky",
                noise_std=0.0, supersample=1)

    def view(**kw):
        scene = build_scene(SyntheticConfig(**opts, **kw))
        return render_view(scene, scene.poses[0], 1, True, np.random.default_rng(0), 0.0)

    def fine_energy(image, depth):  # median Laplacian energy on surfaces (away from silhouettes)
        g = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float64)
        lap = cv2.Laplacian(cv2.GaussianBlur(g, (0, 0), 0.7), cv2.CV_64F) ** 2
        inner = cv2.erode((depth > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        edges = cv2.dilate(cv2.Canny((depth * 20).astype(np.uint8), 1, 2), np.ones((5, 5), np.uint8)) > 0
        return np.median(lap[inner & ~edges])

    poor, d_poor = view(texture="texture_poor")
    grain, d_grain = view(texture="texture_poor", grain=0.1)
    textured, _ = view(texture="textured")
    np.testing.assert_array_equal(d_poor, d_grain)
    e_poor, e_grain, e_textured = fine_energy(poor, d_poor), fine_energy(grain, d_grain), fine_energy(textured, d_poor)
    assert e_grain > 3 * e_poor
    assert e_textured > 3 * e_grain
    np.testing.assert_array_equal(view(texture="texture_poor", grain=0.0)[0], poor)
    with pytest.raises(SyntheticError, match="grain"):
        generate(SyntheticConfig(out="unused", **SMALL, grain=0.8), progress=False)
