"""Small file helpers shared by the caches (match cache keys, benchmark run keys, weight keys) and
the readers of files a user passes in."""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import zipfile

import numpy as np


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write `text` (UTF-8) to `path` through a temporary file beside it and a rename, so that the
    path holds either the old content or the whole new one, never a part."""
    path = os.fspath(path)
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def file_sha1(path: str | os.PathLike) -> str:
    """SHA-1 hex digest of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class UnsafeFileError(ValueError):
    """A file that would run code (or needs something other than plain arrays) to be read."""


# What numpy writes when it pickles an object array of strings, numbers, None, arrays, tuples,
# lists and dicts (protocol 2-5): the array and scalar reconstructors and bytes decoding. Anything
# else in a pickle is a call the file asks for, and is refused.
_PICKLE_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"), ("numpy", "dtype"), ("_codecs", "encode"),
}


class _ArrayUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) not in _PICKLE_ALLOWED:
            raise UnsafeFileError(f"it asks to call {module}.{name}")
        return super().find_class(module, name)


def load_npz_plain(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file, object arrays included, without running code from it.

    Object arrays (lists of paths, of per-image matrices, of dicts) are stored as pickles, which
    ``np.load(allow_pickle=True)`` would unpickle with any class or function the file names. Here
    they are unpickled with only numpy's array reconstruction allowed; a file that asks for anything
    else raises `UnsafeFileError` naming it. Other arrays load with ``allow_pickle=False``.
    Raises `OSError` / `ValueError` for a file that is not an npz.
    """
    out = {}
    try:
        archive = zipfile.ZipFile(path)
    except zipfile.BadZipFile as e:
        raise ValueError(f"not an npz archive ({e})") from e
    with archive:
        for member in archive.namelist():
            key = member[:-4] if member.endswith(".npy") else member
            with archive.open(member) as raw:
                f = io.BytesIO(raw.read())
            version = np.lib.format.read_magic(f)
            header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                      else np.lib.format.read_array_header_2_0)(f)
            shape, fortran, dtype = header
            if not dtype.hasobject:
                f.seek(0)
                out[key] = np.lib.format.read_array(f, allow_pickle=False)
                continue
            try:
                arr = _ArrayUnpickler(f).load()
            except UnsafeFileError as e:
                raise UnsafeFileError(f"{path}: array {key!r} is not plain data ({e}); refusing to load it") from e
            except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as e:
                raise ValueError(f"array {key!r} cannot be read ({e})") from e
            if not isinstance(arr, np.ndarray):
                raise UnsafeFileError(f"{path}: array {key!r} holds a {type(arr).__name__}, not an array")
            out[key] = arr
    return out


class FolderLockedError(RuntimeError):
    """Another process works in the folder."""


class FolderLock:
    """One process per folder: an exclusive `flock` on ``<folder>/.dfsfm.lock``, which holds the
    owner's PID, host, command line and start time.

    The kernel releases the lock when its process ends, however it ends (kill -9 included), so a
    lock file left by a dead process is stale and is taken over, with a message naming the dead
    owner. A second process gets `FolderLockedError` naming the owner and touches nothing.
    The file itself stays (emptied on release): removing it could let two processes lock two
    different files of the same name.
    """

    NAME = ".dfsfm.lock"

    def __init__(self, folder: str | os.PathLike, what: str = "folder"):
        self.folder = os.fspath(folder)
        self.path = os.path.join(self.folder, self.NAME)
        self.what = what
        self._fd: int | None = None
        self.stale_owner: dict | None = None  # the dead process whose lock was taken over

    def _owner(self, fd: int) -> dict:
        os.lseek(fd, 0, os.SEEK_SET)
        text = os.read(fd, 1 << 16).decode("utf-8", "replace").strip()
        try:
            return json.loads(text) if text else {}
        except json.JSONDecodeError:
            return {"unreadable": text[:80]}

    def acquire(self) -> "FolderLock":
        """Take the lock (a no-op when this object holds it already, e.g. entering `with` after
        an explicit `acquire`)."""
        if self._fd is not None:
            return self
        import fcntl
        import socket
        import sys
        import time

        os.makedirs(self.folder, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = self._owner(fd)
            os.close(fd)
            who = (f"process {owner.get('pid')} on {owner.get('host')} (started {owner.get('started')}: "
                   f"{owner.get('command')})" if owner.get("pid") else "another process")
            raise FolderLockedError(f"{self.what} {self.folder} is in use by {who}; wait for it to finish or "
                                    f"choose another folder (lock file {self.path})") from None
        previous = self._owner(fd)
        self.stale_owner = previous or None
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                 "started": time.strftime("%Y-%m-%d %H:%M:%S"),
                                 "command": " ".join(sys.argv)[:500]}).encode())
        os.fsync(fd)
        self._fd = fd
        return self

    def release(self) -> None:
        import fcntl

        if self._fd is None:
            return
        try:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
