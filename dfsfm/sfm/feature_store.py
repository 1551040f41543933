"""The refiner's image features on disk (`refine.feature_store`): each image's token feature map is
computed once and kept as one ``.npy`` file of `FeatureMap` rows, read back memory-mapped.

A run's refinement reads every image's map in each chunk of observations that touches the image,
in every iteration, and the run's report reads some again. When the maps do not all fit in
`refine.feature_memory_mb`, the memory keeps the most recent ones and the others are read back from
here instead of being computed again (DISK's U-Net costs seconds per image; reading a map costs
milliseconds). Reruns of the same images (a resumed run, `eval.py`'s methods sharing a match
cache) read them too.

Layout: ``<root>/<refiner>/<content>.<dtype>.npy``, where `<refiner>` fingerprints what decides the
features (the refiner's class and weights, `max_edge`, the resolved precision, the device type and
this format's version) and `<content>` the image itself (its pixels and shape, as the refiner sees
it: turned upright). `<dtype>` is ``f16`` (float16 rows) or ``bf16`` (bfloat16 rows, stored as their
16 bits). A file is written under a temporary name and renamed: a killed run leaves no half file.
"""

from __future__ import annotations

import hashlib
import os
import uuid
from pathlib import Path

import numpy as np
import torch

from ..models.refiner import FeatureMap

VERSION = 1  # of the file format and of what the fingerprint covers
DTYPES = {"f16": torch.float16, "bf16": torch.bfloat16}


def refiner_fingerprint(net) -> str:
    """A digest of what decides `net`'s token features: its class and every parameter and buffer."""
    h = hashlib.sha1(f"{type(net).__module__}.{type(net).__qualname__}".encode())
    for name, t in sorted(net.state_dict().items()):
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode() + str(t.dtype).encode())
        data = t.detach().cpu().contiguous()
        if data.dtype == torch.bfloat16:
            data = data.view(torch.int16)
        h.update(data.numpy().tobytes())
    return h.hexdigest()[:16]


def image_digest(image: np.ndarray) -> str:
    """A digest of an image's pixels and shape."""
    a = np.ascontiguousarray(image)
    h = hashlib.sha1(f"{a.shape}{a.dtype}".encode())
    h.update(memoryview(a).cast("B"))
    return h.hexdigest()[:20]


class FeatureStore:
    """Feature maps of one refiner at one `max_edge` and precision, under `root`."""

    def __init__(self, root: str | os.PathLike, net, max_edge: int, precision: str, device_type: str):
        key = f"v{VERSION}-{refiner_fingerprint(net)}-e{int(max_edge)}-{precision}-{device_type}"
        self.folder = Path(root).expanduser() / key
        self.written = self.read = 0

    def _path(self, digest: str, tag: str) -> Path:
        return self.folder / f"{digest}.{tag}.npy"

    def load(self, digest: str, height: int, width: int, device) -> FeatureMap | None:
        """The stored map of the image with `digest` (`height x width` cells), memory-mapped on a CPU
        (copied to other devices); None when it is not stored or the file does not fit the size."""
        for tag, dtype in DTYPES.items():
            path = self._path(digest, tag)
            if not path.exists():
                continue
            try:
                rows = np.load(path, mmap_mode="c")  # copy on write: a writable view, no copy made
            except (OSError, ValueError):  # unreadable: computed again and rewritten
                return None
            if rows.ndim != 2 or rows.shape[0] != height * width + 1:
                return None
            t = torch.from_numpy(rows)
            if dtype == torch.bfloat16:
                t = t.view(torch.bfloat16)
            mapped = torch.device(device).type == "cpu"
            if not mapped:
                t = t.to(device)
            self.read += 1
            return FeatureMap.from_rows(t, height, width, path if mapped else None)
        return None

    def save(self, digest: str, fmap: FeatureMap) -> None:
        """Write `fmap` for the image with `digest` (atomically: a temporary file, then a rename)."""
        tag = "bf16" if fmap.rows.dtype == torch.bfloat16 else "f16"
        rows = fmap.rows.detach().cpu()
        rows = rows.view(torch.int16) if tag == "bf16" else rows.to(torch.float16)
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self._path(digest, tag)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
        try:
            with open(tmp, "wb") as f:
                np.save(f, rows.numpy())
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        self.written += 1

    def size_bytes(self) -> int:
        return folder_bytes(self.folder)


def folder_bytes(folder: str | os.PathLike) -> int:
    """The size of the maps in a store's folder (0 when there is none)."""
    folder = Path(folder)
    return sum(p.stat().st_size for p in folder.glob("*.npy")) if folder.exists() else 0
