"""Coarse SfM end to end on synthetic scenes, against ground truth."""

import json
import logging
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import helpers
from dfsfm.data.scene import read_scene
from dfsfm.data.synthetic import SyntheticConfig, generate
from dfsfm.geometry.pose_errors import pairwise_pose_errors
from dfsfm.sfm import colmap
from dfsfm.data.colmap_model import read_model
from dfsfm.sfm.coarse_settings import pixel_threshold
from dfsfm.sfm.pipeline import SfMError, run_sfm
from dfsfm.sfm.console import print_summary

ROOT = Path(__file__).resolve().parents[1]


def sfm_config(**overrides):
    overrides.setdefault("refine.iterations", 0)  # the coarse stage (refinement: test_refinement.py)
    return helpers.sfm_config(**overrides)


@pytest.fixture(scope="module")
def textured_scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("scenes") / "textured8"
    return generate(SyntheticConfig(out=str(out), seed=0, num_views=8, width=640, height=480,
                                    orbit_arc_deg=100.0, megadepth=False, ply=False), progress=False)


@pytest.fixture(scope="module")
def coarse_run(textured_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "coarse"
    cfg = sfm_config(images=str(textured_scene), output=str(out))
    return run_sfm(cfg, progress=False), out


def test_registers_every_image_within_2_degrees(coarse_run, textured_scene):
    summary, out = coarse_run
    assert summary["coarse"]["registered_images"] == 8
    model = read_model(out / "coarse")
    scene = read_scene(textured_scene)
    gt = {v.name: v.cam_from_world for v in scene.views}
    est = {im.name: im.cam_from_world for im in model.images.values() if im.cam_from_world is not None}
    err = pairwise_pose_errors(gt, est)
    assert np.all(np.isfinite(err["R"]))
    assert err["R"].max() < 2.0, err["R"]
    assert (out / "coarse.ply").is_file()
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["coarse"]["points"] > 100
    # every image registered in the first: the second is mapping.min_attempts' (a depth-reversed model's guard)
    assert on_disk["mapping_attempts"] == 2
    for stage in ("matching", "quantization", "mapping"):
        assert on_disk["stages"][stage]["seconds"] >= 0 and on_disk["stages"][stage]["peak_memory_mb"] > 0
    assert on_disk["ground_truth"]["max_rotation_error_deg"] < 2.0
    # its verified pairs graded by the scene's poses: the strong ones are right
    pairs = on_disk["ground_truth_verified_pairs"]
    assert pairs["right"] >= 7 and pairs["wrong_inlier_share"] < 0.1


def test_thresholds_follow_the_quantization(coarse_run, textured_scene, tmp_path):
    assert pixel_threshold("auto", 8, "x") == 4.0 and pixel_threshold("auto", 4, "x") == 2.0
    assert pixel_threshold("auto", 0, "x") == 4.0 and pixel_threshold(3, 8, "x") == 3.0
    summary, _ = coarse_run
    assert summary["thresholds_px"] == {"quantization_r": 8, "verification": 4.0, "mapping": 4.0}
    cfg = sfm_config(images=str(textured_scene), output=str(tmp_path / "r4"), **{"quantization.r": 4,
                                                                                 "mapping.max_error": 3})
    summary = run_sfm(cfg, progress=False)
    assert summary["thresholds_px"] == {"quantization_r": 4, "verification": 2.0, "mapping": 3.0}
    assert summary["coarse"]["registered_images"] == 8


def test_distortion_decisions_from_the_matches_and_the_coarse_tracks(coarse_run, textured_scene, tmp_path,
                                                                   capsys):
    """The textured scene's matches and tracks cover the frame: `auto` refines k in mapping and
    would in refinement; with a bar above its spread, mapping holds k at 0 and still registers all."""
    summary, out = coarse_run
    d = summary["cameras"]["distortion"]
    assert d["mode"] == "auto"
    for stage in ("mapping", "refinement"):
        assert d[stage]["refined"] is True and 0.2 <= d[stage]["outer_fraction"] < 0.41, d
    assert any(abs(c.params[3]) > 0 for c in read_model(out / "coarse").cameras.values())
    # the verified matches' keypoints: every observation of the model is one of them
    verified = colmap.verified_observations(out / "database.db")
    assert d["mapping"]["outer_fraction"] == pytest.approx(colmap.outer_fraction(verified), abs=1e-4)
    pool = {tuple(np.round(xy, 3)) for xy_all, _, _ in verified for xy in xy_all}
    tracks = [tuple(np.round(xy, 3)) for xy_all, _, _ in colmap.model_observations(
        colmap.read_reconstruction(out / "coarse")) for xy in xy_all]
    assert len(tracks) > 100 and all(t in pool for t in tracks)

    held = run_sfm(sfm_config(images=str(textured_scene), output=str(tmp_path / "held"),
                              match_cache=str(out / "cache"), **{"camera.distortion_min_outer_mapping": 0.45}),
                   progress=False)
    assert held["cameras"]["distortion"]["mapping"] == {"refined": False,
                                                        "outer_fraction": d["mapping"]["outer_fraction"]}
    assert held["coarse"]["registered_images"] == 8
    assert all(c.params[3] == 0 for c in read_model(tmp_path / "held" / "coarse").cameras.values())
    print_summary(held)  # no refinement ran: the console names the mapping's choice only
    assert f"radial distortion (auto): held in mapping ({100 * d['mapping']['outer_fraction']:.0f} % of matches outer))" \
        in capsys.readouterr().out


def test_rerun_reuses_match_cache(coarse_run, textured_scene, caplog):
    summary, out = coarse_run
    cfg = sfm_config(images=str(textured_scene), output=str(out))
    with caplog.at_level(logging.INFO, logger="dfsfm"):
        again = run_sfm(cfg, progress=False)
    assert "28 of 28 pairs already matched" in caplog.text
    assert again["stages"]["matching"]["seconds"] < summary["stages"]["matching"]["seconds"]
    assert again["matches"] == summary["matches"]


def test_cache_is_keyed_by_image_content(textured_scene, tmp_path, caplog):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for k in range(4):
        (folder / f"{k:03d}.png").write_bytes((textured_scene / "images" / f"{k:03d}.png").read_bytes())
    cfg = sfm_config(images=str(folder), output=str(tmp_path / "o"))
    run_sfm(cfg, progress=False)
    # same name, other picture: its three pairs are matched again, the other three are reused
    (folder / "003.png").write_bytes((textured_scene / "images" / "005.png").read_bytes())
    with caplog.at_level(logging.INFO, logger="dfsfm"):
        run_sfm(cfg, progress=False)
    assert "3 of 6 pairs already matched" in caplog.text


def test_quantization_merges_keypoints(coarse_run, textured_scene, tmp_path):
    """r=0 keeps raw sub-pixel keypoints: more, shorter tracks' worth of keypoints per image."""
    summary, _ = coarse_run
    cfg = sfm_config(images=str(textured_scene), output=str(tmp_path / "raw"), **{"quantization.r": 0})
    raw = run_sfm(cfg, progress=False)
    assert raw["matches"]["mean_keypoints_per_image"] > summary["matches"]["mean_keypoints_per_image"]


def test_known_intrinsics_keeps_focal(textured_scene, tmp_path):
    cfg = sfm_config(images=str(textured_scene), output=str(tmp_path / "known"),
                     **{"camera.known_intrinsics": "true"})
    summary = run_sfm(cfg, progress=False)
    assert summary["coarse"]["registered_images"] == 8
    K = read_scene(textured_scene).views[0].K
    model = read_model(tmp_path / "known" / "coarse")
    for cam in model.cameras.values():
        np.testing.assert_allclose(cam.focal, [K[0, 0], K[1, 1]])
    assert summary["ground_truth"]["median_focal_error_pct"] < 1e-6


def test_corrupt_images_are_skipped_and_too_few_is_an_error(textured_scene, tmp_path, caplog):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for name in ("000.png", "001.png", "002.png"):
        (folder / name).write_bytes((textured_scene / "images" / name).read_bytes())
    (folder / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    with caplog.at_level(logging.WARNING, logger="dfsfm"):
        summary = run_sfm(sfm_config(images=str(folder), output=str(tmp_path / "o1")), progress=False)
    assert "broken.jpg" in caplog.text
    assert summary["images"]["total"] == 3
    for name in ("001.png", "002.png"):
        (folder / name).unlink()
    with pytest.raises(SfMError, match="1 readable image"):
        run_sfm(sfm_config(images=str(folder), output=str(tmp_path / "o2")), progress=False)


def test_unrelated_images_explain_the_failure(tmp_path):
    folder = tmp_path / "noise"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(2):
        cv2.imwrite(str(folder / f"{k}.png"), (rng.random((240, 320, 3)) * 255).astype(np.uint8))
    with pytest.raises(SfMError, match="no model could be built from 2 images"):
        run_sfm(sfm_config(images=str(folder), output=str(tmp_path / "o")), progress=False)
    assert "error" in json.loads((tmp_path / "o" / "summary.json").read_text())


@pytest.mark.parametrize("override,message", [
    ({"quantization.r": -1}, "quantization.r=-1"),
    ({"camera.mode": "shared"}, "camera.mode='shared'"),
    ({"mapping.mapper": "magic"}, "mapping.mapper='magic'"),
    ({"images": "/nonexistent/folder"}, "no such folder"),
    ({"verification.ransac_max_error": -2}, "verification.ransac_max_error=-2"),
    ({"mapping.max_error": "loose"}, "mapping.max_error='loose'"),
    ({"verification.min_inlier_ratio": 1.5}, "verification.min_inlier_ratio=1.5"),
    ({"orientation.mode": "sideways"}, "orientation.mode='sideways'"),
    ({"mapping.attempts": 0}, "mapping.attempts=0"),
    ({"camera.distortion": "maybe"}, "camera.distortion='maybe'"),
    ({"camera.distortion_min_outer": 2}, "camera.distortion_min_outer=2"),
    ({"camera.distortion_min_outer_mapping": -0.1}, "camera.distortion_min_outer_mapping=-0.1"),
    ({"verification.keep_top_k": 0}, "verification.keep_top_k=0"),
    ({"verification.max_num_trials": 0}, "verification.max_num_trials=0"),
    ({"verification.shared_focal": "no"}, "verification.shared_focal='no'"),
])
def test_bad_config_values(tmp_path, textured_scene, override, message):
    override = {"images": str(textured_scene), **override}
    with pytest.raises(SfMError, match=message.replace(".", r"\.").replace("(", r"\(")):
        run_sfm(sfm_config(output=str(tmp_path / "o"), **override), progress=False)


def test_cli_reports_errors_with_exit_code(tmp_path):
    res = subprocess.run([sys.executable, str(ROOT / "sfm.py"), f"images={tmp_path}/missing",
                          f"output={tmp_path}/o"], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 1
    assert "no such folder" in res.stderr + res.stdout
    res = subprocess.run([sys.executable, str(ROOT / "sfm.py"), "quantisation.r=4", f"output={tmp_path}/o"],
                         capture_output=True, text=True, cwd=ROOT)
    assert res.returncode != 0 and "quantisation" in res.stderr


def test_filters_run_in_the_pipeline(textured_scene, tmp_path, caplog):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for k in range(4):
        (folder / f"{k:03d}.png").write_bytes((textured_scene / "images" / f"{k:03d}.png").read_bytes())
    cfg = sfm_config(images=str(folder), output=str(tmp_path / "o"),
                     **{"filters.mutual": "true", "filters.background.enabled": "true", "filters.min_score": 0.3})
    summary = run_sfm(cfg, progress=False)
    removed = summary["matches"]["removed_by_filter"]
    assert set(removed) == {"min_score", "background", "mutual"} and removed["mutual"] > 0
    assert summary["coarse"]["registered_images"] == 4
    with caplog.at_level(logging.INFO, logger="dfsfm"):
        run_sfm(cfg, progress=False)
    assert "12 of 12 pairs already matched" in caplog.text  # forward and reverse matchings cached


def test_an_upside_down_image_is_turned_and_registers(textured_scene, tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for k in range(5):
        img = cv2.imread(str(textured_scene / "images" / f"{k:03d}.png"))
        cv2.imwrite(str(folder / f"{k:03d}.png"), img[::-1, ::-1] if k == 2 else img)
    summary = run_sfm(sfm_config(images=str(folder), output=str(tmp_path / "o")), progress=False)
    assert summary["orientation"]["turned_deg"] == {"002.png": 180}
    assert summary["coarse"]["registered_images"] == 5


def test_global_mapper_and_its_console_report(textured_scene, tmp_path, capsys):
    """GLOMAP, here with the radial distortion held at 0 (`camera.distortion=fixed`)."""
    summary = run_sfm(sfm_config(images=str(textured_scene), output=str(tmp_path / "g"),
                                 **{"mapping.mapper": "global", "camera.distortion": "fixed"}), progress=False)
    assert summary["coarse"]["registered_images"] == 8
    assert summary["cameras"]["distortion"]["mapping"]["refined"] is False
    cameras = read_model(tmp_path / "g" / "coarse").cameras.values()
    assert all(c.params[3] == 0 for c in cameras) and all(c.params[0] != 768.0 for c in cameras)  # focal refined
    # (2.1 deg on the generator's version-4 scene, whose background no longer repeats mirrored)
    assert summary["ground_truth"]["max_rotation_error_deg"] < 3.0
    assert summary["thresholds_px"] == {"quantization_r": 8, "verification": 4.0, "mapping": None}
    print_summary(summary)
    out = capsys.readouterr().out
    assert "thresholds=4/- px" in out  # GLOMAP's own mapping thresholds
    pairs = summary["ground_truth_verified_pairs"]  # the scene's poses grade the verified pairs
    assert f"GT, pairs   {pairs['wrong']} of {pairs['right'] + pairs['wrong']} verified pairs wrong" in out


def test_sift_baseline_in_the_same_pipeline(textured_scene, tmp_path):
    summary = run_sfm(sfm_config(images=str(textured_scene), output=str(tmp_path / "sift"), matcher="sift"),
                      progress=False)
    assert summary["matcher"] == "sift"
    assert summary["coarse"]["registered_images"] == 8
    assert summary["ground_truth"]["max_rotation_error_deg"] < 2.0


def test_sift_matches_the_pairs_a_selection_gives_dfsfm(textured_scene, tmp_path):
    """With retrieval pairs COLMAP's SIFT matches the same pairs as dfsfm (the perf harness compares
    them so), not all of them; an image name the pairs file cannot carry is a clear error."""
    import pycolmap
    from hydra.utils import instantiate

    from dfsfm.sfm.pairs import folder_loader

    cfg = sfm_config(images=str(textured_scene), output=str(tmp_path / "sift"), matcher="sift",
                     pairs="retrieval", **{"pairs.top_k": 2})
    summary = run_sfm(cfg, progress=False)
    names = sorted(p.name for p in (textured_scene / "images").iterdir())
    want = {tuple(sorted(p)) for p in instantiate(cfg.pairs)(names, folder_loader(textured_scene / "images"))}
    assert 8 <= len(want) < 28 and summary["pairs"] == len(want)
    with pycolmap.Database.open(str(tmp_path / "sift" / "database.db")) as db:
        ids = {im.image_id: im.name for im in db.read_all_images()}
        matched = {tuple(sorted((ids[a], ids[b]))) for a in ids for b in ids if a < b and db.exists_matches(a, b)}
    assert matched <= want and len(matched) >= len(want) - 2
    with pytest.raises(ValueError, match="whitespace"):
        colmap.sift_database(tmp_path / "x.db", textured_scene / "images", ["a b.png"], True, None, 640, None, 1,
                             pairs=[("a b.png", "c.png")])


def test_a_wrong_model_disagrees_with_the_verified_pairs(coarse_run, capsys):
    """The coarse model explains its verified pairs (and the run says so, with no warning);
    the same model with three of its eight cameras pitched by 10 degrees (wrong poses, as a model
    built on a symmetric object's wrong pairs would have) explains few of them and is flagged."""
    import pycolmap

    from dfsfm.sfm.evidence import CheckSettings, model_evidence, verified_pair_agreement

    summary, out = coarse_run
    assert summary["evidence"]["verified_pairs"]["explained_share"] >= 0.9
    assert summary["warnings"] == [] and next(iter(summary["evidence"]["focal"].values()))["rel_sigma"] < 0.01
    print_summary(summary)
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("checks"))
    assert "verified pairs explained" in line and "% of inliers)" in line and line.endswith("ok")
    rec = colmap.read_reconstruction(out / "coarse")
    right = verified_pair_agreement(rec, out / "database.db")
    assert right["pairs"] == summary["evidence"]["verified_pairs"]["pairs"] > 8
    turn = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([np.sin(np.radians(5)), 0.0, 0.0, np.cos(np.radians(5))])),
                            np.zeros(3))
    for iid in sorted(rec.reg_image_ids())[::3]:
        frame = rec.frames[rec.images[iid].frame_id]
        frame.rig_from_world = turn * frame.rig_from_world
    wrong = verified_pair_agreement(rec, out / "database.db")
    assert wrong["explained_share"] < 0.5 <= right["explained_share"], (wrong, right)
    evidence, warnings = model_evidence(rec, out / "database.db", CheckSettings(), intrinsics_known=True)
    assert len(warnings) == 1 and "explains only" in warnings[0] and "checks.min_explained_pairs" in warnings[0]
    assert evidence["verified_pairs"]["least_explained"][0]["explained"] < 0.5


def test_a_model_wrong_in_one_camera_leaves_strong_pairs_unexplained(coarse_run):
    """One camera of the coarse model pitched by 10 degrees: the model still explains most of its
    verified pairs (at least checks.min_explained_pairs), but not the inlier matches of that
    camera's pairs, and checks.min_explained_inliers flags it; the right model is not flagged."""
    import pycolmap

    from dfsfm.sfm.evidence import CheckSettings, model_evidence, verified_pair_agreement
    from dfsfm.sfm.pipeline import _replaces

    summary, out = coarse_run
    assert summary["evidence"]["verified_pairs"]["explained_inlier_share"] >= 0.99
    turn = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([np.sin(np.radians(5)), 0.0, 0.0, np.cos(np.radians(5))])),
                            np.zeros(3))
    settings = CheckSettings()
    flagged = []
    for iid in sorted(colmap.read_reconstruction(out / "coarse").reg_image_ids()):
        rec = colmap.read_reconstruction(out / "coarse")
        frame = rec.frames[rec.images[iid].frame_id]
        frame.rig_from_world = turn * frame.rig_from_world
        found = verified_pair_agreement(rec, out / "database.db")
        assert found["explained_inlier_share"] < 1
        if found["explained_share"] >= settings.min_explained_pairs > 0 and \
                found["explained_inlier_share"] < settings.min_explained_inliers:
            flagged.append(rec)
    assert flagged, "no single wrong camera leaves most pairs explained but not their inliers"
    _, warnings = model_evidence(flagged[0], out / "database.db", settings, intrinsics_known=True)
    assert len(warnings) == 1 and "checks.min_explained_inliers=0.95" in warnings[0]
    assert "checks.min_explained_pairs" not in warnings[0] and "of their inlier matches" in warnings[0]
    # a fallback's model (mapping.fallback, mapping.fallback_matcher) is kept by its pairs: the
    # final check flags it; the shares go into the fallback's record
    shares, kept = _replaces(flagged[0], out / "database.db", settings, before=(0, 0))
    assert kept and shares["explained_inlier_share"] < settings.min_explained_inliers


