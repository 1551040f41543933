"""How right a model's own feature tracks are, against ground-truth depth (synthetic scenes).

Pose AUC says how good the cameras came out; it does not say why. Where depth maps exist (the
synthetic scenes' ``depths/<stem>.h5``), every track of a model can be checked directly: its
reference observation (the view of median depth / focal, as refinement picks it) is back-projected
with the true depth and pose and projected into the track's other views; the distance of each
query observation to that projection is its error. A query is left out where the true point is
hidden in its view (the projected depth disagrees with that view's depth map by more than 1 %) or
where the reference lies on a depth discontinuity (its 4 x 4 depth neighbourhood spans more than
2 %). Errors are in the stored image's pixels.

An error above `WRONG_PX` (12 px) is a wrong match: r = 8 snapping moves each of the two
observations by at most 4 sqrt(2) ~ 5.7 px, so a right match is never that far off.

Where only true cameras exist (any scene folder with ``poses/`` and ``intrins/``),
`true_camera_reprojection` measures how well a model's tracks agree with them: each track is
triangulated (DLT) with the true cameras and its observations' reprojection errors are taken — the
real-track benchmark's `all_perturbed` consistency, on the model's own tracks.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

WRONG_PX = 12.0
_DEPTH_SPREAD = 0.02  # reference depth neighbourhood: max / min above 1 + this is a discontinuity
_VISIBLE_TOLERANCE = 0.01  # relative depth disagreement that marks a query's true point hidden


def _depth_and_smooth(depth: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear depth at `xy (N, 2)` and whether its 4 x 4 neighbourhood is valid and smooth."""
    from ..data.synthetic import depth_at

    z = depth_at(depth, xy)
    h, w = depth.shape
    x0 = np.clip(np.floor(xy[:, 0]).astype(int), 1, w - 3)
    y0 = np.clip(np.floor(xy[:, 1]).astype(int), 1, h - 3)
    block = np.stack([depth[y0 + a, x0 + b] for a in (-1, 0, 1, 2) for b in (-1, 0, 1, 2)], 1)
    lo, hi = block.min(1), block.max(1)
    smooth = (lo > 0) & (hi <= lo * (1 + _DEPTH_SPREAD)) & (z > 0)
    return z, smooth


def _by_image(image_id: np.ndarray, names: dict, cams: dict):
    """(image name, indices of `image_id` in that image) for every image with a camera in `cams`."""
    for iid in np.unique(image_id):
        n = names.get(int(iid))
        if n in cams:
            yield n, np.flatnonzero(image_id == iid)


def _true_points(image_id: np.ndarray, xy: np.ndarray, names: dict, cams: dict, poses: dict,
                 depths: dict) -> np.ndarray:
    """World points `(N, 3)` of observations `xy` of images `image_id` (COLMAP ids, `names` their
    image names) lifted through their image's true depth; NaN where the depth is not smooth there
    or the image has no camera in `cams`."""
    world = np.full((len(xy), 3), np.nan)
    for n, sel in _by_image(image_id, names, cams):
        z, smooth = _depth_and_smooth(depths[n], xy[sel])
        pts = poses[n].inv().transform(cams[n].unproject(xy[sel], np.where(smooth, z, 1.0)))
        world[sel] = np.where(smooth[:, None], pts, np.nan)
    return world


def _true_projections(image_id: np.ndarray, world: np.ndarray, names: dict, cams: dict, poses: dict,
                      depths: dict) -> np.ndarray:
    """The projections `(N, 2)` of points `world` into the images `image_id`; NaN where the point is
    unknown, behind the camera or hidden there (its depth disagrees with the true depth map)."""
    uv_all = np.full((len(world), 2), np.nan)
    for n, sel in _by_image(image_id, names, cams):
        pc = poses[n].transform(np.nan_to_num(world[sel]))
        uv, front = cams[n].project(pc)
        z = _depth_and_smooth(depths[n], np.nan_to_num(uv))[0]
        seen = (np.isfinite(world[sel]).all(1) & front & (z > 0)
                & (np.abs(z - pc[:, 2]) < _VISIBLE_TOLERANCE * pc[:, 2]))
        uv_all[sel] = np.where(seen[:, None], uv, np.nan)
    return uv_all


