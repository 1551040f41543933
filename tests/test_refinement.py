"""Iterative refinement: segmentation, reference views, topology adjustment, the loop on a seeded
synthetic scene against ground truth, and the three modes."""

import numpy as np
import pytest
import torch
from helpers import sfm_config

from dfsfm.data.synthetic import SyntheticConfig, generate
from dfsfm.models.checkpoint import DEFAULT_CHECKPOINT, CheckpointError, load_refiner, save_refiner
from dfsfm.models.refiner import build_refiner
from dfsfm.sfm import colmap
from dfsfm.sfm.pipeline import SfMError, run_sfm
from dfsfm.sfm.refinement import build_segments, refine_observations, select_references, track_starts


# ---- segments and reference views ----------------------------------------------------------------
@pytest.mark.parametrize("max_views", [2, 4, 16])
def test_segments_cover_every_observation_once(max_views):
    rng = np.random.default_rng(0)
    lengths = rng.integers(2, 40, size=50)
    point_id = np.repeat(np.arange(50) * 3 + 7, lengths)
    starts = track_starts(point_id)
    assert len(starts) == 51 and starts[-1] == len(point_id)
    refs = select_references(rng.random(len(point_id)), starts, "median")
    seg = build_segments(starts, refs, max_views)
    assert seg.obs.shape[1] <= max_views and seg.num_tracks == 50
    for t in range(50):
        rows = seg.obs[seg.track == t]
        assert (rows[:, 0] == refs[t]).all()  # every segment of a track shares its reference
        queries = rows[:, 1:][rows[:, 1:] >= 0]
        expect = sorted(set(range(starts[t], starts[t + 1])) - {refs[t]})
        assert sorted(queries.tolist()) == expect  # each query exactly once
        assert len(rows) == -(-(lengths[t] - 1) // (max_views - 1))  # as few segments as possible
    with pytest.raises(ValueError, match="max_views=1"):
        build_segments(starts, refs, 1)


def test_reference_strategies():
    scale = np.array([3.0, 1.0, 2.0, 9.0, 5.0, 4.0, 0.5])
    starts = np.array([0, 3, 7])  # tracks [3, 1, 2] and [9, 5, 4, 0.5]
    assert select_references(scale, starts, "median").tolist() == [2, 5]  # 2 of (1,2,3); 4 of (0.5,4,5,9)
    assert select_references(scale, starts, "smallest").tolist() == [1, 6]
    assert select_references(scale, starts, "largest").tolist() == [0, 3]
    r = select_references(scale, starts, "random", np.random.default_rng(0))
    assert 0 <= r[0] < 3 and 3 <= r[1] < 7
    with pytest.raises(ValueError, match="refine.reference='middle'"):
        select_references(scale, starts, "middle")


def test_refiner_inference_moves_only_within_the_patch_and_handles_chunks():
    torch.manual_seed(0)
    net = build_refiner("cnn", dim=16, patch=9, search=3).eval()
    rng = np.random.default_rng(1)
    images = {f"{k}.png": (rng.random((60, 80, 3)) * 255).astype(np.uint8) for k in range(3)}
    point_id = np.repeat(np.arange(20), 3)
    image_id = np.tile(np.arange(1, 4), 20)
    loc = rng.uniform(5, 55, size=(60, 2))
    starts = track_starts(point_id)
    seg = build_segments(starts, select_references(np.ones(60), starts), 2)  # two segments per track
    names = {1: "0.png", 2: "1.png", 3: "2.png"}
    one, var = refine_observations(net, images.__getitem__, names, image_id, loc, seg, progress=False)
    chunked, _ = refine_observations(net, images.__getitem__, names, image_id, loc, seg, chunk_observations=7,
                                     batch_tracks=3, progress=False)
    np.testing.assert_allclose(one, chunked, atol=1e-4)  # chunks never split a track's candidates
    d = np.abs(one - loc)
    assert d.max() <= 4 + 1e-4  # within p // 2 of the input
    refs = seg.obs[:, 0]
    assert (var[refs] == 0).all() and (np.delete(var, refs) > 0).all()
    # features computed at half size: refined locations come back in full-size pixels
    half, _ = refine_observations(net, images.__getitem__, names, image_id, loc, seg, max_edge=40, progress=False)
    assert np.abs(half - loc).max() <= 2 * 4 + 1 + 1e-4
    # an image stored turned (1.png a quarter, 2.png upside down) and its turn given: the same refinement
    from dfsfm.sfm.orientation import rotate_image, rotate_points, unrotate_points

    stored = {"0.png": images["0.png"], "1.png": rotate_image(images["1.png"], 1),
              "2.png": rotate_image(images["2.png"], 2)}
    turns = {"1.png": 3, "2.png": 2}  # the turns that bring them back
    stored_loc = loc.copy()
    for iid, k in ((2, 1), (3, 2)):
        stored_loc[image_id == iid] = rotate_points(loc[image_id == iid], k, (80, 60))
    turned, _ = refine_observations(net, stored.__getitem__, names, image_id, stored_loc, seg, progress=False,
                                    turns=turns)
    for iid, k in ((2, 1), (3, 2)):
        turned[image_id == iid] = unrotate_points(turned[image_id == iid], k, (80, 60))
    np.testing.assert_allclose(turned, one, atol=1e-4)


def test_bfloat16_features_stay_close_to_float32():
    from dfsfm.sfm.refinement import FeatureMemo

    torch.manual_seed(0)
    net = build_refiner("cnn", dim=16, patch=9, search=1).eval()
    image = (np.random.default_rng(0).random((48, 64, 3)) * 255).astype(np.uint8)
    full, s = FeatureMemo().features(net, lambda name: image, "a.png", 0, "cpu")
    half, _ = FeatureMemo(precision="bfloat16").features(net, lambda name: image, "a.png", 0, "cpu")
    full, half = full.dense(), half.dense()
    assert half.dtype == full.dtype == torch.float32 and half.shape == full.shape and s == 1.0
    assert not torch.equal(half, full)  # computed in bfloat16...
    assert torch.nn.functional.cosine_similarity(half, full, dim=1).min() > 0.95  # ...and close
    with pytest.raises(ValueError, match="precision"):
        FeatureMemo(precision="float8")


def test_mixed_precision_rounds_only_the_disk_head():
    from kornia.feature import DISK

    from dfsfm.models.refiner import HeadConv2d
    from dfsfm.sfm.refinement import FeatureMemo

    torch.manual_seed(0)
    net = build_refiner("disk", dim=128, pretrained=False, train_backbone=False, fusion="linear", patch=9,
                        search=1).eval()
    head = net.backbone.head
    assert isinstance(head, HeadConv2d) and head.out_channels == 129  # DISK's last, full-resolution layer
    # the same parameters under the same names: DISK weights and refiner checkpoints load unchanged
    assert list(net.backbone.unet.state_dict()) == list(DISK().unet.state_dict())
    image = (np.random.default_rng(0).random((64, 80, 3)) * 255).astype(np.uint8)
    full, _ = FeatureMemo(precision="float32").features(net, lambda name: image, "a.png", 0, "cpu")
    mixed, _ = FeatureMemo(precision="mixed").features(net, lambda name: image, "a.png", 0, "cpu")
    whole, _ = FeatureMemo(precision="bfloat16").features(net, lambda name: image, "a.png", 0, "cpu")
    full, mixed, whole = full.dense(), mixed.dense(), whole.dense()
    assert not torch.equal(mixed, full) and not head.bfloat16  # rounded inside, switched off after
    rel = lambda x: ((x - full).norm(dim=1) / full.norm(dim=1)).median().item()  # noqa: E731
    assert rel(mixed) < 0.01 and rel(mixed) < rel(whole) / 2
    x = torch.rand(1, 80, 8, 8)
    head.bfloat16 = True
    try:
        y = head(x)
        assert y.dtype == torch.float32
        torch.testing.assert_close(y, torch.nn.functional.conv2d(x.bfloat16(), head.weight.bfloat16(),
                                   head.bias.bfloat16(), padding=2).float())
    finally:
        head.bfloat16 = False
    torch.testing.assert_close(head(x), torch.nn.functional.conv2d(x, head.weight, head.bias, padding=2))


def test_auto_precision_follows_the_device(monkeypatch):
    from dfsfm.sfm import refinement

    monkeypatch.setattr(refinement, "native_bfloat16", lambda device: True)
    assert refinement.resolve_precision("auto", "cpu") == "mixed"
    assert refinement.resolve_precision("auto", torch.device("cuda", 0)) == "float32"  # TF32 is fast there
    monkeypatch.setattr(refinement, "native_bfloat16", lambda device: False)
    assert refinement.resolve_precision("auto", "cpu") == "float32"  # emulated bfloat16 is slower
    assert refinement.resolve_precision("bfloat16", "cpu") == "bfloat16"
    with pytest.raises(ValueError, match="precision='half'"):
        refinement.resolve_precision("half", "cpu")


# ---- the loop on a synthetic scene ---------------------------------------------------------------
@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("refine_scene") / "textured"
    return generate(SyntheticConfig(out=str(out), seed=0, num_views=8, width=320, height=240,
                                    orbit_arc_deg=100.0, megadepth=False, ply=False), progress=False)


@pytest.fixture(scope="module")
def coarse(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("refine_runs") / "coarse"
    # 4 px thresholds (auto would be r / 2 = 2): a coarser model, the refiner's input to improve on
    summary = run_sfm(sfm_config(images=str(scene), output=str(out), **{
        "quantization.r": 4, "verification.ransac_max_error": 4, "mapping.max_error": 4,
        "refine.iterations": 0}), progress=False)
    assert summary["coarse"]["registered_images"] == 8
    return summary, out


@pytest.fixture(scope="module")
def random_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    cfg = {"backbone": "cnn", "dim": 16, "patch": 9, "search": 3}
    return save_refiner(build_refiner(**cfg).state_dict(), cfg, tmp_path_factory.mktemp("ckpt") / "random.pt")


def refine_existing(scene, coarse, out, **overrides):
    _, cdir = coarse
    return run_sfm(sfm_config(images=str(scene), output=str(out), **{
        "refine.input_model": str(cdir / "coarse"), "refine.database": str(cdir / "database.db"), **overrides}),
        progress=False)


def test_shipped_checkpoint_loads():
    assert DEFAULT_CHECKPOINT.is_file() and DEFAULT_CHECKPOINT.stat().st_size <= 20 * 2 ** 20
    net = load_refiner()
    # frozen DISK descriptors, a learned linear map and temperature, the local read-out, no search
    assert net.p == 15 and net.w == 1 and net.transformer is None and net.readout_radius == 2
    assert net.backbone.cacheable and 0 < float(net.log_temperature.exp()) < 0.1
    old = load_refiner(DEFAULT_CHECKPOINT.parent / "refiner_synthetic.pt")  # the earlier one stays loadable
    assert old.w == 7 and old.transformer is not None


def test_refinement_lowers_reprojection_and_pose_error(scene, coarse, tmp_path):
    """The shipped refiner on quantized matches (r = 4) of a scene it never saw in training."""
    summary = refine_existing(scene, coarse, tmp_path / "refined", **{"refine.iterations": 2})
    gt0, gt = summary["ground_truth_coarse"], summary["ground_truth"]
    assert summary["final_model"] == "refined" and summary["unregistered"] == []
    assert summary["refined"]["mean_reprojection_error"] < summary["coarse"]["mean_reprojection_error"]
    assert gt["median_rotation_error_deg"] < gt0["median_rotation_error_deg"]
    assert gt["auc"][5] > gt0["auc"][5]
    its = summary["refinement"]
    assert [h["iteration"] for h in its] == [0, 1]
    for h in its:
        assert h["refined_observations"] > 0 and h["seconds"] > 0 and h["peak_memory_mb"] > 0
        assert (tmp_path / "refined" / f"refined_iter{h['iteration']}" / "points3D.bin").is_file()
    assert (tmp_path / "refined" / "refined.ply").is_file()
    assert summary["mode"] == "refine_model"
    # the orientation estimate runs on the model's co-visible pairs (an upright scene: no turn)
    assert summary["orientation"] == {"mode": "auto", "turned_deg": {}}
    assert summary["stages"]["orientation"]["seconds"] > 0
    # the principal point (a centred camera) is held, with the free solution's numbers on record
    assert "principal_point" not in its[0]  # decided in the last iteration, on the best tracks
    pp = its[1]["principal_point"]
    assert pp["mode"] == "auto" and not pp["refined"] and "shift" in pp["why"] and pp["cameras"]
    # the refiner's uncertainty of every refined observation, read back
    from dfsfm.sfm.uncertainty import read_uncertainty

    assert summary["uncertainty"] == "uncertainty.h5"
    u = read_uncertainty(tmp_path / "refined" / "uncertainty.h5")
    assert sorted(u) == [0, 1]
    final = colmap.read_reconstruction(tmp_path / "refined" / "refined")
    for k, h in enumerate(its):
        e = u[k]
        assert len(e["image_id"]) == h["refined_observations"] == len(e["sigma_px"])
        assert np.isnan(e["sigma_px"][e["reference"]]).all() and (e["sigma_px"][~e["reference"]] >= 0).all()
        assert 0 < e["reference"].sum() == h["tracks"] < len(e["reference"])
        assert h["uncertainty"]["queries"] == int((~e["reference"]).sum()) and h["uncertainty"]["median_sigma_px"] > 0
    # the last iteration's locations are the final model's keypoints where it kept them
    e = u[1]
    for i in np.flatnonzero(e["in_final"])[::50]:  # bundle and topology adjustment move no keypoint
        p = final.images[int(e["image_id"][i])].points2D[int(e["point2D_idx"][i])]
        assert p.has_point3D() and np.linalg.norm(np.asarray(p.xy) - e["xy"][i]) < 1e-3
    assert 0.5 < e["in_final"].mean() <= 1


def test_covisible_pairs_of_a_model(coarse):
    from dfsfm.sfm.pipeline import covisible_pairs

    _, cdir = coarse
    rec = colmap.read_reconstruction(cdir / "coarse")
    pairs = covisible_pairs(rec, min_shared=1)
    shared = {}
    for p in rec.points3D.values():
        names = sorted({rec.images[e.image_id].name for e in p.track.elements})
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                shared[a, b] = shared.get((a, b), 0) + 1
    assert {tuple(sorted(p)) for p in pairs} == set(shared)
    assert len(covisible_pairs(rec, min_shared=10 ** 6)) == 0


def test_topology_adjustment_restores_removed_observations(coarse):
    _, cdir = coarse
    rec = colmap.read_reconstruction(cdir / "coarse")
    before = rec.compute_num_observations()
    removed = 0
    for pid, p in list(rec.points3D.items()):
        els = [(e.image_id, e.point2D_idx) for e in p.track.elements]
        if len(els) >= 4 and removed < 100:
            rec.delete_observation(*els[0])  # the point survives with the others
            removed += 1
    assert removed == 100 and rec.compute_num_observations() == before - 100
    with colmap.TopologyAdjuster(rec, cdir / "database.db") as ta:
        added = ta.complete_and_merge(4.0)
    assert added >= 90 and rec.compute_num_observations() >= before - 10


def _thinned(cdir, out, keep_every=3):
    """The coarse model with all but every `keep_every`-th 3D point deleted, written to `out`."""
    rec = colmap.read_reconstruction(cdir / "coarse")
    for k, pid in enumerate(sorted(rec.points3D)):
        if k % keep_every:
            rec.delete_point3D(pid)
    colmap.write_model(rec, out)
    return rec


def test_triangulation_adds_the_tracks_of_untriangulated_matches(coarse, tmp_path):
    """`TopologyAdjuster.triangulate`: the verified matches that no track holds become tracks again
    with the model's poses, within the reprojection threshold; completion and merging alone cannot."""
    _, cdir = coarse
    full = colmap.read_reconstruction(cdir / "coarse")
    rec = _thinned(cdir, tmp_path / "thin")
    assert rec.num_points3D() < 0.4 * full.num_points3D()
    with colmap.TopologyAdjuster(rec, cdir / "database.db") as ta:
        assert ta.complete_and_merge(4.0) < 0.2 * (full.compute_num_observations() - rec.compute_num_observations())
        before = rec.compute_num_observations()
        added = ta.triangulate(4.0)
        assert added == rec.compute_num_observations() - before > 0
        ta.filter(4.0)  # the triangulator's test is angular: the refinement loop filters by pixels after it
    assert rec.num_points3D() > 0.8 * full.num_points3D()
    assert max(p.error for p in rec.points3D.values()) <= 4.0 + 1e-6
    assert colmap.TopologyAdjuster(rec).triangulate(4.0) == 0  # no database, no correspondences


def test_refinement_triangulates_between_iterations(scene, coarse, tmp_path):
    """refine.retriangulate: after every iteration but the last, the untriangulated verified matches
    become tracks, which the next iteration refines; off, a thinned model stays thin."""
    _, cdir = coarse
    _thinned(cdir, tmp_path / "thin")
    runs = {}
    for on in (True, False):
        runs[on] = run_sfm(sfm_config(images=str(scene), output=str(tmp_path / str(on)), **{
            "refine.input_model": str(tmp_path / "thin"), "refine.database": str(cdir / "database.db"),
            "refine.iterations": 2, "refine.refiner": "none", "refine.retriangulate": on}), progress=False)
    on, off = runs[True]["refinement"], runs[False]["refinement"]
    assert on[0]["triangulated_observations"] > 0 and on[1]["triangulated_observations"] == 0
    assert off[0]["triangulated_observations"] == off[1]["triangulated_observations"] == 0
    assert on[1]["before_ba"]["points"] > 2 * off[1]["before_ba"]["points"]  # the second iteration starts with them
    assert runs[True]["refined"]["points"] > 2 * runs[False]["refined"]["points"]


def test_bundle_adjustment_keeps_the_gauge_view(coarse):
    _, cdir = coarse
    rec = colmap.read_reconstruction(cdir / "coarse")
    fixed, other = colmap.farthest_views(rec)
    assert fixed != other
    pose = rec.images[fixed].cam_from_world().matrix().copy()
    moved = {i: rec.images[i].cam_from_world().matrix().copy() for i in rec.reg_image_ids()}
    colmap.bundle_adjust(rec, max_iterations=20, num_threads=1)
    np.testing.assert_allclose(rec.images[fixed].cam_from_world().matrix(), pose, atol=1e-12)
    assert any(np.abs(rec.images[i].cam_from_world().matrix() - m).max() > 1e-9 for i, m in moved.items())


def test_bundle_adjustment_stops_at_the_function_tolerance(coarse):
    _, cdir = coarse
    models, steps = [], []
    for tol in (0.0, 1e-6):
        rec = colmap.read_reconstruction(cdir / "coarse")
        steps.append(colmap.bundle_adjust(rec, max_iterations=60, num_threads=1, function_tolerance=tol))
        models.append(rec)
    assert steps[0] == 61 or steps[0] > steps[1]  # COLMAP's 0 runs every iteration (plus the initial one)
    assert 0 < steps[1] < steps[0]
    for iid in models[0].reg_image_ids():
        a, b = (m.images[iid].projection_center() for m in models)
        assert np.linalg.norm(a - b) < 2e-3 * np.linalg.norm(a)  # the same solution, to 0.2 % of the scene


def test_bundle_adjustment_can_hold_the_radial_distortion(coarse):
    _, cdir = coarse
    for refine_distortion in (False, True):
        rec = colmap.read_reconstruction(cdir / "coarse")
        start = {}
        for cid in rec.cameras:  # a distortion the (pinhole) scene does not have, and a focal 3 % off
            cam = rec.cameras[cid]
            cam.params = [cam.params[0] * 1.03, *cam.params[1:3], 0.05]
            rec.cameras[cid] = cam
            start[cid] = cam.params[0]
        colmap.bundle_adjust(rec, max_iterations=30, num_threads=1, refine_distortion=refine_distortion)
        for cid, cam in rec.cameras.items():
            assert abs(cam.params[0] - start[cid]) > 1e-3  # the focal length is refined either way
            if refine_distortion:
                assert abs(cam.params[3] - 0.05) > 1e-3
            else:
                assert cam.params[3] == 0.05


def test_refinement_holds_the_distortion_it_is_told_to(scene, coarse, random_ckpt, tmp_path, capsys):
    from dfsfm.sfm.console import print_summary

    _, cdir = coarse
    summary = refine_existing(scene, coarse, tmp_path / "held", **{
        "refine.iterations": 1, "refine.ckpt": str(random_ckpt), "camera.distortion": "fixed"})
    d = summary["cameras"]["distortion"]
    assert d["mode"] == "fixed" and "mapping" not in d  # an input model: no mapping here
    assert d["refinement"]["refined"] is False
    assert 0 < d["refinement"]["outer_fraction"] < 1  # from the input model's tracks
    before = colmap.read_reconstruction(cdir / "coarse").cameras
    after = colmap.read_reconstruction(tmp_path / "held" / "refined").cameras
    for cid, cam in after.items():
        assert before[cid].params[3] != 0  # the coarse mapping refined it
        assert cam.params[3] == 0 and cam.params[0] != before[cid].params[0]
    assert summary["refined"]["registered_images"] == 8
    print_summary(summary)
    assert "radial distortion (fixed): held in refinement (" in capsys.readouterr().out


@pytest.mark.parametrize("ablation", [{"refine.refiner": False}, {"refine.topology": False, "refine.search": 1,
                                                                    "refine.max_views": 2,
                                                                    "refine.reference": "random"},
                                      {"refine.transformer": False, "refine.precision": "bfloat16",
                                       "refine.max_edge": 160},  # bfloat16 is emulated (slow) on most CPUs
                                      {"refine.refiner": "ncc", "refine.feature_memory_mb": 0},
                                      {"refine.refiner": "ncc", "refine.feature_memory_mb": 0,
                                       "refine.feature_store": False}])
def test_ablation_switches_run(scene, coarse, random_ckpt, tmp_path, ablation, caplog):
    summary = refine_existing(scene, coarse, tmp_path / "ablation",
                              **{"refine.iterations": 1, "refine.ckpt": str(random_ckpt), **ablation})
    (h,) = summary["refinement"]
    assert h["points"] > 100
    if ablation.get("refine.refiner") is False:
        assert "refined_observations" not in h
    if ablation.get("refine.refiner") == "ncc":
        assert h["refined_observations"] > 100 and h["median_keypoint_shift_px"] > 0
    if ablation.get("refine.topology") is False:
        assert h["ta_added_observations"] == 0
    # feature maps that do not fit the memory are read back from the store; without it they are
    # computed again, and the run says so
    too_small = "do not all fit in refine.feature_memory_mb=0" in caplog.text
    assert too_small == (ablation.get("refine.feature_memory_mb") == 0 and ablation.get("refine.feature_store") is False)
    if ablation.get("refine.refiner") is not False:
        features = summary["refiner_features"]
        assert features["images"] == 8 and features["computed"] >= 8
        if ablation.get("refine.feature_store", True):  # each image once, the store holding them
            assert features["max_computed_per_image"] == 1 and features["store_mb"] > 0
        else:
            assert features["store"] is None


def test_refine_an_existing_model_without_database(scene, coarse, random_ckpt, tmp_path, caplog):
    """Mode (b): e.g. a model made elsewhere (here: the coarse model), no database -> filter-only TA."""
    _, cdir = coarse
    summary = run_sfm(sfm_config(images=str(scene), output=str(tmp_path / "b"), **{
        "refine.input_model": str(cdir / "coarse"), "refine.iterations": 1, "refine.ckpt": str(random_ckpt)}),
        progress=False)
    assert summary["mode"] == "refine_model" and summary["refinement"][0]["ta_added_observations"] == 0
    assert "refine.database is not set" in caplog.text
    with pytest.raises(SfMError, match="refine.input_model=.*/nowhere"):
        run_sfm(sfm_config(images=str(scene), output=str(tmp_path / "x"), **{
            "refine.input_model": str(tmp_path / "nowhere"), "refine.ckpt": str(random_ckpt)}), progress=False)


def test_known_poses_mode_keeps_poses_fixed(scene, random_ckpt, tmp_path):
    """Mode (c), the ETH3D triangulation protocol: poses and intrinsics from the scene folder."""
    summary = run_sfm(sfm_config(images=str(scene), output=str(tmp_path / "c"), **{
        "mapping.mapper": "known_poses", "quantization.r": 4, "refine.iterations": 1,
        "refine.ckpt": str(random_ckpt)}), progress=False)
    assert summary["mode"] == "known_poses" and summary["coarse"]["points"] > 100
    gt0, gt = summary["ground_truth_coarse"], summary["ground_truth"]
    assert gt0["max_rotation_error_deg"] < 1e-6 and gt["max_rotation_error_deg"] < 1e-6
    assert gt["median_focal_error_pct"] < 1e-6
    rec = colmap.read_reconstruction(tmp_path / "c" / "refined")
    assert rec.num_points3D() > 100 and all(c.model.name == "PINHOLE" for c in rec.cameras.values())


@pytest.mark.parametrize("override,message", [
    ({"refine.reference": "middle"}, "refine.reference='middle'"),
    ({"refine.max_views": 1}, "refine.max_views=1"),
    ({"refine.iterations": -1}, "refine.iterations=-1"),
    ({"refine.device": "tpu"}, "refine.device='tpu'"),
    ({"refine.refiner": "magic"}, "refine.refiner='magic'"),
    ({"refine.ckpt": "/nonexistent/refiner.pt"}, "refine.ckpt=/nonexistent/refiner.pt: no such checkpoint"),
    ({"refine.precision": "half"}, "refine.precision='half'"),
    ({"refine.max_sigma_ratio": 0.5}, "refine.max_sigma_ratio=0.5"),
    ({"refine.ba_loss_scale": 0}, "refine.ba_loss_scale=0"),
    ({"refine.retriangulate": "yes"}, "refine.retriangulate='yes'"),
])
def test_bad_refine_options(scene, tmp_path, override, message):
    with pytest.raises(SfMError, match=message.replace(".", r"\.")):
        run_sfm(sfm_config(images=str(scene), output=str(tmp_path / "o"), **override), progress=False)


def test_search_must_fit_the_patch(scene, random_ckpt, tmp_path):
    with pytest.raises(SfMError, match="refine.search=11"):
        run_sfm(sfm_config(images=str(scene), output=str(tmp_path / "o"),
                           **{"refine.ckpt": str(random_ckpt), "refine.search": 11}), progress=False)


def test_checkpoint_errors(tmp_path):
    bad = tmp_path / "bad.pt"
    torch.save({"weights": 1}, bad)
    with pytest.raises(CheckpointError, match="no net_config"):
        load_refiner(bad)
    bad.write_text("not torch")
    with pytest.raises(CheckpointError, match="not a readable torch checkpoint"):
        load_refiner(bad, option="refine.ckpt")


class _Payload:
    """An object whose unpickling runs a command (what a malicious checkpoint would hold)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def test_checkpoints_never_run_code(tmp_path):
    import pickle

    marker = tmp_path / "PWNED"
    crafted = tmp_path / "crafted.pt"
    torch.save({"net_config": _Payload(marker), "state_dict": {}}, crafted)
    with pytest.raises(CheckpointError, match="not a trusted checkpoint"):
        load_refiner(crafted, option="refine.ckpt")
    plain = tmp_path / "plain.pt"
    plain.write_bytes(pickle.dumps({"net_config": _Payload(marker)}))
    with pytest.raises(CheckpointError, match="refine.ckpt=.*plain.pt"):
        load_refiner(plain, option="refine.ckpt")
    assert not marker.exists()
    load_refiner(None)  # the shipped checkpoint is plain tensors and containers


def test_model_tracks_against_true_depth(scene, coarse):
    """`dfsfm.eval.observations`: the true correspondences agree with the scene's own ground-truth
    tracks; keypoints moved onto them score 0 px, and a known shift scores that shift."""
    from dfsfm.data.scene import read_scene
    from dfsfm.data.synthetic import depth_at, read_depth_h5
    from dfsfm.eval.observations import (WRONG_PX, observation_errors, observation_ground_truth,
                                         observation_stats)

    _, cdir = coarse
    sc = read_scene(scene)
    poses = {v.name: v.cam_from_world for v in sc.views}
    Ks = {v.name: v.K for v in sc.views}
    depths = {v.name: read_depth_h5(scene / "depths" / f"{v.stem}.h5") for v in sc.views}
    rec = colmap.read_reconstruction(cdir / "coarse")
    obs, gt = observation_ground_truth(rec, poses, Ks, depths)
    has = np.isfinite(gt[:, 0])
    assert has.mean() > 0.3
    stats = observation_stats(np.linalg.norm(obs.xy - gt, axis=1))
    assert stats["wrong"] < 0.1 and 1.0 < stats["median_px"] < WRONG_PX  # quantized (r = 4), mostly right

    # the same correspondence with plain matrices: x_b ~ K_b (R_b R_a^T (z K_a^-1 x_a - t_a) + t_b)
    names = [rec.images[int(i)].name for i in obs.image_id]
    checked = 0
    for k in np.flatnonzero(has)[:40]:
        r = next(i for i in np.flatnonzero(obs.point_id == obs.point_id[k]) if not has[i])
        a, b = poses[names[r]], poses[names[k]]
        z = depth_at(depths[names[r]], obs.xy[r][None])[0]
        X = a.R.T @ (z * np.linalg.solve(Ks[names[r]], [*obs.xy[r], 1.0]) - a.t)
        x = Ks[names[k]] @ (b.R @ X + b.t)
        if np.linalg.norm(x[:2] / x[2] - gt[k]) < 1e-6:
            checked += 1
    assert checked >= 20  # the first observation without a ground truth may be a hidden query, not the reference

    moved = obs.xy.copy()
    moved[has] = gt[has]
    colmap.set_keypoints(rec, obs.image_id, obs.point2D_idx, moved)
    err = observation_errors(rec, poses, Ks, depths)
    assert np.nanmax(err) < 1e-3 and np.isfinite(err).sum() == has.sum()
    moved[has] += [1.5, -2.0]
    colmap.set_keypoints(rec, obs.image_id, obs.point2D_idx, moved)
    err = observation_errors(rec, poses, Ks, depths)
    np.testing.assert_allclose(err[np.isfinite(err)], 2.5, atol=1e-3)


def test_model_tracks_against_the_true_cameras(scene, coarse):
    """`true_camera_reprojection`: tracks moved onto the projections of points seen by the true
    cameras reproject exactly; the coarse (quantized) tracks do not."""
    from dfsfm.data.scene import read_scene
    from dfsfm.eval.observations import reprojection_stats, true_camera_reprojection
    from dfsfm.geometry.triangulation import triangulate_dlt
    from dfsfm.sfm.refinement import track_starts

    _, cdir = coarse
    sc = read_scene(scene)
    poses = {v.name: v.cam_from_world for v in sc.views}
    Ks = {v.name: v.K for v in sc.views}
    rec = colmap.read_reconstruction(cdir / "coarse")
    before = reprojection_stats(true_camera_reprojection(rec, poses, Ks))
    assert before["observations"] > 100 and 0.2 < before["median_px"] < 4  # r = 4 cells

    obs = colmap.track_observations(rec)
    P = np.stack([Ks[rec.images[int(i)].name] @ poses[rec.images[int(i)].name].matrix34() for i in obs.image_id])
    starts = track_starts(obs.point_id)
    exact = obs.xy.copy()
    for a, b in zip(starts[:-1], starts[1:]):
        X = np.append(triangulate_dlt(P[a:b], obs.xy[a:b]), 1.0)
        uv = P[a:b] @ X
        exact[a:b] = uv[:, :2] / uv[:, 2:]
    colmap.set_keypoints(rec, obs.image_id, obs.point2D_idx, exact)
    after = true_camera_reprojection(rec, poses, Ks)
    assert np.nanmax(after) < 1e-4


def test_uncertain_observations_are_those_far_above_the_median_sigma():
    from dfsfm.sfm.refinement import uncertain_mask

    sigma = np.array([0.0, 1.0, 1.0, 1.2, 0.8, 5.0, 0.0, 9.0, 2.0])
    reference = np.isin(np.arange(9), [0, 6])  # references at 0 and 6
    mask, threshold = uncertain_mask(sigma ** 2, reference, ratio=2.0, floor_px=2.0)
    assert threshold == pytest.approx(2.0 * np.median([1.0, 1.0, 1.2, 0.8, 5.0, 9.0, 2.0]))
    assert mask.tolist() == [False, False, False, False, False, True, False, True, False]
    mask, threshold = uncertain_mask(sigma ** 2, reference, ratio=2.0, floor_px=6.0)
    assert threshold == 6.0 and mask.tolist() == [False] * 7 + [True, False]  # the floor wins


def test_the_bundle_adjustments_take_the_loss_scale(scene, coarse, tmp_path):
    """refine.ba_loss_scale reaches every bundle adjustment of the iterations: the same coarse model
    adjusted (no refiner) under a Cauchy loss of 1 px and of 0.25 px ends with other cameras."""
    cams = {}
    for scale in (1.0, 0.25):
        refine_existing(scene, coarse, tmp_path / str(scale), **{"refine.iterations": 1, "refine.refiner": "none",
                                                                 "refine.ba_loss_scale": scale})
        rec = colmap.read_reconstruction(tmp_path / str(scale) / "refined")
        cams[scale] = np.array([rec.cameras[c].params for c in sorted(rec.cameras)])
    assert np.abs(cams[1.0] - cams[0.25]).max() > 1e-3


def test_refinement_drops_what_the_refiner_cannot_place(scene, coarse, tmp_path):
    """refine.max_sigma_ratio: the observations far above the median heatmap sigma leave their
    tracks before bundle adjustment (topology adjustment completes back only those within
    refine.max_error of the adjusted reprojection), so far fewer of them reach the final model."""
    from dfsfm.sfm.uncertainty import read_uncertainty

    summary = refine_existing(scene, coarse, tmp_path / "sigma", **{"refine.iterations": 1,
                                                                    "refine.max_sigma_ratio": 2.0})
    (h,) = summary["refinement"]
    assert 0 < h["uncertain"]["dropped_observations"] < 0.2 * h["uncertain"]["of"]
    u = read_uncertainty(tmp_path / "sigma" / "uncertainty.h5")[0]
    high = u["sigma_px"] > h["uncertain"]["sigma_threshold_px"]
    assert high.sum() == h["uncertain"]["dropped_observations"]
    off = refine_existing(scene, coarse, tmp_path / "all", **{"refine.iterations": 1, "refine.max_sigma_ratio": 0})
    assert "uncertain" not in off["refinement"][0]
    u_off = read_uncertainty(tmp_path / "all" / "uncertainty.h5")[0]
    high_off = u_off["sigma_px"] > h["uncertain"]["sigma_threshold_px"]
    assert u["in_final"][high].mean() < 0.8 * u_off["in_final"][high_off].mean()


def test_an_undone_iteration_restores_the_model_before_it(coarse):
    """`restore_model`, what an iteration that leaves the model explaining fewer verified pairs
    goes back to: cameras, poses, keypoints and points as they were."""
    import pycolmap

    from dfsfm.sfm.refinement import restore_model

    _, cdir = coarse
    rec = colmap.read_reconstruction(cdir / "coarse")
    before = pycolmap.Reconstruction(rec)
    for cam in rec.cameras.values():
        cam.params = np.asarray(cam.params) * 1.1
    iid = sorted(rec.reg_image_ids())[1]
    pose = rec.images[iid].cam_from_world()
    rec.frames[rec.images[iid].frame_id].rig_from_world = pycolmap.Rigid3d(pose.rotation, pose.translation + 1.0)
    rec.images[iid].points2D[0].xy = np.array([1.0, 2.0])
    for pid in list(rec.point3D_ids())[:50]:
        rec.delete_point3D(pid)
    restore_model(rec, before)
    assert rec.num_points3D() == before.num_points3D() and rec.compute_num_observations() == before.compute_num_observations()
    for cid, cam in before.cameras.items():
        assert np.allclose(rec.cameras[cid].params, cam.params)
    for i in before.reg_image_ids():
        a, b = rec.images[i], before.images[i]
        assert np.allclose(a.cam_from_world().matrix(), b.cam_from_world().matrix())
        assert np.allclose([p.xy for p in a.points2D], [p.xy for p in b.points2D])
    rec.update_point_3d_errors()
    assert np.mean([p.error for p in rec.points3D.values()]) == pytest.approx(
        np.mean([p.error for p in before.points3D.values()]), rel=1e-6)


def test_refinement_of_a_right_model_is_never_undone(scene, coarse, tmp_path):
    """Every iteration is compared with the verified pairs (refine.max_explained_drop): a right
    model explains them all before and after, and nothing is undone."""
    summary = refine_existing(scene, coarse, tmp_path / "r", **{"refine.iterations": 2, "refine.refiner": "none"})
    for h in summary["refinement"]:
        e = h["explained_pairs"]
        assert "undone" not in h and e["pairs"] > 10 and e["explained"] == e["before"] == e["pairs"], e
        assert e["inlier_share"] == e["inlier_share_before"] == 1.0, e
