"""Console report of an SfM run; compares with ground truth when the input has poses/."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def gt_comparison(model_dir: Path, scene_root: Path) -> dict | None:
    """Pose errors of a model against a scene folder's poses/ (None without ground truth)."""
    from ..data.colmap_model import read_model
    from ..data.scene import SceneFormatError, read_scene
    from ..geometry.pose_errors import focal_error_pct, pairwise_pose_errors, pose_auc

    try:
        scene = read_scene(scene_root)
    except SceneFormatError:
        return None
    if not scene.has_poses:
        return None
    model = read_model(model_dir)
    est = {im.name: im.cam_from_world for im in model.images.values() if im.cam_from_world is not None}
    gt = {v.name: v.cam_from_world for v in scene.views}
    err = pairwise_pose_errors(gt, est)
    finite = err["max"][np.isfinite(err["max"])]
    auc = pose_auc(err["max"])
    out = {"pairs": len(err["max"]), "auc": auc,
           "median_rotation_error_deg": float(np.median(err["R"][np.isfinite(err["R"])])) if len(finite) else None,
           "max_rotation_error_deg": float(np.max(err["R"][np.isfinite(err["R"])])) if len(finite) else None,
           "median_translation_error_deg": float(np.median(err["t"][np.isfinite(err["t"])])) if len(finite) else None}
    focal = focal_error_pct(model, {v.name: v.K for v in scene.views}) if scene.has_intrinsics else None
    if focal is not None:
        out["median_focal_error_pct"] = focal
    return out


def gt_verified_pairs(db_path, scene_root: Path) -> dict | None:
    """The database's verified pairs graded by a scene folder's poses and intrinsics
    (`pair_grades.pair_counts`: right, wrong, the wrong ones' share of the inliers); None without
    both, or without a database."""
    from .pair_grades import pair_counts, scene_pair_grades

    if db_path is None or not Path(str(db_path)).is_file():
        return None
    try:
        return pair_counts(scene_pair_grades(db_path, scene_root, tolerance_px=None))
    except ValueError:  # not a scene folder, or one without poses/ or intrins/ (SceneFormatError is one)
        return None


def _gt_lines(gt: dict, label: str) -> list[str]:
    auc = "  ".join(f"@{k}°={v:.1f}" for k, v in gt["auc"].items())
    return [f"{label:<12}pose AUC {auc}",
            f"            rotation error median={gt['median_rotation_error_deg']:.3f}° "
            f"max={gt['max_rotation_error_deg']:.3f}°; translation median="
            f"{gt['median_translation_error_deg']:.3f}°"
            + (f"; focal error median={gt['median_focal_error_pct']:.2f}%" if "median_focal_error_pct" in gt else "")]


def _model_line(label: str, c: dict) -> str:
    return (f"{label:<12}{c['registered_images']} images  {c['points']} points  track length="
            f"{c['mean_track_length']:.2f}  reprojection error={c['mean_reprojection_error']:.3f} px")


def _px(value) -> str:
    return "-" if value is None else f"{value:g}"  # None: the mapper's own thresholds (global)


def _distortion(d: dict | None, refined: bool) -> str:
    """`; radial distortion (auto): held in mapping (7 % of matches outer), ...`: each stage's
    choice and the share of its observations in the outer image (`cameras.distortion_choice`)."""
    if not d or d["mode"] == "known":
        return ""
    parts = []
    for stage, what in (("mapping", "matches"), ("refinement", "observations")):
        if stage not in d or (stage == "refinement" and not refined):
            continue
        frac = d[stage]["outer_fraction"]
        outer = "" if frac is None else f" ({100 * frac:.0f} % of {what} outer)"
        parts.append(f"{'refined' if d[stage]['refined'] else 'held'} in {stage}{outer}")
    return f"; radial distortion ({d['mode']}): {', '.join(parts)}" if parts else ""


def _principal_point(choice: dict) -> str:
    """` refined (auto): camera 1 moved -16.4/6.1 px, sigma 0.3/0.6 px` (`cameras.principal_point_choice`)."""
    state = "refined" if choice["refined"] else "held"
    cams = "; ".join(f"camera {c} {'moved' if choice['refined'] else 'would move'} "
                     f"{e['shift_px'][0]:.1f}/{e['shift_px'][1]:.1f} px, sigma {e['sigma_px'][0]:.2f}/"
                     f"{e['sigma_px'][1]:.2f} px" for c, e in list(choice.get("cameras", {}).items())[:3])
    when = " in the last iteration" if choice["mode"] == "auto" else ""  # refine: in every iteration
    return f" {state}{when} ({choice['mode']})" + (f": {cams}" if cams else "") + (
        f" [{choice['why']}]" if choice.get("why") else "")