def test_a_model_that_does_not_explain_an_image_s_strongest_pair_is_flagged(coarse_run):
    """checks.strongest_pairs: every registered image's strongest verified pair (most inliers) is
    the one most likely right. One camera pitched by 10 degrees leaves its own strongest pair
    unexplained, whatever share of the pairs and inliers the model still explains; the right model
    explains every image's strongest pair. `checks.strongest_pairs=false` turns the check off."""
    import pycolmap

    from dfsfm.sfm.evidence import CheckSettings, model_evidence, verified_pair_agreement

    summary, out = coarse_run
    assert summary["evidence"]["verified_pairs"]["strongest_unexplained"] == []
    right = colmap.read_reconstruction(out / "coarse")
    assert verified_pair_agreement(right, out / "database.db")["strongest_unexplained"] == []
    turn = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([np.sin(np.radians(5)), 0.0, 0.0, np.cos(np.radians(5))])),
                            np.zeros(3))
    shares_only = CheckSettings(min_explained_pairs=0.0, min_explained_inliers=0.0)
    for iid in sorted(right.reg_image_ids())[:3]:
        rec = colmap.read_reconstruction(out / "coarse")
        frame = rec.frames[rec.images[iid].frame_id]
        frame.rig_from_world = turn * frame.rig_from_world
        name = rec.images[iid].name
        found = verified_pair_agreement(rec, out / "database.db")
        broken = {b["image"]: b for b in found["strongest_unexplained"]}
        assert name in broken and name in broken[name]["pair"] and broken[name]["explained"] < 0.5
        registered = {rec.images[i].name for i in rec.reg_image_ids()}
        counts = [(a, b, n) for a, b, n in colmap.verified_pair_counts(out / "database.db")
                  if n and a in registered and b in registered]
        assert all(b["inliers"] == max(n for x, y, n in counts if b["image"] in (x, y)) for b in broken.values())
        evidence, warnings = model_evidence(rec, out / "database.db", shares_only, intrinsics_known=True)
        assert len(warnings) == 1 and "checks.strongest_pairs" in warnings[0] and f"{name} (with " in warnings[0]
        assert "checks.min_explained_pairs" not in warnings[0] and "checks.min_explained_inliers" not in warnings[0]
        off = CheckSettings(min_explained_pairs=0.0, min_explained_inliers=0.0, strongest_pairs=False)
        assert model_evidence(rec, out / "database.db", off, intrinsics_known=True)[1] == []


