"""The benchmark task `evaluate(cfg)` and `eval.py` end to end on a tiny synthetic scene."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from dfsfm.eval.benchmark import EvalError, evaluate, method_config, register_resolvers
from dfsfm.eval.datasets import DatasetError

ROOT = Path(__file__).resolve().parents[1]
# 5 views at 320x240: small enough for 2 cores; r=4 because 8 px cells are too coarse at this size.
TINY = ["dataset.scenes.textured.num_views=5", "dataset.scenes.textured.width=320",
        "dataset.scenes.textured.height=240", "~dataset.scenes.texture_poor", "quantization.r=4"]


def eval_config(overrides):
    register_resolvers()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="eval", overrides=list(overrides))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    base = tmp_path_factory.mktemp("eval")
    overrides = TINY + [f"dataset.cache_dir={base}/scenes", f"benchmark.runs_dir={base}/runs",
                        f"output={base}/report", "benchmark.pair_recall=[1,4]"]
    results = evaluate(eval_config(overrides), progress=False)
    return base, overrides, results


def test_evaluate_tiny_synthetic(tiny):
    base, _, results = tiny
    (row,) = results["units"]
    assert row["method"] == "dfsfm" and row["id"] == "textured" and row["status"] == "ok"
    assert row["registered"] >= 3 and row["points"] > 20
    assert 0 <= row["focal_error_pct"] < 100  # the recovered focal against the scene's intrinsics
    auc = row["auc"]
    assert list(auc) == ["1.0", "3.0", "5.0", "10.0", "20.0"]
    assert 0 < auc["20.0"] <= 100 and auc["1.0"] <= auc["5.0"] <= auc["20.0"]
    # unregistered images cap the AUC at the share of pairs between registered images
    n, r = row["images"], row["registered"]
    assert auc["20.0"] <= 100 * (r * (r - 1)) / (n * (n - 1)) + 1e-9
    tri = row["triangulation"]
    assert tri["relative"] and tri["scale"] > 1.0  # fractions of the GT cloud's extent, in metres
    assert 0 < tri["accuracy"]["0.01"] <= 100 and 0 < tri["completeness"]["0.01"] <= 100
    assert tri["accuracy"]["0.002"] <= tri["accuracy"]["0.005"] <= tri["accuracy"]["0.01"]
    assert row["seconds"]["matching"] > 0 and row["seconds_total"] >= row["seconds"]["matching"]
    assert row["seconds"]["refine_iter1"] > 0
    # the metric per refinement iteration: the coarse model, then each iteration; the last is the model
    assert [it["iteration"] for it in row["per_iteration"]] == [0, 1, 2]
    assert row["per_iteration"][-1]["auc"] == auc
    # the models' tracks against the scene's depth maps, per iteration
    rep = [it["true_camera_reprojection"] for it in row["per_iteration"]]
    assert rep[-1]["median_px"] < rep[0]["median_px"]  # and with the true cameras, more consistent
    obs = [it["observations"] for it in row["per_iteration"]]
    assert all(o["queries"] > 0 and 0 <= o["wrong"] <= 1 for o in obs)
    assert obs[-1]["median_px"] < obs[0]["median_px"]  # refinement brings tracks closer to the truth
    # the refiner's uncertainty against the true errors: per iteration, by sigma quantile; the
    # observations it is least sure of are the worst placed
    unc = row["uncertainty"]
    assert [u["iteration"] for u in unc] == [0, 1]
    bins = unc[0]["bins"]
    assert [b["quantiles"][0] for b in bins] == [0.0, 0.5, 0.75, 0.9, 0.95]
    assert sum(b["observations"] for b in bins) == unc[0]["observations"] > 0
    assert bins[-1]["median_error_px"] > bins[0]["median_error_px"]
    # retrieval pairs against the pairs the model uses: all 4 neighbours select every pair
    pr = row["pair_recall"]
    assert pr["images"] == 5 and pr["used_pairs"] > 0
    assert pr["top_k"][4] == {"recall": 1.0, "selected": 1.0, "missed": []}
    assert pr["top_k"][1]["selected"] < 1.0 and 0 <= pr["top_k"][1]["recall"] <= 1.0
    # the run's verified pairs graded by the true poses: on a textured render the strong ones are
    # right (the widest pair, few inliers, may not be)
    vp = row["verified_pairs"]
    assert vp["right"] >= 8 and vp["right"] + vp["wrong"] <= 10 and vp["wrong_inlier_share"] < 0.1
    report = base / "report"
    scene = json.loads((report / "scenes" / "dfsfm" / "textured.json").read_text())
    assert scene["auc"] == auc and scene["run_dir"] == row["run_dir"]
    md = (report / "summary.md").read_text()
    assert "| dfsfm | 1 | 0 |" in md and "AUC@5°" in md and "acc@0.5%" in md and "focal err. %" in md
    assert "per refinement iteration" in md and "| dfsfm | 2 |" in md
    assert "tracks against true depth" in md and "| textured | dfsfm | 2 |" in md
    assert "triangulated with the true cameras" in md
    assert "retrieval pairs" in md and "| dfsfm | **all** |" in md
    assert "refiner's uncertainty against the true error" in md and "| textured | dfsfm | 0 | 95-100 % |" in md
    assert (report / "auc_vs_iteration.png").stat().st_size > 1000
    rows = list(csv.reader((report / "per_scene.csv").open()))
    assert rows[0][:3] == ["method", "scene", "bag"] and len(rows) == 2
    assert rows[1][rows[0].index("verified_pairs_wrong")] == str(vp["wrong"])
    assert "wrong pairs" in md and f"| {vp['wrong']}/{vp['right'] + vp['wrong']} |" in md  # wrong / verified
    assert (report / "summary.csv").is_file() and (report / "auc_vs_threshold.png").stat().st_size > 1000
    assert json.loads((report / "results.json").read_text())["summary"]["dfsfm"]["units"] == 1


def test_the_benchmark_report_renders_in_a_browser(tiny):
    import helpers

    base, _, results = tiny
    page = base / "report" / "report.html"
    assert results["files"]["report.html"] == str(page)
    state = helpers.open_in_browser(page)
    assert state["errors"] == [] and state["plots"] == state["rendered"] == 2  # AUC vs threshold, vs iteration
    html = page.read_text()
    run_report = Path(results["units"][0]["run_dir"]) / "report.html"
    assert run_report.is_file() and 'href="../runs/' in html and ">run report</a>" in html
    assert "Per refinement iteration" in html and "textured" in html


def test_rerun_reuses_finished_runs_and_config_changes_rerun(tiny, tmp_path):
    base, overrides, first = tiny
    again = evaluate(eval_config(overrides + [f"output={tmp_path}/r2"]), progress=False)
    (row,) = again["units"]
    assert row["cached"] and row["run_dir"] == first["units"][0]["run_dir"]
    assert row["auc"] == first["units"][0]["auc"]
    other = eval_config(overrides + ["verification.min_num_inliers=16"])
    from dfsfm.eval.benchmark import run_key
    from dfsfm.eval.datasets import load_units
    (unit,) = load_units(other.dataset, progress=False)
    assert run_key(method_config(other, []), unit)[:12] not in row["run_dir"]
    assert run_key(method_config(eval_config(overrides), []), unit)[:12] in row["run_dir"]
    shared = eval_config(overrides + [f"match_cache={tmp_path}/matches"])  # where matches are kept: same run
    assert run_key(method_config(shared, []), unit)[:12] in row["run_dir"]
    on_ray = eval_config(overrides + ["engine=ray", "engine.num_workers=2"])  # the same model on a cluster
    assert run_key(method_config(on_ray, []), unit)[:12] in row["run_dir"]
    with pytest.raises(EvalError, match="benchmark.only: 'kitchen' is not a scene or bag"):
        evaluate(eval_config(overrides + ["benchmark.only=kitchen"]), progress=False)


def test_method_overrides():
    cfg = eval_config([])
    sift = method_config(cfg, ["matcher=sift", "quantization.r=2"])
    assert sift.matcher.name == "sift" and sift.quantization.r == 2 and cfg.matcher.name == "xfeat_star"
    with pytest.raises(EvalError, match="no option 'quantisation.r'"):
        method_config(cfg, ["quantisation.r=2"], method="typo")
    with pytest.raises(EvalError, match="matcher=nope.*choices"):
        method_config(cfg, ["matcher=nope"])
    with pytest.raises(EvalError, match=r"methods.bad: refine.iterations=-1"):
        evaluate(eval_config(["methods=baselines", "+methods.bad=['refine.iterations=-1']"]), progress=False)


def test_experiment_configs_compose():
    exp = eval_config(["experiment=ablation_quantization"])
    assert exp.dataset.name == "eth3d" and list(exp.methods) == ["r8", "r4", "r2"]
    assert [method_config(exp, v).quantization.r for v in exp.methods.values()] == [8, 4, 2]
    assert eval_config(["experiment=ablation_quantization", "dataset=synthetic"]).dataset.name == "synthetic"
    iters = eval_config(["experiment=ablation_iterations"])
    assert [method_config(iters, v).refine.iterations for v in iters.methods.values()] == [0, 1, 2, 3]
    design = eval_config(["experiment=ablation_refinement"])
    cfgs = {k: method_config(design, v) for k, v in design.methods.items()}
    assert not cfgs["no_refiner"].refine.refiner and cfgs["no_search"].refine.search == 1
    assert not cfgs["no_topology"].refine.topology and cfgs["views4"].refine.max_views == 4
    base = eval_config(["experiment=baselines"])
    assert list(base.methods) == ["sift", "aliked_lightglue", "dfsfm_unquantized", "dfsfm_coarse", "dfsfm_ncc",
                                  "dfsfm_refined"]
    raw = method_config(base, base.methods.dfsfm_unquantized)
    assert raw.quantization.r == 0 and raw.refine.iterations == 0
    assert method_config(base, base.methods.dfsfm_ncc).refine.refiner == "ncc"
    for name in ("scene_folder", "texture_poor", "eth3d", "imc", "synthetic", "hard"):
        assert eval_config([f"dataset={name}"]).dataset.name == name


def test_the_hard_scene_benchmark_composes_into_valid_scenes():
    """experiment=hard_scenes: every scene is a valid generator configuration of its kind, and the
    peers are the detector-based methods with the global mapper among them."""
    from dataclasses import replace

    from omegaconf import OmegaConf

    from dfsfm.data.synthetic import SyntheticConfig, validate

    hard = eval_config(["experiment=hard_scenes"])
    assert list(hard.methods) == ["dfsfm", "dfsfm_unquantized", "sift", "sift_global", "aliked_lightglue"]
    assert method_config(hard, hard.methods.sift_global).mapping.mapper == "global"
    assert not hard.camera.known_intrinsics
    scenes = {k: SyntheticConfig(out="x", **OmegaConf.to_container(v)) for k, v in hard.dataset.scenes.items()}
    for sc in scenes.values():
        validate(sc)
    assert {s.seed for k, s in scenes.items() if k.startswith("texture_poor_ring")} == {0, 1, 2}
    low = [s for k, s in scenes.items() if k.startswith("low_texture_ring")]
    assert {s.seed for s in low} == set(range(10)) and all(s.grain > 0 and s.texture == "texture_poor" for s in low)
    assert scenes["shiny"].specular > 0 and scenes["long_lens"].fov_deg < 6
    assert scenes["few_views"].num_views == 4 and scenes["decentred"].principal_dx != 0
    assert replace(scenes["textured"], out="y") == replace(SyntheticConfig(out="y", **OmegaConf.to_container(
        eval_config([]).dataset.scenes.textured)))  # the no-regression row is the embedded textured scene


def test_bad_dataset_inputs(tmp_path):
    with pytest.raises(DatasetError, match="dataset.root is not set"):
        evaluate(eval_config(["dataset=eth3d"]), progress=False)
    with pytest.raises(DatasetError, match=f"dataset.root={tmp_path}/none: no such folder"):
        evaluate(eval_config(["dataset=scene_folder", f"dataset.root={tmp_path}/none"]), progress=False)


def run_cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, str(ROOT / "eval.py"), *args], capture_output=True, text=True, cwd=cwd)


def test_cli_errors_exit_nonzero(tmp_path):
    res = run_cli("dataset=nope", f"output={tmp_path}/o")
    assert res.returncode != 0 and "nope" in res.stderr
    res = run_cli("dataset=scene_folder", f"dataset.root={tmp_path}/missing", f"output={tmp_path}/o",
                  cwd=tmp_path)  # groups are found from any working directory
    assert res.returncode == 1 and f"dataset.root={tmp_path}/missing: no such folder" in res.stdout + res.stderr


def test_multirun_two_values(tiny, tmp_path):
    base, _, _ = tiny
    scene = base / "scenes" / "textured"
    # XFeat* alone at the sweep's r (no second matcher or scales retry where r = 4 leaves a view out)
    res = run_cli("-m", "quantization.r=8,4", "refine.iterations=0", "mapping.fallback_matcher=null",
                  "mapping.retry_scales=null",
                  "dataset=scene_folder",
                  f"dataset.root={scene}", f"benchmark.runs_dir={tmp_path}/runs", f"output={tmp_path}/out",
                  "benchmark.plots=false")
    assert res.returncode == 0, res.stderr[-3000:]
    rs = []
    for job in ("0", "1"):
        results = json.loads((tmp_path / "out" / "multirun" / job / "results.json").read_text())
        (row,) = results["units"]
        summary = json.loads((Path(row["run_dir"]) / "summary.json").read_text())
        rs.append(summary["matches"]["quantization_r"])
        assert "| dfsfm |" in (tmp_path / "out" / "multirun" / job / "summary.md").read_text()
    assert rs == [8, 4]
    assert "| dfsfm |" in res.stdout