def observation_ground_truth(rec, poses: dict, intrinsics: dict, depths: dict[str, np.ndarray]):
    """`(observations, gt)`: `dfsfm.sfm.colmap.track_observations(rec)` of reconstruction `rec`
    (pycolmap) and the true location `(N, 2)` of each query observation (the projection of its
    reference's true 3D point); NaN for references and for queries without a ground truth.
    `poses`, `intrinsics`, `depths`: image name -> true cam_from_world `Pose`, (3, 3) K, z-depth map."""
    from ..geometry import Camera
    from ..sfm import colmap
    from ..sfm.refinement import select_references, track_starts

    obs = colmap.track_observations(rec)
    gt = np.full((len(obs.xy), 2), np.nan)
    if len(obs.xy) == 0:
        return obs, gt
    starts = track_starts(obs.point_id)
    refs = select_references(obs.depth / obs.focal, starts, "median")
    track = np.repeat(np.arange(len(refs)), np.diff(starts))
    names = {int(i): rec.images[i].name for i in rec.images}
    cams = {n: Camera.from_K(intrinsics[n], *depths[n].shape[::-1]) for n in names.values()}
    world = _true_points(obs.image_id[refs], obs.xy[refs], names, cams, poses, depths)
    gt = _true_projections(obs.image_id, world[track], names, cams, poses, depths)
    gt[refs] = np.nan
    return obs, gt


def observation_errors(rec, poses: dict, intrinsics: dict, depths: dict[str, np.ndarray]) -> np.ndarray:
    """Error `(N,)` in pixels of every observation of `rec` to `observation_ground_truth`, in the
    order of `track_observations`; NaN for references and for queries without a ground truth."""
    obs, gt = observation_ground_truth(rec, poses, intrinsics, depths)
    return np.linalg.norm(obs.xy - gt, axis=1)


def true_camera_reprojection(rec, poses: dict, intrinsics: dict) -> np.ndarray:
    """Reprojection error `(N,)` (px) of every observation of `rec`, in the order of
    `track_observations`, after triangulating its track with the true cameras K [R | t]."""
    from ..geometry.triangulation import track_reprojection_errors
    from ..sfm import colmap
    from ..sfm.refinement import track_starts

    obs = colmap.track_observations(rec)
    if len(obs.xy) == 0:
        return np.zeros(0)
    P = {}
    for iid in np.unique(obs.image_id):
        n = rec.images[int(iid)].name
        P[int(iid)] = np.asarray(intrinsics[n], np.float64) @ poses[n].matrix34()
    return track_reprojection_errors(np.stack([P[int(i)] for i in obs.image_id]), obs.xy,
                                     track_starts(obs.point_id))


def reprojection_stats(err: np.ndarray) -> dict:
    """Observations, median px and fractions within 0.5 / 1 px of `true_camera_reprojection`."""
    e = err[np.isfinite(err)]
    if len(e) == 0:
        return {"observations": 0, "median_px": None, "within_0.5px": None, "within_1px": None}
    return {"observations": int(len(e)), "median_px": float(np.median(e)),
            "within_0.5px": float((e < 0.5).mean()), "within_1px": float((e < 1).mean())}


def observation_stats(err: np.ndarray) -> dict:
    """Summary of `observation_errors`: queries with a ground truth, median px, fractions within
    1 / 2 px and wrong (beyond `WRONG_PX`); the median and 1 / 2 px fractions over the right ones."""
    e = err[np.isfinite(err)]
    if len(e) == 0:
        return {"queries": 0, "wrong": None, "median_px": None, "within_1px": None, "within_2px": None}
    right = e[e <= WRONG_PX]
    out = {"queries": int(len(e)), "wrong": float((e > WRONG_PX).mean())}
    if len(right):
        out.update(median_px=float(np.median(right)), within_1px=float((right < 1).mean()),
                   within_2px=float((right < 2).mean()))
    else:
        out.update(median_px=None, within_1px=None, within_2px=None)
    return out


def read_depths(depth_paths: dict[str, Path]) -> dict[str, np.ndarray]:
    """The z-depth maps of `depth_paths` (image name -> ``.h5``)."""
    from ..data.synthetic import read_depth_h5

    return {n: read_depth_h5(p) for n, p in depth_paths.items()}


