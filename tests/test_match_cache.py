"""HDF5 match cache: roundtrips, orientation, resuming after a kill, compaction, keys, odd names."""

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

import dfsfm.sfm.match_cache as match_cache
from dfsfm.sfm.match_cache import FORMAT, MatchCache
from dfsfm.sfm.matchers import Matches

REPO = Path(__file__).resolve().parents[1]


def make_matches(seed: int, n: int | None = None) -> Matches:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 40)) if n is None else n
    return Matches(rng.uniform(-0.5, 640, (n, 2)), rng.uniform(-0.5, 480, (n, 2)), rng.uniform(0, 1, n))


def assert_same(a: Matches, b: Matches) -> None:
    for name in ("kpts0", "kpts1", "scores"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype == np.float32
        np.testing.assert_array_equal(x, y)


PAIRS = [(f"img{i}.jpg", f"img{i + 1}.jpg") for i in range(6)]


def files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


# ---- basics ------------------------------------------------------------------------------------
def test_put_get_roundtrip_buffered_and_committed(tmp_path):
    cache = MatchCache(tmp_path, "k1", flush_every=100)
    data = {p: make_matches(i) for i, p in enumerate(PAIRS[:3])}
    for p, m in data.items():
        cache.put(p, m)
    assert len(cache) == 3 and files(tmp_path) == []  # still buffered
    for p, m in data.items():
        assert p in cache
        assert_same(cache.get(p), m)
    cache.close()
    assert files(tmp_path) == ["matches-k1.h5"]
    fresh = MatchCache(tmp_path, "k1")
    assert len(fresh) == 3
    for p, m in data.items():
        assert_same(fresh.get(p), m)
    with h5py.File(tmp_path / "matches-k1.h5", "r") as f:
        assert f.attrs["matcher_key"] == "k1" and f.attrs["format"] == FORMAT
        group = next(iter(f.values()))
        assert {k: group[k].dtype for k in group} == {k: np.float32 for k in ("kpts0", "kpts1", "scores")}
    with pytest.raises(KeyError):
        fresh.get(("img0.jpg", "nope.jpg"))


def test_swapped_order_get(tmp_path):
    m = make_matches(1)
    with MatchCache(tmp_path, "k1") as cache:
        cache.put(("a.jpg", "b.jpg"), m)
        assert ("b.jpg", "a.jpg") in cache
        swapped = cache.get(("b.jpg", "a.jpg"))
    assert_same(swapped, Matches(m.kpts1, m.kpts0, m.scores))
    assert_same(MatchCache(tmp_path, "k1").get(("b.jpg", "a.jpg")), swapped)


def test_put_replaces_either_orientation_and_copies(tmp_path):
    cache = MatchCache(tmp_path, "k1", flush_every=1)
    first, second = make_matches(1), make_matches(2)
    cache.put(("a", "b"), first)
    cache.put(("b", "a"), second)
    assert len(cache) == 1 and cache.pairs() == [("b", "a")]
    assert_same(cache.get(("b", "a")), second)
    cache.close()
    swapped = Matches(second.kpts1, second.kpts0, second.scores)
    assert_same(MatchCache(tmp_path, "k1").get(("a", "b")), swapped)
    # the cache keeps its own copy of what was put
    m = make_matches(3)
    kept = Matches(m.kpts0.copy(), m.kpts1.copy(), m.scores.copy())
    other = MatchCache(tmp_path, "k1", flush_every=10)
    other.put(("c", "d"), m)
    m.kpts0[:] = -7
    assert_same(other.get(("c", "d")), kept)


def test_empty_matches_roundtrip(tmp_path):
    with MatchCache(tmp_path, "k1") as cache:
        cache.put(("a", "b"), Matches.empty())
    out = MatchCache(tmp_path, "k1").get(("a", "b"))
    assert len(out) == 0 and out.kpts0.shape == (0, 2) and out.scores.dtype == np.float32


def test_names_with_slashes_spaces_and_unicode(tmp_path):
    names = [("scene/images/a b.jpg", "scene/images/ü ñ/c.png"), ("../x", "x"), ("a:b*?", "é/\\/.")]
    data = {p: make_matches(i) for i, p in enumerate(names)}
    with MatchCache(tmp_path, "k1", flush_every=2) as cache:
        for p, m in data.items():
            cache.put(p, m)
    fresh = MatchCache(tmp_path, "k1")
    assert sorted(fresh.pairs()) == sorted(names)
    for p, m in data.items():
        assert_same(fresh.get(p), m)
    assert files(tmp_path) == ["matches-k1.h5"]


def test_invalid_arguments(tmp_path):
    with pytest.raises(ValueError):
        MatchCache(tmp_path, "bad/key")
    with pytest.raises(ValueError):
        MatchCache(tmp_path, "a.part-1")
    with pytest.raises(ValueError):
        MatchCache(tmp_path, "k1", flush_every=0)
    with pytest.raises(TypeError):
        ("a", "b", "c") in MatchCache(tmp_path, "k1")


# ---- resuming ----------------------------------------------------------------------------------
def test_rerun_skips_finished_pairs(tmp_path):
    with MatchCache(tmp_path, "k1", flush_every=2) as cache:
        for i, p in enumerate(PAIRS[:4]):
            cache.put(p, make_matches(i))
    fresh = MatchCache(tmp_path, "k1")
    assert len(fresh) == 4
    wanted = [PAIRS[5], tuple(reversed(PAIRS[1])), PAIRS[4], PAIRS[0]]
    assert fresh.missing(wanted) == [PAIRS[5], PAIRS[4]]
    assert fresh.missing([list(PAIRS[2])]) == []


def test_dropping_the_cache_without_close_keeps_flushed_pairs(tmp_path):
    cache = MatchCache(tmp_path, "k1", flush_every=3)
    for i, p in enumerate(PAIRS[:5]):
        cache.put(p, make_matches(i))
    del cache  # pairs 3 and 4 were only buffered
    assert files(tmp_path) == ["matches-k1.part-1.h5"]
    fresh = MatchCache(tmp_path, "k1")
    assert fresh.missing(PAIRS[:5]) == PAIRS[3:5]
    for i, p in enumerate(PAIRS[:3]):
        assert_same(fresh.get(p), make_matches(i))


def test_exception_inside_with_block_flushes_without_compacting(tmp_path):
    with pytest.raises(RuntimeError, match="matcher failed"):
        with MatchCache(tmp_path, "k1", flush_every=10) as cache:
            cache.put(PAIRS[0], make_matches(0))
            cache.put(PAIRS[1], make_matches(1))
            raise RuntimeError("matcher failed")
    assert files(tmp_path) == ["matches-k1.part-1.h5"]
    assert MatchCache(tmp_path, "k1").missing(PAIRS[:3]) == [PAIRS[2]]


_KILLED_RUN = textwrap.dedent("""
    import os, signal, sys
    import numpy as np
    import dfsfm.sfm.match_cache as mc
    from dfsfm.sfm.matchers import Matches

    folder, mode = sys.argv[1], sys.argv[2]
    die = lambda: os.kill(os.getpid(), signal.SIGKILL)
    calls = {"write": 0}
    write_pair, commit = mc._write_pair, mc._commit

    def dying_write(*args):
        calls["write"] += 1
        if mode == "writing_shard" and calls["write"] == 6:  # second group of the third shard
            die()
        write_pair(*args)

    def dying_commit(tmp, final):
        if (mode == "before_replace" and final.name.endswith("part-3.h5")) or \\
                (mode == "compacting" and final.name == f"matches-k1.h5"):
            die()
        commit(tmp, final)

    mc._write_pair, mc._commit = dying_write, dying_commit
    cache = mc.MatchCache(folder, "k1", flush_every=2)
    for i in range(6):
        rng = np.random.default_rng(i)
        cache.put((f"img{i}.jpg", f"img{i + 1}.jpg"),
                  Matches(rng.uniform(0, 9, (5, 2)), rng.uniform(0, 9, (5, 2)), rng.uniform(0, 1, 5)))
        if mode == "buffered" and i == 4:
            die()
    cache.close()
    die()
""")


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs POSIX SIGKILL")
@pytest.mark.parametrize("mode, flushed", [("buffered", 4), ("writing_shard", 4), ("before_replace", 4),
                                           ("compacting", 6)])
def test_sigkill_mid_run_then_resume(tmp_path, mode, flushed):
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, "-c", _KILLED_RUN, str(tmp_path), mode], env=env,
                          capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    left = files(tmp_path)
    committed = [n for n in left if n.endswith(".h5")]
    assert committed == ["matches-k1.part-1.h5", "matches-k1.part-2.h5"] + (
        ["matches-k1.part-3.h5"] if mode == "compacting" else [])
    assert any(n.endswith(".tmp") for n in left) == (mode != "buffered")
    for name in committed:  # every committed file is complete and readable
        with h5py.File(tmp_path / name, "r") as f:
            assert f.attrs["matcher_key"] == "k1" and len(f) == 2

    cache = MatchCache(tmp_path, "k1")
    assert files(tmp_path) == committed  # stale temporary files are gone
    pairs = [(f"img{i}.jpg", f"img{i + 1}.jpg") for i in range(6)]
    assert cache.missing(pairs) == pairs[flushed:]
    for i in range(flushed):
        rng = np.random.default_rng(i)
        expected = Matches(rng.uniform(0, 9, (5, 2)), rng.uniform(0, 9, (5, 2)), rng.uniform(0, 1, 5))
        assert_same(cache.get(pairs[i]), expected)
    for i in range(flushed, 6):  # resume the missing pairs
        cache.put(pairs[i], make_matches(i))
    cache.close()
    assert files(tmp_path) == ["matches-k1.h5"]
    assert MatchCache(tmp_path, "k1").missing(pairs) == []


