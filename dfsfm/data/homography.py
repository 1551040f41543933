"""Homographic track bags from real photos, for pre-training the multi-view refiner without depth.

A bag is one photo seen through ``V`` planar warps: the reference view (view 0) is a random crop of
the photo resized to `size`; each query view is the reference warped by its own random homography
``H_k`` (rotation, scale, perspective, translation) and, optionally, photometric changes. Because the
scene is a plane, ``H_k`` gives the exact correspondence of every reference pixel. Items have the
same format as `dfsfm.data.megadepth.TrackBagDataset`.

Conventions:
- Pixel coordinates put the centre of the top-left pixel at ``(0, 0)`` (as everywhere in dfsfm and
  in ``cv2.warpPerspective``), so one 3x3 matrix maps both images and points. Every view, the
  reference included, is a single ``cv2.warpPerspective`` (bilinear) of the photo with an explicit
  matrix ``A_k = H_k @ A_0`` (photo -> view k), ``H_0 = I``; reference points map to query ``k`` by
  ``H_k``. A photo much larger than the crop is first downsized (``cv2.INTER_AREA``, its
  ``x' = (x + 0.5) * s - 0.5`` folded into ``A_0``) so that the warps do not alias.
- Ground-truth tracks: a `grid_step` grid of reference points at least `margin` px inside the
  reference, mapped into each query by ``H_k``. A query location is valid when it lies `margin` px
  inside the query image (``Camera.in_image`` convention) and no pixel within `margin` px of it comes
  from outside the photo (the black border of the warp). The reference is always valid; tracks with
  no valid query are dropped. Coarse inputs perturb valid query locations uniformly by up to
  `perturbation` px per axis (`dfsfm.data.megadepth.perturb`).
- A bag is a deterministic function of ``(seed, index)``; its geometry (photo, crop, homographies,
  tracks, coarse inputs) does not depend on `photometric`.
- Photos: image files, folders of images (`dfsfm.data.images.list_images`), or ``"skimage"`` for the
  photos bundled with scikit-image (`SKIMAGE_PHOTOS`, read from the installed package, no network).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from .images import list_images, load_image
from .megadepth import BagSample, TrackDataError, perturb

# scikit-image photos shipped inside the package (skimage.data loads them without pooch / network).
SKIMAGE_PHOTOS = ("astronaut", "camera", "chelsea", "coffee", "rocket", "immunohistochemistry", "coins",
                  "gravel")
_SKIMAGE_PREFIX = "skimage:"


def resolve_photos(photos: str | os.PathLike | Sequence[str | os.PathLike]) -> list[str]:
    """Photo sources: file paths, the images of folders, and ``skimage:<name>`` for the "skimage" entry.

    Raises:
        TrackDataError: no photos, a missing path, or a folder without images (the message names it).
    """
    entries = [photos] if isinstance(photos, (str, os.PathLike)) else list(photos)
    if not entries:
        raise TrackDataError("no photos given for homography bags")
    out: list[str] = []
    for entry in entries:
        if str(entry) == "skimage":
            out += [_SKIMAGE_PREFIX + name for name in SKIMAGE_PHOTOS]
            continue
        path = Path(entry)
        if path.is_dir():
            files = list_images(path)
            if not files:
                raise TrackDataError(f"{path}: folder has no images")
            out += [str(p) for p in files]
        elif path.is_file():
            out.append(str(path))
        else:
            raise TrackDataError(f"{path}: no such photo file or folder")
    return out


def load_photo(source: str) -> np.ndarray:
    """``(H, W, 3) uint8 RGB`` of a source from `resolve_photos`."""
    if source.startswith(_SKIMAGE_PREFIX):
        import skimage.data

        image = np.asarray(getattr(skimage.data, source[len(_SKIMAGE_PREFIX):])())
        return np.ascontiguousarray(np.repeat(image[..., None], 3, axis=2) if image.ndim == 2 else image[..., :3])
    return load_image(source)


def random_homography(rng: np.random.Generator, width: int, height: int, strength: float) -> np.ndarray:
    """A ``3x3`` homography of a ``width x height`` view about its centre: rotation up to
    ``strength * 30°``, scale ``1 ± strength``, perspective terms changing the projective depth by up
    to ``± strength / 4`` at the half-width, translation up to ``strength / 2`` of the size."""
    c = np.array([(width - 1) / 2, (height - 1) / 2])
    angle = rng.uniform(-1, 1) * strength * math.pi / 6
    scale = rng.uniform(1 - strength, 1 + strength)
    persp = rng.uniform(-1, 1, 2) * strength * 0.5 / max(width, height)
    shift = rng.uniform(-1, 1, 2) * strength * 0.5 * np.array([width, height])
    cos, sin = math.cos(angle), math.sin(angle)
    centre = np.array([[1, 0, -c[0]], [0, 1, -c[1]], [0, 0, 1]])
    similarity = np.array([[scale * cos, -scale * sin, 0], [scale * sin, scale * cos, 0], [0, 0, 1]])
    projective = np.array([[1, 0, 0], [0, 1, 0], [persp[0], persp[1], 1]])
    back = np.array([[1, 0, c[0] + shift[0]], [0, 1, c[1] + shift[1]], [0, 0, 1]])
    H = back @ projective @ similarity @ centre
    return H / H[2, 2]


def apply_homography(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(N, 2)`` points mapped by a ``3x3`` homography."""
    p = np.concatenate([points, np.ones((len(points), 1))], 1) @ H.T
    return p[:, :2] / p[:, 2:]


