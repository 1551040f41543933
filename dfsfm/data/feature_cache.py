"""Training on cached backbone features: feature windows around real ground-truth tracks.

With a frozen backbone (`DiskBackbone(train_unet=False, fusion="linear")`) the feature map of an
image never changes during training, and a training step needs only the feature patches around its
tracks. `build_feature_windows` runs the backbone once per image of a `RealTracks` scene and stores,
for every observation, the `(2R+1) x (2R+1)` window of features centred on its rounded ground-truth
location (`R = p // 2 + ceil(perturbation) + 1`, so any coarse location within the perturbation
still has its whole `p x p` patch inside), as a memory-mapped float16 array:

```
<cache_dir>/<scene>-<key>.windows.npy    (M, 2R+1, 2R+1, C) float16, one window per observation
<cache_dir>/<scene>-<key>.origin.npy     (M, 2) int64 pixel of each window's top-left cell
```

`key` hashes the backbone's weights, the tracks and R; both files are written under temporary names
and renamed when complete, so a killed build leaves nothing that looks finished.

`CachedTrackDataset` samples sets of tracks from the windows (a random reference among each track's
views, the queries perturbed afresh every time) and extracts their patches by the same bilinear
sampling as `dfsfm.models.refiner.extract_patches` on the full feature map, so a step on cached
windows computes the same loss as one on the images (a test checks it).
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from .megadepth import TrackDataError
from .real_tracks import RealTracks


def window_radius(patch: int, perturbation: float) -> int:
    return patch // 2 + int(math.ceil(perturbation)) + 1


def _require_cacheable(net) -> None:
    if not getattr(net.backbone, "cacheable", False):
        raise TrackDataError("cached features need a frozen backbone with per-patch fusion "
                             "(model.net.backbone=disk train_backbone=false fusion=linear)")


def _hash_backbone(h, net) -> None:
    """Add the weights that the cached features depend on (the frozen U-Net) to hash `h`."""
    frozen = getattr(net.backbone, "unet", net.backbone)
    for name, t in sorted(frozen.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().numpy().tobytes())


def _cut_windows(feats: torch.Tensor, xy: np.ndarray, R: int) -> np.ndarray:
    """float16 windows `(n, S, S, C)`, S = 2R + 1, of feature map `feats (C, H, W)` centred on the
    rounded locations `xy (n, 2)`; zeros where a window reaches past the border."""
    S = 2 * R + 1
    padded = F.pad(feats, (R + S, R + S, R + S, R + S))
    out = np.empty((len(xy), S, S, feats.shape[0]), np.float16)
    for k, (x0, y0) in enumerate(np.round(xy).astype(np.int64) + S):  # cell (0, 0) at round(xy) - R
        out[k] = padded[:, y0:y0 + S, x0:x0 + S].permute(1, 2, 0).numpy()
    return out


def _key(net, rt: RealTracks, radius: int) -> str:
    h = hashlib.sha1()
    _hash_backbone(h, net)
    for a in (rt.obs_image, rt.obs_xy, rt.sizes):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(f"{rt.scene}/{rt.max_edge}/{radius}".encode())
    return h.hexdigest()[:16]


@dataclass
class TrackSet:
    """Ground-truth tracks without cameras (what `CachedTrackDataset` needs of a source): the
    observations of track `t` are rows `track_start[t]:track_start[t + 1]` of `obs_xy`."""

    scene: str
    track_start: np.ndarray  # (T + 1,) int64
    obs_xy: np.ndarray  # (M, 2)

    @property
    def num_tracks(self) -> int:
        return int(len(self.track_start) - 1)

    @property
    def num_observations(self) -> int:
        return int(len(self.obs_xy))


@dataclass
class FeatureWindows:
    tracks: RealTracks | TrackSet
    windows: np.ndarray  # (M, S, S, C) float16 (memory-mapped)
    origin: np.ndarray  # (M, 2) int64 (x, y) of window cell (0, 0)

    @property
    def radius(self) -> int:
        return self.windows.shape[1] // 2


def build_feature_windows(net, rt: RealTracks, cache_dir: str | Path, perturbation: float = 4.0,
                          progress: bool = True) -> FeatureWindows:
    """The cached feature windows of every observation of `rt` for `net` (a `MultiViewRefiner` whose
    backbone is `cacheable`); computed once, then memory-mapped from `cache_dir`."""
    _require_cacheable(net)
    R = window_radius(net.p, perturbation)
    S = 2 * R + 1
    key = _key(net, rt, R)
    base = Path(cache_dir) / f"{rt.scene}-{key}"
    win_path, org_path = Path(f"{base}.windows.npy"), Path(f"{base}.origin.npy")
    if win_path.is_file() and org_path.is_file():
        try:
            windows = np.load(win_path, mmap_mode="r")
            origin = np.load(org_path)
            if windows.shape[:3] == (rt.num_observations, S, S) and origin.shape == (rt.num_observations, 2):
                return FeatureWindows(rt, windows, origin)
        except (OSError, ValueError):
            pass  # an unreadable cache is rebuilt below
    base.parent.mkdir(parents=True, exist_ok=True)
    origin = np.round(rt.obs_xy).astype(np.int64) - R
    tmp_win = Path(f"{win_path}.tmp.npy")
    out = None
    net = net.eval()
    bar = tqdm(range(rt.num_images), desc=f"feature windows ({rt.scene})", unit="image", disable=not progress)
    try:
        for i in bar:
            sel = np.flatnonzero(rt.obs_image == i)
            if len(sel) == 0:
                continue
            image = torch.from_numpy(np.array(rt.load_image(i))).permute(2, 0, 1)[None].float() / 255
            with torch.inference_mode():
                feats = net.features(image)[0]  # (C, H, W)
            if out is None:
                out = np.lib.format.open_memmap(tmp_win, mode="w+", dtype=np.float16,
                                                shape=(rt.num_observations, S, S, feats.shape[0]))
            out[sel] = _cut_windows(feats, rt.obs_xy[sel], R)
        if out is None:
            raise TrackDataError(f"{rt.scene}: no observations to cache")
        out.flush()
        del out
        tmp_org = Path(f"{org_path}.tmp.npy")
        np.save(tmp_org, origin)
        os.replace(tmp_org, org_path)
        os.replace(tmp_win, win_path)
    finally:
        if tmp_win.exists():
            tmp_win.unlink()
    return FeatureWindows(rt, np.load(win_path, mmap_mode="r"), np.load(org_path))


def build_homography_windows(net, ds, cache_dir: str | Path, perturbation: float = 4.0,
                             progress: bool = True) -> FeatureWindows:
    """Cached feature windows of every bag of `ds` (a `dfsfm.data.homography.HomographyBagDataset`):
    each bag's tracks become tracks of a `TrackSet` (every valid view an observation), its views'
    features are computed once. Keyed by the bags' content (photos, seed, options) and the backbone."""
    _require_cacheable(net)
    R = window_radius(net.p, perturbation)
    S = 2 * R + 1
    from .files import file_sha1

    content = [file_sha1(p) if Path(p).is_file() else p for p in ds.sources]  # files by content
    opts = (len(ds), ds.seed, ds.views, ds.size, ds.max_tracks, ds.grid_step, ds.margin, ds.strength, ds.photometric)
    h = hashlib.sha1(repr((content, opts, R)).encode())
    _hash_backbone(h, net)
    base = Path(cache_dir) / f"homography-{h.hexdigest()[:16]}"
    paths = {k: Path(f"{base}.{k}.npy") for k in ("windows", "origin", "track_start", "obs_xy")}
    if all(p.is_file() for p in paths.values()):
        try:
            tracks = TrackSet(base.name, np.load(paths["track_start"]), np.load(paths["obs_xy"]))
            return FeatureWindows(tracks, np.load(paths["windows"], mmap_mode="r"), np.load(paths["origin"]))
        except (OSError, ValueError):
            pass  # rebuilt below
    base.parent.mkdir(parents=True, exist_ok=True)
    starts, xys, wins = [0], [], []
    net = net.eval()
    for b in tqdm(range(len(ds)), desc="feature windows (homography bags)", unit="bag", disable=not progress):
        bag = ds.sample(b)
        images = torch.from_numpy(bag.images).permute(0, 3, 1, 2).float() / 255
        with torch.inference_mode():
            feats = net.features(images)  # (V, C, H, W)
        t_idx, v_idx = np.nonzero(bag.valid)  # observations in track order, views within a track
        xy = bag.gt[t_idx, v_idx].astype(np.float64)
        win = np.empty((len(xy), S, S, feats.shape[1]), np.float16)
        for v in np.unique(v_idx):  # one padded feature map per view
            sel = v_idx == v
            win[sel] = _cut_windows(feats[v], xy[sel], R)
        wins.append(win)
        xys.append(xy)
        starts.extend(starts[-1] + np.cumsum(bag.valid.sum(1)))
    obs_xy = np.concatenate(xys) if xys else np.zeros((0, 2))
    arrays = {"windows": np.concatenate(wins) if wins else np.zeros((0, S, S, 1), np.float16),
              "origin": np.round(obs_xy).astype(np.int64) - R,
              "track_start": np.array(starts, np.int64), "obs_xy": obs_xy}
    for k in ("origin", "track_start", "obs_xy", "windows"):  # windows last: it marks a complete cache
        tmp = Path(f"{paths[k]}.tmp.npy")
        np.save(tmp, arrays[k])
        os.replace(tmp, paths[k])
    tracks = TrackSet(base.name, arrays["track_start"], obs_xy)
    return FeatureWindows(tracks, np.load(paths["windows"], mmap_mode="r"), arrays["origin"])


