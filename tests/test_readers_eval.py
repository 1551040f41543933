"""Benchmark readers (ETH3D, IMC, scene folders, bag lists) on tiny fixture files written here."""

from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from omegaconf import OmegaConf
from scipy.spatial.transform import Rotation

from dfsfm.data.ply import write_ply
from dfsfm.data.scene import write_scene_gt
from dfsfm.eval.datasets import (DatasetError, load_units, materialize, read_bag_lists, read_scene_folders,
                                 sample_bags)
from dfsfm.geometry import Pose


def random_pose(rng) -> Pose:
    return Pose(Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(), rng.normal(size=3))


def write_image(path: Path, seed: int):
    path.parent.mkdir(parents=True, exist_ok=True)
    img = (np.random.default_rng(seed).random((24, 32, 3)) * 255).astype(np.uint8)
    assert cv2.imwrite(str(path), img)


# ---- ETH3D -----------------------------------------------------------------------------------------
def make_eth3d_scene(root: Path, n=3, seed=0):
    rng = np.random.default_rng(seed)
    calib = root / "dslr_calibration_undistorted"
    calib.mkdir(parents=True)
    (calib / "cameras.txt").write_text("# Camera list\n1 PINHOLE 32 24 30.5 31.5 16.0 12.0\n")
    lines, poses = ["# Image list"], {}
    for k in range(n):
        name = f"DSC_{k + 1:04d}.JPG"
        write_image(root / "images" / "dslr_images_undistorted" / name, k)
        p = random_pose(rng)
        x, y, z, w = Rotation.from_matrix(p.R).as_quat()
        lines += [f"{k + 1} {w} {x} {y} {z} {p.t[0]} {p.t[1]} {p.t[2]} 1 dslr_images_undistorted/{name}", ""]
        poses[name] = p
    (calib / "images.txt").write_text("\n".join(lines) + "\n")
    (calib / "points3D.txt").write_text("# 3D point list\n")
    scans = root / "dslr_scan_eval"
    scans.mkdir()
    write_ply(scans / "scan1.ply", np.array([[0.0, 0, 0], [1, 0, 0]]))
    write_ply(scans / "scan2.ply", np.array([[0.0, 1, 0]]))
    (scans / "scan_alignment.mlp").write_text(
        '<!DOCTYPE MeshLabDocument>\n<MeshLabProject>\n <MeshGroup>\n'
        '  <MLMesh label="scan1.ply" filename="scan1.ply">\n'
        '   <MLMatrix44>\n1 0 0 10 \n0 1 0 0 \n0 0 1 0 \n0 0 0 1 \n</MLMatrix44>\n  </MLMesh>\n'
        '  <MLMesh label="scan2.ply" filename="scan2.ply">\n'
        '   <MLMatrix44>\n1 0 0 0 \n0 1 0 0 \n0 0 1 5 \n0 0 0 1 \n</MLMatrix44>\n  </MLMesh>\n'
        ' </MeshGroup>\n</MeshLabProject>\n')
    return poses


def eth3d_cfg(root, **kw):
    return OmegaConf.create({"name": "eth3d", "type": "eth3d", "root": str(root), "scenes": None, "bags": None,
                             "triangulation": {"thresholds": [0.01, 0.02, 0.05], "relative": False,
                                               "max_gt_points": None}, **kw})


def test_eth3d_reader(tmp_path):
    poses = make_eth3d_scene(tmp_path / "eth3d" / "courtyard")
    (units,) = load_units(eth3d_cfg(tmp_path / "eth3d"))
    assert units.scene == "courtyard" and units.names == sorted(poses)
    for name, p in poses.items():
        np.testing.assert_allclose(units.gt_poses[name].R, p.R, atol=1e-9)
        np.testing.assert_allclose(units.gt_poses[name].t, p.t, atol=1e-9)
        assert units.image_paths[name].is_file()
    # COLMAP's principal point (16, 12) is (15.5, 11.5) with the pixel centre at 0
    np.testing.assert_allclose(units.intrinsics["DSC_0001.JPG"],
                               [[30.5, 0, 15.5], [0, 31.5, 11.5], [0, 0, 1]])
    cloud = units.gt_cloud.load()
    np.testing.assert_allclose(cloud, [[10, 0, 0], [11, 0, 0], [0, 1, 5]])
    assert units.tri_thresholds == [0.01, 0.02, 0.05] and not units.tri_relative


