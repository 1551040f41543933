"""Weak-pair pruning of the verified view graph, on a hand-built COLMAP database."""

import numpy as np
import pycolmap

from dfsfm.geometry import Camera
from dfsfm.sfm.colmap import prune_weak_pairs, verified_pair_counts, write_database


def _database(path, pairs):
    """Five images; `pairs`: {(i, j): (matches, inliers)}, written as raw and verified matches."""
    cam = Camera("SIMPLE_RADIAL", 100, 100, np.array([120.0, 49.5, 49.5, 0.0]))
    images = [(i, f"{i}.png", 1) for i in range(1, 6)]
    kps = {i: np.random.default_rng(i).uniform(0, 99, (500, 2)) for i in range(1, 6)}
    raw = {p: np.stack([np.arange(m), np.arange(m)], 1) for p, (m, _) in pairs.items()}
    write_database(path, {1: (cam, False)}, images, kps, raw)
    with pycolmap.Database.open(str(path)) as db:
        for (i, j), (m, n) in pairs.items():
            g = pycolmap.TwoViewGeometry()
            g.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
            g.inlier_matches = raw[i, j][:n].astype(np.uint32)
            db.write_two_view_geometry(i, j, g)


def test_weak_pairs_go_unless_both_images_rank_them_high(tmp_path):
    pairs = {(1, 2): (400, 360), (2, 3): (300, 150), (3, 4): (200, 180), (4, 5): (100, 40),
             (1, 3): (200, 60), (1, 5): (250, 80), (2, 5): (300, 120)}
    db = tmp_path / "database.db"
    _database(db, pairs)
    removed = prune_weak_pairs(db, keep_top_k=2, min_inlier_ratio=0.6)
    # two strongest per image: 1 -> (1,2) (1,5); 2 -> (1,2) (2,3); 3 -> (3,4) (2,3); 4 -> (3,4) (4,5);
    # 5 -> (2,5) (1,5). Below 0.6 and not in both lists: (1,3), (4,5) and (2,5), but (2,5) is 5's
    # strongest pair and stays; (2,3) at 0.5 and (1,5) at 0.32 are both images' strong links.
    gone = {(a, b) for a, b, *_ in removed}
    assert gone == {("1.png", "3.png"), ("4.png", "5.png")}
    kept = {(a, b) for a, b, _ in verified_pair_counts(db)}
    assert kept == {("1.png", "2.png"), ("2.png", "3.png"), ("3.png", "4.png"), ("1.png", "5.png"),
                    ("2.png", "5.png")}
    for a, b, n, ratio in removed:
        assert ratio < 0.6 and n == pairs[int(a[0]), int(b[0])][1]
    _database(db, pairs)
    assert prune_weak_pairs(db, keep_top_k=2, min_inlier_ratio=0.0) == []  # ratio 0: keep everything


def test_no_image_loses_its_last_link(tmp_path):
    # 5's only pairs are weak links to 1 and 2, which each have two stronger pairs
    pairs = {(1, 2): (400, 360), (1, 3): (300, 250), (2, 3): (300, 250), (3, 4): (300, 250),
             (1, 5): (100, 50), (2, 5): (100, 45)}
    db = tmp_path / "database.db"
    _database(db, pairs)
    removed = prune_weak_pairs(db, keep_top_k=2, min_inlier_ratio=0.6)
    assert [(a, b) for a, b, *_ in removed] == [("2.png", "5.png")]  # (1,5), 5's strongest, stays


