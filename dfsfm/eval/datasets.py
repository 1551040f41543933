"""Benchmark datasets: readers for the evaluation layouts and the image bags that are reconstructed.

Every dataset becomes a list of `EvalUnit`s, one per scene or per image bag: a set of images with
ground-truth `cam_from_world` poses (and intrinsics when the layout has them) and, for the
triangulation metrics, an optional ground-truth cloud. `materialize(unit, folder)` writes a unit
as a scene folder (`images/` symlinks, `intrins/`, `poses/`) so that `run_sfm` reads it like any
other input.

Layouts (`dataset.type`):

- ``scene_folder``: `root` is a scene folder (`images/`, `poses/`, optional `intrins/`) or a folder of
  them. ``texture_poor`` (the paper's texture-poor SfM dataset) is this layout with bags of 5/10/20.
- ``eth3d``: `<root>/<scene>/images/dslr_images_undistorted/*.JPG`,
  `<scene>/dslr_calibration_undistorted/{cameras,images,points3D}.txt` (COLMAP text; image names
  are `dslr_images_undistorted/<file>`), optional `<scene>/dslr_scan_eval/scan*.ply` with
  `scan_alignment.mlp` (MeshLab project: a 4x4 scan-to-world matrix per scan) as the GT cloud.
- ``imc``: phototourism, `<root>/<scene>/<subset_dir>/images/<stem>.jpg`,
  `<subset_dir>/calibration/calibration_<stem>.h5` (datasets `K` (3, 3), `R` (3, 3), `T` (3,):
  `cam_from_world`; K in COLMAP's pixel convention, converted here) and bag lists in
  `<subset_dir>/sub_set/<k>bag_<id>.txt` (one image per line).
- ``synthetic``: scenes rendered by `dfsfm.data.synthetic` (generated once, cached by configuration),
  with `gt_points.ply` as the GT cloud.

Bags: `bags.lists` names, relative to a scene folder, either a file with one bag per line (image
names separated by spaces) or a folder of bag files with one image per line (IMC's `sub_set/`).
Without lists, `bags.sizes` samples `bags.per_size` random bags of each size, seeded by `bags.seed`
and the scene name (IMC-style); `sizes: []` evaluates the whole scene as one unit.

Pixel convention of the intrinsics returned here: centre of the top-left pixel at (0, 0).
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import xml.etree.ElementTree as ET
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import MissingMandatoryValue

from ..data.images import list_images, natural_sort_key
from ..data.scene import SceneFormatError, read_scene, write_scene_gt
from ..geometry import Pose

log = logging.getLogger("dfsfm")

DATASET_TYPES = ("scene_folder", "eth3d", "imc", "synthetic")


class DatasetError(ValueError):
    """A benchmark dataset that cannot be read; the message names the file or the option."""


@dataclass
class GTCloud:
    """Ground-truth point cloud: PLY files, each with a 4x4 file-to-world matrix."""

    files: list[tuple[Path, np.ndarray]]
    max_points: int | None = None  # random subsample (seeded) above this many points

    def load(self) -> np.ndarray:
        """`(M, 3)` float64 world points."""
        from ..data.ply import read_ply

        parts = []
        for path, T in self.files:
            xyz, _ = read_ply(path)
            parts.append(xyz @ T[:3, :3].T + T[:3, 3])
        pts = np.concatenate(parts) if parts else np.zeros((0, 3))
        if self.max_points and len(pts) > self.max_points:
            idx = np.random.default_rng(0).choice(len(pts), self.max_points, replace=False)
            pts = pts[np.sort(idx)]
        return pts


@dataclass
class EvalUnit:
    """One reconstruction of a benchmark: a scene, or a bag of a scene's images."""

    scene: str
    bag: str | None  # None: the whole scene
    names: list[str]  # image names (unique file names) in natural order
    image_paths: dict[str, Path]
    gt_poses: dict[str, Pose]  # name -> cam_from_world
    intrinsics: dict[str, np.ndarray] | None = None  # name -> (3, 3) K
    gt_cloud: GTCloud | None = None
    tri_thresholds: list[float] = field(default_factory=list)
    tri_relative: bool = False  # thresholds are fractions of the GT cloud's bounding-box diagonal
    depths: dict[str, Path] | None = None  # name -> z-depth map (.h5): the models' tracks are checked against it

    @property
    def id(self) -> str:
        """`scene` or `scene/bag`: unique within a dataset, used in output paths."""
        return self.scene if self.bag is None else f"{self.scene}/{self.bag}"


