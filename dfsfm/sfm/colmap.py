"""The one module that talks to pycolmap's C++ types.

Everything outside passes numpy arrays and the small dataclasses below. Pixel origin: dfsfm puts
the centre of the top-left pixel at (0, 0); COLMAP at (0.5, 0.5). `to_colmap_xy` /
`from_colmap_xy` and the camera converters here are the only places that add or remove the 0.5.

Poses are `cam_from_world` (`dfsfm.geometry.Pose`), as in COLMAP.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from ..geometry import Camera, Pose

COLMAP_OFFSET = 0.5  # COLMAP pixel centre of the top-left pixel


def to_colmap_xy(xy: np.ndarray) -> np.ndarray:
    """dfsfm pixels `(..., 2)` -> COLMAP pixels."""
    return np.asarray(xy, dtype=np.float64) + COLMAP_OFFSET


def from_colmap_xy(xy: np.ndarray) -> np.ndarray:
    """COLMAP pixels `(..., 2)` -> dfsfm pixels."""
    return np.asarray(xy, dtype=np.float64) - COLMAP_OFFSET


# ---- cameras and poses --------------------------------------------------------------------------
def camera_to_colmap(camera: Camera, camera_id: int) -> pycolmap.Camera:
    p = np.asarray(camera.params, dtype=np.float64).copy()
    if camera.model == "PINHOLE":
        p[2:4] += COLMAP_OFFSET
    elif camera.model == "SIMPLE_RADIAL":
        p[1:3] += COLMAP_OFFSET
    cam = pycolmap.Camera.create_from_model_name(camera_id, camera.model, float(p[0]), camera.width,
                                                 camera.height)
    cam.params = p
    return cam


def camera_from_colmap(cam: pycolmap.Camera) -> Camera:
    model = cam.model.name
    p = np.asarray(cam.params, dtype=np.float64).copy()
    if model == "SIMPLE_PINHOLE":  # (f, cx, cy)
        model, p = "PINHOLE", np.array([p[0], p[0], p[1], p[2]])
    elif model == "RADIAL":  # (f, cx, cy, k1, k2): keep k1 only when k2 is zero
        if abs(p[4]) > 1e-12:
            raise ValueError("RADIAL cameras with k2 != 0 are not supported")
        model, p = "SIMPLE_RADIAL", p[:4]
    if model == "PINHOLE":
        p[2:4] -= COLMAP_OFFSET
    elif model == "SIMPLE_RADIAL":
        p[1:3] -= COLMAP_OFFSET
    else:
        raise ValueError(f"unsupported COLMAP camera model {model}")
    return Camera(model, int(cam.width), int(cam.height), p)


def pose_to_colmap(pose: Pose) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(np.asarray(pose.matrix34(), dtype=np.float64))


def pose_from_colmap(rigid: pycolmap.Rigid3d) -> Pose:
    return Pose.from_matrix(np.asarray(rigid.matrix(), dtype=np.float64))


# ---- numpy-side model ---------------------------------------------------------------------------
@dataclass
class ImageRecord:
    name: str
    camera_id: int
    cam_from_world: Pose | None  # None: not registered
    keypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (K, 2) dfsfm pixels
    point3D_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (K,), -1: none


@dataclass
class Point3D:
    xyz: np.ndarray  # (3,) world
    track: np.ndarray  # (L, 2) int64 rows (image_id, keypoint index)
    rgb: np.ndarray = field(default_factory=lambda: np.zeros(3, np.uint8))
    error: float = 0.0  # mean reprojection error, pixels (from COLMAP)


@dataclass
class Model:
    """A sparse SfM model in numpy form: ids are COLMAP ids."""

    cameras: dict[int, Camera] = field(default_factory=dict)
    images: dict[int, ImageRecord] = field(default_factory=dict)
    points3D: dict[int, Point3D] = field(default_factory=dict)

    def image_id(self, name: str) -> int:
        for i, im in self.images.items():
            if im.name == name:
                return i
        raise KeyError(name)

    def registered(self) -> list[int]:
        return sorted(i for i, im in self.images.items() if im.cam_from_world is not None)


def model_to_reconstruction(model: Model) -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction()
    for cid, cam in model.cameras.items():
        rec.add_camera_with_trivial_rig(camera_to_colmap(cam, cid))
    for iid, im in model.images.items():
        image = pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=iid)
        if len(im.keypoints):
            image.points2D = pycolmap.Point2DList(
                [pycolmap.Point2D(xy) for xy in to_colmap_xy(im.keypoints)])
        if im.cam_from_world is None:
            rec.add_image_with_trivial_frame(image)
        else:
            rec.add_image_with_trivial_frame(image, pose_to_colmap(im.cam_from_world))
    for pid, pt in model.points3D.items():
        track = pycolmap.Track()
        for image_id, idx in np.asarray(pt.track, dtype=np.int64):
            track.add_element(int(image_id), int(idx))
        point = pycolmap.Point3D()
        point.xyz = np.asarray(pt.xyz, np.float64)
        point.color = np.asarray(pt.rgb, np.uint8)
        point.track = track
        rec.add_point3D_with_id(int(pid), point)
    if model.points3D:
        rec.update_point_3d_errors()
    return rec


def reconstruction_to_model(rec: pycolmap.Reconstruction) -> Model:
    model = Model()
    for cid, cam in rec.cameras.items():
        model.cameras[int(cid)] = camera_from_colmap(cam)
    for iid, image in rec.images.items():
        pose = pose_from_colmap(image.cam_from_world()) if image.has_pose else None
        pts = image.points2D
        kp = np.array([p.xy for p in pts], dtype=np.float64).reshape(-1, 2)
        ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in pts], dtype=np.int64)
        model.images[int(iid)] = ImageRecord(image.name, int(image.camera_id), pose,
                                             from_colmap_xy(kp), ids)
    for pid, p in rec.points3D.items():
        track = np.array([(e.image_id, e.point2D_idx) for e in p.track.elements], dtype=np.int64)
        model.points3D[int(pid)] = Point3D(np.asarray(p.xyz, np.float64), track.reshape(-1, 2),
                                           np.asarray(p.color, np.uint8), float(p.error))
    return model


def write_model(model: Model | pycolmap.Reconstruction, path: str | Path, text: bool = False) -> Path:
    """Write a COLMAP model (binary by default) into folder `path` (created)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    rec = model if isinstance(model, pycolmap.Reconstruction) else model_to_reconstruction(model)
    if text:
        rec.write_text(str(path))
    else:
        rec.write_binary(str(path))
    return path


