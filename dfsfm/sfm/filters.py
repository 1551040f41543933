"""Match filters applied between matching and quantization (settings under `filters.` in config).

Each filter takes a pair's `Matches` and returns a boolean keep-mask `(M,)`; the pipeline reports
how many matches each one removed. The match cache stores unfiltered matches, so changing a filter
never re-runs the matcher.

- `min_score`: confidence threshold on top of the matcher's own.
- `background`: drops matches whose keypoint, in either image, lies on a nearly uniform dark region
  (mean intensity below `dark` and standard deviation below `flat`, both in 8-bit levels, over a
  `window`-pixel box) — semi-dense matchers return matches on black studio backgrounds that carry
  no geometry and can collapse the focal length.
- `mutual`: the pair is matched both ways; a match survives when the reverse matching maps its
  image-1 point back within `mutual_tolerance` pixels of its image-0 point.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .matchers import Matches
from .options import require


@dataclass(frozen=True)
class BackgroundSettings:
    """`filters.background`, checked."""

    enabled: bool = False
    dark: float = 30.0
    flat: float = 4.0
    window: int = 9


@dataclass(frozen=True)
class FilterSettings:
    """`filters`, checked."""

    min_score: float = 0.0  # 0: off
    mutual: bool = False
    mutual_tolerance: float = 4.0
    background: BackgroundSettings = BackgroundSettings()

    @classmethod
    def from_config(cls, filters) -> "FilterSettings":
        b = filters.background
        require(filters.min_score, "filters.min_score", lambda v: v >= 0, "a number >= 0 (0: off)")
        for option, value in (("filters.mutual", filters.mutual), ("filters.background.enabled", b.enabled)):
            require(value, option, lambda v: isinstance(v, bool), "true or false", number=False)
        require(filters.mutual_tolerance, "filters.mutual_tolerance", lambda v: v > 0, "a number of pixels > 0")
        for key in ("dark", "flat"):
            require(b[key], f"filters.background.{key}", lambda v: v >= 0, "a number of 8-bit levels >= 0")
        require(b.window, "filters.background.window", lambda v: isinstance(v, int) and v >= 1,
                "an integer >= 1 (pixels)")
        return cls(filters.min_score, bool(filters.mutual), filters.mutual_tolerance,
                   BackgroundSettings(bool(b.enabled), b.dark, b.flat, int(b.window)))


def local_stats(image: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Box mean and standard deviation of the grayscale image, `(H, W)` float32 each."""
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32) if image.ndim == 3 else image.astype(np.float32)
    k = (int(window), int(window))
    mean = cv2.blur(gray, k)
    sq = cv2.blur(gray * gray, k)
    return mean, np.sqrt(np.maximum(sq - mean * mean, 0))


def background_mask(image: np.ndarray, kpts: np.ndarray, dark: float, flat: float, window: int) -> np.ndarray:
    """`(M,)` True where `kpts (M, 2)` lie on a dark uniform region of `image`."""
    mean, std = local_stats(image, window)
    h, w = mean.shape
    x = np.clip(np.round(kpts[:, 0]).astype(int), 0, w - 1)
    y = np.clip(np.round(kpts[:, 1]).astype(int), 0, h - 1)
    return (mean[y, x] < dark) & (std[y, x] < flat)


def mutual_mask(forward: Matches, backward: Matches, tolerance: float) -> np.ndarray:
    """`(M,)` True for forward matches (image 0 -> 1) confirmed by the backward matching (1 -> 0):
    some backward match starts within `tolerance` px of the forward match's image-1 point and ends
    within `tolerance` px of its image-0 point."""
    if len(forward) == 0 or len(backward) == 0:
        return np.zeros(len(forward), bool)
    from scipy.spatial import cKDTree

    # backward.kpts0 are points of image 1, backward.kpts1 points of image 0
    tree = cKDTree(np.concatenate([backward.kpts0, backward.kpts1], axis=1))
    query = np.concatenate([forward.kpts1, forward.kpts0], axis=1)
    dist, _ = tree.query(query, k=1, distance_upper_bound=tolerance * np.sqrt(2))
    return np.isfinite(dist)


def apply_filters(settings: FilterSettings, matches: Matches, image0: np.ndarray | None, image1: np.ndarray | None,
                  backward: Matches | None = None) -> tuple[Matches, dict[str, int]]:
    """Run the enabled filters in order; returns the kept matches and removed counts per filter."""
    removed: dict[str, int] = {}
    keep = np.ones(len(matches), bool)
    if settings.min_score > 0:
        k = matches.scores >= settings.min_score
        removed["min_score"] = int((keep & ~k).sum())
        keep &= k
    if settings.background.enabled:
        b = settings.background
        bad = (background_mask(image0, matches.kpts0, b.dark, b.flat, b.window)
               | background_mask(image1, matches.kpts1, b.dark, b.flat, b.window))
        removed["background"] = int((keep & bad).sum())
        keep &= ~bad
    if settings.mutual and backward is not None:
        k = mutual_mask(matches, backward, settings.mutual_tolerance)
        removed["mutual"] = int((keep & ~k).sum())
        keep &= k
    return matches.select(keep), removed
