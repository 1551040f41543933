"""The one module that talks to pycolmap's C++ types.

Everything outside passes numpy arrays and the plain model values of `dfsfm.data.colmap_model`
(which also reads and writes COLMAP's files without pycolmap). Pixel origin: dfsfm puts the centre
of the top-left pixel at (0, 0); COLMAP at (0.5, 0.5); the converters of `dfsfm.data.colmap_model`
are the only places that add or remove the 0.5, and the ones here go through them.

Poses are `cam_from_world` (`dfsfm.geometry.Pose`), as in COLMAP.
"""

from __future__ import annotations

import os
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from ..data import colmap_model
from ..data.colmap_model import (ImageRecord, Model, Point3D, camera_from_colmap_params, camera_to_colmap_params,
                                  from_colmap_xy, to_colmap_xy)
from ..geometry import Camera, Pose
from .options import error_line


# ---- cameras and poses --------------------------------------------------------------------------
def camera_to_colmap(camera: Camera, camera_id: int) -> pycolmap.Camera:
    model, p = camera_to_colmap_params(camera)
    cam = pycolmap.Camera.create_from_model_name(camera_id, model, float(p[0]), camera.width, camera.height)
    cam.params = p
    return cam


def camera_from_colmap(cam: pycolmap.Camera) -> Camera:
    return camera_from_colmap_params(cam.model.name, int(cam.width), int(cam.height), cam.params)


def pose_to_colmap(pose: Pose) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(np.asarray(pose.matrix34(), dtype=np.float64))


def pose_from_colmap(rigid: pycolmap.Rigid3d) -> Pose:
    return Pose.from_matrix(np.asarray(rigid.matrix(), dtype=np.float64))


# ---- numpy-side model (dfsfm.data.colmap_model) <-> pycolmap ----------------------------------------
def model_to_reconstruction(model: Model) -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction()
    for cid, cam in model.cameras.items():
        rec.add_camera_with_trivial_rig(camera_to_colmap(cam, cid))
    for iid, im in model.images.items():
        image = pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=iid)
        if len(im.keypoints):
            image.points2D = pycolmap.Point2DList(
                [pycolmap.Point2D(xy) for xy in to_colmap_xy(im.keypoints)])
        if im.cam_from_world is None:
            rec.add_image_with_trivial_frame(image)
        else:
            rec.add_image_with_trivial_frame(image, pose_to_colmap(im.cam_from_world))
    for pid, pt in model.points3D.items():
        track = pycolmap.Track()
        for image_id, idx in np.asarray(pt.track, dtype=np.int64):
            track.add_element(int(image_id), int(idx))
        point = pycolmap.Point3D()
        point.xyz = np.asarray(pt.xyz, np.float64)
        point.color = np.asarray(pt.rgb, np.uint8)
        point.track = track
        rec.add_point3D_with_id(int(pid), point)
    if model.points3D:
        rec.update_point_3d_errors()
    return rec


def reconstruction_to_model(rec: pycolmap.Reconstruction) -> Model:
    model = Model()
    for cid, cam in rec.cameras.items():
        model.cameras[int(cid)] = camera_from_colmap(cam)
    for iid, image in rec.images.items():
        pose = pose_from_colmap(image.cam_from_world()) if image.has_pose else None
        pts = image.points2D
        kp = np.array([p.xy for p in pts], dtype=np.float64).reshape(-1, 2)
        ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in pts], dtype=np.int64)
        model.images[int(iid)] = ImageRecord(image.name, int(image.camera_id), pose,
                                             from_colmap_xy(kp), ids)
    for pid, p in rec.points3D.items():
        track = np.array([(e.image_id, e.point2D_idx) for e in p.track.elements], dtype=np.int64)
        model.points3D[int(pid)] = Point3D(np.asarray(p.xyz, np.float64), track.reshape(-1, 2),
                                           np.asarray(p.color, np.uint8), float(p.error))
    return model


def write_model(model: Model | pycolmap.Reconstruction, path: str | Path, text: bool = False) -> Path:
    """Write a COLMAP model (binary by default) into folder `path` (created): a pycolmap
    reconstruction with pycolmap, a numpy `Model` with `dfsfm.data.colmap_model.write_model`."""
    if not isinstance(model, pycolmap.Reconstruction):
        return colmap_model.write_model(model, path, text)
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    if text:
        model.write_text(str(path))
    else:
        model.write_binary(str(path))
    return path


def replace_model(rec: Model | pycolmap.Reconstruction, path: str | Path) -> Path:
    """Write a model into folder `path` atomically (a temporary folder beside it, then a rename)."""
    import os
    import shutil
    import tempfile

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}-", dir=path.parent))
    write_model(rec, tmp)
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)
    return path


def read_reconstruction(path: str | Path) -> pycolmap.Reconstruction:
    path = Path(path)
    if not path.is_dir() or not any((path / f).exists() for f in ("cameras.bin", "cameras.txt")):
        raise FileNotFoundError(f"no COLMAP model (cameras.bin / cameras.txt) in {path}")
    return pycolmap.Reconstruction(str(path))


# ---- database, verification, mapping -------------------------------------------------------------
def reconstruction_stats(rec: pycolmap.Reconstruction) -> dict:
    """Counts of a reconstruction, as reported in summary.json."""
    return {"registered_images": int(rec.num_reg_images()), "points": int(rec.num_points3D()),
            "observations": int(rec.compute_num_observations()),
            "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
            "mean_reprojection_error": float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else 0.0}