def read_reconstruction(path: str | Path) -> pycolmap.Reconstruction:
    path = Path(path)
    if not path.is_dir() or not any((path / f).exists() for f in ("cameras.bin", "cameras.txt")):
        raise FileNotFoundError(f"no COLMAP model (cameras.bin / cameras.txt) in {path}")
    return pycolmap.Reconstruction(str(path))


def read_model(path: str | Path) -> Model:
    return reconstruction_to_model(read_reconstruction(path))


# ---- database, verification, mapping -------------------------------------------------------------
def reconstruction_stats(rec: pycolmap.Reconstruction) -> dict:
    """Counts of a reconstruction, as reported in summary.json."""
    return {"registered_images": int(rec.num_reg_images()), "points": int(rec.num_points3D()),
            "observations": int(rec.compute_num_observations()),
            "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
            "mean_reprojection_error": float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else 0.0}


def write_database(db_path: str | Path, cameras: dict[int, tuple[Camera, bool]],
                   images: list[tuple[int, str, int]], keypoints: dict[int, np.ndarray],
                   matches: dict[tuple[int, int], np.ndarray]) -> None:
    """Create a COLMAP database from scratch.

    cameras: camera_id -> (Camera, has_prior_focal_length); images: (image_id, name, camera_id);
    keypoints: image_id -> (K, 2) dfsfm pixels; matches: (image_id0, image_id1) -> (M, 2) keypoint
    indices. An existing file at `db_path` is replaced.
    """
    db_path = Path(db_path)
    if db_path.exists():
        db_path.unlink()
    with pycolmap.Database.open(str(db_path)) as db:
        with pycolmap.DatabaseTransaction(db):
            for cid, (cam, prior) in cameras.items():
                c = camera_to_colmap(cam, cid)
                c.has_prior_focal_length = bool(prior)
                db.write_camera(c, use_camera_id=True)
            for iid, name, cid in images:  # COLMAP adds trivial rigs and frames when it reads them
                db.write_image(pycolmap.Image(name=name, camera_id=cid, image_id=iid), use_image_id=True)
            for iid, kp in keypoints.items():
                db.write_keypoints(iid, to_colmap_xy(kp).astype(np.float32).reshape(-1, 2))
            for (i, j), m in matches.items():
                if len(m):
                    db.write_matches(i, j, np.ascontiguousarray(m, dtype=np.uint32).reshape(-1, 2))


def verify_matches(db_path: str | Path, pairs: list[tuple[str, str]], ransac_max_error: float,
                   min_num_inliers: int = 15, min_inlier_ratio: float = 0.0,
                   work_dir: str | Path | None = None, seed: int = 0) -> None:
    """Geometric verification (RANSAC on F / E / H) of the raw matches of `pairs` in the database."""
    work_dir = Path(work_dir or Path(db_path).parent)
    pairs_txt = work_dir / "pairs.txt"
    pairs_txt.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.max_error = float(ransac_max_error)
    opts.min_num_inliers = int(min_num_inliers)
    opts.min_inlier_ratio = float(min_inlier_ratio)
    opts.ransac.random_seed = int(seed)
    pycolmap.verify_matches(str(db_path), str(pairs_txt), options=opts)


