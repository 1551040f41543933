"""Faults and bad inputs: every killed run resumes and ends with the model an uninterrupted run
builds; nothing is silently dropped; a file from a user never runs code (docs/faults.md)."""

import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

import helpers
from dfsfm.data.files import FolderLock
from dfsfm.data.synthetic import SyntheticConfig, generate
from dfsfm.sfm import colmap
from dfsfm.sfm.inputs import InputSettings, resolve_inputs
from dfsfm.sfm.pipeline import SfMError, run_sfm
from dfsfm.sfm.stages import KILL_AT_ENV

ROOT = Path(__file__).resolve().parents[1]
# the refinement of the crash tests: two NCC iterations (the learned refiner's run is tested in
# test_refinement.py; here what matters is where the run stops and how it resumes)
RUN = {"refine.iterations": 2, "refine.refiner": "ncc", "num_threads": 1}


def config(images, output, **overrides):
    return helpers.sfm_config(images=str(images), output=str(output), **{**RUN, **overrides})


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("fault_scenes") / "textured5"
    return generate(SyntheticConfig(out=str(out), seed=5, num_views=5, width=480, height=360,
                                    orbit_arc_deg=60.0, megadepth=False, ply=False), progress=False)


@pytest.fixture(scope="module")
def reference(scene, tmp_path_factory):
    """An uninterrupted run: its summary and output folder."""
    out = tmp_path_factory.mktemp("fault_runs") / "reference"
    return run_sfm(config(scene, out), progress=False), out


def sfm_subprocess(images, output, kill_at=None, **overrides):
    env = {**os.environ, **({KILL_AT_ENV: kill_at} if kill_at else {})}
    args = [f"{k}={v}" for k, v in {**RUN, **overrides}.items()]
    return subprocess.run([sys.executable, str(ROOT / "sfm.py"), f"images={images}", f"output={output}", *args],
                          capture_output=True, text=True, cwd=ROOT, env=env)


# ---- kill -9 at a chosen point, then rerun ---------------------------------------------------------
@pytest.mark.parametrize("kill_at", ["matched:4", "mapping", "refine_iter1"])
def test_a_killed_run_resumes_to_the_same_model(scene, reference, tmp_path, kill_at, caplog):
    out = tmp_path / "o"
    killed = sfm_subprocess(scene, out, kill_at=kill_at)
    assert killed.returncode == -9, killed.stderr[-2000:]
    assert not (out / "summary.json").exists()  # a killed run reports nothing as finished
    with caplog.at_level(logging.INFO, logger="dfsfm"):
        summary = run_sfm(config(scene, out), progress=False)
    done = 4 if kill_at == "matched:4" else 10
    assert f"{done} of 10 pairs already matched" in caplog.text  # finished pairs are not matched again
    assert "did not finish" in caplog.text  # the dead run's lock was found and taken over
    assert summary["final_model"] == "refined"
    helpers.assert_same_model(out / "refined", reference[1] / "refined")
    helpers.assert_same_model(out / "coarse", reference[1] / "coarse")
    if kill_at == "refine_iter1":  # the killed run's iteration 0 was set aside, not left as if current
        assert (out / "previous" / "refined_iter0").is_dir()


def test_damaged_cache_data_is_rematched_with_a_warning(scene, reference, tmp_path, caplog):
    out = tmp_path / "o"
    shutil.copytree(reference[1] / "cache", out / "cache")
    (cache_file,) = (out / "cache").glob("matches-*.h5")
    with h5py.File(cache_file, "r+") as f:  # random bytes over one pair's keypoints
        group = f[next(iter(f))]
        data = group["kpts0"]
        data[...] = np.frombuffer(np.random.default_rng(0).bytes(data.size * 4), np.float32).reshape(data.shape)
    with caplog.at_level(logging.INFO, logger="dfsfm"):
        run_sfm(config(scene, out), progress=False)
    assert f"match cache {cache_file}" in caplog.text and "damaged" in caplog.text
    helpers.assert_same_model(out / "refined", reference[1] / "refined")
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="dfsfm"):  # the rerun after the repair: all good
        run_sfm(config(scene, out, **{"refine.iterations": 0}), progress=False)
    assert "are damaged" not in caplog.text and "10 of 10 pairs already matched" in caplog.text


