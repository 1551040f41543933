"""Checks of a final model against the evidence it was built from, so that a wrong model is not
reported as a success (`summary.json` `evidence` and `warnings`, the console, the report).

- **Verified pairs the model explains.** Every verified pair of registered images had its inlier
  matches fit one two-view geometry; a right model's poses and cameras explain most of them (the
  Sampson distance of each match to the model's epipolar geometry within a few pixels). Wrong
  pairs that passed verification (a symmetric object's far side) and a model built on them
  disagree with the rest. Weighted by inliers: a wrong model can still explain most pairs when the
  pairs it leaves out are few but strong (the low-textured ring seed 5: 77 % of its pairs, holding
  87 % of their inlier matches, with six of its 16 views turned 90 deg), while a right one leaves out
  only weak, wrong pairs (97-100 %). And image by image: each registered image's strongest
  verified pair (the most inlier matches, with another registered image) is the pair most likely
  right; a model that does not explain it is broken at that image (the low-textured ring seed 0 drawn
  with seeds 1 and 2: 95 % of the inliers explained, but not the 95 of views 014-015, the ring
  turned there by 84-99 deg). Right models of the development scenes and the hard benchmark explain
  every image's strongest pair.
- **Observations per image.** A right model of the development scenes has 439 (temple_sparse) to
  6,074 (lund_door) observations per registered image, the embedded textured scene 512; the
  embedded texture-poor scene's model, whose focal is 17 % off, 44.
- **Points per image.** An image of the model resting on fewer than 15 of its points is not
  fixed by them. The incremental mapper registers an image on 30 2D-3D inliers or more; the global
  mapper places every image of the pair graph, whatever its tracks. On the hard benchmark the
  images below 15 are 8-127 deg off (shiny 1 and 5 points, ring seed 5 4 and 10, seed 7 10 and
  13); right models of the development scenes have 216 or more.
- **The focal length the tracks determine.** The covariance of the final bundle adjustment says
  how well the tracks fix each camera's focal length. A long lens (a focal of several times the
  image side) images nearly affinely: focal length and distance trade against each other and
  the poses rotate with them, so the solution is one of many that fit as well (the issue's
  long-lens scene: every pose 23 deg off, focal 76 % off, reprojection errors as small as on a
  right model). Where the covariance cannot be estimated at all (a rank-deficient problem: the
  hard benchmark's long lens, 10 x the side, with quantized tracks), nothing shows the focal is
  determined, and the run says so too.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class CheckSettings:
    """`checks`, checked."""

    focal_max_rel_sigma: float = 0.05
    pair_max_error_px: float = 8.0
    pair_min_explained: float = 0.5
    min_explained_pairs: float = 0.7
    min_observations_per_image: int = 100
    min_explained_inliers: float = 0.95
    min_image_points: int = 15
    strongest_pairs: bool = True

    @classmethod
    def from_config(cls, c) -> "CheckSettings":
        from .options import require

        def get(key, default):
            return c.get(key, default) if c is not None else default

        require(get("focal_max_rel_sigma", 0.05), "checks.focal_max_rel_sigma", lambda v: v > 0,
                "a fraction of the focal length > 0")
        require(get("pair_max_error_px", 8.0), "checks.pair_max_error_px", lambda v: v > 0, "a number of pixels > 0")
        for key, default in (("pair_min_explained", 0.5), ("min_explained_pairs", 0.7),
                             ("min_explained_inliers", 0.95)):
            require(get(key, default), f"checks.{key}", lambda v: 0 <= v <= 1, "a fraction in [0, 1]")
        for key, default in (("min_observations_per_image", 100), ("min_image_points", 15)):
            require(get(key, default), f"checks.{key}", lambda v: isinstance(v, int) and v >= 0, "an integer >= 0")
        require(get("strongest_pairs", True), "checks.strongest_pairs", lambda v: isinstance(v, bool),
                "true or false", number=False)
        return cls(float(get("focal_max_rel_sigma", 0.05)), float(get("pair_max_error_px", 8.0)),
                   float(get("pair_min_explained", 0.5)), float(get("min_explained_pairs", 0.7)),
                   int(get("min_observations_per_image", 100)), float(get("min_explained_inliers", 0.95)),
                   int(get("min_image_points", 15)), bool(get("strongest_pairs", True)))


def essential_matrix(R, t) -> np.ndarray | None:
    """E = [t]x R of the relative pose (R, t) of camera 1 from camera 0 (x1^T E x0 = 0), with t
    scaled to unit length; None without a baseline."""
    t = np.asarray(t, np.float64)
    norm = float(np.linalg.norm(t))
    if norm < 1e-12:
        return None
    tx, ty, tz = t / norm
    return np.array([[0, -tz, ty], [tz, 0, -tx], [-ty, tx, 0]]) @ np.asarray(R, np.float64)


def sampson_px(E: np.ndarray, x1: np.ndarray, x2: np.ndarray, focal: float) -> np.ndarray:
    """Sampson distances of normalised correspondences `x1, x2 (N, 2)` to essential matrix `E`,
    in pixels of a camera of focal length `focal`."""
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    h2 = np.concatenate([x2, np.ones((len(x2), 1))], 1)
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    num = np.einsum("ij,ij->i", h2, Ex1) ** 2
    den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300)) * focal


def verified_pair_agreement(rec, db_path: str | Path, max_error_px: float = 8.0,
                            min_explained: float = 0.5) -> dict:
    """For every verified pair of the database whose two images the model registered: the share
    of its inlier matches within `max_error_px` (Sampson) of the model's epipolar geometry. A pair
    is explained when that share is at least `min_explained`. Returns the counts, the explained
    share of pairs and the share of all those pairs' inlier matches that lie in explained pairs
    (None without such pairs), the worst pairs by name, and the images whose strongest pair (most
    inliers; the first by name on a tie) is not explained (`strongest_unexplained`)."""
    from .colmap import verified_pair_geometry

    rows = [(a, b, len(x0), float(np.mean(sampson_px(E, x0, x1, focal) <= max_error_px)))
            for a, b, E, x0, x1, focal in verified_pair_geometry(rec, db_path)]
    explained = [r for r in rows if r[3] >= min_explained]
    worst = sorted(rows, key=lambda r: r[3])[:5]
    inliers = sum(r[2] for r in rows)
    strongest: dict[str, tuple] = {}
    for row in sorted(rows, key=lambda r: (-r[2], r[0], r[1])):
        for image in row[:2]:
            strongest.setdefault(image, row)
    broken = [{"image": image, "pair": [a, b], "inliers": n, "explained": round(f, 3)}
              for image, (a, b, n, f) in sorted(strongest.items()) if f < min_explained]
    return {"pairs": len(rows), "explained_pairs": len(explained),
            "explained_share": round(len(explained) / len(rows), 4) if rows else None,
            "explained_inlier_share": round(sum(r[2] for r in explained) / inliers, 4) if inliers else None,
            "max_error_px": max_error_px, "min_explained": min_explained,
            "least_explained": [{"pair": [a, b], "inliers": n, "explained": round(f, 3)} for a, b, n, f in worst],
            "strongest_unexplained": broken}


def focal_determination(rec, refine_principal_point: bool = False, refine_distortion: bool = True,
                        num_threads: int = -1) -> dict[int, dict]:
    """Per camera: its focal length and the relative standard deviation the tracks leave it
    (`colmap.camera_covariances` of the final model, with the principal point and k as the final
    bundle adjustments had them); None where the covariance cannot be estimated."""
    from .colmap import camera_covariances, parameter_sigma

    _, covs = camera_covariances(rec, refine_principal_point, refine_distortion, num_threads=num_threads)
    out = {}
    for cid in rec.cameras:
        cam = rec.cameras[cid]
        f_idx = list(cam.focal_length_idxs())
        focal = float(np.mean(np.asarray(cam.params)[f_idx]))
        e = covs.get(int(cid))
        rel = None if e is None else float(np.max(parameter_sigma(e, f_idx)) / focal)
        out[int(cid)] = {"focal_px": round(focal, 2), "rel_sigma": None if rel is None else round(rel, 5),
                         "observations": None if e is None else e["observations"]}
    return out


def images_on_few_points(rec, min_points: int) -> list[tuple[int, str]]:
    """`(points, name)` of the registered images resting on fewer than `min_points` of the model's
    points (`checks.min_image_points`), fewest first."""
    return sorted((rec.images[i].num_points3D, rec.images[i].name) for i in rec.reg_image_ids()
                  if rec.images[i].num_points3D < min_points)


def model_evidence(rec, db_path, settings: CheckSettings, intrinsics_known: bool = False,
                   refine_principal_point: bool = False, refine_distortion: bool = True,
                   num_threads: int = -1) -> tuple[dict, list[str]]:
    """The checks of a final model (see the module docstring) and a warning for each one it
    fails, naming what was checked and the numbers."""
    evidence: dict = {}
    warnings: list[str] = []
    registered = rec.num_reg_images()
    per_image = rec.compute_num_observations() / max(registered, 1)
    evidence["observations_per_image"] = round(per_image, 1)
    if registered and per_image < settings.min_observations_per_image:
        warnings.append(f"the model has only {per_image:.0f} observations per registered image ({rec.num_points3D()} "
                        f"points over {registered} images; checks.min_observations_per_image="
                        f"{settings.min_observations_per_image}): too little evidence to fix each camera's pose and "
                        f"intrinsics reliably (a texture-poor scene?)")
    weak = images_on_few_points(rec, settings.min_image_points)
    evidence["images_below_min_points"] = [{"image": n, "points": int(c)} for c, n in weak]
    if weak:
        named = ", ".join(f"{n} ({c})" for c, n in weak[:5]) + (f" and {len(weak) - 5} more" if len(weak) > 5 else "")
        warnings.append(f"{len(weak)} registered image(s) rest on fewer than {settings.min_image_points} of the "
                        f"model's points (checks.min_image_points): {named}; so few points do not fix a pose (the "
                        f"global mapper places an image by its pairs alone): these poses and the model's shape "
                        f"around them may be wrong")
    if db_path is not None and Path(str(db_path)).is_file():
        pairs = verified_pair_agreement(rec, db_path, settings.pair_max_error_px, settings.pair_min_explained)
        evidence["verified_pairs"] = pairs
        share, weighted = pairs["explained_share"], pairs["explained_inlier_share"]
        broken = pairs["strongest_unexplained"] if settings.strongest_pairs else []
        if share is not None and (share < settings.min_explained_pairs
                                  or weighted < settings.min_explained_inliers or broken):
            worst = ", ".join(f"({w['pair'][0]}, {w['pair'][1]}) {100 * w['explained']:.0f} %"
                              for w in pairs["least_explained"][:3])
            bars = []
            if share < settings.min_explained_pairs:
                bars.append(f"below checks.min_explained_pairs={settings.min_explained_pairs:g}")
            if weighted < settings.min_explained_inliers:
                bars.append(f"below checks.min_explained_inliers={settings.min_explained_inliers:g}")
            if broken:
                named = ", ".join(f"{b['image']} (with {b['pair'][1] if b['pair'][0] == b['image'] else b['pair'][0]}, "
                                  f"{b['inliers']} inliers, {100 * b['explained']:.0f} % explained)" for b in broken[:4])
                more = f" and {len(broken) - 4} more" if len(broken) > 4 else ""
                bars.append(f"the strongest pair of {len(broken)} image(s) unexplained (checks.strongest_pairs): "
                            f"{named}{more}")
            warnings.append(f"the model explains only {pairs['explained_pairs']} of the {pairs['pairs']} verified pairs "
                            f"of its images ({100 * share:.0f} %, holding {100 * weighted:.0f} % of their inlier "
                            f"matches; {'; '.join(bars)}: a pair is explained when "
                            f"{100 * settings.pair_min_explained:.0f} % of its inlier matches lie within "
                            f"{settings.pair_max_error_px:g} px of the model's epipolar geometry; least explained: "
                            f"{worst}); wrong pairs (a symmetric or repetitive scene) may have built a wrong model, or "
                            f"a part of it turned against the rest")
    if not intrinsics_known:
        focal = focal_determination(rec, refine_principal_point, refine_distortion, num_threads)
        evidence["focal"] = focal
        seen = {rec.images[i].camera_id for i in rec.reg_image_ids()}
        for cid, f in sorted(focal.items()):
            cam = rec.cameras[cid]
            value = f"{f['focal_px']:.0f} px ({f['focal_px'] / max(cam.width, cam.height):.2f} x the longest side)"
            if f["rel_sigma"] is None and cid in seen:
                why = (f"the covariance of the final bundle adjustment cannot be estimated (its problem is "
                       f"rank-deficient: poses, points and intrinsics together are not fixed by the tracks), so "
                       f"nothing shows that its focal length {value} is determined")
            elif f["rel_sigma"] is not None and f["rel_sigma"] > settings.focal_max_rel_sigma:
                why = (f"the tracks do not determine its focal length {value}: standard deviation "
                       f"{100 * f['rel_sigma']:.1f} % > checks.focal_max_rel_sigma="
                       f"{100 * settings.focal_max_rel_sigma:g} %")
            else:
                continue
            warnings.append(f"camera {cid} ({cam.width}x{cam.height}): {why}; with a long lens or little depth "
                            f"variation focal and poses trade against each other, so poses may be wrong too: give "
                            f"the intrinsics (camera.known_intrinsics=true) or more views with wider baselines")
    return evidence, warnings
