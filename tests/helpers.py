"""Shared test helpers (importable from the test modules: pytest puts tests/ on the path)."""

from pathlib import Path

from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]


def sfm_config(**overrides):
    """conf/sfm.yaml composed with `key=value` overrides; COLMAP on one thread (deterministic for a
    seed) unless `num_threads` is given."""
    overrides.setdefault("num_threads", 1)
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="sfm", overrides=[f"{k}={v}" for k, v in overrides.items()])


def model_digest(folder) -> dict:
    """What two runs that built the same model agree on: registered images, their poses and
    cameras, the points (a COLMAP model folder)."""
    import numpy as np

    from dfsfm.sfm import colmap

    rec = colmap.read_reconstruction(folder)
    images = {rec.images[i].name: np.asarray(rec.images[i].cam_from_world().matrix()) for i in rec.reg_image_ids()}
    xyz = np.array(sorted(tuple(p.xyz) for p in rec.points3D.values()))
    params = {c: np.asarray(rec.cameras[c].params) for c in rec.cameras}
    return {"images": images, "xyz": xyz, "params": params}


def assert_same_model(a, b, atol=1e-6, rtol=1e-7):
    """The COLMAP models in folders `a` and `b` agree (`model_digest`) within `atol` / `rtol`
    (both 0: bit for bit)."""
    import numpy as np

    da, db = model_digest(a), model_digest(b)
    assert da["images"].keys() == db["images"].keys()
    for name in da["images"]:
        np.testing.assert_allclose(da["images"][name], db["images"][name], atol=atol, rtol=rtol)
    assert da["xyz"].shape == db["xyz"].shape
    np.testing.assert_allclose(da["xyz"], db["xyz"], atol=atol, rtol=rtol)
    assert da["params"].keys() == db["params"].keys()
    for c in da["params"]:
        np.testing.assert_allclose(da["params"][c], db["params"][c], atol=atol, rtol=rtol)


def chromium():
    """The Chromium executable, or None (`.ci/run` installs the Debian package)."""
    import shutil

    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def open_in_browser(page, screenshot=None, size=(1280, 2400)):
    """What headless Chromium makes of an HTML page written by `dfsfm.sfm.html.Page`: its
    `rendered_state` (plots, plots drawn, WebGL scenes, JavaScript errors); with `screenshot`, a PNG
    of the page is saved there. Skips the test where Chromium is not installed."""
    import subprocess

    import pytest

    from dfsfm.sfm.html import rendered_state

    exe = chromium()
    if exe is None:
        pytest.skip("Chromium is not installed (apt install chromium)")
    common = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--virtual-time-budget=20000"]
    url = Path(page).resolve().as_uri()
    dom = subprocess.run(common + ["--dump-dom", url], capture_output=True, text=True, timeout=300).stdout
    if screenshot is not None:
        subprocess.run(common + [f"--window-size={size[0]},{size[1]}", f"--screenshot={screenshot}", url],
                       capture_output=True, timeout=300, check=True)
    return rendered_state(dom)
