"""Iterative refinement (paper Sec. 3.2.2): multi-view track refinement, then alternating bundle
adjustment (BA) and track topology adjustment (TA).

Each iteration:
1. Tracks from the current model (3D point -> observations). The reference view of a track is
   chosen by the scale s = depth / focal of its observations (`refine.reference`: the view of median
   scale by default). Tracks with more than `refine.max_views` views are split into segments that
   share the reference view; every observation is refined exactly once (the reference candidate is
   chosen on the search cost summed over all segments of its track, `MultiViewRefiner.search_cost`).
2. The refiner re-localises every observation (batched, memory-bounded chunks, CPU or GPU); the
   refined locations become the model's keypoints.
3. `refine.ba_ta_rounds` alternations of BA (Cauchy loss, gauge fixed on the farthest views) and TA
   (complete tracks with observations that failed before, merge tracks, filter observations with a
   reprojection error above `refine.max_error`), then a final BA.
4. The refined points projected with the new poses are the refiner's input in the next iteration.
"""

from __future__ import annotations

import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ..models.refiner import FeatureMap, gather_patches
from .options import require
from .stages import PeakMemory

log = logging.getLogger("dfsfm")

REFERENCE_STRATEGIES = ("median", "smallest", "largest", "random")
REFINERS = ("learned", "ncc", "none")


def refiner_kind(value) -> str:
    """`refine.refiner` as one of REFINERS (true / false are accepted for learned / none)."""
    if value is True:
        return "learned"
    if value is False or value is None:
        return "none"
    if str(value) not in REFINERS:
        raise ValueError(f"refine.refiner={value!r} is not one of {', '.join(REFINERS)} (or true / false)")
    return str(value)


@dataclass
class Segments:
    """Track segments for the refiner: row s holds observation indices, the reference first."""

    obs: np.ndarray  # (S, V) int64 indices into the observations, -1 = padding
    track: np.ndarray  # (S,) int64 track of each segment
    num_tracks: int

    @property
    def valid(self) -> np.ndarray:
        return self.obs >= 0


def track_starts(point_id: np.ndarray) -> np.ndarray:
    """Start index of each track in observations sorted by point id, plus the end."""
    if len(point_id) == 0:
        return np.zeros(1, np.int64)
    change = np.flatnonzero(np.diff(point_id)) + 1
    return np.concatenate([[0], change, [len(point_id)]]).astype(np.int64)


