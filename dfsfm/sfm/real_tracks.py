"""Ground-truth feature tracks of real calibrated scenes, built with COLMAP (the tracks, their cache
and the training bags cut from them: `dfsfm.data.real_tracks`).

`build_real_tracks(scene_dir)` turns a scene folder with ground-truth ``intrins/`` and ``poses/``
(`dfsfm.data.scene` layout) into sub-pixel feature tracks:

1. every image is loaded upright (`dfsfm.data.images.load_image`) and downsized so its longest edge
   is at most `max_edge` (``cv2.INTER_AREA``, never up; `resize_longest`); K follows with the
   project's convention ``f' = f * s``, ``c' = (c + 0.5) * s - 0.5`` (per axis);
2. COLMAP SIFT (`colmap.sift_database`: extraction + exhaustive matching with geometric verification)
   on those working-scale images, one PINHOLE camera per image holding its ground-truth K;
3. COLMAP's point triangulator (`colmap.triangulate_known_poses`) with the ground-truth poses and
   intrinsics held fixed: tracks are built from the verified matches, 3D points triangulated and
   refined (points only), observations above `max_error` filtered;
4. a track is kept when it has at least `min_views` observations in distinct images and *every*
   observation reprojects within `max_error` px of its SIFT keypoint (otherwise the whole track is
   dropped), with the point in front of every camera.

The ground-truth location of an observation is the projection of the track's 3D point into the view
(`obs_xy`), not the SIFT keypoint (`obs_keypoint`, kept for reference). All pixel coordinates and
intrinsics are at the working (resized) scale in dfsfm's convention (centre of the top-left pixel at
(0, 0); COLMAP's +0.5 is handled by `dfsfm.sfm.colmap`).
"""

from __future__ import annotations

import logging
import shutil
import sys
import tempfile
import time
import warnings
import zipfile
from pathlib import Path

import cv2
import numpy as np

from ..data.real_tracks import RealTracks, RealTracksError, cache_key, cache_path, load_working_image, scene_signature
from ..data.scene import SceneFormatError, read_scene
from ..geometry import Camera, Pose
from . import colmap

log = logging.getLogger(__name__)


def _sift_database(db_path: Path, image_dir: Path, names: list[str], K: np.ndarray, sizes: np.ndarray,
                   num_threads: int) -> dict[str, tuple[int, int]]:
    """SIFT extraction + exhaustive matching + verification (COLMAP's defaults) into a new database,
    one PINHOLE camera per image holding its K. Returns name -> (image_id, camera_id)."""
    cameras = {n: Camera.from_K(K[k], int(sizes[k, 0]), int(sizes[k, 1])) for k, n in enumerate(names)}
    try:  # the images are already at the working scale
        return colmap.sift_database(db_path, image_dir, names, False, None, int(sizes.max()), None, num_threads,
                                    known_cameras=cameras)
    except ValueError as e:
        raise RealTracksError(str(e)) from e


def _triangulate(db_path: Path, image_dir: Path, out_dir: Path, names: list[str], K: np.ndarray,
                 sizes: np.ndarray, poses: np.ndarray, ids: dict[str, tuple[int, int]], max_error: float,
                 num_threads: int):
    """COLMAP's point triangulator with the GT cameras and poses held fixed; returns the
    `dfsfm.sfm.colmap.TrackObservations` of the result (image ids are COLMAP's), the map
    image id -> image index and the 3D points (point id -> xyz)."""

    cameras, images = {}, []
    for k, name in enumerate(names):
        iid, cid = ids[name]
        cameras[cid] = Camera.from_K(K[k], int(sizes[k, 0]), int(sizes[k, 1]))
        images.append((iid, name, cid, Pose.from_matrix(poses[k])))
    rec = colmap.reconstruction_from_poses(cameras, images)
    rec = colmap.triangulate_known_poses(rec, db_path, image_dir, out_dir, max_error, num_threads)
    id_to_index = {ids[n][0]: k for k, n in enumerate(names)}
    for iid, image in rec.images.items():  # the triangulator must not have moved a camera
        k = id_to_index[int(iid)]
        T = np.asarray(image.cam_from_world().matrix(), np.float64)
        if not np.allclose(T, poses[k][:3], atol=1e-6):
            raise RealTracksError(f"{image_dir / names[k]}: COLMAP changed a ground-truth pose")
    obs = colmap.track_observations(rec)
    xyz = {int(pid): np.asarray(p.xyz, np.float64) for pid, p in rec.points3D.items()}
    return obs, id_to_index, xyz


