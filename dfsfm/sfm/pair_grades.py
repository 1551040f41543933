"""A run's verified pairs graded by a scene's true poses and intrinsics: which of the pairs that
passed two-view verification are right (their inliers within a few pixels of the true epipolar
geometry), and how often a third view closes their matches. `sfm.py` reports the counts on a scene
folder with poses/ and intrins/ (`summary.json` `ground_truth_verified_pairs`), the benchmark per run,
and `python -m dfsfm.eval.pair_truth` studies what tells right pairs from wrong ones."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np


def _read_database(db_path: str | Path):
    """Image names, keypoints (dfsfm pixels), and every verified pair's inlier matches and raw
    match count, by image id."""
    import pycolmap

    from ..data.colmap_model import from_colmap_xy

    with pycolmap.Database.open(str(db_path)) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        keypoints = {i: from_colmap_xy(np.asarray(db.read_keypoints(i), np.float64)[:, :2]) for i in names}
        ids, geoms = db.read_two_view_geometries()
        pairs = {}
        for pair_id, g in zip(ids, geoms):
            m = np.asarray(g.inlier_matches, np.int64).reshape(-1, 2)
            if len(m):
                a, b = (int(x) for x in pycolmap.pair_id_to_image_pair(pair_id))
                pairs[a, b] = (m, int(np.asarray(db.read_matches(a, b)).reshape(-1, 2).shape[0]))
    return names, keypoints, pairs


def closure(pairs: dict[tuple[int, int], np.ndarray], keypoints: dict[int, np.ndarray],
            tolerance_px: float = 8.0) -> dict[tuple[int, int], np.ndarray]:
    """For every pair (a, b) of `pairs` (image ids -> (N, 2) inlier keypoint indices): a boolean
    per match, whether a third image closes it (see the module docstring)."""
    def oriented(a, b):
        if (a, b) in pairs:
            return pairs[a, b]
        if (b, a) in pairs:
            return pairs[b, a][:, ::-1]
        return None

    lookups: dict = {}

    def lookup(a, b) -> dict[int, list[int]]:
        if (a, b) not in lookups:
            out: dict[int, list[int]] = defaultdict(list)
            for x, y in oriented(a, b):
                out[int(x)].append(int(y))
            lookups[a, b] = out
        return lookups[a, b]

    images = sorted({i for p in pairs for i in p})
    closed = {}
    for (a, b), m in pairs.items():
        ok = np.zeros(len(m), bool)
        for c in images:
            if c in (a, b) or oriented(a, c) is None or oriented(c, b) is None:
                continue
            ac, cb = lookup(a, c), lookup(c, b)
            for k, (x, y) in enumerate(m):
                if ok[k]:
                    continue
                ends = [e for z in ac.get(int(x), ()) for e in cb.get(z, ())]
                if ends and np.min(np.linalg.norm(keypoints[b][ends] - keypoints[b][y], axis=1)) <= tolerance_px:
                    ok[k] = True
        closed[a, b] = ok
    return closed


def grade_pairs(db_path: str | Path, poses: dict, intrinsics: dict, max_error_px: float = 8.0,
                tolerance_px: float | None = 8.0) -> list[dict]:
    """One row per verified pair of the database whose two images have a true pose (`poses`:
    name -> cam_from_world `Pose`) and K (`intrinsics`: name -> 3x3): names, `inliers`,
    `inlier_ratio`, `right` and `true_within` (the share of its inliers within `max_error_px` of
    the true epipolar geometry), and `closure` unless `tolerance_px` is None."""
    from .evidence import essential_matrix, sampson_px

    names, keypoints, found = _read_database(db_path)
    found = {p: v for p, v in found.items()
             if all(names[i] in poses and names[i] in intrinsics for i in p)}
    closed = closure({p: m for p, (m, _) in found.items()}, keypoints, tolerance_px) \
        if tolerance_px is not None else {}
    rows = []
    for (a, b), (m, raw) in found.items():
        Ka, Kb = (np.asarray(intrinsics[names[i]], np.float64) for i in (a, b))
        rel = poses[names[b]].matrix() @ np.linalg.inv(poses[names[a]].matrix())
        E = essential_matrix(rel[:3, :3], rel[:3, 3])
        if E is None:
            continue
        xa = (keypoints[a][m[:, 0]] - Ka[:2, 2]) / np.diag(Ka)[:2]
        xb = (keypoints[b][m[:, 1]] - Kb[:2, 2]) / np.diag(Kb)[:2]
        err = sampson_px(E, xa, xb, 0.5 * (Ka[0, 0] + Kb[0, 0]))
        row = {"pair": [names[a], names[b]], "inliers": len(m), "inlier_ratio": round(len(m) / max(raw, 1), 4),
               "right": bool(np.median(err) <= max_error_px), "true_within": round(float(np.mean(err <= max_error_px)), 4)}
        if tolerance_px is not None:
            row["closure"] = round(float(closed[a, b].mean()), 4)
        rows.append(row)
    return rows


def scene_pair_grades(db_path: str | Path, scene_root: str | Path, max_error_px: float = 8.0,
                      tolerance_px: float | None = 8.0) -> list[dict]:
    """`grade_pairs` against a scene folder's poses/ and intrins/; a ValueError naming the folder
    when it is not a scene folder or lacks either."""
    from ..data.scene import read_scene

    scene = read_scene(scene_root)
    if not (scene.has_poses and scene.has_intrinsics):
        raise ValueError(f"{scene_root}: grading the verified pairs needs poses/ and intrins/ for every image")
    return grade_pairs(db_path, {v.name: v.cam_from_world for v in scene.views},
                       {v.name: v.K for v in scene.views}, max_error_px, tolerance_px)


def pair_counts(rows: list[dict]) -> dict:
    """Right and wrong verified pairs, and the wrong ones' share of all the pairs' inliers."""
    wrong = [r for r in rows if not r["right"]]
    inliers = sum(r["inliers"] for r in rows)
    return {"right": len(rows) - len(wrong), "wrong": len(wrong),
            "wrong_inlier_share": round(sum(r["inliers"] for r in wrong) / inliers, 4) if inliers else None}
