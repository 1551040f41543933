"""How many of the image pairs a finished model rests on a cheaper pair selection would have kept
(`benchmark.pair_recall`): the basis for choosing retrieval pairs on large collections.

A model *uses* a pair when the two images share at least `min_shared` of its 3D points; with
`verified`, only such pairs that are also verified pairs of the run's database (two-view geometry
with inliers, after the weak-pair pruning) count: a track through images a-b-c makes (a, c)
covisible without a-c ever being matched, and on a large collection most covisible pairs are such
(fox: 772 covisible, 347 of them verified). The study uses the verified ones, what a pair selection
must keep; `run_pair_recall` (the benchmark's) keeps to covisibility unless told. For each retrieval `top_k` the selection of
`dfsfm.sfm.pairs.RetrievalPairs` (by default the descriptor of `conf/pairs/retrieval.yaml`, VLAD;
`options` are `RetrievalPairs`' own: ``descriptor``, ``resize_max``, ...) is computed on the run's
images, and the recall is the share of the used pairs it contains; `selected` is its share of all
n (n - 1) / 2 pairs. Meaningful for runs with exhaustive pairs. `prescreen_recall` does the same for
the sparse-inlier pre-screen (`dfsfm.sfm.pairs.SparseInliers`) over all pairs.

As a script, the study behind `conf/pairs/auto.yaml` (docs/performance.md, "Pairs for large
collections"): the finished runs given are grouped by their images, the used pairs of a group are
the union over its runs, and each descriptor's recall / selected share per top_k (and the
pre-screen's per threshold) is printed as a markdown table and written as JSON::

    python -m dfsfm.eval.pair_recall 'outputs/eval/runs/*/*/all/dfsfm-*' outputs/pairs_study/fox \\
        --descriptors vlad,mean,gem --top-k 5,10,20 --prescreen 10,20,30 --json outputs/pairs_study/recall.json
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
from pathlib import Path

import numpy as np

from ..sfm.pairs import RetrievalPairs, SparseInliers, pairs_from_similarity

_SELECTORS: dict = {}  # one descriptor network per options, per process


def used_pairs(rec, min_shared: int = 15) -> set[frozenset]:
    """The image-name pairs of model `rec` that share at least `min_shared` 3D points."""
    from ..sfm.pipeline import covisible_pairs

    return {frozenset(p) for p in covisible_pairs(rec, min_shared)}


def verified_pairs(db_path: str | Path) -> set[frozenset]:
    """The image-name pairs of a COLMAP database that have a two-view geometry with inliers."""
    import pycolmap

    with pycolmap.Database.open(str(db_path)) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        ids, geoms = db.read_two_view_geometries()
        return {frozenset(names[i] for i in pycolmap.pair_id_to_image_pair(pair_id))
                for pair_id, g in zip(ids, geoms) if len(g.inlier_matches) > 0}


def run_used_pairs(run_dir: Path, model: Path, min_shared: int = 15, verified: bool = False) -> set[frozenset] | None:
    """`used_pairs` of `model` of the run `run_dir`; with `verified`, only its database's verified
    ones (None: no database.db)."""
    from ..sfm import colmap

    used = used_pairs(colmap.read_reconstruction(model), min_shared)
    if verified:
        db = Path(run_dir) / "database.db"
        if not db.is_file():
            return None
        used &= verified_pairs(db)
    return used


def _selector(options: dict | None) -> RetrievalPairs:
    options = {k: v for k, v in dict(options or {}).items() if k not in ("top_k", "prescreen_min_inliers")}
    if "pooling" in options:  # the old option: the name of a pooled dense descriptor
        options["descriptor"] = options.pop("pooling")
    key = tuple(sorted(options.items()))
    if key not in _SELECTORS:
        _SELECTORS[key] = RetrievalPairs(**options)
    return _SELECTORS[key]


def smallest_top_k(similarity: np.ndarray, names: list[str], used: set[frozenset], share: float = 0.95) -> int:
    """The smallest retrieval top_k (`pairs_from_similarity` of `similarity`) whose pairs hold at least
    `share` of the `used` pairs (0 when there are none). A pair (i, j) is selected at top_k = k when
    j is among i's k most similar or i among j's."""
    n = len(names)
    if not used or n < 2:
        return 0
    sim = np.array(similarity, dtype=np.float64, copy=True)
    np.fill_diagonal(sim, -np.inf)
    order = np.argsort(-sim, axis=1, kind="stable")
    rank = np.empty_like(order)
    rank[np.arange(n)[:, None], order] = np.arange(n)[None, :]  # rank[i, j]: j's place in i's list
    index = {name: i for i, name in enumerate(names)}
    needed = sorted(int(min(rank[i, j], rank[j, i])) + 1 for i, j in
                    (tuple(index[x] for x in p) for p in used if all(x in index for x in p)))
    if not needed:
        return 0
    return needed[max(int(np.ceil(share * len(needed))) - 1, 0)]


def retrieval_recall(image_paths: dict[str, Path], used: set[frozenset], top_ks, options: dict | None = None) -> dict:
    """`{"used_pairs", "images", "descriptor", "top_k_95", "top_k": {k: {"recall", "selected", "missed"}}}`
    for the images `image_paths` (name -> file) and the `used` pairs (`top_k_95`: `smallest_top_k`); `options`: `RetrievalPairs`' (``descriptor``,
    ``resize_max``, ``gem_p``, ...; the old ``pooling`` is taken as ``descriptor``)."""
    from ..data.images import load_image

    selector = _selector(options)
    names = sorted(image_paths)
    n = len(names)
    sim = selector.similarity(names, lambda name: load_image(image_paths[name])) if n >= 2 else np.zeros((n, n))
    out = {"used_pairs": len(used), "images": n, "descriptor": selector.options["descriptor"],
           "top_k_95": smallest_top_k(sim, names, used), "top_k": {}}
    for k in top_ks:
        selected = {frozenset(p) for p in pairs_from_similarity(sim, names, int(k))}
        kept = len(used & selected)
        out["top_k"][int(k)] = {"recall": kept / len(used) if used else 1.0,
                                "selected": len(selected) / max(n * (n - 1) // 2, 1),
                                "missed": sorted(sorted(p) for p in used - selected)[:20]}
    return out


def prescreen_recall(image_paths: dict[str, Path], used: set[frozenset], thresholds,
                     inliers: SparseInliers | None = None) -> dict:
    """The sparse-inlier pre-screen over all pairs of the images `image_paths`:
    `{"used_pairs", "images", "inliers": {"used": [...], "unused": [...]}, "min_inliers": {t: {"recall",
    "kept", "missed"}}}` (`kept`: the share of all pairs with at least t inliers)."""
    from ..data.images import load_image

    inliers = inliers or SparseInliers()
    names = sorted(image_paths)
    load = lambda name: load_image(image_paths[name])  # noqa: E731
    counts = {frozenset((a, b)): inliers(a, b, load) for i, a in enumerate(names) for b in names[i + 1:]}
    total = max(len(counts), 1)
    out = {"used_pairs": len(used), "images": len(names),
           "inliers": {"used": sorted(counts[p] for p in used if p in counts),
                       "unused": sorted(v for p, v in counts.items() if p not in used)},
           "min_inliers": {}}
    for t in thresholds:
        kept = {p for p, v in counts.items() if v >= int(t)}
        out["min_inliers"][int(t)] = {"recall": len(used & kept) / len(used) if used else 1.0,
                                      "kept": len(kept) / total,
                                      "missed": sorted(sorted(p) for p in used - kept)[:20]}
    return out


def run_pair_recall(run_dir: Path, summary: dict | None, image_paths: dict[str, Path], top_ks,
                    min_shared: int = 15, options: dict | None = None, verified: bool = False) -> dict | None:
    """`retrieval_recall` of the final model of a finished run (None when it has none, or with
    `verified` no database); `options`: `RetrievalPairs`' (default: its defaults, retrieval.yaml's)."""
    final = Path(run_dir) / ((summary or {}).get("final_model") or "refined")
    if not final.is_dir():
        return None
    used = run_used_pairs(run_dir, final, min_shared, verified)
    return None if used is None else retrieval_recall(image_paths, used, top_ks, options)


def recall_table(results: dict) -> list[list[str]]:
    """Markdown rows: per method and unit with a recall, the used pairs and recall / selected share
    per top_k; then the mean and the minimum recall per method."""
    rows = [u for u in results["units"] if u.get("pair_recall")]
    if not rows:
        return []
    ks = sorted({int(k) for u in rows for k in u["pair_recall"]["top_k"]})
    table = [["method", "scene", "images", "used pairs"] + [f"top {k}: recall / selected" for k in ks]]
    for u in rows:
        pr = u["pair_recall"]
        cells = []
        for k in ks:
            v = pr["top_k"].get(k) or pr["top_k"].get(str(k))
            cells.append(f"{100 * v['recall']:.1f} % / {100 * v['selected']:.0f} %" if v else "-")
        table.append([u["method"], u["id"], str(pr["images"]), str(pr["used_pairs"])] + cells)
    for m in dict.fromkeys(u["method"] for u in rows):
        rs = [u["pair_recall"] for u in rows if u["method"] == m]
        cells = []
        for k in ks:
            vals = [(r["top_k"].get(k) or r["top_k"].get(str(k)))["recall"] for r in rs]
            cells.append(f"mean {100 * np.mean(vals):.1f} %, min {100 * np.min(vals):.1f} %")
        table.append([m, "**all**", "", str(sum(r["used_pairs"] for r in rs))] + cells)
    return table


# ---- the study (python -m dfsfm.eval.pair_recall) ------------------------------------------------
def _image_folder(summary: dict, run_dir: Path) -> Path | None:
    folder = Path(summary.get("images", {}).get("folder") or "")
    if (folder / "images").is_dir():
        folder = folder / "images"
    return folder if folder.is_dir() else None


def _label(folder: Path) -> str:
    """A scene's name from its image folder: ``.../<scene>/_inputs/<unit>/images`` (eval runs) or
    ``.../<scene>[/images]``."""
    parts = folder.parts[:-1] if folder.name == "images" else folder.parts
    if "_inputs" in parts:
        return parts[parts.index("_inputs") - 1]
    return parts[-1]


def study_scenes(run_globs, min_shared: int = 15, verified: bool = True) -> dict:
    """``{scene: {"images": {name: path}, "used": set, "runs": [dir]}}``: the finished runs matching
    `run_globs` grouped by their image folder, the used pairs (`run_used_pairs`) the union over a
    group's final models (a run's coarse model when it stopped there)."""
    from ..data.images import list_images

    scenes: dict = {}
    runs = sorted({Path(p) for g in run_globs for p in (glob.glob(str(g)) or [g])})
    for run in runs:
        s = run / "summary.json"
        if not s.is_file():
            continue
        summary = json.loads(s.read_text())
        final = run / (summary.get("final_model") or "refined")
        if not final.is_dir() and (run / "coarse").is_dir():
            final = run / "coarse"
        folder = _image_folder(summary, run)
        if not final.is_dir() or folder is None:
            continue
        used = run_used_pairs(run, final, min_shared, verified)
        if used is None:
            continue
        scene = scenes.setdefault(str(folder.resolve()), {"label": _label(folder), "used": set(), "runs": [],
                                                          "images": {p.name: p for p in list_images(folder)}})
        scene["used"] |= used
        scene["runs"].append(str(run))
    out = {}
    for s in scenes.values():
        label = s.pop("label")
        while label in out:
            label += "'"
        out[label] = s
    return out


def study(run_globs, descriptors=("vlad", "mean", "gem"), top_ks=(5, 10, 20), thresholds=(), min_shared: int = 15,
          options: dict | None = None, verified: bool = True, progress: bool = True) -> dict:
    """Recall of every descriptor (and the pre-screen) on every scene of `study_scenes(run_globs)`;
    `options`: `RetrievalPairs`' besides ``descriptor`` (e.g. ``query_expansion``)."""
    results = {}
    inliers = SparseInliers() if thresholds else None
    for label, s in study_scenes(run_globs, min_shared, verified).items():
        row = {"images": len(s["images"]), "used_pairs": len(s["used"]), "runs": s["runs"], "descriptors": {}}
        for d in descriptors:
            r = retrieval_recall(s["images"], s["used"], top_ks, {**(options or {}), "descriptor": d})
            row["descriptors"][d] = r["top_k"]
            row.setdefault("top_k_95", {})[d] = r["top_k_95"]
        if thresholds:
            inliers.features.clear()
            row["prescreen"] = prescreen_recall(s["images"], s["used"], thresholds, inliers)
        results[label] = row
        if progress:
            print(f"{label}: {row['images']} images, {row['used_pairs']} used pairs", file=sys.stderr, flush=True)
    return results


