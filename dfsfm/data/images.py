"""Image files: reading, listing, EXIF focal length, resizing for networks.

Conventions (project-wide):
- An image in memory is ``np.ndarray (H, W, 3) uint8 RGB``, already turned upright by its EXIF
  ``Orientation`` tag; every shape, size and focal length here refers to that upright image.
- Pixel coordinates ``(x, y)`` put the centre of the top-left pixel at ``(0, 0)`` (OpenCV / kornia);
  a pixel spans ``[-0.5, 0.5]``. COLMAP's ``+0.5`` lives only in the COLMAP adapter.
- A resize by per-axis factors ``scale_xy = (w' / W, h' / H)`` maps a point as
  ``x' = (x + 0.5) * scale - 0.5`` (pixel areas are kept, as ``cv2.INTER_AREA`` and
  ``F.interpolate(align_corners=False)`` do); `to_original` is the inverse.

Loading decodes with Pillow only: no network, no global Pillow settings changed.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

IMAGE_EXTENSIONS = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm",
                              ".pgm", ".pbm", ".pnm", ".gif"})

# EXIF tags (TIFF/EXIF 2.3 numbering).
_TAG_MAKE, _TAG_MODEL, _TAG_EXIF_IFD = 0x010F, 0x0110, 0x8769
_TAG_FOCAL, _TAG_FOCAL_35MM = 0x920A, 0xA405
_TAG_FP_XRES, _TAG_FP_YRES, _TAG_FP_UNIT = 0xA20E, 0xA20F, 0xA210
_TAG_PIXEL_X, _TAG_PIXEL_Y = 0xA002, 0xA003
# FocalPlaneResolutionUnit -> millimetres per unit (1 = "no unit" is treated as inches, as EXIF says).
_UNIT_MM = {1: 25.4, 2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}
FILM_35MM_WIDTH_MM = 36.0


class ImageReadError(ValueError):
    """An image file that cannot be decoded; the message names the file and the reason."""

    def __init__(self, path: str | os.PathLike, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"cannot read image {str(self.path)!r}: {reason}")


# ---- reading ---------------------------------------------------------------------------------
def load_image(path: str | os.PathLike,
               alpha_background: tuple[int, int, int] = (255, 255, 255)) -> np.ndarray:
    """Decode an image file to ``(H, W, 3) uint8 RGB``, upright.

    - EXIF ``Orientation`` is applied (`PIL.ImageOps.exif_transpose`), so a portrait photo stored
      landscape comes back ``(H, W)`` swapped.
    - Grayscale (``1``, ``L``) is replicated to three channels; palette images are expanded.
    - Transparency (``RGBA``, ``LA``, ``PA``, palette with ``transparency``) is composited over
      `alpha_background`, so transparent regions are one flat colour instead of whatever RGB the
      encoder left under them.
    - High bit depth: 16-bit grayscale (``I;16*``) and 32-bit integer (``I``, taken as 16-bit range)
      are scaled by 255 / 65535; float (``F``) is taken as ``[0, 1]``. Pillow itself decodes 16-bit RGB
      PNG/TIFF to 8 bits by keeping the high byte, which is the same scaling.

    Raises:
        ImageReadError: missing, unreadable, truncated, corrupt or non-image file.
    """
    path = Path(path)
    try:
        with Image.open(path) as im:
            im.load()  # decode now: a truncated/corrupt file fails here, not later
            im = ImageOps.exif_transpose(im)
            return _to_rgb8(im, alpha_background)
    except FileNotFoundError:
        raise ImageReadError(path, "no such file") from None
    except IsADirectoryError:
        raise ImageReadError(path, "is a directory") from None
    except UnidentifiedImageError:
        raise ImageReadError(path, "not an image file (unknown format)") from None
    except (OSError, SyntaxError, ValueError, EOFError, Image.DecompressionBombError) as err:
        # Pillow reports truncation as OSError("image file is truncated ...") and bad headers or
        # streams as OSError/SyntaxError/ValueError depending on the decoder.
        raise ImageReadError(path, f"{type(err).__name__}: {err}") from None


def _to_rgb8(im: Image.Image, background: tuple[int, int, int]) -> np.ndarray:
    mode = im.mode
    if mode == "P" or mode == "PA":
        im = im.convert("RGBA" if (mode == "PA" or "transparency" in im.info) else "RGB")
        mode = im.mode
    if mode in ("RGBA", "LA", "La", "RGBa"):
        rgba = np.asarray(im.convert("RGBA"), dtype=np.float32)
        alpha = rgba[..., 3:4] / 255.0
        rgb = rgba[..., :3] * alpha + np.asarray(background, np.float32) * (1.0 - alpha)
        return np.ascontiguousarray(np.clip(np.rint(rgb), 0, 255).astype(np.uint8))
    if mode.startswith("I;16") or mode == "I":
        arr = np.asarray(im).astype(np.float64)
        gray = np.clip(np.rint(arr * (255.0 / 65535.0)), 0, 255).astype(np.uint8)
        return np.repeat(gray[..., None], 3, axis=2)
    if mode == "F":
        arr = np.asarray(im, dtype=np.float64)
        gray = np.clip(np.rint(arr * 255.0), 0, 255).astype(np.uint8)
        return np.repeat(gray[..., None], 3, axis=2)
    if mode in ("1", "L"):
        gray = np.asarray(im.convert("L"), dtype=np.uint8)
        return np.repeat(gray[..., None], 3, axis=2)
    # RGB, CMYK, YCbCr, LAB, HSV, ...: Pillow's own conversion
    return np.ascontiguousarray(np.asarray(im.convert("RGB"), dtype=np.uint8))


# ---- listing -----------------------------------------------------------------------------------
def natural_sort_key(name: str) -> tuple:
    """Sort key ordering embedded numbers by value (``img2`` < ``img10``), case-insensitively.

    Ties between names that differ only in case or zero padding are broken by the name itself, so
    the order is total and deterministic.
    """
    parts = re.split(r"(\d+)", name)
    key = tuple(int(p) if i % 2 else p.casefold() for i, p in enumerate(parts))
    return key, name


def natural_sorted(names: Iterable[str]) -> list[str]:
    """`names` in natural order (see `natural_sort_key`)."""
    return sorted(names, key=natural_sort_key)


def list_images(folder: str | os.PathLike, recursive: bool = False) -> list[Path]:
    """Image files in `folder` (extensions in `IMAGE_EXTENSIONS`, any case), naturally sorted.

    With `recursive`, sub-folders are searched too and the order is the natural order of the paths
    relative to `folder` (``/``-separated). Hidden files (leading ``.``) are skipped.

    Raises:
        NotADirectoryError: `folder` is not a directory.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise NotADirectoryError(f"image folder {str(folder)!r} does not exist or is not a directory")
    candidates = folder.rglob("*") if recursive else folder.iterdir()
    files = [p for p in candidates
             if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_EXTENSIONS]
    return sorted(files, key=lambda p: natural_sort_key(p.relative_to(folder).as_posix()))


