"""Track-refinement evaluation: a refiner on real ground-truth tracks and on synthetic track bags.

`python eval.py task=tracks` runs two benchmarks (`tracks.real`, `tracks.synthetic`):

- **Real tracks** (`evaluate_real_tracks`): on calibrated scene folders (images, intrins/, poses/;
  `tracks.real.scenes`, or `dataset=scene_folder dataset.root=... dataset.scenes=[...]`), ground-truth
  tracks are COLMAP SIFT features triangulated with the known poses held fixed
  (`dfsfm.data.real_tracks`). Two protocols: `reference_fixed` (the queries perturbed uniformly by up
  to +-P px per axis, the reference at its ground truth; error of each refined query to its ground
  truth) and `all_perturbed` (every view perturbed, as SfM feeds the refiner: the refined track is
  triangulated with the ground-truth poses; its reprojection error measures multi-view consistency,
  and its error to the ground-truth projections how far the whole track drifted). Rows: the input,
  the classical NCC baseline (`dfsfm.models.ncc`), the refiner with the reference fixed (centre
  candidate), with its reference search, and without its transformer.
- **Synthetic bags** (`evaluate_tracks`): freshly generated scenes of seeds never used in training,
  textured and texture-poor; the track error before and after refinement.

All real-track errors are in pixels of the images at `tracks.real.max_edge`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from ..data.files import atomic_write_text
from ..sfm.refinement import FeatureMemo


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
    from ..data.megadepth import collate_bags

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


def synthetic_table(results: dict) -> str:
    lines = ["**synthetic track bags** (px)", "",
             "| variant | bags | observations | mean before | median before | <1px before | mean after | median after | <1px after |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for variant, r in results.items():
        b, a = r["before"], r["after"]
        lines.append(f"| {variant} | {r['bags']} | {b['observations']} | {b['mean']:.2f} | {b['median']:.2f} | "
                     f"{100 * b['within_1px']:.1f}% | {a['mean']:.2f} | {a['median']:.2f} | {100 * a['within_1px']:.1f}% |")
    return "\n".join(lines) + "\n"


# ---- real ground-truth tracks ------------------------------------------------------------------
PROTOCOLS = ("reference_fixed", "all_perturbed")
ROWS = ("input", "ncc", "refiner", "refiner_search", "refiner_no_transformer")


def _refiner_for_row(row: str, ckpt, ncc_cfg: dict, search: int = 7):
    """The refiner of a table row, or None for the input row; `search` is the reference search
    width of the `refiner_search` row."""
    from ..models.ncc import NCCRefiner

    if row == "input":
        return None
    if row == "ncc":
        return NCCRefiner(**ncc_cfg)
    net = load_refiner(ckpt)
    if row == "refiner":
        net.w = 1  # the reference stays at its location (the centre candidate)
    elif row == "refiner_no_transformer":
        net.w, net.transformer = 1, None
    else:  # refiner_search (rows are checked by check_choices)
        from ..sfm.refinement import set_search

        try:
            set_search(net, search, "tracks.real.search")
        except ValueError as e:
            raise TrackEvalError(str(e)) from e
    return net


def check_choices(rows, protocols) -> None:
    """Every row and protocol of the real-track benchmark is a known one."""
    for name, values, known in (("rows", rows, ROWS), ("protocols", protocols, PROTOCOLS)):
        for v in values:
            if v not in known:
                raise TrackEvalError(f"tracks.real.{name}: {v!r} is not one of {', '.join(known)}")


def track_segments(rt, max_views: int = 16):
    """Reference views (median depth / focal, as refinement chooses them) and the refiner's track
    segments of `rt` (`dfsfm.data.real_tracks.RealTracks`)."""
    from ..sfm.refinement import build_segments, select_references

    R, t = rt.poses[:, :3, :3], rt.poses[:, :3, 3]
    cam = np.einsum("nij,nj->ni", R[rt.obs_image], rt.points[rt.obs_track]) + t[rt.obs_image]
    scale = cam[:, 2] / rt.K[rt.obs_image, 0, 0]
    refs = select_references(scale, rt.track_start, "median")
    return refs, build_segments(rt.track_start, refs, max_views)


def triangulated_reprojection(rt, xy: np.ndarray) -> np.ndarray:
    """Each observation's distance to the projection of its track triangulated (DLT) from `xy (M, 2)`
    with the ground-truth cameras."""
    from ..geometry.triangulation import track_reprojection_errors

    P = np.einsum("nij,njk->nik", rt.K, rt.poses[:, :3, :])  # (I, 3, 4)
    return track_reprojection_errors(P[rt.obs_image], xy, rt.track_start)


def refine_real(net, rt, locations: np.ndarray, segments, progress: bool = False,
                batch_tracks: int = 128, feature_memo: FeatureMemo | None = None) -> np.ndarray:
    """`net`'s refined locations of every observation of `rt` from `locations (M, 2)`; images that
    the ground-truth poses show rolled against the others are turned upright first, as SfM's
    orientation estimate does."""
    from ..sfm.orientation import turns_from_poses
    from ..sfm.refinement import refine_observations

    names = dict(enumerate(rt.names))
    index = {n: i for i, n in enumerate(rt.names)}
    turns = dict(zip(rt.names, (int(k) for k in turns_from_poses(rt.poses))))
    xy, _ = refine_observations(net, lambda name: rt.load_image(index[name]), names, rt.obs_image, locations,
                                segments, device="cpu", max_edge=0, batch_tracks=batch_tracks, progress=progress,
                                turns=turns, feature_memo=feature_memo)
    return xy


def error_stats(err: np.ndarray, seconds: float | None = None) -> dict:
    out = {"median": float(np.median(err)), "mean": float(err.mean()),
           **{f"within_{t}px": float((err < t).mean()) for t in (0.5, 1, 2)}, "observations": int(len(err))}
    if seconds is not None:
        out["seconds"] = float(seconds)
    return out


def evaluate_real_scene(rt, rows, protocols, ckpt=None, perturbation: float = 4.0, seed: int = 0,
                        max_views: int = 16, ncc_cfg: dict | None = None, progress: bool = True,
                        search: int = 7, precision: str = "auto") -> dict:
    """{protocol: {row: stats}} on one scene's ground-truth tracks `rt` (see the module docstring).
    `reference_fixed` rows hold the error of the refined queries and, under `reprojection`, that of
    the triangulated refined tracks (a reference search moves the reference, and the queries follow
    it to the same new point: their distance to the original point's ground truth then measures the
    move, the reprojection error whether the track still agrees); `all_perturbed` rows the
    reprojection error of the triangulated refined tracks (`reprojection`) and every observation's
    error to its ground truth (`gt`)."""
    import time

    check_choices(rows, protocols)
    refs, segments = track_segments(rt, max_views)
    rng = np.random.default_rng(seed)
    noise = rng.uniform(-perturbation, perturbation, size=rt.obs_xy.shape)
    is_query = np.ones(len(rt.obs_xy), bool)
    is_query[refs] = False
    inputs = {"reference_fixed": rt.obs_xy + noise * is_query[:, None], "all_perturbed": rt.obs_xy + noise}
    out = {p: {} for p in protocols}
    # shared by the rows of one backbone; `precision`: the learned refiner's features (refine.precision)
    memos = {"ncc": FeatureMemo(), "learned": FeatureMemo(8 << 30, precision)}
    for row in rows:
        net = _refiner_for_row(row, ckpt, ncc_cfg or {}, search)
        memo = memos["ncc" if row == "ncc" else "learned"]
        for p in protocols:
            t0 = time.perf_counter()
            xy = inputs[p] if net is None else refine_real(net, rt, inputs[p], segments, progress, feature_memo=memo)
            seconds = time.perf_counter() - t0
            gt_err = np.linalg.norm(xy - rt.obs_xy, axis=1)
            if p == "reference_fixed":  # with the search the reference moves, and its queries with it
                out[p][row] = {**error_stats(gt_err[is_query], seconds),
                               "reprojection": error_stats(triangulated_reprojection(rt, xy))}
            else:
                out[p][row] = {"reprojection": error_stats(triangulated_reprojection(rt, xy), seconds),
                               "gt": error_stats(gt_err)}
    return out


def real_scene_folders(cfg: DictConfig) -> list[Path]:
    """The scene folders of the real-track benchmark: `dataset.root` / `dataset.scenes` with
    `dataset=scene_folder`, else `tracks.real.scenes` (missing ones skipped when
    `tracks.real.skip_missing`)."""
    r = cfg.tracks.real
    ds = cfg.get("dataset")
    if ds is not None and ds.get("type") == "scene_folder":
        root = Path(str(ds.root)).expanduser()
        names = list(ds.scenes) if ds.get("scenes") else sorted(p.name for p in root.iterdir() if (p / "poses").is_dir())
        folders = [root / n for n in names]
        skip = False
    else:
        folders = [Path(str(s)).expanduser() for s in r.scenes]
        skip = bool(r.skip_missing)
    out = []
    for f in folders:
        if not f.is_dir():
            if skip:
                continue
            raise TrackEvalError(f"tracks: scene folder {f} does not exist")
        out.append(f)
    return out


def evaluate_real_tracks(cfg: DictConfig, progress: bool = True) -> dict:
    """`cfg.tracks.real` on every scene folder -> {scene: {"tracks": T, "observations": M,
    protocol: {row: stats}}}."""
    from ..data.real_tracks import RealTracksError
    from ..sfm.real_tracks import build_real_tracks

    t, r = cfg.tracks, cfg.tracks.real
    check_choices(r.rows, r.protocols)  # bad choices and a missing checkpoint fail before any track is built
    if any(row.startswith("refiner") for row in r.rows):
        load_refiner(t.ckpt)
    folders = real_scene_folders(cfg)
    if not folders:
        raise TrackEvalError("tracks: no real scene folder found (tracks.real.scenes, or dataset=scene_folder "
                             "dataset.root=...); tracks.real.enabled=false runs the synthetic bags only")
    ncc_cfg = OmegaConf.to_container(r.ncc, resolve=True)
    out = {}
    for folder in folders:
        try:
            rt = build_real_tracks(folder, max_edge=int(r.max_edge), min_views=int(r.min_views),
                                   max_error=float(r.max_error), max_tracks=r.max_tracks,
                                   cache_dir=r.cache_dir, progress=progress)
        except RealTracksError as e:
            raise TrackEvalError(str(e)) from e
        if rt.num_tracks == 0:
            raise TrackEvalError(f"{folder}: no ground-truth track passed tracks.real.max_error={r.max_error} px")
        res = evaluate_real_scene(rt, list(r.rows), list(r.protocols), t.ckpt, float(r.perturbation),
                                  int(r.seed), int(r.max_views), ncc_cfg, progress, int(r.search),
                                  str(r.get("precision", "auto")))
        out[folder.name] = {"tracks": rt.num_tracks, "observations": rt.num_observations, **res}
    return out


def _mean_over_scenes(results: dict, protocol: str, row: str, key: str | None) -> dict:
    """Observation-weighted mean of a row's stats over scenes (median: the median of the medians)."""
    stats = [s[protocol][row] if key is None else s[protocol][row][key] for s in results.values()]
    n = np.array([st["observations"] for st in stats], float)
    out = {k: float(np.average([st[k] for st in stats], weights=n)) for k in stats[0]
           if k not in ("observations", "median") and not isinstance(stats[0][k], dict)}
    out["median"] = float(np.median([st["median"] for st in stats]))
    out["observations"] = int(n.sum())
    return out


