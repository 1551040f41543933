"""The run report's 3D view (`dfsfm.sfm.run_report.scene_figure`): framed on the bulk of the model
however far an outlier lies, the outliers still shown, frusta to the model's scale, colour menus."""

import re
import subprocess

import numpy as np
import pytest

import helpers
from dfsfm.data.colmap_model import ImageRecord, Model, Point3D
from dfsfm.geometry import Camera
from dfsfm.geometry.pose import look_at
from dfsfm.sfm.html import Page
from dfsfm.sfm.run_report import scene_figure

BULK = 2000


def make_model(outlier=None, seed=0, shift=0.0) -> Model:
    """Six cameras on an arc of radius 4 around a cloud of BULK points within about 2 units of the
    origin; with `outlier`, one more point there."""
    rng = np.random.default_rng(seed)
    model = Model()
    model.cameras[1] = Camera("PINHOLE", 640, 480, np.array([500.0, 500.0, 319.5, 239.5]))
    for i, angle in enumerate(np.linspace(-0.8, 0.8, 6)):
        eye = np.array([4 * np.sin(angle), -4 * np.cos(angle), 1.0])
        model.images[i + 1] = ImageRecord(f"{i:03d}.png", 1, look_at(eye, np.zeros(3)))
    model.images[7] = ImageRecord("unregistered.png", 1, None)
    xyz = np.clip(rng.normal(0, 0.5, (BULK, 3)), -2, 2) + shift
    if outlier is not None:
        xyz = np.vstack([xyz, outlier])
    for j, p in enumerate(xyz):
        length = int(rng.integers(2, 7))
        track = np.stack([rng.choice(np.arange(1, 7), length, replace=False), np.arange(length)], 1)
        model.points3D[j + 1] = Point3D(p, track, rng.integers(0, 256, 3).astype(np.uint8),
                                        float(rng.uniform(0.1, 2.0)))
    return model


def ranges(fig):
    scene = fig["layout"]["scene"]
    return np.array([scene[f"{a}axis"]["range"] for a in "xyz"]).T  # (2, 3): lo, hi


def points_of(model):
    return np.array([p.xyz for p in model.points3D.values()])


def centres_of(model):
    return np.array([im.cam_from_world.center for im in model.images.values() if im.cam_from_world is not None])


def trace(fig, name):
    (t,) = [t for t in fig["data"] if t.get("name") == name]
    return t


def outside_traces(fig):
    return [t for t in fig["data"] if "outside the view" in t.get("name", "")]


def test_a_far_outlier_does_not_shrink_the_view():
    outlier = 100 * np.array([2.0, 0.5, 0.3])  # ~100x farther out than the bulk
    model = make_model(outlier)
    fig = scene_figure([("coarse", model)])
    lo, hi = ranges(fig)
    bulk, cams = points_of(model)[:BULK], centres_of(model)
    assert fig["layout"]["scene"]["aspectmode"] == "manual"
    for inside in (bulk, cams):
        assert np.all(inside >= lo) and np.all(inside <= hi)
    assert not np.all((outlier >= lo) & (outlier <= hi))
    everything = np.vstack([bulk, cams])
    framed = everything.max(0) - everything.min(0)
    assert np.all(hi - lo <= 1.2 * framed.max())  # the bulk and the cameras fill the view, padded a little
    ratio = fig["layout"]["scene"]["aspectratio"]
    np.testing.assert_allclose([ratio[a] for a in "xyz"], (hi - lo) / (hi - lo).max(), rtol=1e-6)
    # the bulk is drawn as it is, the outlier on the view's border, counted in the legend
    assert len(trace(fig, "coarse points")["x"]) == BULK
    (far,) = outside_traces(fig)
    assert far["showlegend"] and far["name"].startswith(f"1 of {BULK + 1} points outside the view")
    at = np.array([far["x"], far["y"], far["z"]], float).T[0]
    assert np.all(at >= lo) and np.all(at <= hi)
    assert np.isclose(at[0], hi[0], atol=0.01 * (hi - lo).max())  # where the outlier left the box
    assert far["marker"]["color"] != "#d62728"  # not the cameras' red
    assert float(re.search(r"([\d.]+) from", far["text"][0]).group(1)) > 100  # on hover: how far it really is


def test_frusta_follow_the_model_and_name_their_image():
    model = make_model(100 * np.array([2.0, 0.5, 0.3]))
    fig = scene_figure([("coarse", model)])
    lo, hi = ranges(fig)
    side = (hi - lo).max()
    lines = trace(fig, "coarse cameras")
    vertices = np.array([[np.nan if v is None else v for v in lines[a]] for a in "xyz"], float).T
    vertices = vertices[np.all(np.isfinite(vertices), axis=1)]
    cams = centres_of(model)
    reach = np.linalg.norm(vertices[:, None] - cams[None], axis=2).min(1).max()  # a corner from its camera
    assert 0.01 * side < reach < 0.2 * side  # to the bulk's scale, not the outlier's (200 units)
    assert lines["hoverinfo"] == "text" and set(lines["text"]) == {f"{i:03d}.png" for i in range(6)}
    images = trace(fig, "coarse images")
    assert images["text"] == [f"{i:03d}.png" for i in range(6)] and "unregistered.png" not in images["text"]