def test_a_failed_rerun_does_not_leave_the_previous_results_looking_current(scene, reference, tmp_path):
    out = tmp_path / "o"
    shutil.copytree(reference[1], out)
    with pytest.raises(SfMError, match="refinement failed"):  # no point within 1e-4 px
        run_sfm(config(scene, out, **{"refine.max_error": 1e-4}), progress=False)
    summary = json.loads((out / "summary.json").read_text())
    assert "refinement failed" in summary["error"] and summary["final_model"] == "coarse"
    assert not (out / "refined").exists() and not (out / "refined.ply").exists()
    assert (out / "previous" / "refined").is_dir()  # the earlier run's results, set aside


def test_a_failed_refinement_keeps_the_coarse_model_and_says_where(scene, reference, tmp_path):
    out = tmp_path / "o"
    shutil.copytree(reference[1] / "cache", out / "cache")
    with pytest.raises(SfMError) as err:
        run_sfm(config(scene, out, **{"refine.max_error": 1e-4}), progress=False)
    assert "the coarse model (5 images" in str(err.value) and str(out / "coarse") in str(err.value)
    helpers.assert_same_model(out / "coarse", reference[1] / "coarse")
    assert (out / "report.html").is_file()  # the report shows the coarse model and the error
    assert "refinement failed" in (out / "report.html").read_text()


def test_an_iteration_that_empties_the_model_keeps_the_one_before(scene, reference, tmp_path, monkeypatch, caplog):
    adjust, calls = colmap.bundle_adjust, []
    refine = config(scene, tmp_path).refine
    # the first iteration's adjustments: its rounds, the final one, and two around the triangulation
    per_iteration = int(refine.ba_ta_rounds) + 1 + (2 if refine.retriangulate else 0)

    def then_empty(rec, *args, **kwargs):  # the second iteration's adjustments lose every point
        adjust(rec, *args, **kwargs)
        calls.append(1)
        if len(calls) > per_iteration:
            for point_id in list(rec.point3D_ids()):
                rec.delete_point3D(point_id)

    monkeypatch.setattr(colmap, "bundle_adjust", then_empty)
    out = tmp_path / "o"
    shutil.copytree(reference[1] / "cache", out / "cache")
    with caplog.at_level(logging.WARNING, logger="dfsfm"):
        summary = run_sfm(config(scene, out), progress=False)
    assert "refinement iteration 1 left no 3D point" in summary["refinement_stopped"]
    assert "the model of iteration 0 is kept" in caplog.text and [h["iteration"] for h in summary["refinement"]] == [0]
    assert summary["final_model"] == "refined" and "error" not in summary
    helpers.assert_same_model(out / "refined", reference[1] / "refined_iter0")


# ---- two runs, one folder ------------------------------------------------------------------------------
def test_a_second_run_on_a_busy_output_folder_is_refused(scene, reference, tmp_path):
    out = tmp_path / "o"
    shutil.copytree(reference[1], out)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file() and p.name != FolderLock.NAME}
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom dfsfm.data.files import FolderLock\n"
                               f"FolderLock({str(out)!r}).acquire()\nprint('locked', flush=True)\ntime.sleep(60)"],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        res = sfm_subprocess(scene, out)
        assert res.returncode == 1
        assert f"is in use by process {holder.pid}" in res.stderr + res.stdout
    finally:
        holder.kill()
        holder.wait()
    after = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file() and p.name != FolderLock.NAME}
    assert after == before  # nothing touched


