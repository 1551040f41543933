"""The training task: fast_dev_run on the synthetic datamodule, resume, experiment configs."""

from pathlib import Path

import lightning as L
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from dfsfm.data.megadepth import collate_bags
from dfsfm.models.checkpoint import CheckpointError, init_weights, save_refiner
from dfsfm.models.module import RefinerModule, track_errors
from dfsfm.models.refiner import build_refiner
from dfsfm.models.train import train

ROOT = Path(__file__).resolve().parents[1]


def train_config(tmp_path, *overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="train", overrides=[
            "experiment=smoke", f"output={tmp_path}/run", f"data.synthetic.root={tmp_path.parent}/scenes",
            "data.bags_per_scene=3", "data.val_bags_per_scene=1", "data.max_tracks=16",
            "data.synthetic.num_views=4", "data.synthetic.width=160", "data.synthetic.height=120",
            "model.net.dim=16", "model.heatmap_every=1", *overrides])


def test_fast_dev_run_on_synthetic_datamodule(tmp_path):
    out = train(train_config(tmp_path, "+trainer.fast_dev_run=true"))
    assert "train/loss" in out["metrics"] and "val/after_median" in out["metrics"]
    assert out["metrics"]["train/before_median"] > 0


def test_resume_from_checkpoint(tmp_path):
    first = train(train_config(tmp_path, "trainer.max_steps=2", "trainer.val_check_interval=2"))
    last = first["checkpoints"]["last"]
    assert Path(last).is_file()
    second = train(train_config(tmp_path, "trainer.max_steps=4", "trainer.val_check_interval=2",
                                f"ckpt_path={last}", f"output={tmp_path}/run2"))
    assert second["trainer"].global_step == 4
    assert (tmp_path / "run" / "tensorboard").is_dir()
    with pytest.raises(FileNotFoundError, match="ckpt_path"):
        train(train_config(tmp_path, f"ckpt_path={tmp_path}/nope.ckpt"))
    # fine-tuning starts from the weights only: a new run at step 0
    tuned = train(train_config(tmp_path, "+trainer.fast_dev_run=true", f"init_from={last}", f"output={tmp_path}/run3"))
    assert tuned["trainer"].global_step == 1
    with pytest.raises(CheckpointError, match="init_from"):
        train(train_config(tmp_path, f"init_from={tmp_path}/nope.pt"))


def test_init_from_keeps_the_trained_weights_and_starts_added_parts_afresh(tmp_path):
    cfg = dict(backbone="cnn", dim=16, patch=9, search=1, use_transformer=False)
    torch.manual_seed(0)
    trained = build_refiner(**cfg)
    path = save_refiner(trained.state_dict(), cfg, tmp_path / "r.pt")
    torch.manual_seed(1)
    net = build_refiner(**{**cfg, "use_transformer": True})
    fresh = init_weights(net, path)
    assert fresh and all(k.startswith("transformer.") for k in fresh)
    for k, v in trained.state_dict().items():
        assert torch.equal(net.state_dict()[k], v), k
    with pytest.raises(CheckpointError, match="another shape"):
        init_weights(build_refiner(**{**cfg, "dim": 32}), path)


def test_every_experiment_builds_its_model(tmp_path):
    for exp in ("smoke", "megadepth"):
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            cfg = compose(config_name="train", overrides=[f"experiment={exp}", f"output={tmp_path}"])
        module = instantiate(cfg.model)
        assert isinstance(module, RefinerModule)
        if cfg.trainer.accelerator == "cpu" or torch.cuda.is_available():
            assert instantiate(cfg.trainer, logger=False, callbacks=[], default_root_dir=str(tmp_path)) is not None
        if exp == "megadepth":
            assert cfg.model.net.backbone == "disk" and cfg.data.batch_size == 8
            assert cfg.trainer.strategy == "ddp"


def test_collate_pads_views_and_offsets_images():
    a = {"images": torch.zeros(3, 3, 10, 12), "gt": torch.zeros(4, 3, 2), "coarse": torch.zeros(4, 3, 2),
         "valid": torch.ones(4, 3, dtype=torch.bool)}
    b = {"images": torch.zeros(2, 3, 8, 14), "gt": torch.ones(5, 2, 2), "coarse": torch.ones(5, 2, 2),
         "valid": torch.ones(5, 2, dtype=torch.bool)}
    batch = collate_bags([a, b])
    assert batch["images"].shape == (5, 3, 10, 14)
    assert batch["index"].shape == (9, 3) and batch["index"][4:, :2].tolist() == [[3, 4]] * 5
    assert not batch["valid"][4:, 2].any()
    errs = track_errors(batch["gt"] + 0.5, batch["gt"], batch["valid"])
    assert abs(errs["median"].item() - 2 ** 0.5 / 2) < 1e-6 and errs["within_1px"].item() == 1.0