def write_database(db_path: str | Path, cameras: dict[int, tuple[Camera, bool]],
                   images: list[tuple[int, str, int]], keypoints: dict[int, np.ndarray],
                   matches: dict[tuple[int, int], np.ndarray]) -> None:
    """Create a COLMAP database from scratch.

    cameras: camera_id -> (Camera, has_prior_focal_length); images: (image_id, name, camera_id);
    keypoints: image_id -> (K, 2) dfsfm pixels; matches: (image_id0, image_id1) -> (M, 2) keypoint
    indices. An existing file at `db_path` is replaced.
    """
    db_path = Path(db_path)
    if db_path.exists():
        db_path.unlink()
    with pycolmap.Database.open(str(db_path)) as db:
        with pycolmap.DatabaseTransaction(db):
            for cid, (cam, prior) in cameras.items():
                c = camera_to_colmap(cam, cid)
                c.has_prior_focal_length = bool(prior)
                db.write_camera(c, use_camera_id=True)
            for iid, name, cid in images:  # COLMAP adds trivial rigs and frames when it reads them
                db.write_image(pycolmap.Image(name=name, camera_id=cid, image_id=iid), use_image_id=True)
            for iid, kp in keypoints.items():
                db.write_keypoints(iid, to_colmap_xy(kp).astype(np.float32).reshape(-1, 2))
            for (i, j), m in matches.items():
                if len(m):
                    db.write_matches(i, j, np.ascontiguousarray(m, dtype=np.uint32).reshape(-1, 2))


def two_view_options(ransac_max_error: float, min_num_inliers: int = 15, min_inlier_ratio: float = 0.0,
                     seed: int = 0, max_num_trials: int = 10000) -> pycolmap.TwoViewGeometryOptions:
    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.max_error = float(ransac_max_error)
    opts.ransac.max_num_trials = int(max_num_trials)
    opts.ransac.min_num_trials = min(opts.ransac.min_num_trials, int(max_num_trials))
    opts.min_num_inliers = int(min_num_inliers)
    opts.min_inlier_ratio = float(min_inlier_ratio)
    opts.ransac.random_seed = int(seed)
    return opts


def verify_matches(db_path: str | Path, pairs: list[tuple[str, str]], ransac_max_error: float,
                   min_num_inliers: int = 15, min_inlier_ratio: float = 0.0, seed: int = 0,
                   num_threads: int = 1, progress: bool = False,
                   max_num_trials: int = 10000, shared_focal: bool = True) -> list[tuple[str, str, str]]:
    """Geometric verification (RANSAC on F / E / H, COLMAP's two-view estimator) of the raw matches
    of `pairs` in the database; writes each pair's two-view geometry as `pycolmap.verify_matches`
    does (the same inliers), but from the names in memory: image names may hold spaces or any
    character, which COLMAP's pairs text file cannot carry. Pairs are estimated on `num_threads`
    threads (pycolmap releases the GIL; each pair's RANSAC is seeded, so the result does not depend
    on the thread count). A pair whose estimate raises (odd data) stays unverified; returns those
    as (name0, name1, error message). `max_num_trials` caps each RANSAC (COLMAP's 10,000): a pair of
    views that do not overlap, whose few chance inliers never end the sampling early, costs all of them.
    `shared_focal=False` estimates the two images of a pair as two cameras even when they share one:
    COLMAP then skips the solve for the shared camera's focal length that it runs on such pairs
    (about 5x the cost of the fundamental / homography estimates, most of it spent on pairs that do
    not overlap); the inliers differ, and on real photos with a guessed focal length the models
    get much worse (docs/performance.md).
    """
    opts = two_view_options(ransac_max_error, min_num_inliers, min_inlier_ratio, seed, max_num_trials)
    with pycolmap.Database.open(str(db_path)) as db:
        images = {im.name: im for im in db.read_all_images()}
        cameras = {im.image_id: db.read_camera(im.camera_id) for im in images.values()}
        points = {im.image_id: solver_points(np.asarray(db.read_keypoints(im.image_id), np.float64)[:, :2],
                                             im.image_id)
                  for im in images.values()}
        if not shared_focal:  # the second image of a pair through a copy of its camera with another id
            offset = max(c.camera_id for c in cameras.values()) + 1
            others = {iid: _camera_copy(c, c.camera_id + offset) for iid, c in cameras.items()}
        jobs = [(a, b, images[a].image_id, images[b].image_id) for a, b in pairs]
        jobs = [(a, b, i, j, db.read_matches(i, j)) for a, b, i, j in jobs if db.exists_matches(i, j)]

    def estimate(job):
        a, b, i, j, matches = job
        try:
            second = cameras[j] if shared_focal else others[j]
            return pycolmap.estimate_two_view_geometry(cameras[i], points[i], second, points[j], matches, opts)
        except (RuntimeError, ValueError) as e:
            return f"{type(e).__name__}: {error_line(e)}"

    failed = []
    with ThreadPoolExecutor(max(1, int(num_threads))) as pool:
        results = list(tqdm(pool.map(estimate, jobs), total=len(jobs), desc="verification", unit="pair",
                            disable=not progress))
    with pycolmap.Database.open(str(db_path)) as db, pycolmap.DatabaseTransaction(db):
        for (a, b, i, j, _), geometry in zip(jobs, results):
            if db.exists_two_view_geometry(i, j):
                db.delete_two_view_geometry(i, j)
            if isinstance(geometry, str):
                failed.append((a, b, geometry))
            else:
                db.write_two_view_geometry(i, j, geometry)
    return failed


SOLVER_NUDGE_PX = 1e-3


