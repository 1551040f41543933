"""The SfM task: images -> pairs -> detector-free matches -> quantized keypoints -> COLMAP coarse
model -> iterative refinement (dfsfm/sfm/refinement.py).

`run_sfm(cfg)` is what `sfm.py` calls (tests call it with a composed config). Outputs in
`cfg.output`:

```
cache/                 per-pair match cache (HDF5, keyed by matcher config; a rerun skips done pairs)
database.db            COLMAP database of the quantized keypoints and matches
coarse/                the largest coarse model (COLMAP binary)
coarse_models/<k>/     every model COLMAP returned (when there is more than one)
coarse.ply             its points
refined_iter<k>/       the model after refinement iteration k
refined/, refined.ply  the final refined model and its points
uncertainty.h5         the refiner's uncertainty of every refined observation, per iteration (sfm/uncertainty.py)
summary.json           counts, errors, time and peak memory per stage and per refinement iteration
report.html            the run in one page: 3D model per iteration, images, stages, example tracks
config.yaml, sfm.log   the run's configuration and log
previous/              the results of the run before this one, moved aside when this one started
```

The stages' parts live beside it: `inputs` (the images), `cameras`, `stages` (time, memory, fault
points), `options` (checks, `SfMError`), `colmap` (pycolmap), `match_cache`, `matchers`, `pairs`,
`orientation`, `filters`, `quantization`, `coarse_settings` (quantization, verification, mapping),
`refinement`, `uncertainty` (the refiner's per-observation uncertainty file), `evidence` (the final
model's checks), `report`, `engine` (where matching and the refiner's chunks run: here, or on Ray
workers). This module is the one that reads the configuration: `validate_config`
builds each stage's checked settings once (their `from_config`) and the stages take those.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from contextlib import nullcontext
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from ..data.files import FolderLock, FolderLockedError, atomic_write_text, file_sha1
from .cameras import CameraSettings, build_cameras, distortion_choice, distortion_mode, focal_warnings
from .coarse_settings import MATCHER_CONFIGS, MappingSettings, QuantizationSettings, VerificationSettings
from .engine import EngineSettings, make_engine
from .filters import FilterSettings
from .inputs import ImageSet, InputSettings, resolve_inputs
from .options import NoModelError, SfMError, error_line
from .stages import StageLog, fault_point, thread_count

if TYPE_CHECKING:
    from .evidence import CheckSettings
    from .orientation import OrientationSettings
    from .refinement import RefineSettings

log = logging.getLogger("dfsfm")


# ---- the task ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSettings:
    """Every stage's checked settings, built once from the configuration (`validate_config`) and
    handed to the stages; the stages never read the configuration themselves."""

    inputs: InputSettings
    camera: CameraSettings
    orientation: OrientationSettings
    filters: FilterSettings
    quantization: QuantizationSettings
    verification: VerificationSettings
    mapping: MappingSettings
    refine: RefineSettings
    checks: CheckSettings
    engine: EngineSettings = EngineSettings()


def validate_config(cfg: DictConfig) -> RunSettings:
    """Every option a run reads, checked before anything runs: each stage's settings (their
    `from_config`), then what ties stages together; `SfMError` naming the first bad option.
    Returns the settings."""
    from .evidence import CheckSettings
    from .orientation import OrientationSettings
    from .refinement import RefineSettings

    try:
        settings = RunSettings(
            inputs=InputSettings.from_config(cfg), camera=CameraSettings.from_config(cfg.camera),
            orientation=OrientationSettings.from_config(cfg.orientation),
            filters=FilterSettings.from_config(cfg.filters),
            quantization=QuantizationSettings.from_config(cfg.quantization),
            verification=VerificationSettings.from_config(cfg.verification),
            mapping=MappingSettings.from_config(cfg.mapping), refine=RefineSettings.from_config(cfg.refine),
            checks=CheckSettings.from_config(cfg.get("checks")), engine=EngineSettings.from_config(cfg.get("engine")))
    except ValueError as e:
        raise SfMError(str(e)) from e
    if settings.mapping.mapper == "known_poses":
        if cfg.matcher.get("name") == "sift":
            raise SfMError("mapping.mapper=known_poses needs a dfsfm matcher (matcher=sift writes its own cameras)")
        if not settings.camera.known_intrinsics:  # known poses come with K
            settings = replace(settings, camera=replace(settings.camera, known_intrinsics=True))
    return settings


def _atomic_write_json(path: Path, data: dict) -> None:
    atomic_write_text(path, json.dumps(data, indent=2))


def cache_folder(cfg: DictConfig, out: Path) -> Path:
    """The run's cache: `match_cache` when given (shared by runs on the same images), else
    `<output>/cache`. It holds the matches and the refiner's features (`refiner_features/`)."""
    return Path(str(cfg.match_cache)).expanduser() if cfg.get("match_cache") else out / "cache"


class ChunkMatcher:
    """Matches chunks of pair jobs `((a, b), reverse)` (a reverse job matches image b to image a):
    what an engine's worker holds for matching (`dfsfm.sfm.engine`). `match(chunk)` gives each job
    `(Matches in stored pixels, None, None)`, or `(None, error, traceback)` where the matcher raised
    on the pair (it is left out). Images are turned upright (`turns`: name -> quarter turns) before
    matching and the points turned back. A chunk is matched in batches of the matcher's
    `batch_size`; a batch that raises is matched pair by pair."""

    def __init__(self, matcher, load, turns: dict[str, int], sizes: dict[str, tuple[int, int]]):
        self.matcher, self.load, self.turns, self.sizes = matcher, load, turns, sizes

    def _turn(self, name: str) -> int:
        return self.turns.get(name, 0) % 4

    def _run(self, chunk):
        from .matchers import Matches
        from .orientation import rotate_image, unrotate_points

        def back(points, name):  # matcher points of the upright image -> stored pixels
            k = self._turn(name)
            return points if k == 0 else unrotate_points(points, k, self.sizes[name])

        names = [(b, a) if rev else (a, b) for (a, b), rev in chunk]
        outs = self.matcher.match_batch([(rotate_image(self.load(f), self._turn(f)),
                                          rotate_image(self.load(s), self._turn(s))) for f, s in names])
        return [(Matches(back(m.kpts0, f), back(m.kpts1, s), m.scores), None, None) for m, (f, s) in zip(outs, names)]

    def _guarded(self, chunk):
        try:
            return self._run(chunk)
        except MemoryError:
            raise
        except Exception as e:  # noqa: BLE001 - a matcher on odd data; reported per pair
            if len(chunk) > 1:
                return [r for job in chunk for r in self._guarded([job])]
            import traceback

            return [(None, f"{type(e).__name__}: {e}", traceback.format_exc())]

    @property
    def batch_size(self) -> int:
        """Pairs per network call: the matcher's `batch_size` (1 without one)."""
        return max(1, int(getattr(self.matcher, "batch_size", 1) or 1))

    def match(self, chunk) -> list:
        batch = self.batch_size
        return [r for k in range(0, len(chunk), batch) for r in self._guarded(chunk[k:k + batch])]


def chunk_matcher(matcher_spec: dict, paths: dict[str, str], turns: dict[str, int],
                  sizes: dict[str, tuple[int, int]], device: str | None) -> ChunkMatcher:
    """A worker's `ChunkMatcher` (the `build` of matching's `Work`): the matcher of `matcher_spec`
    (on `device` when given) over the images at `paths`."""
    spec = dict(matcher_spec)
    if device is not None:
        members = spec.get("members")
        if isinstance(members, dict):  # an ensemble: each member's device (members by name or in a list)
            spec["members"] = {k: {**m, "device": device} for k, m in members.items()}
        elif isinstance(members, (list, tuple)):
            spec["members"] = [{**m, "device": device} for m in members]
        else:
            spec["device"] = device
    images = ImageSet(Path("."), list(paths), sizes, {n: Path(p) for n, p in paths.items()})
    return ChunkMatcher(instantiate(spec), images.load, turns, sizes)