def model_track_checks(model_dir: str | Path, poses: dict, intrinsics: dict,
                       depths: dict[str, np.ndarray] | None = None) -> dict:
    """The COLMAP model in `model_dir` against the truth: `true_camera_reprojection` ->
    `reprojection_stats`, and with `depths` (image name -> z-depth map) `observation_errors` ->
    `observation_stats` under "observations"."""
    from ..sfm import colmap

    rec = colmap.read_reconstruction(model_dir)
    out = {"true_camera_reprojection": reprojection_stats(true_camera_reprojection(rec, poses, intrinsics))}
    if depths is not None:
        out["observations"] = observation_stats(observation_errors(rec, poses, intrinsics, depths))
    return out


SIGMA_QUANTILES = (0.0, 0.5, 0.75, 0.9, 0.95, 1.0)


def uncertainty_checks(run_dir: str | Path, poses: dict, intrinsics: dict, depths: dict[str, np.ndarray],
                       quantiles=SIGMA_QUANTILES) -> list[dict]:
    """The refiner's uncertainty (`<run_dir>/uncertainty.h5`) against the true error of each refined
    query observation: per iteration, the queries binned by their sigma's `quantiles`, with the
    median true error and the shares beyond 2 and 5 px in each bin. The truth of a query is the
    projection of its track reference's true 3D point (the reference's location lifted through its
    true depth), as in `observation_ground_truth`. [] without the file."""
    from ..data.colmap_model import from_colmap_xy
    from ..geometry import Camera
    from ..sfm import colmap
    from ..sfm.uncertainty import FILE, read_uncertainty

    path = Path(run_dir) / FILE
    if not path.is_file():
        return []
    rec = colmap.read_reconstruction(Path(run_dir) / "coarse")  # image ids are kept through the iterations
    names = {int(i): rec.images[i].name for i in rec.images}
    cams = {n: Camera.from_K(intrinsics[n], *depths[n].shape[::-1]) for n in names.values() if n in depths}
    out = []
    for it, u in sorted(read_uncertainty(path).items()):
        xy = from_colmap_xy(np.asarray(u["xy"], np.float64))
        ref, pid, iid, sigma = u["reference"], u["point3D_id"], u["image_id"], np.asarray(u["sigma_px"], np.float64)
        ref_of = {}
        for k in np.flatnonzero(ref):
            ref_of.setdefault(int(pid[k]), int(k))
        queries = np.flatnonzero(~ref & np.isfinite(sigma))
        r = np.array([ref_of.get(int(pid[k]), -1) for k in queries], int)
        queries, r = queries[r >= 0], r[r >= 0]
        refs, track = np.unique(r, return_inverse=True)  # each reference lifted once
        world = _true_points(iid[refs], xy[refs], names, cams, poses, depths)
        err = np.full(len(xy), np.nan)
        truth = _true_projections(iid[queries], world[track], names, cams, poses, depths)
        err[queries] = np.linalg.norm(truth - xy[queries], axis=1)
        ok = np.isfinite(err) & np.isfinite(sigma)
        if not ok.any():
            continue
        edges = np.quantile(sigma[ok], quantiles)
        bins = []
        for a, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
            sel = ok & (sigma >= lo) & ((sigma < hi) if a < len(edges) - 2 else (sigma <= hi))
            e = err[sel]
            bins.append({"quantiles": [quantiles[a], quantiles[a + 1]], "sigma_px": [round(float(lo), 3), round(float(hi), 3)],
                         "observations": int(sel.sum()),
                         "median_error_px": round(float(np.median(e)), 3) if len(e) else None,
                         "over_2px": round(float(np.mean(e > 2)), 4) if len(e) else None,
                         "over_5px": round(float(np.mean(e > 5)), 4) if len(e) else None})
        out.append({"iteration": int(it), "observations": int(ok.sum()),
                    "median_error_px": round(float(np.median(err[ok])), 3),
                    "median_sigma_px": round(float(np.median(sigma[ok])), 3), "bins": bins})
    return out


__all__ = ["SIGMA_QUANTILES", "WRONG_PX", "uncertainty_checks", "model_track_checks", "observation_errors", "observation_ground_truth", "observation_stats",
           "read_depths", "reprojection_stats", "true_camera_reprojection"]