def window_patches(windows: torch.Tensor, origin: torch.Tensor, centres: torch.Tensor, p: int) -> torch.Tensor:
    """Bilinear `p x p` patches at integer offsets around `centres (N, 2)` (image pixels) from the
    windows `(N, S, S, C)` whose cell (0, 0) is image pixel `origin (N, 2)` -> `(N, p, p, C)`; the
    same sampling as `extract_patches` on the full feature map."""
    N, S, _, C = windows.shape
    r = torch.arange(p, dtype=centres.dtype) - p // 2
    oy, ox = torch.meshgrid(r, r, indexing="ij")
    local = centres - origin.to(centres.dtype)  # window coordinates, pixel centres at integers
    pts = local[:, None, None, :] + torch.stack([ox, oy], -1)  # (N, p, p, 2)
    grid = (pts + 0.5) / S * 2 - 1
    s = F.grid_sample(windows.permute(0, 3, 1, 2).float(), grid, mode="bilinear", padding_mode="zeros",
                      align_corners=False)
    return s.permute(0, 2, 3, 1)


class CachedTrackDataset(torch.utils.data.Dataset):
    """Items of `tracks_per_item` tracks of one scene from cached windows: `patches (T, V, p, p, C)`
    extracted at the coarse locations, `gt`, `coarse (T, V, 2)`, `valid (T, V)`, `obs (T, V)` (the
    observations of the scene's `RealTracks`, -1 for padding); view 0 a random
    view of each track (the reference, unperturbed), at most `max_views` views per track, the queries
    perturbed uniformly by up to `perturbation` px per axis. Sources are drawn in proportion to
    `weights` (default: their observations); `items` per epoch; item `k` of epoch `e` is seeded by (seed, e, k)."""

    def __init__(self, sources: list[FeatureWindows], items: int, patch: int, seed: int = 0, max_views: int = 6,
                 tracks_per_item: int = 64, perturbation: float = 4.0, weights: list[float] | None = None):
        if weights is None:
            weights = [s.tracks.num_observations for s in sources]
        keep = [k for k, s in enumerate(sources) if s.tracks.num_tracks > 0 and weights[k] > 0]
        sources, weights = [sources[k] for k in keep], [float(weights[k]) for k in keep]
        if not sources:
            raise TrackDataError("cached tracks: no scene has ground-truth tracks")
        for s in sources:
            need = window_radius(patch, perturbation)
            if s.radius < need:
                raise TrackDataError(f"{s.tracks.scene}: cached windows of radius {s.radius} are too small for "
                                     f"patch {patch} and perturbation {perturbation} (need {need})")
        self.sources, self.items, self.p, self.seed = sources, int(items), int(patch), int(seed)
        self.max_views, self.tracks_per_item, self.perturbation = int(max_views), int(tracks_per_item), perturbation
        n = np.array(weights, float)
        self.weights = n / n.sum()
        self.epoch = 0

    def __len__(self) -> int:
        return self.items

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __getitem__(self, index: int) -> dict:
        rng = np.random.default_rng([self.seed, self.epoch, int(index)])
        src = self.sources[int(rng.choice(len(self.sources), p=self.weights))]
        rt = src.tracks
        T = min(self.tracks_per_item, rt.num_tracks)
        tracks = rng.choice(rt.num_tracks, T, replace=False)
        rows = []
        for t in tracks:
            obs = np.arange(rt.track_start[t], rt.track_start[t + 1])
            obs = rng.permutation(obs)[:self.max_views]  # the first is the reference
            rows.append(obs)
        V = max(len(r) for r in rows)
        idx = np.full((T, V), -1, np.int64)
        for k, r in enumerate(rows):
            idx[k, :len(r)] = r
        valid = idx >= 0
        flat = idx[valid]
        gt = np.zeros((T, V, 2))
        gt[valid] = rt.obs_xy[flat]
        noise = rng.uniform(-self.perturbation, self.perturbation, size=gt.shape)
        noise[:, 0] = 0
        coarse = gt + noise * valid[..., None]
        order = np.argsort(flat)  # memory-mapped reads in file order
        win = np.empty((len(flat),) + src.windows.shape[1:], np.float16)
        win[order] = src.windows[flat[order]]
        patches = window_patches(torch.from_numpy(win), torch.from_numpy(src.origin[flat]),
                                 torch.from_numpy(coarse[valid]).float(), self.p)
        out = torch.zeros((T, V) + patches.shape[1:])
        out[torch.from_numpy(valid)] = patches
        return {"patches": out, "gt": torch.from_numpy(gt).float(), "coarse": torch.from_numpy(coarse).float(),
                "valid": torch.from_numpy(valid), "obs": torch.from_numpy(idx)}


