"""The images of a run: a folder of images or a scene folder (with ground truth), read and checked;
the synthetic demo scene when none is given."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from omegaconf import OmegaConf
from tqdm import tqdm

from ..data.files import file_sha1
from ..data.images import ImageReadError, list_images, load_image
from ..data.scene import SceneFormatError, read_scene
from .options import SfMError

if TYPE_CHECKING:
    from ..data.synthetic import SyntheticConfig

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


@dataclass(frozen=True)
class InputSettings:
    """`images` and, where it is null, `demo` (the synthetic scene made instead), checked."""

    images: Path | None  # a folder of images or a scene folder; None: the demo scene
    demo: SyntheticConfig | None = None  # the demo scene, where `images` is None

    @classmethod
    def from_config(cls, cfg) -> "InputSettings":
        """From the run's top-level `images` and `demo` options (`demo` is read only without `images`)."""
        if cfg.images is not None:
            return cls(Path(str(cfg.images)).expanduser())
        from ..data.synthetic import SyntheticConfig, SyntheticError, validate

        demo = OmegaConf.to_container(cfg.demo, resolve=True)
        out = demo.pop("out", None)
        if not isinstance(out, str) or not out:
            raise ValueError(f"demo.out={out!r} must be a folder (the demo scene is written there)")
        unknown = sorted(set(demo) - (set(SyntheticConfig.__dataclass_fields__) - {"overwrite"}))
        if unknown:
            raise ValueError(f"demo.{unknown[0]}={demo[unknown[0]]!r} must be an option of the demo scene "
                             "(dfsfm.data.synthetic.SyntheticConfig)")
        # the demo folder belongs to dfsfm: a changed demo configuration replaces it
        scene = SyntheticConfig(out=str(Path(out)), overwrite=True, **demo)
        try:
            validate(scene)
        except SyntheticError as e:
            raise ValueError(f"demo.{e}") from e
        return cls(None, scene)


def resolve_inputs(settings: InputSettings, progress: bool = True, known_intrinsics: bool = False,
                   known_poses: bool = False) -> ImageSet:
    """The image folder of `images` (a folder of images or a scene folder), checked; the demo scene
    (made once) where it is not given. `known_intrinsics` (`camera.known_intrinsics`) needs the
    scene folder's intrins/, `known_poses` (`mapping.mapper=known_poses`) its poses/."""
    if settings.images is None:
        root = make_demo_scene(settings.demo, progress)
    else:
        root = settings.images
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
            if known_intrinsics:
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
    if known_intrinsics and intrinsics is None:
        raise SfMError(f"camera.known_intrinsics=true but {root} has no intrins/ folder with a K per image")
    if known_poses and poses is None:
        raise SfMError(f"mapping.mapper=known_poses but {root} is not a scene folder with a poses/ file per image")
    return ImageSet(image_dir, names, sizes, ok_paths, intrinsics, poses, skipped, digests)


LARGE_IMAGE_PX = 4000  # longest side above which a run says how it handles the image


def make_demo_scene(scene, progress: bool = True) -> Path:
    """Generate (once; cached by configuration) the small synthetic scene used when no images are
    given: `scene`, a `dfsfm.data.synthetic.SyntheticConfig` (`InputSettings.demo`)."""
    from ..data.synthetic import generate

    return generate(scene, progress=progress)
