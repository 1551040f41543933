"""Per-pair match results in HDF5, keyed by image pair and matcher configuration; crash-safe, resumable.

Layout of a cache folder for one ``matcher_key`` (e.g. `PairMatcher.config_key()`)::

    matches-<key>.h5              consolidated results
    matches-<key>.part-<n>.h5     shards, one per flush, n = 1, 2, ...
    matches-<key>.<...>.tmp       being written; never read, removed when a cache opens

Every file is written under a temporary name in the same folder, flushed to disk and then
`os.replace`d onto its committed name, so a killed run leaves either a complete committed file or
a temporary one, never a half-written file under a committed name. `MatchCache.close` (or leaving
the ``with`` block normally) merges the consolidated file and all shards into a new consolidated
file (same temp + replace dance) and then deletes the shards; a crash in between only leaves shards
whose pairs are also in the consolidated file, which the next open reads without harm.

Inside a file:
- file attributes ``format`` (`FORMAT`) and ``matcher_key``. A file under our name whose
  ``matcher_key`` differs from the cache's is an error (`ValueError`): it means files were renamed
  or mixed up, and silently using or overwriting them would be wrong. Different keys use different
  file names, so changing matcher options never reuses stale matches.
- one group per unordered pair, named by the SHA-1 of the JSON list of the two names sorted (image
  names may hold ``/``, spaces or anything else); attributes ``name0``, ``name1`` give the
  orientation in which the pair was stored; datasets ``kpts0 (M, 2)``, ``kpts1 (M, 2)``,
  ``scores (M,)``, all ``float32``, the `Matches` convention (pixels of the original images, centre
  of the top-left pixel at ``(0, 0)``).

  Each group's attribute ``sha1`` is the SHA-1 of the three datasets' little-endian float32 bytes;
  `MatchCache.get` checks it (and shapes, finite values) and raises `CorruptEntryError` naming the
  file and pair, so that a caller can recompute the pair (`discard`, then `put`).

Reading order at open: the consolidated file, then shards by increasing ``n``; a later entry of a
pair (either orientation) replaces an earlier one. A committed file that cannot be opened (damaged
outside this code) is skipped with a warning and its pairs count as missing; a damaged shard is left
in place, a damaged consolidated file is replaced at the next compaction.

One writer per folder and key at a time: opening a cache removes the temporary files of its key,
which would break a second process writing to the same cache.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import h5py
import numpy as np

from dfsfm.sfm.matchers import Matches

FORMAT = "dfsfm-match-cache/1"
Pair = tuple[str, str]
_KEY_RE = re.compile(r"[A-Za-z0-9_-]+")
_DATASETS = ("kpts0", "kpts1", "scores")


@dataclass(frozen=True)
class _Entry:
    """Where a committed pair lives: file, group, and the orientation it was stored in."""

    path: Path
    group: str
    pair: Pair


def _canonical(pair: Iterable[str]) -> Pair:
    pair = tuple(pair)
    if len(pair) != 2 or not all(isinstance(n, str) for n in pair):
        raise TypeError(f"a pair is two image names (str, str), got {pair!r}")
    return (pair[0], pair[1]) if pair[0] <= pair[1] else (pair[1], pair[0])


def _group_name(canonical: Pair) -> str:
    return hashlib.sha1(json.dumps(list(canonical)).encode("utf-8")).hexdigest()


class MatchCache:
    """Committed and buffered `Matches` of image pairs for one matcher configuration.

    Args:
        folder: directory of the cache files (created if missing).
        matcher_key: identifies the matcher configuration; letters, digits, ``_`` and ``-`` only.
        flush_every: `put` writes a new shard once this many pairs are buffered.

    `put` buffers in memory; pairs reach disk at `flush` (every `flush_every` puts, at `close`,
    and when a ``with`` block ends, also by an exception). Pairs put after the last flush are lost
    if the process dies or the object is dropped without `close`; a new cache on the same folder
    then reports exactly the flushed pairs as present. Leaving a ``with`` block by an exception
    flushes but does not compact.
    """

    def __init__(self, folder: str | os.PathLike, matcher_key: str, flush_every: int = 32):
        if not isinstance(matcher_key, str) or not _KEY_RE.fullmatch(matcher_key):
            raise ValueError(f"matcher_key must be letters, digits, '_' or '-', got {matcher_key!r}")
        if int(flush_every) < 1:
            raise ValueError(f"flush_every must be >= 1, got {flush_every}")
        self.folder = Path(folder)
        self.matcher_key = matcher_key
        self.flush_every = int(flush_every)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._index: dict[Pair, _Entry] = {}
        self._buffer: dict[Pair, tuple[Pair, Matches]] = {}
        self._shards: list[Path] = []  # committed shards that were read (and may be compacted away)
        self._next_part = 1
        self._remove_temporaries()
        self._load()

    # ---- file names ------------------------------------------------------------------------------
    @property
    def consolidated_path(self) -> Path:
        return self.folder / f"matches-{self.matcher_key}.h5"

    def shard_path(self, n: int) -> Path:
        return self.folder / f"matches-{self.matcher_key}.part-{int(n)}.h5"

    def _temporary_path(self, final: Path) -> Path:
        return final.with_name(f"{final.name}.{os.getpid()}.tmp")

    def _is_temporary(self, name: str) -> bool:
        return name.startswith(f"matches-{self.matcher_key}.") and name.endswith(".tmp")

    def _shard_number(self, name: str) -> int | None:
        match = re.fullmatch(rf"matches-{re.escape(self.matcher_key)}\.part-(\d+)\.h5", name)
        return int(match.group(1)) if match else None

    # ---- opening -------------------------------------------------------------------------------------
    def _remove_temporaries(self) -> None:
        for path in self.folder.iterdir():
            if path.is_file() and self._is_temporary(path.name):
                path.unlink(missing_ok=True)

    def _load(self) -> None:
        shards = sorted((n, p) for p in self.folder.iterdir()
                        if (n := self._shard_number(p.name)) is not None and p.is_file())
        if shards:
            self._next_part = shards[-1][0] + 1  # unreadable shards keep their number too
        files = [self.consolidated_path] if self.consolidated_path.is_file() else []
        files += [p for _, p in shards]
        for path in files:
            try:
                entries = self._read_index(path)
            except OSError as err:
                warnings.warn(f"match cache: skipping unreadable file {path} ({err})", RuntimeWarning,
                              stacklevel=3)
                continue
            self._index.update(entries)
            if path != self.consolidated_path:
                self._shards.append(path)

    def _read_index(self, path: Path) -> dict[Pair, _Entry]:
        entries: dict[Pair, _Entry] = {}
        with h5py.File(path, "r") as f:
            key = f.attrs.get("matcher_key")
            if key != self.matcher_key:
                raise ValueError(f"{path}: holds matches of matcher_key {key!r}, expected "
                                 f"{self.matcher_key!r}; the cache folder is inconsistent")
            for group_name, group in f.items():
                pair = (str(group.attrs["name0"]), str(group.attrs["name1"]))
                entries[_canonical(pair)] = _Entry(path, group_name, pair)
        return entries

    # ---- queries ---------------------------------------------------------------------------------
    def __contains__(self, pair: Iterable[str]) -> bool:
        """Whether ``(name0, name1)`` is cached, in either order, committed or buffered."""
        canonical = _canonical(pair)
        return canonical in self._buffer or canonical in self._index

    def __len__(self) -> int:
        """Number of cached unordered pairs, committed or buffered."""
        return len(self._index.keys() | self._buffer.keys())

    def missing(self, pairs: Iterable[Iterable[str]]) -> list[Pair]:
        """The pairs of `pairs` (in their order) that are not cached in either orientation."""
        return [tuple(p) for p in pairs if p not in self]

    def pairs(self) -> list[Pair]:
        """All cached pairs, in the orientation they were stored, sorted by their sorted names."""
        stored = {c: e.pair for c, e in self._index.items()}
        stored.update({c: p for c, (p, _) in self._buffer.items()})
        return [stored[c] for c in sorted(stored)]

    def get(self, pair: Iterable[str]) -> Matches:
        """The matches of ``(name0, name1)``; a pair stored as ``(name1, name0)`` comes back swapped
        (``kpts0`` are then points of `name0`). Raises `KeyError` if the pair is not cached."""
        pair = tuple(pair)
        canonical = _canonical(pair)
        if canonical in self._buffer:
            stored, m = self._buffer[canonical]
            m = Matches(m.kpts0.copy(), m.kpts1.copy(), m.scores.copy())
        elif canonical in self._index:
            entry = self._index[canonical]
            stored = entry.pair
            m = self._read_entry(entry)
        else:
            raise KeyError(f"pair {pair!r} is not in the match cache {self.folder} ({self.matcher_key})")
        if stored == pair:
            return m
        return Matches(m.kpts1, m.kpts0, m.scores)

    def _read_entry(self, entry: _Entry) -> Matches:
        """A committed pair, checked: shapes, finite values and the checksum written with it."""
        def bad(why):
            return CorruptEntryError(f"match cache {entry.path}: the stored matches of ({entry.pair[0]}, "
                                     f"{entry.pair[1]}) are damaged ({why})")
        try:
            with h5py.File(entry.path, "r") as f:
                group = f[entry.group]
                m = Matches(*(np.asarray(group[name][()], dtype=np.float32) for name in _DATASETS))
                stored = group.attrs.get("sha1")
        except (OSError, KeyError, ValueError, TypeError) as e:
            raise bad(e) from e
        n = len(m.scores)
        if m.kpts0.shape != (n, 2) or m.kpts1.shape != (n, 2) or m.scores.shape != (n,):
            raise bad(f"shapes {m.kpts0.shape}, {m.kpts1.shape}, {m.scores.shape}")
        if stored is not None and str(stored) != _checksum(m):
            raise bad("checksum mismatch")
        if not (np.isfinite(m.kpts0).all() and np.isfinite(m.kpts1).all() and np.isfinite(m.scores).all()):
            raise bad("non-finite values")
        return m

    def discard(self, pair: Iterable[str]) -> None:
        """Forget the pair (e.g. damaged data); the next `put` of it stores it anew."""
        canonical = _canonical(pair)
        self._index.pop(canonical, None)
        self._buffer.pop(canonical, None)

    # ---- writing ---------------------------------------------------------------------------------
    def put(self, pair: Iterable[str], matches: Matches) -> None:
        """Buffer the matches of ``(name0, name1)`` (``kpts0`` in `name0`); replaces an earlier entry
        of the pair in either orientation. Flushes once `flush_every` pairs are buffered."""
        pair = tuple(pair)
        canonical = _canonical(pair)
        m = Matches(np.array(matches.kpts0, dtype=np.float32), np.array(matches.kpts1, dtype=np.float32),
                    np.array(matches.scores, dtype=np.float32))
        self._buffer[canonical] = (pair, m)
        if len(self._buffer) >= self.flush_every:
            self.flush()

    def flush(self) -> Path | None:
        """Write the buffered pairs to a new shard; returns its path (None if nothing was buffered).
        On failure nothing is committed, the buffer is kept and the error propagates."""
        if not self._buffer:
            return None
        final = self.shard_path(self._next_part)
        tmp = self._temporary_path(final)
        try:
            with h5py.File(tmp, "w") as f:
                self._write_header(f)
                for canonical, (pair, m) in self._buffer.items():
                    _write_pair(f, _group_name(canonical), pair, m)
            _commit(tmp, final)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        self._next_part += 1
        self._shards.append(final)
        for canonical, (pair, _) in self._buffer.items():
            self._index[canonical] = _Entry(final, _group_name(canonical), pair)
        self._buffer.clear()
        return final

    def compact(self) -> None:
        """Flush, then merge the consolidated file and all shards into a new consolidated file and
        delete the shards. Nothing to do when there are no shards."""
        self.flush()
        if not self._shards:
            return
        final = self.consolidated_path
        tmp = self._temporary_path(final)
        by_file: dict[Path, list[tuple[Pair, _Entry]]] = {}
        for canonical, entry in self._index.items():
            by_file.setdefault(entry.path, []).append((canonical, entry))
        try:
            with h5py.File(tmp, "w") as dst:
                self._write_header(dst)
                for path, entries in by_file.items():
                    with h5py.File(path, "r") as src:
                        for _, entry in entries:
                            src.copy(src[entry.group], dst, name=entry.group)
            _commit(tmp, final)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        self._index = {c: _Entry(final, e.group, e.pair) for c, e in self._index.items()}
        for shard in self._shards:
            shard.unlink(missing_ok=True)
        self._shards = []

    def close(self) -> None:
        """Flush and compact. The cache stays usable afterwards."""
        self.compact()

    def __enter__(self) -> "MatchCache":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
            return
        try:  # keep what was computed before the error; the original exception propagates
            self.flush()
        except Exception as err:  # noqa: BLE001
            warnings.warn(f"match cache: could not flush after an error ({err})", RuntimeWarning,
                          stacklevel=2)

    def _write_header(self, f: h5py.File) -> None:
        f.attrs["format"] = FORMAT
        f.attrs["matcher_key"] = self.matcher_key

    def __repr__(self) -> str:
        return (f"MatchCache({str(self.folder)!r}, {self.matcher_key!r}, pairs={len(self)}, "
                f"buffered={len(self._buffer)}, shards={len(self._shards)})")


class CorruptEntryError(ValueError):
    """A stored pair that fails its checks; the message names the cache file and the pair."""


def _checksum(m: Matches) -> str:
    h = hashlib.sha1()
    for name in _DATASETS:
        h.update(np.ascontiguousarray(getattr(m, name), dtype="<f4").tobytes())
    return h.hexdigest()


def _write_pair(f: h5py.File, group_name: str, pair: Pair, m: Matches) -> None:
    group = f.create_group(group_name)
    group.attrs["name0"], group.attrs["name1"] = pair
    group.attrs["sha1"] = _checksum(m)
    for name in _DATASETS:
        group.create_dataset(name, data=np.asarray(getattr(m, name), dtype=np.float32))


def _commit(tmp: Path, final: Path) -> None:
    """Make `tmp` durable and move it onto `final` atomically."""
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, final)
    with contextlib.suppress(OSError):  # directory fsync: POSIX only
        fd = os.open(final.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
