"""The matcher interface: `Matches` (the result convention) and `PairMatcher` (resizing, scoring,
the cache key); shared helpers of the matcher modules."""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from dfsfm.data.images import resize_longest, to_original
from .weights import _digest

LOFTR_FRAME_OFFSET = 0.5  # reference-implementation frame (pixel centres at +0.5) -> project frame
COARSE_STRIDE = 8  # LoFTR / EfficientLoFTR coarse grid, pixels of the network input


# ---- result type -------------------------------------------------------------------------------
@dataclass
class Matches:
    """Correspondences between two images.

    kpts0: (M, 2) float32, (x, y) pixels of the original image 0.
    kpts1: (M, 2) float32, (x, y) pixels of the original image 1.
    scores: (M,) float32 in [0, 1], higher is better.
    """

    kpts0: np.ndarray
    kpts1: np.ndarray
    scores: np.ndarray

    def __post_init__(self):
        self.kpts0 = np.ascontiguousarray(self.kpts0, dtype=np.float32).reshape(-1, 2)
        self.kpts1 = np.ascontiguousarray(self.kpts1, dtype=np.float32).reshape(-1, 2)
        self.scores = np.ascontiguousarray(self.scores, dtype=np.float32).reshape(-1)
        if not len(self.kpts0) == len(self.kpts1) == len(self.scores):
            raise ValueError(f"Matches need equal lengths, got kpts0 {self.kpts0.shape}, "
                             f"kpts1 {self.kpts1.shape}, scores {self.scores.shape}")

    def __len__(self) -> int:
        return len(self.scores)

    @classmethod
    def empty(cls) -> "Matches":
        return cls(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))

    def select(self, mask_or_index: np.ndarray) -> "Matches":
        """The subset given by a boolean mask ``(M,)`` or an index array."""
        return Matches(self.kpts0[mask_or_index], self.kpts1[mask_or_index], self.scores[mask_or_index])


# ---- per-image features -------------------------------------------------------------------------
class FeatureCache:
    """What a matcher extracts from one image alone, kept for the `size` most recently used images
    (0: nothing kept, every pair extracts its own): an image in n pairs is extracted once, not n
    times. Images are keyed by shape and content."""

    def __init__(self, size: int):
        if int(size) < 0:
            raise ValueError(f"feature_cache must be >= 0 (0: extract per pair), got {size}")
        self.size = int(size)
        self._items: OrderedDict = OrderedDict()

    def __len__(self) -> int:
        return len(self._items)

    def get(self, images: Sequence[np.ndarray], extract: Callable[[list[np.ndarray]], Iterable[Any]]) -> list:
        """The features of each of `images`; `extract(list of images)` (one per distinct image not
        kept) computes the missing ones, in order."""
        keys = [(im.shape, hashlib.blake2b(np.ascontiguousarray(im).data, digest_size=16).digest())
                for im in images]
        found = {k: self._items[k] for k in dict.fromkeys(keys) if k in self._items}
        todo = [i for i, k in enumerate(keys) if k not in found and keys.index(k) == i]
        if todo:
            for i, feats in zip(todo, extract([images[i] for i in todo])):
                found[keys[i]] = feats
        for k in keys:  # most recently used last
            self._items[k] = found[k]
            self._items.move_to_end(k)
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return [found[k] for k in keys]