def photometric_change(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Blur (Gaussian, sigma up to 1 px, half the time), gamma ``e^±0.3``, contrast ``1 ± 0.3``,
    brightness ``± 0.1``, Gaussian noise (sigma up to 3 / 255) of a uint8 image."""
    x = image.astype(np.float32) / 255
    if rng.random() < 0.5:
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=float(rng.uniform(0.3, 1.0)))
    x = np.power(x, float(np.exp(rng.uniform(-0.3, 0.3))))
    x = (x - 0.5) * rng.uniform(0.7, 1.3) + 0.5 + rng.uniform(-0.1, 0.1)
    x = x + rng.normal(0, rng.uniform(0, 3 / 255), x.shape).astype(np.float32)
    return np.clip(np.rint(x * 255), 0, 255).astype(np.uint8)


class HomographyBagDataset:
    """`bags` homographic track bags of `photos`; each item is a `BagSample` as a dict of torch
    tensors: images (V, 3, H, W) float [0, 1], gt/coarse (T, V, 2), valid (T, V), V uniform in
    ``[min_views, max_views]``, every view of `size` ``(W, H)``.

    `strength` scales the homographies (`random_homography`); the reference crop covers 50-100 % of
    the largest crop of the photo with the aspect of `size`. `photometric` changes the query views
    (`photometric_change`), never the reference."""

    def __init__(self, photos: str | os.PathLike | Sequence[str | os.PathLike], bags: int, seed: int = 0,
                 max_views: int = 5, min_views: int = 2, size: tuple[int, int] = (480, 360),
                 max_tracks: int = 128, grid_step: int = 8, perturbation: float = 4.0,
                 margin: float = 12.0, strength: float = 0.25, photometric: bool = True):
        if not 2 <= min_views <= max_views:
            raise ValueError(f"need 2 <= min_views <= max_views, got {min_views}, {max_views}")
        self.sources = resolve_photos(photos)
        self.bags = bags
        self.seed = seed
        self.views = (min_views, max_views)
        self.size = (int(size[0]), int(size[1]))
        self.max_tracks = max_tracks
        self.grid_step = grid_step
        self.perturbation = perturbation
        self.margin = margin
        self.strength = strength
        self.photometric = photometric

    def __len__(self) -> int:
        return self.bags

    def _reference(self, photo: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """A random crop of the photo as the matrix photo -> reference, and the photo downsized so
        that this matrix does not shrink it (the downsizing folded into the matrix)."""
        W, H = self.size
        ph, pw = photo.shape[:2]
        cw = rng.uniform(0.5, 1.0) * min(pw, ph * W / H)  # crop width, in photo pixels
        ch = cw * H / W
        u0 = rng.uniform(-0.5, pw - 0.5 - cw)  # crop's left edge (pixel edges span [-0.5, pw - 0.5])
        v0 = rng.uniform(-0.5, ph - 0.5 - ch)
        s = W / cw
        crop = np.array([[s, 0, -u0 * s - 0.5], [0, s, -v0 * s - 0.5], [0, 0, 1]])  # crop edge -> -0.5
        if s < 1:
            nw, nh = max(1, round(pw * s)), max(1, round(ph * s))
            fx, fy = nw / pw, nh / ph
            down = np.array([[fx, 0, 0.5 * fx - 0.5], [0, fy, 0.5 * fy - 0.5], [0, 0, 1]])
            photo = cv2.resize(photo, (nw, nh), interpolation=cv2.INTER_AREA)
            crop = crop @ np.linalg.inv(down)
        return crop, photo

    def sample(self, index: int, rng: np.random.Generator | None = None) -> BagSample:
        rng = rng or np.random.default_rng([self.seed, index])
        look = rng.spawn(1)[0]  # photometric draws: the geometry does not depend on `photometric`
        W, H = self.size
        source = self.sources[int(rng.integers(len(self.sources)))]
        A0, photo = self._reference(load_photo(source), rng)
        V = int(rng.integers(self.views[0], self.views[1] + 1))
        m = self.margin
        xs, ys = np.meshgrid(np.arange(m, W - 0.5 - m, self.grid_step), np.arange(m, H - 0.5 - m, self.grid_step))
        ref = np.stack([xs.ravel(), ys.ravel()], -1)
        loc = np.zeros((len(ref), V, 2))
        valid = np.zeros((len(ref), V), bool)
        loc[:, 0], valid[:, 0] = ref, True
        images = [cv2.warpPerspective(photo, A0, (W, H), flags=cv2.INTER_LINEAR)]
        support = np.full(photo.shape[:2], 255, np.uint8)
        radius = math.ceil(m)
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        for k in range(1, V):
            Hk = random_homography(rng, W, H, self.strength)
            Ak = Hk @ A0
            image = cv2.warpPerspective(photo, Ak, (W, H), flags=cv2.INTER_LINEAR)
            # 255 where every pixel within `margin` samples the photo only (no black border)
            inside = cv2.erode(cv2.warpPerspective(support, Ak, (W, H), flags=cv2.INTER_LINEAR), disc) == 255
            x = apply_homography(Hk, ref)
            ok = ((x[:, 0] >= -0.5 + m) & (x[:, 0] < W - 0.5 - m) & (x[:, 1] >= -0.5 + m) & (x[:, 1] < H - 0.5 - m))
            xi = np.rint(x[ok]).astype(int)
            ok[ok] = inside[xi[:, 1], xi[:, 0]]
            loc[:, k], valid[:, k] = x, ok
            images.append(photometric_change(image, look) if self.photometric else image)
        keep = valid[:, 1:].any(1)
        loc, valid = loc[keep], valid[keep]
        if len(loc) > self.max_tracks:
            pick = np.sort(rng.choice(len(loc), self.max_tracks, replace=False))
            loc, valid = loc[pick], valid[pick]
        coarse = perturb(loc, valid, 0, self.perturbation, rng)
        names = [f"{source}#{k}" for k in range(V)]
        return BagSample(np.stack(images), loc.astype(np.float32), coarse.astype(np.float32), valid, names)

    def __getitem__(self, index: int) -> dict:
        return self.sample(index).item()
