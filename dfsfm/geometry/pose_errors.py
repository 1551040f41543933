"""Multi-view pose errors and their metrics: pairwise relative pose errors, pose AUC, registration
rate, focal error (used by the run's console report and by the benchmark).

For every image pair (i, j) the error is the larger of the relative rotation angle and the angle
between the relative translation directions (degrees), comparing ``cam_j_from_cam_i`` of the
estimate with the ground truth. A pair with an image the estimate did not register counts as
infinitely wrong. Both are invariant to a similarity transform of either model.
"""

from __future__ import annotations

import numpy as np

from .pose import Pose, relative_pose, relative_pose_error


def pairwise_pose_errors(gt: dict[str, Pose], est: dict[str, Pose]) -> dict[str, np.ndarray]:
    """Errors over all pairs of ground-truth images: `{"pairs": (P, 2) names, "R": (P,), "t": (P,),
    "max": (P,)}` in degrees (inf where an image is missing from `est`)."""
    names = sorted(gt)
    i, j = np.triu_indices(len(names), 1)
    err_R = np.full(len(i), np.inf)
    err_t = np.full(len(i), np.inf)
    have = np.array([n in est for n in names])
    ok = have[i] & have[j]
    if ok.any():
        def stack(poses, idx):
            return Pose(np.stack([poses[names[k]].R for k in idx]), np.stack([poses[names[k]].t for k in idx]))

        rel_gt = relative_pose(stack(gt, i[ok]), stack(gt, j[ok]))
        rel_est = relative_pose(stack(est, i[ok]), stack(est, j[ok]))
        err_R[ok], err_t[ok] = relative_pose_error(rel_gt, rel_est)
    pairs = np.array([(names[a], names[b]) for a, b in zip(i, j)], dtype=object).reshape(-1, 2)
    return {"pairs": pairs, "R": err_R, "t": err_t, "max": np.maximum(err_R, err_t)}


def pose_auc(errors: np.ndarray, thresholds=(1, 3, 5, 10, 20)) -> dict[float, float]:
    """Area under the recall-vs-error curve up to each threshold, normalised, in percent.

    `errors: (P,)` degrees; inf (and NaN, e.g. from a degenerate pose) counts as infinitely wrong.
    Returns `{threshold: AUC in [0, 100]}`; no pairs gives 0.
    """
    errors = np.asarray(errors, dtype=np.float64).ravel()
    errors = np.sort(np.where(np.isnan(errors), np.inf, errors))
    n = len(errors)
    if n == 0:
        return {t: 0.0 for t in thresholds}
    recall = np.arange(1, n + 1) / n
    errors = np.concatenate([[0.0], errors])
    recall = np.concatenate([[0.0], recall])
    out = {}
    for t in thresholds:
        last = np.searchsorted(errors, t)
        e = np.concatenate([errors[:last], [t]])
        r = np.concatenate([recall[:last], [recall[last - 1]]])
        out[t] = float(np.trapezoid(r, x=e) / t * 100)
    return out


def registration_rate(gt_names, est: dict) -> float:
    """Percentage of the ground-truth images `gt_names` that `est` (name -> Pose) registered."""
    gt_names = list(gt_names)
    if not gt_names:
        raise ValueError("registration_rate: no ground-truth images")
    return 100.0 * sum(n in est for n in gt_names) / len(gt_names)


def focal_error_pct(model, intrinsics: dict | None) -> float | None:
    """Median over registered images of |f - f_gt| / f_gt in percent (f: the mean of fx, fy); None
    without ground-truth intrinsics or registered images."""
    if not intrinsics:
        return None
    rel = []
    for im in model.images.values():
        if im.cam_from_world is None or im.name not in intrinsics:
            continue
        K = np.asarray(intrinsics[im.name])
        f_gt = 0.5 * (K[0, 0] + K[1, 1])
        f = float(np.mean(model.cameras[im.camera_id].focal))
        rel.append(abs(f - f_gt) / f_gt * 100)
    return float(np.median(rel)) if rel else None
