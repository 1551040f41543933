"""Several matchers on the same pairs, their matches together (``conf/matcher/xfeat_aliked.yaml``).

A semi-dense matcher and a detector-based one fail differently: XFeat*'s mutual nearest neighbours
of coarse cells thin out across wide baselines, where ALIKED + LightGlue still holds, and keypoint
detectors find nothing on texture-poor surfaces, where the semi-dense matcher still matches. The
union of their matches goes through the same filtering and quantization as one matcher's: matches
of both that meet in a cell become one keypoint, so their tracks join.
"""

from __future__ import annotations

import hashlib
import json
from typing import Mapping, Sequence

import numpy as np

from .base import Matches, PairMatcher


class EnsembleMatcher:
    """The matches of every member matcher of a pair, concatenated (member order, then each
    member's own order); scores are each member's own.

    ``members``: name -> matcher (Hydra instantiates the member configs), or a list of matchers.
    ``detector_based`` only when every member is (otherwise the semi-dense quantization cell
    applies to all). The cache key combines the members' keys, so a changed member re-matches.
    """

    def __init__(self, members: Mapping[str, PairMatcher] | Sequence[PairMatcher], name: str | None = None):
        items = list(members.values()) if isinstance(members, Mapping) else list(members)
        if not items:
            raise ValueError("an ensemble matcher needs at least one member (matcher.members is empty)")
        for m in items:
            if not callable(getattr(m, "match_batch", None)) or not callable(getattr(m, "config_key", None)):
                raise ValueError(f"matcher.members: {m!r} is not a matcher (no match_batch / config_key)")
        self.members = items
        self.name = str(name) if name else "+".join(m.name for m in items)
        self.detector_based = all(getattr(m, "detector_based", False) for m in items)
        self.batch_size = min(int(getattr(m, "batch_size", 1) or 1) for m in items)

    def config_key(self) -> str:
        blob = json.dumps({"class": type(self).__qualname__, "members": [m.config_key() for m in self.members]})
        return hashlib.sha1(blob.encode()).hexdigest()[:12]

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        return self.match_batch([(image0, image1)])[0]

    def match_batch(self, pairs: Sequence[tuple[np.ndarray, np.ndarray]]) -> list[Matches]:
        per_member = [m.match_batch(pairs) for m in self.members]
        return [concatenate([out[i] for out in per_member]) for i in range(len(pairs))]

    def __repr__(self) -> str:
        return f"EnsembleMatcher(name={self.name!r}, key={self.config_key()})"


def concatenate(matches: Sequence[Matches]) -> Matches:
    """One `Matches` with the rows of all of `matches`, in order."""
    if not matches:
        return Matches.empty()
    return Matches(np.concatenate([m.kpts0 for m in matches]), np.concatenate([m.kpts1 for m in matches]),
                   np.concatenate([m.scores for m in matches]))
