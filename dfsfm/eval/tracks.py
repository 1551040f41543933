"""Track-refinement evaluation: a refiner checkpoint on freshly generated synthetic track bags.

`python eval.py task=tracks tracks.ckpt=PATH [tracks.seeds=[300]]` generates scenes of the given
seeds (textured and texture-poor; use seeds never used in training), samples bags, runs the
refiner and reports the track error before (the perturbed input) and after refinement: mean,
median and the fraction of query observations within 1 px.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm


class TrackEvalError(ValueError):
    pass


def load_refiner(ckpt_path: str | Path | None):
    """The `MultiViewRefiner` of a checkpoint (train.py's or exported; None: the shipped one)."""
    from ..models.checkpoint import CheckpointError
    from ..models.checkpoint import load_refiner as _load

    try:
        return _load(ckpt_path, option="tracks.ckpt")
    except CheckpointError as e:
        raise TrackEvalError(str(e)) from e


def evaluate_tracks(cfg: DictConfig, progress: bool = True) -> dict:
    """`cfg.tracks`: ckpt, seeds, variants, scene (SyntheticConfig options), bags_per_scene,
    max_tracks, perturbation, max_edge, root. Returns {variant: {before: {...}, after: {...}}}."""
    from ..data.datamodule import synthetic_sources
    from ..data.megadepth import TrackBagDataset
    from ..models.module import collate_bags

    t = cfg.tracks
    net = load_refiner(t.ckpt)
    if not t.get("transformer", True):
        net.transformer = None  # the backbone features correlated directly
    scene = OmegaConf.to_container(t.scene, resolve=True)
    out = {}
    for variant in t.variants:
        infos = synthetic_sources(t.root, list(t.seeds), [variant], **scene)
        ds = TrackBagDataset(infos, int(t.bags_per_scene), seed=int(t.seed), max_tracks=int(t.max_tracks),
                             perturbation=float(t.perturbation), max_edge=int(t.max_edge))
        before, after = [], []
        for k in tqdm(range(len(ds)), desc=f"tracks ({variant})", unit="bag", disable=not progress):
            b = collate_bags([ds[k]])
            with torch.inference_mode():
                res = net(net.features(b["images"]), b["index"], b["coarse"], b["valid"])
            v = b["valid"][:, 1:]
            before.append(torch.linalg.norm(b["coarse"][:, 1:] - b["gt"][:, 1:], dim=-1)[v].numpy())
            after.append(torch.linalg.norm(res.locations[:, 1:] - b["gt"][:, 1:], dim=-1)[v].numpy())
        if not before:
            raise TrackEvalError(f"tracks: no bag passed the co-visibility range for {variant} seeds {list(t.seeds)}")
        out[variant] = {name: _stats(np.concatenate(errs)) for name, errs in (("before", before), ("after", after))}
        out[variant]["bags"] = len(ds)
    return out


def _stats(err: np.ndarray) -> dict:
    return {"mean": float(err.mean()), "median": float(np.median(err)), "within_1px": float((err < 1).mean()),
            "observations": int(len(err))}


def print_tracks(results: dict) -> None:
    print("| variant | bags | observations | mean before | median before | <1px before | mean after | median after | <1px after |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for variant, r in results.items():
        b, a = r["before"], r["after"]
        print(f"| {variant} | {r['bags']} | {b['observations']} | {b['mean']:.2f} | {b['median']:.2f} | "
              f"{100 * b['within_1px']:.1f}% | {a['mean']:.2f} | {a['median']:.2f} | {100 * a['within_1px']:.1f}% |")