def solver_points(xy: np.ndarray, image_id: int) -> np.ndarray:
    """An image's keypoints as the two-view solvers get them: each moved by at most
    `SOLVER_NUDGE_PX` (a thousandth of a pixel, seeded by the image id, so a rerun is the same).

    Quantized matches sit on a grid, many of them on one grid row or column in both views, so a
    RANSAC sample of six can be exactly degenerate. pycolmap's shared-focal solver
    (`poselib::relpose_6pt_shared_focal`, run on pairs of one camera of unknown focal length) then
    solves a singular system and writes past its buffers: a segmentation fault that takes the
    process down (33 of 400 RANSAC seeds on one pair of a texture-less ring's matches at 2x, none once
    nudged). A thousandth of a pixel is far below any threshold the verification uses; the
    database keeps the exact keypoints."""
    rng = np.random.default_rng(int(image_id))
    return xy + rng.uniform(-SOLVER_NUDGE_PX, SOLVER_NUDGE_PX, xy.shape)


def _camera_copy(camera: pycolmap.Camera, camera_id: int) -> pycolmap.Camera:
    copy = pycolmap.Camera(model=camera.model, width=camera.width, height=camera.height,
                           params=camera.params, camera_id=camera_id)
    copy.has_prior_focal_length = camera.has_prior_focal_length
    return copy


def prune_weak_pairs(db_path: str | Path, keep_top_k: int, min_inlier_ratio: float) -> list[tuple[str, str, int, float]]:
    """Remove verified pairs that are weak on both counts from the database's view graph.

    A pair survives when it is among the `keep_top_k` pairs with the most inliers of both its
    images, when it is the strongest pair of either image (no image loses its last link), or when
    at least `min_inlier_ratio` of its matches are inliers. Semi-dense matches
    between views that do not overlap (or of a symmetric object's far side) still fit a loose
    fundamental matrix at 30-50 %; each image's strongest pairs keep a scene of few, weak matches
    (texture-poor views) connected. Returns the removed pairs as (name0, name1, inliers, ratio).
    """
    with pycolmap.Database.open(str(db_path)) as db:
        names, verified = _verified_pairs(db)
        pairs = [(i, j, n, n / max(1, int(db.read_matches(i, j).shape[0]))) for i, j, n in verified]
        top: dict[int, set] = {}
        best: set = set()
        for image_id in names:
            mine = sorted((p for p in pairs if image_id in p[:2]), key=lambda p: -p[2])
            top[image_id] = {p[:2] for p in mine[:int(keep_top_k)]}
            best.update(p[:2] for p in mine[:1])
        removed = []
        for i, j, n, ratio in pairs:
            if ratio < min_inlier_ratio and (i, j) not in best and not ((i, j) in top[i] and (i, j) in top[j]):
                db.delete_two_view_geometry(i, j)
                removed.append((names[i], names[j], n, ratio))
    return removed


def verified_pair_counts(db_path: str | Path) -> list[tuple[str, str, int]]:
    """(name0, name1, inliers) of every verified pair, most inliers first."""
    with pycolmap.Database.open(str(db_path)) as db:
        names, verified = _verified_pairs(db)
    return sorted(((names[i], names[j], n) for i, j, n in verified), key=lambda r: -r[2])


# ---- radial distortion: where it can be observed -------------------------------------------------
OUTER_RADIUS = 0.6  # of the half-diagonal: the outer image, where radial distortion shows


def outer_fraction(observations: list[tuple[np.ndarray, int, int]]) -> float | None:
    """Of the observations `(xy (N, 2) dfsfm pixels, W, H)` of every image, the fraction farther than
    `OUTER_RADIUS` x the half-diagonal from the image centre (None without observations).

    A radial distortion k moves a point by k r^2 of its radius r, so observations that stay near the
    centre cannot tell k from a change of focal length. A uniform spread over a 4:3 image puts 41 %
    of its points in the outer image; an object in the middle of the frame a few %.
    """
    total = outer = 0
    for xy, w, h in observations:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        r = np.linalg.norm(xy - [(w - 1) / 2, (h - 1) / 2], axis=1)
        outer += int((r > OUTER_RADIUS * 0.5 * np.hypot(w, h)).sum())
        total += len(xy)
    return outer / total if total else None


def model_observations(rec: pycolmap.Reconstruction) -> list[tuple[np.ndarray, int, int]]:
    """`(xy, W, H)` per registered image of its keypoints that observe a 3D point."""
    out = []
    for iid in rec.reg_image_ids():
        image = rec.images[iid]
        cam = rec.cameras[image.camera_id]
        xy = [p.xy for p in image.points2D if p.has_point3D()]
        out.append((from_colmap_xy(np.asarray(xy, np.float64).reshape(-1, 2)), int(cam.width), int(cam.height)))
    return out


def verified_observations(db_path: str | Path) -> list[tuple[np.ndarray, int, int]]:
    """`(xy, W, H)` per image of its keypoints that are an inlier of a verified pair: what mapping
    will triangulate, before there is a model."""
    with pycolmap.Database.open(str(db_path)) as db:
        used: dict[int, set] = {}
        ids, geoms = db.read_two_view_geometries()
        for pair_id, g in zip(ids, geoms):
            m = np.asarray(g.inlier_matches).reshape(-1, 2)
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            used.setdefault(int(a), set()).update(m[:, 0].tolist())
            used.setdefault(int(b), set()).update(m[:, 1].tolist())
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        out = []
        for image in db.read_all_images():
            idx = sorted(used.get(int(image.image_id), ()))
            if idx:
                kp = np.asarray(db.read_keypoints(image.image_id), np.float64)[idx, :2]
                cam = cameras[image.camera_id]
                out.append((from_colmap_xy(kp), int(cam.width), int(cam.height)))
        return out


