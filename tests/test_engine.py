"""The engine (`engine=local|ray`, dfsfm/sfm/engine.py): its settings, the local engine, and runs
with 2 workers on a Ray cluster of two nodes on this machine (ray.cluster_utils) that build the
model the local run builds (same pairs, matches within 1e-3 px, refined poses within 1e-6), each
stage's workers on both nodes."""

import importlib.util
import json

import numpy as np
import pytest
from helpers import sfm_config
from hydra.utils import instantiate
from omegaconf import OmegaConf

from dfsfm.data.synthetic import SyntheticConfig, generate
from dfsfm.sfm import colmap
from dfsfm.sfm.console import print_summary
from dfsfm.sfm.engine import EngineSettings, LocalEngine, Work, chunked, make_engine
from dfsfm.sfm.match_cache import MatchCache
from dfsfm.sfm.pipeline import SfMError, run_sfm, validate_config


# ---- settings ------------------------------------------------------------------------------------
def test_the_default_is_local_and_ray_reads_its_options():
    assert validate_config(sfm_config()).engine == EngineSettings()
    assert EngineSettings.from_config(None).name == "local" and EngineSettings().device is None
    s = validate_config(sfm_config(engine="ray", **{"engine.address": "auto", "engine.num_workers": 4,
                                                     "engine.num_gpus_per_worker": 1})).engine
    assert (s.name, s.address, s.num_workers, s.num_gpus_per_worker, s.device) == ("ray", "auto", 4, 1.0, "cuda")
    assert validate_config(sfm_config(engine="ray")).engine.device == "cpu"


@pytest.mark.parametrize("values, message", [
    ({"name": "spark"}, "engine.name='spark' must be one of local, ray"),
    ({"name": "ray", "num_workers": 0}, "engine.num_workers=0 must be an integer >= 1"),
    ({"name": "ray", "num_workers": 1.5}, "engine.num_workers=1.5 must be an integer >= 1"),
    ({"name": "ray", "num_cpus_per_worker": 0}, "engine.num_cpus_per_worker=0 must be a number > 0"),
    ({"name": "ray", "num_gpus_per_worker": -1}, "engine.num_gpus_per_worker=-1 must be a number >= 0"),
    ({"name": "ray", "num_gpus_per_worker": "all"}, "engine.num_gpus_per_worker='all' must be a number"),
    ({"name": "ray", "chunk_pairs": 0}, "engine.chunk_pairs=0 must be an integer >= 1"),
    ({"name": "ray", "address": ""}, "engine.address='' must be null"),
    ({"name": "ray", "address": 7}, "engine.address=7 must be null"),
])
def test_bad_values_name_the_option(values, message):
    with pytest.raises(ValueError, match=message.replace(".", r"\.")):
        EngineSettings.from_config(OmegaConf.create(values))


def test_a_run_stops_on_a_bad_engine_option_before_anything_runs(tmp_path):
    with pytest.raises(SfMError, match=r"engine\.num_workers=0 must be"):
        run_sfm(sfm_config(output=str(tmp_path / "o"), engine="ray", **{"engine.num_workers": 0}), progress=False)
    assert not (tmp_path / "o").exists()


# ---- the local engine ----------------------------------------------------------------------------
def test_the_local_engine_runs_in_order_on_one_worker_per_key():
    built = []

    def build(*args):
        built.append(args)
        return "abcabc"

    engine = make_engine(EngineSettings())
    assert isinstance(engine, LocalEngine) and not engine.distributed and engine.describe() == {"name": "local"}
    work = Work("letters", build, ("x",))
    assert list(engine.map(work, "count", ["a", "bc", "z"])) == [(0, 2), (1, 2), (2, 0)]
    assert list(engine.map(work, "find", ["c"], shared=(3,))) == [(0, 5)]  # shared values go to every call
    assert built == [("x",)]  # built once, kept for the key
    assert list(engine.map(work, "count", ["a"], local="a")) == [(0, 1)]  # the stage's own object
    engine.release("letters")
    list(engine.map(work, "count", ["a"]))
    assert len(built) == 2
    with engine:
        pass
    assert chunked(list(range(7)), 3) == [[0, 1, 2], [3, 4, 5], [6]]