def select_references(scale: np.ndarray, starts: np.ndarray, strategy: str = "median",
                      rng: np.random.Generator | None = None) -> np.ndarray:
    """Observation index of the reference view of each track. `scale (N,)` is depth / focal; the
    median of an even-length track is its lower median."""
    if strategy not in REFERENCE_STRATEGIES:
        raise ValueError(f"refine.reference={strategy!r} is not one of {', '.join(REFERENCE_STRATEGIES)}")
    rng = rng or np.random.default_rng(0)
    refs = np.empty(len(starts) - 1, np.int64)
    for t in range(len(starts) - 1):
        a, b = int(starts[t]), int(starts[t + 1])
        s = scale[a:b]
        if strategy == "random":
            k = int(rng.integers(b - a))
        elif strategy == "smallest":
            k = int(np.argmin(s))
        elif strategy == "largest":
            k = int(np.argmax(s))
        else:
            k = int(np.argsort(s, kind="stable")[(b - a - 1) // 2])
        refs[t] = a + k
    return refs


def build_segments(starts: np.ndarray, refs: np.ndarray, max_views: int) -> Segments:
    """Split every track into segments of at most `max_views` views that all start with the track's
    reference; the queries are spread over as few segments as possible and each appears once."""
    if max_views < 2:
        raise ValueError(f"refine.max_views={max_views} must be >= 2 (a reference and a query)")
    rows, owner = [], []
    for t in range(len(starts) - 1):
        a, b = int(starts[t]), int(starts[t + 1])
        queries = [i for i in range(a, b) if i != refs[t]]
        for k in range(0, len(queries), max_views - 1):
            rows.append([int(refs[t])] + queries[k:k + max_views - 1])
            owner.append(t)
    V = max((len(r) for r in rows), default=1)
    obs = np.full((len(rows), V), -1, np.int64)
    for s, r in enumerate(rows):
        obs[s, :len(r)] = r
    return Segments(obs, np.asarray(owner, np.int64), len(starts) - 1)


def _chunks(segments: Segments, budget: int, image_id: np.ndarray | None = None, max_images: int | None = None):
    """Segment index ranges holding at most ~`budget` observation slots, never splitting a track;
    with `max_images` (and the observations' `image_id`) also the views of at most that many images
    (a track with more is a chunk of its own), so that a chunk's feature maps fit in memory."""
    sizes = segments.valid.sum(1)
    n = len(sizes)
    firsts = np.r_[0, np.flatnonzero(np.diff(segments.track)) + 1] if n else np.zeros(0, int)
    start, used, images = 0, 0, set()
    for a, b in zip(firsts, np.r_[firsts[1:], n]):
        size = int(sizes[a:b].sum())
        mine = set(image_id[segments.obs[a:b][segments.valid[a:b]]].tolist()) if max_images is not None else set()
        if used and (used + size > budget or (max_images is not None and len(images | mine) > max_images)):
            yield start, int(a)
            start, used, images = int(a), 0, set()
        used += size
        images |= mine
    if start < n:
        yield start, n


PRECISIONS = ("auto", "float32", "mixed", "bfloat16")  # of the refiner's image features (refine.precision)


def native_bfloat16(device) -> bool:
    """Whether `device` computes bfloat16 convolutions natively: a CUDA GPU that supports it, a CPU
    with AMX or AVX-512 BF16 (elsewhere bfloat16 is emulated and slower than float32)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    checks = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    return any(bool(check()) for check in checks if check is not None)


def _check_precision(precision: str) -> None:
    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r} is not one of {', '.join(PRECISIONS)}")


def resolve_precision(precision: str, device) -> str:
    """`refine.precision` for `device`: `auto` is `mixed` where bfloat16 is native, else `float32`."""
    _check_precision(precision)
    if precision != "auto":
        return precision
    return "mixed" if torch.device(device).type == "cpu" and native_bfloat16(device) else "float32"


@contextmanager
def feature_precision(net, precision: str, device_type: str):
    """Compute `net`'s image features at `precision` (resolved): `mixed` runs the backbone's head
    convolution (`HeadConv2d`, DISK's full-resolution last layer) in bfloat16, `bfloat16` the whole
    backbone under autocast; backbones without a head run `mixed` in float32."""
    head = getattr(getattr(net, "backbone", None), "head", None) if precision == "mixed" else None
    if head is not None:
        head.bfloat16 = True
    try:
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=precision == "bfloat16"):
            yield
    finally:
        if head is not None:
            head.bfloat16 = False


class FeatureMemo:
    """The refiner's token feature maps of images (`token_features`, as `FeatureMap`s: channels last,
    float16), kept for later chunks and iterations up to `max_bytes`, least recently used first out.
    Images do not change during refinement; float16 is also what cached training features are stored
    as (`dfsfm.data.feature_cache`). A memo belongs to one refiner (its token map is applied).
    With `store` (a folder, `refine.feature_store`) every map computed is also written there
    (`dfsfm.sfm.feature_store`) and a map pushed out of memory, or computed by an earlier run on the
    same images, is read back from it memory-mapped: each image's features are computed once,
    whatever `max_bytes`. On a CPU a map computed with a store is used through its file too: its
    pages are the page cache's, not the heap's. `computed` / `from_store` count per image name.
    `precision` (`feature_precision`; `auto` resolved per device): `mixed` computes DISK's last
    layer in bfloat16 (features about 2x faster on a CPU with AMX, within ~0.35 % of float32),
    `bfloat16` the whole U-Net under autocast (faster again, measurably less accurate)."""

    def __init__(self, max_bytes: int = 4 << 30, precision: str = "auto", store=None):
        from collections import Counter, OrderedDict
        from pathlib import Path

        _check_precision(precision)
        self.max_bytes, self.items, self.bytes = int(max_bytes), OrderedDict(), 0
        self.precision = precision  # resolved per device in `features`
        self.dropped = 0  # feature maps not kept or pushed out: read back from the store, else computed again
        self.store_root = None if store is None else Path(store).expanduser()
        self._stores: dict = {}  # (refiner, max_edge, precision, device type) -> FeatureStore
        self._digests: dict[str, tuple[str, tuple[int, int]]] = {}  # name -> (pixels digest, (h, w))
        self.computed: Counter = Counter()
        self.from_store: Counter = Counter()
        self.worker_folders: list[str] = []  # the stores an engine's workers wrote to (`add_worker_counts`)

    def get(self, name: str) -> tuple[FeatureMap, float] | None:
        if name not in self.items:
            return None
        self.items.move_to_end(name)
        return self.items[name]

    def keep(self, name: str, fmap: FeatureMap, s: float) -> FeatureMap:
        """Keep `fmap` (of scale `s`) when it fits, pushing out the least recently used maps."""
        if fmap.nbytes <= self.max_bytes:
            self.items[name] = (fmap, s)
            self.bytes += fmap.nbytes
            while self.bytes > self.max_bytes:
                _, (old, _) = self.items.popitem(last=False)
                self.bytes -= old.nbytes
                self.dropped += 1
        else:
            self.dropped += 1
        return fmap

    def put(self, name: str, feats: torch.Tensor, s: float) -> FeatureMap:
        """Keep `feats (1, C, H, W)` as a float16 `FeatureMap` (bfloat16 ones as they are: exact,
        and no conversion pass) when it fits, and return it."""
        return self.keep(name, _as_map(feats), s)

    def _store(self, net, max_edge: int, precision: str, device):
        if self.store_root is None:
            return None
        from .feature_store import FeatureStore

        key = (id(net), int(max_edge), precision, torch.device(device).type)
        if key not in self._stores:
            self._stores[key] = FeatureStore(self.store_root, net, max_edge, precision, key[3])
        return self._stores[key]

    def features(self, net, load_image, name: str, max_edge: int, device,
                 timings: dict | None = None) -> tuple[FeatureMap, float]:
        """`(feature map, scale)` of image `name`: kept ones, else read from the store, else computed
        at most `max_edge` pixels (and stored); kept when there is room. The seconds spent computing
        add to `timings["features"]`, those spent reading the store to `timings["feature_store"]`."""
        hit = self.get(name)
        if hit is not None:
            return hit
        t0 = time.perf_counter()
        precision = resolve_precision(self.precision, device)
        store, image = self._store(net, max_edge, precision, device), None
        if store is not None:
            if name not in self._digests:
                from .feature_store import image_digest

                image = load_image(name)
                self._digests[name] = (image_digest(image), image.shape[:2])
            digest, (h, w) = self._digests[name]
            (H, W), s = feature_size(h, w, max_edge)
            fmap = store.load(digest, H, W, device)
            if fmap is not None:
                self.from_store[name] += 1
                if timings is not None:
                    timings["feature_store"] = timings.get("feature_store", 0.0) + time.perf_counter() - t0
                return self.keep(name, fmap, s), s
        x, s = _to_tensor(load_image(name) if image is None else image, max_edge, device)
        with feature_precision(net, precision, x.device.type):
            computed = net.token_features(x)
        self.computed[name] += 1
        if store is None:
            fmap = self.put(name, computed, s)  # any float dtype: FeatureMap converts once
        else:
            fmap = _as_map(computed)
            del computed
            digest = self._digests[name][0]
            store.save(digest, fmap)
            # on a CPU the map is its file from here on, memory-mapped: its pages are the page cache's,
            # let go with the map, not this process's heap. A chunk holds the maps of all its images at
            # once (a track's views may span most of a large collection), so computed maps held on the
            # heap would add up beyond feature_memory_mb (10 GB at 200 views). On other devices a map
            # read back is copied there anyway: the computed one stays
            mapped = store.load(digest, fmap.height, fmap.width, device) if torch.device(device).type == "cpu" else None
            fmap = self.keep(name, fmap if mapped is None else mapped, s)
        if timings is not None:
            timings["features"] = timings.get("features", 0.0) + time.perf_counter() - t0
        return fmap, s

    def add_worker_counts(self, counts: dict) -> None:
        """Count what an engine's worker did (`ChunkRefiner.counts`): its computations and reads per
        image, the maps it dropped and the stores it wrote to."""
        self.computed.update(counts["computed"])
        self.from_store.update(counts["from_store"])
        self.dropped += int(counts["dropped"])
        self.worker_folders += [f for f in counts["stores"] if f not in self.worker_folders]

    def report(self) -> dict:
        """What `summary.json` records: images, computations (each image's at most once with a
        store), maps read from the store, the store's folders and size (this process's and an
        engine's workers' together)."""
        from .feature_store import folder_bytes

        folders = list(dict.fromkeys([str(st.folder) for st in self._stores.values()] + self.worker_folders))
        return {"images": len(set(self.computed) | set(self.from_store)),
                "computed": int(sum(self.computed.values())),
                "max_computed_per_image": int(max(self.computed.values(), default=0)),
                "read_from_store": int(sum(self.from_store.values())),
                "pushed_out_of_memory": int(self.dropped),
                "store": folders or None,
                "store_mb": round(sum(folder_bytes(f) for f in folders) / 2 ** 20, 1) if folders else 0.0}


def _as_map(feats: torch.Tensor) -> FeatureMap:
    """`feats (1, C, H, W)` as a float16 `FeatureMap` (bfloat16 ones as they are)."""
    return FeatureMap(feats, torch.bfloat16 if feats.dtype == torch.bfloat16 else torch.float16)


def feature_size(h: int, w: int, max_edge: int) -> tuple[tuple[int, int], float]:
    """The refiner's feature map size `(H, W)` of an `h x w` image at most `max_edge` pixels (0: full
    size), and its scale to the image."""
    s = min(1.0, float(max_edge) / max(h, w)) if max_edge else 1.0
    return ((round(h * s), round(w * s)) if s < 1.0 else (h, w)), s


def _to_tensor(image: np.ndarray, max_edge: int, device) -> tuple[torch.Tensor, float]:
    h, w = image.shape[:2]
    (H, W), s = feature_size(h, w, max_edge)
    x = torch.from_numpy(np.array(image)).to(device).permute(2, 0, 1)[None].float() / 255
    if s < 1.0:
        x = F.interpolate(x, size=(H, W), mode="area")
    return x, s


def by_reference_image(segments: Segments, image_id: np.ndarray) -> Segments:
    """`segments` with whole tracks reordered by the image of their reference view, then of their
    first query: consecutive chunks then touch few, neighbouring images, and an image's feature map
    is read for a few chunks in a row instead of for every chunk (the result is the same: each track
    is refined on its own)."""
    if len(segments.obs) == 0:
        return segments
    first = np.r_[0, np.flatnonzero(np.diff(segments.track)) + 1]  # a track's segments are consecutive
    counts = np.diff(np.r_[first, len(segments.obs)])
    query = segments.obs[first, 1]
    order = np.lexsort((np.where(query >= 0, image_id[np.maximum(query, 0)], -1), image_id[segments.obs[first, 0]]))
    n = counts[order]
    ends = np.cumsum(n)
    rows = np.repeat(first[order], n) + np.arange(int(ends[-1])) - np.repeat(ends - n, n)
    return Segments(segments.obs[rows], np.repeat(np.arange(len(order)), n), segments.num_tracks)


@torch.inference_mode()
def refine_observations(net, load_image, image_names: dict[int, str], image_id: np.ndarray,
                        locations: np.ndarray, segments: Segments, device="cpu", max_edge: int = 1024,
                        chunk_observations: int = 16384, batch_tracks: int = 512,
                        progress: bool = True, turns: dict[str, int] | None = None,
                        feature_memo: FeatureMemo | None = None,
                        timings: dict | None = None, remote: "RemoteRefiner | None" = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Refined locations `(N, 2)` and variances `(N,)` (px^2; 0 for references) of the observations
    `(image_id (N,), locations (N, 2))` in original-image pixels. Features are computed at most at
    `max_edge` pixels; images are processed per chunk of at most `chunk_observations` observations.
    `turns` (name -> quarter turns, `dfsfm.sfm.orientation`) turns those images upright first: the
    refiner, like the matchers, compares upright patches. `feature_memo` (a `FeatureMemo`, filled
    here; a new one of 4 GB when None) keeps the images' feature maps for later chunks and for later
    calls with the same network (refinement iterations, benchmark rows). With `remote` (a
    `RemoteRefiner`) the chunks run on an engine's workers (`dfsfm.sfm.engine`), the same chunks
    with the same result; `feature_memo` then counts the workers' feature computations."""
    feature_memo = FeatureMemo() if feature_memo is None else feature_memo
    turn_of = {n: turns[n] % 4 for n in image_names.values() if turns and turns.get(n, 0) % 4}
    if turn_of:
        from .orientation import rotate_image, rotate_points, unrotate_points

        plain_load, locations = load_image, np.asarray(locations, np.float64).copy()

        def load_image(name):
            return rotate_image(plain_load(name), turn_of.get(name, 0))

        sizes = {}  # image id -> stored (W, H) of the turned images
        for iid, name in image_names.items():
            if name in turn_of:
                h, w = plain_load(name).shape[:2]
                sizes[iid] = (w, h)
                sel = image_id == iid
                locations[sel] = rotate_points(locations[sel], turn_of[name], (w, h))
        refined, variance = refine_observations(net, load_image, image_names, image_id, locations, segments,
                                                device, max_edge, chunk_observations, batch_tracks, progress,
                                                feature_memo=feature_memo, timings=timings, remote=remote)
        for iid, size in sizes.items():
            sel = image_id == iid
            refined[sel] = unrotate_points(refined[sel], turn_of[image_names[iid]], size)
        return refined, variance
    refined = np.asarray(locations, np.float64).copy()
    variance = np.zeros(len(locations))
    net = net.to(device)
    segments = by_reference_image(segments, np.asarray(image_id))
    max_images = None
    if feature_memo.store_root is not None and remote is None and len(segments.obs):
        # a chunk holds the maps of all its images: with the store they are cheap to read again, so a
        # chunk takes the images the feature memory holds (a first map gives their size), and memory,
        # not the collection, bounds what is resident (without the store every chunk would compute its
        # images again: chunks then take the observations alone)
        first = image_names[int(image_id[segments.obs[0, 0]])]
        fmap, _ = feature_memo.features(net, load_image, first, max_edge, device, timings)
        max_images = max(segments.obs.shape[1], feature_memo.max_bytes // max(fmap.nbytes, 1))
        del fmap
    spans = list(_chunks(segments, chunk_observations, np.asarray(image_id), max_images))
    total = int(segments.valid.sum())
    bar = tqdm(total=total, desc="refining tracks", unit="obs", disable=not progress)
    if remote is not None:  # the chunks on the engine's workers
        results = remote.refine(spans, segments, image_names, image_id, locations, feature_memo, timings, bar)
    else:
        results = (refine_chunk(net, *chunk_features(net, load_image, image_names, image_id, segments.obs[s0:s1],
                                                     feature_memo, max_edge, device, timings),
                                segments.obs[s0:s1], segments.track[s0:s1], image_id, locations, device,
                                batch_tracks, bar.update) for s0, s1 in spans)
    for ref_obs, ref_xy, q_obs, q_xy, q_var in results:
        refined[ref_obs] = ref_xy
        refined[q_obs] = q_xy
        variance[q_obs] = q_var
    bar.close()
    return refined, variance


def chunk_features(net, load_image, image_names: dict[int, str], image_id: np.ndarray, seg: np.ndarray,
                   feature_memo: FeatureMemo, max_edge: int, device, timings: dict | None = None
                   ) -> tuple[dict[int, FeatureMap], dict[int, float]]:
    """The feature maps `{image id: FeatureMap}` and their scales `{image id: map / image}` of the
    images of a chunk's segments `seg (S, V)` (observation indices, -1 padding), from `feature_memo`."""
    valid = seg >= 0
    maps, scales = {}, {}
    ids = [int(i) for i in np.unique(image_id[seg[valid]])]
    # the maps the memo holds first: a map read or computed after them then pushes out only maps
    # this chunk does not need (in image order, a chunk of as many images as the memory holds would
    # push out the ones it asks for next, and read nearly every map again)
    ids.sort(key=lambda i: image_names[i] not in feature_memo.items)
    for iid in ids:
        maps[iid], scales[iid] = feature_memo.features(net, load_image, image_names[iid], max_edge, device, timings)
    return maps, scales


@torch.inference_mode()
def refine_chunk(net, maps: dict, scales: dict, seg: np.ndarray, track: np.ndarray, image_id: np.ndarray,
                 locations: np.ndarray, device="cpu", batch_tracks: int = 512, on_batch=None):
    """One chunk of `refine_observations`: segments `seg (S, V)` (observation indices, the reference
    first, -1 padding) of whole tracks `track (S,)` refined on the feature maps `maps` of scales
    `scales` (`chunk_features`); `image_id (N,)` and `locations (N, 2)` are all observations'. Returns
    `(reference observations, their locations (R, 2), query observations, their locations (Q, 2),
    their variances (Q,))`, in original-image pixels. `on_batch(n)` is told the observations of each
    finished batch. The same chunk gives the same result in any process."""
    valid = seg >= 0
    S, V = seg.shape
    # per slot (segment, view): its image, its location in that image's feature map and the
    # map / original-image scale; padding slots keep image -1
    slot_img = np.where(valid, image_id[np.maximum(seg, 0)], -1)
    loc_full = np.zeros((S, V, 2))
    scale_full = np.ones((S, V))
    for iid in np.unique(slot_img[valid]):
        s = scales[int(iid)]
        at = slot_img == iid
        loc_full[at] = (locations[seg[at]] + 0.5) * s - 0.5
        scale_full[at] = s
    loc_t = torch.as_tensor(loc_full, dtype=torch.float32, device=device)
    valid_t = torch.as_tensor(valid, device=device)
    # batches of segments of similar length, each cut to its longest: short tracks (most of
    # them) are not padded to the longest track of the chunk
    K = net.w * net.w
    cand_mean = torch.zeros(S, K, max(V - 1, 1), 2, dtype=torch.float64)
    cand_var = torch.zeros(S, K, max(V - 1, 1), dtype=torch.float64)
    cand_cost = torch.zeros(S, K, max(V - 1, 1), dtype=torch.float64)
    lengths = valid.sum(1)
    order = np.argsort(lengths, kind="stable")
    offsets = None
    for b0 in range(0, S, batch_tracks):
        sel = order[b0:b0 + batch_tracks]
        vb = int(lengths[sel].max())
        sel_t = torch.as_tensor(sel, device=device)
        if hasattr(net, "match_maps"):  # the learned refiner samples its patches itself
            out = net.match_maps(maps, slot_img[sel, :vb], loc_t[sel_t, :vb], valid_t[sel_t, :vb])
        else:
            batch = gather_patches(maps, slot_img[sel, :vb], loc_t[sel_t, :vb], net.p)
            out = net.match(batch, loc_t[sel_t, :vb], valid_t[sel_t, :vb], tokens=True)
        cand_mean[sel, :, :vb - 1] = out.candidate_mean.cpu().double()
        cand_var[sel, :, :vb - 1] = out.candidate_variance.cpu().double()
        cand_cost[sel, :, :vb - 1] = out.candidate_cost.cpu().double()
        offsets = out.candidate_offsets.cpu()
        if on_batch is not None:
            on_batch(int(lengths[sel].sum()))
    # the reference candidate of a track: the smallest search cost summed over all its segments
    track = torch.as_tensor(track - track[0])
    n_tracks = int(track.max()) + 1
    per_track = torch.zeros(n_tracks, cand_cost.shape[1], dtype=torch.float64)
    per_track.index_add_(0, track, cand_cost.sum(-1))
    best = per_track.argmin(1)[track]  # (S,)
    rows = torch.arange(S)
    q_off = cand_mean[rows, best].numpy()  # (S, Q, 2)
    q_var = cand_var[rows, best].numpy()  # (S, Q)
    r_off = offsets[best].double().numpy()  # (S, 2)
    sc = scale_full[:, 0]
    ref_loc = loc_full.reshape(S, V, 2)[:, 0] + r_off
    qv = valid[:, 1:]
    q_sc = scale_full[:, 1:][qv]
    q_loc = loc_full.reshape(S, V, 2)[:, 1:][qv] + q_off[qv]
    return (seg[:, 0], (ref_loc + 0.5) / sc[:, None] - 0.5, seg[:, 1:][qv], (q_loc + 0.5) / q_sc[:, None] - 0.5,
            q_var[qv] / q_sc ** 2)


class ChunkRefiner:
    """What an engine's worker holds for refinement (`RemoteRefiner`): the refiner of `settings`
    (loaded once, on `settings.device`), its own `FeatureMemo` of `memory_bytes` over the run's
    feature store `store` (None: none), and the run's images by path (`paths`), turned upright as
    `turns` says. `features(name)` computes (and stores) one image's map, `refine(span, ...)` one
    chunk of `refine_observations`; both return what the worker's memo did since the last call."""

    def __init__(self, settings: "RefineSettings", paths: dict[str, str], turns: dict[str, int] | None, store,
                 memory_bytes: int):
        self.settings = settings
        self.net = load_configured_refiner(settings).to(settings.device)
        self.memo = FeatureMemo(memory_bytes, settings.precision, store=store)
        self.paths = paths
        self.turns = {n: k % 4 for n, k in (turns or {}).items() if k % 4}
        self._counted = ({}, {}, 0)

    def load(self, name: str) -> np.ndarray:
        from ..data.images import load_image

        image = load_image(self.paths[name])
        if self.turns.get(name):
            from .orientation import rotate_image

            image = rotate_image(image, self.turns[name])
        return image

    def counts(self) -> dict:
        """The memo's computations and reads per image, and its dropped maps, since the last call."""
        computed, read, dropped = self._counted
        out = {"computed": {n: c - computed.get(n, 0) for n, c in self.memo.computed.items() if c > computed.get(n, 0)},
               "from_store": {n: c - read.get(n, 0) for n, c in self.memo.from_store.items() if c > read.get(n, 0)},
               "dropped": self.memo.dropped - dropped,
               "stores": [str(st.folder) for st in self.memo._stores.values()]}
        self._counted = (dict(self.memo.computed), dict(self.memo.from_store), self.memo.dropped)
        return out

    @torch.inference_mode()
    def features(self, name: str) -> dict:
        s = self.settings
        self.memo.features(self.net, self.load, name, s.max_edge, s.device)
        return self.counts()

    @torch.inference_mode()
    def refine(self, span: tuple[int, int], obs: np.ndarray, track: np.ndarray, image_id: np.ndarray,
               locations: np.ndarray, image_names: dict[int, str]):
        s = self.settings
        s0, s1 = span
        seg = obs[s0:s1]
        maps, scales = chunk_features(self.net, self.load, image_names, image_id, seg, self.memo, s.max_edge, s.device)
        out = refine_chunk(self.net, maps, scales, seg, track[s0:s1], image_id, locations, s.device, s.batch_tracks)
        return out, self.counts()


class RemoteRefiner:
    """Refinement's chunks on an engine's workers (`dfsfm.sfm.engine`): each worker builds a
    `ChunkRefiner` from `args` once and keeps it for every iteration. With a
    feature store (`store`), each image's features are first computed by one worker (one image per
    task) and written to the store, and the chunks read them back memory-mapped: each image is
    computed once, as in a local run. Without one, each worker computes the maps its chunks need."""

    def __init__(self, engine, args: tuple, store: bool):
        from .engine import Work

        self.engine, self.work, self.store = engine, Work("refiner", ChunkRefiner, args), bool(store)
        self.stored: set[str] = set()  # images whose features are in the store

    def refine(self, spans: list[tuple[int, int]], segments: Segments, image_names: dict[int, str],
               image_id: np.ndarray, locations: np.ndarray, memo: FeatureMemo, timings: dict | None, bar) -> list:
        """`refine_chunk`'s result of every span of `segments`, in order; the workers' feature counts
        go to `memo`, the seconds the features took (wall clock) to `timings["features"]`."""
        image_id = np.ascontiguousarray(image_id, np.int64)
        if self.store:
            used = np.unique(image_id[segments.obs[segments.valid]])
            todo = [image_names[int(i)] for i in used if image_names[int(i)] not in self.stored]
            t0 = time.perf_counter()
            for _, counts in tqdm(self.engine.map(self.work, "features", todo), total=len(todo),
                                  desc="refiner features", unit="img", disable=bar.disable or not todo):
                memo.add_worker_counts(counts)
            self.stored.update(todo)
            if timings is not None and todo:
                timings["features"] = timings.get("features", 0.0) + time.perf_counter() - t0
        sizes = [int(segments.valid[s0:s1].sum()) for s0, s1 in spans]
        results: list = [None] * len(spans)
        shared = (segments.obs, segments.track, image_id, np.ascontiguousarray(locations, np.float64), image_names)
        for k, (out, counts) in self.engine.map(self.work, "refine", spans, shared):
            results[k] = out
            memo.add_worker_counts(counts)
            bar.update(sizes[k])
        return results


SHIFT_BINS_PX = np.arange(0.0, 8.01, 0.25)  # the histogram of keypoint shifts in summary.json


@torch.inference_mode()
def track_heatmaps(net, load_image, names: list[str], locations: np.ndarray, max_edge: int = 1024,
                   device: str = "cpu", feature_memo: "FeatureMemo | None" = None) -> tuple[np.ndarray, np.ndarray]:
    """The learned refiner's heatmaps of one track, its first view the reference: `(V, p, p)`
    (reference: zeros) over the feature-map cells around each view's location, and each view's
    feature-map / image scale `(V,)` (a cell is 1 / scale image pixels). Features come from
    `feature_memo` when it holds them (the run's refinement filled it)."""
    net = net.to(device)
    p = net.p
    memo = FeatureMemo(0) if feature_memo is None else feature_memo  # none kept without one
    patches, scales, scaled = [], [], []
    for name, xy in zip(names, np.asarray(locations, np.float64)):
        fmap, s = memo.features(net, load_image, name, max_edge, device)
        loc = (xy + 0.5) * s - 0.5
        patches.append(fmap.patches(torch.as_tensor(loc[None], dtype=torch.float32, device=device), p)[0])
        scales.append(s)
        scaled.append(loc)
    V = len(names)
    out = net.match(torch.stack(patches)[None], torch.as_tensor(np.array(scaled)[None], dtype=torch.float32,
                                                                 device=device),
                    torch.ones(1, V, dtype=torch.bool, device=device), tokens=True)
    return out.heatmaps[0].float().cpu().numpy(), np.array(scales)


def resolve_device(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"refine.device={name}: CUDA is not available on this machine")
    if name != "cpu" and not name.startswith("cuda"):
        raise ValueError(f"refine.device={name!r} is not one of auto, cpu, cuda[:N]")
    return name


@dataclass
class RefineSettings:
    """`cfg.refine`, checked."""

    iterations: int
    refiner: str  # one of REFINERS
    max_views: int
    reference: str
    ba_ta_rounds: int
    topology: bool
    max_error: float
    min_tri_angle: float
    ba_max_iterations: int
    device: str
    max_edge: int
    chunk_observations: int
    batch_tracks: int
    feature_memory_mb: int
    precision: str = "auto"
    ba_function_tolerance: float = 1e-6
    max_sigma_ratio: float = 2.0  # 0: keep every refined observation, whatever its uncertainty
    feature_store: bool = True  # the features on disk under the match cache, computed once per image
    ckpt: str | None = None  # the learned refiner's checkpoint (None: the shipped one)
    ncc_template: int = 15  # refiner=ncc: the reference's template x template patch ...
    ncc_radius: int = 7  # ... searched over each query's +-radius px
    transformer: bool = True  # false: correlate the backbone features directly (ablation)
    search: int | None = None  # the reference-location search width w (None: the checkpoint's)
    max_explained_drop: float = 0.1  # an iteration explaining this share fewer verified pairs is undone (1: off)
    ba_loss_scale: float = 0.5  # px: the Cauchy loss's scale in the iterations' bundle adjustments
    retriangulate: bool = True  # new tracks from the untriangulated verified matches after each iteration but the last

    @classmethod
    def from_config(cls, r) -> "RefineSettings":
        def need(key, ok, what):
            require(r[key], f"refine.{key}", ok, what, number=key not in ("reference", "precision"))

        need("iterations", lambda v: isinstance(v, int) and v >= 0, "an integer >= 0 (0: coarse model only)")
        need("max_views", lambda v: isinstance(v, int) and v >= 2, "an integer >= 2")
        need("reference", lambda v: v in REFERENCE_STRATEGIES, f"one of {', '.join(REFERENCE_STRATEGIES)}")
        need("ba_ta_rounds", lambda v: isinstance(v, int) and v >= 0, "an integer >= 0")
        need("max_error", lambda v: isinstance(v, (int, float)) and v > 0, "a number > 0 (pixels)")
        need("chunk_observations", lambda v: isinstance(v, int) and v > 0, "an integer > 0")
        need("batch_tracks", lambda v: isinstance(v, int) and v > 0, "an integer > 0")
        need("max_edge", lambda v: isinstance(v, int) and v >= 0, "an integer >= 0 (0: full resolution)")
        need("feature_memory_mb", lambda v: isinstance(v, int) and v >= 0, "an integer >= 0 (MB; 0: keep none)")
        need("precision", lambda v: v in PRECISIONS, f"one of {', '.join(PRECISIONS)}")
        need("ba_function_tolerance", lambda v: isinstance(v, (int, float)) and v >= 0,
             "a number >= 0 (0: always ba_max_iterations)")
        require(r.get("max_sigma_ratio", 2.0), "refine.max_sigma_ratio",
                lambda v: isinstance(v, (int, float)) and (v == 0 or v >= 1),
                "0 (off) or a ratio >= 1 to the median uncertainty")
        require(r.get("feature_store", True), "refine.feature_store", lambda v: isinstance(v, bool),
                "true or false", number=False)
        require(r.get("max_explained_drop", 0.1), "refine.max_explained_drop",
                lambda v: isinstance(v, (int, float)) and 0 < v <= 1, "a share in (0, 1] (1: off)")
        require(r.get("ba_loss_scale", 0.5), "refine.ba_loss_scale",
                lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0, "a number > 0 (pixels)")
        require(r.get("retriangulate", True), "refine.retriangulate", lambda v: isinstance(v, bool),
                "true or false", number=False)
        return cls(int(r.iterations), refiner_kind(r.refiner), int(r.max_views), str(r.reference), int(r.ba_ta_rounds),
                   bool(r.topology), float(r.max_error), float(r.min_tri_angle), int(r.ba_max_iterations),
                   resolve_device(str(r.device)), int(r.max_edge), int(r.chunk_observations), int(r.batch_tracks),
                   int(r.feature_memory_mb), str(r.precision), float(r.ba_function_tolerance),
                   float(r.get("max_sigma_ratio", 2.0)), bool(r.get("feature_store", True)),
                   None if r.get("ckpt") is None else str(r.ckpt),
                   int((r.get("ncc") or {}).get("template", 15)), int((r.get("ncc") or {}).get("radius", 7)),
                   bool(r.get("transformer", True)), None if r.get("search") is None else int(r.search),
                   float(r.get("max_explained_drop", 0.1)), float(r.get("ba_loss_scale", 0.5)),
                   bool(r.get("retriangulate", True)))


def load_configured_refiner(settings: RefineSettings):
    """The refiner of `settings`: the classical NCC alignment (`refine.refiner=ncc`, `refine.ncc`)
    or a learned checkpoint with the `transformer` and `search` ablation switches; None for
    `refine.refiner=none`."""
    from ..models.checkpoint import load_refiner
    from ..models.ncc import NCCRefiner

    if settings.refiner == "none":
        return None
    if settings.refiner == "ncc":
        return NCCRefiner(settings.ncc_template, settings.ncc_radius)
    net = load_refiner(settings.ckpt, option="refine.ckpt")
    if not settings.transformer:
        net.transformer = None  # correlate the backbone features directly
    if settings.search is not None:
        set_search(net, settings.search, "refine.search")
    return net


def set_search(net, search, option: str) -> None:
    """Set the learned refiner's reference-location search width w; `option` names the setting in
    the error for a width that is even, < 1 or wider than the patch."""
    w = int(search)
    if w < 1 or w % 2 == 0 or w > net.p:
        raise ValueError(f"{option}={search} must be odd, >= 1 and <= the patch size {net.p}")
    net.w = w


def run_refinement(rec, settings: RefineSettings, net, load_image, db_path, out_dir, stages,
                   fix_poses: bool = False, fix_intrinsics: bool = False, seed: int = 0,
                   num_threads: int = -1, progress: bool = True, turns: dict[str, int] | None = None,
                   refine_distortion: bool = True, feature_memo: "FeatureMemo | None" = None,
                   principal_point: "PrincipalPointSettings | None" = None,
                   uncertainty: list | None = None, remote: RemoteRefiner | None = None,
                   checks=None) -> list[dict]:
    """Refine reconstruction `rec` in place; writes `out_dir/refined_iter<k>/` after each iteration
    and returns per-iteration statistics. `db_path` (or None) gives TA its correspondence graph;
    `turns` the quarter turns that make images upright (see `refine_observations`);
    `refine_distortion=False` sets the cameras' radial distortion to 0 and holds it there
    (`cameras.distortion_choice`); `principal_point` says whether each iteration's bundle
    adjustments refine the principal points (`cameras.principal_point_choice`, in the last
    iteration; `refine` in every one; default: held);
    each iteration's refined observations and their uncertainty are appended to `uncertainty`
    (`dfsfm.sfm.uncertainty.iteration_record`) when it is a list. `remote` (a `RemoteRefiner`) runs
    the refiner's chunks on an engine's workers; bundle and topology adjustment stay here.
    An iteration after the first that leaves no 3D point ends the
    loop: the last entry's `stopped` says so, `rec` then holds no 3D point and `refined_iter<k>/` of that
    entry is the result; the first iteration leaving none raises `RefinementError`.

    With `checks` (`dfsfm.sfm.evidence.CheckSettings`) and a database, each iteration's model is
    compared with the verified pairs (`verified_pair_agreement`, the final check's test): an
    iteration after which the model explains at least `settings.max_explained_drop` of those pairs
    fewer than before it (and one pair at least) is undone. Its entry, the last, has `undone` (why)
    and `kept` (the iteration whose model is the result, -1: the input model, as `rec` now holds);
    `refined_iter<k>/` of the undone iteration stays for inspection."""
    from . import colmap

    names = {int(i): rec.images[i].name for i in rec.images}
    history = []
    # the images' features, once per run (and for the run's report)
    memo = FeatureMemo(settings.feature_memory_mb << 20, settings.precision) if feature_memo is None else feature_memo
    if not refine_distortion and not fix_intrinsics:
        colmap.zero_distortion(rec)

    split: dict[str, float] = {}  # seconds of the iteration's parts
    warned_memory = False

    @contextmanager
    def timed(part):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            split[part] = split.get(part, 0.0) + time.perf_counter() - t0

    # the iteration's largest memory taken by one bundle adjustment, bytes per observation: the
    # kernel's peak after freed memory went back (the solver holds the GIL: a sampler sees nothing,
    # and it would reuse memory the refiner freed, unseen in the resident size)
    ba_memory = [0.0]
    free_pp = [False]  # this iteration's bundle adjustments refine the principal points

    def bundle_adjust():
        observations = int(rec.compute_num_observations())
        with timed("bundle_adjustment"), PeakMemory(0.05, kernel_peak=True) as memory:
            colmap.bundle_adjust(rec, refine_poses=not fix_poses, refine_intrinsics=not fix_intrinsics,
                                 loss_scale=settings.ba_loss_scale, max_iterations=settings.ba_max_iterations,
                                 function_tolerance=settings.ba_function_tolerance, num_threads=num_threads,
                                 refine_distortion=refine_distortion, refine_principal_point=free_pp[0])
        if observations:
            ba_memory[0] = max(ba_memory[0], memory.added / observations)

    guard = None  # the verified pairs the model explains before the iteration (see `checks`)
    if checks is not None and db_path is not None and settings.max_explained_drop < 1:
        import pycolmap

        from .evidence import verified_pair_agreement

        def agreement():
            with timed("explained_pairs"):
                return verified_pair_agreement(rec, db_path, checks.pair_max_error_px, checks.pair_min_explained)

        guard = agreement()
        before_iteration = pycolmap.Reconstruction(rec)  # what an undone first iteration goes back to
    for it in range(settings.iterations):
        with stages.stage(f"refine_iter{it}"):
            stat: dict = {"iteration": it}
            obs = colmap.track_observations(rec)
            if len(obs) == 0:
                raise RefinementError("the model has no 3D points left to refine")
            if net is not None:
                # the first iteration starts from the keypoints, later ones from the reprojections
                inp = obs.xy if it == 0 else obs.projected
                starts = track_starts(obs.point_id)
                refs = select_references(obs.depth / obs.focal, starts, settings.reference,
                                         np.random.default_rng([seed, it]))
                segments = build_segments(starts, refs, settings.max_views)
                with timed("refiner"):
                    xy, variance = refine_observations(net, load_image, names, obs.image_id, inp, segments,
                                                settings.device, settings.max_edge, settings.chunk_observations,
                                                settings.batch_tracks, progress, turns, feature_memo=memo,
                                                timings=split, remote=remote)
                split["refiner"] -= split.get("features", 0.0)  # the network's matching, features apart
                if memo.dropped and memo.store_root is None and not warned_memory:
                    warned_memory = True
                    log.warning("refinement: the refiner's feature maps do not all fit in refine.feature_memory_mb=%d "
                                "(%d maps dropped so far), so they are computed again for later chunks and iterations; "
                                "raise refine.feature_memory_mb, lower refine.max_edge or set refine.feature_store=true",
                                memo.max_bytes >> 20,
                                memo.dropped)
                colmap.set_keypoints(rec, obs.image_id, obs.point2D_idx, xy)
                reference = np.zeros(len(obs), bool)  # the track segments' reference views, not moved
                reference[segments.obs[:, 0]] = True
                if uncertainty is not None:
                    from ..data.colmap_model import to_colmap_xy
                    from .uncertainty import iteration_record

                    uncertainty.append(iteration_record(obs.image_id, obs.point2D_idx, obs.point_id, to_colmap_xy(xy),
                                                        variance, reference))
                if settings.max_sigma_ratio > 0:
                    with timed("uncertain"):
                        stat["uncertain"] = drop_uncertain(rec, obs.image_id, obs.point2D_idx, variance, reference,
                                                           settings.max_sigma_ratio, settings.max_error)
                shift = np.linalg.norm(xy - obs.xy, axis=1)
                counts, edges = np.histogram(shift, bins=SHIFT_BINS_PX)
                stat.update({"tracks": int(len(starts) - 1), "segments": int(len(segments.obs)),
                             "refined_observations": int(len(obs)),
                             "median_keypoint_shift_px": float(np.median(shift)),
                             "mean_keypoint_shift_px": float(shift.mean()),
                             "shift_histogram": {"edges": edges.round(3).tolist(), "counts": counts.tolist(),
                                                 "beyond": int((shift > edges[-1]).sum())}})
            stat["before_ba"] = colmap.reconstruction_stats(rec)
            if principal_point is not None and not fix_intrinsics and (
                    it == settings.iterations - 1 or principal_point.mode == "refine"):
                from .cameras import principal_point_choice

                with timed("principal_point"):
                    choice = principal_point_choice(rec, principal_point, refine_distortion=refine_distortion,
                                                    max_iterations=settings.ba_max_iterations,
                                                    function_tolerance=settings.ba_function_tolerance,
                                                    num_threads=num_threads)
                free_pp[0] = choice["refined"]
                stat["principal_point"] = choice
            added = removed = triangulated = 0
            with colmap.TopologyAdjuster(rec, db_path if settings.topology else None) as ta:
                for _ in range(settings.ba_ta_rounds):
                    bundle_adjust()
                    with timed("topology_adjustment"):
                        if settings.topology:
                            added += ta.complete_and_merge(settings.max_error)
                        removed += ta.filter(settings.max_error, settings.min_tri_angle)
                if settings.retriangulate and settings.topology and it < settings.iterations - 1:
                    # the verified matches no track holds, triangulated with the adjusted poses; the next
                    # iteration refines them (none in the last: they would stay unrefined)
                    bundle_adjust()
                    with timed("triangulation"):
                        triangulated = ta.triangulate(settings.max_error, settings.min_tri_angle)
                        added += ta.complete_and_merge(settings.max_error)
                    bundle_adjust()
                    removed += ta.filter(settings.max_error, settings.min_tri_angle)
            bundle_adjust()
            if rec.num_points3D() == 0:
                why = f"refinement iteration {it} left no 3D point within refine.max_error={settings.max_error} px"
                if not history:
                    raise RefinementError(why)
                # a later iteration emptied the model: the last one that did not is the result
                history[-1]["stopped"] = f"{why}; the model of iteration {it - 1} is kept"
                log.warning("%s", history[-1]["stopped"])
                break
            undone = None
            if guard is not None:
                now = agreement()
                lost = guard["explained_pairs"] - now["explained_pairs"]
                stat["explained_pairs"] = {"pairs": now["pairs"], "explained": now["explained_pairs"],
                                           "before": guard["explained_pairs"],
                                           "inlier_share": now["explained_inlier_share"],
                                           "inlier_share_before": guard["explained_inlier_share"]}
                if lost >= 1 and lost >= settings.max_explained_drop * max(guard["pairs"], 1):
                    undone = (f"refinement iteration {it} left the model explaining {now['explained_pairs']} of its "
                              f"{now['pairs']} verified pairs, {lost} fewer than before it "
                              f"(refine.max_explained_drop={settings.max_explained_drop:g}): undone, the model of "
                              + (f"iteration {it - 1}" if it else "the coarse stage") + " is kept")
                    previous = (out_dir / f"refined_iter{it - 1}") if it else None
                else:
                    guard, previous = now, None
                    before_iteration = None  # only an undone first iteration goes back to it
            stat.update({"ta_added_observations": int(added), "filtered_observations": int(removed),
                         "triangulated_observations": int(triangulated),
                         **colmap.reconstruction_stats(rec),
                         "seconds_by_part": {k: round(v, 3) for k, v in split.items()},
                         "ba_peak_bytes_per_observation": round(ba_memory[0], 1)})
            split.clear()
            ba_memory[0] = 0.0
            colmap.replace_model(rec, out_dir / f"refined_iter{it}")
            if undone is not None:
                restore_model(rec, before_iteration if previous is None else colmap.read_reconstruction(previous))
        stat.update(stages.stages[f"refine_iter{it}"])
        stat["seconds_per_1000_tracks"] = (stat["seconds"] / max(stat.get("tracks", rec.num_points3D()), 1) * 1000)
        history.append(stat)
        log.info("refinement %d: %d points, %d observations, reprojection error %.3f px (%.1f s)", it,
                 stat["points"], stat["observations"], stat["mean_reprojection_error"], stat["seconds"])
        if undone is not None:
            stat.update(undone=undone, kept=it - 1)
            log.warning("%s", undone)
            break
    return history


def restore_model(rec, source) -> None:
    """Make reconstruction `rec` (pycolmap, in place) hold `source`'s cameras, poses and points;
    both hold the same images (refinement registers and deregisters none)."""
    for pid in list(rec.point3D_ids()):
        rec.delete_point3D(pid)
    for cid, cam in source.cameras.items():
        rec.cameras[cid].params = cam.params
    for iid in source.reg_image_ids():
        image, src = rec.images[iid], source.images[iid]
        rec.frames[image.frame_id].rig_from_world = source.frames[src.frame_id].rig_from_world
        points = image.points2D
        for idx, p in enumerate(src.points2D):
            points[idx].xy = p.xy
    for p in source.points3D.values():
        rec.add_point3D(p.xyz, p.track, p.color)


def uncertain_mask(variance: np.ndarray, reference: np.ndarray, ratio: float, floor_px: float) -> tuple[np.ndarray, float]:
    """Query observations the refiner cannot place: heatmap sigma above `ratio` x the median sigma
    of the queries and above `floor_px` (sigma is the spread of the heatmap around the refined
    location; on synthetic scenes with exact ground truth the observations in the top 5 % of sigma
    are > 5 px off in two cases of three). References (`reference (N,)` true: not moved) are never
    uncertain. Returns `(mask (N,), the sigma threshold in px)`."""
    sigma = np.sqrt(np.maximum(np.asarray(variance, np.float64), 0))
    query = ~np.asarray(reference, bool)
    if not query.any():
        return np.zeros(len(sigma), bool), float("nan")
    threshold = max(float(ratio) * float(np.median(sigma[query])), float(floor_px))
    return query & (sigma > threshold), threshold


def drop_uncertain(rec, image_id: np.ndarray, point2D_idx: np.ndarray, variance: np.ndarray,
                   reference: np.ndarray, ratio: float, floor_px: float) -> dict:
    """Remove the observations of `uncertain_mask` from their tracks before bundle adjustment;
    returns what was done for the iteration's statistics."""
    from . import colmap

    mask, threshold = uncertain_mask(variance, reference, ratio, floor_px)
    removed = colmap.delete_observations(rec, image_id[mask], point2D_idx[mask])
    return {"sigma_threshold_px": round(threshold, 3), "dropped_observations": int(removed),
            "of": int(len(mask))}


class RefinementError(RuntimeError):
    """Refinement that cannot go on (the message says why)."""
