"""`eval.py task=perf`: dfsfm and COLMAP SIFT timed side by side on a tiny scaling series."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from test_eval import eval_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def perf(tmp_path_factory):
    from dfsfm.eval.perf import run_perf

    base = tmp_path_factory.mktemp("perf")
    overrides = [f"output={base}/out", f"perf.cache_dir={base}/scenes", "perf.synthetic.views=[5,6]",
                 "perf.synthetic.pairs=[exhaustive]", "perf.repeats=1",
                 "perf.synthetic.options={seed: 0, width: 640, height: 480, orbit_arc_deg: 100.0}",
                 "perf.methods.dfsfm=['quantization.r=4','refine.iterations=1','refine.refiner=ncc','report=false','orientation.mode=upright']",
                 "perf.methods.sift=['matcher=sift','refine.iterations=0','report=false']"]
    return base, run_perf(eval_config(["task=perf"] + overrides), progress=False), overrides


def test_every_run_is_timed_per_stage_beside_sift(perf):
    base, result, _ = perf
    rows = result["rows"]
    assert len(rows) == 2 * 2  # 2 sizes x 2 methods
    assert all(r["status"] == "ok" for r in rows), [r["error"] for r in rows]
    dfsfm = [r for r in rows if r["method"] == "dfsfm"]
    for r in dfsfm:
        assert {"matching", "verification", "mapping", "refine_iter0"} <= set(r["stages"])
        assert r["peak_memory_mb"] > 0 and r["refined_observations"] > 0
        assert {"refiner", "bundle_adjustment", "topology_adjustment"} <= set(r["refinement_parts"])
        assert r["wall_seconds"] >= r["coarse_seconds"] + r["refinement_seconds"] - 1e-6
    # the runs start cold: none reused a match cache
    assert all(r["stages"]["matching"] > 0 for r in dfsfm)
    assert [r["pairs"] for r in dfsfm] == [10, 15] and all(r["registered"] >= r["views"] - 1 for r in dfsfm)


def test_table_ratios_fits_and_files(perf):
    _, result, _ = perf
    table = {(e["scene"], e["pairs_mode"]): e for e in result["table"]}
    e = table[("synthetic6", "exhaustive")]
    assert e["ratio"] == pytest.approx(e["dfsfm_seconds"] / e["sift_seconds"])
    assert 0 < e["coarse_ratio"] < e["ratio"]
    assert e["matching_pairs_per_s"] > 0 and e["refiner_obs_per_s"] > 0 and e["ba_ms_per_1000_obs"] > 0
    # bundle adjustment's resident memory per observation (sampled: a short adjustment may show none)
    assert 0 <= e["ba_bytes_per_obs"] < 2 ** 20 and not e["sift_failed"]
    assert "matching ~ views^b" in result["fits"] and "refinement ~ observations^b" in result["fits"]
    assert result["machine"]["cores"] >= 1 and result["machine"]["torch_threads"] >= 1
    assert result["machine"]["cpu_auto_precision"] in ("mixed", "float32")
    files = result["files"]
    rows = list(csv.reader(open(files["perf.csv"])))
    assert rows[0][:4] == ["scene", "views", "pairs_mode", "method"] and len(rows) == 5
    assert "ba_bytes_per_observation" in rows[0]
    md = Path(files["perf.md"]).read_text()
    assert "dfsfm/sift" in md and "machine:" in md and "growth over the synthetic series" in md
    assert json.loads(Path(files["perf.json"]).read_text())["table"] == result["table"]
    assert Path(files["perf.png"]).stat().st_size > 10000


def test_bad_perf_options_exit_nonzero(tmp_path):
    res = subprocess.run([sys.executable, str(ROOT / "eval.py"), "task=perf", "perf.repeats=0",
                          f"output={tmp_path}/o"], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 1 and "perf.repeats=0 must be >= 1" in res.stderr + res.stdout
    res = subprocess.run([sys.executable, str(ROOT / "eval.py"), "task=perf", "perf.synthetic.views=[]",
                          f"perf.scenes=[{tmp_path}/none]", f"output={tmp_path}/o"],
                         capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 1 and "is not a folder of images" in res.stderr + res.stdout


def test_a_failed_reference_is_timed_and_marked():
    from dfsfm.eval.perf import perf_markdown, summarize

    def row(method, status, seconds):
        return {"scene": "poor", "pairs_mode": "exhaustive", "views": 4, "method": method, "status": status,
                "wall_seconds": seconds, "coarse_seconds": seconds / 2, "stages": {"matching": 1.0}, "pairs": 6,
                "refined_observations": 100, "refinement_parts": {"refiner": 0.5, "bundle_adjustment": 0.1},
                "refinement_seconds": 1.0, "peak_memory_mb": 10.0, "registered": 4, "ba_bytes_per_observation": 500.0}

    rows = [row("dfsfm", "ok", 12.0), row("sift", "failed", 2.0), row("sift", "failed", 4.0)]
    (e,) = summarize(rows, ["dfsfm", "sift"])
    assert e["sift_failed"] and not e["dfsfm_failed"] and e["sift_seconds"] == 3.0
    assert e["ratio"] == pytest.approx(4.0) and e["ba_bytes_per_obs"] == 500.0
    md = perf_markdown({"table": [e], "machine": {"cpu": "x", "cores": 2, "torch": "t", "torch_threads": 2,
                                                  "cuda": None}, "fits": {}}, ["dfsfm", "sift"])
    assert "3.0 (fails)" in md and "| 4.00 |" in md
    # a failed first method gets no ratio
    (e,) = summarize([row("dfsfm", "failed", 12.0), row("sift", "ok", 2.0)], ["dfsfm", "sift"])
    assert e["dfsfm_failed"] and "ratio" not in e


def test_peak_memory_sees_a_transient_allocation():
    import time

    import numpy as np

    from dfsfm.sfm.stages import PeakMemory, StageLog

    with PeakMemory(0.005) as memory:
        block = np.ones(200 * 2 ** 20 // 8)  # 200 MB, touched, held while the sampler runs
        time.sleep(0.1)
        del block
    assert memory.added >= 150 * 2 ** 20 and memory.peak >= memory.start and memory.used == "sampled"
    log = StageLog()
    with pytest.raises(ValueError):
        with log.stage("broken"):
            raise ValueError("x")
    assert log.stages["broken"]["seconds"] >= 0 and log.stages["broken"]["peak_memory_mb"] > 0


def test_kernel_peak_sees_an_allocation_made_while_the_gil_is_held():
    import numpy as np

    from dfsfm.sfm.stages import PeakMemory

    with PeakMemory(0.05, kernel_peak=True) as memory:
        total = float(np.ones(200 * 2 ** 20 // 8).sum())  # allocated, filled, summed, freed in one call
    if memory.used != "kernel":
        pytest.skip("no glibc malloc_trim or /proc/self/clear_refs here")
    assert total == 200 * 2 ** 20 // 8 and memory.added >= 150 * 2 ** 20


def test_resume_keeps_finished_rows_and_reruns_a_changed_config(perf):
    from dfsfm.eval.perf import ROW_FILE, run_key, run_perf

    base, result, overrides = perf
    runs = sorted((base / "out" / "perf" / "runs").glob(f"*/*/r0/{ROW_FILE}"))
    assert len(runs) == 4
    stamps = {r: (r.parent / "summary.json").stat().st_mtime_ns for r in runs}
    again = run_perf(eval_config(["task=perf", "perf.resume=true"] + overrides), progress=False)
    assert [r["wall_seconds"] for r in again["rows"]] == [r["wall_seconds"] for r in result["rows"]]
    assert again["table"] == result["table"]
    assert stamps == {r: (r.parent / "summary.json").stat().st_mtime_ns for r in runs}  # nothing ran
    # a row is kept only for the same config
    cfg = eval_config(["task=perf"] + overrides)
    a, b = cfg.copy(), cfg.copy()
    a.perf.repeats = 2  # the evaluation's own options are not the run's
    assert run_key(a) == run_key(cfg)
    b.num_threads = 7
    assert run_key(b) != run_key(cfg)


def test_refinement_iterations_and_their_linear_fit(perf):
    from dfsfm.eval.perf import _finished_row, iteration_fit, refinement_iterations

    base, result, _ = perf
    for r in (r for r in result["rows"] if r["method"] == "dfsfm"):
        (obs, seconds), = r["refinement_iterations"]  # refine.iterations=1
        assert obs == r["refined_observations"] and 0 < seconds <= r["refinement_seconds"]
    summary = {"refinement": [{"refined_observations": 5000, "seconds": 9.0,
                               "seconds_by_part": {"features": 4.0, "principal_point": 1.0, "refiner": 2.0}}]}
    assert refinement_iterations(summary) == [[5000, 4.0]]
    fit = iteration_fit([(o, 0.0005 * o + 2.0) for o in (2000, 10000, 50000)] + [(10, 9.0)])
    assert fit["refinement iteration ms per observation"] == pytest.approx(0.5)
    assert fit["refinement iteration intercept s"] == pytest.approx(2.0) and fit["refinement iteration R2"] == 1.0
    assert fit["refinement iterations fitted"] == 3 and iteration_fit([(5000, 1.0)]) == {}
    # a row saved before the field existed gets it from the run's summary.json
    run = next((base / "out" / "perf" / "runs").glob("*/dfsfm/r0"))
    saved = json.loads((run / "perf_row.json").read_text())
    want = saved["row"].pop("refinement_iterations")
    (run / "perf_row.json").write_text(json.dumps(saved))
    assert _finished_row(run, saved["key"])["refinement_iterations"] == want


def test_rendered_scenes_join_the_harness_with_their_own_options(tmp_path):
    from dfsfm.eval.benchmark import EvalError
    from dfsfm.eval.perf import perf_scenes
    from dfsfm.data.images import list_images
    from PIL import Image

    over = ["task=perf", f"perf.cache_dir={tmp_path}", "perf.synthetic.views=[]",
            "+perf.rendered.big={seed: 0, num_views: 3, width: 200, height: 150, supersample: 1}"]
    (scene,) = perf_scenes(eval_config(over), progress=False)
    assert scene["name"] == "big" and scene["views"] == 3 and scene["pairs"] == "exhaustive"
    images = list_images(Path(scene["folder"]) / "images")
    assert len(images) == 3 and Image.open(images[0]).size == (200, 150)
    # the experiment's collection is the 25-view 6 MP one
    cfg = eval_config(["experiment=perf_highres"])
    assert cfg.task == "perf" and list(cfg.perf.synthetic.views) == []
    big = cfg.perf.rendered.highres25
    assert (big.num_views, big.width, big.height) == (25, 3072, 2048)
    with pytest.raises(EvalError, match="perf.rendered.bad: give the generator's options"):
        perf_scenes(eval_config(over[:3] + ["+perf.rendered.bad={width: 200}"]), progress=False)
    with pytest.raises(EvalError, match="perf.rendered.worse: .*num_views"):
        perf_scenes(eval_config(over[:3] + ["+perf.rendered.worse={num_views: 1}"]), progress=False)
