"""eval.py task=tracks: a train.py checkpoint on fresh synthetic track bags."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from dfsfm.eval.benchmark import register_resolvers
from dfsfm.eval.tracks import TrackEvalError, evaluate_tracks, load_refiner
from dfsfm.models.train import train
from test_train import train_config

ROOT = Path(__file__).resolve().parents[1]


def test_checkpoint_roundtrip_and_track_evaluation(tmp_path):
    out = train(train_config(tmp_path, "trainer.max_steps=1", "trainer.val_check_interval=1"))
    ckpt = out["checkpoints"]["last"]
    net = load_refiner(ckpt)
    trained = out["module"].net
    for (k, a), b in zip(trained.state_dict().items(), net.state_dict().values()):
        assert torch.equal(a, b), k
    register_resolvers()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="eval", overrides=[
            "task=tracks", f"tracks.ckpt={ckpt}", f"tracks.root={tmp_path}/track_scenes", "tracks.bags_per_scene=2",
            "tracks.max_tracks=16", "tracks.scene.num_views=4", "tracks.scene.width=160", "tracks.scene.height=120"])
    res = evaluate_tracks(cfg, progress=False)
    assert set(res) == {"textured", "texture_poor"}
    for r in res.values():
        assert 0 < r["before"]["median"] <= 7 * 2 ** 0.5 and r["after"]["observations"] == r["before"]["observations"]


def test_cli_errors(tmp_path):
    res = subprocess.run([sys.executable, str(ROOT / "eval.py"), "task=tracks", f"tracks.ckpt={tmp_path}/none.ckpt",
                          f"output={tmp_path}/o"], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 1 and "no such checkpoint" in res.stderr + res.stdout
    res = subprocess.run([sys.executable, str(ROOT / "eval.py"), "task=magic", f"output={tmp_path}/o"],
                         capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 1 and "task=magic" in res.stderr + res.stdout


def test_real_track_benchmark_on_a_scene_folder(tmp_path):
    """eval.py task=tracks dataset=scene_folder: ground-truth tracks of a calibrated scene folder, both
    protocols, the input / NCC / refiner rows, and the report files."""
    from dfsfm.data.synthetic import SyntheticConfig, generate
    from dfsfm.eval.tracks import run_track_benchmarks, track_report
    from dfsfm.models.checkpoint import save_refiner
    from dfsfm.models.refiner import build_refiner

    scene = generate(SyntheticConfig(out=str(tmp_path / "scenes" / "ring"), seed=5, num_views=5, width=320,
                                     height=240, orbit_arc_deg=100.0, ply=False, megadepth=False), progress=False)
    torch.manual_seed(0)
    net_cfg = {"backbone": "cnn", "dim": 16, "patch": 9, "search": 3}
    ckpt = save_refiner(build_refiner(**net_cfg).state_dict(), net_cfg, tmp_path / "random.pt")
    register_resolvers()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="eval", overrides=[
            "task=tracks", "dataset=scene_folder", f"dataset.root={scene.parent}", "dataset.scenes=[ring]",
            f"tracks.ckpt={ckpt}", "tracks.synthetic=false", f"tracks.real.cache_dir={tmp_path}/cache",
            "tracks.real.rows=[input,ncc,refiner,refiner_search]", f"output={tmp_path}/report"])
    res = run_track_benchmarks(cfg, progress=False)["real"]["ring"]
    assert res["tracks"] >= 10
    fixed, allp = res["reference_fixed"], res["all_perturbed"]
    n = fixed["input"]["observations"]
    assert n == res["observations"] - res["tracks"]  # every query of every track, no reference
    assert all(r["observations"] == n for r in fixed.values())
    assert 1.5 < fixed["input"]["median"] < 4 * 2 ** 0.5  # uniform +-4 px per axis
    # the classical baseline really aligns the textured synthetic views
    assert fixed["ncc"]["median"] < 0.5 * fixed["input"]["median"] and fixed["ncc"]["within_1px"] > 0.5
    # all views perturbed: NCC makes each track consistent (a small reprojection error) while the
    # whole track may stay where the perturbed reference put it
    assert allp["ncc"]["reprojection"]["median"] < allp["input"]["reprojection"]["median"]
    assert allp["input"]["gt"]["observations"] == res["observations"]
    # reference fixed: the refined track's own consistency too, over every observation
    assert fixed["ncc"]["reprojection"]["observations"] == res["observations"]
    assert fixed["ncc"]["reprojection"]["median"] < fixed["input"]["reprojection"]["median"]
    report = (tmp_path / "report" / "tracks.md").read_text()
    assert report == track_report({"real": {"ring": res}})
    assert "| ring | ncc |" in report and "reference fixed: reprojection error" in report
    # a listed scene folder that does not exist is an error naming it
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        bad = compose(config_name="eval", overrides=[
            "task=tracks", "dataset=scene_folder", f"dataset.root={tmp_path}", "dataset.scenes=[nowhere]"])
    with pytest.raises(TrackEvalError, match="nowhere"):
        run_track_benchmarks(bad, progress=False)