# ---- base class ---------------------------------------------------------------------------------
class PairMatcher:
    """Base class: resizing, grouping into batches, mapping back, the cache key.

    Constructor options common to all matchers: ``name`` (label, default the class's), ``device``
    (torch device string), ``resize_max`` (longest edge of the network input, None = full size),
    ``min_score`` (matches scoring below it are dropped) and ``batch_size`` (pairs per network call).

    Subclasses set `name` and `resize_multiple` and implement `_match_group`, which gets a batch of
    pairs where all first images share one size and all second images share one size.
    """

    name: str = "matcher"
    resize_multiple: int | None = None  # network input sides must be multiples of this
    detector_based: bool = False  # keypoints repeat across views already (no quantization needed)

    def __init__(self, *, name: str | None, device: str, resize_max: int | None, min_score: float,
                 batch_size: int, weight_files: Iterable[Path | bytes] = (), **options: Any):
        import torch

        if name is not None:
            self.name = str(name)
        if resize_max is not None and int(resize_max) < (self.resize_multiple or 1):
            raise ValueError(f"resize_max={resize_max} is smaller than the network's multiple "
                             f"{self.resize_multiple}")
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.device = torch.device(device)
        self.resize_max = None if resize_max is None else int(resize_max)
        self.min_score = float(min_score)
        self.batch_size = int(batch_size)
        self._key_fields = {"class": type(self).__qualname__, "resize_max": self.resize_max,
                            "min_score": self.min_score, **_plain(options),
                            "weights_sha1": [_digest(w) for w in weight_files]}

    # -- public interface --
    def config_key(self) -> str:
        """Stable 12-hex-digit hash of what determines the output; use it as a cache key."""
        blob = json.dumps(self._key_fields, sort_keys=True, default=str)
        return hashlib.sha1(blob.encode()).hexdigest()[:12]

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        """Match one pair of ``(H, W, 3) uint8 RGB`` images."""
        return self.match_batch([(image0, image1)])[0]

    def match_batch(self, pairs: Sequence[tuple[np.ndarray, np.ndarray]]) -> list[Matches]:
        """Match several pairs; same-size pairs run through the network together.

        Pairs are grouped by the shapes of their two images and sent in chunks of `batch_size`;
        the result list follows the input order.
        """
        import torch

        pairs = [(_as_rgb(a), _as_rgb(b)) for a, b in pairs]
        groups: dict[tuple, list[int]] = {}
        for idx, (a, b) in enumerate(pairs):
            groups.setdefault((a.shape, b.shape), []).append(idx)
        results: list[Matches | None] = [None] * len(pairs)
        with torch.inference_mode():
            for indices in groups.values():
                for start in range(0, len(indices), self.batch_size):
                    chunk = indices[start:start + self.batch_size]
                    outs = self._match_group([pairs[i][0] for i in chunk], [pairs[i][1] for i in chunk])
                    for i, out in zip(chunk, outs):
                        results[i] = out
        return results  # type: ignore[return-value]

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, key={self.config_key()})"

    # -- helpers for subclasses --
    def _match_group(self, images0: list[np.ndarray], images1: list[np.ndarray]) -> list[Matches]:
        raise NotImplementedError

    def _prepare(self, images: list[np.ndarray]):
        """Resize a same-size list of images and stack them.

        Returns ``(x, scale_xy)``: ``x: (B, 3, h, w) float32 in [0, 1]`` on `self.device`;
        ``scale_xy: (2,) float64`` resized/original, the same for the whole list.
        """
        import torch

        resized, scale_xy = zip(*(resize_longest(im, self.resize_max, self.resize_multiple) for im in images))
        batch = torch.from_numpy(np.stack(resized)).to(self.device)
        x = batch.permute(0, 3, 1, 2).float().div_(255.0)
        return x, scale_xy[0]

    def _finish(self, kpts0, kpts1, scores, scale0: np.ndarray, scale1: np.ndarray,
                frame_offset: float = 0.0) -> Matches:
        """Tensors in resized-network-input pixels (minus `frame_offset`) -> `Matches` in original pixels."""
        k0 = _numpy(kpts0).reshape(-1, 2).astype(np.float64) - frame_offset
        k1 = _numpy(kpts1).reshape(-1, 2).astype(np.float64) - frame_offset
        s = np.clip(_numpy(scores).reshape(-1).astype(np.float64), 0.0, 1.0)
        keep = s >= self.min_score
        return Matches(to_original(k0[keep], scale0), to_original(k1[keep], scale1), s[keep])


def _split_batch(matcher: PairMatcher, k0, k1, conf, bids, batch: int, scale0, scale1) -> list[Matches]:
    """Batched LoFTR-style outputs (flat, with a batch index) -> one `Matches` per pair."""
    bids = _numpy(bids).astype(np.int64)
    k0, k1, conf = _numpy(k0), _numpy(k1), _numpy(conf)
    return [matcher._finish(k0[bids == b], k1[bids == b], conf[bids == b], scale0, scale1,
                            frame_offset=LOFTR_FRAME_OFFSET) for b in range(batch)]


def _luma(x):
    """(B, 3, h, w) RGB in [0, 1] -> (B, 1, h, w) ITU-R 601 luma, as cv2's grayscale conversion."""
    weights = x.new_tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    return (x * weights).sum(dim=1, keepdim=True)


def _as_rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {image.shape} {image.dtype}")
    return image


def _numpy(t) -> np.ndarray:
    return t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)


def _plain(value):
    """Hydra/OmegaConf containers and tuples -> JSON-friendly dicts and lists."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)) or (isinstance(value, Sequence) and not isinstance(value, (str, bytes))):
        return [_plain(v) for v in value]
    return value
