"""Benchmark tables (Markdown, CSV), plots and the console table.

Rows are the per-unit metric dicts of `dfsfm.eval.benchmark.unit_metrics` (plus `method`, `id`);
`summarize` averages them per method: every unit counts equally, a failed run counts with AUC 0,
registration 0 and (where measured) triangulation 0.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
from pathlib import Path

import numpy as np

from ..data.files import atomic_write_text

log = logging.getLogger("dfsfm")


def summarize(rows: list[dict], methods: list[str]) -> dict:
    """`{method: {"units", "failed", "registration_rate", "auc": {t: mean}, "accuracy": {τ: mean},
    "completeness": {τ: mean}, "seconds": {stage: mean}, "seconds_total"}}`."""
    out = {}
    for m in methods:
        rs = [r for r in rows if r["method"] == m]
        if not rs:
            continue
        s = {"units": len(rs), "failed": sum(r["status"] != "ok" for r in rs),
             "registration_rate": float(np.mean([r["registration_rate"] for r in rs])),
             "auc": {t: float(np.mean([r["auc"][t] for r in rs])) for t in rs[0]["auc"]},
             "points": float(np.mean([r["points"] for r in rs]))}
        focal = [r["focal_error_pct"] for r in rs if r.get("focal_error_pct") is not None]
        s["focal_error_pct"] = float(np.median(focal)) if focal else None  # median over units
        tri = [r["triangulation"] for r in rs if "triangulation" in r]
        if tri:
            labels = tri[0]["thresholds"]
            for kind in ("accuracy", "completeness"):
                s[kind] = {t: float(np.mean([x[kind][t] for x in tri if t in x[kind]])) for t in labels}
            s["triangulation_relative"] = tri[0]["relative"]
        # mean AUC per refinement iteration (0: coarse), over the units that reached it
        n_iter = max((len(r.get("per_iteration", [])) for r in rs), default=0)
        if n_iter > 1:
            s["auc_per_iteration"] = [
                {t: float(np.mean([r["per_iteration"][k]["auc"][t] if len(r.get("per_iteration", [])) > k else 0.0
                                   for r in rs])) for t in rs[0]["auc"]} for k in range(n_iter)]
        stages = sorted({k for r in rs for k in r["seconds"]})
        s["seconds"] = {k: float(np.mean([r["seconds"].get(k, 0.0) for r in rs])) for k in stages}
        s["seconds_total"] = float(np.mean([r["seconds_total"] for r in rs]))
        out[m] = s
    return out


def _tau_label(t: str, relative: bool) -> str:
    v = float(t)
    if relative:
        return f"{v * 100:g}%"
    return f"{v * 100:g}cm" if v < 1 else f"{v:g}m"


def _pct(value) -> str:
    return "-" if value is None else f"{value:.1f}"


def summary_table(results: dict) -> list[list[str]]:
    """Header + one row per method of the mean metrics."""
    summ = results["summary"]
    if not summ:
        return [["method"]]
    first = next(iter(summ.values()))
    aucs = list(first["auc"])
    header = ["method", "units", "failed", "reg. %"] + [f"AUC@{float(t):g}°" for t in aucs]
    tri_labels = list(first.get("accuracy", {}))
    rel = first.get("triangulation_relative", False)
    header += [f"acc@{_tau_label(t, rel)}" for t in tri_labels]
    header += [f"comp@{_tau_label(t, rel)}" for t in tri_labels]
    header += ["focal err. %", "points", "time s"]
    table = [header]
    for m, s in summ.items():
        row = [m, str(s["units"]), str(s["failed"]), f"{s['registration_rate']:.1f}"]
        row += [f"{s['auc'][t]:.1f}" for t in aucs]
        row += [f"{s.get('accuracy', {}).get(t, float('nan')):.1f}" for t in tri_labels]
        row += [f"{s.get('completeness', {}).get(t, float('nan')):.2f}" for t in tri_labels]
        row += [_pct(s.get("focal_error_pct")), f"{s['points']:.0f}", f"{s['seconds_total']:.1f}"]
        table.append(row)
    return table


def iteration_table(results: dict) -> list[list[str]]:
    """Mean pose AUC per refinement iteration of the refined methods (empty when none)."""
    series = {m: s["auc_per_iteration"] for m, s in results["summary"].items() if "auc_per_iteration" in s}
    if not series:
        return []
    ts = list(next(iter(series.values()))[0])
    table = [["method", "iteration"] + [f"AUC@{float(t):g}°" for t in ts]]
    for m, per in series.items():
        for k, a in enumerate(per):
            table.append([m, str(k)] + [f"{a[t]:.1f}" for t in ts])
    return table


def observation_table(results: dict) -> list[list[str]]:
    """Per run and refinement iteration, the model's tracks against true depth
    (`dfsfm.eval.observations`; empty when no scene has depth maps)."""
    from .observations import WRONG_PX

    rows = [["scene", "method", "iteration", "queries", f"wrong (> {WRONG_PX:g} px)", "median px (right ones)",
             "<1px", "<2px"]]

    for r in units_in_order(results):
        for it in r.get("per_iteration", []):
            o = it.get("observations")
            if o is None:
                continue
            med = "-" if o["median_px"] is None else f"{o['median_px']:.2f}"
            rows.append([r["id"], r["method"], str(it["iteration"]), str(o["queries"]), _pct_share(o["wrong"]), med,
                         _pct_share(o["within_1px"]), _pct_share(o["within_2px"])])
    return rows if len(rows) > 1 else []


def reprojection_table(results: dict) -> list[list[str]]:
    """Per run and refinement iteration, the reprojection error of the model's tracks triangulated
    with the true cameras (`dfsfm.eval.observations.true_camera_reprojection`; empty without them)."""
    rows = [["scene", "method", "iteration", "observations", "median px", "<0.5px", "<1px"]]
    for r in units_in_order(results):
        for it in r.get("per_iteration", []):
            o = it.get("true_camera_reprojection")
            if not o or not o["observations"]:
                continue
            rows.append([r["id"], r["method"], str(it["iteration"]), str(o["observations"]),
                         f"{o['median_px']:.3f}", f"{100 * o['within_0.5px']:.1f}%", f"{100 * o['within_1px']:.1f}%"])
    return rows if len(rows) > 1 else []


def uncertainty_table(results: dict) -> list[list[str]]:
    """Per run and refinement iteration, the refiner's uncertainty against the true error of its
    query observations, by sigma quantile (`dfsfm.eval.observations.uncertainty_checks`; empty
    without depth maps or uncertainty files)."""
    rows = [["scene", "method", "iteration", "sigma quantiles", "sigma px", "queries", "median error px",
             "> 2 px", "> 5 px"]]
    for r in units_in_order(results):
        for it in r.get("uncertainty") or []:
            for b in it["bins"]:
                rows.append([r["id"], r["method"], str(it["iteration"]),
                             f"{100 * b['quantiles'][0]:.0f}-{100 * b['quantiles'][1]:.0f} %",
                             f"{b['sigma_px'][0]:.2f}-{b['sigma_px'][1]:.2f}", str(b["observations"]),
                             "-" if b["median_error_px"] is None else f"{b['median_error_px']:.2f}",
                             _pct_share(b["over_2px"]), _pct_share(b["over_5px"])])
    return rows if len(rows) > 1 else []


def _pct_share(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}%"


def units_in_order(results: dict) -> list[dict]:
    """The runs by scene, then in the order of the methods."""
    return sorted(results["units"], key=lambda r: (r["id"], list(results["summary"]).index(r["method"])))


def per_unit_table(results: dict) -> list[list[str]]:
    rows = results["units"]
    if not rows:
        return [["scene"]]
    aucs = list(rows[0]["auc"])
    graded = any("verified_pairs" in r for r in rows)  # scenes with true intrinsics: wrong verified pairs
    header = (["scene", "method", "reg."] + [f"AUC@{float(t):g}°" for t in aucs]
              + ["focal err. %"] + (["wrong pairs"] if graded else []) + ["points", "time s", "status"])
    table = [header]
    for r in units_in_order(results):
        table.append([r["id"], r["method"], f"{r['registered']}/{r['images']}"]
                     + [f"{r['auc'][t]:.1f}" for t in aucs]
                     + [_pct(r.get("focal_error_pct"))] + ([_wrong_pairs(r.get("verified_pairs"))] if graded else [])
                     + [str(r["points"]), f"{r['seconds_total']:.1f}",
                        r["status"] + (f", {len(r['warnings'])} warning(s)" if r.get("warnings") else "")
                        + (f", by {r['fallback_matcher']}" if r.get("fallback_matcher") else "")
                        + (" (cached)" if r["cached"] else "")])
    return table


def _wrong_pairs(v: dict | None) -> str:
    """'wrong / verified pairs' of a run's graded pairs (`pair_truth.pair_counts`), '-' without."""
    return "-" if not v else f"{v['wrong']}/{v['right'] + v['wrong']}"


