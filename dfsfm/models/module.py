"""LightningModule training the multi-view refiner on batches of track bags
(`dfsfm.data.megadepth.collate_bags`)."""

from __future__ import annotations

from typing import Any

import lightning as L
import torch

from .refiner import MultiViewRefiner, refinement_loss


def track_errors(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> dict[str, torch.Tensor]:
    """Mean / median error (px) and fraction within 1 px over the valid query views."""
    err = torch.linalg.norm(pred[:, 1:] - gt[:, 1:], dim=-1)[valid[:, 1:]]
    if err.numel() == 0:
        z = gt.new_zeros(())
        return {"mean": z, "median": z, "within_1px": z}
    return {"mean": err.mean(), "median": err.median(), "within_1px": (err < 1).float().mean()}


class RefinerModule(L.LightningModule):
    """Trains `net` with AdamW, separate learning rates for the backbone and the attention/head
    (the paper: 2e-4 and 4e-4); the scheduler is a partial from config."""

    def __init__(self, net: MultiViewRefiner, lr_backbone: float = 2e-4, lr_attention: float = 4e-4,
                 weight_decay: float = 1e-4, scheduler: Any = None, heatmap_every: int = 200):
        super().__init__()
        self.net = net
        self.save_hyperparameters(ignore=["net", "scheduler"])
        self.scheduler_factory = scheduler

    def forward(self, batch: dict):
        if "patches" in batch:  # feature patches of a frozen backbone, from a cache
            return self.net.match(batch["patches"], batch["coarse"], batch["valid"])
        feats = self.net.features(batch["images"])
        return self.net(feats, batch["index"], batch["coarse"], batch["valid"])

    def _step(self, batch: dict, stage: str):
        out = self(batch)
        loss = refinement_loss(out, batch["gt"], batch["valid"])
        n = int(batch["valid"][:, 1:].sum())
        self.log(f"{stage}/loss", loss, prog_bar=True, batch_size=max(n, 1))
        for name, pred in (("before", batch["coarse"]), ("after", out.locations)):
            for k, v in track_errors(pred, batch["gt"], batch["valid"]).items():
                self.log(f"{stage}/{name}_{k}", v, prog_bar=(stage == "val" and k == "median" and name == "after"),
                         batch_size=max(n, 1))
        return loss, out

    def training_step(self, batch, batch_idx):
        loss, out = self._step(batch, "train")
        every = self.hparams.heatmap_every
        if every and self.global_step % every == 0:
            self._log_heatmaps(out)
        return loss

    def validation_step(self, batch, batch_idx):
        self._step(batch, "val")

    def _log_heatmaps(self, out) -> None:
        exp = getattr(self.logger, "experiment", None)
        if exp is None or not hasattr(exp, "add_images"):
            return
        heat = out.heatmaps[:4, 1:2].detach().float()  # first query view of 4 tracks
        heat = heat / heat.amax(dim=(-1, -2), keepdim=True).clamp_min(1e-8)
        exp.add_images("train/heatmaps", heat, self.global_step)

    def configure_optimizers(self):
        backbone = [p for p in self.net.backbone.parameters() if p.requires_grad]
        ids = {id(p) for p in self.net.backbone.parameters()}
        rest = [p for p in self.net.parameters() if id(p) not in ids and p.requires_grad]
        opt = torch.optim.AdamW([{"params": backbone, "lr": self.hparams.lr_backbone},
                                 {"params": rest, "lr": self.hparams.lr_attention}],
                                weight_decay=self.hparams.weight_decay)
        if self.scheduler_factory is None:
            return opt
        return {"optimizer": opt, "lr_scheduler": {"scheduler": self.scheduler_factory(optimizer=opt),
                                                   "interval": "step"}}
