"""The coarse stage's own settings, checked: `quantization`, `verification` and `mapping` (the
stages `pipeline.coarse_sfm` runs through `colmap`), and the pixel thresholds that follow the
quantization cell (`pixel_threshold`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .options import require

MATCHER_CONFIGS = Path(__file__).resolve().parents[2] / "conf" / "matcher"  # the `matcher` group's options

MAPPERS = ("incremental", "global", "known_poses")
FALLBACKS = ("global", "none")
RAW_KEYPOINT_THRESHOLD_PX = 4.0  # COLMAP's default, for keypoints that are not snapped to a grid


def pixel_threshold(value, r: float, option: str) -> float:
    """A verification / mapping threshold in pixels; `auto` ties it to the quantization cell `r`.

    Snapping to an `r`-pixel grid moves a point by up to r/2 along each axis, so `auto` is r/2
    (4 px for the default r = 8), or COLMAP's 4 px for unquantized keypoints (r = 0). Measured on
    the three development scenes (temple, mobilebrick, lund door): for r = 8, 4 px beat 2, 6 and
    8 px; for r = 4, 2 px beat 3 and 4 px (docs/coarse-stage.md). `ValueError` naming `option`
    for anything else than `auto` or a number > 0.
    """
    if value == "auto":
        return float(r) / 2 if r > 0 else RAW_KEYPOINT_THRESHOLD_PX
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
        raise ValueError(f"{option}={value!r} must be a number of pixels > 0 or 'auto' (half of quantization.r)")
    return float(value)


@dataclass(frozen=True)
class QuantizationSettings:
    """`quantization`, checked: the grid cell in pixels of dense matchers' keypoints (`r`) and of
    detector-based ones' (`detector_r`); 0: raw keypoints."""

    r: float = 8
    detector_r: float = 0

    @classmethod
    def from_config(cls, quantization) -> "QuantizationSettings":
        for key in ("r", "detector_r"):
            require(quantization[key], f"quantization.{key}", lambda v: v >= 0,
                    "a number >= 0 (0 disables quantization)")
        return cls(quantization.r, quantization.detector_r)

    def cell(self, detector_based: bool) -> float:
        """The cell of a matcher's keypoints: detector keypoints already repeat across views."""
        return self.detector_r if detector_based else self.r


@dataclass(frozen=True)
class VerificationSettings:
    """`verification`, checked: COLMAP's two-view geometric verification and the weak-pair pruning
    after it."""

    ransac_max_error: float | str  # px, or "auto" (`max_error_px`)
    min_num_inliers: int
    min_inlier_ratio: float
    max_num_trials: int
    shared_focal: bool
    weak_pair_min_inlier_ratio: float  # 0: keep every pair
    keep_top_k: int

    @classmethod
    def from_config(cls, verification) -> "VerificationSettings":
        v = verification
        pixel_threshold(v.ransac_max_error, 0, "verification.ransac_max_error")
        require(v.min_num_inliers, "verification.min_num_inliers", lambda x: isinstance(x, int) and x >= 0,
                "an integer >= 0")
        for key in ("min_inlier_ratio", "weak_pair_min_inlier_ratio"):
            require(v[key], f"verification.{key}", lambda x: 0 <= x < 1, "a number in [0, 1)")
        for key in ("keep_top_k", "max_num_trials"):
            require(v[key], f"verification.{key}", lambda x: isinstance(x, int) and x >= 1, "an integer >= 1")
        shared_focal = v.get("shared_focal", True)
        require(shared_focal, "verification.shared_focal", lambda x: isinstance(x, bool), "true or false",
                number=False)
        return cls(v.ransac_max_error, v.min_num_inliers, v.min_inlier_ratio, v.max_num_trials, shared_focal,
                   v.weak_pair_min_inlier_ratio, v.keep_top_k)

    def max_error_px(self, r: float) -> float:
        """The RANSAC threshold for keypoints of quantization cell `r`."""
        return pixel_threshold(self.ransac_max_error, r, "verification.ransac_max_error")


