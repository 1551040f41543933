"""Invariants of the geometry core, in numpy and torch."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dfsfm.geometry import (Camera, Pose, look_at, relative_pose, relative_pose_error, rotation_angle,
                            similarity_transform_pose, triangulate_dlt, triangulate_views)


def random_poses(rng, n):
    R = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    t = rng.normal(size=(n, 3))
    return Pose(R, t)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.mark.parametrize("to", [np.asarray, torch.from_numpy])
def test_compose_inverse_is_identity(rng, to):
    p = random_poses(rng, 7)
    p = Pose(to(p.R), to(p.t))
    ident = p @ p.inv()
    np.testing.assert_allclose(np.asarray(ident.R), np.broadcast_to(np.eye(3), (7, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.asarray(ident.t), 0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(p.inv().inv().matrix()), np.asarray(p.matrix()), atol=1e-12)


def test_compose_matches_matrix_product(rng):
    a, b = random_poses(rng, 5), random_poses(rng, 5)
    np.testing.assert_allclose((a @ b).matrix(), a.matrix() @ b.matrix(), atol=1e-12)
    pts = rng.normal(size=(5, 10, 3))
    np.testing.assert_allclose((a @ b).transform(pts), a.transform(b.transform(pts)), atol=1e-12)
    np.testing.assert_allclose(Pose.from_matrix(a.matrix()).R, a.R)


def test_center_is_mapped_to_origin(rng):
    p = random_poses(rng, 4)
    np.testing.assert_allclose(p.transform(p.center[:, None])[:, 0], 0, atol=1e-12)


@pytest.mark.parametrize("model", ["PINHOLE", "SIMPLE_RADIAL"])
@pytest.mark.parametrize("to", [np.asarray, torch.from_numpy])
def test_project_unproject_roundtrip(rng, model, to):
    params = np.array([500.0, 520.0, 319.5, 239.5]) if model == "PINHOLE" else np.array([500.0, 319.5, 239.5, -0.08])
    cam = Camera(model, 640, 480, to(params))
    pix = to(rng.uniform([0, 0], [640, 480], size=(100, 2)))
    depth = to(rng.uniform(1, 10, size=100))
    pts = cam.unproject(pix, depth)
    np.testing.assert_allclose(np.asarray(pts[:, 2]), np.asarray(depth), rtol=1e-12)
    back, valid = cam.project(pts)
    assert bool(valid.all())
    np.testing.assert_allclose(np.asarray(back), np.asarray(pix), atol=1e-6)


def test_batched_cameras_broadcast(rng):
    params = np.array([[500.0, 500, 10, 20], [300, 310, 5, 6]])
    cam = Camera("PINHOLE", 64, 48, params)
    pts = rng.uniform(1, 2, size=(2, 9, 3))
    pix, _ = cam.project(pts)
    assert pix.shape == (2, 9, 2)
    for i in range(2):
        single = Camera("PINHOLE", 64, 48, params[i])
        np.testing.assert_allclose(pix[i], single.project(pts[i])[0])
    assert cam.K().shape == (2, 3, 3)


def test_scale_matches_resized_image(rng):
    """A 3D point projects into the half-size image at the half-size pixel of its projection."""
    cam = Camera("PINHOLE", 640, 480, np.array([500.0, 500.0, 319.5, 239.5]))
    small = cam.scale(0.5)
    assert (small.width, small.height) == (320, 240)
    pts = rng.uniform([-1, -1, 2], [1, 1, 5], size=(20, 3))
    full = cam.project(pts)[0]
    half = small.project(pts)[0]
    np.testing.assert_allclose(half, (full + 0.5) * 0.5 - 0.5, atol=1e-9)
    # the image centre stays the image centre
    np.testing.assert_allclose(small.principal_point, [159.5, 119.5])


def test_relative_pose_invariant_to_similarity(rng):
    poses = random_poses(rng, 6)
    s = 3.7
    R = Rotation.random(random_state=1).as_matrix()
    t = rng.normal(size=3)
    moved = similarity_transform_pose(poses, s, R, t)
    # same camera sees the same point (scaled depth)
    X = rng.normal(size=(6, 1, 3))
    np.testing.assert_allclose(moved.transform(s * X @ R.T + t), s * poses.transform(X), atol=1e-9)
    i, j = np.triu_indices(6, 1)
    rel_a = relative_pose(poses[i], poses[j])
    rel_b = relative_pose(moved[i], moved[j])
    err_R, err_t = relative_pose_error(rel_a, rel_b)
    assert np.max(err_R) < 1e-5 and np.max(err_t) < 1e-5


def test_relative_pose_error_values():
    ident = Pose(np.eye(3), np.array([1.0, 0, 0]))
    R10 = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    est = Pose(R10, np.array([0.0, 1, 0]))
    err_R, err_t = relative_pose_error(ident, est)
    assert err_R == pytest.approx(10)
    assert err_t == pytest.approx(90)
    flipped = Pose(np.eye(3), np.array([-1.0, 0, 0]))
    assert relative_pose_error(ident, flipped)[1] == pytest.approx(180)
    assert relative_pose_error(ident, flipped, ignore_translation_sign=True)[1] == pytest.approx(0)
    assert rotation_angle(torch.eye(3, dtype=torch.float64)).item() == pytest.approx(0)


@pytest.mark.parametrize("to", [np.asarray, torch.from_numpy])
def test_dlt_recovers_points(rng, to):
    X = rng.uniform([-1, -1, -1], [1, 1, 1], size=(50, 3))
    poses = [look_at(np.array([6 * np.cos(a), 6 * np.sin(a), 1.0]), np.zeros(3)) for a in np.linspace(0, 1.5, 4)]
    poses = Pose(np.stack([p.R for p in poses]), np.stack([p.t for p in poses]))
    cam = Camera("SIMPLE_RADIAL", 640, 480, np.array([600.0, 319.5, 239.5, 0.05]))
    pix = np.stack([cam.project(poses[v].transform(X))[0] for v in range(4)], axis=1)  # (N, V, 2)
    visible = np.ones((50, 4), bool)
    visible[::3, 0] = False  # some points seen only by three views
    cam_t = Camera(cam.model, cam.width, cam.height, to(cam.params))
    Xr = triangulate_views([cam_t] * 4, Pose(to(poses.R), to(poses.t)), to(pix), to(visible))
    np.testing.assert_allclose(np.asarray(Xr), X, atol=1e-6)
    # direct call with pixels and K [R|t]
    P = cam.K() @ poses.matrix34()
    pin = Camera("PINHOLE", 640, 480, np.array([600.0, 600, 319.5, 239.5]))
    pix_pin = np.stack([pin.project(poses[v].transform(X))[0] for v in range(4)], axis=1)
    np.testing.assert_allclose(triangulate_dlt(P[None], pix_pin), X, atol=1e-6)


def test_look_at_faces_target():
    p = look_at(np.array([5.0, 0, 2]), np.array([0.0, 0, 0]))
    target_cam = p.transform(np.zeros((1, 3)))[0]
    assert target_cam[2] > 0 and abs(target_cam[0]) < 1e-12 and abs(target_cam[1]) < 1e-12
    # world up (+z) points up in the image (negative y)
    up_cam = p.R @ np.array([0, 0, 1.0])
    assert up_cam[1] < 0