def _two_view_database(path, inliers=60, outliers=140, seed=0):
    """Two views of random 3D points (a sideways step), `inliers` true matches among random ones."""
    rng = np.random.default_rng(seed)
    cam = Camera("SIMPLE_RADIAL", 640, 480, np.array([500.0, 319.5, 239.5, 0.0]))
    X = np.c_[rng.uniform(-2, 2, (inliers, 2)), rng.uniform(4, 8, inliers)]
    R = np.array([[np.cos(0.2), 0, np.sin(0.2)], [0, 1, 0], [-np.sin(0.2), 0, np.cos(0.2)]])
    x0, _ = cam.project(X)
    x1, _ = cam.project(X @ R.T + np.array([-1.0, 0.1, 0.2]))
    kp0 = np.r_[x0, rng.uniform(0, [639, 479], (outliers, 2))]
    kp1 = np.r_[x1, rng.uniform(0, [639, 479], (outliers, 2))]
    m = np.stack([np.arange(len(kp0)), np.arange(len(kp1))], 1)
    write_database(path, {1: (cam, False)}, [(1, "a.png", 1), (2, "b.png", 1)], {1: kp0, 2: kp1}, {(1, 2): m})


def test_verification_finds_the_geometry_and_obeys_the_trial_cap(tmp_path):
    from dfsfm.sfm.colmap import verify_matches

    counts = {}
    for trials in (10000, 3):
        db = tmp_path / f"{trials}.db"
        _two_view_database(db)
        assert verify_matches(db, [("a.png", "b.png")], 2.0, min_num_inliers=15, max_num_trials=trials) == []
        counts[trials] = {(a, b): n for a, b, n in verified_pair_counts(db)}.get(("a.png", "b.png"), 0)
    assert counts[10000] >= 58  # the 60 true matches (and perhaps a chance outlier or two)
    assert counts[3] < counts[10000]  # three samples rarely hit five of 30 % inliers


def test_verification_as_two_cameras_finds_the_same_geometry(tmp_path):
    from dfsfm.sfm.colmap import verify_matches

    counts = {}
    for shared in (True, False):
        db = tmp_path / f"{shared}.db"
        _two_view_database(db, seed=1)
        assert verify_matches(db, [("a.png", "b.png")], 2.0, min_num_inliers=15, shared_focal=shared) == []
        counts[shared] = {(a, b): n for a, b, n in verified_pair_counts(db)}.get(("a.png", "b.png"), 0)
        with pycolmap.Database.open(str(db)) as opened:  # the database keeps its one camera
            assert [c.camera_id for c in opened.read_all_cameras()] == [1]
    assert counts[False] >= 58 and abs(counts[True] - counts[False]) <= 2


def _ring_of_short_tracks(path, n=10, per_view=150, seed=0, arc_counts=None):
    """A ring of `n` cameras looking at the centre; the views (i, i+1, i+2) share their own 3D
    points, so no track is longer than three views (the short tracks of a texture-poor ring, the
    global mapper's minimum). `arc_counts`: an open arc of len + 2 cameras over 150 deg instead,
    group i of views (i, i+1, i+2) with arc_counts[i] points. Returns the true cam_from_world
    poses by image name."""
    from dfsfm.geometry import Pose
    from dfsfm.sfm.colmap import verify_matches

    rng = np.random.default_rng(seed)
    cam = Camera("SIMPLE_RADIAL", 640, 480, np.array([500.0, 320.0, 240.0, 0.0]))
    poses = {}
    if arc_counts is not None:
        n = len(arc_counts) + 2
    for k in range(n):
        a = 2 * np.pi * k / n if arc_counts is None else np.radians(150.0) * k / (n - 1)
        centre = np.array([4 * np.cos(a), 4 * np.sin(a), 1.0])
        z = -centre / np.linalg.norm(centre)
        x = np.cross(z, [0, 0, 1.0]); x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        poses[f"{k}.png"] = Pose(R, -R @ centre)
    names = list(poses)
    kps = {v: [] for v in range(n)}
    matches = {}
    for i in range(n if arc_counts is None else len(arc_counts)):
        per_view = per_view if arc_counts is None else arc_counts[i]
        X = rng.uniform(-1, 1, (per_view, 3))
        views = [(i + s) % n for s in range(3)]
        index = {}
        for v in views:
            start = sum(len(b) for b in kps[v])
            kps[v].append(cam.project(poses[names[v]].transform(X))[0] + rng.normal(scale=0.3, size=(per_view, 2)))
            index[v] = start + np.arange(per_view)
        for a in views:
            for b in views:
                if a < b:
                    matches.setdefault((a + 1, b + 1), []).append(np.stack([index[a], index[b]], 1))
    matches = {p: np.concatenate(m) for p, m in matches.items()}
    write_database(path, {1: (cam, False)}, [(v + 1, names[v], 1) for v in range(n)],
                   {v + 1: np.concatenate(k) for v, k in kps.items()}, matches)
    assert verify_matches(path, [(names[a - 1], names[b - 1]) for a, b in matches], 2.0) == []
    return poses