def study_markdown(results: dict) -> str:
    """The study as markdown tables: recall / selected share per scene, descriptor and top_k (with
    the minimum recall per descriptor and top_k), and the pre-screen's recall / kept share."""
    if not results:
        return "(no finished runs)\n"
    first = next(iter(results.values()))
    descriptors = list(first["descriptors"])
    ks = sorted({int(k) for r in results.values() for d in r["descriptors"].values() for k in d})
    head = (["scene", "images", "used pairs"] + [f"{d} top {k}" for d in descriptors for k in ks]
            + [f"{d}: top_k for 95 %" for d in descriptors])
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for label, r in results.items():
        cells = [f"{100 * r['descriptors'][d][k]['recall']:.1f} / {100 * r['descriptors'][d][k]['selected']:.0f}"
                 for d in descriptors for k in ks] + [str(r["top_k_95"][d]) for d in descriptors]
        lines.append(f"| {label} | {r['images']} | {r['used_pairs']} | " + " | ".join(cells) + " |")
    mins = [f"**{100 * min(r['descriptors'][d][k]['recall'] for r in results.values()):.1f}**"
            for d in descriptors for k in ks] + [f"**{max(r['top_k_95'][d] for r in results.values())}**"
                                                 for d in descriptors]
    lines.append("| **min recall / max top_k** | | | " + " | ".join(mins) + " |")
    pre = {label: r["prescreen"] for label, r in results.items() if r.get("prescreen")}
    if pre:
        ts = sorted({int(t) for p in pre.values() for t in p["min_inliers"]})
        head = ["scene", "used pairs", "used: min / median inliers", "unused: median / p95"] + [f">= {t}" for t in ts]
        lines += ["", "| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
        for label, p in pre.items():
            u, nu = p["inliers"]["used"], p["inliers"]["unused"]
            cells = [f"{100 * p['min_inliers'][t]['recall']:.1f} / {100 * p['min_inliers'][t]['kept']:.0f}" for t in ts]
            lines.append(f"| {label} | {p['used_pairs']} | " + (f"{min(u)} / {np.median(u):.0f}" if u else "-") + " | "
                         + (f"{np.median(nu):.0f} / {np.percentile(nu, 95):.0f}" if nu else "-") + " | "
                         + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m dfsfm.eval.pair_recall", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="finished run folders or globs (quoted) of them")
    p.add_argument("--descriptors", default="vlad,mean,gem")
    p.add_argument("--top-k", default="5,10,20")
    p.add_argument("--prescreen", default="", help="sparse-inlier thresholds, e.g. 10,20,30 (none: skipped)")
    p.add_argument("--min-shared", type=int, default=15)
    p.add_argument("--covisible", action="store_true", help="count every covisible pair as used, verified or not")
    p.add_argument("--query-expansion", type=int, default=None, help="RetrievalPairs.query_expansion (default: its own)")
    p.add_argument("--json", default=None, help="write the results here")
    a = p.parse_args(argv)
    options = {} if a.query_expansion is None else {"query_expansion": a.query_expansion}
    results = study(a.runs, [d for d in a.descriptors.split(",") if d], [int(k) for k in a.top_k.split(",") if k],
                    [int(t) for t in a.prescreen.split(",") if t], a.min_shared, options, verified=not a.covisible)
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(results, indent=1, default=lambda o: sorted(sorted(p) for p in o)))
    print(study_markdown(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
