"""MegaDepth-style track bags for training the multi-view refiner (supplementary C.1).

One code path serves real MegaDepth (the LoFTR / D2-Net preprocessed ``scene_info`` ``.npz`` with
``.h5`` depth maps) and the synthetic generator's ``megadepth/`` output, which uses the same format.

Conventions:
- ``scene_info`` intrinsics are COLMAP's (pixel centre of the top-left pixel at (0.5, 0.5)), as in
  MegaDepth; `read_scene_info` converts them to dfsfm's (0, 0). Poses are 4x4 ``cam_from_world``.
- A bag is a list of image indices into the scene info; its co-visibility ratio is
  ``v = |P_0 ∩ ... ∩ P_k| / min |P_i|`` over the 3D point sets ``P_i`` seen by each image (D2-Net's
  ``points3D_id_to_2D``); without point sets the ratio is estimated by warping depth maps (the
  fraction of grid points of the smallest view that every other view of the bag sees).
- Ground-truth tracks: grid points of a reference image projected into each query image by depth,
  kept where the projection depth error ``e_d < 0.005`` and the cycle projection error
  ``e_c < 1 px`` (supplementary formulas). Coarse inputs perturb the query locations uniformly by up
  to ``perturbation`` px per axis. All locations are in pixels of the resized images.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..geometry import Camera, Pose
from .files import UnsafeFileError, load_npz_plain
from .images import load_image
from .synthetic import bilinear, depth_at, read_depth_h5

# Low-quality MegaDepth scenes (DISK, Dusmanu et al.) and scenes overlapping the IMC test set,
# excluded from training as in the paper (supplementary C.1).
EXCLUDED_SCENES = ("0000", "0002", "0011", "0020", "0033", "0050", "0103", "0105", "0143", "0176",
                   "0177", "0265", "0366", "0474", "0860", "4541",
                   "0024", "0021", "0025", "1589", "0019", "0008", "0032", "0063")


class TrackDataError(ValueError):
    """Missing or malformed training data; the message names the file."""


@dataclass
class SceneInfo:
    name: str
    root: Path  # image_paths and depth_paths are relative to it
    image_paths: list[str | None]
    depth_paths: list[str | None]
    K: list[np.ndarray | None]  # (3, 3), dfsfm pixel convention
    poses: list[np.ndarray | None]  # (4, 4) cam_from_world
    pair_overlap: dict[tuple[int, int], float] = field(default_factory=dict)
    point_sets: list[frozenset] | None = None

    @property
    def valid_indices(self) -> list[int]:
        return [i for i, p in enumerate(self.image_paths)
                if p is not None and self.depth_paths[i] is not None and self.K[i] is not None]


def read_scene_info(npz_path: str | Path, root: str | Path, pixel_offset: float = 0.5) -> SceneInfo:
    """Read a LoFTR / D2-Net ``scene_info`` npz; `root` is the folder the paths are relative to."""
    npz_path, root = Path(npz_path), Path(root)
    if not npz_path.is_file():
        raise TrackDataError(f"{npz_path}: no such scene_info file")
    try:
        d = load_npz_plain(npz_path)
        image_paths = [None if p is None else str(p) for p in d["image_paths"]]
        depth_paths = [None if p is None else str(p) for p in d["depth_paths"]]
        K = [None if k is None else np.asarray(k, np.float64) for k in d["intrinsics"]]
        poses = [None if T is None else np.asarray(T, np.float64) for T in d["poses"]]
        pairs = d["pair_infos"]
        point_sets = None
        if "points3D_id_to_2D" in d:
            point_sets = [frozenset(x.keys()) if isinstance(x, dict) else frozenset() for x in d["points3D_id_to_2D"]]
    except UnsafeFileError as e:
        raise TrackDataError(str(e)) from e
    except (KeyError, ValueError, OSError) as e:
        raise TrackDataError(f"{npz_path}: not a LoFTR-format scene_info ({e})") from e
    for k in K:
        if k is not None:
            k[0, 2] -= pixel_offset
            k[1, 2] -= pixel_offset
    overlap = {}
    for row in pairs:
        i, j = (int(v) for v in row[0])
        overlap[(min(i, j), max(i, j))] = float(row[1])
    return SceneInfo(npz_path.stem, root, image_paths, depth_paths, K, poses, overlap, point_sets)


# ---- bags ---------------------------------------------------------------------------------------
def covisibility(point_sets: list[frozenset], bag: list[int]) -> float:
    sets = [point_sets[i] for i in bag]
    smallest = min(len(s) for s in sets)
    if smallest == 0:
        return 0.0
    return len(frozenset.intersection(*sets)) / smallest


def sample_bags(info: SceneInfo, num_bags: int, rng: np.random.Generator, max_views: int = 6,
                min_views: int = 2, v_range: tuple[float, float] = (0.02, 0.6),
                tries: int = 50) -> list[list[int]]:
    """Bags of 2..max_views images whose co-visibility ratio lies strictly inside `v_range`.

    Grown greedily from a random pair with pairwise overlap in range: candidates are images that
    overlap every member; one is added while the bag's ratio stays in range.
    """
    valid = set(info.valid_indices)
    pairs = [p for p, o in info.pair_overlap.items() if p[0] in valid and p[1] in valid and o > v_range[0]]
    if not pairs:
        return []
    neighbours: dict[int, set[int]] = {}
    for i, j in pairs:
        neighbours.setdefault(i, set()).add(j)
        neighbours.setdefault(j, set()).add(i)

    def ratio(bag):
        if info.point_sets is not None:
            return covisibility(info.point_sets, bag)
        return min(info.pair_overlap.get((min(a, b), max(a, b)), 0.0) for a in bag for b in bag if a < b)

    bags, seen = [], set()
    for _ in range(num_bags * tries):
        if len(bags) >= num_bags:
            break
        i, j = pairs[rng.integers(len(pairs))]
        bag = [i, j]
        if not v_range[0] < ratio(bag) < v_range[1]:
            continue
        target = int(rng.integers(min_views, max_views + 1))
        while len(bag) < target:
            cands = sorted(set.intersection(*(neighbours[b] for b in bag)) - set(bag))
            rng.shuffle(cands)
            for c in cands:
                if v_range[0] < ratio(bag + [c]) < v_range[1]:
                    bag.append(c)
                    break
            else:
                break
        key = tuple(sorted(bag))
        if len(bag) >= min_views and key not in seen:
            seen.add(key)
            bags.append(bag)
    return bags


def depth_overlap(cam_a: Camera, pose_a: Pose, depth_a, cam_b: Camera, pose_b: Pose, depth_b,
                  step: int = 16, rel_tol: float = 0.005) -> float:
    """Fraction of a grid of valid pixels of A whose depth-warped point B sees (depth test)."""
    ys, xs = np.mgrid[step // 2:depth_a.shape[0]:step, step // 2:depth_a.shape[1]:step]
    z = depth_a[ys, xs].ravel().astype(np.float64)
    pix = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)[z > 0]
    if len(pix) == 0:
        return 0.0
    world = pose_a.inv().transform(cam_a.unproject(pix, z[z > 0]))
    pb = pose_b.transform(world)
    uv, front = cam_b.project(pb)
    inside = front & cam_b.in_image(uv, margin=1.0)
    zb = np.zeros(len(uv))
    zb[inside] = bilinear(depth_b, uv[inside])
    ok = inside & (zb > 0) & (np.abs(zb - pb[:, 2]) < rel_tol * np.maximum(zb, 1e-9))
    return float(ok.mean())


def estimate_overlaps_by_depth(info: SceneInfo, pairs: list[tuple[int, int]] | None = None,
                               max_edge: int = 320, step: int = 8) -> dict[tuple[int, int], float]:
    """Pairwise co-visibility from depth maps, for scenes without per-image 3D point sets: the
    smaller of the two directions of `depth_overlap`, on depth maps downsized to `max_edge`.
    `pairs` defaults to the scene info's listed pairs, else all pairs of valid images; pairs with a
    depth file missing on disk are left out."""
    valid = [i for i in info.valid_indices if (info.root / info.depth_paths[i]).is_file()]
    if pairs is None:
        pairs = sorted(info.pair_overlap) or [(a, b) for k, a in enumerate(valid) for b in valid[k + 1:]]
    valid = set(valid)
    views = {}

    def view(i):
        if i not in views:
            depth = read_depth_h5(info.root / info.depth_paths[i]).astype(np.float32)
            h, w = depth.shape
            s = min(1.0, max_edge / max(h, w))
            cam = Camera.from_K(info.K[i], w, h)
            if s < 1.0:
                nw, nh = int(round(w * s)), int(round(h * s))
                depth = cv2.resize(depth, (nw, nh), interpolation=cv2.INTER_NEAREST)
                cam = cam.scale(nw / w, nh / h)
            views[i] = (cam, Pose.from_matrix(info.poses[i]), depth)
        return views[i]

    out = {}
    for a, b in pairs:
        if a not in valid or b not in valid:
            continue
        va, vb = view(a), view(b)
        out[(a, b)] = min(depth_overlap(*va, *vb, step=step), depth_overlap(*vb, *va, step=step))
    return out


# ---- ground-truth tracks -------------------------------------------------------------------------
def resize_view(image: np.ndarray, depth: np.ndarray, K: np.ndarray, max_edge: int):
    """Resize an image (and its depth, nearest) to longest edge `max_edge` (never up); returns the new
    image, depth and camera."""
    h, w = image.shape[:2]
    s = min(1.0, max_edge / max(h, w))
    cam = Camera.from_K(K, w, h)
    if s < 1.0:
        nw, nh = int(round(w * s)), int(round(h * s))
        image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
        depth = cv2.resize(depth, (nw, nh), interpolation=cv2.INTER_NEAREST)
        cam = cam.scale(nw / w, nh / h)
    return image, depth, cam


def ground_truth_tracks(cams: list[Camera], poses: list[Pose], depths: list[np.ndarray], ref: int,
                        step: int = 8, max_depth_error: float = 0.005, max_cycle_error: float = 1.0,
                        margin: float = 8.0):
    """Tracks seeded on a `step`-pixel grid of view `ref` (margin px from the border).

    Returns `locations (T, V, 2)` (view order as given), `valid (T, V)` bool (the reference always
    valid; a query where e_d < max_depth_error and e_c < max_cycle_error and inside the image by
    `margin`), keeping tracks with at least one valid query.
    """
    cr, pr, dr = cams[ref], poses[ref], depths[ref]
    ys, xs = np.mgrid[margin:dr.shape[0] - margin:step, margin:dr.shape[1] - margin:step]
    xr = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)
    zr = depth_at(dr, xr)
    xr, zr = xr[zr > 0], zr[zr > 0]
    world = pr.inv().transform(cr.unproject(xr, zr))
    V = len(cams)
    loc = np.zeros((len(xr), V, 2))
    valid = np.zeros((len(xr), V), bool)
    loc[:, ref], valid[:, ref] = xr, True
    for q in range(V):
        if q == ref:
            continue
        pq = poses[q].transform(world)
        x_proj, front = cams[q].project(pq)
        d_proj = pq[:, 2]
        dq = depth_at(depths[q], x_proj)
        ok = front & (dq > 0) & cams[q].in_image(x_proj, margin=margin)
        e_d = np.full(len(xr), np.inf)
        e_d[ok] = np.abs(dq[ok] - d_proj[ok]) / dq[ok]
        back = poses[q].inv().transform(cams[q].unproject(x_proj, np.where(dq > 0, dq, 1.0)))
        x_cyc, _ = cr.project(pr.transform(back))
        e_c = np.linalg.norm(x_cyc - xr, axis=1)
        good = ok & (e_d < max_depth_error) & (e_c < max_cycle_error)
        loc[:, q], valid[:, q] = x_proj, good
    keep = valid.sum(1) >= 2
    return loc[keep], valid[keep]


def perturb(locations: np.ndarray, valid: np.ndarray, ref_index: int, max_px: float,
            rng: np.random.Generator) -> np.ndarray:
    """Coarse inputs: query locations moved uniformly by up to `max_px` per axis (the reference stays)."""
    noise = rng.uniform(-max_px, max_px, size=locations.shape)
    noise[:, ref_index] = 0
    return locations + noise * valid[..., None]


# ---- dataset --------------------------------------------------------------------------------------
@dataclass
class BagSample:
    images: np.ndarray  # (V, H, W, 3) uint8, padded to a common size (zeros)
    gt: np.ndarray  # (T, V, 2) float32, reference first
    coarse: np.ndarray  # (T, V, 2) float32
    valid: np.ndarray  # (T, V) bool
    names: list[str]

    def item(self) -> dict:
        """The dataset item: images (V, 3, H, W) float [0, 1], gt / coarse (T, V, 2), valid (T, V)."""
        import torch

        return {"images": torch.from_numpy(self.images).permute(0, 3, 1, 2).float() / 255,
                "gt": torch.from_numpy(self.gt), "coarse": torch.from_numpy(self.coarse),
                "valid": torch.from_numpy(self.valid)}


def stack_views(images: list[np.ndarray]) -> np.ndarray:
    """Images of different sizes as one (V, H, W, 3) uint8 array, zero-padded at the bottom right."""
    H = max(im.shape[0] for im in images)
    W = max(im.shape[1] for im in images)
    stack = np.zeros((len(images), H, W, 3), np.uint8)
    for k, im in enumerate(images):
        stack[k, :im.shape[0], :im.shape[1]] = im
    return stack


def collate_bags(items: list[dict]) -> dict:
    """Several bags (`BagSample.item()`) in one batch: their images stacked (zero-padded to a common
    size) into `images (N, 3, H, W)`, their tracks concatenated into `index (T, V)` (rows into
    `images`), `gt`, `coarse` `(T, V, 2)` and `valid (T, V)`, with V padded to the largest bag."""
    import torch
    import torch.nn.functional as F

    H = max(it["images"].shape[-2] for it in items)
    W = max(it["images"].shape[-1] for it in items)
    V = max(it["images"].shape[0] for it in items)
    images, index, gt, coarse, valid = [], [], [], [], []
    offset = 0
    for it in items:
        n, _, h, w = it["images"].shape
        images.append(F.pad(it["images"], (0, W - w, 0, H - h)))
        T = it["gt"].shape[0]
        idx = torch.zeros(T, V, dtype=torch.long)
        idx[:, :n] = torch.arange(n) + offset
        pad = V - n
        index.append(idx)
        gt.append(F.pad(it["gt"], (0, 0, 0, pad)))
        coarse.append(F.pad(it["coarse"], (0, 0, 0, pad)))
        valid.append(F.pad(it["valid"], (0, pad)))
        offset += n
    return {"images": torch.cat(images), "index": torch.cat(index), "gt": torch.cat(gt),
            "coarse": torch.cat(coarse), "valid": torch.cat(valid)}


class TrackBagDataset:
    """Track bags of one or more scenes, sampled once (seeded); each item is a `BagSample` as a dict
    of torch tensors: images (V, 3, H, W) float [0, 1], gt/coarse (T, V, 2), valid (T, V).

    `covisibility`: `points` (the scenes' 3D point sets), `depth` (pairwise overlaps estimated by
    warping depth maps; a bag's ratio is then its smallest pairwise overlap), or `auto` (points when
    the scene has them, else depth)."""

    def __init__(self, scenes: list[SceneInfo], bags_per_scene: int, seed: int = 0, max_views: int = 6,
                 v_range=(0.02, 0.6), max_edge: int = 840, grid_step: int = 8, max_tracks: int = 256,
                 perturbation: float = 7.0, max_depth_error: float = 0.005, max_cycle_error: float = 1.0,
                 covisibility: str = "auto"):
        if covisibility not in ("auto", "points", "depth"):
            raise TrackDataError(f"covisibility={covisibility!r} is not one of auto, points, depth")
        for info in scenes:
            if covisibility == "points" and info.point_sets is None:
                raise TrackDataError(f"{info.name}: covisibility=points but the scene has no 3D point sets")
            if covisibility == "depth" or (covisibility == "auto" and info.point_sets is None):
                info.point_sets = None  # bags ranked by the depth-warped pairwise overlap
                info.pair_overlap = estimate_overlaps_by_depth(info)
        self.scenes = scenes
        self.seed = seed
        self.opts = dict(max_edge=max_edge, grid_step=grid_step, max_tracks=max_tracks,
                         perturbation=perturbation, max_depth_error=max_depth_error,
                         max_cycle_error=max_cycle_error)
        rng = np.random.default_rng(seed)
        self.items: list[tuple[int, list[int]]] = []
        for s, info in enumerate(scenes):
            for bag in sample_bags(info, bags_per_scene, rng, max_views=max_views, v_range=v_range):
                self.items.append((s, bag))

    def __len__(self) -> int:
        return len(self.items)

    def _load(self, info: SceneInfo, i: int):
        img_path = info.root / info.image_paths[i]
        dep_path = info.root / info.depth_paths[i]
        if not img_path.is_file():
            raise TrackDataError(f"{img_path}: image listed in {info.name} scene_info is missing")
        if not dep_path.is_file():
            raise TrackDataError(f"{dep_path}: depth map listed in {info.name} scene_info is missing")
        image = load_image(img_path)
        depth = read_depth_h5(dep_path).astype(np.float32)
        if depth.shape != image.shape[:2]:  # MegaDepth depth maps may be stored at another size
            depth = cv2.resize(depth, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_NEAREST)
        return image, depth

    def sample(self, index: int, rng: np.random.Generator | None = None) -> BagSample:
        s, bag = self.items[index]
        info = self.scenes[s]
        rng = rng or np.random.default_rng([self.seed, index])
        o = self.opts
        views = [resize_view(*self._load(info, i), info.K[i], o["max_edge"]) for i in bag]
        order = list(range(len(bag)))
        ref = int(rng.integers(len(bag)))
        order = [ref] + [k for k in order if k != ref]  # reference first
        images = [views[k][0] for k in order]
        cams = [views[k][2] for k in order]
        depths = [views[k][1] for k in order]
        poses = [Pose.from_matrix(info.poses[bag[k]]) for k in order]
        loc, valid = ground_truth_tracks(cams, poses, depths, 0, o["grid_step"], o["max_depth_error"],
                                         o["max_cycle_error"])
        if len(loc) > o["max_tracks"]:
            pick = np.sort(rng.choice(len(loc), o["max_tracks"], replace=False))
            loc, valid = loc[pick], valid[pick]
        coarse = perturb(loc, valid, 0, o["perturbation"], rng)
        names = [info.image_paths[bag[k]] for k in order]
        return BagSample(stack_views(images), loc.astype(np.float32), coarse.astype(np.float32), valid, names)

    def __getitem__(self, index: int) -> dict:
        return self.sample(index).item()


def read_megadepth_v1(scene_dir: str | Path, sfm_dir: str | Path, model: str = "sparse/manhattan/0") -> SceneInfo:
    """A raw MegaDepth_v1 scene: ``<scene_dir>/dense0/imgs/*.jpg`` and ``dense0/depths/<stem>.h5``,
    with the COLMAP model ``<sfm_dir>/<model>/`` (MegaDepth_v1_SfM) giving poses, intrinsics and the
    3D points each image sees. Pair overlaps are the co-visibility ratio of each pair.
    """
    from .colmap_model import read_model

    scene_dir, sfm_dir = Path(scene_dir), Path(sfm_dir)
    imgs, depths = scene_dir / "dense0" / "imgs", scene_dir / "dense0" / "depths"
    for folder in (imgs, depths):
        if not folder.is_dir():
            raise TrackDataError(f"{folder}: missing (expected the MegaDepth_v1 dense0 layout)")
    try:
        rec = read_model(sfm_dir / model)
    except FileNotFoundError as e:
        raise TrackDataError(str(e)) from e
    items = sorted(rec.images.items())
    names = [im.name for _, im in items]
    image_paths, depth_paths, K, poses, sets = [], [], [], [], []
    for (iid, im) in items:
        img = imgs / im.name
        dep = depths / f"{Path(im.name).stem}.h5"
        ok = img.is_file() and dep.is_file() and im.cam_from_world is not None
        image_paths.append(str(img.relative_to(scene_dir)) if ok else None)
        depth_paths.append(str(dep.relative_to(scene_dir)) if ok else None)
        K.append(np.asarray(rec.cameras[im.camera_id].K(), np.float64) if ok else None)
        poses.append(im.cam_from_world.matrix() if ok else None)
        sets.append(frozenset(int(p) for p in im.point3D_ids if p >= 0))
    overlap = {}
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            v = covisibility(sets, [a, b])
            if v > 0:
                overlap[(a, b)] = v
    return SceneInfo(scene_dir.name, scene_dir, image_paths, depth_paths, K, poses, overlap, sets)