# ---- EXIF ----------------------------------------------------------------------------------------
def read_exif_focal(path: str | os.PathLike) -> dict | None:
    """EXIF focal-length information of an image file, or None when it has none.

    Returns a dict with whichever of these keys the file provides (never None values):
    ``focal_mm`` (FocalLength), ``focal_35mm`` (FocalLengthIn35mmFilm), ``make``, ``model``,
    ``focal_plane_x_res`` / ``focal_plane_y_res`` (FocalPlane[XY]Resolution, pixels per unit),
    ``focal_plane_unit_mm`` (millimetres per FocalPlaneResolutionUnit), ``exif_width`` /
    ``exif_height`` (PixelX/YDimension, the size the focal-plane resolution refers to).
    None is returned when the file has no EXIF focal length of either kind.

    Raises:
        ImageReadError: the file cannot be opened as an image.
    """
    path = Path(path)
    try:
        with Image.open(path) as im:
            exif = im.getexif()
            sub = exif.get_ifd(_TAG_EXIF_IFD)
    except FileNotFoundError:
        raise ImageReadError(path, "no such file") from None
    except UnidentifiedImageError:
        raise ImageReadError(path, "not an image file (unknown format)") from None
    except (OSError, SyntaxError, ValueError) as err:
        raise ImageReadError(path, f"{type(err).__name__}: {err}") from None

    def get(tag):  # tags can sit in IFD0 (TIFF files) or in the Exif sub-IFD (JPEG)
        return sub.get(tag, exif.get(tag))

    out: dict = {}
    for key, tag in (("focal_mm", _TAG_FOCAL), ("focal_35mm", _TAG_FOCAL_35MM),
                     ("focal_plane_x_res", _TAG_FP_XRES), ("focal_plane_y_res", _TAG_FP_YRES)):
        value = _positive_float(get(tag))
        if value is not None:
            out[key] = value
    unit = get(_TAG_FP_UNIT)
    if unit is not None and int(unit) in _UNIT_MM:
        out["focal_plane_unit_mm"] = _UNIT_MM[int(unit)]
    for key, tag in (("exif_width", _TAG_PIXEL_X), ("exif_height", _TAG_PIXEL_Y)):
        value = _positive_float(get(tag))
        if value is not None:
            out[key] = int(value)
    for key, tag in (("make", _TAG_MAKE), ("model", _TAG_MODEL)):
        value = get(tag)
        if isinstance(value, bytes):
            value = value.decode("utf-8", "replace")
        if isinstance(value, str) and value.strip("\x00 "):
            out[key] = value.strip("\x00 ")
    if "focal_mm" not in out and "focal_35mm" not in out:
        return None
    return out