def verified_pair_counts(db_path: str | Path) -> list[tuple[str, str, int]]:
    """(name0, name1, inliers) of every verified pair, most inliers first."""
    with pycolmap.Database.open(str(db_path)) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        ids, geoms = db.read_two_view_geometries()
        out = []
        for pair_id, g in zip(ids, geoms):
            i, j = pycolmap.pair_id_to_image_pair(pair_id)
            out.append((names[i], names[j], int(len(g.inlier_matches))))
    return sorted(out, key=lambda r: -r[2])


def incremental_options(max_error: float, min_num_matches: int, refine_intrinsics: bool,
                        num_threads: int, seed: int, min_model_size: int = 3,
                        init_min_tri_angle: float | None = None) -> pycolmap.IncrementalPipelineOptions:
    """COLMAP's incremental mapper with the reprojection thresholds tied to `max_error` pixels."""
    o = pycolmap.IncrementalPipelineOptions()
    o.min_num_matches = int(min_num_matches)
    o.min_model_size = int(min_model_size)
    o.num_threads = int(num_threads)
    o.random_seed = int(seed)
    o.extract_colors = True
    o.mapper.init_max_error = float(max_error)
    o.mapper.abs_pose_max_error = float(max_error) * 3.0  # COLMAP's ratio (12 px for 4 px)
    o.mapper.filter_max_reproj_error = float(max_error)
    o.triangulation.complete_max_reproj_error = float(max_error)
    o.triangulation.merge_max_reproj_error = float(max_error)
    if init_min_tri_angle is not None:
        o.mapper.init_min_tri_angle = float(init_min_tri_angle)
    o.ba_refine_focal_length = refine_intrinsics
    o.ba_refine_extra_params = refine_intrinsics
    o.ba_refine_principal_point = False
    o.mapper.abs_pose_refine_focal_length = refine_intrinsics
    o.mapper.abs_pose_refine_extra_params = refine_intrinsics
    return o


def map_incremental(db_path: str | Path, image_dir: str | Path, out_dir: str | Path,
                    options: pycolmap.IncrementalPipelineOptions, num_images: int,
                    progress: bool = True) -> dict[int, pycolmap.Reconstruction]:
    """pycolmap.incremental_mapping with a progress bar over registered images."""
    from tqdm import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tqdm(total=num_images, desc="mapping", unit="img", disable=not progress) as bar:
        def initial():
            bar.update(2)

        def next_image():
            bar.update(1)

        return pycolmap.incremental_mapping(str(db_path), str(image_dir), str(out_dir), options=options,
                                            initial_image_pair_callback=initial,
                                            next_image_callback=next_image)


def map_global(db_path: str | Path, image_dir: str | Path, out_dir: str | Path, num_threads: int,
               seed: int, min_num_matches: int) -> dict[int, pycolmap.Reconstruction]:
    """pycolmap.global_mapping (GLOMAP): rotation averaging + global positioning."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    o = pycolmap.GlobalPipelineOptions()
    o.num_threads = int(num_threads)
    o.random_seed = int(seed)
    o.min_num_matches = int(min_num_matches)
    return pycolmap.global_mapping(str(db_path), str(image_dir), str(out_dir), options=o)


def sift_database(db_path: str | Path, image_dir: str | Path, names: list[str], single_camera: bool,
                  max_num_features: int, max_image_size: int, ransac_max_error: float,
                  num_threads: int, sequential_overlap: int | None = None) -> None:
    """COLMAP's own SIFT extraction + matching + verification (the detector-based baseline)."""
    db_path = Path(db_path)
    if db_path.exists():
        db_path.unlink()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = int(num_threads)
    ext.max_image_size = int(max_image_size)
    ext.sift.max_num_features = int(max_num_features)
    mode = pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.PER_IMAGE
    pycolmap.extract_features(str(db_path), str(image_dir), image_names=names, camera_mode=mode,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
    verif = pycolmap.TwoViewGeometryOptions()
    verif.ransac.max_error = float(ransac_max_error)
    verif.ransac.random_seed = 0
    match = pycolmap.FeatureMatchingOptions()
    match.num_threads = int(num_threads)
    if sequential_overlap:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = int(sequential_overlap)
        pycolmap.match_sequential(str(db_path), matching_options=match, pairing_options=pairing,
                                  verification_options=verif, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_exhaustive(str(db_path), matching_options=match, verification_options=verif,
                                  device=pycolmap.Device.cpu)


def set_log_level(verbose: bool) -> None:
    pycolmap.logging.minloglevel = 0 if verbose else 2
