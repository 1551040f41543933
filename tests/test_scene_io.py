"""Scene-folder layout and the COLMAP adapter."""

import numpy as np
import pycolmap
import pytest

from dfsfm.data.ply import read_ply, write_ply
from dfsfm.data.scene import SceneFormatError, read_scene, write_scene_gt
from dfsfm.geometry import Camera, Pose, look_at
from dfsfm.data.colmap_model import (ColmapModelError, ImageRecord, Model, Point3D, from_colmap_xy, read_model,
                                     to_colmap_xy, write_model)
from dfsfm.sfm.colmap import camera_from_colmap, camera_to_colmap, model_to_reconstruction, reconstruction_to_model


def _scene(tmp_path, names=("a.png", "b.png", "c10.png", "c2.png")):
    (tmp_path / "images").mkdir()
    for n in names:
        (tmp_path / "images" / n).write_bytes(b"")
    K = np.array([[500.0, 0, 319.5], [0, 500, 239.5], [0, 0, 1]])
    poses = [look_at(np.array([3.0 * np.cos(a), 3 * np.sin(a), 1]), np.zeros(3)) for a in range(len(names))]
    write_scene_gt(tmp_path, list(names), [K] * len(names), poses)
    return K, poses


def test_scene_roundtrip_and_natural_order(tmp_path):
    K, poses = _scene(tmp_path)
    scene = read_scene(tmp_path)
    assert scene.names == ["a.png", "b.png", "c2.png", "c10.png"]
    v = scene.view("c10.png")
    np.testing.assert_allclose(v.K, K)
    np.testing.assert_allclose(v.cam_from_world.matrix(), poses[2].matrix(), atol=1e-15)
    assert scene.poses().R.shape == (4, 3, 3)


def test_scene_without_gt(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "x.jpg").write_bytes(b"")
    scene = read_scene(tmp_path)
    assert not scene.has_poses and scene.views[0].K is None


def test_pose_without_image_is_named(tmp_path):
    _scene(tmp_path)
    (tmp_path / "poses" / "ghost.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(SceneFormatError, match=r"ghost\.txt: pose file without an image"):
        read_scene(tmp_path)


def test_image_without_pose_is_named(tmp_path):
    _scene(tmp_path)
    (tmp_path / "images" / "lonely.png").write_bytes(b"")
    with pytest.raises(SceneFormatError, match=r"lonely\.\*: image without a intrinsics file"):
        read_scene(tmp_path)
    (tmp_path / "intrins" / "lonely.txt").write_text((tmp_path / "intrins" / "a.txt").read_text())
    with pytest.raises(SceneFormatError, match=r"poses/lonely\.txt is missing"):
        read_scene(tmp_path)


def test_bad_matrices(tmp_path):
    _scene(tmp_path)
    (tmp_path / "poses" / "a.txt").write_text("1 2 3\n")
    with pytest.raises(SceneFormatError, match=r"a\.txt: expected a 4x4 matrix"):
        read_scene(tmp_path)
    (tmp_path / "poses" / "a.txt").write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(SceneFormatError, match="not a rigid"):
        read_scene(tmp_path)


def test_not_a_scene_folder(tmp_path):
    with pytest.raises(SceneFormatError, match="no images/ inside"):
        read_scene(tmp_path)
    (tmp_path / "images").mkdir()
    with pytest.raises(SceneFormatError, match="no image files"):
        read_scene(tmp_path)


@pytest.mark.parametrize("cam", [Camera("PINHOLE", 640, 480, np.array([500.0, 510, 319.5, 239.5])),
                                 Camera("SIMPLE_RADIAL", 640, 480, np.array([500.0, 320.1, 240.2, -0.03]))])
def test_camera_conversion_shifts_principal_point(cam):
    c = camera_to_colmap(cam, 3)
    assert c.camera_id == 3 and c.model.name == cam.model
    np.testing.assert_allclose(c.principal_point_x, float(cam.principal_point[0]) + 0.5)
    np.testing.assert_allclose(camera_from_colmap(c).params, cam.params)
    # COLMAP projects a point to the dfsfm projection + 0.5
    X = np.array([[0.3, -0.2, 2.0]])
    ours = cam.project(X)[0][0]
    theirs = c.img_from_cam(X)[0]
    np.testing.assert_allclose(theirs, ours + 0.5, atol=1e-9)
    np.testing.assert_allclose(from_colmap_xy(to_colmap_xy(ours)), ours)


def test_model_roundtrip_and_reprojection(tmp_path):
    cam = Camera("SIMPLE_RADIAL", 320, 240, np.array([300.0, 159.5, 119.5, 0.01]))
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.5, 0.5, size=(30, 3))
    poses = [look_at(np.array([3.0 * np.cos(a), 3 * np.sin(a), 0.5]), np.zeros(3)) for a in (0.0, 0.3, 0.6)]
    model = Model(cameras={1: cam})
    for i, p in enumerate(poses):
        uv, _ = cam.project(p.transform(X))
        model.images[i + 1] = ImageRecord(f"{i}.png", 1, p, uv, np.arange(30) + 1)
    for j in range(30):
        model.points3D[j + 1] = Point3D(X[j], np.array([[1, j], [2, j], [3, j]]))
    write_model(model, tmp_path / "m")
    rec = pycolmap.Reconstruction(str(tmp_path / "m"))
    assert rec.num_reg_images() == 3 and rec.num_points3D() == 30
    assert rec.compute_mean_reprojection_error() < 1e-6  # COLMAP agrees with our projection + 0.5
    back = read_model(tmp_path / "m")
    np.testing.assert_allclose(back.images[2].keypoints, model.images[2].keypoints, atol=1e-9)
    np.testing.assert_allclose(back.images[3].cam_from_world.matrix(), poses[2].matrix(), atol=1e-12)
    np.testing.assert_allclose(back.points3D[7].xyz, X[6])
    with pytest.raises(FileNotFoundError, match="no COLMAP model"):
        read_model(tmp_path / "nothing")