def _select_tracks(point_id, image_index, keypoint, xyz_of_point, K, poses, min_views, max_error):
    """Keep whole tracks: >= min_views distinct images, every observation within max_error px and in
    front of its camera. Returns (track_start, obs_image, obs_xy, obs_keypoint, points)."""
    M = len(point_id)
    if M == 0:
        z = np.zeros(0, np.int64)
        return np.zeros(1, np.int64), z, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 3))
    # group by point (point_id ascending, then image index)
    order = np.lexsort((image_index, point_id))
    point_id, image_index, keypoint = point_id[order], image_index[order], keypoint[order]
    starts = np.flatnonzero(np.r_[True, point_id[1:] != point_id[:-1]])
    lengths = np.diff(np.r_[starts, M])
    pids = point_id[starts]
    X = np.stack([xyz_of_point[int(p)] for p in pids])
    Xo = np.repeat(X, lengths, axis=0)
    proj = np.zeros((M, 2))
    depth = np.zeros(M)
    for i in np.unique(image_index):
        sel = image_index == i
        pc = Xo[sel] @ poses[i][:3, :3].T + poses[i][:3, 3]
        depth[sel] = pc[:, 2]
        z = np.where(pc[:, 2] > 1e-12, pc[:, 2], 1.0)
        proj[sel] = (pc[:, :2] / z[:, None]) @ K[i][:2, :2].T + K[i][:2, 2]
    err = np.linalg.norm(proj - keypoint, axis=1)
    bad = ~((err <= max_error) & (depth > 1e-12))
    dup = np.r_[False, (image_index[1:] == image_index[:-1]) & (point_id[1:] == point_id[:-1])]
    bad_track = np.add.reduceat((bad | dup).astype(np.int64), starts) > 0
    keep_track = ~bad_track & (lengths >= min_views)
    keep_obs = np.repeat(keep_track, lengths)
    lengths = lengths[keep_track]
    track_start = np.r_[0, np.cumsum(lengths)].astype(np.int64)
    out_image, out_xy, out_kp = image_index[keep_obs].astype(np.int64), proj[keep_obs], keypoint[keep_obs]
    out_X = X[keep_track]
    # canonical order (COLMAP's point ids depend on its image ids, which follow thread timing):
    # by the first observation's image, then its keypoint y, x
    first = track_start[:-1]
    order = np.lexsort((out_kp[first, 0], out_kp[first, 1], out_image[first]))
    return _take_tracks(track_start, out_image, out_xy, out_kp, out_X, order)


def _take_tracks(track_start, obs_image, obs_xy, obs_kp, points, pick):
    """Tracks `pick` (in that order) of a track set."""
    pick = np.asarray(pick, np.int64)
    lengths = np.diff(track_start)[pick]
    new_start = np.r_[0, np.cumsum(lengths)].astype(np.int64)
    rows = np.arange(new_start[-1]) + np.repeat(track_start[pick] - new_start[:-1], lengths)
    return new_start, obs_image[rows], obs_xy[rows], obs_kp[rows], points[pick]


def _cap_tracks(track_start, obs_image, obs_xy, obs_kp, points, max_tracks, seed=0):
    T = len(points)
    if max_tracks is None or T <= max_tracks:
        return track_start, obs_image, obs_xy, obs_kp, points
    pick = np.sort(np.random.default_rng(seed).choice(T, int(max_tracks), replace=False))
    return _take_tracks(track_start, obs_image, obs_xy, obs_kp, points, pick)


# ---- build ------------------------------------------------------------------------------------------
class _Stages:
    def __init__(self, scene: str, enabled: bool):
        self.scene, self.enabled, self.t0 = scene, enabled, time.perf_counter()

    def __call__(self, msg: str) -> None:
        line = f"[real_tracks {self.scene} {time.perf_counter() - self.t0:6.1f}s] {msg}"
        if self.enabled:
            print(line, file=sys.stderr, flush=True)
        else:
            log.debug(line)