def test_a_second_matcher_where_xfeat_leaves_views_out(tmp_path):
    """Four textured views 40 degrees apart (the hard-scene benchmark's few_views): XFeat*'s matches
    register two of them; the coarse stage again with mapping.fallback_matcher (ALIKED + LightGlue)
    registers all four, right, and its database is the run's. A refinement iteration that leaves the
    thin model explaining fewer verified pairs is undone (refine.max_explained_drop)."""
    scene = generate(SyntheticConfig(out=str(tmp_path / "scene"), seed=0, num_views=4, width=640, height=480,
                                     orbit_arc_deg=120.0, megadepth=False, ply=False), progress=False)
    summary = run_sfm(sfm_config(images=str(scene), output=str(tmp_path / "o"), **{"refine.iterations": 1}),
                      progress=False)
    fallback = summary["matcher_fallback"]
    assert fallback["matcher"] == "aliked_lightglue" and fallback["kept"], fallback
    assert fallback["registered_before"] < 4 and fallback["replaced"]["matcher"] == "xfeat_star"
    assert summary["matcher"] == "aliked_lightglue" and summary["coarse"]["registered_images"] == 4
    assert "fallback_matching" in summary["stages"] and not (tmp_path / "o" / "fallback_coarse").exists()
    gt = summary["ground_truth"]
    assert gt["median_rotation_error_deg"] < 3.0, gt
    with colmap.pycolmap.Database.open(str(tmp_path / "o" / "database.db")) as db:  # the kept matcher's
        assert db.num_keypoints() == summary["matches"]["mean_keypoints_per_image"] * 4
    entry = summary["refinement"][-1]
    assert entry["explained_pairs"]["before"] >= entry["explained_pairs"]["explained"]
    if "undone" in entry:  # the model is the coarse stage's
        assert entry["kept"] == -1 and summary["ground_truth"] == summary["ground_truth_coarse"]
        coarse, refined = (read_model(tmp_path / "o" / d) for d in ("coarse", "refined"))
        assert len(refined.points3D) == len(coarse.points3D)