def _checks(ev: dict, warnings: int) -> str:
    """`verified pairs explained 16/16 (100 % of inliers)  focal sigma 0.20 %  ok` (`dfsfm.sfm.evidence`)."""
    parts = []
    vp = ev.get("verified_pairs")
    if vp and vp["pairs"]:
        weighted = vp.get("explained_inlier_share")
        parts.append(f"verified pairs explained {vp['explained_pairs']}/{vp['pairs']}"
                     + ("" if weighted is None else f" ({100 * weighted:.0f} % of inliers)"))
        if vp.get("strongest_unexplained"):
            parts.append(f"strongest pair unexplained for {len(vp['strongest_unexplained'])} image(s)")
    sig = [f["rel_sigma"] for f in ev.get("focal", {}).values() if f["rel_sigma"] is not None]
    if sig:
        parts.append(f"focal sigma {100 * max(sig):.2f} %")
    return "  ".join(parts) + ("  ok" if not warnings else f"  {warnings} warning(s), see above and summary.json")


def print_summary(summary: dict) -> None:
    c = summary["coarse"]
    lines = [f"images      {c['registered_images']}/{summary['images']['total']} registered"
             f" ({summary['cameras']['count']} camera(s)"
             f"{_distortion(summary['cameras'].get('distortion'), bool(summary.get('refinement')))})",
             f"matcher     {summary['matcher']}  pairs={summary['pairs']}  verified={summary['verified_pairs']}"
             + (f" (weak removed={summary['weak_pairs_removed']})" if summary.get("weak_pairs_removed") else "")
             + (f"  thresholds={_px(summary['thresholds_px']['verification'])}/"
                f"{_px(summary['thresholds_px']['mapping'])} px" if "thresholds_px" in summary else "")]
    turned = summary.get("orientation", {}).get("turned_deg")
    if turned:
        lines.append("turned      " + "  ".join(f"{n} {d}°" for n, d in turned.items()))
    if "matches" in summary:
        m = summary["matches"]
        lines.append(f"matches     raw={m['raw']}  quantized(r={m['quantization_r']})={m['quantized']}  "
                     f"keypoints/image={m['mean_keypoints_per_image']:.0f}")
    lines.append(_model_line("coarse", c))
    for h in summary.get("refinement", []):
        lines.append(_model_line(f"refined {h['iteration'] + 1}", h)
                     + (f"  shift={h['median_keypoint_shift_px']:.2f} px" if "median_keypoint_shift_px" in h else "")
                     + ("  undone (fewer verified pairs explained)" if "undone" in h else ""))
    f = summary.get("refiner_features")
    if f and f.get("images"):
        once = "each computed once" if f["max_computed_per_image"] <= 1 else f"computed {f['computed']} times"
        lines.append(f"features    {f['images']} images, {once}"
                     + (f", {f['read_from_store']} read back from the store ({f['store_mb'] / 1024:.1f} GB)"
                        if f.get("store") else ", no store"))
    pp = [h["principal_point"] for h in summary.get("refinement", []) if "principal_point" in h]
    if pp and pp[-1]["mode"] != "fixed":
        lines.append("principal  " + _principal_point(pp[-1]))
    ev = summary.get("evidence")
    if ev:
        lines.append("checks      " + _checks(ev, len(summary.get("warnings", []))))
    lines.append("stages      " + "  ".join(f"{k}={v['seconds']:.1f}s/{v['peak_memory_mb']:.0f}MB"
                                          for k, v in summary["stages"].items()))
    if summary.get("unregistered"):
        lines.append(f"unregistered {', '.join(summary['unregistered'])}")
    if summary.get("ground_truth_coarse") and summary.get("refinement"):
        lines += _gt_lines(summary["ground_truth_coarse"], "GT, coarse")
    if summary.get("ground_truth"):
        lines += _gt_lines(summary["ground_truth"], "vs GT" if not summary.get("refinement") else "GT, final")
    pairs = summary.get("ground_truth_verified_pairs")
    if pairs:
        share = "" if pairs["wrong_inlier_share"] is None else f", {100 * pairs['wrong_inlier_share']:.0f} % of their inliers"
        lines.append(f"{'GT, pairs':<12}{pairs['wrong']} of {pairs['right'] + pairs['wrong']} verified pairs wrong"
                     f" by the scene's poses{share}")
    final = summary.get("final_model", "coarse")
    lines.append(f"output      {summary['output']}/{final} (COLMAP), {final}.ply, summary.json"
                 + (", report.html" if summary.get("report") else ""))
    print("\n".join(lines))
