"""LightningDataModule of track bags from up to four sources, mixed with `weights`:

- `train` / `val` (MegaDepth): `{npz: path, root: folder}` entries, or a folder of scene_info files
  (`{scene_info_dir: ..., root: ...}`, minus `exclude`);
- `synthetic`: generated scenes (cached by configuration) through their MegaDepth-style output;
  seeds for train and val are disjoint;
- `real`: calibrated real scene folders (`{train: [...], val: [...], ...}`; folders, or parents of
  scene folders), ground-truth tracks from SIFT triangulated with the known poses
  (`dfsfm.data.real_tracks`); validation scenes are left out of training;
- `homography`: photos warped by random homographies (`dfsfm.data.homography`; `{photos: ...,
  bags: N, val_bags: M}`; `photos: skimage` uses scikit-image's bundled photos).

`weights` (`{megadepth: w, synthetic: w, real: w, homography: w}`) sets each source's share of the
training bags drawn per epoch (sampling with replacement, in proportion to the weights); without it,
all bags are drawn once per epoch.
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
import torch
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader

from .megadepth import EXCLUDED_SCENES, SceneInfo, TrackBagDataset, TrackDataError, collate_bags, read_scene_info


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


def _plain(spec) -> dict:
    return OmegaConf.to_container(spec, resolve=True) if isinstance(spec, DictConfig) else dict(spec)


def homography_source(spec, split: str, seed: int, **opts):
    """The `HomographyBagDataset` of a `data.homography` entry (`photos`, `bags` / `val_bags` and
    the dataset's own options) for `split`; `opts` are the data module's shared options."""
    from .homography import HomographyBagDataset

    h = _plain(spec)
    bags = int(h.pop("bags" if split == "train" else "val_bags"))
    h.pop("val_bags" if split == "train" else "bags", None)
    return HomographyBagDataset(h.pop("photos"), bags, seed=seed, **opts, **h)


def scene_folders(entries, option: str) -> list[Path]:
    """Scene folders of a list of folders, each a scene folder (with images/) or a parent of them."""
    out = []
    for f in entries or []:
        f = Path(str(f)).expanduser()
        if not f.is_dir():
            raise TrackDataError(f"{option}: scene folder {f} does not exist")
        out += [f] if (f / "images").is_dir() else sorted(d for d in f.iterdir() if (d / "poses").is_dir())
    return out


SOURCES = ("megadepth", "synthetic", "real", "homography")


class TrackBagDataModule(L.LightningDataModule):
    def __init__(self, train=None, val=None, synthetic=None, real=None, homography=None, weights=None,
                 bags_per_scene: int = 100, val_bags_per_scene: int = 10, batch_size: int = 2,
                 num_workers: int = 0, seed: int = 0, max_views: int = 6, max_edge: int = 840,
                 max_tracks: int = 256, grid_step: int = 8, perturbation: float = 7.0,
                 covisibility: str = "auto", track_builder=None):
        super().__init__()
        self.track_builder = track_builder  # scene folder -> RealTracks (conf: dfsfm.sfm.real_tracks.build_real_tracks)
        self.spec = {"train": train, "val": val, "synthetic": synthetic, "real": real, "homography": homography}
        self.weights = None if weights is None else {k: float(v) for k, v in _plain(weights).items()}
        for k, v in (self.weights or {}).items():
            if k not in SOURCES or v < 0:
                raise TrackDataError(f"data.weights.{k}={v}: sources are {', '.join(SOURCES)}, weights >= 0")
        self.opts = dict(max_views=max_views, max_edge=max_edge, max_tracks=max_tracks,
                         grid_step=grid_step, perturbation=perturbation, covisibility=covisibility)
        self.bags = {"train": bags_per_scene, "val": val_bags_per_scene}
        self.batch_size, self.num_workers, self.seed = batch_size, num_workers, seed
        self.datasets: dict = {}
        self.parts: dict[str, dict] = {}  # split -> source -> dataset

    def _sources(self, split: str, offset: int) -> dict:
        parts = {}
        scenes = _scene_sources(self.spec[split])
        if scenes:
            parts["megadepth"] = TrackBagDataset(scenes, self.bags[split], seed=self.seed + offset, **self.opts)
        syn = self.spec["synthetic"]
        if syn:
            syn_cfg = _plain(syn)
            seeds = syn_cfg.pop(f"{split}_seeds")
            syn_cfg.pop("train_seeds" if split == "val" else "val_seeds")
            infos = synthetic_sources(syn_cfg.pop("root"), seeds, syn_cfg.pop("variants"), **syn_cfg)
            parts["synthetic"] = TrackBagDataset(infos, self.bags[split], seed=self.seed + offset, **self.opts)
        if self.spec["real"]:
            parts["real"] = self._real(split, offset)
        if self.spec["homography"]:
            o = self.opts
            parts["homography"] = homography_source(self.spec["homography"], split, self.seed + 1000 * (offset + 1),
                                                    max_views=o["max_views"], max_tracks=o["max_tracks"],
                                                    grid_step=o["grid_step"], perturbation=o["perturbation"])
        return parts

    def _real(self, split: str, offset: int):
        from .real_tracks import RealTrackBagDataset, RealTracksError

        build_real_tracks = require_track_builder(self.track_builder)
        r = _plain(self.spec["real"])
        held_out = {f.resolve() for f in scene_folders(r.get("val"), "data.real.val")}
        folders = scene_folders(r.get(split), f"data.real.{split}")
        if split == "train":
            folders = [f for f in folders if f.resolve() not in held_out]  # never train on a val scene
        opts = {k: r[k] for k in ("max_edge", "min_views", "max_error", "max_tracks", "cache_dir") if k in r}
        try:
            tracks = [build_real_tracks(f, progress=False, **opts) for f in folders]
        except RealTracksError as e:
            raise TrackDataError(str(e)) from e
        return RealTrackBagDataset([t for t in tracks if t.num_tracks], self.bags[split], seed=self.seed + offset,
                                   max_views=self.opts["max_views"], max_tracks=self.opts["max_tracks"],
                                   perturbation=self.opts["perturbation"])

    def setup(self, stage: str | None = None) -> None:
        from torch.utils.data import ConcatDataset

        if self.datasets:
            return
        for split, offset in (("train", 0), ("val", 1)):
            parts = {k: v for k, v in self._sources(split, offset).items() if len(v)}
            if not parts:
                raise TrackDataError(f"data: no {split} bags (configure data.{split}, data.synthetic, data.real "
                                     "or data.homography; or no bag passed the co-visibility range)")
            if split == "train" and self.weights is not None:
                parts = {k: v for k, v in parts.items() if self.weights.get(k, 0) > 0}
                if not parts:
                    raise TrackDataError(f"data.weights={self.weights}: no configured source has a weight > 0")
            self.parts[split] = parts
            self.datasets[split] = ConcatDataset(list(parts.values()))

    def train_dataloader(self):
        from torch.utils.data import WeightedRandomSampler

        ds = self.datasets["train"]
        sampler = None
        if self.weights is not None:
            item_weights = torch.cat([torch.full((len(v),), self.weights[k] / len(v))
                                      for k, v in self.parts["train"].items()])
            sampler = WeightedRandomSampler(item_weights, num_samples=len(ds), replacement=True,
                                            generator=torch.Generator().manual_seed(self.seed))
        return DataLoader(ds, batch_size=self.batch_size, shuffle=sampler is None, sampler=sampler,
                          num_workers=self.num_workers, collate_fn=collate_bags,
                          persistent_workers=self.num_workers > 0)

    def val_dataloader(self):
        return DataLoader(self.datasets["val"], batch_size=self.batch_size, shuffle=False,
                          num_workers=self.num_workers, collate_fn=collate_bags)


def require_track_builder(builder):
    """The data module's `track_builder` (ground-truth tracks are built with COLMAP, in the SfM
    layer, and handed in by configuration), or an error saying how to set it."""
    if builder is None:
        raise TrackDataError("data.track_builder is not set: real scene folders need a track builder, e.g. "
                             "{_target_: dfsfm.sfm.real_tracks.build_real_tracks, _partial_: true}")
    return builder
