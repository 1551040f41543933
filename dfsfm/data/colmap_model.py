"""COLMAP sparse models as plain numpy values, and their file format (numpy only, no pycolmap).

`Model` holds cameras (`dfsfm.geometry.Camera`), images (`ImageRecord`: name, camera, pose,
keypoints and the 3D point each keypoint observes) and points (`Point3D`: position, colour, error,
track), keyed by COLMAP's ids. `read_model` / `write_model` read and write COLMAP's
``cameras``/``images``/``points3D`` files, binary (``.bin``) or text (``.txt``); pycolmap reads
what is written here (it adds trivial rigs and frames itself) and what pycolmap writes is read here
(its extra ``rigs``/``frames`` files are not needed). Only registered images are stored in the
format; `write_model` leaves unregistered ones out, as COLMAP does.

Pixel convention: dfsfm puts the centre of the top-left pixel at (0, 0), COLMAP at (0.5, 0.5).
This module is the one place that adds or removes the 0.5 (`to_colmap_xy`, `from_colmap_xy`,
`camera_to_colmap_params`, `camera_from_colmap_params`); `dfsfm.sfm.colmap` uses it for pycolmap.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry import Camera, Pose

COLMAP_OFFSET = 0.5  # COLMAP pixel centre of the top-left pixel
# COLMAP's camera model ids and parameter counts (src/colmap/sensor/models.h)
CAMERA_MODELS = {0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
                 4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
                 8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12)}
_MODEL_ID = {name: (i, n) for i, (name, n) in CAMERA_MODELS.items()}
INVALID_POINT3D = -1  # a keypoint that observes no point (COLMAP's uint64 max, read as int64)


class ColmapModelError(ValueError):
    """A model folder that is missing or cannot be read; the message names the file."""


def to_colmap_xy(xy: np.ndarray) -> np.ndarray:
    """dfsfm pixels `(..., 2)` -> COLMAP pixels."""
    return np.asarray(xy, dtype=np.float64) + COLMAP_OFFSET


def from_colmap_xy(xy: np.ndarray) -> np.ndarray:
    """COLMAP pixels `(..., 2)` -> dfsfm pixels."""
    return np.asarray(xy, dtype=np.float64) - COLMAP_OFFSET


def camera_to_colmap_params(camera: Camera) -> tuple[str, np.ndarray]:
    """COLMAP's model name and parameters (principal point in COLMAP pixels) of a camera."""
    p = np.asarray(camera.params, dtype=np.float64).copy()
    if camera.model == "PINHOLE":
        p[2:4] += COLMAP_OFFSET
    elif camera.model == "SIMPLE_RADIAL":
        p[1:3] += COLMAP_OFFSET
    return camera.model, p


def camera_from_colmap_params(model: str, width: int, height: int, params) -> Camera:
    """A dfsfm camera from COLMAP's; SIMPLE_PINHOLE becomes PINHOLE, RADIAL with k2 = 0 becomes
    SIMPLE_RADIAL, other models are refused (`ValueError`)."""
    p = np.asarray(params, dtype=np.float64).copy()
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
    return Camera(model, int(width), int(height), p)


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


# ---- poses: COLMAP stores cam_from_world as a quaternion (w, x, y, z) and a translation -----------
def _pose_from_qt(q, t) -> Pose:
    w, x, y, z = q
    return Pose.from_Rt(Rotation.from_quat([x, y, z, w]).as_matrix(), np.asarray(t, np.float64))


