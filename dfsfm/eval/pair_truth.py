"""Which verified pairs of a run are right, measured against a scene folder's true poses and
intrinsics, and how well what a run itself can measure tells the right ones from the wrong ones
(docs/hard-scenes.md, "Third views do not tell a wrong pair").

A verified pair is *right* when the median Sampson distance of its inlier matches to the true
epipolar geometry is at most `max_error_px` (8). For each pair three measures a run has without
the truth:

- its inlier matches;
- its inlier ratio (inliers over raw matches, what `verification.weak_pair_min_inlier_ratio` reads);
- its *closure through third views*: the share of its inlier matches (a, b) that some third image
  c closes, with an inlier match (a, c) of the verified pair (A, C) and one (c, b') of (C, B),
  b' within `tolerance_px` of b. Quantization puts the matches of a point on one grid in every
  image, so a right match that a third view also sees closes; the question is whether a wrong one
  does not.

For each measure the study counts the right pairs above the highest value of any wrong pair: what
a threshold on it could keep without admitting one wrong pair. As a script, over finished runs
(the run's `database.db`, or `--database`) and their scene folders:

    python -m dfsfm.eval.pair_truth RUN --scene SCENE [RUN --scene SCENE ...] [--tolerance 8] [--pairs]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

MEASURES = ("inliers", "inlier_ratio", "closure")


def _essential(cam_from_world_a: np.ndarray, cam_from_world_b: np.ndarray) -> np.ndarray | None:
    """E of b against a (x_b^T E x_a = 0, unit baseline) from 4x4 world-to-camera matrices; None
    without a baseline."""
    rel = cam_from_world_b @ np.linalg.inv(cam_from_world_a)
    t = rel[:3, 3]
    if np.linalg.norm(t) < 1e-12:
        return None
    tx, ty, tz = t / np.linalg.norm(t)
    return np.array([[0, -tz, ty], [tz, 0, -tx], [-ty, tx, 0]]) @ rel[:3, :3]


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
    from ..sfm.evidence import sampson_px

    names, keypoints, found = _read_database(db_path)
    found = {p: v for p, v in found.items()
             if all(names[i] in poses and names[i] in intrinsics for i in p)}
    closed = closure({p: m for p, (m, _) in found.items()}, keypoints, tolerance_px) \
        if tolerance_px is not None else {}
    rows = []
    for (a, b), (m, raw) in found.items():
        Ka, Kb = (np.asarray(intrinsics[names[i]], np.float64) for i in (a, b))
        E = _essential(poses[names[a]].matrix(), poses[names[b]].matrix())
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


def pair_truth(db_path: str | Path, scene_root: str | Path, max_error_px: float = 8.0,
               tolerance_px: float = 8.0) -> list[dict]:
    """`grade_pairs` against a scene folder's poses/ and intrins/."""
    from ..data.scene import read_scene

    scene = read_scene(scene_root)
    if not (scene.has_poses and scene.has_intrinsics):
        raise ValueError(f"{scene_root}: pair_truth needs poses/ and intrins/ for every image")
    return grade_pairs(db_path, {v.name: v.cam_from_world for v in scene.views},
                       {v.name: v.K for v in scene.views}, max_error_px, tolerance_px)


def pair_counts(rows: list[dict]) -> dict:
    """Right and wrong verified pairs, and the wrong ones' share of all the pairs' inliers."""
    wrong = [r for r in rows if not r["right"]]
    inliers = sum(r["inliers"] for r in rows)
    return {"right": len(rows) - len(wrong), "wrong": len(wrong),
            "wrong_inlier_share": round(sum(r["inliers"] for r in wrong) / inliers, 4) if inliers else None}


def separation(rows: list[dict], measure: str) -> dict:
    """How `measure` tells right pairs from wrong: counts, medians, the highest wrong value and
    the right pairs above it."""
    right = [r[measure] for r in rows if r["right"]]
    wrong = [r[measure] for r in rows if not r["right"]]
    top = max(wrong) if wrong else None
    return {"right": len(right), "wrong": len(wrong),
            "median_right": float(np.median(right)) if right else None,
            "median_wrong": float(np.median(wrong)) if wrong else None, "max_wrong": top,
            "right_above_wrong": sum(v > top for v in right) if top is not None else len(right)}


def _fmt(v) -> str:
    return "—" if v is None else (f"{v:.3f}".rstrip("0").rstrip(".") if isinstance(v, float) else str(v))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dfsfm.eval.pair_truth", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="finished run folders (with database.db) or database files")
    p.add_argument("--scene", action="append", required=True,
                   help="the scene folder (images/, intrins/, poses/) of each run, in the same order")
    p.add_argument("--max-error", type=float, default=8.0, help="px: a pair is right within this median (8)")
    p.add_argument("--tolerance", type=float, default=8.0, help="px: a closing match lands this near (8)")
    p.add_argument("--pairs", action="store_true", help="print every pair's row too")
    p.add_argument("--json", help="write the rows and separations here")
    a = p.parse_intermixed_args(argv)
    if len(a.scene) != len(a.runs):
        p.error(f"{len(a.runs)} runs but {len(a.scene)} --scene folders: give one scene per run")
    report = {}
    print("| run | right / wrong pairs | measure | median right | median wrong | highest wrong | right pairs above it |")
    print("|---|---|---|---:|---:|---:|---:|")
    for run, scene in zip(a.runs, a.scene):
        db = Path(run) / "database.db" if Path(run).is_dir() else Path(run)
        if not db.is_file():
            print(f"error: {db}: no COLMAP database", file=sys.stderr)
            return 2
        try:
            rows = pair_truth(db, scene, a.max_error, a.tolerance)
        except ValueError as e:  # a scene folder without poses or intrinsics, or of another layout
            print(f"error: {e}", file=sys.stderr)
            return 2
        seps = {m: separation(rows, m) for m in MEASURES}
        report[str(run)] = {"scene": str(scene), "pairs": rows, "separation": seps}
        for m, s in seps.items():
            print(f"| {Path(run).name} | {s['right']} / {s['wrong']} | {m} | {_fmt(s['median_right'])} | "
                  f"{_fmt(s['median_wrong'])} | {_fmt(s['max_wrong'])} | {s['right_above_wrong']} |")
        if a.pairs:
            for r in sorted(rows, key=lambda r: -r["inliers"]):
                print(f"    {r['pair'][0]} {r['pair'][1]}  inliers {r['inliers']}  ratio {r['inlier_ratio']:.2f}  "
                      f"closure {r['closure']:.2f}  {'right' if r['right'] else 'wrong'} ({r['true_within']:.2f} within)")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