def test_finer_matches_where_xfeat_leaves_views_out(tmp_path):
    """mapping.retry_scales: the few-views scene's XFeat* model leaves views out, so the coarse stage
    runs again with XFeat* at twice the image size; its model is kept by the rule (at least as many
    images, and more of them or a larger share of the inliers explained), and then it is the run's,
    database included."""
    scene = generate(SyntheticConfig(out=str(tmp_path / "scene"), seed=0, num_views=4, width=640, height=480,
                                     orbit_arc_deg=120.0, megadepth=False, ply=False), progress=False)
    summary = run_sfm(sfm_config(images=str(scene), output=str(tmp_path / "o"), **{
        "refine.iterations": 0, "mapping.fallback_matcher": "null", "mapping.retry_scales": "[1.0,2.0]"}),
        progress=False)
    retry = summary["scales_retry"]
    assert retry["scales"] == [1.0, 2.0] and retry["registered_before"] < 4, retry
    assert "retry_matching" in summary["stages"] and not (tmp_path / "o" / "retry_coarse").exists()
    share, before = retry["explained_inlier_share"], retry["explained_inlier_share_before"]
    first = (retry["supported_before"], retry["registered_before"])  # images on enough points, then all
    then = (retry["supported"], retry["registered"])
    rule = then >= first and share is not None and (before is None or share > before or then > first)
    assert retry["kept"] == rule
    if retry["kept"]:
        assert summary["coarse"]["registered_images"] == retry["registered"]
        assert retry["replaced"]["matcher"] == "xfeat_star" and summary["matcher"] == "xfeat_star"
        with colmap.pycolmap.Database.open(str(tmp_path / "o" / "database.db")) as db:  # the retry's
            assert db.num_keypoints() == summary["matches"]["mean_keypoints_per_image"] * 4
    else:
        assert summary["coarse"]["registered_images"] == retry["registered_before"]


