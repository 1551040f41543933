"""The refiner's uncertainty of every refined observation, exported with the model.

Each refined query observation comes with the variance of its heatmap (the paper's
uncertainty, sigma^2, in pixels^2 of the image), the quantity training weights its loss by.
A run writes them to `<output>/uncertainty.h5`:

```
/iter<k>/                  one group per refinement iteration k (0, 1, ...), what the refiner returned
    image_id     int32 (N,)    COLMAP image id of the observation (the model's images.bin)
    point2D_idx  int32 (N,)    index of the keypoint in that image (images.bin points2D)
    point3D_id   int64 (N,)    the 3D point (track) the observation belonged to when it was refined
    xy           float32 (N,2) the refined location, COLMAP pixels of the stored image (centre of the
                               top-left pixel at 0.5)
    sigma_px     float32 (N,)  sqrt of the heatmap variance, pixels; NaN for a track's reference
                               view (it is not moved: the other views are placed against it)
    reference    bool (N,)     the observation is its track segment's reference
    in_final     bool (N,)     the keypoint is still an observation of a 3D point in the final model
attributes: iterations (count), refiner (learned | ncc), final_model (refined | coarse)
```

`read_uncertainty(path)` reads it back as `{k: {name: array}}`. The NCC refiner reports a
variance too (of its correlation peak); `refine.refiner=none` writes no file.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

FILE = "uncertainty.h5"
FIELDS = ("image_id", "point2D_idx", "point3D_id", "xy", "sigma_px", "reference", "in_final")


def iteration_record(image_id: np.ndarray, point2D_idx: np.ndarray, point3D_id: np.ndarray, xy: np.ndarray,
                     variance: np.ndarray, reference: np.ndarray) -> dict:
    """One iteration's entries (see the module docstring); `variance` in px^2."""
    sigma = np.sqrt(np.maximum(np.asarray(variance, np.float64), 0)).astype(np.float32)
    reference = np.asarray(reference, bool)
    sigma[reference] = np.nan
    return {"image_id": np.asarray(image_id, np.int32), "point2D_idx": np.asarray(point2D_idx, np.int32),
            "point3D_id": np.asarray(point3D_id, np.int64), "xy": np.asarray(xy, np.float32),
            "sigma_px": sigma, "reference": reference}


def write_uncertainty(path: str | Path, records: list[dict], final_rec, refiner: str, final_model: str) -> Path:
    """Write `records` (one `iteration_record` per iteration) to `path` atomically, marking which
    observations the final reconstruction `final_rec` still holds."""
    import h5py

    path = Path(path)
    held: dict[int, np.ndarray] = {}
    for iid in final_rec.reg_image_ids():
        pts = final_rec.images[iid].points2D
        held[int(iid)] = np.array([p.has_point3D() for p in pts], bool)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["iterations"] = len(records)
            f.attrs["refiner"] = refiner
            f.attrs["final_model"] = final_model
            for k, rec in enumerate(records):
                g = f.create_group(f"iter{k}")
                in_final = np.zeros(len(rec["image_id"]), bool)
                for iid, flags in held.items():
                    sel = np.flatnonzero(rec["image_id"] == iid)
                    idx = rec["point2D_idx"][sel]
                    ok = idx < len(flags)
                    in_final[sel[ok]] = flags[idx[ok]]
                for name, value in {**rec, "in_final": in_final}.items():
                    g.create_dataset(name, data=value, compression="gzip" if len(value) > 4096 else None)
        os.chmod(tmp, 0o644)  # mkstemp's 0600 is no output file's mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_uncertainty(path: str | Path) -> dict[int, dict[str, np.ndarray]]:
    """`{iteration: {field: array}}` of an `uncertainty.h5`; a missing field is an error naming it."""
    import h5py

    out = {}
    with h5py.File(path, "r") as f:
        for name in sorted(f, key=lambda n: int(n[4:])):
            g = f[name]
            missing = [k for k in FIELDS if k not in g]
            if missing:
                raise ValueError(f"{path}: group {name} lacks {', '.join(missing)}")
            out[int(name[4:])] = {k: g[k][()] for k in FIELDS}
    return out


def summarize(records: list[dict]) -> list[dict]:
    """Per iteration: the median and 90th percentile of the query observations' sigma (px)."""
    out = []
    for rec in records:
        s = rec["sigma_px"][~rec["reference"]]
        s = s[np.isfinite(s)]
        out.append({"queries": int(len(s)),
                    "median_sigma_px": round(float(np.median(s)), 4) if len(s) else None,
                    "p90_sigma_px": round(float(np.percentile(s, 90)), 4) if len(s) else None})
    return out