def _qt_from_pose(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    x, y, z, w = Rotation.from_matrix(np.asarray(pose.R, np.float64)).as_quat()
    return np.array([w, x, y, z]), np.asarray(pose.t, np.float64)


# ---- reading -----------------------------------------------------------------------------------------
def read_model(path: str | Path) -> Model:
    """The model in folder `path`: ``*.bin`` when ``cameras.bin`` is there, else ``*.txt``."""
    path = Path(path)
    if (path / "cameras.bin").is_file():
        reader, ext = _BinaryReader, "bin"
    elif (path / "cameras.txt").is_file():
        reader, ext = _TextReader, "txt"
    else:
        raise FileNotFoundError(f"no COLMAP model (cameras.bin / cameras.txt) in {path}")
    model = Model()
    for part in ("cameras", "images", "points3D"):
        file = path / f"{part}.{ext}"
        try:
            getattr(reader(file), part)(model)
        except FileNotFoundError:
            raise
        except (struct.error, ValueError, IndexError, UnicodeDecodeError) as e:
            raise ColmapModelError(f"{file}: not a COLMAP {part} file ({e})") from e
    return model


class _BinaryReader:
    def __init__(self, file: Path):
        self.data = file.read_bytes()
        self.pos = 0

    def take(self, fmt: str):
        values = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += struct.calcsize("<" + fmt)
        return values

    def array(self, dtype, count: int) -> np.ndarray:
        dtype = np.dtype(dtype).newbyteorder("<")
        out = np.frombuffer(self.data, dtype, count, self.pos)
        self.pos += out.nbytes
        return out

    def cameras(self, model: Model) -> None:
        (n,) = self.take("Q")
        for _ in range(n):
            cid, mid, w, h = self.take("iiQQ")
            if mid not in CAMERA_MODELS:
                raise ValueError(f"unknown camera model id {mid}")
            name, count = CAMERA_MODELS[mid]
            model.cameras[cid] = camera_from_colmap_params(name, w, h, self.array(np.float64, count))

    def images(self, model: Model) -> None:
        (n,) = self.take("Q")
        for _ in range(n):
            iid, qw, qx, qy, qz, tx, ty, tz, cid = self.take("I7dI")
            end = self.data.index(b"\0", self.pos)
            name = self.data[self.pos:end].decode("utf-8")
            self.pos = end + 1
            (k,) = self.take("Q")
            rows = self.array([("xy", "<f8", 2), ("id", "<i8")], k)
            model.images[iid] = ImageRecord(name, cid, _pose_from_qt((qw, qx, qy, qz), (tx, ty, tz)),
                                            from_colmap_xy(rows["xy"].reshape(-1, 2)),
                                            rows["id"].astype(np.int64))

    def points3D(self, model: Model) -> None:
        (n,) = self.take("Q")
        for _ in range(n):
            pid, x, y, z, r, g, b, err, length = self.take("Q3d3BdQ")
            track = self.array(np.uint32, 2 * length).reshape(-1, 2).astype(np.int64)
            model.points3D[pid] = Point3D(np.array([x, y, z]), track, np.array([r, g, b], np.uint8), err)


class _TextReader:
    def __init__(self, file: Path):
        self.raw = [ln for ln in file.read_text(encoding="utf-8").splitlines() if not ln.startswith("#")]
        self.lines = [ln for ln in self.raw if ln.strip()]

    def cameras(self, model: Model) -> None:
        for ln in self.lines:
            cid, name, w, h, *params = ln.split()
            if name not in _MODEL_ID:
                raise ValueError(f"unknown camera model {name}")
            model.cameras[int(cid)] = camera_from_colmap_params(name, int(w), int(h), [float(v) for v in params])

    def images(self, model: Model) -> None:
        lines = list(self.raw)
        while lines and not lines[-1].strip():  # an image without keypoints has an empty second line
            lines.pop()
        lines += [""] * (len(lines) % 2)
        for head, points in zip(lines[0::2], lines[1::2]):
            fields = head.split(" ", 9)  # the name may hold spaces
            iid, cid = int(fields[0]), int(fields[8])
            q, t = [float(v) for v in fields[1:5]], [float(v) for v in fields[5:8]]
            rows = np.array(points.split(), np.float64).reshape(-1, 3)
            model.images[iid] = ImageRecord(fields[9], cid, _pose_from_qt(q, t), from_colmap_xy(rows[:, :2]),
                                            rows[:, 2].astype(np.int64))

    def points3D(self, model: Model) -> None:
        for ln in self.lines:
            v = ln.split()
            track = np.array(v[8:], np.int64).reshape(-1, 2)
            model.points3D[int(v[0])] = Point3D(np.array(v[1:4], np.float64), track,
                                                np.array(v[4:7], np.uint8), float(v[7]))


# ---- writing -----------------------------------------------------------------------------------------
def write_model(model: Model, path: str | Path, text: bool = False) -> Path:
    """Write `model` into folder `path` (created): binary files, or text with `text=True`.
    Unregistered images are left out (the format has no place for them)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    registered = {i: model.images[i] for i in model.registered()}
    cams = {cid: camera_to_colmap_params(cam) for cid, cam in model.cameras.items()}
    if text:
        _write_text(path, model, registered, cams)
    else:
        _write_binary(path, model, registered, cams)
    return path


def _point_ids(im: ImageRecord) -> np.ndarray:
    ids = np.asarray(im.point3D_ids, np.int64).reshape(-1)
    return ids if len(ids) == len(im.keypoints) else np.full(len(im.keypoints), INVALID_POINT3D, np.int64)


def _write_binary(path: Path, model: Model, registered: dict, cams: dict) -> None:
    out = [struct.pack("<Q", len(cams))]
    for cid, (name, p) in cams.items():
        cam = model.cameras[cid]
        out += [struct.pack("<iiQQ", cid, _MODEL_ID[name][0], cam.width, cam.height), p.astype("<f8").tobytes()]
    (path / "cameras.bin").write_bytes(b"".join(out))
    out = [struct.pack("<Q", len(registered))]
    for iid, im in registered.items():
        q, t = _qt_from_pose(im.cam_from_world)
        rows = np.zeros(len(im.keypoints), [("xy", "<f8", 2), ("id", "<i8")])
        rows["xy"], rows["id"] = to_colmap_xy(im.keypoints).reshape(-1, 2), _point_ids(im)
        out += [struct.pack("<I7dI", iid, *q, *t, im.camera_id), im.name.encode("utf-8") + b"\0",
                struct.pack("<Q", len(rows)), rows.tobytes()]
    (path / "images.bin").write_bytes(b"".join(out))
    out = [struct.pack("<Q", len(model.points3D))]
    for pid, pt in model.points3D.items():
        track = np.asarray(pt.track, np.int64).reshape(-1, 2)
        out += [struct.pack("<Q3d3BdQ", pid, *np.asarray(pt.xyz, np.float64), *np.asarray(pt.rgb, np.uint8),
                            float(pt.error), len(track)), track.astype("<u4").tobytes()]
    (path / "points3D.bin").write_bytes(b"".join(out))


def _write_text(path: Path, model: Model, registered: dict, cams: dict) -> None:
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    for cid, (name, p) in cams.items():
        cam = model.cameras[cid]
        lines.append(" ".join([str(cid), name, str(cam.width), str(cam.height), *(repr(float(v)) for v in p)]))
    (path / "cameras.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)"]
    for iid, im in registered.items():
        q, t = _qt_from_pose(im.cam_from_world)
        lines.append(" ".join([str(iid), *(repr(float(v)) for v in (*q, *t)), str(im.camera_id), im.name]))
        xy = to_colmap_xy(im.keypoints).reshape(-1, 2)
        lines.append(" ".join(f"{x!r} {y!r} {int(i)}" for (x, y), i in zip(xy.tolist(), _point_ids(im))))
    (path / "images.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    for pid, pt in model.points3D.items():
        track = np.asarray(pt.track, np.int64).reshape(-1, 2)
        lines.append(" ".join([str(pid), *(repr(float(v)) for v in pt.xyz), *(str(int(c)) for c in pt.rgb),
                               repr(float(pt.error)), *(str(int(v)) for v in track.ravel())]))
    (path / "points3D.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