def test_a_retry_that_crashes_leaves_the_first_model(tmp_path, monkeypatch):
    """The retry's coarse stage runs in a child process: killed there (as pycolmap's solvers abort
    on some matches of a texture-less ring), the run goes on with the first model and says why."""
    from dfsfm.sfm.stages import KILL_AT_ENV

    scene = generate(SyntheticConfig(out=str(tmp_path / "scene"), seed=0, num_views=4, width=640, height=480,
                                     orbit_arc_deg=120.0, megadepth=False, ply=False), progress=False)
    monkeypatch.setenv(KILL_AT_ENV, "coarse_child")
    summary = run_sfm(sfm_config(images=str(scene), output=str(tmp_path / "o"), **{
        "refine.iterations": 0, "mapping.fallback_matcher": "null", "mapping.retry_scales": "[1.0,2.0]"}),
        progress=False)
    retry = summary["scales_retry"]
    assert not retry["kept"] and "exit code -9 and no result" in retry["error"], retry
    assert summary["coarse"]["registered_images"] == retry["registered_before"] < 4
    assert summary["matches"]["quantization_r"] == 8 and not (tmp_path / "o" / "retry_coarse").exists()


def test_no_retry_where_the_model_is_whole_and_explained(coarse_run, textured_scene):
    """mapping.retry_scales leaves alone a model that registers every image and explains its
    verified pairs (the development scenes' case), and a run already matching at those scales."""
    from dfsfm.sfm.pipeline import _wants_scales_retry, validate_config

    summary, out = coarse_run
    cfg = sfm_config(images=str(textured_scene), **{"mapping.retry_scales": "[1.0,2.0]"})
    rec = colmap.read_reconstruction(out / "coarse")
    assert _wants_scales_retry(cfg, validate_config(cfg), [rec], out / "database.db", 8) is None
    strict = sfm_config(images=str(textured_scene), **{"mapping.retry_scales": "[1.0,2.0]",
                                                       "checks.min_explained_inliers": 1.0})
    found = _wants_scales_retry(strict, validate_config(strict), [rec], out / "database.db", 9)  # one left out
    assert found is not None and found["explained_inlier_share"] >= 0.99
    same = sfm_config(images=str(textured_scene), **{"mapping.retry_scales": "[1.0,2.0]",
                                                     "matcher.scales": "[1.0,2.0]"})
    assert _wants_scales_retry(same, validate_config(same), [rec], out / "database.db", 9) is None


def test_no_model_with_either_matcher_says_what_both_did(tmp_path):
    """Unrelated images: neither XFeat* nor the fallback matcher builds a model; the error and
    summary.json say what each did."""
    folder = tmp_path / "noise"
    folder.mkdir()
    rng = np.random.default_rng(1)
    for k in range(3):
        cv2.imwrite(str(folder / f"{k}.png"), (rng.random((240, 320, 3)) * 255).astype(np.uint8))
    with pytest.raises(SfMError, match="no model could be built from 3 images.*mapping.fallback_matcher="
                                       "aliked_lightglue built no model either"):
        run_sfm(sfm_config(images=str(folder), output=str(tmp_path / "o")), progress=False)
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert "error" in summary and summary["matcher_fallback"]["matcher"] == "aliked_lightglue"
    assert not summary["matcher_fallback"]["kept"] and "no model" in summary["matcher_fallback"]["error"]
    assert not (tmp_path / "o" / "fallback_coarse").exists()
