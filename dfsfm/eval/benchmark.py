"""The benchmark runner: every method on every unit (scene or bag) of a dataset, then metrics.

`evaluate(cfg)` is what `eval.py` calls (tests call it with a composed `conf/eval.yaml`). For each
method of `cfg.methods` (name -> list of Hydra-style overrides applied on top of the sfm options of
`cfg`) and each `EvalUnit` of `cfg.dataset` it runs `dfsfm.sfm.pipeline.run_sfm` in

```
<benchmark.runs_dir>/<dataset.name>/<unit id>/<method>-<key>/   one SfM run folder (coarse/, summary.json)
    eval_run.json                                               its cache record: key, status, error
```

where `key` hashes the resolved sfm config of the run and the names and contents of its images: a
rerun with the same config reuses the finished run (also one that failed to build a model). Metrics
are then computed against the ground truth and written, with the tables and plots, into the report
folder (`output`; in a Hydra multirun, the job's folder):

```
scenes/<method>/<unit id>.json   per-unit metrics (pose AUC, pair errors, registration, triangulation, times)
summary.md, summary.csv          the mean over units per method (Markdown, CSV)
per_scene.csv                    one row per (method, unit)
auc_vs_threshold.png             mean pose AUC against the threshold, one curve per method
results.json                     everything above in one file
```

Method overrides: ``group=option`` loads `conf/<group>/<option>.yaml` into that node (e.g.
``matcher=sift``); ``key.path=value`` sets a value (YAML-parsed) that must already exist. A method's
overrides win over the command line's for the keys they set.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from omegaconf import DictConfig, OmegaConf

from ..data.files import atomic_write_text, file_sha1
from ..sfm.pipeline import SfMError, run_sfm, validate_config
from .datasets import DatasetError, EvalUnit, load_units, materialize
from .pair_recall import run_pair_recall

log = logging.getLogger("dfsfm")

CONF_DIR = Path(__file__).resolve().parents[2] / "conf"
# Keys of the eval config that are not options of an SfM run, or do not change its result (left
# out of the run's cache key).
EVAL_ONLY_KEYS = ("dataset", "methods", "benchmark", "output", "images", "demo", "verbose", "num_threads",
                  "task", "tracks", "perf", "match_cache", "report", "engine")  # engine: where, not what
# Dotted sfm options that change how a run computes, not what it computes (left out of the key too).
NEUTRAL_KEYS = ("refine.feature_store",)
KEY_VERSION = 4  # bump when the way a run is made changes without a config change (4: the global mapper on mapping.num_threads)


class EvalError(RuntimeError):
    """A benchmark that cannot run; the message names the option or file."""


def register_resolvers() -> None:
    """Register `${dfsfm_conf_dir:}` (the absolute path of `conf/`), used by `conf/eval.yaml`'s
    `hydra.searchpath` so that `conf/eval/` groups (`dataset=`, `methods=`) are found from any working
    directory. Call before composing the eval config (eval.py does)."""
    if not OmegaConf.has_resolver("dfsfm_conf_dir"):
        OmegaConf.register_new_resolver("dfsfm_conf_dir", lambda: str(CONF_DIR))


# ---- methods -------------------------------------------------------------------------------------
def method_config(cfg: DictConfig, overrides, conf_dir: Path = CONF_DIR, method: str = "?") -> DictConfig:
    """A copy of `cfg` with a method's overrides applied (see the module docstring)."""
    out = OmegaConf.create(OmegaConf.to_container(cfg, resolve=False))
    for ov in overrides or []:
        ov = str(ov)
        if "=" not in ov:
            raise EvalError(f"methods.{method}: override {ov!r} is not key=value")
        key, value = ov.split("=", 1)
        key = key.strip()
        group = conf_dir / key
        if "." not in key and "/" not in key and group.is_dir():
            option = group / f"{value.strip()}.yaml"
            if not option.is_file():
                choices = sorted(p.stem for p in group.glob("*.yaml"))
                raise EvalError(f"methods.{method}: {key}={value}: no {option} (choices: {', '.join(choices)})")
            out[key] = OmegaConf.load(option)
            continue
        if OmegaConf.select(out, key, default="__missing__") == "__missing__":
            raise EvalError(f"methods.{method}: override {ov!r}: no option {key!r} in the sfm config")
        OmegaConf.update(out, key, yaml.safe_load(value), merge=False)
    return out


