"""`<output>/report.html` of an SfM run: the model in 3D (coarse and each refinement iteration),
every image, the stages, the refinement iterations and a few example tracks (`dfsfm.sfm.html`)."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import cv2
import numpy as np

from ..data.colmap_model import Model, read_model
from .html import Page, image_tag

log = logging.getLogger("dfsfm")

MAX_POINTS = 20000  # per model in the 3D view; larger models are subsampled for display
EXAMPLE_TRACKS = 3
PATCH_RADIUS = 16  # px of the image around an observation in the example tracks
ZOOM = 6


def write_run_report(out: Path, summary: dict, load_image, net=None, max_edge: int = 1024,
                     device: str = "cpu", seed: int = 0, feature_memo=None) -> dict:
    """Write `out/report.html` from the run's summary and model folders; returns its size and time.
    The example tracks' heatmaps use the refiner `net` and the run's `feature_memo` (its features of
    the images) when given."""
    start = time.perf_counter()
    out = Path(out)
    models = _models(out, summary)
    page = Page(f"dfsfm run: {out}")
    _overview(page, summary)
    if models:
        page.heading("Model")
        page.figure(scene_figure(models, seed))
    final = models[-1][1] if models else None
    _images(page, summary, final, load_image)
    _stages(page, summary)
    _refinement(page, summary)
    if len(models) > 1:
        _examples(page, models[0][1], final, load_image, net, max_edge, device, summary, feature_memo)
    path = page.write(out / "report.html")
    info = {"path": str(path), "megabytes": round(path.stat().st_size / 2 ** 20, 2),
            "seconds": round(time.perf_counter() - start, 2)}
    log.info("report: %s (%.1f MB, %.1f s)", path, info["megabytes"], info["seconds"])
    return info


def _models(out: Path, summary: dict) -> list[tuple[str, Model]]:
    names = ["coarse"] + [f"refined_iter{h['iteration']}" for h in summary.get("refinement", [])]
    return [(n, read_model(out / n)) for n in names if (out / n).is_dir()]


# ---- sections ----------------------------------------------------------------------------------------
def _overview(page: Page, s: dict) -> None:
    images = s.get("images", {})
    final = s.get(s.get("final_model", "coarse"), s.get("coarse", {})) or {}
    rows = [["images", images.get("total")], ["matcher", s.get("matcher")], ["mode", s.get("mode")],
            ["final model", s.get("final_model")], ["registered images", final.get("registered_images")],
            ["points", final.get("points")], ["mean reprojection error (px)", final.get("mean_reprojection_error")]]
    gt = s.get("ground_truth")
    if gt:
        rows += [[f"pose AUC@{k}°", _auc(gt, k)] for k in (1, 3, 5)]
    page.table(["", ""], rows)
    if s.get("error"):
        page.text(f"error: {s['error']}", "warn")
    if s.get("warnings"):
        page.heading("Warnings", 3)
        page.items(s["warnings"], "warn")
    if s.get("unregistered"):
        page.heading("Unregistered images", 3)
        page.items(s["unregistered"])
    skipped = images.get("skipped") or []
    if skipped:
        page.heading("Skipped images", 3)
        page.items([f"{x['name']}: {x['reason']}" for x in skipped])


def _images(page: Page, s: dict, final: Model | None, load_image) -> None:
    page.heading("Images")
    turned = (s.get("orientation") or {}).get("turned_deg", {})
    names = _image_names(s, final)
    by_name = {im.name: (iid, im) for iid, im in (final.images.items() if final else [])}
    rows = []
    for name in names:
        iid, im = by_name.get(name, (None, None))
        registered = im is not None and im.cam_from_world is not None
        obs = int((np.asarray(im.point3D_ids) >= 0).sum()) if registered else 0
        cam = final.cameras[im.camera_id] if registered else None
        try:
            thumb = image_tag(load_image(name), 128, alt=name)
        except Exception:  # noqa: BLE001 - a thumbnail is not worth failing the report
            thumb = ""
        rows.append([thumb, name, "yes" if registered else "no", obs, turned.get(name, 0),
                     im.camera_id if registered else None,
                     float(np.mean(cam.focal)) if cam is not None else None])
    page.table(["", "image", "registered", "observations", "turned (deg)", "camera", "focal (px)"], rows, left=2)


def _image_names(s: dict, final: Model | None) -> list[str]:
    names = [im.name for im in final.images.values()] if final else []
    return sorted(set(names) | set(s.get("unregistered", [])))


def _stages(page: Page, s: dict) -> None:
    stages = s.get("stages") or {}
    if not stages:
        return
    page.heading("Stages")
    page.table(["stage", "seconds", "peak memory (MB)"],
               [[k, v.get("seconds"), v.get("peak_memory_mb")] for k, v in stages.items()])


def _refinement(page: Page, s: dict) -> None:
    history = s.get("refinement") or []
    if not history:
        return
    import plotly.graph_objects as go

    page.heading("Refinement")
    header = ["iteration", "points", "observations", "track length", "reprojection error (px)",
              "median shift (px)", "added by TA", "filtered", "seconds", "features s", "refiner s", "BA s", "TA s"]
    gt = [h.get("ground_truth") for h in history]
    if any(gt):
        header += ["AUC@1°", "AUC@3°", "AUC@5°"]
    rows = []
    for h, g in zip(history, gt):
        row = [h["iteration"], h["points"], h["observations"], h["mean_track_length"], h["mean_reprojection_error"],
               h.get("median_keypoint_shift_px"), h.get("ta_added_observations"), h.get("filtered_observations"),
               h.get("seconds")]
        part = h.get("seconds_by_part") or {}
        row += [part.get(k) for k in ("features", "refiner", "bundle_adjustment", "topology_adjustment")]
        if any(gt):
            row += [_auc(g, k) for k in (1, 3, 5)]
        rows.append(row)
    page.table(header, rows)
    hist = [h for h in history if h.get("shift_histogram")]
    if hist:
        fig = go.Figure()
        for h in hist:
            e = np.asarray(h["shift_histogram"]["edges"])
            fig.add_bar(x=(e[:-1] + e[1:]) / 2, y=h["shift_histogram"]["counts"], name=f"iteration {h['iteration']}",
                        width=float(e[1] - e[0]))
        fig.update_layout(title="keypoint shift by the refiner", xaxis_title="shift (px)",
                          yaxis_title="observations", barmode="overlay", height=340, margin=dict(t=40, b=40))
        fig.update_traces(opacity=0.6)
        page.figure(fig)
    if any(gt) and s.get("ground_truth_coarse"):
        fig = go.Figure()
        series = [s["ground_truth_coarse"]] + gt
        for k in (1, 3, 5):
            fig.add_scatter(x=list(range(len(series))), y=[_auc(g, k) for g in series], mode="lines+markers",
                            name=f"AUC@{k}°")
        fig.update_layout(title="pose AUC by refinement iteration (0: coarse)", xaxis_title="iteration",
                          yaxis_title="AUC (%)", height=320, margin=dict(t=40, b=40), xaxis_dtick=1)
        page.figure(fig)


def _auc(gt, k):
    if not gt:
        return None
    auc = gt["auc"]
    for key in (k, float(k), str(k), str(float(k))):
        if key in auc:
            return auc[key]
    return None


# ---- 3D view -------------------------------------------------------------------------------------------
VIEW_PERCENTILES = (1.0, 99.0)  # the bulk of a model: this box of its points, per axis ...
VIEW_FENCE = 0.5  # ... widened by this x its largest side: points beyond are outliers, drawn on the view's border
VIEW_PAD = 0.05  # the view: the bounding box of the inliers and the camera centres, padded by this x its largest side
VIEW_EYE = (0.8, 0.8, 0.65)  # the initial viewpoint, in units of the view box: the box fills the frame
FRUSTUM_DEPTH = 0.06  # camera frusta: this x the view's largest side
OUTSIDE_COLOUR = "#ff00ff"
COLOURINGS = ("colour: image", "colour: track length", "colour: reprojection error")  # the points' menu


def scene_figure(models: list[tuple[str, Model]], seed: int = 0) -> dict:
    """Every model's points and registered cameras (frusta, the image name on hover), buttons to
    switch between the models (the last one shown) and a menu to colour the points by their image
    colour, track length or reprojection error. The view is framed on the bulk of the models
    (`view_box`): a far outlier does not shrink the model to a dot; the points outside the view are
    drawn on its border, their count in the legend. A plain plotly figure dict: per-point colours are
    too many for plotly's validation to be quick."""
    rng = np.random.default_rng(seed)
    shown = [(name, model, *_points(model, rng)) for name, model in models]
    centres = [_centres(model) for _, model, *_ in shown]
    lo, hi = view_box([xyz for _, _, xyz, *_ in shown], centres)
    depth = FRUSTUM_DEPTH * float(np.max(hi - lo))
    data, owner, point_traces, colourings = [], [], [], {c: [] for c in COLOURINGS}
    for k, (name, model, xyz, rgb, length, error) in enumerate(shown):
        visible = k == len(shown) - 1
        outside = np.any((xyz < lo) | (xyz > hi), axis=1)
        inside = xyz[~outside]
        lines, line_labels, cams, labels = _frustums(model, depth)
        point_traces.append(len(data))
        for c, values in zip(COLOURINGS, _colourings(rgb[~outside], length[~outside], error[~outside])):
            colourings[c].append(values)
        data.append({"type": "scatter3d", "mode": "markers", "name": f"{name} points", "visible": visible,
                     "showlegend": False, "hoverinfo": "skip", "x": _round(inside[:, 0]), "y": _round(inside[:, 1]),
                     "z": _round(inside[:, 2]), "marker": {"size": 2, **colourings[COLOURINGS[0]][-1]}})
        data.append({"type": "scatter3d", "mode": "lines", "name": f"{name} cameras", "visible": visible,
                     "showlegend": False, "hoverinfo": "text", "text": line_labels,
                     "x": _round(lines[:, 0]), "y": _round(lines[:, 1]), "z": _round(lines[:, 2]),
                     "line": {"color": "#d62728", "width": 2}})
        data.append({"type": "scatter3d", "mode": "markers", "name": f"{name} images", "visible": visible,
                     "showlegend": False, "hoverinfo": "text", "x": _round(cams[:, 0]), "y": _round(cams[:, 1]),
                     "z": _round(cams[:, 2]), "text": labels, "marker": {"size": 3, "color": "#d62728"}})
        owner += [k, k, k]
        if outside.any():  # on the view's border, where they lie beyond it
            far = xyz[outside]
            inset = 1e-3 * (hi - lo)  # just inside the view (plotly may clip what lies on its axis ranges' ends)
            at = np.clip(far, lo + inset, hi - inset)
            distance = np.linalg.norm(far - (lo + hi) / 2, axis=1)
            data.append({"type": "scatter3d", "mode": "markers", "visible": visible, "showlegend": True,
                         "name": f"{len(far)} of {len(xyz)} points outside the view (on its border)",
                         "hoverinfo": "text", "text": [f"outside the view: {d:.3g} from its centre" for d in distance],
                         "x": _round(at[:, 0]), "y": _round(at[:, 1]), "z": _round(at[:, 2]),
                         "marker": {"size": 5, "color": OUTSIDE_COLOUR, "symbol": "diamond"}})
            owner.append(k)
    buttons = [{"label": name, "method": "update", "args": [{"visible": [j == k for j in owner]}]}
               for k, (name, _) in enumerate(models)]
    colour_buttons = [{"label": c, "method": "restyle",
                       "args": [{f"marker.{key}": [v[key] for v in colourings[c]] for key in colourings[c][0]},
                                point_traces]}
                      for c in COLOURINGS] if shown else []
    extent = np.maximum(hi - lo, 1e-12)
    axis = {"visible": False}
    layout = {"height": 620, "margin": {"l": 0, "r": 0, "t": 30, "b": 0}, "showlegend": True,
              "legend": {"x": 0, "y": 0, "xanchor": "left", "yanchor": "bottom", "bgcolor": "rgba(255,255,255,0.7)"},
              "scene": {"aspectmode": "manual",
                        "aspectratio": dict(zip("xyz", (float(e) for e in extent / extent.max()))),
                        "camera": {"eye": dict(zip("xyz", VIEW_EYE))},  # nearer than plotly's 1.25 each
                        **{f"{a}axis": {**axis, "range": [float(lo[i]), float(hi[i])]} for i, a in enumerate("xyz")}},
              "updatemenus": [{"type": "buttons", "direction": "right", "x": 0, "y": 1.06, "xanchor": "left",
                               "active": len(models) - 1, "buttons": buttons},
                              {"type": "dropdown", "direction": "down", "x": 0, "y": 0.99, "xanchor": "left",
                               "yanchor": "top", "active": 0, "buttons": colour_buttons}]}
    return {"data": data, "layout": layout}


