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
    return base, run_perf(eval_config(["task=perf"] + overrides), progress=False)


def test_every_run_is_timed_per_stage_beside_sift(perf):
    base, result = perf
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
    _, result = perf
    table = {(e["scene"], e["pairs_mode"]): e for e in result["table"]}
    e = table[("synthetic6", "exhaustive")]
    assert e["ratio"] == pytest.approx(e["dfsfm_seconds"] / e["sift_seconds"])
    assert 0 < e["coarse_ratio"] < e["ratio"]
    assert e["matching_pairs_per_s"] > 0 and e["refiner_obs_per_s"] > 0 and e["ba_ms_per_1000_obs"] > 0
    assert "matching ~ views^b" in result["fits"] and "refinement ~ observations^b" in result["fits"]
    assert result["machine"]["cores"] >= 1 and result["machine"]["torch_threads"] >= 1
    assert result["machine"]["cpu_auto_precision"] in ("mixed", "float32")
    files = result["files"]
    rows = list(csv.reader(open(files["perf.csv"])))
    assert rows[0][:4] == ["scene", "views", "pairs_mode", "method"] and len(rows) == 5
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