def test_failed_flush_commits_nothing_and_keeps_the_buffer(tmp_path, monkeypatch):
    calls = []

    def failing_write(*args):
        calls.append(args)
        if len(calls) == 2:
            raise OSError("disk full")
        original(*args)

    original = match_cache._write_pair
    monkeypatch.setattr(match_cache, "_write_pair", failing_write)
    cache = MatchCache(tmp_path, "k1", flush_every=10)
    cache.put(PAIRS[0], make_matches(0))
    cache.put(PAIRS[1], make_matches(1))
    with pytest.raises(OSError, match="disk full"):
        cache.flush()
    assert files(tmp_path) == []
    assert PAIRS[1] in cache
    monkeypatch.setattr(match_cache, "_write_pair", original)
    assert cache.flush() == tmp_path / "matches-k1.part-1.h5"
    assert_same(MatchCache(tmp_path, "k1").get(PAIRS[1]), make_matches(1))


def test_damaged_committed_file_is_skipped_and_not_overwritten(tmp_path):
    with MatchCache(tmp_path, "k1", flush_every=1) as cache:
        cache.put(PAIRS[0], make_matches(0))
    (tmp_path / "matches-k1.part-4.h5").write_bytes(b"not an hdf5 file")
    with pytest.warns(RuntimeWarning, match="unreadable"):
        cache = MatchCache(tmp_path, "k1", flush_every=1)
    assert PAIRS[0] in cache and len(cache) == 1
    cache.put(PAIRS[1], make_matches(1))
    assert (tmp_path / "matches-k1.part-5.h5").is_file()
    assert (tmp_path / "matches-k1.part-4.h5").read_bytes() == b"not an hdf5 file"