def test_eth3d_reader_errors(tmp_path):
    make_eth3d_scene(tmp_path / "eth3d" / "courtyard")
    with pytest.raises(DatasetError, match="no such folder"):
        load_units(eth3d_cfg(tmp_path / "nothing"))
    with pytest.raises(DatasetError, match="'kicker' is not a"):
        load_units(eth3d_cfg(tmp_path / "eth3d", scenes=["kicker"]))
    (tmp_path / "eth3d" / "courtyard" / "images" / "dslr_images_undistorted" / "DSC_0002.JPG").unlink()
    with pytest.raises(DatasetError, match="DSC_0002.JPG has no file"):
        load_units(eth3d_cfg(tmp_path / "eth3d"))


# ---- IMC --------------------------------------------------------------------------------------------
def make_imc_scene(root: Path, n=7, seed=0):
    rng = np.random.default_rng(seed)
    base = root / "set_100"
    (base / "calibration").mkdir(parents=True)
    poses = {}
    for k in range(n):
        stem = f"img{k:02d}"
        write_image(base / "images" / f"{stem}.jpg", k)
        p = random_pose(rng)
        with h5py.File(base / "calibration" / f"calibration_{stem}.h5", "w") as f:
            f["K"] = np.array([[40.0, 0, 16.0], [0, 40.0, 12.0], [0, 0, 1]])
            f["R"] = p.R
            f["T"] = p.t.reshape(3, 1)  # IMC stores T as a column in some releases
        poses[f"{stem}.jpg"] = p
    sub = base / "sub_set"
    sub.mkdir()
    (sub / "5bag_000.txt").write_text("\n".join(f"img{k:02d}.jpg" for k in range(5)) + "\n")
    (sub / "5bag_001.txt").write_text("\n".join(f"images/img{k:02d}.jpg" for k in range(2, 7)) + "\n")
    (sub / "5bag_002.txt").write_text("\n".join(f"img{k:02d}.jpg" for k in (0, 2, 4, 5, 6)) + "\n")
    (sub / "3bag_000.txt").write_text("img00.jpg\nimg01.jpg\nimg02.jpg\n")
    return poses


def imc_cfg(root, **bags):
    return OmegaConf.create({"name": "imc", "type": "imc", "root": str(root), "scenes": None,
                             "subset_dir": "set_100",
                             "bags": {"lists": "sub_set", "sizes": [5, 10, 25], "per_size": 2, "seed": 0, **bags}})


def test_imc_reader_and_bag_lists(tmp_path):
    poses = make_imc_scene(tmp_path / "imc" / "brandenburg_gate")
    units = load_units(imc_cfg(tmp_path / "imc"))
    # sizes filter out the 3-bag, per_size keeps the first two 5-bags
    assert [u.id for u in units] == ["brandenburg_gate/5bag_000", "brandenburg_gate/5bag_001"]
    assert units[1].names == [f"img{k:02d}.jpg" for k in range(2, 7)]  # "images/" prefixes stripped
    for u in units:
        for n in u.names:
            np.testing.assert_allclose(u.gt_poses[n].R, poses[n].R)
            np.testing.assert_allclose(u.gt_poses[n].t, poses[n].t)
            np.testing.assert_allclose(u.intrinsics[n][:2, 2], [15.5, 11.5])  # COLMAP -> centre-at-0
    every = load_units(imc_cfg(tmp_path / "imc", sizes=[3, 5], per_size=None))
    assert len(every) == 4


def test_imc_reader_errors(tmp_path):
    make_imc_scene(tmp_path / "imc" / "gate")
    cal = tmp_path / "imc" / "gate" / "set_100" / "calibration"
    with h5py.File(cal / "calibration_img03.h5", "w") as f:
        f["K"] = np.eye(3)
        f["R"] = np.eye(3)
    with pytest.raises(DatasetError, match=r"calibration_img03.h5: no dataset 'T'"):
        load_units(imc_cfg(tmp_path / "imc"))
    (cal / "calibration_img03.h5").unlink()
    with pytest.raises(DatasetError, match=r"calibration_img03.h5: missing calibration"):
        load_units(imc_cfg(tmp_path / "imc"))