def run_key(sfm_cfg: DictConfig, unit: EvalUnit) -> str:
    """Hash of the resolved sfm options of a run and of its images (names and contents)."""
    opts = OmegaConf.to_container(sfm_cfg, resolve=True)
    for k in EVAL_ONLY_KEYS:
        opts.pop(k, None)
    for dotted in NEUTRAL_KEYS:
        section, _, k = dotted.rpartition(".")
        opts.get(section, {}).pop(k, None)
    images = [(n, file_sha1(unit.image_paths[n])) for n in unit.names]
    intr = None if unit.intrinsics is None else [np.round(unit.intrinsics[n], 9).tolist() for n in unit.names]
    refine = opts.get("refine", {})
    weights = None
    from ..sfm.refinement import refiner_kind

    if refine.get("iterations") and refiner_kind(refine.get("refiner", True)) == "learned":  # weights by content
        from ..models.checkpoint import DEFAULT_CHECKPOINT

        ckpt = Path(str(refine.get("ckpt") or DEFAULT_CHECKPOINT)).expanduser()
        weights = file_sha1(ckpt) if ckpt.is_file() else str(ckpt)
    blob = json.dumps({"v": KEY_VERSION, "sfm": opts, "images": images, "refiner_weights": weights,
                       "intrinsics": intr if opts.get("camera", {}).get("known_intrinsics") else None},
                      sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()


@dataclass
class RunResult:
    run_dir: Path
    key: str
    status: str  # "ok" | "failed"
    error: str | None
    summary: dict | None
    cached: bool


def run_unit(sfm_cfg: DictConfig, unit: EvalUnit, run_dir: Path, key: str, progress: bool) -> RunResult:
    """Run SfM on `unit` in `run_dir` unless a finished run with the same key is there."""
    record = run_dir / "eval_run.json"
    if record.is_file():
        rec = json.loads(record.read_text())
        if rec.get("key") == key and rec.get("status") in ("ok", "failed"):
            summ = run_dir / "summary.json"
            summary = json.loads(summ.read_text()) if summ.is_file() else None
            final = (summary or {}).get("final_model", "coarse")
            if rec["status"] == "failed" or (summary is not None and (run_dir / final).is_dir()):
                return RunResult(run_dir, key, rec["status"], rec.get("error"), summary, True)
    scene_dir = materialize(unit, run_dir.parents[1] / "_inputs" / (unit.bag or "all"))
    cfg = OmegaConf.create(OmegaConf.to_container(sfm_cfg, resolve=True))
    cfg.images = str(scene_dir)
    cfg.output = str(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    status, error, summary = "ok", None, None
    try:
        summary = run_sfm(cfg, progress=progress)
    except SfMError as e:
        status, error = "failed", str(e)
        log.warning("%s: %s", unit.id, e)
        summ = run_dir / "summary.json"
        summary = json.loads(summ.read_text()) if summ.is_file() else None
    atomic_write_text(record, json.dumps({"key": key, "status": status, "error": error}, indent=2))
    return RunResult(run_dir, key, status, error, summary, False)


# ---- metrics of one run --------------------------------------------------------------------------
def _finite_or_none(x):
    return None if not np.isfinite(x) else float(x)


def _fallback_matcher(summary: dict | None) -> str | None:
    """The matcher whose model the run kept when it was the coarse stage's second one
    (`mapping.fallback_matcher`), else None."""
    record = (summary or {}).get("matcher_fallback") or {}
    return record.get("matcher") if record.get("kept") else None


def unit_metrics(unit: EvalUnit, result: RunResult, auc_thresholds, gt_cache: dict) -> dict:
    """Pose AUC, registration rate, triangulation accuracy / completeness and stage times of a run."""
    from ..data.colmap_model import read_model
    from ..geometry.pose_errors import focal_error_pct, pairwise_pose_errors, pose_auc, registration_rate
    from .triangulation import accuracy_completeness, cloud_extent, umeyama

    final = (result.summary or {}).get("final_model", "coarse")
    model = read_model(result.run_dir / final) if result.status == "ok" else None

    def registered(m):
        return {im.name: im.cam_from_world for im in m.images.values()
                if im.cam_from_world is not None and im.name in unit.gt_poses}

    est = registered(model) if model is not None else {}
    err = pairwise_pose_errors(unit.gt_poses, est)
    out = {
        "scene": unit.scene, "bag": unit.bag, "images": len(unit.names), "status": result.status,
        "error": result.error, "registered": len(est),
        "registration_rate": registration_rate(unit.names, est),
        "auc": {str(t): v for t, v in pose_auc(err["max"], auc_thresholds).items()},
        "pair_errors_deg": [_finite_or_none(e) for e in err["max"]],
        "points": len(model.points3D) if model is not None else 0,
        "focal_error_pct": focal_error_pct(model, unit.intrinsics) if model is not None else None,
        "warnings": list((result.summary or {}).get("warnings", [])),  # the run's own flags (sfm/evidence.py)
        "fallback_matcher": _fallback_matcher(result.summary),
    }
    # the metric per refinement iteration (0: the coarse model)
    iters = []
    if result.status == "ok":
        folders = ["coarse"] + [f"refined_iter{h['iteration']}" for h in (result.summary or {}).get("refinement", [])]
        for k, folder in enumerate(folders[:-1]):
            e = pairwise_pose_errors(unit.gt_poses, registered(read_model(result.run_dir / folder)))
            iters.append({"iteration": k, "auc": {str(t): v for t, v in pose_auc(e["max"], auc_thresholds).items()}})
        iters.append({"iteration": len(folders) - 1, "auc": out["auc"]})  # the last is the final model
        if unit.intrinsics is not None:  # the model's tracks against the true cameras (and depth)
            from .observations import model_track_checks, read_depths

            depths = read_depths(unit.depths) if unit.depths is not None else None
            for it, folder in zip(iters, folders[:-1] + [final]):
                it.update(model_track_checks(result.run_dir / folder, unit.gt_poses, unit.intrinsics, depths))
            if depths is not None:  # the refiner's uncertainty against the true error of its observations
                from .observations import uncertainty_checks

                out["uncertainty"] = uncertainty_checks(result.run_dir, unit.gt_poses, unit.intrinsics, depths)
    out["per_iteration"] = iters
    # the run's verified pairs graded by the true poses: how many wrong ones passed verification (the
    # run's own count where its inputs carried the truth; graded here for runs from before it did)
    graded = (result.summary or {}).get("ground_truth_verified_pairs")
    if graded is not None:
        out["verified_pairs"] = graded
    elif result.status == "ok" and unit.intrinsics is not None and (result.run_dir / "database.db").is_file():
        from ..sfm.pair_grades import grade_pairs, pair_counts

        try:
            out["verified_pairs"] = pair_counts(grade_pairs(result.run_dir / "database.db", unit.gt_poses,
                                                            unit.intrinsics, tolerance_px=None))
        except Exception as e:  # noqa: BLE001 - a database this study cannot read: the metric is left out
            log.warning("%s: the verified pairs were not graded (%s: %s)", unit.id, type(e).__name__, e)
    stages = (result.summary or {}).get("stages", {})
    out["seconds"] = {k: float(v["seconds"]) for k, v in stages.items()}
    out["seconds_total"] = float(sum(out["seconds"].values()))
    if unit.gt_cloud is not None and unit.tri_thresholds:
        ident = id(unit.gt_cloud)
        if ident not in gt_cache:
            gt_cache.clear()  # one cloud in memory at a time (units of a scene share theirs)
            gt_cache[ident] = unit.gt_cloud.load()
        gt = gt_cache[ident]
        scale = cloud_extent(gt) if unit.tri_relative else 1.0
        taus = [float(t) * scale for t in unit.tri_thresholds]
        names = sorted(est)
        tri = None
        if model is not None and len(names) >= 3 and model.points3D:
            src = np.stack([est[n].center for n in names])
            dst = np.stack([unit.gt_poses[n].center for n in names])
            try:
                sim = umeyama(src, dst)
            except ValueError as e:
                log.warning("%s: no alignment to the ground truth (%s)", unit.id, e)
            else:
                pts = sim.apply(np.stack([p.xyz for p in model.points3D.values()]))
                tri = accuracy_completeness(pts, gt, taus)
        if tri is None:  # no model, or one that cannot be aligned: counts as 0
            tri = {"accuracy": {t: 0.0 for t in taus}, "completeness": {t: 0.0 for t in taus}}
        labels = [str(t) for t in unit.tri_thresholds]
        out["triangulation"] = {
            "thresholds": labels, "relative": unit.tri_relative, "scale": scale,
            "accuracy": dict(zip(labels, tri["accuracy"].values())),
            "completeness": dict(zip(labels, tri["completeness"].values())),
        }
    return out


# ---- the task ------------------------------------------------------------------------------------
def _report_dir(cfg: DictConfig) -> Path:
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        return Path(HydraConfig.get().runtime.output_dir)
    return Path(str(cfg.output)).expanduser()


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def evaluate(cfg: DictConfig, progress: bool = True) -> dict:
    """Run the benchmark described by `cfg` (conf/eval.yaml); returns the results (also written).

    Returns `{"dataset", "methods": {name: overrides}, "units": [{method, id, metrics...}],
    "summary": {method: mean metrics}, "report_dir", "files": {...}}`.
    Raises `EvalError` / `DatasetError` for a bad option, dataset folder or bag list.
    """
    from .report import summarize, write_report

    methods = cfg.get("methods")
    if not methods:
        raise EvalError("methods is empty: give at least one named set of overrides (methods=default)")
    if not isinstance(methods, DictConfig):
        raise EvalError(f"methods must be a mapping name -> list of overrides, got {methods!r}")
    bench = cfg.benchmark
    auc_thresholds = [float(t) for t in bench.auc_thresholds]
    sfm_cfgs = {}
    for name, overrides in methods.items():
        if overrides is not None and not OmegaConf.is_list(overrides):
            raise EvalError(f"methods.{name}: expected a list of overrides, got {overrides!r}")
        sfm_cfgs[str(name)] = method_config(cfg, overrides, method=str(name))
        try:
            validate_config(sfm_cfgs[str(name)])
        except SfMError as e:
            raise EvalError(f"methods.{name}: {e}") from e

    units = load_units(cfg.dataset, progress)
    only = bench.get("only")
    if only:
        only = [str(o) for o in (only if OmegaConf.is_list(only) else [only])]
        known = {u.scene for u in units} | {u.id for u in units}
        bad = [o for o in only if o not in known]
        if bad:
            raise EvalError(f"benchmark.only: {bad[0]!r} is not a scene or bag of dataset "
                            f"{cfg.dataset.name} (scenes: {', '.join(sorted({u.scene for u in units}))})")
        units = [u for u in units if u.scene in only or u.id in only]
    runs_dir = Path(str(bench.runs_dir)).expanduser() / _safe(str(cfg.dataset.name))
    report_dir = _report_dir(cfg)
    report_dir.mkdir(parents=True, exist_ok=True)

    rows = []
    gt_cache: dict = {}
    recall_ks = [int(k) for k in (bench.get("pair_recall") or [])]
    if any(k < 1 for k in recall_ks):
        raise EvalError(f"benchmark.pair_recall={recall_ks} must be retrieval top_k values >= 1")
    for unit in units:
        for name, scfg in sfm_cfgs.items():
            key = run_key(scfg, unit)
            run_dir = runs_dir / _safe(unit.scene) / _safe(unit.bag or "all") / f"{_safe(name)}-{key[:12]}"
            log.info("%s / %s -> %s", name, unit.id, run_dir)
            result = run_unit(scfg, unit, run_dir, key, progress)
            m = unit_metrics(unit, result, auc_thresholds, gt_cache)
            if recall_ks and result.status == "ok":
                m["pair_recall"] = run_pair_recall(run_dir, result.summary, unit.image_paths, recall_ks)
            m.update({"method": name, "id": unit.id, "run_dir": str(run_dir), "key": key,
                      "cached": result.cached})
            out = report_dir / "scenes" / _safe(name) / f"{unit.id}.json"
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(m, indent=2))
            rows.append(m)
    summary = summarize(rows, list(sfm_cfgs))
    results = {
        "dataset": str(cfg.dataset.name),
        "methods": {k: list(v or []) for k, v in OmegaConf.to_container(methods, resolve=True).items()},
        "auc_thresholds": auc_thresholds, "units": rows, "summary": summary, "report_dir": str(report_dir),
    }
    results["files"] = write_report(results, report_dir, plots=bool(bench.get("plots", True)),
                                    html=bool(cfg.get("report", True)))
    return results


__all__ = ["EvalError", "DatasetError", "evaluate", "method_config", "register_resolvers", "run_key",
           "unit_metrics"]