def _assert_same_model(a: Model, b: Model):
    assert a.cameras.keys() == b.cameras.keys() and a.images.keys() == b.images.keys()
    for c in a.cameras:
        assert a.cameras[c].model == b.cameras[c].model
        np.testing.assert_allclose(a.cameras[c].params, b.cameras[c].params, atol=1e-12)
    for i, im in a.images.items():
        other = b.images[i]
        assert (im.name, im.camera_id) == (other.name, other.camera_id)
        np.testing.assert_allclose(im.cam_from_world.matrix(), other.cam_from_world.matrix(), atol=1e-12)
        np.testing.assert_allclose(im.keypoints, other.keypoints, atol=1e-12)
        np.testing.assert_array_equal(im.point3D_ids, other.point3D_ids)
    assert a.points3D.keys() == b.points3D.keys()
    for k, p in a.points3D.items():
        np.testing.assert_allclose(p.xyz, b.points3D[k].xyz, atol=1e-12)
        np.testing.assert_array_equal(p.rgb, b.points3D[k].rgb)
        np.testing.assert_array_equal(p.track, b.points3D[k].track)


@pytest.mark.parametrize("text", [False, True])
def test_numpy_model_files_agree_with_pycolmap(tmp_path, text):
    """The numpy reader/writer and pycolmap read each other's files (non-ASCII names, with spaces in
    binary files: COLMAP's text reader ends a name at a space; an image without keypoints;
    unregistered images left out as COLMAP does)."""
    cams = {1: Camera("SIMPLE_RADIAL", 320, 240, np.array([300.0, 159.5, 119.5, 0.01])),
            2: Camera("PINHOLE", 640, 480, np.array([500.0, 510, 319.5, 239.5]))}
    rng = np.random.default_rng(1)
    X = rng.uniform(-0.5, 0.5, size=(12, 3))
    model = Model(cameras=cams)
    for i, a in enumerate((0.0, 0.4, 0.8)):
        pose = look_at(np.array([3.0 * np.cos(a), 3 * np.sin(a), 0.5]), np.zeros(3))
        uv, _ = cams[1 + i % 2].project(pose.transform(X))
        ids = np.arange(12) + 1
        ids[::4] = -1
        model.images[i + 1] = ImageRecord(f"vue{'_' if text else ' '}{i}{'_' if text else ' '}é.png", 1 + i % 2, pose, uv, ids)
    model.images[4] = ImageRecord("empty.png", 1, look_at(np.array([3.0, 1, 1]), np.zeros(3)))
    model.images[5] = ImageRecord("unregistered.png", 1, None)
    for j in range(12):
        if j % 4:
            model.points3D[j + 1] = Point3D(X[j], np.array([[1, j], [2, j], [3, j]]), np.array([j, 2 * j, 3], np.uint8))
    write_model(model, tmp_path / "np", text=text)
    expected = Model(model.cameras, {i: im for i, im in model.images.items() if i != 5}, model.points3D)
    _assert_same_model(read_model(tmp_path / "np"), expected)
    rec = pycolmap.Reconstruction(str(tmp_path / "np"))
    assert rec.num_reg_images() == 4 and rec.num_points3D() == 9
    _assert_same_model(reconstruction_to_model(rec), expected)
    rec = model_to_reconstruction(expected)
    (tmp_path / "pc").mkdir()
    rec.write_text(str(tmp_path / "pc")) if text else rec.write_binary(str(tmp_path / "pc"))
    _assert_same_model(read_model(tmp_path / "pc"), expected)
    (tmp_path / "pc" / ("points3D.txt" if text else "points3D.bin")).write_bytes(b"\x01\x02garbage")
    with pytest.raises(ColmapModelError, match="points3D"):
        read_model(tmp_path / "pc")


def test_ply_roundtrip(tmp_path):
    xyz = np.random.default_rng(0).normal(size=(50, 3))
    rgb = np.random.default_rng(1).integers(0, 255, size=(50, 3)).astype(np.uint8)
    write_ply(tmp_path / "p.ply", xyz, rgb)
    x2, c2 = read_ply(tmp_path / "p.ply")
    np.testing.assert_allclose(x2, xyz, atol=1e-6)
    np.testing.assert_array_equal(c2, rgb)
    # pycolmap reads it too
    rec = pycolmap.Reconstruction()
    rec.import_PLY(str(tmp_path / "p.ply"))
    assert rec.num_points3D() == 50