def _verified_pairs(db) -> tuple[dict[int, str], list[tuple[int, int, int]]]:
    """An open database's image names by id and its verified pairs as (image_id0, image_id1, inliers)."""
    names = {im.image_id: im.name for im in db.read_all_images()}
    ids, geoms = db.read_two_view_geometries()
    return names, [(*pycolmap.pair_id_to_image_pair(pair_id), int(len(g.inlier_matches)))
                   for pair_id, g in zip(ids, geoms)]


def incremental_options(max_error: float, min_num_matches: int, refine_intrinsics: bool,
                        num_threads: int, seed: int, min_model_size: int = 3,
                        init_min_tri_angle: float | None = None,
                        refine_distortion: bool = True,
                        abs_pose_min_num_inliers: int | None = None) -> pycolmap.IncrementalPipelineOptions:
    """COLMAP's incremental mapper with the reprojection thresholds tied to `max_error` pixels;
    `refine_distortion=False` holds the cameras' radial distortion at its database value;
    `abs_pose_min_num_inliers`: the 2D-3D inliers that register an image (None: COLMAP's 30)."""
    o = pycolmap.IncrementalPipelineOptions()
    o.min_num_matches = int(min_num_matches)
    o.min_model_size = int(min_model_size)
    o.num_threads = int(num_threads)
    o.random_seed = int(seed)
    o.extract_colors = True
    o.mapper.init_max_error = float(max_error)
    o.mapper.abs_pose_max_error = float(max_error) * 3.0  # COLMAP's ratio (12 px for 4 px)
    o.mapper.filter_max_reproj_error = float(max_error)
    o.triangulation.complete_max_reproj_error = float(max_error)
    o.triangulation.merge_max_reproj_error = float(max_error)
    if init_min_tri_angle is not None:
        o.mapper.init_min_tri_angle = float(init_min_tri_angle)
    if abs_pose_min_num_inliers is not None:
        o.mapper.abs_pose_min_num_inliers = int(abs_pose_min_num_inliers)
    o.ba_refine_focal_length = refine_intrinsics
    o.ba_refine_extra_params = refine_intrinsics and refine_distortion
    o.ba_refine_principal_point = False
    o.mapper.abs_pose_refine_focal_length = refine_intrinsics
    o.mapper.abs_pose_refine_extra_params = refine_intrinsics and refine_distortion
    return o


class MappingStopped(Exception):
    """A mapper stopped at its next registration because the run no longer waits for it."""


def map_incremental(db_path: str | Path, image_dir: str | Path, out_dir: str | Path,
                    options: pycolmap.IncrementalPipelineOptions, num_images: int,
                    progress: bool = True, input_path: str | Path | None = None,
                    desc: str = "mapping", position: int | None = None,
                    stop: threading.Event | None = None) -> dict[int, pycolmap.Reconstruction]:
    """pycolmap.incremental_mapping with a progress bar over registered images; `input_path`: a
    model on disk that the mapper continues (registering the images it lacks) instead of starting
    from an initial pair. Once `stop` is set, `MappingStopped` at the next registration."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tqdm(total=num_images, desc=desc, unit="img", disable=not progress, position=position,
              leave=position is None) as bar:
        def initial():
            if stop is not None and stop.is_set():
                raise MappingStopped(desc)
            bar.update(2)

        def next_image():
            if stop is not None and stop.is_set():
                raise MappingStopped(desc)
            bar.update(1)

        return pycolmap.incremental_mapping(str(db_path), str(image_dir), str(out_dir), options=options,
                                            input_path="" if input_path is None else str(input_path),
                                            initial_image_pair_callback=initial,
                                            next_image_callback=next_image)


def map_incremental_attempts(db_path: str | Path, image_dir: str | Path, out_dir: str | Path, options,
                             attempts: int, num_images: int, ahead: int = 1, side_by_side: int = 1,
                             progress: bool = True):
    """Attempts 1..`attempts` of the incremental mapper (`options(k)`: attempt k's options; its
    models under `out_dir/k`), yielded in order as (k, models, error): models {} and the
    RuntimeError where pycolmap built nothing. The first `ahead` attempts, which the caller takes
    whatever they give, run `side_by_side` at a time in threads (pycolmap releases the GIL while it
    maps); the later ones only when the caller asks for them. A mapper on one thread builds the same
    model side by side as alone, so the result does not depend on `side_by_side`. Where one of them
    raises anything else (or the run is interrupted), the others stop at their next registration
    and the exception goes on at once."""
    stop = threading.Event()

    def run(k: int, position: int | None = None):
        try:
            return map_incremental(db_path, image_dir, Path(out_dir) / str(k), options(k), num_images, progress,
                                   desc=f"mapping {k}" if position is not None else "mapping",
                                   position=position, stop=stop), None
        except RuntimeError as e:  # pycolmap on odd data: this attempt built nothing
            return {}, e

    first = min(int(ahead), int(attempts))
    if side_by_side > 1 and first > 1:
        with ThreadPoolExecutor(min(int(side_by_side), first)) as pool:
            futures = [pool.submit(run, k, (k - 1) % side_by_side) for k in range(1, first + 1)]
            try:
                done = [f.result() for f in futures]
            except BaseException:
                stop.set()
                raise
    else:
        done = [run(k) for k in range(1, first + 1)]
    for k, (found, error) in enumerate(done, 1):
        yield k, found, error
    for k in range(first + 1, int(attempts) + 1):
        yield (k, *run(k))


def map_global(db_path: str | Path, image_dir: str | Path, out_dir: str | Path, num_threads: int,
               seed: int, min_num_matches: int, refine_distortion: bool = True) -> dict[int, pycolmap.Reconstruction]:
    """pycolmap.global_mapping (GLOMAP): rotation averaging + global positioning;
    `refine_distortion=False` holds the radial distortion in its bundle adjustment."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    o = pycolmap.GlobalPipelineOptions()
    o.num_threads = int(num_threads)
    o.random_seed = int(seed)
    o.min_num_matches = int(min_num_matches)
    o.mapper.bundle_adjustment.refine_extra_params = bool(refine_distortion)
    return pycolmap.global_mapping(str(db_path), str(image_dir), str(out_dir), options=o)