def collate_patches(items: list[dict]) -> dict:
    """Concatenate items' tracks, padding views to the largest V."""
    V = max(it["valid"].shape[1] for it in items)
    out = {}
    for key in ("patches", "gt", "coarse", "valid"):
        parts = []
        for it in items:
            x = it[key]
            pad = V - x.shape[1]
            if pad:
                x = torch.cat([x, x.new_zeros((x.shape[0], pad) + x.shape[2:])], dim=1)
            parts.append(x)
        out[key] = torch.cat(parts)
    return out


class CachedTrackDataModule(L.LightningDataModule):
    """Lightning data module of `CachedTrackDataset`s on real calibrated scene folders (`train`,
    `val`: lists of folders, or of parent folders whose scene folders are all used; a validation
    scene is left out of training even when its parent folder is listed). Ground-truth
    tracks come from `dfsfm.data.real_tracks` (cached in `cache_dir`), the feature windows from the
    refiner's frozen backbone (`attach_network`, called by the training task before fitting)."""

    def __init__(self, train, val, cache_dir: str = "outputs/real_tracks_cache", max_edge: int = 1024,
                 min_views: int = 3, max_error: float = 0.7, max_tracks: int | None = 3000, items: int = 2000,
                 val_items: int = 50, batch_size: int = 1, num_workers: int = 0, seed: int = 0,
                 max_views: int = 6, tracks_per_item: int = 64, perturbation: float = 4.0,
                 homography=None, weights=None, track_builder=None):
        super().__init__()
        from .datamodule import _plain

        self.homography = homography
        self.weights = {"real": 1.0, "homography": 1.0, **(_plain(weights) if weights is not None else {})}
        for k, v in self.weights.items():
            if k not in ("real", "homography") or float(v) < 0:
                raise TrackDataError(f"data.weights.{k}={v}: sources are real, homography; weights >= 0")
        self.spec = {"train": list(train or []), "val": list(val or [])}
        self.track_builder = track_builder  # scene folder -> RealTracks (see TrackBagDataModule)
        self.track_opts = dict(max_edge=max_edge, min_views=min_views, max_error=max_error, max_tracks=max_tracks,
                               cache_dir=cache_dir)
        self.cache_dir, self.items = cache_dir, {"train": items, "val": val_items}
        self.batch_size, self.num_workers, self.seed = batch_size, num_workers, seed
        self.opts = dict(max_views=max_views, tracks_per_item=tracks_per_item, perturbation=perturbation)
        self.net = None
        self.datasets: dict[str, CachedTrackDataset] = {}

    def attach_network(self, net) -> None:
        self.net = net

    def _folders(self, split: str) -> list[Path]:
        from .datamodule import scene_folders

        out = scene_folders(self.spec[split], f"data.{split}")
        if not out:
            raise TrackDataError(f"data.{split}: no scene folders configured")
        return out

    def setup(self, stage: str | None = None) -> None:
        from .datamodule import require_track_builder
        from .real_tracks import RealTracksError

        if self.datasets:
            return
        build_real_tracks = require_track_builder(self.track_builder)
        if self.net is None:
            raise TrackDataError("cached track data need the refiner (attach_network) to compute features")
        held_out = {f.resolve() for f in self._folders("val")}
        for split, offset in (("train", 0), ("val", 1)):
            sources = []
            for folder in self._folders(split) if self.weights["real"] > 0 or split == "val" else []:
                if split == "train" and folder.resolve() in held_out:
                    continue  # a validation scene is never trained on
                try:
                    rt = build_real_tracks(folder, progress=False, **self.track_opts)
                except RealTracksError as e:
                    raise TrackDataError(str(e)) from e
                if rt.num_tracks:
                    sources.append(build_feature_windows(self.net, rt, self.cache_dir, self.opts["perturbation"]))
            n = sum(s.tracks.num_observations for s in sources)
            weights = [self.weights["real"] * s.tracks.num_observations / n for s in sources]
            if self.homography and (self.weights["homography"] > 0 or split == "val"):
                sources.append(self._homography(split, offset))
                weights.append(self.weights["homography"] if split == "train" else
                               sum(weights) or 1.0)  # validation: half real, half homography
            self.datasets[split] = CachedTrackDataset(sources, self.items[split], self.net.p, seed=self.seed + offset,
                                                      weights=weights, **self.opts)

    def _homography(self, split: str, offset: int) -> FeatureWindows:
        from .datamodule import homography_source

        ds = homography_source(self.homography, split, self.seed + 1000 * (offset + 1),
                               max_views=self.opts["max_views"], perturbation=self.opts["perturbation"])
        return build_homography_windows(self.net, ds, self.cache_dir, self.opts["perturbation"])

    def _loader(self, split: str, shuffle: bool):
        from torch.utils.data import DataLoader

        return DataLoader(self.datasets[split], batch_size=self.batch_size, shuffle=shuffle,
                          num_workers=self.num_workers, collate_fn=collate_patches)

    def train_dataloader(self):
        ds = self.datasets["train"]
        trainer = getattr(self, "trainer", None)
        ds.set_epoch(trainer.current_epoch if trainer is not None else 0)  # fresh perturbations per epoch
        return self._loader("train", True)

    def val_dataloader(self):
        return self._loader("val", False)