@dataclass(frozen=True)
class MappingSettings:
    """`mapping`, checked: which mapper builds the models (`mapper`), its thresholds and, for the
    incremental mapper, the retries (`attempts`) and the global mapper as a fallback."""

    mapper: str  # one of MAPPERS
    max_error: float | str  # px, or "auto" (`max_error_px`)
    min_num_matches: int
    min_model_size: int
    attempts: int
    fallback: str  # one of FALLBACKS
    init_min_tri_angle: float
    fallback_matcher: str | None = None  # conf/matcher/<name>.yaml: the coarse stage again where images are left out
    min_attempts: int = 1  # incremental: attempts made even when the first registers every image ...
    min_attempts_max_images: int = 100  # ... on collections of at most this many images
    retry_scales: tuple[float, ...] | None = None  # XFeat*'s pyramid scales for a second coarse stage (None: off)
    complete_min_num_inliers: int | None = None  # incremental: images left out registered on this many (None: off)
    num_threads: int = 1  # the mappers' threads, incremental and global (-1: the run's num_threads); 1: reruns agree

    @classmethod
    def from_config(cls, mapping) -> "MappingSettings":
        m = mapping
        require(m.mapper, "mapping.mapper", lambda v: v in MAPPERS, f"one of {', '.join(MAPPERS)}", number=False)
        pixel_threshold(m.max_error, 0, "mapping.max_error")
        for key in ("min_num_matches", "min_model_size"):
            require(m[key], f"mapping.{key}", lambda v: isinstance(v, int) and v >= 0, "an integer >= 0")
        require(m.attempts, "mapping.attempts", lambda v: isinstance(v, int) and v >= 1, "an integer >= 1")
        fallback = m.get("fallback", "none")
        require(fallback, "mapping.fallback", lambda v: v in FALLBACKS, f"one of {', '.join(FALLBACKS)}",
                number=False)
        require(m.init_min_tri_angle, "mapping.init_min_tri_angle", lambda v: v >= 0, "a number of degrees >= 0")
        matcher = m.get("fallback_matcher")
        if matcher is not None:
            choices = sorted(p.stem for p in MATCHER_CONFIGS.glob("*.yaml"))
            require(matcher, "mapping.fallback_matcher", lambda v: isinstance(v, str) and v in choices,
                    f"null or one of {', '.join(choices)} (conf/matcher/)", number=False)
        least = m.get("min_attempts", 1)
        require(least, "mapping.min_attempts", lambda v: isinstance(v, int) and 1 <= v <= m.attempts,
                f"an integer from 1 to mapping.attempts={m.attempts}")
        cap = m.get("min_attempts_max_images", 100)
        require(cap, "mapping.min_attempts_max_images", lambda v: isinstance(v, int) and v >= 0, "an integer >= 0")
        scales = m.get("retry_scales")
        if scales is not None:
            require(scales, "mapping.retry_scales",
                    lambda v: not isinstance(v, (str, bytes)) and len(v) > 0
                    and all(isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 for x in v),
                    "null or a list of pyramid scales > 0, e.g. [1.0,2.0]", number=False)
            scales = tuple(float(x) for x in scales)
        complete = m.get("complete_min_num_inliers")
        if complete is not None:
            require(complete, "mapping.complete_min_num_inliers",
                    lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 6,
                    "null or an integer >= 6 (2D-3D inliers; a pose has six degrees of freedom)")
        threads = m.get("num_threads", 1)
        require(threads, "mapping.num_threads",
                lambda v: isinstance(v, int) and not isinstance(v, bool) and (v == -1 or v >= 1),
                "-1 or an integer >= 1 (-1: the run's num_threads)")
        return cls(str(m.mapper), m.max_error, m.min_num_matches, m.min_model_size, m.attempts, str(fallback),
                   m.init_min_tri_angle, None if matcher is None else str(matcher), int(least), int(cap), scales,
                   None if complete is None else int(complete), int(threads))

    def threads(self, run_threads: int) -> int:
        """The mappers' COLMAP threads (incremental and global), given the run's `num_threads`."""
        return int(run_threads) if self.num_threads == -1 else self.num_threads

    def max_error_px(self, r: float) -> float:
        """The mapper's reprojection threshold for keypoints of quantization cell `r`."""
        return pixel_threshold(self.max_error, r, "mapping.max_error")