# ---- Ray -----------------------------------------------------------------------------------------
needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed")
if importlib.util.find_spec("ray") is not None:
    import ray


@needs_ray
def test_a_ray_engine_starts_ray_and_shuts_down_what_it_started():
    if ray.is_initialized():
        pytest.skip("Ray is running already")
    engine = make_engine(EngineSettings(name="ray", num_workers=2))
    try:
        assert engine.started and ray.is_initialized() and engine.distributed
        # builtins, importable on every worker: str.count / str.index on "abcabc"
        work = Work("letters", str, ("abcabc",))
        items = ["a", "b", "c", "ab", "ca", "x"]
        got = dict(engine.map(work, "count", items))
        assert got == {k: "abcabc".count(v) for k, v in enumerate(items)}
        with pytest.raises(ValueError, match="substring not found"):  # a worker's error, as its own type
            dict(engine.map(work, "index", ["a", "zz"]))
        assert engine.describe()["cluster"]["cpus"] >= 2
        engine.release("letters")  # one node: the SPREAD actors share it
        assert engine.placement["letters"]["actors"] == 2 and engine.placement["letters"]["nodes"] == 1
        assert engine.describe()["placement"] == engine.placement
    finally:
        engine.close()
    assert not ray.is_initialized()


@needs_ray
@pytest.mark.parametrize("cause, hint", [
    ("Failed to connect to GCS. ray.exceptions.AuthenticationError: RPC error: InvalidAuthToken: missing", True),
    ("Failed to connect to GCS within 60 seconds", False),
])
def test_a_cluster_that_refuses_a_missing_token_says_how_to_send_it(monkeypatch, cause, hint):
    def refuse(**kwargs):  # what ray.init raises (Ray's message is the cause of its ConnectionError)
        try:
            raise RuntimeError(cause)
        except RuntimeError as e:
            raise ConnectionError(f"Failed to connect to Ray cluster at {kwargs['address']}") from e

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", refuse)
    with pytest.raises(ValueError, match=r"engine\.address=10\.0\.0\.1:6390: Ray did not start or connect") as e:
        make_engine(EngineSettings(name="ray", address="10.0.0.1:6390"))
    assert ("RAY_AUTH_MODE=token" in str(e.value)) == hint


@pytest.fixture(scope="module")
def cluster():
    """A Ray cluster of two nodes of 1 CPU each, on this machine, for the module's runs: they join
    it by its address (`engine.address=HOST:PORT`) and leave it running. Two workers of 1 CPU each
    fit only one to a node."""
    from ray.cluster_utils import Cluster

    if ray.is_initialized():
        ray.shutdown()
    nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        nodes.add_node(num_cpus=1)
        nodes.wait_for_nodes()
        yield nodes
    finally:
        if ray.is_initialized():
            ray.shutdown()
        nodes.shutdown()


def alive(nodes) -> int:
    """The cluster's nodes whose processes all run."""
    return sum(node.remaining_processes_alive() for node in nodes.list_all_nodes())


@needs_ray
def test_auto_joins_the_cluster_and_leaves_it_running(cluster, monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)  # auto: the address the head wrote, as after `ray start`
    engine = make_engine(EngineSettings(name="ray", address="auto", num_workers=2))
    try:
        assert engine.started and engine.describe()["cluster"] == {"nodes": 2, "cpus": 2.0, "gpus": 0.0}
        got = dict(engine.map(Work("letters", str, ("abcabc",)), "count", ["a", "b", "x"]))
        assert got == {0: 2, 1: 2, 2: 0}
        engine.release("letters")
        assert engine.placement["letters"]["nodes"] == 2  # one worker on each node
        assert sorted(engine.placement["letters"]["actors_by_node"].values()) == [1, 1]
    finally:
        engine.close()
    assert not ray.is_initialized() and alive(cluster) == 2  # disconnected; the cluster runs on


