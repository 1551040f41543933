"""The verified-pair study against true poses (`dfsfm.eval.pair_truth`), on a hand-built database
of three views that see the same points and a fourth whose matches are random."""

import json

import cv2
import numpy as np
import pycolmap
import pytest

from dfsfm.eval.pair_truth import main, pair_truth, separation
from dfsfm.geometry import Camera
from dfsfm.sfm.colmap import write_database


def _look_at(centre: np.ndarray) -> np.ndarray:
    """4x4 world-to-camera of a camera at `centre` looking at the origin, y down."""
    z = -centre / np.linalg.norm(centre)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ centre
    return T


@pytest.fixture()
def study(tmp_path):
    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    X = rng.uniform(-1, 1, (60, 3))
    angles = np.radians([0, 20, 40, 70])
    poses = [_look_at(np.array([6 * np.sin(a), 0.3, -6 * np.cos(a)])) for a in angles]
    scene = tmp_path / "scene"
    for sub in ("images", "intrins", "poses"):
        (scene / sub).mkdir(parents=True)
    keypoints = {}
    for i, T in enumerate(poses, start=1):
        cv2.imwrite(str(scene / "images" / f"{i}.png"), np.zeros((240, 320), np.uint8))
        np.savetxt(scene / "intrins" / f"{i}.txt", K)
        np.savetxt(scene / "poses" / f"{i}.txt", T)
        if i < 4:  # the projections of the points, in their order
            x = (K @ (T[:3, :3] @ X.T + T[:3, 3:4])).T
            keypoints[i] = x[:, :2] / x[:, 2:]
        else:  # image 4: keypoints anywhere
            keypoints[i] = rng.uniform([0, 0], [319, 239], (60, 2))
    same = np.stack([np.arange(60), np.arange(60)], 1)
    matches = {(1, 2): same, (2, 3): same, (1, 3): same,
               (1, 4): np.stack([np.arange(60), rng.permutation(60)], 1),
               (2, 4): np.stack([np.arange(60), rng.permutation(60)], 1)}
    db = tmp_path / "database.db"
    cam = Camera("SIMPLE_RADIAL", 320, 240, np.array([300.0, 159.5, 119.5, 0.0]))
    write_database(db, {1: (cam, False)}, [(i, f"{i}.png", 1) for i in range(1, 5)], keypoints, matches)
    with pycolmap.Database.open(str(db)) as d:
        for (i, j), m in matches.items():
            g = pycolmap.TwoViewGeometry()
            g.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            g.inlier_matches = m.astype(np.uint32)
            d.write_two_view_geometry(i, j, g)
    return db, scene


def test_right_pairs_close_through_a_third_view_and_random_ones_do_not(study):
    db, scene = study
    rows = {tuple(r["pair"]): r for r in pair_truth(db, scene)}
    assert set(rows) == {("1.png", "2.png"), ("2.png", "3.png"), ("1.png", "3.png"), ("1.png", "4.png"),
                         ("2.png", "4.png")}
    for pair in (("1.png", "2.png"), ("2.png", "3.png"), ("1.png", "3.png")):
        r = rows[pair]
        assert r["right"] and r["true_within"] == 1.0 and r["closure"] == 1.0 and r["inliers"] == 60
    for pair in (("1.png", "4.png"), ("2.png", "4.png")):  # a third view (2 or 1) exists but closes ~nothing
        r = rows[pair]
        assert not r["right"] and r["true_within"] < 0.5 and r["closure"] < 0.2
    s = separation(list(rows.values()), "closure")
    assert (s["right"], s["wrong"], s["right_above_wrong"]) == (3, 2, 3)
    assert separation(list(rows.values()), "inliers")["right_above_wrong"] == 0  # 60 inliers everywhere


def test_the_script_writes_its_rows_and_refuses_unpaired_scenes(study, tmp_path, capsys):
    db, scene = study
    out = tmp_path / "truth.json"
    assert main([str(db), "--scene", str(scene), "--json", str(out)]) == 0
    assert "| database.db | 3 / 2 | closure | 1 |" in capsys.readouterr().out
    report = json.loads(out.read_text())[str(db)]
    assert len(report["pairs"]) == 5 and report["separation"]["closure"]["right_above_wrong"] == 3
    with pytest.raises(SystemExit):
        main([str(db), str(db), "--scene", str(scene)])
    assert main([str(tmp_path / "missing.db"), "--scene", str(scene)]) == 2
    bare = tmp_path / "bare"
    (bare / "images").mkdir(parents=True)
    (scene / "images" / "1.png").rename(bare / "images" / "1.png")  # a folder without poses/ and intrins/
    assert main([str(db), "--scene", str(bare)]) == 2
    assert "needs poses/ and intrins/" in capsys.readouterr().err
    assert main([str(db), "--scene", str(tmp_path / "nowhere")]) == 2
    assert "not a scene folder" in capsys.readouterr().err