def test_the_global_mapper_is_kept_when_it_registers_more_and_agrees_with_the_pairs(tmp_path):
    """`mapping.fallback=global` (pipeline._global_fallback): where the incremental mapper left
    images out, the global mapper's model of the same verified pairs replaces it when it
    registers more images and explains the verified pairs; a model that does not explain them
    (here: an impossibly strict explanation threshold) is not kept."""
    from types import SimpleNamespace

    from dfsfm.geometry import relative_pose, relative_pose_error
    from dfsfm.sfm import colmap
    from dfsfm.sfm.pipeline import _global_fallback, validate_config
    from helpers import sfm_config

    db = tmp_path / "database.db"
    truth = _ring_of_short_tracks(db)
    images = SimpleNamespace(image_dir=tmp_path / "images", names=sorted(truth))
    (tmp_path / "images").mkdir()
    summary = {}
    cfg = sfm_config()
    kept = _global_fallback(cfg, validate_config(cfg), db, images, tmp_path / "models", {}, [], True, summary)
    assert summary["mapping_fallback"]["kept"] and summary["mapping_fallback"]["explained_share"] > 0.9
    assert summary["mapping_fallback"]["explained_inlier_share"] > 0.9
    rec = max(kept.values(), key=lambda m: m.num_reg_images())
    assert rec.num_reg_images() == len(truth)
    est = {rec.images[i].name: colmap.pose_from_colmap(rec.images[i].cam_from_world()) for i in rec.reg_image_ids()}
    names = sorted(est)
    errors = [relative_pose_error(relative_pose(truth[a], truth[b]), relative_pose(est[a], est[b]))[0]
              for k, a in enumerate(names) for b in names[k + 1:]]
    assert np.max(errors) < 1.0  # degrees
    summary = {}
    strict = sfm_config(**{"checks.pair_max_error_px": 1e-4})
    assert _global_fallback(strict, validate_config(strict), db, images, tmp_path / "models2", {}, [], True,
                            summary) == {}
    assert not summary["mapping_fallback"]["kept"] and summary["mapping_fallback"]["global_registered"] == len(truth)


def test_the_global_mapper_runs_on_the_mapping_threads_and_repeats_its_model(tmp_path, monkeypatch):
    """The global mapper (the fallback, or `mapping.mapper=global`) runs on `mapping.num_threads`
    (default 1) whatever the run's `num_threads`: on one thread it builds the same model to the
    last bit on every call (on two its positions differ by about 1e-8 from call to call)."""
    from types import SimpleNamespace

    from dfsfm.sfm import colmap
    from dfsfm.sfm.pipeline import _global_models, validate_config
    from helpers import assert_same_model, sfm_config

    db = tmp_path / "database.db"
    truth = _ring_of_short_tracks(db, n=12, seed=5)
    images = SimpleNamespace(image_dir=tmp_path / "images", names=sorted(truth))
    (tmp_path / "images").mkdir()
    calls, real = [], colmap.map_global

    def recorded(*args, **kwargs):
        calls.append(args[3])
        return real(*args, **kwargs)

    monkeypatch.setattr(colmap, "map_global", recorded)
    models = []
    for run, overrides in enumerate(({"num_threads": 2}, {"num_threads": 2}, {"num_threads": 1})):
        cfg = sfm_config(**overrides)
        found = _global_models(cfg, validate_config(cfg).mapping, db, images, tmp_path / str(run), True, [])
        key = max(found, key=lambda k: found[k].num_reg_images())
        assert found[key].num_reg_images() == len(truth)
        models.append(tmp_path / str(run) / str(key))
    assert calls == [1, 1, 1]
    for model in models[1:]:
        assert_same_model(model, models[0], atol=0, rtol=0)
    cfg = sfm_config(num_threads=2, **{"mapping.num_threads": -1})
    _global_models(cfg, validate_config(cfg).mapping, db, images, tmp_path / "all", True, [])
    assert calls[-1] == 2