def focal_px_from_exif(exif: dict | None, width: int, height: int) -> float | None:
    """Focal length in pixels of a `width` x `height` (upright, as loaded) image from its EXIF.

    In order of preference:
    1. ``focal_35mm``: ``f_px = f_35 / 36 * max(W, H)`` (36 mm is the long side of a 35 mm frame).
    2. ``focal_mm`` with the focal-plane resolution: ``f_px = f_mm * res / unit_mm``, rescaled by
       ``max(W, H) / max(exif_width, exif_height)`` when EXIF says which size the resolution is for.
       The long-side resolution is used, since the EXIF X/Y axes follow the stored, not the upright,
       image.
    Returns None when neither is available (no sensor-width database is consulted).
    """
    if not exif:
        return None
    long_side = float(max(width, height))
    f35 = exif.get("focal_35mm")
    if f35:
        return float(f35) / FILM_35MM_WIDTH_MM * long_side
    f_mm, unit = exif.get("focal_mm"), exif.get("focal_plane_unit_mm")
    res = [exif[k] for k in ("focal_plane_x_res", "focal_plane_y_res") if exif.get(k)]
    if f_mm and unit and res:
        f_px = float(f_mm) * max(res) / float(unit)
        exif_long = max(exif.get("exif_width", 0), exif.get("exif_height", 0))
        if exif_long > 0:
            f_px *= long_side / exif_long
        return f_px
    return None


def _positive_float(value) -> float | None:
    if value is None:
        return None
    try:
        value = float(value)  # IFDRational, int, tuple-free
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return value if np.isfinite(value) and value > 0 else None


# ---- resizing --------------------------------------------------------------------------------
def resized_shape(height: int, width: int, max_edge: int | None,
                  multiple: int | None = None) -> tuple[int, int]:
    """``(h, w)`` that `resize_longest` produces for a ``height`` x ``width`` image.

    The scale is ``s = min(1, max_edge / max(H, W))`` (never up) and each side becomes
    ``round(side * s)``. With `multiple`, each side is instead rounded to the nearest multiple of
    it, but never above the original side nor above `max_edge` (both rounded down to a multiple),
    and never below one multiple (the only case that can upsize a side). ``max_edge=None`` keeps
    the size, up to the `multiple` rounding.
    """
    scale = 1.0 if max_edge is None else min(1.0, max_edge / max(height, width))
    if not multiple:
        return max(1, _round_half_up(height * scale)), max(1, _round_half_up(width * scale))
    m = int(multiple)
    cap = None if max_edge is None else max(m, int(max_edge) // m * m)

    def side(n: int) -> int:
        s = min(_round_half_up(n * scale / m) * m, n // m * m)
        return max(m, s if cap is None else min(s, cap))

    return side(height), side(width)


def _round_half_up(x: float) -> int:
    return int(math.floor(x + 0.5))


def resize_longest(image: np.ndarray, max_edge: int | None,
                   multiple: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Downsize `image` so its longest edge is at most `max_edge`, sides optionally multiples of `multiple`.

    Args:
        image: ``(H, W)`` or ``(H, W, C)`` array, any dtype cv2 resizes (uint8 RGB normally).
        max_edge: longest edge after resizing; None keeps the size. Images are never upsized
            (except a side shorter than `multiple`, see `resized_shape`).
        multiple: if set, each output side is a multiple of it (e.g. 8 or 32 for networks); the
            aspect ratio then changes slightly, hence a per-axis scale.

    Returns:
        ``resized``: ``(h, w[, C])`` same dtype (the input itself when the size is unchanged);
        ``scale_xy``: ``(2,) float64 = (w / W, h / H)``. Points map back with `to_original`.
    """
    height, width = image.shape[:2]
    h, w = resized_shape(height, width, max_edge, multiple)
    scale_xy = np.array([w / width, h / height], dtype=np.float64)
    if (h, w) == (height, width):
        return image, scale_xy
    interp = cv2.INTER_AREA if (h <= height and w <= width) else cv2.INTER_LINEAR
    return cv2.resize(image, (w, h), interpolation=interp), scale_xy


def to_original(points: np.ndarray, scale_xy: Sequence[float] | np.ndarray) -> np.ndarray:
    """Pixel coordinates in a resized image -> the original: ``x = (x' + 0.5) / scale - 0.5``.

    Args:
        points: ``(..., 2)`` ``(x, y)`` pixels of the resized image.
        scale_xy: ``(2,)`` per-axis scale returned by `resize_longest`.
    Returns: ``(..., 2)`` float, same float dtype as `points` (float64 for integer input).
    """
    points = np.asarray(points)
    dtype = points.dtype if np.issubdtype(points.dtype, np.floating) else np.float64
    scale = np.asarray(scale_xy, dtype=np.float64)
    return ((points + 0.5) / scale - 0.5).astype(dtype)


def to_resized(points: np.ndarray, scale_xy: Sequence[float] | np.ndarray) -> np.ndarray:
    """Inverse of `to_original`: ``x' = (x + 0.5) * scale - 0.5``; ``(..., 2)`` in, ``(..., 2)`` out."""
    points = np.asarray(points)
    dtype = points.dtype if np.issubdtype(points.dtype, np.floating) else np.float64
    scale = np.asarray(scale_xy, dtype=np.float64)
    return ((points + 0.5) * scale - 0.5).astype(dtype)
