"""The training task: `train(cfg)` builds data, model and trainer from config and fits."""

from __future__ import annotations

import logging
from pathlib import Path

import lightning as L
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger("dfsfm")


def train(cfg: DictConfig) -> dict:
    """Fit the refiner; returns final metrics and checkpoint paths. `cfg.ckpt_path` resumes."""
    L.seed_everything(cfg.seed, workers=True)
    if cfg.get("num_threads"):
        torch.set_num_threads(int(cfg.num_threads))
    datamodule = instantiate(cfg.data)
    module = instantiate(cfg.model)
    # the network's configuration travels in the checkpoint, so that it can be rebuilt from the file
    module.hparams["net_config"] = OmegaConf.to_container(cfg.model.net, resolve=True)
    if cfg.get("init_from"):  # fine-tuning: start from a checkpoint's weights (ckpt_path resumes a run instead)
        from .checkpoint import init_weights

        fresh = init_weights(module.net, cfg.init_from)
        log.info("weights from %s%s", cfg.init_from,
                 f"; initialised afresh: {len(fresh)} tensors ({', '.join(fresh[:3])}, ...)" if fresh else "")
    if hasattr(datamodule, "attach_network"):  # cached features are computed by the network's backbone
        datamodule.attach_network(module.net)
    out = Path(str(cfg.output))
    callbacks = [instantiate(c) for c in cfg.callbacks.values()] if cfg.get("callbacks") else []
    logger = instantiate(cfg.logger) if cfg.get("logger") else False
    trainer: L.Trainer = instantiate(cfg.trainer, callbacks=callbacks, logger=logger,
                                     default_root_dir=str(out))
    ckpt = cfg.get("ckpt_path")
    if ckpt and not Path(str(ckpt)).is_file():
        raise FileNotFoundError(f"ckpt_path={ckpt}: no such checkpoint to resume from")
    trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
    paths = {}
    for cb in callbacks:
        if isinstance(cb, L.pytorch.callbacks.ModelCheckpoint):
            paths["best"] = cb.best_model_path
            paths["last"] = cb.last_model_path
    log.info("final metrics: %s", metrics)
    return {"metrics": metrics, "checkpoints": paths, "trainer": trainer, "module": module}