@pytest.fixture(scope="module")
def runs(cluster, tmp_path_factory):
    """The same scene built by engine=local and by engine=ray with 2 workers, small chunks of pairs
    and of observations so that both workers get several; with the refiner's feature store (the
    default) and without it."""
    root = tmp_path_factory.mktemp("engine")
    scene = generate(SyntheticConfig(out=str(root / "scene"), seed=0, num_views=6, width=320, height=240,
                                     orbit_arc_deg=80.0, megadepth=False, ply=False), progress=False)
    common = {"images": str(scene), "refine.iterations": 2, "refine.ba_ta_rounds": 1,
              "refine.chunk_observations": 300, "report": "false"}
    ray_options = {"engine": "ray", "engine.address": cluster.address, "engine.num_workers": 2,
                   "engine.chunk_pairs": 4}
    out = {}
    for name, options in [("local", {}), ("ray", ray_options),
                          ("ray_no_store", {**ray_options, "refine.feature_store": "false"})]:
        cfg = sfm_config(output=str(root / name), **common, **options)
        out[name] = (run_sfm(cfg, progress=False), root / name)
        assert not ray.is_initialized() and alive(cluster) == 2  # a cluster the run joined: left running
    return out


@needs_ray
def test_ray_builds_the_local_model(runs, cluster):
    (local, ldir), (remote, rdir) = runs["local"], runs["ray"]
    assert remote["engine"]["name"] == "ray" and remote["engine"]["workers"] == 2
    assert remote["engine"]["cluster"]["cpus"] == 2 and local["engine"] == {"name": "local"}
    # two nodes, and each stage's two workers on both
    assert remote["engine"]["cluster"]["nodes"] == 2 and remote["engine"]["address"] == cluster.address
    for name in ("ray", "ray_no_store"):
        placement = runs[name][0]["engine"]["placement"]
        assert sorted(placement) == ["matcher", "refiner"], name
        for key, where in placement.items():
            assert where["actors"] == 2 and where["nodes"] == 2, (name, key, where)
        assert json.loads((runs[name][1] / "summary.json").read_text())["engine"]["placement"] == placement
    assert remote["pairs"] == local["pairs"] and remote["matches"] == local["matches"]
    # the same pairs and matches
    key = instantiate(sfm_config().matcher).config_key()
    with MatchCache(ldir / "cache", key) as a, MatchCache(rdir / "cache", key) as b:
        assert sorted(a.pairs()) == sorted(b.pairs()) and len(a.pairs()) == local["pairs"]
        for pair in a.pairs():
            x, y = a.get(pair), b.get(pair)
            assert len(x) == len(y), pair
            np.testing.assert_allclose(y.kpts0, x.kpts0, atol=1e-3)
            np.testing.assert_allclose(y.kpts1, x.kpts1, atol=1e-3)
    # several refinement chunks, spread over the workers, give the same refined model
    assert local["refinement"][0]["refined_observations"] > 3 * 300
    for name in ("ray", "ray_no_store"):
        summary, out = runs[name]
        assert [h["points"] for h in summary["refinement"]] == [h["points"] for h in local["refinement"]]
        for it in range(2):
            a = colmap.read_reconstruction(ldir / f"refined_iter{it}")
            b = colmap.read_reconstruction(out / f"refined_iter{it}")
            assert sorted(a.images) == sorted(b.images) and a.num_points3D() == b.num_points3D()
            for i in a.images:
                np.testing.assert_allclose(b.images[i].cam_from_world().matrix(),
                                           a.images[i].cam_from_world().matrix(), atol=1e-6)
            for i in a.cameras:
                np.testing.assert_allclose(b.cameras[i].params, a.cameras[i].params, rtol=1e-6)


@needs_ray
def test_the_workers_feature_counts_add_up(runs, capsys):
    local, remote = runs["local"][0]["refiner_features"], runs["ray"][0]["refiner_features"]
    # with the store: every image computed once, by one worker, over both iterations
    assert remote["images"] == local["images"] == 6
    assert remote["computed"] == 6 and remote["max_computed_per_image"] == 1
    assert remote["store"] and remote["store_mb"] == pytest.approx(local["store_mb"])
    print_summary(runs["ray"][0])
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("features"))
    assert line.startswith("features    6 images, each computed once,") and "read back from the store" in line
    # without it, each worker computes the maps of its chunks
    alone = runs["ray_no_store"][0]["refiner_features"]
    assert alone["images"] == 6 and alone["store"] is None and alone["computed"] >= 6