def markdown(table: list[list[str]]) -> str:
    head, *body = table
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" if i == 0 else "---:" for i in range(len(head))) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in body]
    return "\n".join(lines)


def _csv(table: list[list[str]]) -> str:
    buf = io.StringIO()
    csv.writer(buf).writerows(table)
    return buf.getvalue()


def per_unit_csv(results: dict) -> str:
    """One row per (method, unit) with every scalar metric and each stage's seconds."""
    rows = results["units"]
    stages = sorted({k for r in rows for k in r["seconds"]})
    aucs = list(rows[0]["auc"]) if rows else []
    tri = next((r["triangulation"]["thresholds"] for r in rows if "triangulation" in r), [])
    header = (["method", "scene", "bag", "images", "registered", "registration_rate", "status"]
              + [f"auc@{t}" for t in aucs] + [f"accuracy@{t}" for t in tri] + [f"completeness@{t}" for t in tri]
              + ["focal_error_pct", "verified_pairs_right", "verified_pairs_wrong", "points", "seconds_total"]
              + [f"seconds_{s}" for s in stages] + ["run_dir"])
    table = [header]
    for r in rows:
        t = r.get("triangulation", {})
        table.append([r["method"], r["scene"], r["bag"] or "", r["images"], r["registered"],
                      f"{r['registration_rate']:.2f}", r["status"]]
                     + [f"{r['auc'][a]:.3f}" for a in aucs]
                     + [f"{t['accuracy'][x]:.3f}" if t else "" for x in tri]
                     + [f"{t['completeness'][x]:.3f}" if t else "" for x in tri]
                     + ["" if r.get("focal_error_pct") is None else f"{r['focal_error_pct']:.3f}"]
                     + [r["verified_pairs"][k] if r.get("verified_pairs") else "" for k in ("right", "wrong")]
                     + [r["points"], f"{r['seconds_total']:.2f}"]
                     + [f"{r['seconds'].get(s, 0.0):.2f}" for s in stages] + [r["run_dir"]])
    return _csv([[str(c) for c in row] for row in table])