def build_real_tracks(scene_dir: str | Path, max_edge: int = 1024, min_views: int = 3, max_error: float = 0.7,
                      max_tracks: int | None = None, cache_dir: str | Path | None = None,
                      progress: bool = True, num_threads: int = -1) -> RealTracks:
    """Ground-truth tracks of a real calibrated scene folder (see the module docstring).

    With `cache_dir`, the result is saved as an ``.npz`` keyed by the scene's name and content and the
    arguments, and loaded from there next time (a corrupt file is rebuilt with a warning).
    """
    root = Path(scene_dir)
    try:
        scene = read_scene(root)
    except SceneFormatError as e:
        raise RealTracksError(f"{root}: cannot read the scene folder: {e}") from e
    for sub in ("intrins", "poses"):
        if not (root / sub).is_dir():
            raise RealTracksError(f"{root}: ground-truth tracks need {sub}/ (no folder {root / sub})")
    if int(max_edge) < 16 or int(min_views) < 2 or not float(max_error) > 0:
        raise RealTracksError(f"{root}: need max_edge >= 16, min_views >= 2, max_error > 0 "
                              f"(got {max_edge}, {min_views}, {max_error})")
    name = root.resolve().name
    names = scene.names
    key = path = None
    if cache_dir is not None:
        key = cache_key(name, scene_signature(root, names), max_edge, min_views, max_error, max_tracks)
        path = cache_path(cache_dir, name, key)
        if path.is_file():
            try:
                out = RealTracks.load_cache(path, key, root)
                if progress:
                    print(f"[real_tracks {name}] loaded {out.num_tracks} tracks from {path}", file=sys.stderr)
                return out
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
                warnings.warn(f"{path}: unreadable track cache ({type(e).__name__}: {e}); rebuilding",
                              stacklevel=2)
    with colmap.quiet_logs():
        out = _build(root, name, scene, int(max_edge), int(min_views), float(max_error), max_tracks, progress,
                     int(num_threads))
    if path is not None:
        out.save_cache(path, key)
    return out


def _build(root, name, scene, max_edge, min_views, max_error, max_tracks, progress, num_threads) -> RealTracks:
    from tqdm import tqdm

    say = _Stages(name, progress)
    names = scene.names
    I = len(names)
    sizes = np.zeros((I, 2), np.int64)
    scale = np.zeros(I)
    K = np.zeros((I, 3, 3))
    poses = np.stack([v.cam_from_world.matrix() for v in scene.views]).astype(np.float64)
    tmp = Path(tempfile.mkdtemp(prefix=f"dfsfm-real-tracks-{name}-"))
    try:
        image_dir = tmp / "images"
        image_dir.mkdir()
        stored = []
        for k, view in enumerate(tqdm(scene.views, desc=f"{name}: images", unit="img", disable=not progress)):
            image, sxy = load_working_image(view.image_path, max_edge)
            h, w = image.shape[:2]
            H, W = int(round(h / sxy[1])), int(round(w / sxy[0]))
            sizes[k] = (w, h)
            scale[k] = max(w, h) / max(W, H)
            K[k] = Camera.from_K(view.K, W, H).scale(float(sxy[0]), float(sxy[1])).K()
            png = f"{k:05d}.png"  # lossless, no EXIF: COLMAP sees exactly these pixels
            cv2.imwrite(str(image_dir / png), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            stored.append(png)
        say(f"{I} images at max_edge={max_edge}; SIFT extraction + exhaustive matching")
        db_path = tmp / "database.db"
        ids = _sift_database(db_path, image_dir, stored, K, sizes, num_threads)
        say("triangulating with the ground-truth cameras")
        obs, id_to_index, xyz = _triangulate(db_path, image_dir, tmp / "model", stored, K, sizes, poses, ids,
                                             max_error, num_threads)
        image_index = np.array([id_to_index[int(i)] for i in obs.image_id], np.int64)
        n_points = len(np.unique(obs.point_id)) if len(obs) else 0
        res = _select_tracks(np.asarray(obs.point_id, np.int64), image_index, np.asarray(obs.xy, np.float64),
                             xyz, K, poses, min_views, max_error)
        res = _cap_tracks(*res, max_tracks)
        track_start, obs_image, obs_xy, obs_kp, points = res
        say(f"{n_points} COLMAP points -> {len(points)} tracks with >= {min_views} views all within "
            f"{max_error:g} px ({len(obs_image)} observations)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return RealTracks(name, root, max_edge, names, sizes, scale, K, poses, track_start, obs_image, obs_xy,
                      obs_kp, points)


