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