def _row_seconds(row: dict, protocol: str) -> float:
    """A row's seconds: kept with the query errors (reference fixed) or the reprojection errors."""
    return (row if protocol == "reference_fixed" else row["reprojection"]).get("seconds", 0.0)


def real_tracks_tables(results: dict) -> str:
    """Markdown tables: per protocol, one row per (scene, method), and the mean over scenes."""
    lines = []
    scenes = list(results)
    first = results[scenes[0]]
    for p in PROTOCOLS:
        if p not in first:
            continue
        parts = [None, "reprojection"] if p == "reference_fixed" else ["reprojection", "gt"]
        for part in parts:
            if part is not None and part not in next(iter(first[p].values())):
                continue  # results written before the reference-fixed protocol had it
            title = {("reference_fixed", None): "reference fixed: refined queries vs ground truth",
                     ("reference_fixed", "reprojection"): "reference fixed: reprojection error of the triangulated "
                                                          "refined track",
                     ("all_perturbed", "reprojection"): "all views perturbed: reprojection error of the "
                                                        "triangulated refined track",
                     ("all_perturbed", "gt"): "all views perturbed: refined observations vs ground truth"}[(p, part)]
            lines += [f"**{title}** (px)", "",
                      "| scene | method | median | mean | <0.5px | <1px | <2px | observations | seconds |",
                      "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
            for scene in scenes + ["mean"]:
                for row in first[p]:
                    if scene == "mean":
                        st = _mean_over_scenes(results, p, row, part) if len(scenes) > 1 else None
                        if st is None:
                            continue
                        sec = sum(_row_seconds(results[s][p][row], p) for s in scenes)
                    else:
                        st = results[scene][p][row] if part is None else results[scene][p][row][part]
                        sec = _row_seconds(results[scene][p][row], p)
                    lines.append(f"| {scene} | {row} | {st['median']:.2f} | {st['mean']:.2f} | "
                                 f"{100 * st['within_0.5px']:.1f}% | {100 * st['within_1px']:.1f}% | "
                                 f"{100 * st['within_2px']:.1f}% | {st['observations']} | {sec:.1f} |")
            lines.append("")
    return "\n".join(lines)


def run_track_benchmarks(cfg: DictConfig, progress: bool = True) -> dict:
    """`eval.py task=tracks`: the real-track and synthetic-bag benchmarks that are enabled; writes
    `tracks.md` and `tracks.json` into `cfg.output` and returns {"real": ..., "synthetic": ...}."""
    import json

    out = {}
    if cfg.tracks.real.enabled:
        out["real"] = evaluate_real_tracks(cfg, progress)
    if cfg.tracks.synthetic:
        out["synthetic"] = evaluate_tracks(cfg, progress)
    if not out:
        raise TrackEvalError("tracks: tracks.real.enabled and tracks.synthetic are both false")
    folder = Path(str(cfg.output))
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in (("tracks.md", track_report(out)), ("tracks.json", json.dumps(out, indent=1))):
        atomic_write_text(folder / name, text)
    return out


def track_report(results: dict) -> str:
    parts = []
    if "real" in results:
        parts.append(real_tracks_tables(results["real"]))
    if "synthetic" in results:
        parts.append(synthetic_table(results["synthetic"]))
    return "\n".join(parts)