def view_box(points: list[np.ndarray], centres: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """`(lo, hi)`, the corners of the box the 3D view shows: per model the VIEW_PERCENTILES box of
    its points, widened by VIEW_FENCE x its largest side (points beyond it are outliers); the
    bounding box of every model's inliers and camera centres, padded by VIEW_PAD x its largest side.
    A model without outliers is shown whole."""
    kept = [c.reshape(-1, 3) for c in centres]
    for xyz in points:
        xyz = xyz.reshape(-1, 3)
        xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
        if not len(xyz):
            continue
        p_lo, p_hi = np.percentile(xyz, VIEW_PERCENTILES, axis=0)
        fence = VIEW_FENCE * float(np.max(p_hi - p_lo))
        kept.append(xyz[np.all((xyz >= p_lo - fence) & (xyz <= p_hi + fence), axis=1)])
    kept = np.concatenate(kept).astype(np.float64) if kept else np.zeros((0, 3))
    kept = kept[np.all(np.isfinite(kept), axis=1)]
    if not len(kept):
        return -np.ones(3), np.ones(3)
    lo, hi = kept.min(0), kept.max(0)
    side = float(np.max(hi - lo))
    side = side if side > 0 else 1.0
    centre = (lo + hi) / 2
    half = np.maximum((hi - lo) / 2, 0.01 * side) + VIEW_PAD * side  # a flat model keeps some depth
    return centre - half, centre + half


def _colourings(rgb: np.ndarray, length: np.ndarray, error: np.ndarray) -> list[dict]:
    """The marker settings of each of COLOURINGS for one trace of points."""
    def scale(values, title, lo):
        top = float(np.percentile(values, 95)) if len(values) else 1.0
        return {"color": [float(f"{v:.3g}") for v in values.tolist()], "colorscale": "Viridis", "showscale": True,
                "cmin": lo, "cmax": max(top, lo + 1e-6), "colorbar.title.text": title, "colorbar.len": 0.6}
    return [{"color": [f"#{r:02x}{g:02x}{b:02x}" for r, g, b in rgb.tolist()], "showscale": False},
            scale(length, "track length", 2.0), scale(error, "reprojection error (px)", 0.0)]


def _round(values: np.ndarray) -> list:
    """Coordinates for the page: 5 significant digits, NaN (a break between lines) as null."""
    return [None if not np.isfinite(v) else float(f"{v:.5g}") for v in values.tolist()]


def _points(model: Model, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Positions, colours, track lengths and reprojection errors (px) of the model's points (at most
    MAX_POINTS of them, a random subset)."""
    pts = list(model.points3D.values())
    if len(pts) > MAX_POINTS:
        pts = [pts[i] for i in np.sort(rng.choice(len(pts), MAX_POINTS, replace=False))]
    xyz = np.array([p.xyz for p in pts], np.float32).reshape(-1, 3)
    rgb = np.array([p.rgb for p in pts], np.uint8).reshape(-1, 3)
    length = np.array([len(p.track) for p in pts], np.int64)
    error = np.array([p.error for p in pts], np.float32)
    return xyz, rgb, length, error


def _registered(model: Model) -> list:
    return [im for im in model.images.values() if im.cam_from_world is not None]


def _centres(model: Model) -> np.ndarray:
    return np.array([im.cam_from_world.center for im in _registered(model)], np.float64).reshape(-1, 3)


def _frustums(model: Model, depth: float):
    """Each registered camera as a frustum `depth` deep: the line vertices (NaN rows break the
    lines) with the image name of each, the camera centres and their image names."""
    images = _registered(model)
    segs, names = [], []
    for im in images:
        cam = model.cameras[im.camera_id]
        corners = np.array([[0, 0], [cam.width, 0], [cam.width, cam.height], [0, cam.height]], float) - 0.5
        rays = np.c_[corners, np.ones(4)] @ np.linalg.inv(cam.K()).T
        world = (rays * depth - im.cam_from_world.t) @ im.cam_from_world.R  # R^T (X - t)
        c = im.cam_from_world.center
        vertices = []
        for w in world:
            vertices += [c, w, [np.nan] * 3]
        vertices += [*world, world[0], [np.nan] * 3]
        segs += vertices
        names += [im.name] * len(vertices)
    lines = np.array(segs, np.float32).reshape(-1, 3)
    return lines, names, _centres(model).astype(np.float32), [im.name for im in images]


# ---- example tracks ------------------------------------------------------------------------------------
def _examples(page: Page, coarse: Model, final: Model, load_image, net, max_edge, device, s: dict,
              feature_memo=None) -> None:
    tracks = pick_tracks(coarse, final, EXAMPLE_TRACKS)
    if not tracks:
        return
    turned = (s.get("orientation") or {}).get("turned_deg", {})
    page.heading("Example tracks")
    page.text("Each view: the image around the track's coarse location (red +) and its refined location "
              "(green o); on the query views, the refiner's heatmap from the coarse locations (the "
              "first view is the reference).", "muted")
    from ..models.refiner import MultiViewRefiner

    learned = isinstance(net, MultiViewRefiner)  # the NCC refiner has no heatmaps to show
    for t, views in enumerate(tracks):
        heat = None
        if learned and not any(turned.get(n) for n, _, _ in views):
            from .refinement import track_heatmaps

            heat = track_heatmaps(net, load_image, [n for n, _, _ in views],
                                  np.array([c for _, c, _ in views]), max_edge, device, feature_memo)
        cells = []
        for v, (name, c, r) in enumerate(views):
            tile = _tile(load_image(name), c, r, None if heat is None or v == 0 else (heat[0][v], heat[1][v]))
            shift = float(np.linalg.norm(np.asarray(r) - c))
            cells.append(f"<figure>{image_tag(tile, 10 ** 4, css='', alt=name)}<figcaption>"
                         f"{'reference' if v == 0 else 'query'}: {name}<br>shift {shift:.2f} px</figcaption></figure>")
        page.raw(f"<h4>track {t + 1} ({len(views)} views)</h4><div class='tracks'>{''.join(cells)}</div>")


def pick_tracks(coarse: Model, final: Model, k: int, max_views: int = 5):
    """Up to `k` tracks of the final model (long ones, spread over the model): per view
    (image name, coarse location, refined location)."""
    out = []
    ranked = sorted(final.points3D.items(), key=lambda kv: (-len(kv[1].track), kv[0]))
    step = max(1, len(ranked) // (4 * k)) if ranked else 1
    for pid, p in ranked[::step]:
        views = []
        for iid, idx in np.asarray(p.track, np.int64)[:max_views]:
            a, b = coarse.images.get(int(iid)), final.images.get(int(iid))
            if a is None or b is None or idx >= len(a.keypoints) or idx >= len(b.keypoints):
                break
            views.append((b.name, np.asarray(a.keypoints[idx], float), np.asarray(b.keypoints[idx], float)))
        if len(views) >= 2 and len({v[0] for v in views}) == len(views):
            out.append(views)
        if len(out) == k:
            break
    return out


def _tile(image: np.ndarray, coarse: np.ndarray, refined: np.ndarray, heat=None) -> np.ndarray:
    """The image around `coarse`, zoomed, with the heatmap (feature cells, `(p, p)` at scale `s`)
    blended in and both locations marked."""
    R, Z = PATCH_RADIUS, ZOOM
    h, w = image.shape[:2]
    cx, cy = (int(round(v)) for v in coarse)
    pad = np.pad(image, ((R + 1, R + 1), (R + 1, R + 1), (0, 0)))
    crop = pad[cy + 1:cy + 2 * R + 2, cx + 1:cx + 2 * R + 2].astype(np.float32)  # (2R+1)^2 around (cx, cy)
    big = cv2.resize(crop, None, fx=Z, fy=Z, interpolation=cv2.INTER_NEAREST)
    if heat is not None:
        hm, s = np.asarray(heat[0], np.float32), float(heat[1])
        p = hm.shape[0]
        yy, xx = np.mgrid[0:big.shape[0], 0:big.shape[1]]
        px = (xx + 0.5) / Z - 0.5 + cx - R - coarse[0]  # image offset from the coarse location
        py = (yy + 0.5) / Z - 0.5 + cy - R - coarse[1]
        ix, iy = np.round(px * s).astype(int) + p // 2, np.round(py * s).astype(int) + p // 2
        inside = (ix >= 0) & (ix < p) & (iy >= 0) & (iy < p)
        val = np.zeros(big.shape[:2], np.float32)
        val[inside] = hm[iy[inside], ix[inside]]
        val = np.clip(np.nan_to_num(val), 0, None)
        val /= max(float(val.max()), 1e-12)
        colour = cv2.applyColorMap((val * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1].astype(np.float32)
        alpha = (0.65 * np.sqrt(val))[..., None]
        big = big * (1 - alpha) + colour * alpha
    big = np.clip(big, 0, 255).astype(np.uint8).copy()

    def at(xy):
        return (int(round((xy[0] - (cx - R) + 0.5) * Z - 0.5)), int(round((xy[1] - (cy - R) + 0.5) * Z - 0.5)))

    cv2.drawMarker(big, at(coarse), (230, 40, 40), cv2.MARKER_CROSS, 14, 2)
    cv2.circle(big, at(refined), 6, (40, 220, 60), 2)
    return big