# ---- compaction --------------------------------------------------------------------------------
def test_compaction_merges_shards_and_consolidated_file(tmp_path):
    data = {p: make_matches(i) for i, p in enumerate(PAIRS[:5])}
    cache = MatchCache(tmp_path, "k1", flush_every=2)
    for p, m in data.items():
        cache.put(p, m)
    assert files(tmp_path) == ["matches-k1.part-1.h5", "matches-k1.part-2.h5"]
    cache.close()
    assert files(tmp_path) == ["matches-k1.h5"]
    with h5py.File(tmp_path / "matches-k1.h5", "r") as f:
        assert len(f) == 5
    # a second run adds a pair and replaces one; both end up in the new consolidated file
    second = MatchCache(tmp_path, "k1", flush_every=1)
    data[PAIRS[5]] = make_matches(50)
    second.put(PAIRS[5], data[PAIRS[5]])
    replacement = make_matches(51)
    second.put(tuple(reversed(PAIRS[0])), replacement)
    data[PAIRS[0]] = Matches(replacement.kpts1, replacement.kpts0, replacement.scores)
    assert files(tmp_path) == ["matches-k1.h5", "matches-k1.part-1.h5", "matches-k1.part-2.h5"]
    for p, m in data.items():
        assert_same(second.get(p), m)
    second.close()
    assert files(tmp_path) == ["matches-k1.h5"]
    with h5py.File(tmp_path / "matches-k1.h5", "r") as f:
        assert len(f) == 6
    third = MatchCache(tmp_path, "k1")
    assert len(third) == 6
    for p, m in data.items():
        assert_same(third.get(p), m)


# ---- keys --------------------------------------------------------------------------------------
def test_a_different_matcher_key_does_not_see_other_pairs(tmp_path):
    with MatchCache(tmp_path, "abc123") as cache:
        cache.put(PAIRS[0], make_matches(0))
    for key in ("def456", "abc123-x", "abc"):
        other = MatchCache(tmp_path, key)
        assert len(other) == 0 and other.missing(PAIRS[:1]) == PAIRS[:1]
        other.put(PAIRS[1], make_matches(1))
        other.close()
    assert len(MatchCache(tmp_path, "abc123")) == 1
    assert files(tmp_path) == ["matches-abc.h5", "matches-abc123-x.h5", "matches-abc123.h5",
                               "matches-def456.h5"]


def test_a_file_holding_another_key_is_an_error(tmp_path):
    with MatchCache(tmp_path, "k1") as cache:
        cache.put(PAIRS[0], make_matches(0))
    os.replace(tmp_path / "matches-k1.h5", tmp_path / "matches-k2.h5")
    with pytest.raises(ValueError, match="matcher_key"):
        MatchCache(tmp_path, "k2")