def _pyplot():
    """matplotlib.pyplot on the Agg backend, or None (with a warning) when it is not installed."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("matplotlib is not installed: no plots (pip install matplotlib==3.11.2)")
        return None
    return plt


def _save(plt, fig, path: Path) -> None:
    """Write `fig` to `path` as PNG atomically and close it."""
    fig.tight_layout()
    tmp = path.with_name(".tmp-" + path.name)
    fig.savefig(tmp, format="png")
    plt.close(fig)
    os.replace(tmp, path)


def plot_auc_vs_threshold(results: dict, path: Path, max_threshold: float = 20.0) -> bool:
    """Mean pose AUC over units against the threshold (1..max°), one curve per method; False when
    matplotlib is not installed."""
    plt = _pyplot()
    if plt is None:
        return False
    from ..geometry.pose_errors import pose_auc

    ts = np.linspace(1.0, max_threshold, 39)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for m in results["summary"]:
        curves = []
        for r in results["units"]:
            if r["method"] != m:
                continue
            e = np.array([np.inf if x is None else x for x in r["pair_errors_deg"]], dtype=np.float64)
            curves.append(list(pose_auc(e, tuple(ts)).values()))
        ax.plot(ts, np.mean(curves, axis=0), label=m, marker="o", markersize=2)
    ax.set_xlabel("threshold (degrees)")
    ax.set_ylabel("pose AUC (%)")
    ax.set_ylim(0, 100)
    ax.set_title(f"pose AUC vs threshold, {results['dataset']}")
    ax.grid(alpha=0.3)
    ax.legend()
    _save(plt, fig, path)
    return True


def plot_auc_vs_iteration(results: dict, path: Path) -> bool:
    """Mean pose AUC per refinement iteration (0 = coarse model), one line per method and
    threshold; False when matplotlib is missing or no method was refined."""
    series = {m: s["auc_per_iteration"] for m, s in results["summary"].items() if "auc_per_iteration" in s}
    if not series:
        return False
    plt = _pyplot()
    if plt is None:
        return False
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for m, per in series.items():
        for t in per[0]:
            ax.plot(range(len(per)), [p[t] for p in per], marker="o", label=f"{m} AUC@{float(t):g}°")
    ax.set_xlabel("refinement iteration (0: coarse)")
    ax.set_ylabel("pose AUC (%)")
    ax.set_ylim(0, 100)
    ax.set_xticks(range(max(len(p) for p in series.values())))
    ax.set_title(f"pose AUC per refinement iteration, {results['dataset']}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    _save(plt, fig, path)
    return True


def write_report(results: dict, folder: Path, plots: bool = True, html: bool = True) -> dict[str, str]:
    """Write summary.md, summary.csv, per_scene.csv, results.json (+ the plots, and with `html`
    report.html) into `folder`."""
    folder = Path(folder)
    files = {}
    summ, units = summary_table(results), per_unit_table(results)
    md = f"# {results['dataset']}\n\n" + markdown(summ) + "\n"
    it = iteration_table(results)
    if it:
        md += "\n## per refinement iteration (0: coarse)\n\n" + markdown(it) + "\n"
    md += "\n## per scene\n\n" + markdown(units) + "\n"
    rep = reprojection_table(results)
    if rep:
        md += ("\n## the models' tracks triangulated with the true cameras (reprojection error)\n\n"
               + markdown(rep) + "\n")
    obs = observation_table(results)
    if obs:
        md += ("\n## the models' tracks against true depth (query observations vs the reference's true "
               "correspondence)\n\n" + markdown(obs) + "\n")
    unc = uncertainty_table(results)
    if unc:
        md += ("\n## the refiner's uncertainty against the true error of its query observations (by sigma "
               "quantile)\n\n" + markdown(unc) + "\n")
    from .pair_recall import recall_table

    pairs = recall_table(results)
    if pairs:
        md += ("\n## retrieval pairs: the share of the pairs each model uses (>= 15 shared points) that "
               "retrieval top k selects, and the share of all pairs it selects\n\n" + markdown(pairs) + "\n")
    for name, text in (("summary.md", md), ("summary.csv", _csv(summ)), ("per_scene.csv", per_unit_csv(results))):
        atomic_write_text(folder / name, text)
        files[name] = str(folder / name)
    if plots and plot_auc_vs_threshold(results, folder / "auc_vs_threshold.png"):
        files["auc_vs_threshold.png"] = str(folder / "auc_vs_threshold.png")
    if plots and plot_auc_vs_iteration(results, folder / "auc_vs_iteration.png"):
        files["auc_vs_iteration.png"] = str(folder / "auc_vs_iteration.png")
    if html:
        files["report.html"] = str(write_html_report(results, folder))
    files["results.json"] = str(folder / "results.json")
    atomic_write_text(folder / "results.json", json.dumps({**results, "files": files}, indent=2))
    return files


def print_results(results: dict) -> None:
    print(markdown(summary_table(results)))
    print()
    it = iteration_table(results)
    if it:
        print(markdown(it))
        print()
    print(markdown(per_unit_table(results)))
    print(f"\nreport: {results['report_dir']} (summary.md, summary.csv, per_scene.csv, "
          + "".join(f"{f}, " for f in ("report.html", "auc_vs_threshold.png", "auc_vs_iteration.png")
                    if f in results.get("files", {}))
          + "scenes/, results.json)")


def write_html_report(results: dict, folder: Path) -> Path:
    """`folder/report.html`: the summary, per-iteration and per-scene tables, AUC vs threshold and AUC
    vs refinement iteration as interactive plots, and a link to each run's own report."""
    import plotly.graph_objects as go

    from ..geometry.pose_errors import pose_auc
    from ..sfm.html import Page, link

    folder = Path(folder)
    page = Page(f"dfsfm benchmark: {results['dataset']}")
    summ = summary_table(results)
    page.heading("Summary")
    page.table(summ[0], summ[1:])
    ts = np.linspace(1.0, 20.0, 39)
    fig = go.Figure()
    for m in results["summary"]:
        curves = [list(pose_auc(np.array([np.inf if x is None else x for x in r["pair_errors_deg"]], np.float64),
                                tuple(ts)).values()) for r in results["units"] if r["method"] == m]
        if curves:
            fig.add_scatter(x=ts, y=np.mean(curves, axis=0), mode="lines+markers", name=m)
    fig.update_layout(title="mean pose AUC vs threshold", xaxis_title="threshold (degrees)",
                      yaxis_title="pose AUC (%)", yaxis_range=[0, 100], height=380, margin=dict(t=40, b=40))
    page.figure(fig)
    it = iteration_table(results)
    series = {m: s["auc_per_iteration"] for m, s in results["summary"].items() if "auc_per_iteration" in s}
    if it and series:
        page.heading("Per refinement iteration (0: coarse)")
        page.table(it[0], it[1:])
        fig = go.Figure()
        for m, per in series.items():
            for t in per[0]:
                fig.add_scatter(x=list(range(len(per))), y=[p[t] for p in per], mode="lines+markers",
                                name=f"{m} AUC@{float(t):g}°")
        fig.update_layout(title="mean pose AUC per refinement iteration", xaxis_title="iteration (0: coarse)",
                          yaxis_title="pose AUC (%)", yaxis_range=[0, 100], height=380, margin=dict(t=40, b=40))
        page.figure(fig)
    units = per_unit_table(results)
    page.heading("Per scene")
    rows = []
    for row, unit in zip(units[1:], units_in_order(results)):
        run = Path(unit["run_dir"]) / "report.html"
        rows.append(row + [link(os.path.relpath(run, folder), "run report") if run.is_file() else ""])
    page.table(units[0] + ["run"], rows, left=2)
    return page.write(folder / "report.html")