def test_an_image_left_out_on_few_inliers_is_registered_by_continuing_the_model(tmp_path):
    """`mapping.complete_min_num_inliers` (pipeline._complete_registration): the last view of an arc
    shares only 20 points with the others, below COLMAP's 30 2D-3D inliers, so the incremental
    mapper leaves it out. Continued with 15, the model registers it, with the right pose, and is
    kept; a model that does not explain its pairs (an impossibly strict threshold) is not."""
    from types import SimpleNamespace

    from dfsfm.geometry import relative_pose, relative_pose_error
    from dfsfm.sfm import colmap
    from dfsfm.sfm.pipeline import (_complete_registration, _completion_verdict, _model_rank, _support,
                                    validate_config)
    from helpers import sfm_config

    db = tmp_path / "database.db"
    truth = _ring_of_short_tracks(db, arc_counts=[150, 150, 150, 150, 150, 20])
    images = SimpleNamespace(image_dir=tmp_path / "images", names=sorted(truth))
    (tmp_path / "images").mkdir()
    first = colmap.map_incremental(db, images.image_dir, tmp_path / "first",
                                   colmap.incremental_options(2.0, 15, True, 1, 0, init_min_tri_angle=4.0),
                                   len(truth), progress=False)
    best = max(first.values(), key=lambda m: m.num_reg_images())
    assert {best.images[i].name for i in best.reg_image_ids()} == set(sorted(truth)[:-1])
    options = colmap.incremental_options(2.0, 15, True, 1, 0, init_min_tri_angle=4.0, abs_pose_min_num_inliers=15)
    summary, cfg = {}, sfm_config()
    kept = _complete_registration(validate_config(cfg), db, images, tmp_path / "models", first, options, summary,
                                  progress=False)
    record = summary["mapping_completion"]
    assert record["kept"] and (record["registered_before"], record["registered"]) == (len(truth) - 1, len(truth))
    assert record["supported"] == len(truth) and record["explained_inlier_share"] > 0.95
    rec = max(kept.values(), key=lambda m: m.num_reg_images())
    est = {rec.images[i].name: colmap.pose_from_colmap(rec.images[i].cam_from_world()) for i in rec.reg_image_ids()}
    names = sorted(est)
    errors = [relative_pose_error(relative_pose(truth[a], truth[b]), relative_pose(est[a], est[b]))[0]
              for k, a in enumerate(names) for b in names[k + 1:]]
    assert len(names) == len(truth) and np.max(errors) < 1.0  # degrees
    # models rank by their images on 15 points or more first: the same model with its first and
    # last views on 2 points each ranks below the model without the last view
    weak = pycolmap.Reconstruction(rec)
    for name in (names[0], names[-1]):
        image_id = next(i for i in weak.reg_image_ids() if weak.images[i].name == name)
        seen = [k for k, p in enumerate(weak.images[image_id].points2D) if p.has_point3D()]
        for k in seen[2:]:
            weak.delete_observation(image_id, k)
    assert _support(weak, 15) == (len(truth) - 2, len(truth)) and _support(best, 15) == (len(truth) - 1,) * 2
    assert _model_rank(rec, 15) < _model_rank(best, 15) < _model_rank(weak, 15)
    # the same continued model with its focal length run away (1,000 x the image side) is not kept
    assert _completion_verdict(best, rec, db, validate_config(cfg))["kept"]
    runaway = pycolmap.Reconstruction(rec)
    for camera in runaway.cameras.values():
        camera.params = np.r_[camera.params[0] * 1000 * 640 / 500, camera.params[1:]]
    verdict = _completion_verdict(best, runaway, db, validate_config(cfg))
    assert verdict["implausible_focal"] and not verdict["kept"]
    summary = {}
    strict = sfm_config(**{"checks.pair_max_error_px": 1e-4})
    assert _complete_registration(validate_config(strict), db, images, tmp_path / "models2", first, options,
                                  summary, progress=False) is first
    assert not summary["mapping_completion"]["kept"] and summary["mapping_completion"]["registered"] == len(truth)


