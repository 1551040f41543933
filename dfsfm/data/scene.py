"""Scene-folder layout (the official code's custom-data layout, used for evaluation data).

```
<scene>/images/<name>           the images (any of `dfsfm.data.images.IMAGE_EXTENSIONS`)
<scene>/intrins/<stem>.txt      optional, 3x3 K (pixel centre of the top-left pixel at (0, 0))
<scene>/poses/<stem>.txt        optional, 4x4 cam_from_world (world-to-camera)
<scene>/depths/<stem>.h5        optional, written by the synthetic generator: dataset "depth",
                                (H, W) float32 z-depth, 0 where there is no surface
```

Poses and intrinsics are ground truth for evaluation, never SfM inputs unless a mode says so.
When `poses/` (or `intrins/`) exists, every image must have a file there and every file there
must have an image: a mismatch is an error naming the file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry import Camera, Pose
from .images import IMAGE_EXTENSIONS, list_images, natural_sort_key


class SceneFormatError(ValueError):
    """A scene folder that does not follow the layout; the message names the file."""


@dataclass
class SceneView:
    name: str  # file name inside images/
    image_path: Path
    K: np.ndarray | None = None  # (3, 3)
    cam_from_world: Pose | None = None

    @property
    def stem(self) -> str:
        return Path(self.name).stem


@dataclass
class Scene:
    root: Path
    views: list[SceneView]

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.views]

    @property
    def has_poses(self) -> bool:
        return all(v.cam_from_world is not None for v in self.views)

    @property
    def has_intrinsics(self) -> bool:
        return all(v.K is not None for v in self.views)

    def view(self, name: str) -> SceneView:
        for v in self.views:
            if v.name == name:
                return v
        raise KeyError(name)

    def poses(self) -> Pose:
        """Stacked `cam_from_world`, batch `(V,)`."""
        if not self.has_poses:
            raise SceneFormatError(f"{self.root}: no poses/ for every image")
        return Pose(np.stack([v.cam_from_world.R for v in self.views]),
                    np.stack([v.cam_from_world.t for v in self.views]))


def _read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise SceneFormatError(f"{path}: cannot read a {shape[0]}x{shape[1]} matrix ({e})") from e
    if m.shape != shape:
        raise SceneFormatError(f"{path}: expected a {shape[0]}x{shape[1]} matrix, found shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise SceneFormatError(f"{path}: matrix has non-finite values")
    return m


def _check_pairing(folder: Path, stems: list[str], kind: str) -> dict[str, Path]:
    files = {p.stem: p for p in folder.iterdir() if p.suffix == ".txt"}
    orphans = sorted(set(files) - set(stems), key=natural_sort_key)
    if orphans:
        raise SceneFormatError(f"{files[orphans[0]]}: {kind} file without an image "
                               f"(no images/{orphans[0]}.*){' and %d more' % (len(orphans) - 1) if len(orphans) > 1 else ''}")
    missing = [s for s in stems if s not in files]
    if missing:
        raise SceneFormatError(f"{folder.parent / 'images'}/{missing[0]}.*: image without a {kind} file "
                               f"({folder / (missing[0] + '.txt')} is missing)"
                               f"{' and %d more' % (len(missing) - 1) if len(missing) > 1 else ''}")
    return files


def read_scene(root: str | Path) -> Scene:
    """Read a scene folder; images are listed, not loaded."""
    root = Path(root)
    images_dir = root / "images"
    if not images_dir.is_dir():
        raise SceneFormatError(f"{root}: not a scene folder (no images/ inside)")
    paths = list_images(images_dir)
    if not paths:
        raise SceneFormatError(f"{images_dir}: no image files ({', '.join(sorted(IMAGE_EXTENSIONS))})")
    stems = [p.stem for p in paths]
    dup = {s for s in stems if stems.count(s) > 1}
    if dup:
        raise SceneFormatError(f"{images_dir}: several images share the stem {sorted(dup)[0]!r}")
    views = [SceneView(p.name, p) for p in paths]
    for kind, sub in (("intrinsics", "intrins"), ("pose", "poses")):
        folder = root / sub
        if not folder.is_dir():
            continue
        files = _check_pairing(folder, stems, kind)
        for v in views:
            if kind == "intrinsics":
                v.K = _read_matrix(files[v.stem], (3, 3))
            else:
                T = _read_matrix(files[v.stem], (4, 4))
                if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4):
                    raise SceneFormatError(f"{files[v.stem]}: not a rigid 4x4 world-to-camera matrix")
                v.cam_from_world = Pose.from_matrix(T)
    return Scene(root, views)


def write_matrix(path: Path, m: np.ndarray) -> None:
    np.savetxt(path, np.asarray(m, dtype=np.float64), fmt="%.17g")


def write_scene_gt(root: str | Path, names: list[str], Ks: list[np.ndarray] | None = None,
                   poses: list[Pose] | None = None) -> None:
    """Write `intrins/` and `poses/` next to an existing `images/` folder."""
    root = Path(root)
    if Ks is not None:
        os.makedirs(root / "intrins", exist_ok=True)
        for name, K in zip(names, Ks):
            write_matrix(root / "intrins" / f"{Path(name).stem}.txt", K)
    if poses is not None:
        os.makedirs(root / "poses", exist_ok=True)
        for name, P in zip(names, poses):
            write_matrix(root / "poses" / f"{Path(name).stem}.txt", P.matrix())


def view_camera(view: SceneView, width: int, height: int) -> Camera:
    if view.K is None:
        raise SceneFormatError(f"{view.image_path}: no intrinsics")
    return Camera.from_K(view.K, width, height)
