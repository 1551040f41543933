"""The HTML report of an SfM run, opened in a real (headless) browser."""

import json
from pathlib import Path

import numpy as np
import pytest

import helpers
from dfsfm.data.synthetic import SyntheticConfig, generate
from dfsfm.sfm.pipeline import run_sfm


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A default run (learned refiner, two iterations) on a small synthetic scene with ground truth."""
    base = tmp_path_factory.mktemp("report")
    scene = generate(SyntheticConfig(out=str(base / "scene"), seed=7, num_views=5, width=480, height=360,
                                     orbit_arc_deg=60.0, megadepth=False, ply=False), progress=False)
    out = base / "run"
    return run_sfm(helpers.sfm_config(images=str(scene), output=str(out)), progress=False), out


def test_the_run_report_renders_in_a_browser(run, tmp_path):
    summary, out = run
    page = out / "report.html"
    assert summary["report"]["path"] == str(page) and page.is_file()
    assert 0 < summary["report"]["megabytes"] < 10
    assert json.loads((out / "summary.json").read_text())["report"] == summary["report"]
    state = helpers.open_in_browser(page, screenshot=tmp_path / "report.png")
    assert state["errors"] == []
    # the 3D view (WebGL), the keypoint-shift histogram and AUC per iteration
    assert state["plots"] == state["rendered"] == 3 and state["webgl"] == 1
    assert (tmp_path / "report.png").stat().st_size > 20000
    html = page.read_text()
    for text in ("Unregistered" if summary["unregistered"] else "Images", "Stages", "Refinement",
                 "Example tracks", "refined_iter1", "keypoint shift by the refiner", "000.png"):
        assert text in html, text
    assert html.count("<script>") >= 2 and "<script src" not in html  # plotly embedded: no network


def test_refinement_time_is_split_into_its_parts(run):
    summary, out = run
    first, second = summary["refinement"]
    for h in (first, second):
        part = h["seconds_by_part"]
        assert set(part) >= {"refiner", "bundle_adjustment", "topology_adjustment"}
        assert all(v >= 0 for v in part.values()) and sum(part.values()) <= h["seconds"] + 1e-6
    assert first["seconds_by_part"]["features"] > 0 and "features" not in second["seconds_by_part"]  # reused
    assert "BA s" in (out / "report.html").read_text()


def test_example_tracks_show_coarse_and_refined_locations(run):
    from dfsfm.data.colmap_model import read_model
    from dfsfm.sfm.run_report import pick_tracks

    _, out = run
    coarse, final = read_model(out / "coarse"), read_model(out / "refined_iter1")
    tracks = pick_tracks(coarse, final, 3)
    assert len(tracks) == 3
    for views in tracks:
        assert len(views) >= 2
        for name, c, r in views:
            assert np.linalg.norm(r - c) < 12  # the refined location is near the coarse one
    html = (out / "report.html").read_text()
    assert html.count("<h4>track ") == 3 and html.count("data:image/jpeg;base64") >= 5 + 6


def test_report_false_writes_none(tmp_path, run):
    summary, out = run
    again = run_sfm(helpers.sfm_config(images=summary["images"]["folder"], output=str(tmp_path / "o"),
                                       report=False, match_cache=str(out / "cache"),
                                       **{"refine.iterations": 0}), progress=False)
    assert "report" not in again and not (tmp_path / "o" / "report.html").exists()