def match_pairs(cfg: DictConfig, images: ImageSet, pairs: list[tuple[str, str]], out: Path,
                progress: bool = True, both_ways: bool = False, orientation=None, engine=None):
    """Run the matcher on every pair not in the cache, on `engine`'s workers (`dfsfm.sfm.engine`;
    None: in this process).

    With an `orientation` (`dfsfm.sfm.orientation.OrientationResult`), both images of a pair are
    turned upright before matching; points come back in stored pixels.
    Returns ({pair: Matches}, {pair: Matches of the reverse matching, image 1 -> image 0} (empty
    unless `both_ways`), matcher name).
    """
    from .engine import LocalEngine, Work, chunked
    from .match_cache import CorruptEntryError, MatchCache
    from .matchers import Matches

    engine = LocalEngine() if engine is None else engine
    matcher = instantiate(cfg.matcher)
    cache_dir = cache_folder(cfg, out)
    cache_dir.mkdir(parents=True, exist_ok=True)

    # Cache entries are keyed by image content too: a rerun on edited or different images with the
    # same names never reuses stale matches. A reverse matching is stored under its own key.
    used = {x for p in pairs for x in p}
    digest = {n: (images.digests.get(n) or file_sha1(images.paths[n]))[:16] for n in used}
    turns = {n: k % 4 for n, k in (orientation.rotations.items() if orientation is not None else ()) if k % 4}

    def tag(name):
        return f"{name}#{digest[name]}" + (f"@rot{90 * turns[name]}" if name in turns else "")

    def key(job):
        (a, b), reverse = job
        first, second = (b, a) if reverse else (a, b)
        return (tag(first) + ("#reverse" if reverse else ""), tag(second))

    local = ChunkMatcher(matcher, images.load, turns, images.sizes)
    work = Work("matcher", chunk_matcher, (
        OmegaConf.to_container(cfg.matcher, resolve=True), {n: str(images.paths[n]) for n in sorted(used)}, turns,
        {n: images.sizes[n] for n in sorted(used)}, engine.settings.device))
    failed: dict = {}  # job -> error of a pair the matcher could not match

    def match_into(cache, todo, desc):
        batch = local.batch_size
        # a worker's chunk is whole batches: the network sees the batches a local run gives it
        step = batch * -(-engine.settings.chunk_pairs // batch) if engine.distributed else batch
        chunks = chunked(todo, step)
        done = 0
        with tqdm(total=len(todo), desc=desc, unit="pair", disable=not progress) as bar:
            for k, results in engine.map(work, "match", chunks, local=local):
                for job, (m, error, trace) in zip(chunks[k], results):
                    if m is not None:
                        cache.put(key(job), m)
                        continue
                    failed[job] = error  # left out, not cached: a rerun tries it again
                    log.warning("matching (%s, %s) failed, the pair is left out: %s", *job[0], error)
                    log.debug("matcher traceback:\n%s", trace)
                cache.flush()  # every finished pair is on disk: a killed run loses only the chunks at hand
                bar.update(len(chunks[k]))
                done += len(chunks[k])
                fault_point(f"matched:{done}")

    def read(cache, job):
        if job in failed:
            return Matches(np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, np.float32))
        return cache.get(key(job))

    jobs = [(p, False) for p in pairs] + ([(p, True) for p in pairs] if both_ways else [])
    try:  # a cache shared by several output folders takes one run at a time
        cache_lock = FolderLock(cache_dir, "match cache").acquire() if cache_dir != out / "cache" else None
    except FolderLockedError as e:
        raise SfMError(str(e)) from e
    try:
        with cache_lock or nullcontext(), MatchCache(cache_dir, matcher.config_key()) as cache:
            todo = [j for j in jobs if key(j) not in cache]
            if len(todo) < len(jobs):
                log.info("match cache: %d of %d pairs already matched", len(jobs) - len(todo), len(jobs))
            match_into(cache, todo, f"matching ({matcher.name})")
            found = {}
            damaged = []
            for job in jobs:
                try:
                    found[job] = read(cache, job)
                except CorruptEntryError as e:
                    log.warning("%s; matching the pair again", e)
                    cache.discard(key(job))
                    damaged.append(job)
            if damaged:
                match_into(cache, damaged, f"rematching ({matcher.name})")
                found.update({job: read(cache, job) for job in damaged})
            if failed and len(failed) == len(jobs):
                first = next(iter(failed.values()))
                raise SfMError(f"matcher={matcher.name} failed on every pair (first error: {first}); run with "
                               "verbose=true for the traceback")
            forward = {p: found[(p, False)] for p in pairs}
            backward = {p: found[(p, True)] for p in pairs} if both_ways else {}
    finally:
        engine.release("matcher")  # the workers' matchers (and GPUs) go back before refinement
    return forward, backward, matcher


def filter_matches(f: FilterSettings, images: ImageSet, forward: dict, backward: dict):
    """Apply the filters `f` to every pair; returns the kept matches and removed counts per filter."""
    from .filters import apply_filters

    need_images = f.background.enabled

    def image(name):
        return images.load(name) if need_images else None

    kept, totals = {}, {}
    for (a, b), m in forward.items():
        kept[(a, b)], removed = apply_filters(f, m, image(a), image(b), backward.get((a, b)))
        for k, v in removed.items():
            totals[k] = totals.get(k, 0) + v
    return kept, totals