# ---- scene folders and bags -------------------------------------------------------------------------
def make_scene_folder(root: Path, n=6, seed=0):
    rng = np.random.default_rng(seed)
    names = [f"{k:03d}.png" for k in range(n)]
    for k, name in enumerate(names):
        write_image(root / "images" / name, k)
    write_scene_gt(root, names, [np.array([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]])] * n,
                   [random_pose(rng) for _ in names])
    return names


def folder_cfg(root, **kw):
    base = {"name": "scene_folder", "type": "scene_folder", "root": str(root), "scenes": None,
            "bags": {"lists": None, "sizes": [], "per_size": 3, "seed": 0},
            "triangulation": {"gt_ply": None, "thresholds": [], "relative": False, "max_gt_points": None}}
    return OmegaConf.merge(base, kw)


def test_scene_folders_bags_and_materialize(tmp_path):
    names = make_scene_folder(tmp_path / "data" / "a")
    make_scene_folder(tmp_path / "data" / "b", n=4)
    (tmp_path / "data" / "not_a_scene").mkdir()
    units = read_scene_folders(folder_cfg(tmp_path / "data"))
    assert [u.id for u in units] == ["a", "b"] and units[0].names == names
    sampled = read_scene_folders(folder_cfg(tmp_path / "data", scenes=["a"], bags={"sizes": [3, 6, 9]}))
    assert [u.id for u in sampled] == ["a/3bag_000", "a/3bag_001", "a/3bag_002", "a/6bag_000"]
    assert len({tuple(u.names) for u in sampled}) == 4
    again = read_scene_folders(folder_cfg(tmp_path / "data", scenes=["a"], bags={"sizes": [3, 6, 9]}))
    assert [u.names for u in again] == [u.names for u in sampled]  # seeded
    other = sample_bags(names, [3], 3, seed=1, scene="a")
    assert [v for v in other.values()] != [u.names for u in sampled[:3]]

    (tmp_path / "data" / "a" / "bags.txt").write_text("# one bag per line\n000.png 001 002.png\n\n003 004.png\n")
    listed = read_scene_folders(folder_cfg(tmp_path / "data", scenes=["a"], bags={"lists": "bags.txt"}))
    assert [(u.bag, u.names) for u in listed] == [("bags_line2", ["000.png", "001.png", "002.png"]),
                                                  ("bags_line4", ["003.png", "004.png"])]
    folder = materialize(listed[0], tmp_path / "mat" / "bag")
    assert sorted(p.name for p in (folder / "images").iterdir()) == ["000.png", "001.png", "002.png"]
    np.testing.assert_allclose(np.loadtxt(folder / "poses" / "001.txt"), listed[0].gt_poses["001.png"].matrix())
    assert materialize(listed[0], folder) == folder


@pytest.mark.parametrize("content,message", [
    ("000.png 001.png\n000.png nope.png\n", r"bags.txt:2: image 'nope.png' is not in the scene"),
    ("000.png 000.png\n", r"bags.txt:1: image '000.png' is listed twice"),
    ("000.png\n", r"bags.txt:1: a bag needs at least 2 images"),
    ("# nothing\n", r"bags.txt has no bags"),
])
def test_bad_bag_lists(tmp_path, content, message):
    names = make_scene_folder(tmp_path / "s")
    (tmp_path / "s" / "bags.txt").write_text(content)
    with pytest.raises(DatasetError, match=message):
        read_bag_lists(tmp_path / "s" / "bags.txt", names)


def test_scene_folder_errors(tmp_path):
    with pytest.raises(DatasetError, match="dataset.root is not set"):
        load_units(folder_cfg("???"))
    with pytest.raises(DatasetError, match="no such folder"):
        load_units(folder_cfg(tmp_path / "missing"))
    make_scene_folder(tmp_path / "s")
    with pytest.raises(DatasetError, match=r"bag list .*nope.txt does not exist"):
        load_units(folder_cfg(tmp_path / "s", bags={"lists": "nope.txt"}))
    with pytest.raises(DatasetError, match="dataset.type='colmap' is not one of"):
        load_units(folder_cfg(tmp_path / "s", type="colmap"))
    (tmp_path / "s" / "poses" / "002.txt").unlink()
    with pytest.raises(DatasetError, match="002"):
        load_units(folder_cfg(tmp_path / "s"))
