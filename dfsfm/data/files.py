"""Small file helpers shared by the caches (match cache keys, benchmark run keys, weight keys)."""

from __future__ import annotations

import hashlib
import os


def file_sha1(path: str | os.PathLike) -> str:
    """SHA-1 hex digest of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
