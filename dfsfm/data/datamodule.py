"""LightningDataModule of track bags: real MegaDepth scene_info files or generated synthetic scenes.

`train` / `val` list scene sources: `{npz: path, root: folder}` entries, or a folder of scene_info
files (`{scene_info_dir: ..., root: ...}`, minus `exclude`). `synthetic` generates scenes (cached
by configuration) and uses their MegaDepth-style output: seeds for train and val are disjoint.
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader

from ..models.module import collate_bags
from .megadepth import EXCLUDED_SCENES, SceneInfo, TrackBagDataset, TrackDataError, read_scene_info


def _scene_sources(spec) -> list[SceneInfo]:
    out = []
    for s in spec or []:
        s = OmegaConf.to_container(s, resolve=True) if isinstance(s, DictConfig) else dict(s)
        if "scene_info_dir" in s:
            folder = Path(s["scene_info_dir"])
            if not folder.is_dir():
                raise TrackDataError(f"data scene_info_dir={folder}: no such folder")
            exclude = set(s.get("exclude", EXCLUDED_SCENES))
            for npz in sorted(folder.glob("*.npz")):
                if not any(npz.stem.startswith(e) for e in exclude):
                    out.append(read_scene_info(npz, s["root"]))
        else:
            out.append(read_scene_info(s["npz"], s["root"]))
    return out


def synthetic_sources(root: str | Path, seeds: list[int], variants: list[str], **scene) -> list[SceneInfo]:
    from .synthetic import SyntheticConfig, generate

    import hashlib
    import json

    tag = hashlib.sha1(json.dumps(scene, sort_keys=True).encode()).hexdigest()[:8]  # scene options
    infos = []
    for texture in variants:
        for seed in seeds:
            out = Path(root) / f"{texture}_{seed}_{tag}"
            generate(SyntheticConfig(out=str(out), seed=int(seed), texture=texture, ply=False, overwrite=True,
                                     **scene),
                     progress=False)
            npz = next((out / "megadepth" / "scene_info").glob("*.npz"))
            infos.append(read_scene_info(npz, out / "megadepth"))
    return infos


class TrackBagDataModule(L.LightningDataModule):
    def __init__(self, train=None, val=None, synthetic=None, bags_per_scene: int = 100,
                 val_bags_per_scene: int = 10, batch_size: int = 2, num_workers: int = 0, seed: int = 0,
                 max_views: int = 6, max_edge: int = 840, max_tracks: int = 256, grid_step: int = 8,
                 perturbation: float = 7.0, covisibility: str = "auto"):
        super().__init__()
        self.spec = {"train": train, "val": val, "synthetic": synthetic}
        self.opts = dict(max_views=max_views, max_edge=max_edge, max_tracks=max_tracks,
                         grid_step=grid_step, perturbation=perturbation, covisibility=covisibility)
        self.bags = {"train": bags_per_scene, "val": val_bags_per_scene}
        self.batch_size, self.num_workers, self.seed = batch_size, num_workers, seed
        self.datasets: dict[str, TrackBagDataset] = {}

    def setup(self, stage: str | None = None) -> None:
        if self.datasets:
            return
        syn = self.spec["synthetic"]
        for split, offset in (("train", 0), ("val", 1)):
            scenes = _scene_sources(self.spec[split])
            if syn:
                syn_cfg = OmegaConf.to_container(syn, resolve=True) if isinstance(syn, DictConfig) else dict(syn)
                seeds = syn_cfg.pop(f"{split}_seeds")
                syn_cfg.pop("train_seeds" if split == "val" else "val_seeds")
                scenes += synthetic_sources(syn_cfg.pop("root"), seeds, syn_cfg.pop("variants"), **syn_cfg)
            if not scenes:
                raise TrackDataError(f"data: no {split} scenes configured (data.{split} or data.synthetic)")
            ds = TrackBagDataset(scenes, self.bags[split], seed=self.seed + offset, **self.opts)
            if len(ds) == 0:
                raise TrackDataError(f"data: no {split} bag passed the co-visibility range in "
                                     f"{', '.join(s.name for s in scenes)}")
            self.datasets[split] = ds

    def train_dataloader(self):
        return DataLoader(self.datasets["train"], batch_size=self.batch_size, shuffle=True,
                          num_workers=self.num_workers, collate_fn=collate_bags,
                          persistent_workers=self.num_workers > 0)

    def val_dataloader(self):
        return DataLoader(self.datasets["val"], batch_size=self.batch_size, shuffle=False,
                          num_workers=self.num_workers, collate_fn=collate_bags)
