"""Ground-truth feature tracks of real calibrated scenes (`RealTracks`, their cache), and refiner
training bags made from them (`RealTrackBagDataset`).

`dfsfm.sfm.real_tracks.build_real_tracks(scene_dir)` builds them with COLMAP (SIFT triangulated with
the ground-truth poses held fixed; see there). The ground-truth location of an observation is the
projection of the track's 3D point into the view (`obs_xy`), not the SIFT keypoint
(`obs_keypoint`, kept for reference). All pixel coordinates and intrinsics are at the working
(resized) scale in dfsfm's convention (centre of the top-left pixel at (0, 0)).

`RealTrackBagDataset` cuts these tracks into bags with the item format of
`dfsfm.data.megadepth.TrackBagDataset`: a reference image first, then up to ``max_views - 1``
images sharing at least `min_shared` tracks with it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry import Camera, Pose
from .images import load_image, resize_longest
from .megadepth import BagSample, TrackDataError, perturb, stack_views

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
    def save_cache(self, path: Path, key: str) -> None:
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
    def load_cache(cls, path: Path, key: str, root: Path) -> "RealTracks":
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


def cache_key(scene: str, signature: str, max_edge: int, min_views: int, max_error: float,
               max_tracks: int | None) -> str:
    return json.dumps({"version": FORMAT_VERSION, "scene": scene, "content": signature,
                       "max_edge": int(max_edge), "min_views": int(min_views),
                       "max_error": float(max_error), "max_tracks": None if max_tracks is None else int(max_tracks)},
                      sort_keys=True)


def cache_path(cache_dir: str | Path, scene: str, key: str) -> Path:
    return Path(cache_dir) / f"{scene}-{hashlib.sha1(key.encode()).hexdigest()[:16]}.npz"


# ---- COLMAP steps (module-level so tests can replace them) -----------------------------------------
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
