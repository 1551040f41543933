"""Synthetic scenes with exact ground truth, rendered by an exact CPU ray caster.

A scene is a ground plane, an optional room (four walls and a ceiling) and several objects
(boxes, spheres and upright panels) with real occlusions and cast shadows, seen by cameras on an
orbit around the objects or moving forward along a street of objects. Surfaces are matte
(Lambertian, one directional light plus ambient), so appearance is view-independent (unless
``specular`` > 0) and depth is exact.

Variants (and the hard cases: ``specular`` for shiny objects whose highlights move with the camera,
``fov_deg`` with ``orbit_radius`` and ``object_spread`` for a long lens, ``principal_dx``/``principal_dy``
for a decentred principal point, as in a cropped image):
- ``texture=textured``: real-photo textures (scikit-image's bundled sample images) and procedural
  ones (fractal noise, cells, stripes), prefiltered with a mip pyramid.
- ``texture=texture_poor``: nearly uniform matte albedo (a few percent of low-frequency variation)
  with gentle shading: the surfaces that defeat keypoint detectors. ``grain`` > 0 adds a faint fine
  grain (plaster, paint, sand: low-textured rather than texture-less surfaces, as in the
  detector-free SfM paper's texture-poor dataset); at 0 only edges and shading remain to match.

Conventions: world z is up; cameras are `cam_from_world` with OpenCV axes; pixel centre of the
top-left pixel at (0, 0); depth maps hold z-depth (camera-frame z) per pixel centre, 0 where a ray
hits nothing (``background=sky``).

Outputs of `generate(cfg)` in `cfg.out`:
(a) scene folder: ``images/<stem>.png``, ``intrins/<stem>.txt``, ``poses/<stem>.txt``,
    ``depths/<stem>.h5`` (dataset ``depth``);
(b) MegaDepth-style training layout under ``megadepth/``: ``<name>/images/``, ``<name>/depths/``
    (``.h5``), ``<name>/sparse/`` (COLMAP model whose 3D points give per-image visibility) and
    ``scene_info/<name>.npz`` in the LoFTR format (paths relative to ``megadepth/``; intrinsics in
    COLMAP's pixel convention, like MegaDepth's);
(c) ``gt_points.ply``: a dense ground-truth cloud sampled on the visible surfaces.
A ``scene.json`` manifest records the configuration; the folder is written atomically.

CLI: ``python -m dfsfm.data.synthetic out=DIR seed=0 num_views=20 width=640 height=480 ...``
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from omegaconf import OmegaConf
from omegaconf.errors import ConfigKeyError, ValidationError
from tqdm import tqdm

from ..geometry import Camera, Pose, look_at
from .ply import write_ply
from .scene import write_scene_gt

PHOTO_TEXTURES = ("astronaut.png", "coffee.png", "chelsea.png", "rocket.jpg", "brick.png",
                  "gravel.png", "grass.png", "motorcycle_left.png", "hubble_deep_field.jpg",
                  "retina.jpg", "coins.png", "camera.png", "moon.png", "color.png", "ihc.png")
MANIFEST = "scene.json"
GENERATOR_VERSION = 4  # bump when the same configuration renders differently


@dataclass
class SyntheticConfig:
    out: str = "???"
    seed: int = 0
    name: str = ""  # scene name in the MegaDepth layout; default synthetic_<texture>_<seed>
    num_views: int = 20
    width: int = 640
    height: int = 480
    fov_deg: float = 60.0  # horizontal field of view (a long lens: 2 atan(1 / (2 x 10)) = 5.7 for a focal of 10 x width)
    principal_dx: float = 0.0  # principal point offset from the image centre, pixels (a decentred or cropped camera)
    principal_dy: float = 0.0
    trajectory: str = "orbit"  # orbit | forward
    texture: str = "textured"  # textured | texture_poor
    texture_source: str = "mixed"  # mixed | photo | procedural (textured variant only)
    texel_density: float = 160.0  # texture pixels per metre
    grain: float = 0.0  # texture_poor: contrast of a fine albedo grain (e.g. 0.08: +-4 %), as on plaster, paint or sand
    grain_size: float = 0.03  # its blobs' size, metres (at least 4 texels)
    num_objects: int = 6
    object_spread: float = 0.0  # orbit: objects within +-this many metres of the centre (0: 0.35 x orbit_radius, >= 0.6)
    specular: float = 0.0  # shiny objects: strength of a white Blinn-Phong highlight that moves with the camera (0-1)
    shininess: float = 40.0  # its exponent (higher: smaller, sharper highlights)
    background: str = "room"  # room | sky
    shadows: bool = True
    supersample: int = 2  # rays per pixel per axis
    noise_std: float = 1.0  # per-view sensor noise, 8-bit levels
    orbit_radius: float = 4.5
    orbit_height: float = 1.8
    orbit_arc_deg: float = 360.0  # arc spanned by the orbit
    forward_step: float = 0.3  # metres between consecutive frames (forward trajectory)
    pose_jitter: float = 0.1  # random perturbation of camera positions, metres
    sparse_step: int = 16  # pixel step of the grid that seeds the sparse model's 3D points
    ply_step: int = 2  # pixel step of the dense cloud sampling
    ply_voxel: float = 0.01  # voxel size of the dense cloud, metres
    megadepth: bool = True
    ply: bool = True
    overwrite: bool = False  # replace a folder made by this generator


class SyntheticError(ValueError):
    pass


# ---- textures -----------------------------------------------------------------------------------
def _skimage_data_dir() -> Path:
    import importlib.util
    spec = importlib.util.find_spec("skimage.data")
    return Path(spec.origin).parent


def _load_photo(name: str) -> np.ndarray:
    im = cv2.imread(str(_skimage_data_dir() / name), cv2.IMREAD_COLOR)
    if im is None:
        raise SyntheticError(f"bundled texture {name} not found in scikit-image's data folder")
    return cv2.cvtColor(im, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def _fbm(rng, size: int, octaves: int = 6, base: int = 4) -> np.ndarray:
    """Fractal value noise in [0, 1], (size, size)."""
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        n = base * 2 ** o
        grid = rng.random((n + 1, n + 1)).astype(np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.55
    out /= total
    return (out - out.min()) / (np.ptp(out) + 1e-8)


def _procedural(rng, size: int = 512) -> np.ndarray:
    kind = rng.integers(3)
    palette = rng.random((3, 3)).astype(np.float32)
    if kind == 0:  # coloured fractal noise
        a, b = _fbm(rng, size), _fbm(rng, size, base=8)
        tex = palette[0] * a[..., None] + palette[1] * b[..., None] + 0.3 * palette[2]
    elif kind == 1:  # cells (Voronoi) with noise
        pts = rng.random((60, 2)) * size
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
        d = (xx[..., None] - pts[:, 0]) ** 2 + (yy[..., None] - pts[:, 1]) ** 2
        cell = np.argmin(d, axis=-1)
        cols = rng.random((60, 3)).astype(np.float32)
        tex = cols[cell] * (0.6 + 0.4 * _fbm(rng, size)[..., None])
    else:  # wavy stripes with noise
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
        warp = _fbm(rng, size, base=2)
        f = rng.uniform(6, 20)
        s = 0.5 + 0.5 * np.sin(2 * np.pi * (f * xx + 3 * warp))
        tex = palette[0] * s[..., None] + palette[1] * (1 - s[..., None])
        tex = tex * (0.7 + 0.3 * _fbm(rng, size, base=16)[..., None])
    return np.clip(tex, 0, 1).astype(np.float32)


def _poor(rng, size: int = 256, base: int = 2, grain: float = 0.0, grain_base: int = 64) -> np.ndarray:
    """Nearly uniform matte albedo: one colour, +-3 % low-frequency variation (`base` blobs across),
    and with `grain` > 0 a fine grain of that contrast (`grain_base` blobs across, two octaves)."""
    color = rng.uniform(0.45, 0.9, size=3).astype(np.float32)
    color = 0.7 * color + 0.3 * color.mean()  # desaturated, like painted or plastic surfaces
    var = 1.0 + 0.06 * (_fbm(rng, size, octaves=2, base=base) - 0.5)
    if grain > 0:
        var = var + grain * (_fbm(rng, size, octaves=2, base=grain_base) - 0.5)
    return (color * var[..., None]).astype(np.float32)


class Texture:
    """A mip pyramid sampled bilinearly with mirrored wrapping at a level chosen per sample."""

    def __init__(self, image: np.ndarray, density: float):
        self.levels = [image.astype(np.float32)]
        while min(self.levels[-1].shape[:2]) > 8:
            self.levels.append(cv2.pyrDown(self.levels[-1]))
        self.density = density

    def sample(self, uv: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """uv: (N, 2) metres; footprint: (N,) metres per sample -> (N, 3) albedo."""
        texels = footprint * self.density
        level = np.clip(np.floor(np.log2(np.maximum(texels, 1.0))), 0, len(self.levels) - 1).astype(int)
        out = np.empty((len(uv), 3), np.float32)
        for lv in np.unique(level):
            sel = level == lv
            img = self.levels[lv]
            h, w = img.shape[:2]
            s = self.density / 2 ** lv
            x = _mirror(uv[sel, 0] * s, w)
            y = _mirror(uv[sel, 1] * s, h)
            out[sel] = remap_points(img, x, y, cv2.BORDER_REFLECT)
        return out


def remap_points(img: np.ndarray, x: np.ndarray, y: np.ndarray, border: int) -> np.ndarray:
    """Bilinear samples of `img (H, W[, C])` at float pixel positions `x, y (N,)` -> `(N[, C])`."""
    n = len(x)
    cols = 1024
    rows = max(1, -(-n // cols))
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n], my[:n] = x, y
    res = cv2.remap(img, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=border)
    return res.reshape(rows * cols, *img.shape[2:])[:n]


def _mirror(x: np.ndarray, n: int) -> np.ndarray:
    period = 2 * n
    x = np.mod(x, period)
    return np.where(x >= n, period - x - 1, x)


# ---- primitives ---------------------------------------------------------------------------------
# Each primitive answers `t(o, d)`: ray parameter of the nearest hit in front (inf on a miss) for
# rays o + t d (o: (3,) or (N, 3), d: (N, 3) unit), and `surface(p)`: normal (N, 3) and texture
# coordinates in metres (N, 2) at surface points p (N, 3). Objects have a bounding sphere so that
# only rays that can hit them are tested.
INF = np.float64(np.inf)


def _sphere_candidates(o, d, c, r):
    """Rays (bool (N,)) that pass within r of c in front of their origin."""
    oc = o - c
    if oc.ndim == 1:  # one origin: rays inside the cone around the direction to the centre
        dist = np.linalg.norm(oc)
        if dist <= r:
            return np.ones(len(d), bool)
        return d @ (-oc / dist) >= np.sqrt(1 - (r / dist) ** 2)
    b = np.einsum("ij,ij->i", d, oc)
    cc = np.einsum("ij,ij->i", oc, oc) - r * r
    disc = b * b - cc
    return (disc >= 0) & (-b + np.sqrt(np.maximum(disc, 0)) > 0)


class Primitive:
    texture: int = 0
    occluder: bool = True
    bound: tuple | None = None  # (centre (3,), radius) or None for unbounded

    def t(self, o, d):
        if self.bound is None:
            return self._t(o, d)
        cand = np.flatnonzero(_sphere_candidates(o, d, *self.bound))
        out = np.full(len(d), INF)
        if len(cand):
            out[cand] = self._t(o if o.ndim == 1 else o[cand], d[cand])
        return out


@dataclass
class Plane(Primitive):
    """A rectangle: centre `p`, unit axes `u`, `v` (normal = u x v), half extents `hu`, `hv`."""
    p: np.ndarray
    u: np.ndarray
    v: np.ndarray
    hu: float
    hv: float
    texture: int = 0
    occluder: bool = True

    def __post_init__(self):
        self.n = np.cross(self.u, self.v)
        self.bound = (self.p, float(np.hypot(self.hu, self.hv)) * 1.0001) if self.occluder else None

    def _t(self, o, d):
        denom = d @ self.n
        po = self.p - o
        num = po @ self.n if po.ndim == 1 else np.einsum("ij,j->i", po, self.n)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / denom
        op = -po
        lu = op @ self.u + t * (d @ self.u)  # op: (3,) or (N, 3)
        lv = op @ self.v + t * (d @ self.v)
        ok = (t > 1e-6) & (np.abs(lu) <= self.hu) & (np.abs(lv) <= self.hv)
        return np.where(ok, t, INF)

    def surface(self, p, d):
        """Texture coordinates run from the rectangle's corner, (0, 0) to (2 hu, 2 hv): a texture
        stretched over a background plane covers it once, never mirrored about its centre."""
        rel = p - self.p
        n = np.where(((d @ self.n) < 0)[:, None], self.n, -self.n)  # two-sided: face the ray
        return n, np.stack([rel @ self.u + self.hu, rel @ self.v + self.hv], -1)


@dataclass
class Sphere(Primitive):
    c: np.ndarray
    r: float
    texture: int = 0
    occluder: bool = True

    def __post_init__(self):
        self.bound = (self.c, self.r * 1.0001)

    def _t(self, o, d):
        oc = o - self.c
        b = d @ oc if oc.ndim == 1 else np.einsum("ij,ij->i", d, oc)
        cc = (oc @ oc if oc.ndim == 1 else np.einsum("ij,ij->i", oc, oc)) - self.r ** 2
        disc = b * b - cc
        sq = np.sqrt(np.maximum(disc, 0))
        t0, t1 = -b - sq, -b + sq
        t = np.where(t0 > 1e-6, t0, np.where(t1 > 1e-6, t1, INF))
        return np.where(disc >= 0, t, INF)

    def surface(self, p, d):
        n = (p - self.c) / self.r
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        lon = np.arctan2(n[:, 1], n[:, 0])
        lat = np.arccos(np.clip(n[:, 2], -1, 1))
        return n, np.stack([(lon + np.pi) * self.r, lat * self.r], -1)  # from 0: not mirrored about lon = 0


@dataclass
class Box(Primitive):
    c: np.ndarray
    h: np.ndarray  # half sizes (3,)
    yaw: float
    texture: int = 0
    occluder: bool = True

    def __post_init__(self):
        cy, sy = np.cos(self.yaw), np.sin(self.yaw)
        self.R = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])  # world_from_box rotation
        self.bound = (self.c, float(np.linalg.norm(self.h)) * 1.0001)

    def _t(self, o, d):
        ol = (o - self.c) @ self.R
        dl = d @ self.R
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dl
            t1 = (-self.h - ol) * inv
            t2 = (self.h - ol) * inv
        tn = np.nan_to_num(np.minimum(t1, t2), nan=-INF)
        tf = np.nan_to_num(np.maximum(t1, t2), nan=INF)
        tmin, tmax = tn.max(-1), tf.min(-1)
        return np.where((tmax >= tmin) & (tmin > 1e-6), tmin, INF)

    def surface(self, p, d):
        pl = (p - self.c) @ self.R
        axis = np.argmax(np.abs(pl) / self.h, axis=-1)  # the face the point lies on
        idx = np.arange(len(pl))
        sign = np.sign(pl[idx, axis])
        nl = np.zeros_like(pl)
        nl[idx, axis] = sign
        a1, a2 = (axis + 1) % 3, (axis + 2) % 3
        face = axis * 2 + (sign > 0)  # offset texture coordinates per face so faces differ
        # from the face's corner (not mirrored about its centre), offset per face so faces differ
        uv = np.stack([pl[idx, a1] + self.h[a1] + 3.1 * face, pl[idx, a2] + self.h[a2] + 1.7 * face], -1)
        return nl @ self.R.T, uv


# ---- scene layout -------------------------------------------------------------------------------
@dataclass
class SceneModel:
    primitives: list
    textures: list
    light: np.ndarray
    ambient: float
    sky: np.ndarray
    camera: Camera
    poses: list = field(default_factory=list)
    specular: float = 0.0  # objects' Blinn-Phong highlight strength (view-dependent appearance)
    shininess: float = 40.0


def _textures(cfg: SyntheticConfig, rng, count: int, background_extent: float) -> list[Texture]:
    """`count` object textures, then 6 background ones (ground, 4 walls, ceiling).

    Object textures repeat (mirrored) every few metres, but objects are smaller than one period.
    Background surfaces are large: each gets one unique texture stretched over the whole surface
    (textured: a 2048^2 photo or pattern with fractal detail on top; texture-poor: 1024^2 of the
    same faint mottling as the objects', at the objects' blob size), so nothing repeats across
    the scene — repeated texture would make false matches that agree with a wrong geometry.
    """
    out = []
    photos = list(PHOTO_TEXTURES)
    rng.shuffle(photos)
    for i in range(count + 6):
        background = i >= count
        if cfg.texture == "texture_poor":
            # the objects' mottling has 2 blobs per 256 texels (1.6 m at 160 texels/m)
            blobs = max(2, int(round(2 * background_extent * cfg.texel_density / 128))) if background else 2
            size = 1024 if background else 256
            metres = 2 * background_extent if background else size / cfg.texel_density
            grain_base = int(np.clip(round(metres / cfg.grain_size), 2, size // 8))  # 2 octaves: >= 4 texels a blob
            img = _poor(rng, size, base=blobs, grain=cfg.grain, grain_base=grain_base)
        elif cfg.texture_source == "photo" or (cfg.texture_source == "mixed" and i % 2 == 0):
            img = _load_photo(photos[i % len(photos)])
        else:
            img = _procedural(rng)
        if background and cfg.texture != "textured":
            out.append(Texture(img, img.shape[0] / (2 * background_extent)))
        elif background:
            size = 2048
            img = cv2.resize(img, (size, size), interpolation=cv2.INTER_CUBIC)
            detail = _fbm(rng, size, octaves=5, base=32)
            img = np.clip(img * (0.55 + 0.45 * detail[..., None]), 0, 1).astype(np.float32)
            out.append(Texture(img, size / (2 * background_extent)))
        else:
            out.append(Texture(img, cfg.texel_density))
    return out


def _place_objects(cfg, rng, centres_region):
    """Non-overlapping footprints: returns list of (x, y, radius)."""
    placed = []
    tries = 0
    while len(placed) < cfg.num_objects and tries < 5000:
        tries += 1
        x, y = centres_region(rng)
        r = rng.uniform(0.3, 0.6)
        if all(np.hypot(x - px, y - py) > r + pr + 0.1 for px, py, pr in placed):
            placed.append((x, y, r))
    return placed


def build_scene(cfg: SyntheticConfig) -> SceneModel:
    rng = np.random.default_rng(cfg.seed)
    if cfg.trajectory == "orbit":
        spread = cfg.object_spread if cfg.object_spread > 0 else max(0.6, cfg.orbit_radius * 0.35)
        region = lambda g: g.uniform(-spread, spread, 2)  # noqa: E731
        extent = cfg.orbit_radius * 2.2
    else:
        length = cfg.forward_step * cfg.num_views
        region = lambda g: (g.choice([-1, 1]) * g.uniform(1.0, 2.2), g.uniform(0.5, length + 4))  # noqa: E731
        extent = length + 10
    footprints = _place_objects(cfg, rng, region)
    # textures from their own stream: a seed gives the same geometry in both texture variants
    textures = _textures(cfg, np.random.default_rng([cfg.seed, 3]), len(footprints), extent)
    prims: list = []
    for k, (x, y, r) in enumerate(footprints):
        kind = rng.choice(["box", "sphere", "panel"], p=[0.45, 0.35, 0.2])
        if kind == "box":
            h = np.array([r * rng.uniform(0.6, 1.0), r * rng.uniform(0.6, 1.0), rng.uniform(0.3, 0.9)])
            prims.append(Box(np.array([x, y, h[2]]), h, rng.uniform(0, np.pi), texture=k))
        elif kind == "sphere":
            rad = r * rng.uniform(0.7, 1.0)
            prims.append(Sphere(np.array([x, y, rad + rng.uniform(0, 0.3) * (rng.random() < 0.3)]), rad, texture=k))
        else:  # an upright panel, like a poster on a stand
            yaw = rng.uniform(0, np.pi)
            u = np.array([np.cos(yaw), np.sin(yaw), 0.0])
            hv = rng.uniform(0.4, 0.8)
            prims.append(Plane(np.array([x, y, hv + 0.05]), u, np.array([0, 0, 1.0]), r, hv, texture=k))
    t0 = len(footprints)
    cx, cy = (0.0, 0.0) if cfg.trajectory == "orbit" else (0.0, extent / 2 - 5)
    ex = extent
    prims.append(Plane(np.array([cx, cy, 0.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), ex, ex,
                       texture=t0, occluder=False))
    if cfg.background == "room":
        hgt = 5.0
        for k, (nx, ny) in enumerate([(1, 0), (-1, 0), (0, 1), (0, -1)]):
            p = np.array([cx + nx * ex, cy + ny * ex, hgt / 2])
            u = np.array([-ny, nx, 0.0])
            prims.append(Plane(p, u, np.array([0, 0, 1.0]), ex, hgt / 2, texture=t0 + 1 + k, occluder=False))
        prims.append(Plane(np.array([cx, cy, hgt]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), ex, ex,
                           texture=t0 + 5, occluder=False))
    az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(40, 65))
    light = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    ambient = 0.35 if cfg.texture == "textured" else 0.55
    fx = cfg.width / 2 / np.tan(np.radians(cfg.fov_deg) / 2)
    camera = Camera("PINHOLE", cfg.width, cfg.height,
                    np.array([fx, fx, (cfg.width - 1) / 2 + cfg.principal_dx, (cfg.height - 1) / 2 + cfg.principal_dy]))
    scene = SceneModel(prims, textures, light, ambient, np.array([0.55, 0.7, 0.9]), camera,
                       specular=float(cfg.specular), shininess=float(cfg.shininess))
    scene.poses = _trajectory(cfg, rng)
    return scene


def _trajectory(cfg, rng) -> list[Pose]:
    poses = []
    n = cfg.num_views
    for i in range(n):
        jit = rng.normal(scale=cfg.pose_jitter, size=3)
        if cfg.trajectory == "orbit":
            arc = np.radians(cfg.orbit_arc_deg)
            a = arc * i / (n if cfg.orbit_arc_deg >= 360 else max(n - 1, 1))
            eye = np.array([cfg.orbit_radius * np.cos(a), cfg.orbit_radius * np.sin(a), cfg.orbit_height]) + jit
            target = np.array([0.0, 0.0, 0.4]) + rng.normal(scale=0.15, size=3)
        else:
            eye = np.array([0.0, i * cfg.forward_step, 1.3]) + jit * np.array([1, 0.3, 0.5])
            yaw = rng.normal(scale=np.radians(4))
            target = eye + np.array([np.sin(yaw), np.cos(yaw), -0.12])
        poses.append(look_at(eye, target))
    return poses


# ---- rendering ----------------------------------------------------------------------------------
def _cast(prims, o, d):
    """Nearest hit over primitives: t (N,) (inf: none) and primitive index (N,) (-1: none)."""
    best = np.full(len(d), INF)
    idx = np.full(len(d), -1)
    for k, prim in enumerate(prims):
        t = prim.t(o, d)
        closer = t < best
        best = np.where(closer, t, best)
        idx[closer] = k
    return best, idx


def _occluded(prims, points, light):
    blocked = np.zeros(len(points), bool)
    d = np.broadcast_to(light, points.shape)
    for prim in prims:
        if prim.occluder:
            blocked |= np.isfinite(prim.t(points, d))
    return blocked


def _rays(camera: Camera, pose: Pose, ss: int):
    """World rays through sub-pixel samples: origin (3,), dirs (H*W*ss*ss, 3) unit, z-scale (N,)."""
    w, h = camera.width, camera.height
    fx, fy = (float(v) for v in camera.focal)
    cx, cy = (float(v) for v in camera.principal_point)
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    xs = ((np.arange(w)[:, None] + offs[None]).ravel() - cx) / fx
    ys = ((np.arange(h)[:, None] + offs[None]).ravel() - cy) / fy
    inv_norm = 1.0 / np.sqrt(xs[None, :] ** 2 + ys[:, None] ** 2 + 1.0)  # (H*ss, W*ss)
    R = pose.R  # world direction = R^T (x, y, 1) = x R[0] + y R[1] + R[2]
    dirs = (xs[None, :, None] * R[0] + ys[:, None, None] * R[1] + R[2]) * inv_norm[..., None]
    return pose.center, dirs.reshape(-1, 3), inv_norm.ravel()  # z-depth = t / |ray| = t * inv_norm


def render_view(scene: SceneModel, pose: Pose, ss: int, shadows: bool, rng, noise_std: float):
    """Returns image (H, W, 3) uint8 and z-depth (H, W) float32 at pixel centres (0 = no surface)."""
    cam = scene.camera
    w, h = cam.width, cam.height
    o, d, zs = _rays(cam, pose, ss)
    t, idx = _cast(scene.primitives, o, d)
    hit = np.flatnonzero(idx >= 0)
    color = np.tile(scene.sky.astype(np.float32), (len(d), 1))
    f = float(cam.focal[0])
    if len(hit):
        th, dh, prim_idx = t[hit], d[hit], idx[hit]
        ph = o + th[:, None] * dh
        n = np.empty((len(hit), 3))
        albedo = np.empty((len(hit), 3), np.float32)
        for k in np.unique(prim_idx):
            sel = prim_idx == k
            prim = scene.primitives[k]
            n[sel], uv = prim.surface(ph[sel], dh[sel])
            cosang = np.abs((n[sel] * dh[sel]).sum(-1))
            footprint = th[sel] / (f * ss) / np.maximum(cosang, 0.2)
            albedo[sel] = scene.textures[prim.texture].sample(uv, footprint)
        lam = np.clip(n @ scene.light, 0, 1)
        if shadows:
            lit = np.flatnonzero(lam > 0)
            blocked = _occluded(scene.primitives, ph[lit] + 1e-4 * n[lit], scene.light)
            lam[lit[blocked]] = 0.0
        shade = scene.ambient + (1 - scene.ambient) * lam
        color[hit] = albedo * shade[:, None].astype(np.float32)
        if scene.specular > 0:  # objects only: a highlight at the half vector of light and view
            shiny = np.array([scene.primitives[k].occluder for k in range(len(scene.primitives))])[prim_idx]
            half = scene.light - dh
            half /= np.linalg.norm(half, axis=-1, keepdims=True)
            spec = scene.specular * np.clip((n * half).sum(-1), 0, 1) ** scene.shininess * (lam > 0) * shiny
            color[hit] += spec[:, None].astype(np.float32)
    img = color.reshape(h, ss, w, ss, 3).mean(axis=(1, 3))
    if noise_std > 0:
        img = img + rng.normal(scale=noise_std / 255.0, size=img.shape)
    img = np.clip(np.round(img * 255), 0, 255).astype(np.uint8)
    # exact depth at pixel centres
    if ss == 1:
        tc, zc = t, zs
    else:
        o, dc, zc = _rays(cam, pose, 1)
        tc, _ = _cast(scene.primitives, o, dc)
    depth = np.where(np.isfinite(tc), tc * zc, 0.0).reshape(h, w).astype(np.float32)
    return img, depth


def render_all(scene: SceneModel, cfg: SyntheticConfig, progress: bool = True):
    """Render every view of `scene`: lists of images (H, W, 3) uint8 and depths (H, W) float32."""
    images, depths = [], []
    for i, pose in enumerate(tqdm(scene.poses, desc="render", unit="view", disable=not progress)):
        rng = np.random.default_rng([cfg.seed, 2, i])  # per-view sensor noise
        img, depth = render_view(scene, pose, cfg.supersample, cfg.shadows, rng, cfg.noise_std)
        images.append(img)
        depths.append(depth)
    return images, depths


# ---- ground-truth products ----------------------------------------------------------------------
def backproject(camera: Camera, pose: Pose, depth: np.ndarray, step: int = 1):
    """World points `(N, 3)` and their pixel `(N, 2)` of every `step`-th valid pixel of `depth`."""
    ys, xs = np.mgrid[0:depth.shape[0]:step, 0:depth.shape[1]:step]
    z = depth[ys, xs].ravel()
    pix = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)
    ok = z > 0
    pts_cam = camera.unproject(pix[ok], z[ok].astype(np.float64))
    return pose.inv().transform(pts_cam), pix[ok]


def _voxel_unique(points: np.ndarray, voxel: float) -> np.ndarray:
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def bilinear(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Sample `img (H, W)` at pixels `xy (N, 2)` (bilinear, border clamped)."""
    return remap_points(img.astype(np.float32), xy[:, 0], xy[:, 1], cv2.BORDER_REPLICATE)


