"""Match quantization (paper Sec. 3.1): snap detector-free matches to a grid of cell size ``r``.

Semi-dense matchers put a point of image ``A`` at slightly different sub-pixel places when ``A``
is matched to ``B`` and to ``C``, so tracks built from raw points fragment. Rounding every point to
``round(x / r) * r`` merges nearby points into one grid node (one keypoint per cell and image),
which makes the pairwise matches consistent enough for incremental mapping. ``r = 8`` (the LoFTR
coarse grid) is the paper's default; ``r = 0`` keeps the raw sub-pixel points.

Conventions:
- Points are ``(x, y)`` pixels of the original images with the centre of the top-left pixel at
  ``(0, 0)`` (see `dfsfm.sfm.matchers`); an image of size ``(W, H)`` covers
  ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``. Grid nodes sit at ``(k * r, l * r)`` in this frame.
- Rounding is *round half up*: ``k = floor(x / r + 0.5)``, so every cell is the half-open interval
  ``[(k - 0.5) r, (k + 0.5) r)`` along each axis, the same shape for all ``k`` (``np.round`` rounds
  half to even and would make even and odd cells differ). It is idempotent: ``k * r / r`` rounds
  back to ``k``.
- A *cell* of an image is an integer grid index ``(k, l)`` for ``r > 0``; for ``r == 0`` it is the
  exact point itself (equal coordinates, so ``-0.0`` and ``0.0`` are one cell).
- One-to-one filtering (``r > 0``) is *mutual best*: a match survives when it is the best match of
  its cell in image 0 **and** the best match of its cell in image 1. "Best" is a total order:
  higher score first, ties broken by the smaller ``(y, x)`` cell of image 0, then the smaller
  ``(y, x)`` cell of image 1. The result does not depend on the order of the input matches and is
  symmetric: swapping the two images gives the same correspondences. Identical ``(cell0, cell1)``
  matches collapse to one carrying their maximum score.
- With ``r == 0`` only exact duplicates (same point in both images) collapse, keeping the maximum
  score; a raw point matched to several different points is kept as it is.
- Outputs are sorted by the ``(y, x)`` cell of image 0, then of image 1; per-image keypoints by
  their ``(y, x)`` cell. Keypoint arrays are ``float64``, index matches ``uint32``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from dfsfm.sfm.matchers import Matches

Pair = tuple[str, str]
Size = tuple[int, int]  # (W, H) pixels


# ---- points ----------------------------------------------------------------------------------------
def quantize_points(xy: np.ndarray, r: float) -> np.ndarray:
    """Snap points to the grid of cell size `r`: ``floor(xy / r + 0.5) * r`` (round half up).

    Args:
        xy: ``(N, 2)`` ``(x, y)`` pixels (any float dtype).
        r: cell size in pixels, ``>= 0``; ``0`` returns the points unchanged.
    Returns:
        ``(N, 2) float64``; exact for ``float32`` inputs when ``r == 0``.
    """
    r = _check_r(r)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if r == 0:
        return xy.copy()
    return _cells(xy, r) * r


def _check_r(r: float) -> float:
    r = float(r)
    if not np.isfinite(r) or r < 0:
        raise ValueError(f"quantization cell size r must be a finite number >= 0, got {r}")
    return r


def _cells(xy: np.ndarray, r: float) -> np.ndarray:
    """``(N, 2) float64`` points -> ``(N, 2) float64`` integer-valued grid indices (r > 0)."""
    return np.floor(xy / r + 0.5)


def _cell_keys(xy: np.ndarray, r: float) -> np.ndarray:
    """Identity of the cell of each point: ``(N, 2)`` int64 grid indices (r > 0), or the float64
    point itself with ``-0.0`` turned into ``0.0`` (r == 0)."""
    if r == 0:
        return np.asarray(xy, dtype=np.float64) + 0.0
    return _cells(np.asarray(xy, dtype=np.float64), r).astype(np.int64)


def _key_points(keys: np.ndarray, r: float) -> np.ndarray:
    """Inverse of `_cell_keys`: the ``(U, 2) float64`` point of each cell."""
    if r == 0:
        return keys.astype(np.float64)
    return keys.astype(np.float64) * r


def _group_rows(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Group equal rows of ``keys (N, 2)`` (column 0 = x, column 1 = y).

    Returns ``(unique (U, 2), inverse (N,) int64)`` with the unique rows sorted by ``(y, x)`` and
    ``unique[inverse] == keys``.
    """
    n = len(keys)
    if n == 0:
        return keys[:0], np.zeros(0, dtype=np.int64)
    order = np.lexsort((keys[:, 0], keys[:, 1]))
    ordered = keys[order]
    new = np.ones(n, dtype=bool)
    new[1:] = np.any(ordered[1:] != ordered[:-1], axis=1)
    inverse = np.empty(n, dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    return ordered[new], inverse


def _first_per_label(order: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Indices of the first element of each label when visiting the elements in `order`."""
    _, first = np.unique(labels[order], return_index=True)
    return order[first]


# ---- one pair ------------------------------------------------------------------------------------
@dataclass
class _PairCells:
    """Quantized, deduplicated matches of one pair, with their cells (internal)."""

    keys0: np.ndarray  # (M, 2) cell keys in image 0 (int64 grid index, or float64 point if r == 0)
    keys1: np.ndarray  # (M, 2) cell keys in image 1
    scores: np.ndarray  # (M,) float32
    num_in: int  # matches before anything was dropped
    num_inside: int  # matches left after dropping quantized points outside the images


def _inside(xy: np.ndarray, size: Size | None) -> np.ndarray:
    """``(N,)`` bool: ``xy (N, 2)`` lies in ``[-0.5, W - 0.5] x [-0.5, H - 0.5]`` (borders count)."""
    if size is None:
        return np.ones(len(xy), dtype=bool)
    w, h = (float(s) for s in size)
    return ((xy[:, 0] >= -0.5) & (xy[:, 0] <= w - 0.5) & (xy[:, 1] >= -0.5) & (xy[:, 1] <= h - 0.5))


def _quantize_pair(m: Matches, r: float, size0: Size | None, size1: Size | None) -> _PairCells:
    r = _check_r(r)
    k0 = np.asarray(m.kpts0, dtype=np.float64).reshape(-1, 2)
    k1 = np.asarray(m.kpts1, dtype=np.float64).reshape(-1, 2)
    scores = np.asarray(m.scores, dtype=np.float32).reshape(-1)
    if not (np.isfinite(k0).all() and np.isfinite(k1).all() and np.isfinite(scores).all()):
        raise ValueError("matches contain non-finite keypoints or scores")
    num_in = len(scores)
    q0, q1 = quantize_points(k0, r), quantize_points(k1, r)
    inside = _inside(q0, size0) & _inside(q1, size1)
    q0, q1, scores = q0[inside], q1[inside], scores[inside]
    keys0, keys1 = _cell_keys(q0, r), _cell_keys(q1, r)

    cells0, label0 = _group_rows(keys0)
    cells1, label1 = _group_rows(keys1)
    pair_label = label0 * max(len(cells1), 1) + label1  # (cell0, cell1) index, sorted like (y0, x0, y1, x1)
    # total order "best first": higher score, then smaller (y, x) cell of image 0, then of image 1
    order = np.lexsort((label1, label0, -scores.astype(np.float64)))
    if r == 0:
        keep = _first_per_label(order, pair_label)
    else:
        best0 = np.zeros(len(scores), dtype=bool)
        best0[_first_per_label(order, label0)] = True
        best1 = np.zeros(len(scores), dtype=bool)
        best1[_first_per_label(order, label1)] = True
        keep = np.flatnonzero(best0 & best1)
    keep = keep[np.argsort(pair_label[keep], kind="stable")]
    return _PairCells(keys0[keep], keys1[keep], scores[keep], num_in, int(inside.sum()))


def quantize_matches(m: Matches, r: float, size0: Size | None = None,
                     size1: Size | None = None) -> Matches:
    """Quantize both sides of a pair's matches to the grid `r` and deduplicate them.

    ``r > 0``: one-to-one between cells, by mutual best (see the module docstring);
    ``r == 0``: only exact duplicates collapse. Matches whose quantized point falls outside an
    image of the given size are dropped first. Idempotent: applying it twice changes nothing.

    Args:
        m: ``Matches`` with ``kpts0, kpts1: (M, 2) float32`` pixels, ``scores: (M,) float32``.
        r: cell size in pixels, ``>= 0``.
        size0, size1: optional ``(W, H)`` of image 0 / image 1.
    Returns:
        ``Matches`` with ``M' <= M`` rows, points on the grid (``float32``), sorted by the ``(y, x)``
        cell of image 0, then of image 1; each score is the maximum over the merged matches.
    Raises:
        ValueError: for ``r < 0`` or non-finite keypoints or scores.
    """
    r = _check_r(r)
    cells = _quantize_pair(m, r, size0, size1)
    return Matches(_key_points(cells.keys0, r), _key_points(cells.keys1, r), cells.scores)


# ---- all pairs: per-image keypoints ------------------------------------------------------------------
@dataclass
class QuantizationStats:
    """How much quantization merged: counts over all pairs of one `quantize_pairs` call.

    matches_in: matches given, summed over pairs.
    matches_inside: left after dropping points quantized outside their image.
    matches_out: left after deduplication (the index matches).
    keypoints_per_image: ``{name: K_i}``.
    """

    r: float
    num_pairs: int
    matches_in: int
    matches_inside: int
    matches_out: int
    keypoints_per_image: dict[str, int] = field(default_factory=dict)

    @property
    def num_keypoints(self) -> int:
        return int(sum(self.keypoints_per_image.values()))

    @property
    def mean_keypoints_per_image(self) -> float:
        n = len(self.keypoints_per_image)
        return self.num_keypoints / n if n else 0.0

    @property
    def mean_matches_per_keypoint(self) -> float:
        """Average number of kept matches touching a keypoint (``2 * matches_out / keypoints``);
        higher means less fragmented tracks."""
        return 2.0 * self.matches_out / self.num_keypoints if self.num_keypoints else 0.0

    def as_dict(self) -> dict:
        """JSON-friendly summary (for ``summary.json``)."""
        return {"r": self.r, "num_pairs": self.num_pairs, "matches_in": self.matches_in,
                "matches_inside": self.matches_inside, "matches_out": self.matches_out,
                "num_images": len(self.keypoints_per_image), "num_keypoints": self.num_keypoints,
                "mean_keypoints_per_image": self.mean_keypoints_per_image,
                "mean_matches_per_keypoint": self.mean_matches_per_keypoint}


@dataclass
class QuantizedPairs:
    """Per-image keypoints and per-pair index matches built from quantized matches.

    keypoints: ``{name: (K_i, 2) float64}`` cell positions (raw points for ``r == 0``), sorted by
        ``(y, x)``.
    keypoint_scores: ``{name: (K_i,) float32}`` maximum score of the kept matches touching each
        keypoint.
    matches: ``{(name0, name1): (M, 2) uint32}``; row ``[i, j]`` links ``keypoints[name0][i]`` and
        ``keypoints[name1][j]``; no repeated rows.
    match_scores: ``{(name0, name1): (M,) float32}`` score of each index match.
    stats: `QuantizationStats`.
    """

    keypoints: dict[str, np.ndarray]
    keypoint_scores: dict[str, np.ndarray]
    matches: dict[Pair, np.ndarray]
    match_scores: dict[Pair, np.ndarray]
    stats: QuantizationStats


def quantize_pairs(pair_matches: Mapping[Pair, Matches], r: float,
                   sizes: Mapping[str, Size] | None = None) -> QuantizedPairs:
    """Quantize every pair (`quantize_matches`) and merge the points of each image by cell.

    A point of image ``A`` matched to ``B`` and a point of ``A`` matched to ``C`` become the same
    keypoint of ``A`` when they fall into the same cell (for ``r == 0``: when they are equal).

    Args:
        pair_matches: ``{(name0, name1): Matches}``; a pair may not appear in both orders and an
            image may not be paired with itself.
        r: cell size in pixels, ``>= 0``.
        sizes: optional ``{name: (W, H)}`` for every image; points quantized outside are dropped.
    Returns:
        `QuantizedPairs`. Every image named in `pair_matches` has a keypoint array (maybe empty).
    """
    r = _check_r(r)
    seen: set[frozenset] = set()
    for name0, name1 in pair_matches:
        if name0 == name1:
            raise ValueError(f"self-pair ({name0!r}, {name1!r}) in pair_matches")
        key = frozenset((name0, name1))
        if key in seen:
            raise ValueError(f"pair ({name0!r}, {name1!r}) appears in both orders")
        seen.add(key)

    def size_of(name: str) -> Size | None:
        if sizes is None:
            return None
        if name not in sizes:
            raise KeyError(f"sizes given but no (W, H) for image {name!r}")
        return sizes[name]

    per_pair: dict[Pair, _PairCells] = {}
    sides: dict[str, list[tuple[Pair, int]]] = {}  # image -> [(pair, side 0/1)] in pair order
    for pair, m in pair_matches.items():
        per_pair[pair] = _quantize_pair(m, r, size_of(pair[0]), size_of(pair[1]))
        for side, name in enumerate(pair):
            sides.setdefault(name, []).append((pair, side))

    keypoints: dict[str, np.ndarray] = {}
    keypoint_scores: dict[str, np.ndarray] = {}
    index_sides: dict[tuple[Pair, int], np.ndarray] = {}
    key_dtype = np.float64 if r == 0 else np.int64
    for name in sorted(sides):
        uses = sides[name]
        keys = [per_pair[p].keys0 if s == 0 else per_pair[p].keys1 for p, s in uses]
        all_keys = np.concatenate([k.reshape(-1, 2).astype(key_dtype) for k in keys])
        cells, inverse = _group_rows(all_keys)
        scores = np.concatenate([per_pair[p].scores for p, _ in uses]).astype(np.float32)
        best = np.full(len(cells), -np.inf, dtype=np.float32)  # every cell has >= 1 match
        np.maximum.at(best, inverse, scores)
        keypoints[name] = _key_points(cells, r)
        keypoint_scores[name] = best
        for (p, s), part in zip(uses, np.split(inverse, np.cumsum([len(k) for k in keys])[:-1])):
            index_sides[(p, s)] = part

    matches: dict[Pair, np.ndarray] = {}
    match_scores: dict[Pair, np.ndarray] = {}
    for pair, cells in per_pair.items():
        idx = np.stack([index_sides[(pair, 0)], index_sides[(pair, 1)]], axis=1)
        matches[pair] = idx.astype(np.uint32).reshape(-1, 2)
        match_scores[pair] = cells.scores.astype(np.float32)

    stats = QuantizationStats(
        r=r, num_pairs=len(per_pair),
        matches_in=int(sum(c.num_in for c in per_pair.values())),
        matches_inside=int(sum(c.num_inside for c in per_pair.values())),
        matches_out=int(sum(len(c.scores) for c in per_pair.values())),
        keypoints_per_image={n: int(len(k)) for n, k in keypoints.items()})
    return QuantizedPairs(keypoints, keypoint_scores, matches, match_scores, stats)


def build_keypoints(pair_matches: Mapping[Pair, Matches], r: float,
                    sizes: Mapping[str, Size] | None = None,
                    ) -> tuple[dict[str, np.ndarray], dict[Pair, np.ndarray]]:
    """Per-image keypoints and per-pair index matches: `quantize_pairs` without scores and stats.

    Returns:
        ``({name: (K_i, 2) float64}, {(name0, name1): (M, 2) uint32})``, see `QuantizedPairs`.
    """
    q = quantize_pairs(pair_matches, r, sizes)
    return q.keypoints, q.matches