def test_a_shared_match_cache_is_locked_too(scene, reference, tmp_path, caplog):
    cache = tmp_path / "shared_cache"
    shutil.copytree(reference[1] / "cache", cache)
    coarse = {"refine.iterations": 0}
    with FolderLock(cache):
        with pytest.raises(SfMError, match="match cache .* is in use by process"):
            run_sfm(config(scene, tmp_path / "o", match_cache=str(cache), **coarse), progress=False)
    with caplog.at_level(logging.INFO, logger="dfsfm"):  # one run after the other: each takes and frees it
        for out in ("a", "b"):
            run_sfm(config(scene, tmp_path / out, match_cache=str(cache), **coarse), progress=False)
    assert caplog.text.count("10 of 10 pairs already matched") == 2


# ---- inputs that used to be dropped or crash ---------------------------------------------------------
def test_names_with_spaces_and_unicode_register(scene, tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    names = ["vue du pont é 0.png", "vue du pont é 1.png", "画像 2.png", "it's #3.png", "a  b;4.png"]
    for k, name in enumerate(names):
        shutil.copy(scene / "images" / f"{k:03d}.png", folder / name)
    summary = run_sfm(config(folder, tmp_path / "o", **{"refine.iterations": 0}), progress=False)
    assert summary["unregistered"] == [] and summary["coarse"]["registered_images"] == 5
    assert summary["verified_pairs"] == 10
    assert not (tmp_path / "o" / "pairs.txt").exists()


def test_skipped_and_duplicate_images_are_listed(scene, tmp_path, caplog):
    folder = tmp_path / "photos"
    folder.mkdir()
    for k in range(4):
        shutil.copy(scene / "images" / f"{k:03d}.png", folder / f"{k:03d}.png")
    shutil.copy(scene / "images" / "001.png", folder / "zz copy.png")
    (folder / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    with caplog.at_level(logging.INFO, logger="dfsfm"):
        summary = run_sfm(config(folder, tmp_path / "o", **{"refine.iterations": 0}), progress=False)
    skipped = {s["name"]: s["reason"] for s in summary["images"]["skipped"]}
    assert skipped.keys() == {"zz copy.png", "broken.jpg"}
    assert skipped["zz copy.png"] == "a byte-identical copy of 001.png"
    assert summary["images"]["total"] == 4 and summary["unregistered"] == []
    on_disk = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert on_disk["images"]["skipped"] == summary["images"]["skipped"]


def test_a_large_image_is_kept_at_full_size_and_said_so(tmp_path, caplog):
    folder = tmp_path / "photos"
    folder.mkdir()
    rng = np.random.default_rng(0)
    cv2.imwrite(str(folder / "big.jpg"), rng.integers(0, 255, (6000, 8000, 3), np.uint8))
    cv2.imwrite(str(folder / "small.jpg"), rng.integers(0, 255, (480, 640, 3), np.uint8))
    with caplog.at_level(logging.INFO, logger="dfsfm"):
        images = resolve_inputs(InputSettings.from_config(helpers.sfm_config(images=str(folder))), progress=False)
    assert images.sizes["big.jpg"] == (8000, 6000)
    assert "1 image(s) are larger than 4000 px (largest 8000x6000" in caplog.text


def test_a_degenerate_model_is_rejected(scene, reference, tmp_path, monkeypatch):
    """4 images 'registered' on a handful of points is no registration: every attempt's model is
    rejected and the run says so, instead of refining it into nothing."""
    real = colmap.map_incremental

    def few_points(*args, **kwargs):
        models = real(*args, **kwargs)
        for rec in models.values():
            for pid in list(rec.point3D_ids())[4:]:
                rec.delete_point3D(pid)
        return models

    monkeypatch.setattr(colmap, "map_incremental", few_points)
    shutil.copytree(reference[1] / "cache", tmp_path / "o" / "cache")
    with pytest.raises(SfMError, match="rejected as degenerate: 5 images on 4 points"):
        run_sfm(config(scene, tmp_path / "o", **{"mapping.attempts": 2, "mapping.fallback": "none"}), progress=False)
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert len(summary["rejected_models"]) == 2 and "error" in summary
    # with the global mapper as the fallback (the default), its model of the same pairs is kept instead
    shutil.copytree(reference[1] / "cache", tmp_path / "g" / "cache")
    summary = run_sfm(config(scene, tmp_path / "g", **{"mapping.attempts": 2, "refine.iterations": 0}), progress=False)
    assert summary["mapping_fallback"]["kept"] and summary["coarse"]["registered_images"] == 5
    assert len(summary["rejected_models"]) == 2


def test_a_failing_pair_is_left_out_not_the_run(scene, reference, tmp_path, monkeypatch, caplog):
    """A matcher or a two-view estimate that raises on one pair costs that pair, not the run."""
    import pycolmap

    from dfsfm.sfm.matchers import XFeatStarMatcher

    real_match, real_estimate = XFeatStarMatcher.match_batch, pycolmap.estimate_two_view_geometry
    bad = cv2.imread(str(scene / "images" / "004.png"))[..., ::-1]

    def match_batch(self, pairs):
        if any(np.array_equal(a, bad) or np.array_equal(b, bad) for a, b in pairs):
            raise RuntimeError("matcher fault on image 004")
        return real_match(self, pairs)

    calls = []

    def estimate(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("two-view fault")
        return real_estimate(*args, **kwargs)

    monkeypatch.setattr(XFeatStarMatcher, "match_batch", match_batch)
    monkeypatch.setattr(pycolmap, "estimate_two_view_geometry", estimate)
    # the pairs' faults alone: no second coarse stage for the image left out (mapping.fallback_matcher,
    # mapping.retry_scales)
    options = {"refine.iterations": 0, "mapping.fallback_matcher": "null", "mapping.retry_scales": "null"}
    with caplog.at_level(logging.INFO, logger="dfsfm"):
        summary = run_sfm(config(scene, tmp_path / "o", **options), progress=False)
    assert caplog.text.count("failed, the pair is left out: RuntimeError: matcher fault") == 4
    assert len(summary["verification_failed"]) == 1 and "two-view fault" in summary["verification_failed"][0][2]
    assert "004.png" in summary["unregistered"] and summary["coarse"]["registered_images"] >= 3
    monkeypatch.undo()  # the failed pairs were not cached: a rerun matches them
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="dfsfm"):
        summary = run_sfm(config(scene, tmp_path / "o", **options), progress=False)
    assert "6 of 10 pairs already matched" in caplog.text and summary["unregistered"] == []


def test_orientation_survives_an_opencv_assertion(scene, monkeypatch):
    from dfsfm.sfm import orientation

    def broken(*args, **kwargs):
        raise cv2.error("OpenCV(4.x) estimator.cpp:418: error: (-215:Assertion failed) !model.empty()")

    monkeypatch.setattr(orientation.cv2, "findFundamentalMat", broken)
    names = [f"{k:03d}.png" for k in range(3)]
    result = orientation.estimate_rotations(
        names, lambda n: cv2.imread(str(scene / "images" / n))[..., ::-1],
        [(names[0], names[1]), (names[1], names[2])],
        orientation.OrientationSettings.from_config(helpers.sfm_config().orientation), progress=False)
    assert result.rotations == {n: 0 for n in names} and result.votes == []


def test_scene_info_with_code_is_refused(tmp_path):
    from dfsfm.data.megadepth import TrackDataError, read_scene_info

    marker = tmp_path / "PWNED"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    np.savez(tmp_path / "evil.npz", image_paths=np.array([Payload()], dtype=object),
             depth_paths=np.array([None], dtype=object), intrinsics=np.array([None], dtype=object),
             poses=np.array([None], dtype=object), pair_infos=np.zeros((0, 3), dtype=object))
    with pytest.raises(TrackDataError, match="not plain data .*posix.system.*refusing"):
        read_scene_info(tmp_path / "evil.npz", tmp_path)
    assert not marker.exists()