def depth_at(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear depth at `uv (N, 2)`, 0 where any of the four neighbours is invalid or outside."""
    h, w = depth.shape
    x0, y0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 < w - 1) & (y0 < h - 1)
    out = np.zeros(len(uv))
    if inside.any():
        xi, yi = x0[inside], y0[inside]
        nb = np.stack([depth[yi, xi], depth[yi, xi + 1], depth[yi + 1, xi], depth[yi + 1, xi + 1]], -1)
        val = bilinear(depth, uv[inside])
        out[inside] = np.where((nb > 0).all(-1), val, 0.0)
    return out


def visibility(camera: Camera, poses: list[Pose], depths: list[np.ndarray], points: np.ndarray,
               rel_tol: float = 5e-3):
    """Per view: (visible (N,) bool, pixels (N, 2)) of world points, by depth test.

    A point is visible when it projects inside the image in front of the camera and its z-depth
    agrees with the depth map (the four neighbouring depths all valid, relative error < rel_tol).
    """
    out = []
    for pose, depth in zip(poses, depths):
        pc = pose.transform(points)
        pix, front = camera.project(pc)
        inside = front & camera.in_image(pix, margin=1.0)
        z_map = np.zeros(len(points))
        z_map[inside] = depth_at(depth, pix[inside])
        vis = inside & (z_map > 0) & (np.abs(z_map - pc[:, 2]) < rel_tol * np.abs(pc[:, 2]))
        out.append((vis, pix))
    return out


def sparse_model(camera: Camera, poses: list[Pose], depths: list[np.ndarray], images: list[np.ndarray],
                 names: list[str], step: int, rng, min_views: int = 2):
    """COLMAP-style sparse model whose 3D points carry exact per-image visibility.

    Seeds: every `step`-th pixel (random sub-pixel offset) of every depth map, back-projected and
    de-duplicated on a voxel grid; each point is observed by every view that sees it (depth test).
    Returns a `dfsfm.data.colmap_model.Model` and the per-view visibility list.
    """
    from .colmap_model import ImageRecord, Model, Point3D

    seeds = []
    for pose, depth in zip(poses, depths):
        ys, xs = np.mgrid[step // 2:depth.shape[0] - 1:step, step // 2:depth.shape[1] - 1:step]
        pix = np.stack([xs.ravel(), ys.ravel()], -1) + rng.uniform(-0.5, 0.5, (xs.size, 2))
        z = bilinear(depth, pix)
        # keep seeds whose four neighbours are valid (no interpolation across silhouettes)
        x0, y0 = np.floor(pix[:, 0]).astype(int), np.floor(pix[:, 1]).astype(int)
        nb = np.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]], -1)
        ok = (nb > 0).all(-1) & (np.ptp(nb, axis=-1) < 0.01 * nb.max(-1))
        seeds.append(pose.inv().transform(camera.unproject(pix[ok], z[ok].astype(np.float64))))
    points = np.concatenate(seeds)
    scale = np.median(np.linalg.norm(points - points.mean(0), axis=1))
    points = points[_voxel_unique(points, scale * 0.02)]
    vis = visibility(camera, poses, depths, points)
    count = np.sum([v for v, _ in vis], axis=0)
    keep = count >= min_views
    points = points[keep]
    vis = [(v[keep], p[keep]) for v, p in vis]
    model = Model(cameras={1: camera})
    tracks: list[list[tuple[int, int]]] = [[] for _ in range(len(points))]
    for i, (pose, (v, pix), name) in enumerate(zip(poses, vis, names)):
        ids = np.flatnonzero(v)
        for k, pid in enumerate(ids):
            tracks[pid].append((i + 1, k))
        model.images[i + 1] = ImageRecord(name, 1, pose, pix[ids], ids.astype(np.int64) + 1)
    for pid, xyz in enumerate(points):
        # colour: the pixel of the first observation
        iid, k = tracks[pid][0]
        x, y = np.round(model.images[iid].keypoints[k]).astype(int)
        rgb = images[iid - 1][np.clip(y, 0, camera.height - 1), np.clip(x, 0, camera.width - 1)]
        model.points3D[pid + 1] = Point3D(xyz, np.array(tracks[pid], dtype=np.int64), rgb)
    return model, vis


def pair_infos(vis: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """LoFTR `pair_infos`: object array of rows `[array([i, j]), overlap, central_match]` for every
    pair with shared points. overlap = |common points| / min(|points of i|, |points of j|);
    central_match = (x_i, y_i, x_j, y_j) of the common point nearest the centroid of view i."""
    rows = []
    n = len(vis)
    for i in range(n):
        for j in range(i + 1, n):
            common = vis[i][0] & vis[j][0]
            nc = int(common.sum())
            if nc == 0:
                continue
            overlap = nc / min(int(vis[i][0].sum()), int(vis[j][0].sum()))
            pi, pj = vis[i][1][common], vis[j][1][common]
            c = np.argmin(np.linalg.norm(pi - pi.mean(0), axis=1))
            rows.append([np.array([i, j]), float(overlap), np.concatenate([pi[c], pj[c]])])
    out = np.empty((len(rows), 3), dtype=object)
    for k, r in enumerate(rows):
        out[k, 0], out[k, 1], out[k, 2] = r
    return out


def _obj_array(items) -> np.ndarray:
    out = np.empty(len(items), dtype=object)
    for k, it in enumerate(items):
        out[k] = it
    return out


def write_depth_h5(path: Path, depth: np.ndarray) -> None:
    import h5py
    with h5py.File(path, "w") as f:
        f.create_dataset("depth", data=depth.astype(np.float32), compression="gzip", compression_opts=1)


def read_depth_h5(path: str | Path) -> np.ndarray:
    import h5py
    with h5py.File(path, "r") as f:
        return f["depth"][()]


def montage(images: list[np.ndarray], cols: int = 4, width: int = 1280) -> np.ndarray:
    """A contact sheet (RGB uint8) of the given views."""
    h, w = images[0].shape[:2]
    tw = width // cols
    th = int(round(h * tw / w))
    rows = (len(images) + cols - 1) // cols
    sheet = np.full((rows * th, cols * tw, 3), 255, np.uint8)
    for k, im in enumerate(images):
        r, c = divmod(k, cols)
        sheet[r * th:(r + 1) * th, c * tw:(c + 1) * tw] = cv2.resize(im, (tw, th), interpolation=cv2.INTER_AREA)
    return sheet


# ---- driver -------------------------------------------------------------------------------------
def validate(cfg: SyntheticConfig) -> None:
    choices = {"trajectory": ("orbit", "forward"), "texture": ("textured", "texture_poor"),
               "texture_source": ("mixed", "photo", "procedural"), "background": ("room", "sky")}
    for key, allowed in choices.items():
        if getattr(cfg, key) not in allowed:
            raise SyntheticError(f"{key}={getattr(cfg, key)!r} is not one of {', '.join(allowed)}")
    positive = ("num_views", "width", "height", "supersample", "sparse_step", "ply_step")
    for key in positive:
        if getattr(cfg, key) < 1:
            raise SyntheticError(f"{key}={getattr(cfg, key)} must be >= 1")
    if cfg.num_views < 2:
        raise SyntheticError(f"num_views={cfg.num_views}: a scene needs at least 2 views")
    if not 1.0 < cfg.fov_deg < 170.0:
        raise SyntheticError(f"fov_deg={cfg.fov_deg} must be in (1, 170)")
    if cfg.num_objects < 0 or cfg.texel_density <= 0 or cfg.ply_voxel <= 0 or cfg.noise_std < 0:
        raise SyntheticError("num_objects, noise_std must be >= 0 and texel_density, ply_voxel > 0")
    if abs(cfg.principal_dx) >= cfg.width / 2 or abs(cfg.principal_dy) >= cfg.height / 2:
        raise SyntheticError(f"principal_dx={cfg.principal_dx}, principal_dy={cfg.principal_dy} must put the "
                             f"principal point inside the {cfg.width}x{cfg.height} image")
    if not 0 <= cfg.grain <= 0.5 or cfg.grain_size <= 0:
        raise SyntheticError(f"grain={cfg.grain} must be in [0, 0.5] and grain_size={cfg.grain_size} > 0 (metres)")
    if not 0 <= cfg.specular <= 1 or cfg.shininess <= 0 or cfg.object_spread < 0:
        raise SyntheticError(f"specular={cfg.specular} must be in [0, 1], shininess={cfg.shininess} > 0 and "
                             f"object_spread={cfg.object_spread} >= 0")
    if cfg.out in ("???", ""):
        raise SyntheticError("out=DIR is required (the folder to write the scene into)")


def _config_dict(cfg: SyntheticConfig) -> dict:
    d = asdict(cfg)
    for k in ("out", "overwrite"):
        d.pop(k)
    d["generator_version"] = GENERATOR_VERSION
    return d


def _prepare_out(cfg: SyntheticConfig) -> Path | None:
    """Checks the output folder. Returns None when it already holds this exact scene."""
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise SyntheticError(f"out={out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        manifest = out / MANIFEST
        if manifest.is_file():
            try:
                previous = json.loads(manifest.read_text())["config"]
            except (ValueError, KeyError):
                previous = None
            if previous == _config_dict(cfg):
                return None
            if cfg.overwrite:
                return out
            raise SyntheticError(f"out={out} holds a different synthetic scene; pass overwrite=true to "
                                 f"replace it or choose another folder")
        raise SyntheticError(f"out={out} exists and has other content; choose an empty or new folder")
    return out


def generate(cfg: SyntheticConfig, progress: bool = True) -> Path:
    """Render the scene described by `cfg` into `cfg.out` (see the module docstring)."""
    validate(cfg)
    out = _prepare_out(cfg)
    if out is None:
        if progress:
            print(f"{cfg.out}: up to date (same configuration), nothing to do")
        return Path(cfg.out)
    name = cfg.name or f"synthetic_{cfg.texture}_{cfg.seed}"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    start = time.perf_counter()
    try:
        scene = build_scene(cfg)
        rng = np.random.default_rng([cfg.seed, 1])
        names = [f"{i:03d}.png" for i in range(cfg.num_views)]
        images, depths = render_all(scene, cfg, progress)
        for sub in ("images", "depths"):
            (tmp / sub).mkdir()
        for nm, img, depth in zip(names, images, depths):
            cv2.imwrite(str(tmp / "images" / nm), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            write_depth_h5(tmp / "depths" / f"{Path(nm).stem}.h5", depth)
        K = np.asarray(scene.camera.K())
        write_scene_gt(tmp, names, [K] * len(names), scene.poses)
        stats = {"views": cfg.num_views, "valid_depth_fraction": float(np.mean([(d > 0).mean() for d in depths]))}
        if cfg.megadepth:
            stats.update(_write_megadepth(tmp, name, scene, names, images, depths, rng, cfg.sparse_step))
        if cfg.ply:
            stats["gt_points"] = _write_gt_cloud(tmp / "gt_points.ply", scene, images, depths, cfg)
        cv2.imwrite(str(tmp / "preview.png"),
                    cv2.cvtColor(montage(images[:min(8, len(images))]), cv2.COLOR_RGB2BGR))
        stats["seconds"] = round(time.perf_counter() - start, 2)
        (tmp / MANIFEST).write_text(json.dumps({"config": _config_dict(cfg), "name": name,
                                                "stats": stats}, indent=2))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if progress:
        print(f"wrote {out}: {cfg.num_views} views {cfg.width}x{cfg.height} ({cfg.texture}, {cfg.trajectory}) "
              f"in {stats['seconds']:.1f} s; " + ", ".join(f"{k}={v}" for k, v in stats.items() if k != "seconds"))
    return out


def _write_megadepth(root: Path, name: str, scene: SceneModel, names, images, depths, rng,
                     step: int) -> dict:
    from .colmap_model import write_model

    md = root / "megadepth"
    img_dir, dep_dir = md / name / "images", md / name / "depths"
    img_dir.mkdir(parents=True)
    dep_dir.mkdir(parents=True)
    for nm in names:
        src = root / "images" / nm
        try:
            os.link(src, img_dir / nm)
        except OSError:
            shutil.copyfile(src, img_dir / nm)
        shutil.copyfile(root / "depths" / f"{Path(nm).stem}.h5", dep_dir / f"{Path(nm).stem}.h5")
    model, vis = sparse_model(scene.camera, scene.poses, depths, images, names, step=step, rng=rng)
    write_model(model, md / name / "sparse")
    K = np.asarray(scene.camera.K())
    K_colmap = K.copy()  # scene_info intrinsics use COLMAP's pixel centre (0.5), as MegaDepth's do
    K_colmap[:2, 2] += 0.5
    id_to_2d = []
    for i in range(len(names)):
        im = model.images[i + 1]
        id_to_2d.append({int(pid): im.keypoints[k].copy() for k, pid in enumerate(im.point3D_ids)})
    (md / "scene_info").mkdir()
    infos = pair_infos(vis)
    np.savez(md / "scene_info" / f"{name}.npz",
             image_paths=_obj_array([f"{name}/images/{nm}" for nm in names]),
             depth_paths=_obj_array([f"{name}/depths/{Path(nm).stem}.h5" for nm in names]),
             intrinsics=_obj_array([K_colmap.copy() for _ in names]),
             poses=_obj_array([p.matrix() for p in scene.poses]),
             pair_infos=infos,
             points3D_id_to_2D=_obj_array(id_to_2d))
    return {"sparse_points": len(model.points3D), "pairs_with_overlap": len(infos)}


def _write_gt_cloud(path: Path, scene: SceneModel, images, depths, cfg: SyntheticConfig) -> int:
    pts, cols = [], []
    for pose, depth, img in zip(scene.poses, depths, images):
        p, pix = backproject(scene.camera, pose, depth, cfg.ply_step)
        pts.append(p)
        cols.append(img[pix[:, 1].astype(int), pix[:, 0].astype(int)])
    pts, cols = np.concatenate(pts), np.concatenate(cols)
    keep = _voxel_unique(pts, cfg.ply_voxel)
    write_ply(path, pts[keep], cols[keep])
    return int(len(keep))


def parse_cli(argv: list[str]) -> SyntheticConfig:
    """`key=value` arguments (OmegaConf dotlist) over the defaults; unknown keys are errors."""
    base = OmegaConf.structured(SyntheticConfig)
    bad = [a for a in argv if "=" not in a]
    if bad:
        raise SyntheticError(f"arguments are key=value; got {bad[0]!r}")
    valid = set(SyntheticConfig.__dataclass_fields__)
    for a in argv:
        key = a.split("=", 1)[0]
        if key not in valid:
            raise SyntheticError(f"unknown option {key!r}; valid options: {', '.join(sorted(valid))}")
    try:
        cfg = OmegaConf.merge(base, OmegaConf.from_dotlist(argv))
    except (ConfigKeyError, ValidationError) as e:
        raise SyntheticError(str(e).splitlines()[0]) from e
    return OmegaConf.to_object(cfg)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        print("options (defaults):")
        for k, v in asdict(SyntheticConfig()).items():
            print(f"  {k}={v}")
        return 0
    # SIGTERM -> SystemExit, so that the temporary folder is removed on the way out
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        generate(parse_cli(argv))
    except SyntheticError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
