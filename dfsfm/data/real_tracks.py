"""Ground-truth feature tracks of real calibrated scenes, and refiner training bags made from them.

`build_real_tracks(scene_dir)` turns a scene folder with ground-truth ``intrins/`` and ``poses/``
(`dfsfm.data.scene` layout) into sub-pixel feature tracks:

1. every image is loaded upright (`dfsfm.data.images.load_image`) and downsized so its longest edge
   is at most `max_edge` (``cv2.INTER_AREA``, never up; `resize_longest`); K follows with the
   project's convention ``f' = f * s``, ``c' = (c + 0.5) * s - 0.5`` (per axis);
2. COLMAP SIFT (pycolmap ``extract_features`` + ``match_exhaustive`` with geometric verification)
   on those working-scale images, one PINHOLE camera per image holding its ground-truth K;
3. COLMAP's point triangulator (``pycolmap.triangulate_points``) with the ground-truth poses and
   intrinsics held fixed: tracks are built from the verified matches, 3D points triangulated and
   refined (points only), observations above `max_error` filtered;
4. a track is kept when it has at least `min_views` observations in distinct images and *every*
   observation reprojects within `max_error` px of its SIFT keypoint (otherwise the whole track is
   dropped), with the point in front of every camera.

The ground-truth location of an observation is the projection of the track's 3D point into the view
(`obs_xy`), not the SIFT keypoint (`obs_keypoint`, kept for reference). All pixel coordinates and
intrinsics are at the working (resized) scale in dfsfm's convention (centre of the top-left pixel at
(0, 0); COLMAP's +0.5 is handled by `dfsfm.sfm.colmap`).

`RealTrackBagDataset` cuts these tracks into bags with the item format of
`dfsfm.data.megadepth.TrackBagDataset`: a reference image first, then up to ``max_views - 1``
images sharing at least `min_shared` tracks with it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import sys
import tempfile
import time
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..geometry import Camera, Pose
from .images import load_image, resize_longest
from .megadepth import BagSample, TrackDataError, perturb, stack_views
from .scene import SceneFormatError, read_scene

log = logging.getLogger(__name__)

FORMAT_VERSION = 1  # bump when the same inputs give different tracks (invalidates caches)
_ARRAYS = ("sizes", "scale", "K", "poses", "track_start", "obs_image", "obs_xy", "obs_keypoint", "points")


class RealTracksError(ValueError):
    """A scene folder that cannot give ground-truth tracks; the message names the folder."""


# ---- result ---------------------------------------------------------------------------------------
@dataclass
class RealTracks:
    """Ground-truth tracks of one scene, numpy only, at the working scale (dfsfm pixel convention).

    Observations of track ``t`` are rows ``track_start[t]:track_start[t + 1]`` of the ``obs_*``
    arrays, sorted by image index, one per image.
    """

    scene: str
    root: Path
    max_edge: int
    names: list[str]  # image file names (inside images/)
    sizes: np.ndarray  # (I, 2) int W, H at the working scale
    scale: np.ndarray  # (I,) working / original (longest edge; K uses the exact per-axis ratios)
    K: np.ndarray  # (I, 3, 3) working scale
    poses: np.ndarray  # (I, 4, 4) cam_from_world
    track_start: np.ndarray  # (T + 1,) int64 offsets into the observation arrays
    obs_image: np.ndarray  # (M,) int64 image index
    obs_xy: np.ndarray  # (M, 2) float64 GT = projection of the track's 3D point
    obs_keypoint: np.ndarray  # (M, 2) float64 the SIFT keypoint itself
    points: np.ndarray  # (T, 3) world

    @property
    def num_tracks(self) -> int:
        return int(len(self.track_start) - 1)

    @property
    def num_observations(self) -> int:
        return int(len(self.obs_image))

    @property
    def num_images(self) -> int:
        return len(self.names)

    @property
    def obs_track(self) -> np.ndarray:
        """(M,) int64 track index of each observation."""
        return np.repeat(np.arange(self.num_tracks, dtype=np.int64), np.diff(self.track_start))

    def track(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(image indices (L,), GT locations (L, 2)) of track `t`."""
        a, b = int(self.track_start[t]), int(self.track_start[t + 1])
        return self.obs_image[a:b], self.obs_xy[a:b]

    def camera(self, i: int) -> Camera:
        return Camera.from_K(self.K[i], int(self.sizes[i, 0]), int(self.sizes[i, 1]))

    def pose(self, i: int) -> Pose:
        return Pose.from_matrix(self.poses[i])

    def load_image(self, i: int) -> np.ndarray:
        """Image `i`, RGB uint8 at the working scale (the resize used to build the tracks)."""
        image, _ = load_working_image(self.root / "images" / self.names[i], self.max_edge)
        w, h = (int(v) for v in self.sizes[i])
        if image.shape[:2] != (h, w):
            raise RealTracksError(f"{self.root / 'images' / self.names[i]}: size changed since the tracks "
                                  f"were built ({image.shape[1]}x{image.shape[0]} vs {w}x{h})")
        return image

    def project(self, points: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> (pixels (N, 2), z-depth (N,)) in image `i`."""
        pc = self.pose(i).transform(np.asarray(points, np.float64))
        uv, _ = self.camera(i).project(pc)
        return uv, pc[:, 2]

    # ---- (de)serialisation ----
    def _save(self, path: Path, key: str) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, key=np.array(key), scene=np.array(self.scene), max_edge=np.array(self.max_edge),
                         names=np.array(self.names, dtype=str), **{k: getattr(self, k) for k in _ARRAYS})
            os.chmod(tmp, 0o644)  # mkstemp makes it 0600
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    @classmethod
    def _load(cls, path: Path, key: str, root: Path) -> "RealTracks":
        with np.load(path, allow_pickle=False) as d:
            if str(d["key"]) != key:
                raise ValueError("cache key mismatch")
            arrays = {k: np.array(d[k]) for k in _ARRAYS}
            out = cls(str(d["scene"]), root, int(d["max_edge"]), [str(n) for n in d["names"]], **arrays)
        T, M = out.num_tracks, out.num_observations
        if (T < 0 or out.points.shape != (T, 3) or out.obs_xy.shape != (M, 2)
                or out.obs_keypoint.shape != (M, 2) or int(out.track_start[-1]) != M
                or out.K.shape != (len(out.names), 3, 3)):
            raise ValueError("inconsistent arrays")
        return out


# ---- images ---------------------------------------------------------------------------------------
def load_working_image(path: str | Path, max_edge: int) -> tuple[np.ndarray, np.ndarray]:
    """Load an image upright and downsize it to longest edge <= `max_edge` (INTER_AREA, never up).

    Returns (image (h, w, 3) uint8 RGB, scale_xy (2,) = (w / W, h / H))."""
    return resize_longest(load_image(path), int(max_edge))


# ---- cache ----------------------------------------------------------------------------------------
def scene_signature(root: Path, names: list[str]) -> str:
    """Cheap content hash of a scene folder: image names and byte sizes, the bytes of the
    intrins/ and poses/ text files."""
    h = hashlib.sha1()
    for name in names:
        stem = Path(name).stem
        h.update(f"{name}\0{(root / 'images' / name).stat().st_size}\0".encode())
        for sub in ("intrins", "poses"):
            h.update((root / sub / f"{stem}.txt").read_bytes())
            h.update(b"\0")
    return h.hexdigest()


def _cache_key(scene: str, signature: str, max_edge: int, min_views: int, max_error: float,
               max_tracks: int | None) -> str:
    return json.dumps({"version": FORMAT_VERSION, "scene": scene, "content": signature,
                       "max_edge": int(max_edge), "min_views": int(min_views),
                       "max_error": float(max_error), "max_tracks": None if max_tracks is None else int(max_tracks)},
                      sort_keys=True)


def cache_path(cache_dir: str | Path, scene: str, key: str) -> Path:
    return Path(cache_dir) / f"{scene}-{hashlib.sha1(key.encode()).hexdigest()[:16]}.npz"


# ---- COLMAP steps (module-level so tests can replace them) -----------------------------------------
def _sift_database(db_path: Path, image_dir: Path, names: list[str], K: np.ndarray, sizes: np.ndarray,
                   num_threads: int) -> dict[str, tuple[int, int]]:
    """SIFT extraction + exhaustive matching + verification into a new database, one PINHOLE camera
    per image holding its K. Returns name -> (image_id, camera_id)."""
    import pycolmap

    from ..sfm.colmap import camera_to_colmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = int(num_threads)
    ext.max_image_size = int(sizes.max())  # the images are already at the working scale
    pycolmap.extract_features(str(db_path), str(image_dir), image_names=list(names),
                              camera_mode=pycolmap.CameraMode.PER_IMAGE, reader_options=reader,
                              extraction_options=ext, device=pycolmap.Device.cpu)
    index = {n: k for k, n in enumerate(names)}
    ids = {}
    with pycolmap.Database.open(str(db_path)) as db:
        for image in db.read_all_images():
            k = index[image.name]
            cam = camera_to_colmap(Camera.from_K(K[k], int(sizes[k, 0]), int(sizes[k, 1])), image.camera_id)
            old = db.read_camera(image.camera_id)
            if (int(old.width), int(old.height)) != (int(sizes[k, 0]), int(sizes[k, 1])):
                raise RealTracksError(f"{image_dir / image.name}: COLMAP read it as {old.width}x{old.height}, "
                                      f"expected {sizes[k, 0]}x{sizes[k, 1]}")
            cam.has_prior_focal_length = True
            db.update_camera(cam)
            ids[image.name] = (int(image.image_id), int(image.camera_id))
    missing = [n for n in names if n not in ids]
    if missing:
        raise RealTracksError(f"{image_dir / missing[0]}: COLMAP could not read this image")
    verif = pycolmap.TwoViewGeometryOptions()
    verif.ransac.random_seed = 0
    match = pycolmap.FeatureMatchingOptions()
    match.num_threads = int(num_threads)
    pycolmap.match_exhaustive(str(db_path), matching_options=match, verification_options=verif,
                              device=pycolmap.Device.cpu)
    return ids


def _triangulate(db_path: Path, image_dir: Path, out_dir: Path, names: list[str], K: np.ndarray,
                 sizes: np.ndarray, poses: np.ndarray, ids: dict[str, tuple[int, int]], max_error: float,
                 num_threads: int):
    """COLMAP's point triangulator with the GT cameras and poses held fixed; returns the
    `dfsfm.sfm.colmap.TrackObservations` of the result (image ids are COLMAP's), the map
    image id -> image index and the 3D points (point id -> xyz)."""
    from ..sfm import colmap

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
        key = _cache_key(name, scene_signature(root, names), max_edge, min_views, max_error, max_tracks)
        path = cache_path(cache_dir, name, key)
        if path.is_file():
            try:
                out = RealTracks._load(path, key, root)
                if progress:
                    print(f"[real_tracks {name}] loaded {out.num_tracks} tracks from {path}", file=sys.stderr)
                return out
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
                warnings.warn(f"{path}: unreadable track cache ({type(e).__name__}: {e}); rebuilding",
                              stacklevel=2)
    out = _build(root, name, scene, int(max_edge), int(min_views), float(max_error), max_tracks, progress,
                 int(num_threads))
    if path is not None:
        out._save(path, key)
    return out


def _build(root, name, scene, max_edge, min_views, max_error, max_tracks, progress, num_threads) -> RealTracks:
    import pycolmap
    from tqdm import tqdm

    say = _Stages(name, progress)
    names = scene.names
    I = len(names)
    sizes = np.zeros((I, 2), np.int64)
    scale = np.zeros(I)
    K = np.zeros((I, 3, 3))
    poses = np.stack([v.cam_from_world.matrix() for v in scene.views]).astype(np.float64)
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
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
        pycolmap.logging.minloglevel = level
        shutil.rmtree(tmp, ignore_errors=True)
    return RealTracks(name, root, max_edge, names, sizes, scale, K, poses, track_start, obs_image, obs_xy,
                      obs_kp, points)


# ---- bags -------------------------------------------------------------------------------------------
class RealTrackBagDataset:
    """Refiner bags from `RealTracks`, in the item format of `dfsfm.data.megadepth.TrackBagDataset`.

    A bag is a reference image plus up to ``max_views - 1`` other images that share at least
    `min_shared` tracks with it (chosen at random among those); its tracks are the tracks seen by the
    reference and at least one query of the bag (at most `max_tracks`, a seeded random subset).
    View 0 is the reference; `coarse` is `gt` with the query views moved uniformly by up to
    `perturbation` px per axis. Bags are sampled once (seeded); each item's subset and perturbation
    are seeded by ``(seed, index)``. Views of a bag that miss a track hold 0 with ``valid = False``.
    """

    def __init__(self, tracks: list[RealTracks], bags_per_scene: int, seed: int = 0, max_views: int = 5,
                 max_tracks: int = 128, perturbation: float = 4.0, min_shared: int = 8):
        if max_views < 2:
            raise TrackDataError(f"max_views={max_views}: a bag needs at least 2 views")
        self.tracks = list(tracks)
        self.seed = int(seed)
        self.max_views, self.max_tracks = int(max_views), int(max_tracks)
        self.perturbation, self.min_shared = float(perturbation), int(min_shared)
        self._obs_track = [t.obs_track for t in self.tracks]
        rng = np.random.default_rng(self.seed)
        self.items: list[tuple[int, list[int]]] = []
        for s, t in enumerate(self.tracks):
            shared = self.shared_tracks(t)
            np.fill_diagonal(shared, 0)
            ok = shared >= self.min_shared
            refs = np.flatnonzero(ok.any(1))
            if len(refs) == 0:
                log.warning("%s: no image pair shares %d tracks; no bags", t.scene, self.min_shared)
                continue
            for _ in range(int(bags_per_scene)):
                ref = int(refs[rng.integers(len(refs))])
                cands = np.flatnonzero(ok[ref])
                k = min(self.max_views - 1, len(cands))
                queries = sorted(int(q) for q in rng.choice(cands, k, replace=False))
                self.items.append((s, [ref] + queries))

    @staticmethod
    def shared_tracks(t: RealTracks) -> np.ndarray:
        """(I, I) int64: number of tracks seen by both images."""
        A = np.zeros((t.num_images, t.num_tracks), np.float64)
        A[t.obs_image, t.obs_track] = 1
        return np.rint(A @ A.T).astype(np.int64)

    def __len__(self) -> int:
        return len(self.items)

    def sample(self, index: int, rng: np.random.Generator | None = None) -> BagSample:
        s, bag = self.items[index]
        t = self.tracks[s]
        rng = rng or np.random.default_rng([self.seed, index])
        obs_track = self._obs_track[s]
        V = len(bag)
        seen = np.zeros((t.num_tracks, V), bool)
        rows = []
        for v, i in enumerate(bag):
            sel = np.flatnonzero(t.obs_image == i)
            seen[obs_track[sel], v] = True
            rows.append(sel)
        ids = np.flatnonzero(seen[:, 0] & seen[:, 1:].any(1))
        if len(ids) > self.max_tracks:
            ids = np.sort(rng.choice(ids, self.max_tracks, replace=False))
        pos = np.full(t.num_tracks, -1, np.int64)
        pos[ids] = np.arange(len(ids))
        gt = np.zeros((len(ids), V, 2))
        valid = np.zeros((len(ids), V), bool)
        for v, sel in enumerate(rows):
            p = pos[obs_track[sel]]
            m = p >= 0
            gt[p[m], v] = t.obs_xy[sel[m]]
            valid[p[m], v] = True
        coarse = perturb(gt, valid, 0, self.perturbation, rng)
        images = [t.load_image(i) for i in bag]
        names = [f"{t.scene}/{t.names[i]}" for i in bag]
        return BagSample(stack_views(images), gt.astype(np.float32), coarse.astype(np.float32), valid, names)

    def __getitem__(self, index: int) -> dict:
        return self.sample(index).item()