def coarse_sfm(cfg: DictConfig, settings: RunSettings, images: ImageSet, out: Path, stages: StageLog, summary: dict,
               progress: bool = True, engine=None):
    """Pairs, matching, filtering, quantization, database, verification and mapping; returns the
    models COLMAP built, best first, the database path and each image's quarter turns that make it
    upright (`dfsfm.sfm.orientation`; empty for SIFT) (the `summary` is filled in). `cfg` gives the
    matcher, the pair selection and the run's seed and threads; the stages' options come checked in
    `settings` (`validate_config`). Matching runs on `engine`'s workers (None: here)."""
    from . import colmap
    from .quantization import build_keypoints, quantize_matches

    camera, verification, mapping = settings.camera, settings.verification, settings.mapping
    cameras, image_camera, focal_sources = build_cameras(camera, images)
    summary["cameras"] = {"count": len(cameras), "mode": focal_sources.pop("mode"),
                          "focal_sources": focal_sources}
    image_ids = {name: k + 1 for k, name in enumerate(images.names)}
    db_path = out / "database.db"
    matcher_name = cfg.matcher.get("name", "unknown")
    cell = 0  # the quantization cell of the keypoints in the database (SIFT's: none)
    turns: dict[str, int] = {}

    if matcher_name == "sift":
        ransac_px = verification.max_error_px(cell)
        pairs_mode = cfg.pairs.get("_target_", "").rsplit(".", 1)[-1]
        n_all = len(images.names) * (len(images.names) - 1) // 2
        selected = None  # retrieval (or auto above its threshold): COLMAP matches the same pairs as dfsfm
        if pairs_mode not in ("ExhaustivePairs", "SequentialPairs"):
            with stages.stage("pairs"):
                selected = instantiate(cfg.pairs)(images.names, images.load)
            if len(selected) == n_all:
                selected = None  # every pair: exhaustive matching
        with stages.stage("matching"):
            try:
                colmap.sift_database(db_path, images.image_dir, images.names, summary["cameras"]["mode"] == "single",
                                     cfg.matcher.max_num_features, cfg.matcher.resize_max, ransac_px, cfg.num_threads,
                                     sequential_overlap=cfg.pairs.window if pairs_mode == "SequentialPairs" else None,
                                     pairs=selected)
            except ValueError as e:
                raise SfMError(str(e)) from e
        summary["pairs"] = n_all if selected is None else len(selected)
    else:
        with stages.stage("pairs"):
            selector = instantiate(cfg.pairs)
            pairs = selector(images.names, images.load)
        summary["pairs"] = len(pairs)
        orientation, turns = orientation_stage(settings.orientation, images.names, images, pairs, stages, summary,
                                               progress)
        with stages.stage("matching"):
            raw, backward, matcher = match_pairs(cfg, images, pairs, out, progress,
                                                 both_ways=settings.filters.mutual, orientation=orientation,
                                                 engine=engine)
            matcher_name = matcher.name
        with stages.stage("filtering"):
            filtered, removed = filter_matches(settings.filters, images, raw, backward)
        with stages.stage("quantization"):
            # detector keypoints already repeat across views: they get their own cell (default 0)
            r = settings.quantization.cell(matcher.detector_based)
            q = {p: quantize_matches(m, r, size0=images.sizes[p[0]], size1=images.sizes[p[1]])
                 for p, m in filtered.items()}
            keypoints, index_matches = build_keypoints(q, r)
        cell = r
        ransac_px = verification.max_error_px(cell)
        n_raw = int(sum(len(m) for m in raw.values()))
        n_q = int(sum(len(m) for m in index_matches.values()))
        kp_counts = [len(keypoints.get(n, ())) for n in images.names]
        summary["matches"] = {"raw": n_raw, "removed_by_filter": removed, "quantized": n_q, "quantization_r": r,
                              "mean_keypoints_per_image": float(np.mean(kp_counts))}
        with stages.stage("database"):
            colmap.write_database(
                db_path, cameras, [(image_ids[n], n, image_camera[n]) for n in images.names],
                {image_ids[n]: keypoints.get(n, np.zeros((0, 2))) for n in images.names},
                {(image_ids[a], image_ids[b]): m for (a, b), m in index_matches.items()})
        with stages.stage("verification"):
            failed = colmap.verify_matches(db_path, pairs, ransac_px, verification.min_num_inliers,
                                           verification.min_inlier_ratio, seed=cfg.seed,
                                           num_threads=thread_count(cfg.num_threads), progress=progress,
                                           max_num_trials=verification.max_num_trials,
                                           shared_focal=verification.shared_focal)
            for a, b, why in failed:
                log.warning("verification of (%s, %s) failed, the pair is left out: %s", a, b, why)
            summary["verification_failed"] = [[a, b, why] for a, b, why in failed]
        if verification.weak_pair_min_inlier_ratio > 0:
            weak = colmap.prune_weak_pairs(db_path, verification.keep_top_k,
                                           verification.weak_pair_min_inlier_ratio)
            summary["weak_pairs_removed"] = len(weak)
            if weak:
                log.info("verification: %d weak pairs removed (inlier ratio < %g and not among both images' %d "
                         "strongest)", len(weak), verification.weak_pair_min_inlier_ratio,
                         verification.keep_top_k)
    verified = colmap.verified_pair_counts(db_path)
    summary["verified_pairs"] = len(verified)
    mapping_px = mapping.max_error_px(cell)
    distortion = summary["cameras"]["distortion"] = {
        "mode": distortion_mode(camera),
        "mapping": distortion_choice(camera, colmap.verified_observations(db_path), "mapping", quantized=cell > 0)}
    summary["thresholds_px"] = {"quantization_r": cell, "verification": ransac_px,
                                "mapping": None if mapping.mapper == "global" else mapping_px}  # GLOMAP: its own

    rejected: list[str] = []  # degenerate models, described
    with stages.stage("mapping"):
        models_dir = Path(tempfile.mkdtemp(prefix=".models-", dir=out))
        try:
            if mapping.mapper == "incremental":
                # a model that leaves images out is retried with other seeds (initial pair and
                # RANSAC choices differ); the attempt whose largest model ranks best is kept
                def rank(found):  # of an attempt: its best model's
                    return min(_model_rank(m, min_points) for m in found.values())

                models, attempts, min_points = {}, 0, settings.checks.min_image_points
                # a model of every image is built again as well on small collections: with the focal length
                # free an initial pair can start a depth-reversed model that explains every verified pair's
                # epipolar geometry; it triangulates fewer of the matches, and the rank prefers more points
                least = mapping.min_attempts if len(images.names) <= mapping.min_attempts_max_images else 1
                def options(attempt: int, min_inliers: int | None = None):
                    return colmap.incremental_options(
                        mapping_px, mapping.min_num_matches,
                        refine_intrinsics=not camera.known_intrinsics, num_threads=mapping.threads(cfg.num_threads),
                        seed=int(cfg.seed) + attempt - 1, min_model_size=mapping.min_model_size,
                        init_min_tri_angle=mapping.init_min_tri_angle,
                        refine_distortion=distortion["mapping"]["refined"], abs_pose_min_num_inliers=min_inliers)

                # the attempts made whatever the first gives run side by side, as many as the run's threads
                # hold mappers of mapping.num_threads (one model each way: a mapper on one thread is
                # deterministic)
                side = max(1, thread_count(cfg.num_threads) // thread_count(mapping.threads(cfg.num_threads)))
                side = min(side, least, mapping.attempts)
                if side > 1:
                    log.info("mapping: attempts 1-%d side by side (%d at a time)", min(least, mapping.attempts), side)
                summary["mapping_side_by_side"] = side
                for attempts, found, error in colmap.map_incremental_attempts(
                        db_path, images.image_dir, models_dir, options, mapping.attempts, len(images.names),
                        ahead=least, side_by_side=side, progress=progress):
                    if error is not None:
                        log.warning("mapping attempt %d failed: %s", attempts, error_line(error))
                    found = _without_degenerate(found, rejected)
                    if found and (not models or rank(found) < rank(models)):
                        models = found
                    if (models and max(_support(m, min_points)[0] for m in models.values()) == len(images.names)
                            and attempts >= least):
                        break
                summary["mapping_attempts"] = attempts
                if mapping.fallback == "global" and (
                        not models or max(_support(m, min_points)[0] for m in models.values()) < len(images.names)):
                    models = _global_fallback(cfg, settings, db_path, images, models_dir, models, rejected,
                                              distortion["mapping"]["refined"], summary)
                # last, and only for images left out: a model continued on fewer inliers is right less
                # often than the global mapper's (few_views: 22.4 against 64.8 at AUC@3 deg), and
                # continuing one whose images all are registered only adjusts it again
                if mapping.complete_min_num_inliers is not None and models and \
                        max(m.num_reg_images() for m in models.values()) < len(images.names):
                    models = _complete_registration(settings, db_path, images, models_dir, models,
                                                    options(1, mapping.complete_min_num_inliers), summary, progress)
            elif mapping.mapper == "global":
                models = _global_models(cfg, mapping, db_path, images, models_dir, distortion["mapping"]["refined"],
                                        rejected)
            else:  # known_poses: triangulate the verified matches with the scene's poses held fixed
                rec = colmap.reconstruction_from_poses(
                    {cid: cam for cid, (cam, _) in cameras.items()},
                    [(image_ids[n], n, image_camera[n], images.poses[n]) for n in images.names])
                rec = colmap.triangulate_known_poses(rec, db_path, images.image_dir, models_dir,
                                                     mapping_px, cfg.num_threads)
                models = {0: rec} if rec.num_points3D() else {}
        finally:
            shutil.rmtree(models_dir, ignore_errors=True)
    if rejected:
        summary["rejected_models"] = rejected
    if not models:
        best = verified[0] if verified else None
        why = (f"the best pair ({best[0]}, {best[1]}) had {best[2]} verified matches"
               if best else "no image pair survived geometric verification")
        if rejected:
            why += f"; rejected as degenerate: {'; '.join(rejected[:3])}"
        _atomic_write_json(out / "summary.json", {**summary, "stages": stages.stages, "error": why})
        raise NoModelError(f"no model could be built from {len(images.names)} images: {why} "
                       f"(mapping.min_num_matches={mapping.min_num_matches}, "
                       f"verification.ransac_max_error={ransac_px:g} px, "
                       f"verification.min_inlier_ratio={verification.min_inlier_ratio})")
    summary["matcher"] = matcher_name
    min_points = settings.checks.min_image_points
    return sorted(models.values(), key=lambda m: _model_rank(m, min_points)), db_path, turns


def run_sfm(cfg: DictConfig, progress: bool = True) -> dict:
    """SfM from a folder of images: the coarse model, then `refine.iterations` refinement
    iterations; returns the summary (also written to summary.json).

    Modes: the full pipeline (default); `refine.input_model=DIR` refines an existing COLMAP model of
    the images (with `refine.database` for topology adjustment); `mapping.mapper=known_poses`
    triangulates with a scene folder's poses and intrinsics held fixed and refines with them fixed.
    """
    from . import colmap

    settings = validate_config(cfg)
    known_poses = settings.mapping.mapper == "known_poses"
    if known_poses and not cfg.camera.known_intrinsics:  # known poses come with K (settings.camera has it too)
        cfg = OmegaConf.merge(cfg, {"camera": {"known_intrinsics": True}})
    colmap.set_log_level(bool(cfg.verbose))
    out = Path(str(cfg.output)).expanduser()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SfMError(f"output={out}: cannot create the folder ({e.strerror})") from e
    try:
        lock = FolderLock(out, "output").acquire()
    except FolderLockedError as e:
        raise SfMError(str(e)) from e
    with lock:
        keep = [Path(str(v)).expanduser() for v in (cfg.refine.input_model, cfg.refine.database) if v is not None]
        previous = set_aside_previous(out, keep)
        atomic_write_text(out / "config.yaml", OmegaConf.to_yaml(cfg, resolve=False))
        handler = logging.FileHandler(out / "sfm.log", mode="w", encoding="utf-8")
        handler.setFormatter(logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"))
        logging.getLogger().addHandler(handler)
        try:
            if lock.stale_owner:
                log.warning("output %s: the run of process %s (started %s) did not finish; starting over "
                            "(finished matches are reused)", out, lock.stale_owner.get("pid"),
                            lock.stale_owner.get("started"))
            if previous is not None:
                log.info("output %s: the previous run's results were moved to %s", out, previous)
            try:  # Ray started (or joined) here, shut down at the end when this run started it
                engine = make_engine(settings.engine)
            except ValueError as e:
                raise SfMError(str(e)) from e
            with engine:
                return _run_sfm(cfg, settings, out, known_poses, progress, engine)
        finally:
            logging.getLogger().removeHandler(handler)
            handler.close()


RESULTS = ("summary.json", "report.html", "config.yaml", "sfm.log", "database.db", "coarse", "coarse_models", "coarse.ply",
           "refined", "refined.ply", "uncertainty.h5")


def set_aside_previous(out: Path, keep=()) -> Path | None:
    """Move an earlier run's results in `out` to `out/previous/` (replacing an older one), so that
    a run that fails never leaves them looking like its own; the match cache stays. Paths in `keep`
    (e.g. a `refine.input_model` inside `out`) and what holds them stay where they are."""
    keep = [k.resolve() for k in keep]
    stale = [p for p in [*(out / n for n in RESULTS), *sorted(out.glob("refined_iter*"))] if p.exists()
             and not any(k == p.resolve() or p.resolve() in k.parents for k in keep)]
    if not stale:
        return None
    previous, tmp = out / "previous", out / ".previous.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    for p in stale:
        os.replace(p, tmp / p.name)
    shutil.rmtree(previous, ignore_errors=True)
    os.replace(tmp, previous)
    return previous


def _run_sfm(cfg: DictConfig, run_settings: RunSettings, out: Path, known_poses: bool, progress: bool,
             engine) -> dict:
    from . import colmap
    from .refinement import FeatureMemo, RefinementError, RemoteRefiner, load_configured_refiner, run_refinement
    from .console import gt_comparison, gt_verified_pairs

    stages = StageLog()
    summary: dict = {"output": str(out), "engine": engine.describe()}
    settings, camera = run_settings.refine, run_settings.camera
    net = None
    if settings.iterations and settings.refiner != "none":
        try:  # before the long stages: a missing checkpoint fails at once
            net = load_configured_refiner(settings)
        except ValueError as e:
            raise SfMError(str(e)) from e

    with stages.stage("inputs"):
        images = resolve_inputs(run_settings.inputs, progress, known_intrinsics=camera.known_intrinsics,
                                known_poses=known_poses)
    summary["images"] = {"total": len(images.names), "folder": str(images.image_dir),
                         "skipped": [{"name": n, "reason": why} for n, why in images.skipped.items()]}
    log.info("%d images in %s", len(images.names), images.image_dir)
    scene_root = images.image_dir.parent if images.image_dir.name == "images" else None
    if cfg.refine.input_model is not None:
        ranked, db_path = [read_input_model(cfg, images)], cfg.refine.database
        summary.update({"mode": "refine_model", "matcher": "input model", "pairs": 0, "verified_pairs": 0,
                        "cameras": {"count": len(ranked[0].cameras), "mode": "input model"}})
        # the refiner compares upright patches, as in the full pipeline
        names = [ranked[0].images[i].name for i in ranked[0].reg_image_ids()]
        _, turns = orientation_stage(run_settings.orientation, names, images, covisible_pairs(ranked[0]), stages,
                                     summary, progress)
    else:
        ranked, failure = None, None
        try:
            ranked, db_path, turns = coarse_sfm(cfg, run_settings, images, out, stages, summary, progress, engine)
        except NoModelError as e:
            failure = e
        first = None if failure is not None else _wants_scales_retry(cfg, run_settings, ranked, db_path,
                                                                      len(images.names))
        if first is not None:
            found = _scales_retry(cfg, run_settings, images, out, stages, summary, progress, engine, ranked, first)
            if found is not None:
                ranked, db_path, turns = found
        if _wants_matcher_fallback(cfg, run_settings, ranked, len(images.names)):
            found = _matcher_fallback(cfg, run_settings, images, out, stages, summary, progress, engine, ranked)
            if found is not None:
                (ranked, db_path, turns), failure = found, None
        if failure is not None:
            tried = summary.get("matcher_fallback")
            if tried is not None:  # the first matcher's failure on disk gets what the second did
                on_disk = out / "summary.json"
                record = json.loads(on_disk.read_text()) if on_disk.is_file() else {"error": str(failure)}
                _atomic_write_json(on_disk, {**record, "matcher_fallback": tried})
                what = ("built no model either" if "error" in tried else
                        f"registered {tried['registered']} images, its model not kept")
                raise NoModelError(f"{failure}; the coarse stage again with mapping.fallback_matcher="
                                   f"{tried['matcher']} {what}") from failure
            raise failure
        summary["mode"] = "known_poses" if known_poses else "full"
    coarse = ranked[0]
    colmap.replace_model(coarse, out / "coarse")
    shutil.rmtree(out / "coarse_models", ignore_errors=True)
    if len(ranked) > 1:
        for k, m in enumerate(ranked):
            colmap.replace_model(m, out / "coarse_models" / str(k))
    coarse.export_PLY(str(out / "coarse.ply"))
    summary.update({"models": [colmap.reconstruction_stats(m) for m in ranked],
                    "coarse": colmap.reconstruction_stats(coarse), "stages": stages.stages})
    gt = gt_comparison(out / "coarse", scene_root) if scene_root is not None else None
    if gt is not None:
        summary["ground_truth_coarse"] = gt

    distortion = summary["cameras"].setdefault("distortion", {"mode": distortion_mode(camera)})
    distortion["refinement"] = distortion_choice(camera, colmap.model_observations(coarse))
    final = coarse
    # the refiner's features, once per run (and per rerun on the same images, with the store)
    memo = FeatureMemo(settings.feature_memory_mb << 20, settings.precision,
                       store=cache_folder(cfg, out) / "refiner_features" if settings.feature_store else None)
    uncertainty: list[dict] = []  # the refiner's per-observation uncertainty, per iteration
    remote = None  # the refiner's chunks on the engine's workers, each with its share of the feature memory
    if engine.distributed and net is not None and settings.iterations:
        worker = replace(settings, device=run_settings.engine.device)
        remote = RemoteRefiner(engine, (worker, {n: str(images.paths[n]) for n in images.names}, turns,
                                        memo.store_root, (settings.feature_memory_mb << 20) // engine.workers),
                               store=memo.store_root is not None)
    if settings.iterations:
        rec = colmap.read_reconstruction(out / "coarse")
        try:
            history = run_refinement(rec, settings, net, images.load, db_path, out, stages,
                                     fix_poses=known_poses, fix_intrinsics=camera.known_intrinsics,
                                     refine_distortion=distortion["refinement"]["refined"],
                                     seed=int(cfg.seed), num_threads=int(cfg.num_threads), progress=progress,
                                     turns=turns, feature_memo=memo,
                                     principal_point=camera.principal_point,
                                     uncertainty=uncertainty, remote=remote, checks=run_settings.checks)
            if "undone" in history[-1]:  # the last iteration broke the model's agreement with its pairs
                summary["refinement_undone"] = history[-1]["undone"]
            if history[-1].get("stopped"):  # a later iteration emptied the model: keep the last that did not
                rec = colmap.read_reconstruction(out / f"refined_iter{history[-1]['iteration']}")
                summary["refinement_stopped"] = history[-1]["stopped"]
        except (RefinementError, RuntimeError, ValueError, MemoryError) as e:
            stats = summary["coarse"]
            what = str(e) if isinstance(e, RefinementError) else f"{type(e).__name__}: {e}"
            why = f"refinement failed: {what}" + (f" (refine.ckpt={cfg.refine.ckpt})" if cfg.refine.ckpt else "")
            log.debug("refinement traceback", exc_info=True)
            registered = {coarse.images[i].name for i in coarse.reg_image_ids()}
            summary.update({"error": why, "final_model": "coarse",
                            "unregistered": [n for n in images.names if n not in registered]})
            _finish(cfg, out, summary, images)
            raise SfMError(f"{why}; the coarse model ({stats['registered_images']} images, {stats['points']} "
                           f"points) is in {out / 'coarse'}") from e
        engine.release("refiner")  # the workers' refiners (and GPUs) go back; the report runs here
        summary["refiner_features"] = memo.report()
        for h in history:
            if scene_root is not None:
                h["ground_truth"] = gt_comparison(out / f"refined_iter{h['iteration']}", scene_root)
        colmap.replace_model(rec, out / "refined")
        rec.export_PLY(str(out / "refined.ply"))
        summary["refinement"] = history
        summary["refined"] = colmap.reconstruction_stats(rec)
        final = rec
        if uncertainty:
            from .uncertainty import summarize, write_uncertainty

            write_uncertainty(out / "uncertainty.h5", uncertainty[:len(history)], rec, settings.refiner, "refined")
            for h, u in zip(history, summarize(uncertainty)):
                h["uncertainty"] = u
            summary["uncertainty"] = "uncertainty.h5"
    registered = {final.images[i].name for i in final.reg_image_ids()}
    summary["final_model"] = "refined" if settings.iterations else "coarse"
    summary["unregistered"] = [n for n in images.names if n not in registered]
    summary["warnings"] = focal_warnings(final, camera.plausible_focal_ratio)
    with stages.stage("checks"):  # the final model against its evidence, its cameras as its last stage had them
        from .evidence import model_evidence

        last = kept_iteration(summary["refinement"]) if settings.iterations else {}  # {}: the coarse model
        free_k = distortion.get("refinement" if settings.iterations else "mapping", {}).get("refined", True)
        summary["evidence"], found = model_evidence(
            final, db_path, run_settings.checks, camera.known_intrinsics,
            refine_principal_point=bool(last.get("principal_point", {}).get("refined", False)),
            refine_distortion=bool(free_k), num_threads=int(cfg.num_threads))
    summary["warnings"] += found
    for w in summary["warnings"]:
        log.warning("%s", w)
    # the final model's comparison was made already: the last iteration's, or the coarse one
    gt = last.get("ground_truth") if last else summary.get("ground_truth_coarse")
    if gt is not None:
        summary["ground_truth"] = gt
        pairs = gt_verified_pairs(db_path, scene_root)  # how many wrong pairs passed verification
        if pairs is not None:
            summary["ground_truth_verified_pairs"] = pairs
    _finish(cfg, out, summary, images, net, settings, memo)
    return summary


def kept_iteration(history: list[dict]) -> dict:
    """The refinement entry whose model is the result: the last, or where the last was undone
    (`run_refinement`'s `kept`), the one before it; {} when that is the input model."""
    if not history or "undone" not in history[-1]:
        return history[-1] if history else {}
    kept = history[-1]["kept"]
    return next((h for h in history if h["iteration"] == kept), {})


def _finish(cfg: DictConfig, out: Path, summary: dict, images: ImageSet, net=None, settings=None,
            feature_memo=None) -> None:
    """`report.html` (with `report=true`) and then summary.json, which says where the report is."""
    if cfg.get("report", True):
        from .run_report import write_run_report

        try:
            summary["report"] = write_run_report(out, summary, images.load, net,
                                                 max_edge=settings.max_edge if settings else 1024,
                                                 device=settings.device if settings else "cpu", seed=int(cfg.seed),
                                                 feature_memo=feature_memo)
        except Exception as e:  # noqa: BLE001 - the run's results stand without their report
            log.warning("report.html was not written: %s: %s", type(e).__name__, e)
            log.debug("report traceback", exc_info=True)
    _atomic_write_json(out / "summary.json", summary)


def orientation_stage(settings: OrientationSettings, names: list[str], images: ImageSet, pairs, stages: StageLog,
                      summary: dict, progress: bool):
    """The orientation stage: each image's quarter turn from `pairs` (`dfsfm.sfm.orientation`,
    `orientation` settings); returns the estimate and the turned images' quarter turns (name -> k != 0),
    recorded in `summary["orientation"]`."""
    from .orientation import estimate_rotations

    with stages.stage("orientation"):
        orientation = estimate_rotations(names, images.load, pairs, settings, progress)
    turns = {n: r for n, r in orientation.rotations.items() if r}
    summary["orientation"] = {"mode": settings.mode, "turned_deg": {n: 90 * r for n, r in turns.items()}}
    return orientation, turns


def covisible_pairs(rec, min_shared: int = 15) -> list[tuple[str, str]]:
    """Image pairs of a reconstruction that share at least `min_shared` 3D points (by name)."""
    from collections import Counter

    shared = Counter()
    for p in rec.points3D.values():
        ids = sorted({int(e.image_id) for e in p.track.elements})
        shared.update((a, b) for k, a in enumerate(ids) for b in ids[k + 1:])
    return [(rec.images[a].name, rec.images[b].name) for (a, b), n in sorted(shared.items()) if n >= min_shared]


def read_input_model(cfg: DictConfig, images: ImageSet):
    """`refine.input_model`: an existing COLMAP model whose images are all in the image folder."""
    from . import colmap

    path = Path(str(cfg.refine.input_model)).expanduser()
    try:
        rec = colmap.read_reconstruction(path)
    except FileNotFoundError as e:
        raise SfMError(f"refine.input_model={path}: {e}") from e
    missing = [rec.images[i].name for i in rec.reg_image_ids() if rec.images[i].name not in images.paths]
    if missing:
        raise SfMError(f"refine.input_model={path}: image {missing[0]} of the model is not in {images.image_dir}"
                       + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))
    if rec.num_points3D() == 0:
        raise SfMError(f"refine.input_model={path}: the model has no 3D points to refine")
    db = cfg.refine.database
    if db is not None and not Path(str(db)).is_file():
        raise SfMError(f"refine.database={db}: no such COLMAP database")
    if db is None:
        log.warning("refine.database is not set: topology adjustment only filters observations "
                    "(completing and merging tracks needs the model's database)")
    return rec


MIN_OBSERVATIONS_PER_IMAGE = 10


def degenerate(rec) -> bool:
    """A model whose images share fewer than `MIN_OBSERVATIONS_PER_IMAGE` observations each (e.g. 4
    images "registered" on 4 points, 8 observations, focal 88 % off) is not a registration: a
    handful of points cannot fix a camera's six pose and one focal parameter."""
    return rec.compute_num_observations() < MIN_OBSERVATIONS_PER_IMAGE * rec.num_reg_images()


def _without_degenerate(models: dict, rejected: list[str]) -> dict:
    """`models` without the degenerate ones, each described in `rejected` and in the log."""
    kept = {}
    for k, rec in models.items():
        if degenerate(rec):
            what = (f"{rec.num_reg_images()} images on {rec.num_points3D()} points "
                    f"({rec.compute_num_observations()} observations)")
            log.warning("mapping: a model of %s is degenerate (fewer than %d observations per image) and is "
                        "rejected", what, MIN_OBSERVATIONS_PER_IMAGE)
            rejected.append(what)
        else:
            kept[k] = rec
    return kept


def _global_models(cfg: DictConfig, mapping: MappingSettings, db_path: Path, images: ImageSet, out_dir: Path,
                   refine_distortion: bool, rejected: list[str], what: str = "") -> dict:
    """The global mapper's models of the database's verified pairs, degenerate ones left out
    (described in `rejected`); {} where pycolmap fails on the data (logged). On
    `mapping.num_threads` like the incremental mapper: on two threads its models differ in the last
    digits from call to call (1e-8 of a camera's position), which a weak model carries far."""
    from . import colmap

    try:
        found = colmap.map_global(db_path, images.image_dir, out_dir, mapping.threads(cfg.num_threads), cfg.seed,
                                  mapping.min_num_matches, refine_distortion=refine_distortion)
    except RuntimeError as e:
        log.warning("global mapping%s failed: %s", what, error_line(e))
        found = {}
    return _without_degenerate(found, rejected)


def _global_fallback(cfg: DictConfig, settings: RunSettings, db_path: Path, images: ImageSet, models_dir: Path,
                     models: dict, rejected: list[str], refine_distortion: bool, summary: dict) -> dict:
    """The incremental mapper left images out (texture-poor rings break into pieces whose tracks
    do not connect): build the global mapper's model of the same verified pairs (rotation
    averaging needs pairs, not tracks) and keep it when it registers more images and its epipolar
    geometry explains at least `checks.min_explained_pairs` of the verified pairs of its images (a
    model built on a symmetric object's wrong pairs explains few; `_replaces`). Records the comparison in
    `summary["mapping_fallback"]`."""
    checks = settings.checks
    found = _global_models(cfg, settings.mapping, db_path, images, models_dir / "global", refine_distortion, rejected,
                           " (fallback)")
    before = max((_support(m, checks.min_image_points) for m in models.values()), default=(0, 0))
    record = {"incremental_registered": before[1], "incremental_supported": before[0], "global_registered": 0,
              "global_supported": 0, "explained_share": None, "explained_inlier_share": None, "kept": False}
    if found:
        best = min(found.values(), key=lambda m: _model_rank(m, checks.min_image_points))
        shares, kept = _replaces(best, db_path, checks, before)
        supported, registered = _support(best, checks.min_image_points)
        record.update(global_registered=registered, global_supported=supported, **shares, kept=kept)
    summary["mapping_fallback"] = record
    if record["kept"]:
        log.info("mapping: the incremental mapper registered %s of %d images; the global mapper's model registers "
                 "%s and explains %s: kept", _registered(*before[::-1]), len(images.names),
                 _registered(record["global_registered"], record["global_supported"]), _explained(record))
        return found
    if found:
        log.info("mapping: the global mapper's model registers %s images and explains %s: not kept (it must "
                 "register more images on %d points or more, checks.min_image_points, and explain "
                 "checks.min_explained_pairs=%g)",
                 _registered(record["global_registered"], record["global_supported"]), _explained(record),
                 checks.min_image_points, checks.min_explained_pairs)
    return models


def _complete_registration(settings: RunSettings, db_path: Path, images: ImageSet, models_dir: Path, models: dict,
                           opts, summary: dict, progress: bool) -> dict:
    """The best model (the incremental mapper's, or the global fallback's where kept) leaves images
    out: continue it with COLMAP's incremental registration, its threshold lowered from 30 2D-3D
    inliers to `mapping.complete_min_num_inliers` (`opts`: the first attempt's options with that
    threshold). Quantized tracks of a texture-poor view barely continue across its pairs:
    the shiny render's view 008 has 66 inliers with 007 but rests on 19 points once registered,
    right. Kept when it registers more images (`_support`), explains at least
    `checks.min_explained_pairs` of its verified pairs and as large a share of their inliers as
    `checks.min_explained_inliers` (or the first model's share, where that is lower): a view
    registered on a symmetric object's wrong pairs lowers it. Nor is it kept when a camera's focal
    length leaves `camera.plausible_focal_ratio` (where it was inside): on a texture-less ring two
    more views came with a focal of 1,464 x the image side. Records `summary["mapping_completion"]`."""
    from . import colmap

    checks, min_points = settings.checks, settings.checks.min_image_points
    key = min(models, key=lambda k: _model_rank(models[k], min_points))
    best = models[key]
    before = _support(best, min_points)
    record = {"min_num_inliers": settings.mapping.complete_min_num_inliers, "supported_before": before[0],
              "registered_before": before[1], "supported": before[0], "registered": before[1],
              "explained_share": None, "explained_inlier_share": None, "implausible_focal": False, "kept": False}
    start = models_dir / "completion_input"
    start.mkdir(parents=True, exist_ok=True)
    best.write(str(start))
    try:
        found = colmap.map_incremental(db_path, images.image_dir, models_dir / "completion", opts,
                                       len(images.names), progress, input_path=start)
    except RuntimeError as e:
        log.warning("mapping: continuing the best model failed: %s", error_line(e))
        found = {}
    if found:
        grown = min(found.values(), key=lambda m: _model_rank(m, min_points))
        record.update(_completion_verdict(best, grown, db_path, settings))
    summary["mapping_completion"] = record
    if record["kept"]:
        log.info("mapping: the best model continued with %d 2D-3D inliers per image registers %s of %d images and "
                 "explains %s: kept (mapping.complete_min_num_inliers)", record["min_num_inliers"],
                 _registered(record["registered"], record["supported"]), len(images.names), _explained(record))
        return {**{k: m for k, m in models.items() if k != key}, key: grown}
    if found:
        log.info("mapping: the best model continued with %d 2D-3D inliers per image registers %s images and "
                 "explains %s%s: not kept", record["min_num_inliers"],
                 _registered(record["registered"], record["supported"]), _explained(record),
                 ", its focal length outside camera.plausible_focal_ratio" if record["implausible_focal"] else "")
    return models


def _completion_verdict(best, grown, db_path: Path, settings: RunSettings) -> dict:
    """`_complete_registration`'s rule for the continued model `grown` of `best`: `supported`,
    `registered`, the explained shares, `implausible_focal` and `kept`."""
    checks = settings.checks
    first, shares = _pair_shares(best, db_path, checks), _pair_shares(grown, db_path, checks)
    support = _support(grown, checks.min_image_points)
    floor = checks.min_explained_inliers if first["explained_inlier_share"] is None else \
        min(checks.min_explained_inliers, first["explained_inlier_share"])
    runaway = len(focal_warnings(grown, settings.camera.plausible_focal_ratio)) > \
        len(focal_warnings(best, settings.camera.plausible_focal_ratio))
    kept = support > _support(best, checks.min_image_points) and shares["explained_share"] is not None and \
        not runaway and shares["explained_share"] >= checks.min_explained_pairs and \
        shares["explained_inlier_share"] >= floor
    return {"supported": support[0], "registered": support[1], **shares, "implausible_focal": runaway, "kept": kept}


def _support(rec, min_points: int) -> tuple[int, int]:
    """`(supported, registered)` images of a model: those resting on at least `min_points` of its
    points (`checks.min_image_points`), and all it registered. The global mapper places an image by
    its pairs alone, whatever its tracks: on the shiny render it "registered" 9 views, two of them
    on 2 and 10 points (one 15 deg off), against the incremental mapper's 8 on 151 or more. Models
    are compared on the first, then the second."""
    from .evidence import images_on_few_points

    registered = int(rec.num_reg_images())
    return registered - len(images_on_few_points(rec, min_points)), registered


def _registered(registered: int, supported: int) -> str:
    """'9 (7 of them on enough points)' where some images rest on too few points, else '9'."""
    return str(registered) if supported == registered else f"{registered} ({supported} of them on enough points)"


def _replaces(model, db_path: Path, checks, before: tuple[int, int]) -> tuple[dict, bool]:
    """A fallback's best `model` against the models it would replace, whose best had `before`
    (`_support`): `{"explained_share", "explained_inlier_share"}`, the share of the
    verified pairs of its images that its epipolar geometry explains and the share of their inlier
    matches in those pairs (`verified_pair_agreement`; None without such pairs), and whether it is
    kept: it registers more images (images on enough points first, `_support`) and explains at
    least `checks.min_explained_pairs` of the pairs.
    The inlier share decides nothing here: on the low-textured rings the global models below
    `checks.min_explained_inliers` are wrong in part (a few views 10-100 deg off) and the
    incremental models they would give way to leave half the views out; the final model's check
    flags them (`evidence.model_evidence`)."""
    shares = _pair_shares(model, db_path, checks)
    share = shares["explained_share"]
    return shares, _support(model, checks.min_image_points) > tuple(before) and share is not None and \
        share >= checks.min_explained_pairs


def _pair_shares(model, db_path: Path, checks) -> dict:
    """`{"explained_share", "explained_inlier_share"}` of `model`'s verified pairs by the final
    check's test (`verified_pair_agreement`; None without such pairs)."""
    from .evidence import verified_pair_agreement

    found = verified_pair_agreement(model, db_path, checks.pair_max_error_px, checks.pair_min_explained)
    return {k: found[k] for k in ("explained_share", "explained_inlier_share")}


def _explained(record: dict) -> str:
    """'N % of its verified pairs (M % of their inliers)' of a fallback's record."""
    if record.get("explained_share") is None:
        return "none of its verified pairs"
    return (f"{100 * record['explained_share']:.0f} % of its verified pairs "
            f"({100 * record['explained_inlier_share']:.0f} % of their inliers)")


def _wants_matcher_fallback(cfg: DictConfig, settings: RunSettings, ranked, n_images: int) -> bool:
    """`mapping.fallback_matcher` applies: the coarse stage built no model or its best leaves images
    out (or rests some on too few points, `_support`), with a semi-dense or learned matcher other
    than the fallback, and a mapper that estimates poses."""
    mapping = settings.mapping
    name = mapping.fallback_matcher
    if name is None or mapping.mapper == "known_poses" or cfg.matcher.get("name") in ("sift", name):
        return False
    if cfg.matcher.get("name") == OmegaConf.load(MATCHER_CONFIGS / f"{name}.yaml").get("name"):
        return False
    return not ranked or _support(ranked[0], settings.checks.min_image_points)[0] < n_images


def _matcher_fallback(cfg: DictConfig, settings: RunSettings, images: ImageSet, out: Path, stages: StageLog,
                      summary: dict, progress: bool, engine, ranked):
    """The coarse stage left images out (or built nothing) with the run's matcher: run it again with
    `mapping.fallback_matcher` (XFeat*'s matches of views far apart are too imprecise to chain, a
    detector's keypoints with LightGlue hold there) and keep its models when the best registers more
    images and its epipolar geometry explains at least `checks.min_explained_pairs` of its verified
    pairs. Returns `coarse_sfm`'s result for the kept models, their database moved to
    `<out>/database.db`, or None; records the comparison in `summary["matcher_fallback"]` (and, when
    kept, the replaced matcher's figures under its `replaced`). Its stages are `fallback_<stage>`."""
    name, checks = settings.mapping.fallback_matcher, settings.checks
    before = _support(ranked[0], checks.min_image_points) if ranked else (0, 0)
    log.info("mapping: %s with %s registered %s of %d images; the coarse stage again with "
             "mapping.fallback_matcher=%s", "the best model" if ranked else "no model", cfg.matcher.get("name"),
             _registered(*before[::-1]), len(images.names), name)
    alt = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    alt.matcher = OmegaConf.load(MATCHER_CONFIGS / f"{name}.yaml")
    record = {"matcher": name, "registered_before": before[1], "supported_before": before[0], "registered": 0,
              "supported": 0, "explained_share": None,
              "explained_inlier_share": None, "kept": False}
    found = _coarse_again(cfg, alt, settings, images, out, stages, summary, progress, engine, record, "fallback",
                          lambda best, db: _replaces(best, db, checks, before))
    summary["matcher_fallback"] = record
    if record["kept"]:
        log.info("mapping: %s's model registers %d images and explains %s: kept", name, record["registered"],
                 _explained(record))
        return found
    log.info("mapping: %s's model (%d images) explains %s: not kept", name, record["registered"], _explained(record))
    return None


def _wants_scales_retry(cfg: DictConfig, settings: RunSettings, ranked, db_path, n_images: int) -> dict | None:
    """`mapping.retry_scales` applies: XFeat* built a best model that leaves images out or explains
    less than `checks.min_explained_inliers` of its verified pairs' inlier matches (a ring turned
    in part). Returns that model's explained shares (`_pair_shares`), or None."""
    mapping, checks = settings.mapping, settings.checks
    if mapping.retry_scales is None or not ranked or mapping.mapper == "known_poses" \
            or cfg.matcher.get("name") != "xfeat_star":
        return None
    if [float(x) for x in cfg.matcher.get("scales", [])] == list(mapping.retry_scales):
        return None
    found = _pair_shares(ranked[0], db_path, checks)
    share = found["explained_inlier_share"]
    if _support(ranked[0], checks.min_image_points)[0] < n_images or (
            share is not None and share < checks.min_explained_inliers):
        return found
    return None


def _scales_retry(cfg: DictConfig, settings: RunSettings, images: ImageSet, out: Path, stages: StageLog,
                  summary: dict, progress: bool, engine, ranked, first: dict):
    """The coarse stage again with XFeat* at `mapping.retry_scales` (finer matches of a faint texture:
    on the low-textured rings 2x the image size registers every view). Its best model is kept when
    it registers at least as many images as the first (`first`: that model's `_pair_shares`) and
    either registers more or explains a larger share of its verified pairs' inlier matches. Returns
    `coarse_sfm`'s result for the kept models, their database moved to `<out>/database.db`, or None;
    records the comparison in `summary["scales_retry"]`. Its stages are `retry_<stage>`."""
    scales, checks = list(settings.mapping.retry_scales), settings.checks
    before, share_before = _support(ranked[0], checks.min_image_points), first["explained_inlier_share"]
    log.info("mapping: the best model registers %s of %d images and explains %s of its verified pairs' inliers; the "
             "coarse stage again with XFeat* at scales %s (mapping.retry_scales)", _registered(*before[::-1]),
             len(images.names),
             "none" if share_before is None else f"{100 * share_before:.0f} %", scales)
    alt = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    alt.matcher.scales = scales
    record = {"scales": scales, "registered_before": before[1], "supported_before": before[0],
              "explained_inlier_share_before": share_before, "registered": 0, "supported": 0,
              "explained_share": None, "explained_inlier_share": None, "kept": False}

    def keep(best, db):
        shares = _pair_shares(best, db, checks)
        share = shares["explained_inlier_share"]
        support = _support(best, checks.min_image_points)
        return shares, support >= before and share is not None and (
            share_before is None or share > share_before or support > before)

    found = _coarse_again(cfg, alt, settings, images, out, stages, summary, progress, engine, record, "retry", keep,
                          isolated=True)
    summary["scales_retry"] = record
    log.info("mapping: XFeat* at scales %s: %d images, %s: %s", scales, record["registered"], _explained(record),
             "kept" if record["kept"] else "not kept")
    return found if record["kept"] else None


class ChildAbortedError(RuntimeError):
    """A coarse stage run in a child process ended without a result (a native crash)."""


def _coarse_child(queue, alt: dict, settings: RunSettings, images: ImageSet, sub: str, progress: bool) -> None:
    """In a spawned process: `coarse_sfm` of the configuration `alt` in `sub`; its models go to
    `sub/models/<k>`, what it says to `queue`."""
    from . import colmap

    fault_point("coarse_child")
    summary, stages = {}, StageLog()
    try:
        ranked, db, turns = coarse_sfm(OmegaConf.create(alt), settings, images, Path(sub), stages, summary, progress)
    except NoModelError as e:
        queue.put({"error": str(e), "summary": summary, "stages": stages.stages})
        return
    for k, rec in enumerate(ranked):
        colmap.replace_model(rec, Path(sub) / "models" / str(k))
    queue.put({"models": len(ranked), "database": str(db), "turns": turns, "summary": summary,
               "stages": stages.stages})


def _coarse_sfm_isolated(alt: DictConfig, settings: RunSettings, images: ImageSet, sub: Path, stages: StageLog,
                         summary: dict, progress: bool):
    """`coarse_sfm` in a child process, so that a native crash (pycolmap's solvers abort on some
    degenerate matches) ends that coarse stage, not the run: `ChildAbortedError` then. The same
    result and errors as `coarse_sfm` otherwise."""
    import multiprocessing
    import queue as queues

    from . import colmap

    context = multiprocessing.get_context("spawn")
    channel = context.Queue()
    child = context.Process(target=_coarse_child, args=(channel, OmegaConf.to_container(alt, resolve=True), settings,
                                                         images, str(sub), progress))
    child.start()
    said = None
    while said is None:
        try:
            said = channel.get(timeout=1.0)
        except queues.Empty:
            if not child.is_alive():
                break
    child.join()
    if said is None:
        raise ChildAbortedError(f"the coarse stage's process ended with exit code {child.exitcode} and no result")
    summary.update(said["summary"])
    stages.stages.update(said["stages"])
    if "error" in said:
        raise NoModelError(said["error"])
    ranked = [colmap.read_reconstruction(sub / "models" / str(k)) for k in range(said["models"])]
    return ranked, Path(said["database"]), said["turns"]


def _coarse_again(cfg: DictConfig, alt: DictConfig, settings: RunSettings, images: ImageSet, out: Path,
                  stages: StageLog, summary: dict, progress: bool, engine, record: dict, label: str, keep,
                  isolated: bool = False):
    """`coarse_sfm` with the configuration `alt` in a folder of its own, its matches in the run's
    cache (keyed by matcher). `keep(best, db) -> (shares, kept)` judges its best model; `record`
    gets `registered`, the shares and `kept` (or `error`). Kept: the run's summary takes the new
    stage's figures (the replaced ones under `record["replaced"]`), its database becomes the run's,
    and `coarse_sfm`'s result is returned; otherwise None. Its stages are `<label>_<stage>`.
    `isolated`: in a child process on this machine (`_coarse_sfm_isolated`), where a native crash
    ends only this stage (`record["error"]` says so)."""
    alt.match_cache = str(cache_folder(cfg, out))
    sub = out / f"{label}_coarse"
    shutil.rmtree(sub, ignore_errors=True)
    sub.mkdir(parents=True)
    sub_summary, sub_stages, found = {}, StageLog(), None
    try:
        try:
            if isolated:
                found = _coarse_sfm_isolated(alt, settings, images, sub, sub_stages, sub_summary, progress)
            else:
                found = coarse_sfm(alt, settings, images, sub, sub_stages, sub_summary, progress, engine)
        except NoModelError as e:
            record["error"] = str(e)
        except ChildAbortedError as e:
            record["error"] = str(e)
            log.warning("mapping: %s; the first coarse model stays", e)
        if found is not None:
            best = found[0][0]
            shares, kept = keep(best, found[1])
            record.update(registered=best.num_reg_images(),
                          supported=_support(best, settings.checks.min_image_points)[0], **shares, kept=kept)
        stages.stages.update({f"{label}_{k}": v for k, v in sub_stages.stages.items()})
        if record["kept"]:
            record["replaced"] = {k: summary[k] for k in ("matcher", "pairs", "matches", "verified_pairs",
                                                          "mapping_attempts", "mapping_fallback") if k in summary}
            summary.pop("error", None)
            summary.update({k: v for k, v in sub_summary.items() if k != "stages"})
            os.replace(sub / "database.db", out / "database.db")
            return found[0], out / "database.db", found[2]
    finally:
        shutil.rmtree(sub, ignore_errors=True)
    return None


def _model_rank(rec, min_points: int):
    """Largest first: most images on `min_points` points or more, then most registered images, then
    most points (`_support`)."""
    supported, registered = _support(rec, min_points)
    return (-supported, -registered, -rec.num_points3D())
