"""The cameras of a run: how they are built (shared or per image, focal priors from EXIF), whether
bundle adjustment refines their radial distortion and principal points, and warnings about
implausible focal lengths."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..data.images import focal_px_from_exif, read_exif_focal
from ..geometry import Camera

CAMERA_MODES = ("auto", "single", "per_image")
DISTORTION_MODES = ("auto", "refine", "fixed")


def build_cameras(camera: "CameraSettings", images):
    """COLMAP cameras and the camera of each image.

    Unknown intrinsics (default): SIMPLE_RADIAL, focal from EXIF when present, else
    `camera.focal_prior_factor * max(W, H)` (COLMAP's default prior, 1.2), principal point at the
    image centre, k = 0; refined by bundle adjustment. `camera.mode=single` shares one camera among
    images of the same size, `per_image` gives each its own, `auto` is `single` when every image has
    the same size and EXIF camera make/model (or none), else `per_image`.
    `camera.known_intrinsics=true`: PINHOLE from the scene folder's intrins/, kept fixed.
    Returns (cameras: id -> (Camera, has_prior_focal), image_camera: name -> id, focal_sources).
    """
    mode = camera.mode
    exif = {} if camera.known_intrinsics else {n: read_exif_focal(images.paths[n]) or {} for n in images.names}
    if mode == "auto":
        bodies = {(images.sizes[n], exif.get(n, {}).get("make"), exif.get(n, {}).get("model"))
                  for n in images.names}
        mode = "single" if len(bodies) == 1 else "per_image"
    cameras: dict[int, tuple[Camera, bool]] = {}
    image_camera: dict[str, int] = {}
    sources = {"exif": 0, "prior": 0, "known": 0}
    shared: dict[tuple, int] = {}
    for name in images.names:
        w, h = images.sizes[name]
        if camera.known_intrinsics:
            K = images.intrinsics[name]
            cam, prior = Camera.from_K(K, w, h), True
            sources["known"] += 1
            key = (w, h, tuple(np.round(K.ravel(), 6))) if mode == "single" else name
        else:
            f = focal_px_from_exif(exif[name] or None, w, h)
            prior = f is not None
            sources["exif" if prior else "prior"] += 1
            if f is None:
                f = camera.focal_prior_factor * max(w, h)
            cam = Camera("SIMPLE_RADIAL", w, h, np.array([f, (w - 1) / 2, (h - 1) / 2, 0.0]))
            key = (w, h) if mode == "single" else name
        if key not in shared:
            shared[key] = len(cameras) + 1
            cameras[shared[key]] = (cam, prior)
        image_camera[name] = shared[key]
    return cameras, image_camera, {"mode": mode, **sources}


def distortion_mode(camera: "CameraSettings") -> str:
    """`camera.distortion`, or `known` with `camera.known_intrinsics` (cameras held as given)."""
    return "known" if camera.known_intrinsics else camera.distortion


def distortion_choice(camera: "CameraSettings", observations, stage: str = "refinement",
                      quantized: bool = True) -> dict:
    """Whether a stage's bundle adjustments refine the cameras' radial distortion k
    (`camera.distortion`), from `observations` (`(xy, W, H)` per image): before mapping the
    verified matches' keypoints (`colmap.verified_observations`), before refinement the coarse
    model's tracks (`colmap.model_observations`).

    `auto` refines k when at least a share of the observations lie in the outer image
    (`colmap.outer_fraction`) — `camera.distortion_min_outer` in refinement,
    `camera.distortion_min_outer_mapping` in mapping (`stage`) — else sets it to 0 and holds it
    there. Near the centre k and the focal length move points alike: on temple_sparse, an object
    in the middle of the frame (3 % of the model's observations outer, 7 % of the verified matches),
    a free k ran from -0.04 to -0.68 during refinement and the focal error grew from 1.3 % to 7.7 %.
    In mapping, `auto` holds k only for keypoints snapped to a grid (`quantized`), whose +-r/2
    noise swamps a distortion signal; raw keypoints (SIFT, ALIKED) keep COLMAP's free k, whose
    check on implausible camera parameters rejects wrong registrations (ALIKED on temple with k
    held: 16/16 images registered, most of them wrong). Mapping's bar is the lower one: holding k
    in mapping took temple's refined focal error from 5.1 % to 3.6 %, but cost the synthetic
    texture-poor scene (16 % of its verified matches outer) pose accuracy, AUC@5 32.6 -> 20.0 on
    average over four seeds. `fixed` always holds k at 0, `refine` always refines it (COLMAP's
    behaviour).
    """
    from .colmap import outer_fraction

    bars = {"mapping": camera.distortion_min_outer_mapping, "refinement": camera.distortion_min_outer}
    if stage not in bars:
        raise ValueError(f"stage={stage!r} is not mapping or refinement")
    frac = outer_fraction(observations)
    mode = distortion_mode(camera)
    if mode == "auto":
        refined = not quantized or (frac is not None and frac >= float(bars[stage]))
    else:
        refined = mode == "refine"
    return {"refined": bool(refined), "outer_fraction": None if frac is None else round(frac, 4)}


def focal_warnings(rec, plausible_ratio) -> list[str]:
    """Cameras whose refined focal length is implausible for their image size.

    A focal below `plausible_ratio[0] * max(W, H)` (a field of view wider than ~127 deg for 0.25) or
    above `plausible_ratio[1] * max(W, H)` (narrower than ~10 deg for 6) usually means the model
    collapsed (e.g. matches on a uniform background) or ran away (a weakly constrained camera).
    """
    from .colmap import camera_from_colmap

    lo, hi = (float(v) for v in plausible_ratio)
    out = []
    for cid, c in sorted(rec.cameras.items()):
        cam = camera_from_colmap(c)
        ratio = float(cam.focal.max()) / max(cam.width, cam.height)
        if not lo <= ratio <= hi:
            out.append(f"camera {cid} ({cam.width}x{cam.height}): refined focal {float(cam.focal.max()):.1f} px "
                       f"is {ratio:.2f} x the longest image side, outside camera.plausible_focal_ratio="
                       f"[{lo}, {hi}]; the model is likely wrong"
                       + (" unless the lens is that long (a field of view under "
                          f"{2 * np.degrees(np.arctan(0.5 / ratio)):.1f} deg): the evidence checks say "
                          f"whether the tracks determine it" if ratio > hi else ""))
    return out


PRINCIPAL_POINT_MODES = ("auto", "refine", "fixed")


@dataclass(frozen=True)
class PrincipalPointSettings:
    """`camera.principal_point*`, checked."""

    mode: str  # one of PRINCIPAL_POINT_MODES
    min_shift: float = 0.015
    min_shift_px: float = 4.0
    min_significance: float = 10.0
    max_shift: float = 0.1
    min_effect: float = 0.25

    @classmethod
    def from_config(cls, camera) -> "PrincipalPointSettings":
        from .options import require

        values = {"principal_point": camera.get("principal_point", "fixed"),
                  "principal_point_min_shift": camera.get("principal_point_min_shift", 0.015),
                  "principal_point_min_shift_px": camera.get("principal_point_min_shift_px", 4.0),
                  "principal_point_min_significance": camera.get("principal_point_min_significance", 10.0),
                  "principal_point_max_shift": camera.get("principal_point_max_shift", 0.1),
                  "principal_point_min_effect": camera.get("principal_point_min_effect", 0.25)}
        require(values["principal_point"], "camera.principal_point", lambda v: v in PRINCIPAL_POINT_MODES,
                f"one of {', '.join(PRINCIPAL_POINT_MODES)}", number=False)
        for key in ("principal_point_min_shift", "principal_point_max_shift"):
            require(values[key], f"camera.{key}", lambda v: 0 <= v < 0.5,
                    "a fraction of the longest image side in [0, 0.5)")
        require(values["principal_point_min_significance"], "camera.principal_point_min_significance",
                lambda v: v >= 0, "a number of standard deviations >= 0")
        require(values["principal_point_min_shift_px"], "camera.principal_point_min_shift_px", lambda v: v >= 0,
                "a number of pixels >= 0")
        require(values["principal_point_min_effect"], "camera.principal_point_min_effect", lambda v: v > 0,
                "a number > 0 (noise standard deviations per image coordinate)")
        return cls(str(values["principal_point"]), float(values["principal_point_min_shift"]),
                   float(values["principal_point_min_shift_px"]), float(values["principal_point_min_significance"]),
                   float(values["principal_point_max_shift"]), float(values["principal_point_min_effect"]))


@dataclass(frozen=True)
class CameraSettings:
    """`camera`, checked: how the cameras are built (`build_cameras`), whether bundle adjustment
    refines their distortion (`distortion_choice`) and principal points (`principal_point`), and the
    focal lengths that are plausible (`focal_warnings`)."""

    mode: str  # one of CAMERA_MODES
    known_intrinsics: bool
    focal_prior_factor: float
    plausible_focal_ratio: tuple[float, float]
    distortion: str  # one of DISTORTION_MODES
    distortion_min_outer: float
    distortion_min_outer_mapping: float
    principal_point: PrincipalPointSettings

    @classmethod
    def from_config(cls, camera) -> "CameraSettings":
        from .options import require

        require(camera.mode, "camera.mode", lambda v: v in CAMERA_MODES, f"one of {', '.join(CAMERA_MODES)}",
                number=False)
        require(camera.known_intrinsics, "camera.known_intrinsics", lambda v: isinstance(v, bool), "true or false",
                number=False)
        require(camera.focal_prior_factor, "camera.focal_prior_factor", lambda v: v > 0,
                "a number > 0 (focal = factor x the longest image side)")
        ratio = camera.plausible_focal_ratio
        require(ratio, "camera.plausible_focal_ratio",
                lambda v: len(v) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
                and 0 <= v[0] < v[1], "a pair [low, high] of focal / longest side ratios, 0 <= low < high",
                number=False)
        require(camera.distortion, "camera.distortion", lambda v: v in DISTORTION_MODES,
                f"one of {', '.join(DISTORTION_MODES)}", number=False)
        for key in ("distortion_min_outer", "distortion_min_outer_mapping"):
            require(camera[key], f"camera.{key}", lambda v: 0 <= v <= 1, "a number in [0, 1]")
        return cls(str(camera.mode), bool(camera.known_intrinsics), float(camera.focal_prior_factor),
                   (float(ratio[0]), float(ratio[1])), str(camera.distortion), float(camera.distortion_min_outer),
                   float(camera.distortion_min_outer_mapping), PrincipalPointSettings.from_config(camera))


def principal_point_choice(rec, settings: PrincipalPointSettings, refine_distortion: bool = True,
                           max_iterations: int = 100, function_tolerance: float = 1e-6, num_threads: int = -1) -> dict:
    """Whether a refinement iteration's bundle adjustments refine the principal points.

    Cameras start with the principal point at the image centre; cropped or decentred images have
    it elsewhere (temple_sparse: 17 / 7 px off on 640x480), and once the tracks are sub-pixel a
    held principal point costs pose accuracy (temple's refined AUC@1/3/5 14.0 / 63.8 / 77.9 held,
    44.6 / 80.9 / 88.2 refined). Freed where it is near the centre, it costs as much: the embedded
    textured scene (centred) went from AUC@1 86.4 to 72.1, its principal point pulled 2.8 px
    (0.4 % of the side, 4 standard deviations: a systematic error the covariance does not see).

    (On the same scene at 320x240 the pull was 3.4 px after the first refinement iteration and
    1.5 px after the second: the tracks are best in the last iteration. On lund_door, whose
    pseudo-ground-truth cameras are centred, it was 18.3 px on 1936 (0.94 % of the side, 28
    standard deviations) and freeing it took AUC@1 from 95.5 to 85.4; temple's moves 13.5 px on
    640, 2.1 %, and freeing it took AUC@1 from 14.0 to 42.2.)

    So `auto`, in the last refinement iteration, solves the bundle adjustment once with the
    principal points free (`colmap.principal_point_evidence`) and refines them when every
    camera's moves clearly off the centre: by at least `min_shift_px`, by at least
    `min_significance` standard deviations on one axis, by at most `max_shift` x the side (beyond,
    a camera running away, not a decentred one), and either by at least `min_shift` x the longest
    image side or with an `effect` of at least `min_effect`.

    The effect (`colmap.principal_point_evidence`) is the shift's Mahalanobis length over
    sqrt(2 x observations): the systematic residual per image coordinate the free principal point
    explains, in noise standard deviations. Significance alone grows with the number of
    observations, so a small systematic pull of a well-observed centred camera is as significant
    as a real offset (lund_door: 0.9 % of the side at 28 standard deviations); the effect does not
    grow. On the hard-scene benchmark's renders a real 7 px offset on 640 (decentred_small, 1.1 %)
    has an effect of 0.55 and the 14.6 px one 0.44, while the centred textured scene's pull (3.8 px)
    has 0.11. `refine` always refines, `fixed` never (COLMAP's behaviour).
    """
    from .colmap import principal_point_evidence

    out: dict = {"mode": settings.mode}
    if settings.mode != "auto":
        out["refined"] = settings.mode == "refine"
        return out
    cameras = principal_point_evidence(rec, max_iterations, num_threads, refine_distortion, function_tolerance)
    held = []
    for cid, e in cameras.items():
        cam = rec.cameras[cid]
        side = max(cam.width, cam.height)
        shift = float(np.hypot(*e["shift_px"]))
        significance = max(abs(d) / max(sd, 1e-9) for d, sd in zip(e["shift_px"], e["sigma_px"]))
        e["significance"] = significance
        if shift < settings.min_shift_px:
            held.append(f"camera {cid}: shift {shift:.1f} px < {settings.min_shift_px:g} px")
        elif shift < settings.min_shift * side and e["effect"] < settings.min_effect:
            held.append(f"camera {cid}: shift {shift:.1f} px < {settings.min_shift:g} x {side} and its effect "
                        f"{e['effect']:.3f} < {settings.min_effect:g}")
        elif significance < settings.min_significance:
            held.append(f"camera {cid}: shift {shift:.1f} px is {significance:.1f} < {settings.min_significance:g} "
                        "standard deviations")
        elif shift > settings.max_shift * side:
            held.append(f"camera {cid}: shift {shift:.1f} px > {settings.max_shift:g} x {side}")
    out["refined"] = bool(cameras) and not held
    out["cameras"] = {int(c): {"shift_px": [round(v, 3) for v in e["shift_px"]],
                               "sigma_px": [round(v, 3) for v in e["sigma_px"]],
                               "significance": round(e["significance"], 2), "observations": e["observations"],
                               "mahalanobis": round(e["mahalanobis"], 2), "effect": round(e["effect"], 4)}
                      for c, e in cameras.items()}
    if not cameras:
        out["why"] = "the covariance of the free principal points could not be estimated"
    elif held:
        out["why"] = "; ".join(held[:3])
    return out
