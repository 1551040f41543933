"""The images of a run: a folder of images or a scene folder (with ground truth), read and checked;
the synthetic demo scene when none is given."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from ..data.files import file_sha1
from ..data.images import ImageReadError, list_images, load_image
from ..data.scene import SceneFormatError, read_scene
from .options import SfMError

log = logging.getLogger("dfsfm")


@dataclass
class ImageSet:
    image_dir: Path
    names: list[str]
    sizes: dict[str, tuple[int, int]]  # name -> (W, H) of the upright image
    paths: dict[str, Path]
    intrinsics: dict[str, np.ndarray] | None = None  # from a scene folder's intrins/
    poses: dict | None = None  # name -> cam_from_world Pose, from a scene folder's poses/
    skipped: dict[str, str] = field(default_factory=dict)  # name -> why it was left out
    digests: dict[str, str] = field(default_factory=dict)  # name -> SHA-1 of the file
    cache_size: int = 64  # decoded images kept in memory by `load`
    _cache: dict = field(default_factory=dict, repr=False)

    def load(self, name: str) -> np.ndarray:
        """The decoded image (H, W, 3) uint8, from a small in-memory cache shared by the stages."""
        if name not in self._cache:
            if len(self._cache) >= self.cache_size:
                self._cache.pop(next(iter(self._cache)))
            self._cache[name] = load_image(self.paths[name])
        return self._cache[name]


def resolve_inputs(cfg: DictConfig, progress: bool = True) -> ImageSet:
    """The image folder of `cfg.images` (a folder of images or a scene folder), checked."""
    if cfg.images is None:
        root = make_demo_scene(cfg, progress)
    else:
        root = Path(str(cfg.images)).expanduser()
    if not root.exists():
        raise SfMError(f"images={root}: no such folder")
    if not root.is_dir():
        raise SfMError(f"images={root}: not a folder (give a folder of images or a scene folder)")
    intrinsics = poses = None
    if (root / "images").is_dir():
        image_dir = root / "images"
        try:
            scene = read_scene(root)
        except SceneFormatError as e:
            if cfg.camera.known_intrinsics:
                raise SfMError(str(e)) from e
            log.warning("scene folder ground truth ignored: %s", e)
            scene = None
        if scene is not None and scene.has_intrinsics:
            intrinsics = {v.name: v.K for v in scene.views}
        if scene is not None and scene.has_poses:
            poses = {v.name: v.cam_from_world for v in scene.views}
    else:
        image_dir = root
    paths = list_images(image_dir)
    if not paths:
        raise SfMError(f"images={root}: no image files in {image_dir}")
    names, sizes, ok_paths, skipped, digests, by_digest = [], {}, {}, {}, {}, {}
    for p in tqdm(paths, desc="read images", unit="img", disable=not progress or len(paths) < 50):
        try:
            img = load_image(p)
        except ImageReadError as e:
            log.warning("skipping %s", e)
            skipped[p.name] = str(e)
            continue
        digest = file_sha1(p)
        if digest in by_digest:  # a copy adds nothing but a pair of zero baseline
            skipped[p.name] = f"a byte-identical copy of {by_digest[digest]}"
            log.warning("skipping %s: %s", p, skipped[p.name])
            continue
        by_digest[digest] = p.name
        names.append(p.name)
        digests[p.name] = digest
        sizes[p.name] = (img.shape[1], img.shape[0])
        ok_paths[p.name] = p
    large = [n for n in names if max(sizes[n]) > LARGE_IMAGE_PX]
    if large:
        w, h = max((sizes[n] for n in large), key=max)
        log.info("%d image(s) are larger than %d px (largest %dx%d, %.0f MB decoded): they are kept at full "
                 "size; matching sees them at matcher.resize_max, refinement at refine.max_edge",
                 len(large), LARGE_IMAGE_PX, w, h, w * h * 3 / 2 ** 20)
    if len(names) < 2:
        raise SfMError(f"images={root}: {len(names)} readable image(s) in {image_dir}; SfM needs at least 2")
    if cfg.camera.known_intrinsics and intrinsics is None:
        raise SfMError(f"camera.known_intrinsics=true but {root} has no intrins/ folder with a K per image")
    if cfg.mapping.mapper == "known_poses" and poses is None:
        raise SfMError(f"mapping.mapper=known_poses but {root} is not a scene folder with a poses/ file per image")
    return ImageSet(image_dir, names, sizes, ok_paths, intrinsics, poses, skipped, digests)


LARGE_IMAGE_PX = 4000  # longest side above which a run says how it handles the image


def make_demo_scene(cfg: DictConfig, progress: bool = True) -> Path:
    """Generate (once; cached by configuration) the small synthetic scene used when no images are given."""
    from ..data.synthetic import SyntheticConfig, generate

    demo = OmegaConf.to_container(cfg.demo, resolve=True)
    out = Path(demo.pop("out"))
    # the demo folder belongs to dfsfm: a changed demo configuration replaces it
    return generate(SyntheticConfig(out=str(out), overwrite=True, **demo), progress=progress)
