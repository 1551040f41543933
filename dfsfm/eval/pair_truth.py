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
(a run folder's `database.db`, or a database file) and their scene folders:

    python -m dfsfm.eval.pair_truth RUN --scene SCENE [RUN --scene SCENE ...] [--tolerance 8] [--pairs]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ..sfm.pair_grades import closure, grade_pairs, pair_counts  # noqa: F401 - the study's measures
from ..sfm.pair_grades import scene_pair_grades as pair_truth

MEASURES = ("inliers", "inlier_ratio", "closure")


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