def test_the_points_are_coloured_by_image_colour_track_length_or_error():
    coarse, refined = make_model(), make_model(seed=1)
    fig = scene_figure([("coarse", coarse), ("refined_iter1", refined)])
    models_menu, colour_menu = fig["layout"]["updatemenus"]
    labels = [b["label"] for b in colour_menu["buttons"]]
    assert labels == ["colour: image", "colour: track length", "colour: reprojection error"]
    points = [i for i, t in enumerate(fig["data"]) if t["name"].endswith(" points")]
    for button in colour_menu["buttons"]:
        style, indices = button["args"]
        assert button["method"] == "restyle" and indices == points
        assert all(len(colours) == BULK for colours in style["marker.color"])
    by = {b["label"].split(": ")[1]: b["args"][0] for b in colour_menu["buttons"]}
    for k, model in enumerate((coarse, refined)):
        np.testing.assert_array_equal(by["track length"]["marker.color"][k],
                                      [len(p.track) for p in model.points3D.values()])
        np.testing.assert_allclose(by["reprojection error"]["marker.color"][k],
                                   [p.error for p in model.points3D.values()], rtol=1e-2)
    assert by["track length"]["marker.showscale"] == [True, True] and by["image"]["marker.showscale"] == [False] * 2
    first = next(iter(coarse.points3D.values())).rgb
    assert by["image"]["marker.color"][0][0] == "#{:02x}{:02x}{:02x}".format(*first)
    # the coarse / per-iteration buttons still switch the whole model
    assert [b["label"] for b in models_menu["buttons"]] == ["coarse", "refined_iter1"]
    assert models_menu["active"] == 1
    for k, button in enumerate(models_menu["buttons"]):
        visible = button["args"][0]["visible"]
        assert len(visible) == len(fig["data"])
        assert [t["name"].split()[0] for t, v in zip(fig["data"], visible) if v] == [("coarse", "refined_iter1")[k]] * 3
    assert [t["visible"] for t in fig["data"]] == models_menu["buttons"][1]["args"][0]["visible"]


def test_a_model_without_outliers_is_framed_on_all_its_points():
    model = make_model()
    fig = scene_figure([("coarse", model)])
    lo, hi = ranges(fig)
    everything = np.vstack([points_of(model), centres_of(model)])
    assert np.all(everything >= lo) and np.all(everything <= hi)
    assert np.all(hi - lo <= 1.2 * (everything.max(0) - everything.min(0)).max())
    assert outside_traces(fig) == [] and len(trace(fig, "coarse points")["x"]) == BULK


def test_each_models_outliers_are_shown_with_it():
    coarse = make_model(100 * np.array([0.0, 0.0, 3.0]))
    refined = make_model(seed=1)
    fig = scene_figure([("coarse", coarse), ("refined_iter1", refined)])
    (far,) = outside_traces(fig)
    models_menu = fig["layout"]["updatemenus"][0]
    index = fig["data"].index(far)
    assert [b["args"][0]["visible"][index] for b in models_menu["buttons"]] == [True, False]
    assert far["visible"] is False  # the last model is shown first


def test_the_view_works_in_a_browser(tmp_path):
    """The page stays self-contained, and every button of both menus is applied by plotly.js."""
    exe = helpers.chromium()
    if exe is None:
        pytest.skip("Chromium is not installed (apt install chromium)")
    page = Page("scene")
    models = [("coarse", make_model(100 * np.array([2.0, 0.5, 0.3]))), ("refined_iter1", make_model())]
    page.figure(scene_figure(models))
    page.raw("""<script>
window.addEventListener('load', function () { setTimeout(function () {
  var gd = document.getElementById('fig1'), steps = [];
  gd.layout.updatemenus.forEach(function (menu) {
    menu.buttons.forEach(function (b) { steps.push(b); });
  });
  var chain = Promise.resolve();
  steps.forEach(function (b) {
    chain = chain.then(function () { return Plotly[b.method].apply(null, [gd].concat(b.args)); });
  });
  chain.then(function () {
    var shown = gd.data.filter(function (t) { return t.visible === true; }).map(function (t) { return t.name; });
    document.body.setAttribute('data-menus', steps.length + ':' + gd.data[0].marker.colorscale + ':' + shown.join('|'));
  }).catch(function (e) { setTimeout(function () { throw e; }); });
}, 300); });
</script>""")
    path = page.write(tmp_path / "scene.html")
    text = path.read_text()
    assert "<script src" not in text
    state = helpers.open_in_browser(path)
    assert state["errors"] == [] and state["plots"] == state["rendered"] == 1 and state["webgl"] == 1
    dom = subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=20000",
                          "--dump-dom", path.resolve().as_uri()], capture_output=True, text=True, timeout=300).stdout
    menus = re.search(r'data-menus="([^"]*)"', dom)
    assert menus, "the menus' script did not finish"
    count, colourscale, shown = menus.group(1).split(":")
    assert count == "5" and colourscale == "Viridis"  # 2 models + 3 colourings; the last one: an error scale
    assert shown.split("|") == ["refined_iter1 points", "refined_iter1 cameras", "refined_iter1 images"]
