"""eval.py task=tracks: a train.py checkpoint on fresh synthetic track bags."""

import subprocess
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from dfsfm.eval.benchmark import register_resolvers
from dfsfm.eval.tracks import evaluate_tracks, load_refiner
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