def test_the_incremental_mapper_builds_the_same_model_on_every_run(tmp_path):
    """`mapping.num_threads` (default 1): COLMAP's incremental mapper on more than one thread builds
    models that differ from call to call on the same matches (its threads' work interleaves
    differently); on one, a rerun in the same process builds the same model, whatever the run's
    `num_threads`."""
    from dfsfm.sfm import colmap
    from dfsfm.sfm.pipeline import validate_config
    from helpers import assert_same_model, sfm_config

    mapping = validate_config(sfm_config(num_threads=-1)).mapping
    assert mapping.num_threads == 1 and mapping.threads(-1) == 1 and mapping.threads(8) == 1
    assert validate_config(sfm_config(**{"mapping.num_threads": -1})).mapping.threads(8) == 8
    db = tmp_path / "database.db"
    truth = _ring_of_short_tracks(db, n=12, seed=3)
    (tmp_path / "images").mkdir()
    models = []
    for run in range(3):
        found = colmap.map_incremental(db, tmp_path / "images", tmp_path / str(run),
                                       colmap.incremental_options(2.0, 15, True, mapping.threads(-1), 0,
                                                                  init_min_tri_angle=4.0),
                                       len(truth), progress=False)
        key = max(found, key=lambda k: found[k].num_reg_images())
        assert found[key].num_reg_images() >= len(truth) - 1
        models.append(tmp_path / str(run) / str(key))
    for model in models[1:]:
        assert_same_model(model, models[0], atol=0, rtol=0)


def test_mapping_attempts_side_by_side_build_the_models_they_build_one_after_another(tmp_path):
    """The attempts made whatever the first gives run side by side in threads, one single-threaded
    mapper per core: each attempt's models are those it builds alone, to the last bit, and they come
    back in attempt order; later attempts run only when asked for."""
    from dfsfm.sfm import colmap
    from helpers import assert_same_model

    db = tmp_path / "database.db"
    truth = _ring_of_short_tracks(db, n=12, seed=3)
    (tmp_path / "images").mkdir()

    def options(k):
        return colmap.incremental_options(2.0, 15, True, 1, k - 1, init_min_tri_angle=4.0)

    runs = {}
    for side in (1, 2):
        out = tmp_path / f"side{side}"
        got = colmap.map_incremental_attempts(db, tmp_path / "images", out, options, attempts=3,
                                              num_images=len(truth), ahead=2, side_by_side=side, progress=False)
        runs[side] = [next(got), next(got)]
        assert [k for k, _, _ in runs[side]] == [1, 2] and all(e is None for _, _, e in runs[side])
        assert not (out / "3").exists()  # the third attempt waits to be asked for
        k, found, error = next(got)
        assert k == 3 and error is None and found
    for (k, one, _), (_, two, _) in zip(runs[1], runs[2]):
        assert sorted(one) == sorted(two)
        for key in one:
            assert one[key].num_reg_images() >= len(truth) - 1
            assert_same_model(tmp_path / "side2" / str(k) / str(key), tmp_path / "side1" / str(k) / str(key),
                              atol=0, rtol=0)
    # two seeds, two different models: the comparison above can tell attempts apart
    assert runs[1][0][1][0].num_points3D() != runs[1][1][1][0].num_points3D() or \
        not np.allclose(runs[1][0][1][0].images[1].cam_from_world().matrix(),
                        runs[1][1][1][0].images[1].cam_from_world().matrix(), atol=0, rtol=0)