def depth_maps(scene) -> dict[str, Path] | None:
    """`depths/<stem>.h5` of every view of a scene folder (the synthetic scenes' layout), or None."""
    paths = {v.name: scene.root / "depths" / f"{v.stem}.h5" for v in scene.views}
    return paths if paths and all(p.is_file() for p in paths.values()) else None


# ---- bags ----------------------------------------------------------------------------------------
def _resolve_name(token: str, names: set[str], stems: dict[str, str]) -> str | None:
    base = token.replace("\\", "/").rsplit("/", 1)[-1]
    if base in names:
        return base
    return stems.get(base) or stems.get(Path(base).stem)


def _check_bag(bag: list[str], where: str, names: list[str]) -> list[str]:
    nameset = set(names)
    stems = {Path(n).stem: n for n in names}
    out = []
    for token in bag:
        n = _resolve_name(token, nameset, stems)
        if n is None:
            raise DatasetError(f"{where}: image {token!r} is not in the scene ({len(names)} images)")
        if n in out:
            raise DatasetError(f"{where}: image {token!r} is listed twice")
        out.append(n)
    if len(out) < 2:
        raise DatasetError(f"{where}: a bag needs at least 2 images, found {len(out)}")
    return sorted(out, key=natural_sort_key)


def read_bag_lists(path: Path, names: list[str], sizes=None) -> dict[str, list[str]]:
    """Bags of a scene from `path`: a file (one bag per line, names separated by whitespace) or a
    folder of `.txt` files (one bag each, one image per line). `sizes` keeps only bags of these
    sizes. Returns `{bag_id: names}`; ids are `<file stem>` or `<file stem>:<line>`."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"bag list {path} does not exist (dataset.bags.lists)")
    bags: dict[str, list[str]] = {}
    if path.is_dir():
        files = sorted(path.glob("*.txt"), key=lambda p: natural_sort_key(p.name))
        if not files:
            raise DatasetError(f"bag list folder {path} has no .txt bag files")
        for f in files:
            tokens = f.read_text().split()
            bags[f.stem] = _check_bag(tokens, str(f), names)
    else:
        lines = [(k + 1, ln.split()) for k, ln in enumerate(path.read_text().splitlines())]
        lines = [(k, t) for k, t in lines if t and not t[0].startswith("#")]
        if not lines:
            raise DatasetError(f"bag list {path} has no bags (one bag per line)")
        for k, tokens in lines:
            bags[f"{path.stem}:{k}"] = _check_bag(tokens, f"{path}:{k}", names)
    if sizes:
        sizes = {int(s) for s in sizes}
        bags = {k: v for k, v in bags.items() if len(v) in sizes}
        if not bags:
            raise DatasetError(f"bag list {path} has no bag of size {sorted(sizes)} (dataset.bags.sizes)")
    return bags


def sample_bags(names: list[str], sizes, per_size: int, seed: int, scene: str) -> dict[str, list[str]]:
    """IMC-style random bags: `per_size` subsets of each size, seeded by `seed` and the scene name.

    A size equal to the number of images gives the whole scene once; larger sizes are skipped with a
    warning. Returns `{"<k>bag_<i:03d>": names}` (names in natural order)."""
    rng = np.random.default_rng([int(seed), zlib.crc32(scene.encode())])
    bags = {}
    for k in sizes:
        k = int(k)
        if k < 2:
            raise DatasetError(f"dataset.bags.sizes: bag size {k} < 2")
        if k > len(names):
            log.warning("scene %s has %d images: no bags of %d", scene, len(names), k)
            continue
        count = 1 if k == len(names) else int(per_size)
        seen = set()
        for i in range(count):
            for _ in range(100):  # distinct bags when the scene allows it
                pick = tuple(sorted(rng.choice(len(names), k, replace=False)))
                if pick not in seen:
                    break
            seen.add(pick)
            bags[f"{k}bag_{i:03d}"] = [names[j] for j in pick]
    return bags


def _units_from_bags(base: EvalUnit, bags_cfg, scene_root: Path) -> list[EvalUnit]:
    """Split a whole-scene unit into bags as configured (`dataset.bags`)."""
    if bags_cfg is None:
        return [base]
    lists = bags_cfg.get("lists")
    sizes = list(bags_cfg.get("sizes") or [])
    if lists:
        bags = read_bag_lists(scene_root / str(lists), base.names, sizes)
        per = bags_cfg.get("per_size")
        if per:  # keep the first `per_size` bags of each size (IMC ships 100 bags of 5)
            kept, count = {}, {}
            for k, v in bags.items():
                count[len(v)] = count.get(len(v), 0) + 1
                if count[len(v)] <= int(per):
                    kept[k] = v
            bags = kept
    elif sizes:
        bags = sample_bags(base.names, sizes, int(bags_cfg.get("per_size", 1)), int(bags_cfg.get("seed", 0)),
                           base.scene)
    else:
        return [base]
    units = []
    for bag_id, names in bags.items():
        units.append(EvalUnit(base.scene, bag_id.replace(":", "_line"), names,
                              {n: base.image_paths[n] for n in names},
                              {n: base.gt_poses[n] for n in names},
                              None if base.intrinsics is None else {n: base.intrinsics[n] for n in names},
                              base.gt_cloud, base.tri_thresholds, base.tri_relative,
                              None if base.depths is None else {n: base.depths[n] for n in names}))
    return units


# ---- readers -------------------------------------------------------------------------------------
def _required(cfg: DictConfig, key: str) -> str:
    try:
        value = cfg[key]
    except MissingMandatoryValue:
        value = None
    if value is None:
        raise DatasetError(f"dataset.{key} is not set: python eval.py dataset={cfg.get('name', '...')} "
                           f"dataset.{key}=PATH")
    return str(value)


def _scene_dirs(root: Path, wanted, is_scene, what: str) -> list[Path]:
    """The scene folders under `root` (or `root` itself when it is one), filtered by `wanted`."""
    if not root.is_dir():
        raise DatasetError(f"dataset.root={root}: no such folder")
    if is_scene(root):
        dirs = [root]
    else:
        dirs = sorted((p for p in root.iterdir() if p.is_dir() and is_scene(p)),
                      key=lambda p: natural_sort_key(p.name))
    if wanted:
        by_name = {p.name: p for p in dirs}
        missing = [w for w in wanted if str(w) not in by_name]
        if missing:
            raise DatasetError(f"dataset.scenes: {missing[0]!r} is not a {what} under {root} "
                               f"(found: {', '.join(by_name) or 'none'})")
        dirs = [by_name[str(w)] for w in wanted]
    if not dirs:
        raise DatasetError(f"dataset.root={root}: no {what} found")
    return dirs


def read_scene_folders(cfg: DictConfig) -> list[EvalUnit]:
    """Units of a scene-folder benchmark (`dataset.type=scene_folder`)."""
    root = Path(_required(cfg, "root")).expanduser()
    dirs = _scene_dirs(root, cfg.get("scenes"), lambda p: (p / "images").is_dir(), "scene folder")
    tri = cfg.get("triangulation") or {}
    units = []
    for d in dirs:
        try:
            scene = read_scene(d)
        except SceneFormatError as e:
            raise DatasetError(str(e)) from e
        if not scene.has_poses:
            raise DatasetError(f"{d}: no poses/ folder with a 4x4 world-to-camera matrix per image "
                               f"(needed as ground truth)")
        gt_cloud = None
        ply = tri.get("gt_ply")
        if ply and (d / str(ply)).is_file():
            gt_cloud = GTCloud([(d / str(ply), np.eye(4))], tri.get("max_gt_points"))
        base = EvalUnit(d.name, None, scene.names, {v.name: v.image_path for v in scene.views},
                        {v.name: v.cam_from_world for v in scene.views},
                        {v.name: v.K for v in scene.views} if scene.has_intrinsics else None,
                        gt_cloud, list(tri.get("thresholds") or []), bool(tri.get("relative", False)),
                        depth_maps(scene) if scene.has_intrinsics else None)
        units += _units_from_bags(base, cfg.get("bags"), d)
    return units


def read_mlp_alignment(path: Path) -> dict[str, np.ndarray]:
    """MeshLab project (ETH3D's `scan_alignment.mlp`): `{ply file name: (4, 4) file-to-world}`."""
    try:
        tree = ET.parse(path)
    except ET.ParseError as e:
        raise DatasetError(f"{path}: not a MeshLab project ({e})") from e
    out = {}
    for mesh in tree.iter("MLMesh"):
        name = mesh.get("filename") or mesh.get("label")
        mat = mesh.find("MLMatrix44")
        if name is None or mat is None:
            raise DatasetError(f"{path}: an MLMesh without filename or MLMatrix44")
        vals = mat.text.split() if mat.text else []
        if len(vals) != 16:
            raise DatasetError(f"{path}: MLMatrix44 of {name} has {len(vals)} values, expected 16")
        out[Path(name).name] = np.array(vals, dtype=np.float64).reshape(4, 4)
    return out


def read_eth3d_scene(scene_dir: Path, tri: dict | None = None) -> EvalUnit:
    """One ETH3D scene (DSLR, undistorted) as a whole-scene unit (see the module docstring)."""
    from ..data.colmap_model import read_model

    tri = tri or {}
    img_root = scene_dir / "images"
    calib = scene_dir / "dslr_calibration_undistorted"
    if not (img_root / "dslr_images_undistorted").is_dir():
        raise DatasetError(f"{img_root / 'dslr_images_undistorted'}: no such folder (ETH3D layout)")
    for f in ("cameras.txt", "images.txt", "points3D.txt"):
        if not (calib / f).is_file():
            raise DatasetError(f"{calib / f}: missing (ETH3D layout)")
    try:
        model = read_model(calib)
    except Exception as e:  # pycolmap raises plain RuntimeErrors on malformed text
        raise DatasetError(f"{calib}: cannot read the COLMAP text model ({e})") from e
    names, paths, poses, Ks = [], {}, {}, {}
    for im in sorted(model.images.values(), key=lambda im: natural_sort_key(im.name)):
        if im.cam_from_world is None:
            continue
        path = img_root / im.name
        if not path.is_file():
            raise DatasetError(f"{calib / 'images.txt'}: image {im.name} has no file {path}")
        name = Path(im.name).name
        if name in paths:
            raise DatasetError(f"{calib / 'images.txt'}: two images named {name}")
        names.append(name)
        paths[name] = path
        poses[name] = im.cam_from_world
        Ks[name] = np.asarray(model.cameras[im.camera_id].K())
    if len(names) < 2:
        raise DatasetError(f"{calib / 'images.txt'}: {len(names)} posed image(s); need at least 2")
    gt_cloud = None
    scans = scene_dir / "dslr_scan_eval"
    if scans.is_dir():
        plys = sorted(scans.glob("*.ply"), key=lambda p: natural_sort_key(p.name))
        mlp = scans / "scan_alignment.mlp"
        align = read_mlp_alignment(mlp) if mlp.is_file() else {}
        if mlp.is_file():
            missing = [n for n in align if not (scans / n).is_file()]
            if missing:
                raise DatasetError(f"{mlp}: scan {missing[0]} has no file in {scans}")
            plys = [scans / n for n in align]
        if plys:
            gt_cloud = GTCloud([(p, align.get(p.name, np.eye(4))) for p in plys], tri.get("max_gt_points"))
    return EvalUnit(scene_dir.name, None, names, paths, poses, Ks, gt_cloud,
                    list(tri.get("thresholds") or []), bool(tri.get("relative", False)))


def read_eth3d(cfg: DictConfig) -> list[EvalUnit]:
    root = Path(_required(cfg, "root")).expanduser()
    dirs = _scene_dirs(root, cfg.get("scenes"), lambda p: (p / "dslr_calibration_undistorted").is_dir(),
                       "ETH3D scene (with dslr_calibration_undistorted/)")
    tri = OmegaConf.to_container(cfg.triangulation, resolve=True) if cfg.get("triangulation") else {}
    units = []
    for d in dirs:
        units += _units_from_bags(read_eth3d_scene(d, tri), cfg.get("bags"), d)
    return units


def read_imc_calibration(path: Path) -> tuple[np.ndarray, Pose]:
    """`calibration_<stem>.h5` -> (K (3, 3), dfsfm pixel convention; cam_from_world)."""
    import h5py

    from ..data.colmap_model import COLMAP_OFFSET

    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in ("K", "R", "T") if k not in f]
            if missing:
                raise DatasetError(f"{path}: no dataset {missing[0]!r} (expected K, R, T)")
            K = np.asarray(f["K"], np.float64)
            R = np.asarray(f["R"], np.float64)
            T = np.asarray(f["T"], np.float64).reshape(-1)
    except OSError as e:
        raise DatasetError(f"{path}: not a readable HDF5 file ({e})") from e
    if K.shape != (3, 3) or R.shape != (3, 3) or T.shape != (3,):
        raise DatasetError(f"{path}: expected K (3, 3), R (3, 3), T (3,), got {K.shape}, {R.shape}, {T.shape}")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise DatasetError(f"{path}: R is not a rotation matrix")
    K = K.copy()
    K[:2, 2] -= COLMAP_OFFSET
    return K, Pose(R, T)


