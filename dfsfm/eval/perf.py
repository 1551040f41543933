"""`python eval.py task=perf`: dfsfm and COLMAP SIFT side by side, in one process, on the same
images: time and peak memory per stage, refinement split into its parts, ratios to SIFT, a scaling
series over synthetic scenes of growing size, fits of how each stage grows, and the machine.

Every run starts cold (its own new output folder: no match cache, no previous model). Outputs in
`perf.output` (default `<output>/perf`): ``perf.csv`` (a row per run), ``perf.md`` (medians per
scene, ratios, fits, machine), ``perf.json`` and ``perf.png``.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import platform
import shutil
import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from ..data.files import atomic_write_text
from ..sfm.options import SfMError
from ..sfm.pipeline import run_sfm, validate_config
from ..sfm.stages import thread_count
from .benchmark import EvalError, method_config

log = logging.getLogger("dfsfm")

COARSE_STAGES = ("inputs", "pairs", "orientation", "matching", "filtering", "quantization", "database",
                 "verification", "mapping")
# sections of a method's config that are the evaluation's, not the run's (left out of the resume key)
PERF_NEUTRAL_KEYS = ("dataset", "methods", "benchmark", "demo", "task", "tracks", "perf", "verbose")
ROW_FILE = "perf_row.json"  # a finished run's row and config key, for perf.resume
ONCE_PER_RUN = ("features", "principal_point")  # refinement parts that do not grow with an iteration's observations


def machine() -> dict:
    import torch

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    from ..sfm.refinement import native_bfloat16, resolve_precision

    return {"cpu": cpu, "cores": thread_count(-1), "torch_threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "python": platform.python_version(), "torch": torch.__version__,
            "cpu_bfloat16": native_bfloat16("cpu"),  # and so what refine.precision=auto is on the CPU:
            "cpu_auto_precision": resolve_precision("auto", "cpu")}


def perf_scenes(cfg: DictConfig, progress: bool = True) -> list[dict]:
    """The scenes of `perf`: the synthetic series and the further renders of `perf.rendered` (each
    generated once into `perf.cache_dir`) and the scene folders, each `{name, folder, views, pairs}`
    for every pairs mode that applies."""
    from ..data.images import list_images
    from ..data.synthetic import SyntheticConfig, SyntheticError, generate

    def render(name: str, option: str, **options) -> Path:
        try:
            return generate(SyntheticConfig(out=str(Path(str(p.cache_dir)) / name), megadepth=False, ply=False,
                                            overwrite=True, **options), progress=progress)
        except (SyntheticError, TypeError) as e:
            raise EvalError(f"{option}: {e}") from e

    p = cfg.perf
    out = []
    syn = p.get("synthetic") or {}
    opts = OmegaConf.to_container(syn.get("options") or {}, resolve=True)
    for n in syn.get("views") or []:
        name = f"synthetic{int(n)}"
        root = render(name, "perf.synthetic", num_views=int(n), **opts)
        for mode in syn.get("pairs") or ["exhaustive"]:
            out.append({"name": name, "folder": str(root), "views": int(n), "pairs": str(mode)})
    for name, options in (p.get("rendered") or {}).items():  # further renders, each its own generator options
        opts = OmegaConf.to_container(options, resolve=True) if options is not None else {}
        if not isinstance(opts, dict) or "num_views" not in opts:
            raise EvalError(f"perf.rendered.{name}: give the generator's options, num_views among them "
                            f"(e.g. {{num_views: 25, width: 3072, height: 2048}}), not {options}")
        root = render(str(name), f"perf.rendered.{name}", **opts)
        out.append({"name": str(name), "folder": str(root), "views": int(opts["num_views"]), "pairs": "exhaustive"})
    for folder in p.get("scenes") or []:
        root = Path(str(folder)).expanduser()
        images = root / "images" if (root / "images").is_dir() else root
        if not images.is_dir():
            raise EvalError(f"perf.scenes: {root} is not a folder of images or a scene folder")
        out.append({"name": root.name, "folder": str(root), "views": len(list_images(images)), "pairs": "exhaustive"})
    if not out:
        raise EvalError("perf: no scenes (perf.synthetic.views, perf.rendered and perf.scenes are all empty)")
    return out


def run_perf(cfg: DictConfig, progress: bool = True) -> dict:
    """Every (scene, pairs mode, method, repeat) run cold; returns `{machine, rows, table, fits,
    files}` (also written)."""
    p = cfg.perf
    methods = p.get("methods")
    if not methods:
        raise EvalError("perf.methods is empty: give named override lists (e.g. dfsfm: [], sift: [matcher=sift])")
    repeats = int(p.get("repeats", 1))
    resume = bool(p.get("resume", False))
    if repeats < 1:
        raise EvalError(f"perf.repeats={repeats} must be >= 1")
    out_dir = Path(str(p.get("output") or Path(str(cfg.output)) / "perf")).expanduser()
    out_dir.mkdir(parents=True, exist_ok=True)
    scenes = perf_scenes(cfg, progress)
    configs = {}
    for scene in scenes:
        for name, overrides in methods.items():
            ov = list(overrides or []) + [f"pairs={scene['pairs']}", f"images={scene['folder']}"]
            try:
                c = method_config(cfg, ov, method=str(name))
                validate_config(c)
            except SfMError as e:
                raise EvalError(f"perf.methods.{name}: {e}") from e
            configs[(scene["name"], scene["pairs"], str(name))] = c
    rows = []
    for scene in scenes:
        for k in range(repeats):
            for name in methods:
                c = configs[(scene["name"], scene["pairs"], str(name))]
                run = out_dir / "runs" / f"{scene['name']}-{scene['pairs']}" / str(name) / f"r{k}"
                c.output = str(run)
                c.match_cache = None
                key = run_key(c)
                done = _finished_row(run, key) if resume else None
                if done is not None:
                    log.info("perf: %s (%s pairs), %s, run %d: finished before, row kept (perf.resume)",
                             scene["name"], scene["pairs"], name, k + 1)
                    rows.append(done)
                    continue
                shutil.rmtree(run, ignore_errors=True)  # cold: no cache, no earlier model
                log.info("perf: %s (%s pairs), %s, run %d", scene["name"], scene["pairs"], name, k + 1)
                row = _row(scene, str(name), k, c, run, progress)
                run.mkdir(parents=True, exist_ok=True)
                atomic_write_text(run / ROW_FILE, json.dumps({"key": key, "row": row}, indent=1))
                rows.append(row)
    table = summarize(rows, list(methods))
    fits = growth(rows, list(methods))
    result = {"machine": machine(), "rows": rows, "table": table, "fits": fits}
    result["files"] = write_perf(result, out_dir)
    return result


def run_key(cfg: DictConfig) -> str:
    """What decides a perf run's timings: its resolved config without the evaluation's own sections."""
    opts = OmegaConf.to_container(cfg, resolve=True)
    for k in PERF_NEUTRAL_KEYS:
        opts.pop(k, None)
    text = json.dumps(opts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _finished_row(run: Path, key: str) -> dict | None:
    """The row of a run finished before with the same config (`perf.resume`), else None."""
    try:
        saved = json.loads((run / ROW_FILE).read_text())
    except (OSError, ValueError):
        return None
    row = saved.get("row") if saved.get("key") == key else None
    if row is not None and "refinement_iterations" not in row:  # a row of an earlier version
        try:
            row["refinement_iterations"] = refinement_iterations(json.loads((run / "summary.json").read_text()))
        except (OSError, ValueError):
            row["refinement_iterations"] = []
    return row


def _row(scene: dict, method: str, repeat: int, cfg: DictConfig, run: Path, progress: bool) -> dict:
    start = time.perf_counter()
    row = {"scene": scene["name"], "views": scene["views"], "pairs_mode": scene["pairs"], "method": method,
           "repeat": repeat, "status": "ok", "error": None}
    try:
        summary = run_sfm(cfg, progress=progress)
    except SfMError as e:
        row.update(status="failed", error=str(e))
        summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").is_file() else {}
    row["wall_seconds"] = round(time.perf_counter() - start, 3)
    stages = summary.get("stages") or {}
    row["stages"] = {k: v["seconds"] for k, v in stages.items()}
    row["peak_memory_mb"] = max((v["peak_memory_mb"] for v in stages.values()), default=None)
    row["coarse_seconds"] = round(sum(v for k, v in row["stages"].items() if k in COARSE_STAGES), 3)
    row["refinement_seconds"] = round(sum(v for k, v in row["stages"].items() if k.startswith("refine_iter")), 3)
    row["pairs"] = summary.get("pairs")
    row["registered"] = (summary.get(summary.get("final_model", "coarse")) or {}).get("registered_images")
    hist = summary.get("refinement") or []
    row["refined_observations"] = int(sum(h.get("refined_observations", 0) for h in hist))
    parts: dict[str, float] = {}
    for h in hist:
        for key, v in (h.get("seconds_by_part") or {}).items():
            parts[key] = round(parts.get(key, 0.0) + v, 3)
    row["refinement_parts"] = parts
    row["refinement_iterations"] = refinement_iterations(summary)
    row["refinement_peak_memory_mb"] = max((stages[f"refine_iter{h['iteration']}"]["peak_memory_mb"] for h in hist),
                                           default=None)
    row["ba_bytes_per_observation"] = max((h["ba_peak_bytes_per_observation"] for h in hist
                                           if "ba_peak_bytes_per_observation" in h), default=None)
    row["observations"] = (summary.get("coarse") or {}).get("observations")
    features = summary.get("refiner_features") or {}
    row["feature_computations_per_image"] = features.get("max_computed_per_image")
    row["feature_store_reads"] = features.get("read_from_store")
    return row


def _median(values):
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else None


def summarize(rows: list[dict], methods: list[str]) -> list[dict]:
    """Medians per (scene, pairs mode): each method's wall time, and the first method's ratios to
    the last (by default dfsfm to COLMAP SIFT), its matching rate and refinement rates. A method
    whose every run failed (SIFT on views it cannot match) still gets the median time those runs
    took and `<method>_failed`; the ratios are then to that time, the cost of trying it."""
    base, ref = methods[0], methods[-1]
    out = []
    keys = sorted({(r["scene"], r["pairs_mode"], r["views"]) for r in rows}, key=lambda k: (k[2], k[0], k[1]))
    for scene, mode, views in keys:
        runs = {m: [r for r in rows if (r["scene"], r["pairs_mode"], r["method"]) == (scene, mode, m)] for m in methods}
        mine = {m: [r for r in rs if r["status"] == "ok"] or [r for r in rs if r["status"] == "failed"]
                for m, rs in runs.items()}
        entry = {"scene": scene, "pairs_mode": mode, "views": views}
        for m in methods:
            entry[f"{m}_seconds"] = _median([r["wall_seconds"] for r in mine[m]])
            entry[f"{m}_failed"] = bool(mine[m]) and all(r["status"] != "ok" for r in mine[m])
        b, s = mine[base], mine[ref]
        if b and s and base != ref and not entry[f"{base}_failed"]:
            entry["ratio"] = entry[f"{base}_seconds"] / entry[f"{ref}_seconds"]
            entry["coarse_ratio"] = _median([r["coarse_seconds"] for r in b]) / entry[f"{ref}_seconds"]
        if b and not entry[f"{base}_failed"]:
            match = _median([r["stages"].get("matching") for r in b])
            entry["pairs"] = b[0]["pairs"]
            entry["matching_pairs_per_s"] = b[0]["pairs"] / match if match and b[0]["pairs"] else None
            obs = b[0]["refined_observations"]
            ref_s = _median([r["refinement_parts"].get("refiner") for r in b])
            entry["refined_observations"] = obs
            entry["refiner_obs_per_s"] = obs / ref_s if obs and ref_s else None
            refine = _median([r["refinement_seconds"] for r in b])
            entry["refinement_obs_per_s"] = obs / refine if obs and refine else None
            ba = _median([r["refinement_parts"].get("bundle_adjustment") for r in b])
            entry["ba_ms_per_1000_obs"] = 1000 * ba / (obs / 1000) if obs and ba else None
            entry["ba_bytes_per_obs"] = _median([r.get("ba_bytes_per_observation") for r in b])
            entry["peak_memory_mb"] = _median([r["peak_memory_mb"] for r in b])
            entry["refinement_peak_memory_mb"] = _median([r.get("refinement_peak_memory_mb") for r in b])
            entry["feature_computations_per_image"] = max((r.get("feature_computations_per_image") or 0 for r in b),
                                                          default=None)
            entry["registered"] = b[0]["registered"]
        out.append(entry)
    return out


def growth(rows: list[dict], methods: list[str]) -> dict:
    """How each stage of the first method grows over the synthetic series (exhaustive pairs when
    the series has them, else its first pairs mode): the exponent b of seconds ~ a * views^b (least
    squares in log-log), and refinement seconds against refined observations."""
    base = methods[0]
    series = [r for r in rows if r["method"] == base and r["status"] == "ok" and r["scene"].startswith("synthetic")]
    modes = list(dict.fromkeys(r["pairs_mode"] for r in series))
    mode = "exhaustive" if "exhaustive" in modes else (modes[0] if modes else None)
    series = [r for r in series if r["pairs_mode"] == mode]
    if len({r["views"] for r in series}) < 2:
        return {}
    fits = {"pairs": mode}
    stages = sorted({k for r in series for k in r["stages"]})
    for stage in stages + ["wall_seconds"]:
        pts = [(r["views"], r["wall_seconds"] if stage == "wall_seconds" else r["stages"].get(stage)) for r in series]
        pts = [(v, s) for v, s in pts if s and s > 0]
        if len({v for v, _ in pts}) >= 2:
            x, y = np.log([v for v, _ in pts]), np.log([s for _, s in pts])
            fits[f"{stage} ~ views^b"] = round(float(np.polyfit(x, y, 1)[0]), 2)
    pts = [(r["refined_observations"], r["refinement_seconds"]) for r in series
           if r["refined_observations"] and r["refinement_seconds"]]
    if len({o for o, _ in pts}) >= 2:
        x, y = np.log([o for o, _ in pts]), np.log([s for _, s in pts])
        fits["refinement ~ observations^b"] = round(float(np.polyfit(x, y, 1)[0]), 2)
    fits.update(iteration_fit([it for r in series for it in r.get("refinement_iterations") or []]))
    return fits


def iteration_fit(iterations: list) -> dict:
    """Refinement iterations `[(observations, seconds), ...]` (the once-per-run parts left out,
    `refinement_iterations`): the least-squares line seconds = a * observations + c, its R² and the
    log-log exponent; {} with fewer than two distinct sizes. Iterations of under 1,000 observations
    are left out (fixed costs)."""
    pts = [(float(o), float(t)) for o, t in iterations if o >= 1000 and t > 0]
    if len({o for o, _ in pts}) < 2:
        return {}
    x, y = np.array([o for o, _ in pts]), np.array([t for _, t in pts])
    a, c = np.polyfit(x, y, 1)
    resid = y - (a * x + c)
    r2 = 1.0 - float((resid ** 2).sum() / max(((y - y.mean()) ** 2).sum(), 1e-12))
    return {"refinement iteration ms per observation": round(float(a) * 1e3, 3),
            "refinement iteration intercept s": round(float(c), 2), "refinement iteration R2": round(r2, 3),
            "refinement iteration ~ observations^b": round(float(np.polyfit(np.log(x), np.log(y), 1)[0]), 2),
            "refinement iterations fitted": len(pts)}



def refinement_iterations(summary: dict) -> list:
    """`(refined observations, seconds without the once-per-run parts)` of each refinement iteration
    of a run's `summary.json`: DISK's features (computed once per image per run) and the
    principal-point trial (once, in the last iteration)."""
    out = []
    for h in summary.get("refinement") or []:
        parts = h.get("seconds_by_part") or {}
        seconds = float(h.get("seconds", 0.0)) - sum(float(parts.get(k, 0.0)) for k in ONCE_PER_RUN)
        out.append([int(h.get("refined_observations", 0)), round(seconds, 3)])
    return out


def _fmt(v, digits=1):
    if v is None:
        return "-"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def perf_markdown(result: dict, methods: list[str]) -> str:
    base, ref = methods[0], methods[-1]
    head = (["scene", "views", "pairs"] + [f"{m} s" for m in methods]
            + [f"{base}/{ref}", f"coarse/{ref}", "matching pairs/s", "refined obs", "refiner obs/s",
               "refinement obs/s", "BA ms/1000 obs", "BA B/obs", "features / image", "refinement peak MB",
               "peak MB"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for e in result["table"]:
        cells = [e["scene"], str(e["views"]), e["pairs_mode"]] + [
            _fmt(e.get(f"{m}_seconds")) + (" (fails)" if e.get(f"{m}_failed") else "") for m in methods]
        cells += [_fmt(e.get("ratio"), 2), _fmt(e.get("coarse_ratio"), 2), _fmt(e.get("matching_pairs_per_s"), 2),
                  _fmt(e.get("refined_observations")), _fmt(e.get("refiner_obs_per_s"), 0),
                  _fmt(e.get("refinement_obs_per_s"), 0), _fmt(e.get("ba_ms_per_1000_obs"), 0),
                  _fmt(e.get("ba_bytes_per_obs"), 0), _fmt(e.get("feature_computations_per_image")),
                  _fmt(e.get("refinement_peak_memory_mb"), 0), _fmt(e.get("peak_memory_mb"), 0)]
        lines.append("| " + " | ".join(cells) + " |")
    m = result["machine"]
    lines += ["", f"machine: {m['cpu']}, {m['cores']} cores, torch {m['torch']} with {m['torch_threads']} "
                  f"threads, CUDA: {m['cuda'] or 'none'}"
                  + (f", refine.precision=auto on the CPU: {m['cpu_auto_precision']}" if "cpu_auto_precision" in m else "")]
    if result["fits"]:
        lines += ["", "growth over the synthetic series: " + ", ".join(f"{k}: {v}" for k, v in result["fits"].items())]
    return "\n".join(lines) + "\n"


def write_perf(result: dict, folder: Path) -> dict:
    methods = list(dict.fromkeys(r["method"] for r in result["rows"]))
    files = {}
    stage_names = sorted({k for r in result["rows"] for k in r["stages"]})
    part_names = sorted({k for r in result["rows"] for k in r["refinement_parts"]})
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["scene", "views", "pairs_mode", "method", "repeat", "status", "wall_seconds", "coarse_seconds",
                "refinement_seconds", "peak_memory_mb", "pairs", "registered", "observations", "refined_observations",
                "ba_bytes_per_observation", "feature_computations_per_image"]
               + [f"stage_{s}" for s in stage_names] + [f"refinement_{p}" for p in part_names])
    for r in result["rows"]:
        w.writerow([r["scene"], r["views"], r["pairs_mode"], r["method"], r["repeat"], r["status"], r["wall_seconds"],
                    r["coarse_seconds"], r["refinement_seconds"], r["peak_memory_mb"], r["pairs"], r["registered"],
                    r["observations"], r["refined_observations"], r.get("ba_bytes_per_observation"),
                    r.get("feature_computations_per_image")]
                   + [r["stages"].get(s) for s in stage_names] + [r["refinement_parts"].get(p) for p in part_names])
    for name, text in (("perf.csv", buf.getvalue()), ("perf.md", perf_markdown(result, methods)),
                       ("perf.json", json.dumps({k: v for k, v in result.items() if k != "files"}, indent=2))):
        atomic_write_text(folder / name, text)
        files[name] = str(folder / name)
    if _plot(result, methods, folder / "perf.png"):
        files["perf.png"] = str(folder / "perf.png")
    return files


def _plot(result: dict, methods: list[str], path: Path) -> bool:
    from .report import _pyplot, _save

    plt = _pyplot()
    series = [r for r in result["rows"] if r["status"] == "ok" and r["scene"].startswith("synthetic")
              and r["pairs_mode"] == "exhaustive"]
    if plt is None or not series:
        return False
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4), dpi=100)
    base = methods[0]
    mine = sorted((r for r in series if r["method"] == base), key=lambda r: r["views"])
    for stage in sorted({k for r in mine for k in r["stages"]}):
        pts = [(r["views"], r["stages"].get(stage)) for r in mine if r["stages"].get(stage)]
        if pts and max(s for _, s in pts) >= 0.5:  # the stages that matter
            a.plot(*zip(*pts), marker="o", label=f"{base} {stage}")
    shades = ["k", "0.45", "0.7"]  # the whole runs: the first method, then the others, in greys
    for n, m in enumerate(methods):
        pts = sorted((r["views"], r["wall_seconds"]) for r in series if r["method"] == m)
        if pts:
            a.plot(*zip(*pts), marker="s^vD"[n % 4], linestyle="--", color=shades[min(n, len(shades) - 1)],
                   label=f"{m} (total)")
    a.set_xscale("log")
    a.set_yscale("log")
    a.set_xlabel("views")
    a.set_ylabel("seconds")
    a.set_title("time per stage vs views (exhaustive pairs)")
    a.legend(fontsize=6)
    a.grid(alpha=0.3, which="both")
    pts = sorted((r["refined_observations"], r["refinement_seconds"], r["refinement_peak_memory_mb"])
                 for r in mine if r["refined_observations"])
    if pts:
        o, s, mem = zip(*pts)
        b.plot(o, s, marker="o", label="refinement seconds")
        b.set_xlabel("refined observations (all iterations)")
        b.set_ylabel("seconds")
        b2 = b.twinx()
        b2.plot(o, mem, marker="^", color="tab:red", label="peak memory (MB)")
        b2.set_ylabel("peak memory (MB)")
        b.set_title("refinement vs observations")
        b.grid(alpha=0.3)
    _save(plt, fig, path)
    return True


def perf_report(result: dict) -> str:
    methods = list(dict.fromkeys(r["method"] for r in result["rows"]))
    return perf_markdown(result, methods) + f"\nfiles: {', '.join(result['files'].values())}"