def test_a_failed_attempt_side_by_side_stops_the_others(tmp_path):
    """Side by side, an attempt that raises anything but pycolmap's RuntimeError (a Ctrl-C
    reaches the run's thread the same way) stops the other mappers at their next registration, and
    the exception goes on without waiting for them: no model is written. A mapper told to stop
    raises `MappingStopped` before its first registration."""
    import threading

    import pytest

    from dfsfm.sfm import colmap

    db = tmp_path / "database.db"
    truth = _ring_of_short_tracks(db, n=12, seed=3)
    (tmp_path / "images").mkdir()

    def options(k):
        if k == 1:
            raise ValueError("attempt 1's options")
        return colmap.incremental_options(2.0, 15, True, 1, k - 1, init_min_tri_angle=4.0)

    with pytest.raises(ValueError, match="attempt 1's options"):
        list(colmap.map_incremental_attempts(db, tmp_path / "images", tmp_path / "side", options, attempts=2,
                                             num_images=len(truth), ahead=2, side_by_side=2, progress=False))
    assert not (tmp_path / "side" / "2" / "0").exists()
    stop = threading.Event()
    stop.set()
    with pytest.raises(colmap.MappingStopped):
        colmap.map_incremental(db, tmp_path / "images", tmp_path / "stopped", options(2), len(truth),
                               progress=False, stop=stop)
    assert not (tmp_path / "stopped" / "0").exists()
    assert colmap.map_incremental(db, tmp_path / "images", tmp_path / "free", options(2), len(truth),
                                  progress=False, stop=threading.Event())
    assert (tmp_path / "free" / "0").is_dir()  # where a mapper that is not stopped writes its model


# 27 quantized matches (the 8 px grid) of two views of a texture-less ring at twice the image size,
# (x0, y0, x1, y1): many on one grid row in both views, so some RANSAC samples of six are exactly
# degenerate, where pycolmap's shared-focal solver crashed the process (seed 0 among them)
GRID_MATCHES = [[400, 96, 80, 96], [416, 96, 208, 96], [200, 104, 336, 104], [208, 104, 368, 104],
                [256, 104, 408, 112], [264, 104, 416, 104], [272, 104, 424, 104], [160, 112, 312, 112],
                [168, 112, 320, 112], [216, 112, 384, 112], [264, 112, 416, 112], [296, 112, 232, 120],
                [424, 112, 216, 120], [160, 120, 312, 120], [144, 136, 256, 136], [120, 144, 600, 176],
                [128, 144, 608, 176], [336, 168, 272, 168], [24, 184, 80, 80], [352, 184, 296, 184],
                [320, 200, 256, 224], [312, 208, 248, 232], [296, 216, 240, 248], [328, 216, 280, 208],
                [336, 224, 296, 216], [136, 272, 568, 344], [424, 320, 208, 264]]

_VERIFY_GRID = """
import sys
import numpy as np
from dfsfm.geometry import Camera
from dfsfm.sfm.colmap import verify_matches, write_database
xy = np.array({matches}, float)
cam = Camera("SIMPLE_RADIAL", 640, 480, np.array([768.0, 319.5, 239.5, 0.0]))
m = np.stack([np.arange(len(xy)), np.arange(len(xy))], 1)
for seed in range(10):
    db = sys.argv[1] + f"/{{seed}}.db"
    write_database(db, {{1: (cam, False)}}, [(1, "a.png", 1), (2, "b.png", 1)], {{1: xy[:, :2], 2: xy[:, 2:]}},
                   {{(1, 2): m}})
    assert verify_matches(db, [("a.png", "b.png")], 4.0, min_num_inliers=15, seed=seed) == []
print("verified")
"""


def test_verification_survives_degenerate_grid_samples(tmp_path):
    """Verification of quantized matches, in a child process: a native crash shows as its exit code."""
    import subprocess
    import sys

    script = _VERIFY_GRID.format(matches=GRID_MATCHES)
    done = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True)
    assert done.returncode == 0, (done.returncode, done.stderr[-2000:])
    assert done.stdout.strip() == "verified"