def read_imc_scene(scene_dir: Path, subset_dir: str = "set_100") -> EvalUnit:
    base = scene_dir / subset_dir
    img_dir, cal_dir = base / "images", base / "calibration"
    for d in (img_dir, cal_dir):
        if not d.is_dir():
            raise DatasetError(f"{d}: no such folder (IMC phototourism layout)")
    paths = list_images(img_dir)
    if len(paths) < 2:
        raise DatasetError(f"{img_dir}: {len(paths)} image(s); need at least 2")
    names, ipaths, poses, Ks = [], {}, {}, {}
    for p in paths:
        cal = cal_dir / f"calibration_{p.stem}.h5"
        if not cal.is_file():
            raise DatasetError(f"{cal}: missing calibration for image {p}")
        K, pose = read_imc_calibration(cal)
        names.append(p.name)
        ipaths[p.name], poses[p.name], Ks[p.name] = p, pose, K
    return EvalUnit(scene_dir.name, None, names, ipaths, poses, Ks)


def read_imc(cfg: DictConfig) -> list[EvalUnit]:
    root = Path(_required(cfg, "root")).expanduser()
    subset = str(cfg.get("subset_dir", "set_100"))
    dirs = _scene_dirs(root, cfg.get("scenes"), lambda p: (p / subset / "images").is_dir(),
                       f"IMC scene (with {subset}/images/)")
    units = []
    for d in dirs:
        units += _units_from_bags(read_imc_scene(d, subset), cfg.get("bags"), d / subset)
    return units


