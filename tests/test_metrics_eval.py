"""Pose AUC, registration rate, Umeyama alignment and triangulation accuracy / completeness."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dfsfm.geometry.pose_errors import pairwise_pose_errors, pose_auc, registration_rate
from dfsfm.eval.triangulation import accuracy_completeness, cloud_extent, umeyama
from dfsfm.geometry import look_at, similarity_transform_pose


def orbit_poses(n=6, seed=0):
    rng = np.random.default_rng(seed)
    poses = {}
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = np.array([4 * np.cos(a), 4 * np.sin(a), 1.5]) + rng.normal(0, 0.2, 3)
        poses[f"{k:03d}.png"] = look_at(eye, rng.normal(0, 0.3, 3))
    return poses


def test_auc_of_ground_truth_is_100_and_invariant_to_similarity():
    gt = orbit_poses()
    auc = pose_auc(pairwise_pose_errors(gt, gt)["max"])
    assert all(v == pytest.approx(100.0, abs=1e-9) for v in auc.values())
    R = Rotation.from_euler("xyz", [30, -50, 110], degrees=True).as_matrix()
    t = np.array([3.0, -7.0, 2.5])
    moved = {n: similarity_transform_pose(p, 0.37, R, t) for n, p in gt.items()}
    # the transformed model really is different: its camera centres moved
    assert np.linalg.norm(moved["000.png"].center - gt["000.png"].center) > 1.0
    err = pairwise_pose_errors(gt, moved)
    assert err["max"].max() < 1e-5
    auc = pose_auc(err["max"])
    assert all(v == pytest.approx(100.0, abs=1e-3) for v in auc.values())


def test_one_unregistered_image_lowers_auc_by_the_pairs_it_is_in():
    gt = orbit_poses(6)
    est = {n: p for n, p in gt.items() if n != "003.png"}
    err = pairwise_pose_errors(gt, est)
    assert len(err["max"]) == 15 and np.isinf(err["max"]).sum() == 5
    # 10 of the 15 pairs are exact, 5 are infinitely wrong: recall is 10/15 from error 0 on.
    for v in pose_auc(err["max"]).values():
        assert v == pytest.approx(100 * 10 / 15, abs=1e-6)
    assert registration_rate(gt, est) == pytest.approx(100 * 5 / 6)


def test_auc_by_hand():
    # errors 0.5, 2, inf: recall 1/3 from 0.5, 2/3 from 2 (trapezoids between the samples)
    auc = pose_auc(np.array([0.5, 2.0, np.inf]), thresholds=(1, 3))
    assert auc[1] == pytest.approx(100 * (0.5 * 0.5 / 3 + 0.5 / 3) / 1)
    area3 = 0.5 * 0.5 / 3 + 1.5 * (1 / 3 + 2 / 3) / 2 + 1.0 * 2 / 3
    assert auc[3] == pytest.approx(100 * area3 / 3)
    assert pose_auc(np.array([np.nan, 0.0]), thresholds=(5,))[5] == pytest.approx(50.0)
    assert pose_auc(np.array([]), thresholds=(5,))[5] == 0.0


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    R = Rotation.from_euler("zyx", [80, 20, -140], degrees=True).as_matrix()
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 0.5])
    sim = umeyama(src, dst)
    assert sim.scale == pytest.approx(2.5)
    np.testing.assert_allclose(sim.R, R, atol=1e-9)
    np.testing.assert_allclose(sim.apply(src), dst, atol=1e-9)
    # a mirrored target still gives a proper rotation
    assert np.linalg.det(umeyama(src, dst * np.array([1, 1, -1])).R) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="collinear"):
        line = np.outer(np.arange(5.0), [1, 2, 3])
        umeyama(line, line)
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(src[:2], dst[:2])


def test_accuracy_and_completeness_on_a_known_cloud():
    gx, gy = np.meshgrid(np.arange(10.0), np.arange(10.0))
    gt = np.stack([gx.ravel(), gy.ravel(), np.zeros(100)], -1)  # 10x10 grid, spacing 1
    est = np.array([[0, 0, 0.05], [1, 1, 0.2], [2, 2, 0.6], [50, 50, 0]])
    m = accuracy_completeness(est, gt, [0.1, 0.5, 1.0])
    assert m["accuracy"] == pytest.approx({0.1: 25.0, 0.5: 50.0, 1.0: 75.0})
    # only the grid points right under the first three estimates are close (neighbours are > 1.0 away)
    assert m["completeness"] == pytest.approx({0.1: 1.0, 0.5: 2.0, 1.0: 3.0})
    empty = accuracy_completeness(np.zeros((0, 3)), gt, [0.1])
    assert empty == {"accuracy": {0.1: 0.0}, "completeness": {0.1: 0.0}}
    assert cloud_extent(gt) == pytest.approx(np.sqrt(2) * 9)