def sift_database(db_path: str | Path, image_dir: str | Path, names: list[str], single_camera: bool,
                  max_num_features: int | None, max_image_size: int, ransac_max_error: float | None,
                  num_threads: int, sequential_overlap: int | None = None,
                  known_cameras: dict[str, Camera] | None = None,
                  pairs: list[tuple[str, str]] | None = None) -> dict[str, tuple[int, int]]:
    """COLMAP's own SIFT extraction + matching + verification into a new database (the
    detector-based baseline; the ground-truth tracks of `dfsfm.sfm.real_tracks`). None keeps
    COLMAP's default for `max_num_features` / `ransac_max_error`. With `known_cameras` (name ->
    PINHOLE camera of the image's size) each image gets its own camera holding it, with a prior
    focal length. Pairs: all of them, `sequential_overlap` neighbours, or the given `pairs` (image
    names; COLMAP reads them from a text file, so these names may hold no whitespace). Returns name
    -> (image_id, camera_id); `ValueError` names an image COLMAP could not read or read at another
    size, or one whose name the pairs file cannot carry."""
    db_path = Path(db_path)
    if pairs is not None:
        odd = next((n for pair in pairs for n in pair if not n or any(c.isspace() for c in n)), None)
        if odd is not None:
            raise ValueError(f"{Path(image_dir) / odd}: matcher=sift with a pair selection reads the pairs from "
                             f"a text file, which cannot carry an image name with whitespace (rename the image, "
                             f"or use pairs=exhaustive)")
    if db_path.exists():
        db_path.unlink()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE" if known_cameras else "SIMPLE_RADIAL"
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = int(num_threads)
    ext.max_image_size = int(max_image_size)
    if max_num_features is not None:
        ext.sift.max_num_features = int(max_num_features)
    mode = pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.PER_IMAGE
    pycolmap.extract_features(str(db_path), str(image_dir), image_names=list(names), camera_mode=mode,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
    ids = {}
    with pycolmap.Database.open(str(db_path)) as db:
        for image in db.read_all_images():
            ids[image.name] = (int(image.image_id), int(image.camera_id))
            if known_cameras:
                known, old = known_cameras[image.name], db.read_camera(image.camera_id)
                if (int(old.width), int(old.height)) != (known.width, known.height):
                    raise ValueError(f"{Path(image_dir) / image.name}: COLMAP read it as {old.width}x{old.height}, "
                                     f"expected {known.width}x{known.height}")
                cam = camera_to_colmap(known, image.camera_id)
                cam.has_prior_focal_length = True
                db.update_camera(cam)
    missing = [n for n in names if n not in ids]
    if missing:
        raise ValueError(f"{Path(image_dir) / missing[0]}: COLMAP could not read this image")
    verif = pycolmap.TwoViewGeometryOptions()  # COLMAP's defaults but the threshold
    if ransac_max_error is not None:
        verif.ransac.max_error = float(ransac_max_error)
    verif.ransac.random_seed = 0
    match = pycolmap.FeatureMatchingOptions()
    match.num_threads = int(num_threads)
    if pairs is not None:
        pairing = pycolmap.ImportedPairingOptions()
        fd, pairs_file = tempfile.mkstemp(prefix=".pairs-", suffix=".txt", dir=db_path.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.writelines(f"{a} {b}\n" for a, b in pairs)
            pairing.match_list_path = pairs_file
            pycolmap.match_image_pairs(str(db_path), matching_options=match, pairing_options=pairing,
                                       verification_options=verif, device=pycolmap.Device.cpu)
        finally:
            os.unlink(pairs_file)
    elif sequential_overlap:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = int(sequential_overlap)
        pycolmap.match_sequential(str(db_path), matching_options=match, pairing_options=pairing,
                                  verification_options=verif, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_exhaustive(str(db_path), matching_options=match, verification_options=verif,
                                  device=pycolmap.Device.cpu)
    return ids


@contextmanager
def quiet_logs():
    """COLMAP's log at warnings and above inside the block, as it was after."""
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


def set_log_level(verbose: bool) -> None:
    pycolmap.logging.minloglevel = 0 if verbose else 2


# ---- refinement: observations, bundle adjustment, topology adjustment ----------------------------
@dataclass
class TrackObservations:
    """Every observation of every 3D point of a reconstruction, grouped by point (ascending id)."""

    point_id: np.ndarray  # (N,) int64
    image_id: np.ndarray  # (N,) int64
    point2D_idx: np.ndarray  # (N,) int64
    xy: np.ndarray  # (N, 2) the observation's keypoint, dfsfm pixels
    projected: np.ndarray  # (N, 2) its 3D point projected with the current pose and camera, dfsfm pixels
    depth: np.ndarray  # (N,) z of the 3D point in the camera
    focal: np.ndarray  # (N,) the camera's focal length (mean of fx, fy), pixels

    def __len__(self) -> int:
        return len(self.point_id)


def track_observations(rec: pycolmap.Reconstruction) -> TrackObservations:
    rows, xyz = [], {}
    for pid, p in rec.points3D.items():
        xyz[int(pid)] = np.asarray(p.xyz, np.float64)
        for e in p.track.elements:
            rows.append((int(pid), int(e.image_id), int(e.point2D_idx)))
    arr = np.array(rows, np.int64).reshape(-1, 3)
    arr = arr[np.lexsort((arr[:, 1], arr[:, 0]))]
    n = len(arr)
    xy, proj = np.zeros((n, 2)), np.zeros((n, 2))
    depth, focal = np.zeros(n), np.zeros(n)
    pts = np.stack([xyz[int(p)] for p in arr[:, 0]]) if n else np.zeros((0, 3))
    for iid in np.unique(arr[:, 1]):
        sel = np.flatnonzero(arr[:, 1] == iid)
        image = rec.images[int(iid)]
        kp = np.array([p.xy for p in image.points2D], np.float64).reshape(-1, 2)
        xy[sel] = from_colmap_xy(kp[arr[sel, 2]])
        cam = camera_from_colmap(rec.cameras[image.camera_id])
        pc = pose_from_colmap(image.cam_from_world()).transform(pts[sel])
        proj[sel], _ = cam.project(pc)
        depth[sel] = pc[:, 2]
        focal[sel] = float(np.mean(cam.focal))
    return TrackObservations(arr[:, 0], arr[:, 1], arr[:, 2], xy, proj, depth, focal)


def set_keypoints(rec: pycolmap.Reconstruction, image_id: np.ndarray, point2D_idx: np.ndarray,
                  xy: np.ndarray) -> None:
    """Move keypoints `(image_id, point2D_idx)` of the reconstruction to `xy` (dfsfm pixels)."""
    cxy = to_colmap_xy(xy)
    for iid in np.unique(image_id):
        sel = np.flatnonzero(image_id == iid)
        pts = rec.images[int(iid)].points2D
        for k in sel:
            pts[int(point2D_idx[k])].xy = cxy[k]
    rec.update_point_3d_errors()


def delete_observations(rec: pycolmap.Reconstruction, image_id: np.ndarray, point2D_idx: np.ndarray) -> int:
    """Remove observations `(image_id, point2D_idx)` from their tracks (a track left with one view
    goes, as COLMAP does); returns how many were removed."""
    removed = 0
    for iid, idx in zip(np.asarray(image_id).tolist(), np.asarray(point2D_idx).tolist()):
        if rec.images[int(iid)].points2D[int(idx)].has_point3D():
            rec.delete_observation(int(iid), int(idx))
            removed += 1
    return removed


def farthest_views(rec: pycolmap.Reconstruction) -> tuple[int, int]:
    """Image ids of the two registered images whose camera centres are farthest apart."""
    ids = sorted(int(i) for i in rec.reg_image_ids())
    centres = np.stack([np.asarray(rec.images[i].projection_center(), np.float64) for i in ids])
    d = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    a, b = np.unravel_index(int(np.argmax(d)), d.shape)
    return ids[a], ids[b]


def zero_distortion(rec: pycolmap.Reconstruction) -> None:
    """Set every camera's distortion parameters (SIMPLE_RADIAL's k, ...) to 0."""
    for cid in rec.cameras:
        cam = rec.cameras[cid]
        params = np.asarray(cam.params, np.float64).copy()
        params[list(cam.extra_params_idxs())] = 0.0
        cam.params = params
        rec.cameras[cid] = cam
    rec.update_point_3d_errors()


def _bundle_adjuster(rec: pycolmap.Reconstruction, refine_poses: bool, refine_intrinsics: bool, loss_scale: float,
                     max_iterations: int, num_threads: int, refine_distortion: bool, function_tolerance: float,
                     refine_principal_point: bool):
    o = pycolmap.BundleAdjustmentOptions()
    o.print_summary = False
    o.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    o.ceres.loss_function_scale = float(loss_scale)
    o.ceres.solver_options.max_num_iterations = int(max_iterations)
    o.ceres.solver_options.function_tolerance = float(function_tolerance)
    o.ceres.solver_options.num_threads = int(num_threads)
    o.refine_focal_length = bool(refine_intrinsics)
    o.refine_extra_params = bool(refine_intrinsics and refine_distortion)
    o.refine_principal_point = bool(refine_intrinsics and refine_principal_point)
    o.refine_rig_from_world = bool(refine_poses)
    config = pycolmap.BundleAdjustmentConfig()
    for iid in rec.reg_image_ids():
        config.add_image(iid)
    if refine_poses and rec.num_reg_images() >= 2:
        fixed, _ = farthest_views(rec)
        config.set_constant_rig_from_world_pose(rec.images[fixed].frame_id)
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    return pycolmap.create_default_ceres_bundle_adjuster(o, config, rec)


def bundle_adjust(rec: pycolmap.Reconstruction, refine_poses: bool = True, refine_intrinsics: bool = True,
                  loss_scale: float = 1.0, max_iterations: int = 100, num_threads: int = -1,
                  refine_distortion: bool = True, function_tolerance: float = 1e-6,
                  refine_principal_point: bool = False) -> int:
    """Bundle adjustment of all registered images and points with a Cauchy loss; the radial
    distortion is refined with the focal length unless `refine_distortion=False`, the principal
    point only with `refine_principal_point=True` (see `principal_point_evidence`).

    Gauge (paper supplementary, after COLMAP): the pose of one of the two farthest-apart views is
    held fixed; COLMAP's two-camera gauge then fixes one translation component of a second view.
    `refine_poses=False` holds every pose fixed (known-pose triangulation refinement).
    `function_tolerance`: Ceres stops when an iteration lowers the cost by less than this fraction
    (Ceres' default; COLMAP's 0 runs all `max_iterations` on refined keypoints, whose last
    iterations change the cost by parts per million). Returns the number of solver steps taken.
    """
    summary = _bundle_adjuster(rec, refine_poses, refine_intrinsics, loss_scale, max_iterations, num_threads,
                               refine_distortion, function_tolerance, refine_principal_point).solve()
    rec.update_point_3d_errors()
    steps = getattr(summary, "ceres_summary", None)  # absent when there was nothing to adjust
    return 0 if steps is None else max(0, int(steps.num_successful_steps + steps.num_unsuccessful_steps))


def camera_covariances(rec: pycolmap.Reconstruction, refine_principal_point: bool = False,
                       refine_distortion: bool = True, max_iterations: int = 100, num_threads: int = -1,
                       function_tolerance: float = 1e-6) -> tuple[pycolmap.Reconstruction, dict[int, dict]]:
    """A bundle adjustment of a copy of `rec` (poses, points, focal lengths; the principal points
    and k as the flags say) and the covariance of each camera's free parameters at its solution:
    the inverse of the linearised problem's information, scaled by the variance of the solution's
    reprojection errors per axis (px^2, from their median), so that standard deviations are in
    pixels of the data's own noise.

    Returns the adjusted copy and, per camera id with registered images, `params` (the solution,
    COLMAP's order), `free` (indices of the parameters the covariance rows stand for), `cov`
    and `observations`; no cameras when the covariance cannot be estimated (a rank-deficient
    problem)."""
    trial = pycolmap.Reconstruction(rec)
    adjuster = _bundle_adjuster(trial, True, True, 1.0, max_iterations, num_threads, refine_distortion,
                                function_tolerance, refine_principal_point)
    adjuster.solve()
    trial.update_point_3d_errors()
    options = pycolmap.BACovarianceOptions()
    options.params = pycolmap.BACovarianceOptionsParams.ALL
    cov = pycolmap.estimate_ba_covariance(options, trial, adjuster)
    if cov is None:
        return trial, {}
    # the residuals' variance per image axis, robustly: a 2D Gaussian error of sigma per axis has a
    # Rayleigh-distributed length with median sigma sqrt(2 ln 2) (points' mean errors, by track length)
    errors = np.array([p.error for p in trial.points3D.values() for _ in p.track.elements])
    noise = float(np.median(errors)) ** 2 / (2 * np.log(2)) if len(errors) else 1.0
    counts: dict[int, int] = {}
    for iid in trial.reg_image_ids():
        im = trial.images[iid]
        counts[im.camera_id] = counts.get(im.camera_id, 0) + int(im.num_points3D)
    out = {}
    for cid, cam in trial.cameras.items():
        if cid not in counts:
            continue
        c = cov.get_other_params_cov(cam.params)
        if c is None:
            return trial, {}
        held = set() if refine_distortion else set(cam.extra_params_idxs())
        if not refine_principal_point:
            held |= set(cam.principal_point_idxs())
        out[int(cid)] = {"params": np.array(cam.params), "free": [k for k in range(len(cam.params)) if k not in held],
                         "cov": np.asarray(c) * noise, "observations": counts[cid]}
    return trial, out


def parameter_sigma(entry: dict, indices) -> np.ndarray:
    """Standard deviations (px) of the parameters `indices` of a `camera_covariances` entry."""
    rows = [entry["free"].index(k) for k in indices]
    return np.sqrt(np.maximum(np.diag(entry["cov"])[rows], 0))


def principal_point_evidence(rec: pycolmap.Reconstruction, max_iterations: int = 100, num_threads: int = -1,
                             refine_distortion: bool = True, function_tolerance: float = 1e-6) -> dict:
    """What the tracks say about each camera's principal point: `camera_covariances` with the
    principal points free. Per camera id: `shift_px` (of the free solution from the current
    principal point), `sigma_px` (per axis), `observations`, `mahalanobis` (the shift's length in
    standard deviations, both axes together) and `effect` (``mahalanobis / sqrt(2 x observations)``:
    the systematic residual per image coordinate that the free principal point explains, in noise
    standard deviations; a pull by noise and small systematic errors stays near 0 however many
    observations, a real offset is a fixed share of the noise); empty when the covariance cannot
    be estimated."""
    trial, covs = camera_covariances(rec, True, refine_distortion, max_iterations, num_threads, function_tolerance)
    per_camera = {}
    for cid, e in covs.items():
        pp_idx = list(trial.cameras[cid].principal_point_idxs())
        shift = e["params"][pp_idx] - np.asarray(rec.cameras[cid].params)[pp_idx]
        rows = [e["free"].index(k) for k in pp_idx]
        cov = np.asarray(e["cov"])[np.ix_(rows, rows)]
        try:
            mahalanobis = float(np.sqrt(max(shift @ np.linalg.solve(cov, shift), 0.0)))
        except np.linalg.LinAlgError:
            mahalanobis = float("inf")
        per_camera[cid] = {"shift_px": shift.tolist(), "sigma_px": parameter_sigma(e, pp_idx).tolist(),
                           "observations": e["observations"], "mahalanobis": mahalanobis,
                           "effect": mahalanobis / np.sqrt(2.0 * max(e["observations"], 1))}
    return per_camera


def verified_pair_geometry(rec: pycolmap.Reconstruction, db_path: str | Path):
    """For every verified pair of the database whose two images `rec` registered (matched by
    name): `(name0, name1, E, x0, x1, focal)` — the model's essential matrix of the pair
    (cam1_from_cam0, unit baseline), the pair's inlier matches as normalised camera coordinates
    (N, 2) each (the model's cameras, distortion removed) and the pair's mean focal length (px).
    Pairs without inliers or without a baseline are left out."""
    from .evidence import essential_matrix

    with pycolmap.Database.open(str(db_path)) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        ids, geoms = db.read_two_view_geometries()
        by_name = {rec.images[i].name: int(i) for i in rec.reg_image_ids()}
        keypoints: dict[int, np.ndarray] = {}
        for pair_id, g in zip(ids, geoms):
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            ra, rb = by_name.get(names.get(a)), by_name.get(names.get(b))
            m = np.asarray(g.inlier_matches).reshape(-1, 2)
            if ra is None or rb is None or len(m) == 0:
                continue
            ia, ib = rec.images[ra], rec.images[rb]
            rel = ib.cam_from_world() * ia.cam_from_world().inverse()
            E = essential_matrix(rel.rotation.matrix(), rel.translation)
            if E is None:
                continue
            for i in (a, b):
                if i not in keypoints:
                    keypoints[i] = np.asarray(db.read_keypoints(i), np.float64)[:, :2]
            ca, cb = rec.cameras[ia.camera_id], rec.cameras[ib.camera_id]
            x0 = np.asarray(ca.cam_from_img(keypoints[a][m[:, 0]]), np.float64)
            x1 = np.asarray(cb.cam_from_img(keypoints[b][m[:, 1]]), np.float64)
            focal = 0.5 * (float(np.mean(ca.params[list(ca.focal_length_idxs())]))
                           + float(np.mean(cb.params[list(cb.focal_length_idxs())])))
            yield names[a], names[b], E, x0, x1, focal


class TopologyAdjuster:
    """Track topology adjustment with COLMAP's triangulator on the database's correspondence graph:
    complete tracks with observations that failed before, merge tracks, filter observations whose
    reprojection error exceeds a threshold. Without a database only the filter is available."""

    def __init__(self, rec: pycolmap.Reconstruction, db_path: str | Path | None = None,
                 min_num_matches: int = 15):
        self.rec, self.db, self.mapper = rec, None, None
        if db_path is not None:
            self.db = pycolmap.Database.open(str(db_path))
            opts = pycolmap.DatabaseCacheOptions()
            opts.min_num_matches = int(min_num_matches)
            cache = pycolmap.DatabaseCache.create(self.db, opts)
            self.mapper = pycolmap.IncrementalMapper(cache)
            self.mapper.begin_reconstruction(rec)
            self.observations = self.mapper.observation_manager
        else:
            self.observations = pycolmap.ObservationManager(rec)

    @staticmethod
    def _triangulator_options(max_error: float) -> pycolmap.IncrementalTriangulatorOptions:
        """COLMAP's triangulator with its completion and merging thresholds at `max_error` px."""
        o = pycolmap.IncrementalTriangulatorOptions()
        o.complete_max_reproj_error = float(max_error)
        o.merge_max_reproj_error = float(max_error)
        return o

    def complete_and_merge(self, max_error: float) -> int:
        """Observations added by completing and merging tracks (0 without a database)."""
        if self.mapper is None:
            return 0
        o = self._triangulator_options(max_error)
        before = self.rec.compute_num_observations()
        self.mapper.complete_and_merge_tracks(o)
        return int(self.rec.compute_num_observations() - before)

    def triangulate(self, max_error: float, min_tri_angle: float = 1.5) -> int:
        """Observations added by triangulating, with the current poses and cameras, the database's
        correspondences of every registered image that no track holds yet: new tracks (two-view ones
        too), and longer ones where a correspondence continues a track (COLMAP's triangulator);
        0 without a database."""
        if self.mapper is None:
            return 0
        o = self._triangulator_options(max_error)
        o.min_angle = float(min_tri_angle)
        o.ignore_two_view_tracks = False
        before = self.rec.compute_num_observations()
        for image_id in sorted(self.rec.reg_image_ids()):
            self.mapper.triangulate_image(o, int(image_id))
        return int(self.rec.compute_num_observations() - before)

    def filter(self, max_error: float, min_tri_angle: float = 1.5) -> int:
        """Observations removed: reprojection error above `max_error`, negative depth, or a point
        seen under less than `min_tri_angle` degrees."""
        n = int(self.observations.filter_all_points3D(float(max_error), float(min_tri_angle)))
        self.rec.update_point_3d_errors()
        return n

    def close(self) -> None:
        if self.mapper is not None:
            self.mapper.end_reconstruction(False)
            self.mapper = None
        if self.db is not None:
            self.db.close()
            self.db = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def triangulate_known_poses(rec: pycolmap.Reconstruction, db_path: str | Path, image_dir: str | Path,
                            out_dir: str | Path, max_error: float, num_threads: int = -1) -> pycolmap.Reconstruction:
    """Points triangulated from the database's verified matches with the poses and cameras of `rec`
    held fixed (COLMAP's point_triangulator)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    o = pycolmap.IncrementalPipelineOptions()
    o.num_threads = int(num_threads)
    o.triangulation.complete_max_reproj_error = float(max_error)
    o.triangulation.merge_max_reproj_error = float(max_error)
    o.mapper.filter_max_reproj_error = float(max_error)
    return pycolmap.triangulate_points(rec, str(db_path), str(image_dir), str(out_dir), clear_points=True,
                                       options=o, refine_intrinsics=False)


def reconstruction_from_poses(cameras: dict[int, Camera], images: list[tuple[int, str, int, Pose]]
                              ) -> pycolmap.Reconstruction:
    """A reconstruction without points: cameras (id -> Camera) and registered images
    (image_id, name, camera_id, cam_from_world)."""
    model = Model(cameras=dict(cameras))
    for iid, name, cid, pose in images:
        model.images[iid] = ImageRecord(name, cid, pose)
    return model_to_reconstruction(model)