def synthetic_scenes(cfg: DictConfig, progress: bool = True) -> list[EvalUnit]:
    """Generate (once; cached by configuration) the scenes of `dataset.scenes` (name -> options of
    `dfsfm.data.synthetic.SyntheticConfig`) under `dataset.cache_dir` and read them."""
    from ..data.synthetic import SyntheticConfig, SyntheticError, generate

    scenes = cfg.get("scenes")
    if not scenes:
        raise DatasetError("dataset.scenes: a synthetic benchmark needs at least one scene (name: options)")
    cache = Path(_required(cfg, "cache_dir")).expanduser()
    tri = cfg.get("triangulation") or {}
    units = []
    for name, opts in scenes.items():
        opts = OmegaConf.to_container(opts, resolve=True) if opts is not None else {}
        opts.setdefault("megadepth", False)
        opts.setdefault("overwrite", True)  # the cache folder is dfsfm's: a changed scene replaces it
        try:
            sc = SyntheticConfig(out=str(cache / str(name)), **opts)
        except TypeError as e:
            raise DatasetError(f"dataset.scenes.{name}: {e}") from e
        try:
            root = generate(sc, progress=progress)
        except SyntheticError as e:
            raise DatasetError(f"dataset.scenes.{name}: {e}") from e
        scene = read_scene(root)
        ply = root / "gt_points.ply"
        base = EvalUnit(str(name), None, scene.names, {v.name: v.image_path for v in scene.views},
                        {v.name: v.cam_from_world for v in scene.views}, {v.name: v.K for v in scene.views},
                        GTCloud([(ply, np.eye(4))], tri.get("max_gt_points")) if ply.is_file() else None,
                        list(tri.get("thresholds") or []), bool(tri.get("relative", False)), depth_maps(scene))
        units += _units_from_bags(base, cfg.get("bags"), root)
    return units


def load_units(cfg: DictConfig, progress: bool = True) -> list[EvalUnit]:
    """The units of the dataset config `cfg` (the `dataset` node of the eval config)."""
    kind = cfg.get("type")
    if kind == "scene_folder":
        units = read_scene_folders(cfg)
    elif kind == "eth3d":
        units = read_eth3d(cfg)
    elif kind == "imc":
        units = read_imc(cfg)
    elif kind == "synthetic":
        units = synthetic_scenes(cfg, progress)
    else:
        raise DatasetError(f"dataset.type={kind!r} is not one of {', '.join(DATASET_TYPES)}")
    if not units:
        raise DatasetError(f"dataset {cfg.get('name')}: no scenes or bags to evaluate")
    return units


# ---- materialization ----------------------------------------------------------------------------
def materialize(unit: EvalUnit, folder: Path) -> Path:
    """Write `unit` as a scene folder at `folder` (image symlinks, `poses/`, `intrins/`), atomically;
    an existing folder with the same image list is kept. Returns `folder`."""
    folder = Path(folder)
    listing = "\n".join(f"{n} {os.path.realpath(unit.image_paths[n])}" for n in unit.names)
    if (folder / "images.lst").is_file() and (folder / "images.lst").read_text() == listing:
        return folder
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}-", dir=folder.parent))
    try:
        (tmp / "images").mkdir()
        for n in unit.names:
            os.symlink(os.path.realpath(unit.image_paths[n]), tmp / "images" / n)
        write_scene_gt(tmp, unit.names, [unit.intrinsics[n] for n in unit.names] if unit.intrinsics else None,
                       [unit.gt_poses[n] for n in unit.names])
        (tmp / "images.lst").write_text(listing)
        try:
            os.rename(tmp, folder)  # fails when the folder exists (e.g. made meanwhile by a parallel job)
        except OSError:
            lst = folder / "images.lst"
            if lst.is_file() and lst.read_text() == listing:  # the same unit: keep the one in use
                shutil.rmtree(tmp, ignore_errors=True)
                return folder
            shutil.rmtree(folder)
            os.replace(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder
