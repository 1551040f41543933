"""Image files: decoding of every mode, EXIF orientation and focal length, listing, resizing."""

from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from dfsfm.data.images import (ImageReadError, focal_px_from_exif, list_images, load_image,
                               natural_sorted, read_exif_focal, resize_longest, resized_shape,
                               to_original, to_resized)


@pytest.fixture
def rgb():
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (24, 40, 3), dtype=np.uint8)


def test_rgb_png_roundtrip(tmp_path, rgb):
    Image.fromarray(rgb).save(tmp_path / "a.png")
    out = load_image(tmp_path / "a.png")
    assert out.dtype == np.uint8 and out.shape == (24, 40, 3)
    np.testing.assert_array_equal(out, rgb)


def test_grayscale_is_replicated(tmp_path, rgb):
    gray = rgb[..., 0]
    Image.fromarray(gray, mode="L").save(tmp_path / "g.png")
    out = load_image(tmp_path / "g.png")
    assert out.shape == (24, 40, 3)
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], gray)


def test_rgba_is_composited_over_background(tmp_path):
    rgba = np.zeros((4, 6, 4), np.uint8)
    rgba[..., 0] = 200  # red under every alpha
    rgba[:, :2, 3] = 255  # opaque
    rgba[:, 2:4, 3] = 0  # transparent
    rgba[:, 4:, 3] = 128  # half
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "a.png")
    out = load_image(tmp_path / "a.png")
    np.testing.assert_array_equal(out[:, :2], np.broadcast_to([200, 0, 0], (4, 2, 3)))
    np.testing.assert_array_equal(out[:, 2:4], 255)
    a = 128 / 255
    expected = np.rint([200 * a + 255 * (1 - a), 255 * (1 - a), 255 * (1 - a)])
    np.testing.assert_allclose(out[:, 4:], np.broadcast_to(expected, (4, 2, 3)), atol=1)
    black = load_image(tmp_path / "a.png", alpha_background=(0, 0, 0))
    np.testing.assert_array_equal(black[:, 2:4], 0)


def test_la_and_palette_with_transparency(tmp_path):
    la = np.zeros((3, 5, 2), np.uint8)
    la[..., 0], la[..., 1] = 90, 255
    la[0, 0, 1] = 0
    Image.fromarray(la, mode="LA").save(tmp_path / "la.png")
    out = load_image(tmp_path / "la.png")
    assert out.shape == (3, 5, 3)
    np.testing.assert_array_equal(out[0, 0], 255)
    np.testing.assert_array_equal(out[1, 1], 90)

    pal = Image.new("P", (5, 3), 0)
    pal.putpalette([10, 20, 30] + [250, 0, 0] + [0] * (254 * 3))
    pal.putpixel((1, 1), 1)
    pal.info["transparency"] = 0
    pal.save(tmp_path / "p.png", transparency=0)
    out = load_image(tmp_path / "p.png")
    np.testing.assert_array_equal(out[1, 1], [250, 0, 0])
    np.testing.assert_array_equal(out[0, 0], 255)  # transparent index -> background


def test_16bit_gray_and_rgb_are_scaled(tmp_path):
    rng = np.random.default_rng(1)
    gray16 = rng.integers(0, 65536, (10, 12), dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "g16.png"), gray16)
    out = load_image(tmp_path / "g16.png")
    np.testing.assert_array_equal(out[..., 1], np.rint(gray16 / 257.0).astype(np.uint8))

    bgr16 = rng.integers(0, 65536, (10, 12, 3), dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "c16.png"), bgr16)
    out = load_image(tmp_path / "c16.png")
    np.testing.assert_allclose(out.astype(int), bgr16[..., ::-1] / 257.0, atol=1.0)


def test_exif_orientation_is_applied(tmp_path):
    stored = np.zeros((32, 64, 3), np.uint8)  # landscape as stored
    stored[:, :32] = 255  # bright left half
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display"
    Image.fromarray(stored).save(tmp_path / "r.jpg", exif=exif, quality=95)
    out = load_image(tmp_path / "r.jpg")
    assert out.shape == (64, 32, 3)
    # the stored left half ends up on top after a clockwise quarter turn
    assert out[:28].mean() > 240 and out[36:].mean() < 15


@pytest.mark.parametrize("content", [b"", b"not an image at all", b"\x89PNG\r\n\x1a\n garbage"])
def test_non_images_raise_with_the_file_name(tmp_path, content):
    path = tmp_path / "broken_file.png"
    path.write_bytes(content)
    with pytest.raises(ImageReadError, match="broken_file.png") as info:
        load_image(path)
    assert isinstance(info.value, ValueError) and info.value.path == path


def test_truncated_and_missing_files_raise(tmp_path, rgb):
    full = tmp_path / "full.jpg"
    Image.fromarray(np.repeat(np.repeat(rgb, 8, 0), 8, 1)).save(full, quality=90)
    data = full.read_bytes()
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageReadError, match="cut.jpg"):
        load_image(cut)
    with pytest.raises(ImageReadError, match="missing.png"):
        load_image(tmp_path / "missing.png")
    with pytest.raises(ImageReadError, match="missing.png"):
        read_exif_focal(tmp_path / "missing.png")


def test_list_images_natural_order(tmp_path):
    for name in ["img10.JPG", "img2.jpeg", "img1.png", "notes.txt", ".hidden.png", "IMG3.TIF"]:
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "img4.png").write_bytes(b"x")
    assert [p.name for p in list_images(tmp_path)] == ["img1.png", "img2.jpeg", "IMG3.TIF", "img10.JPG"]
    rec = [p.relative_to(tmp_path).as_posix() for p in list_images(tmp_path, recursive=True)]
    assert rec == ["img1.png", "img2.jpeg", "IMG3.TIF", "img10.JPG", "sub/img4.png"]
    assert natural_sorted(["a10b2", "a2b10", "a2b9", "a10b1"]) == ["a2b9", "a2b10", "a10b1", "a10b2"]
    with pytest.raises(NotADirectoryError):
        list_images(tmp_path / "nope")


def _jpeg_with_exif(path: Path, size_wh, ifd0: dict, exif_ifd: dict):
    exif = Image.Exif()
    for tag, value in ifd0.items():
        exif[tag] = value
    sub = exif.get_ifd(0x8769)
    for tag, value in exif_ifd.items():
        sub[tag] = value
    Image.new("RGB", size_wh, (100, 100, 100)).save(path, exif=exif)


def test_exif_focal_35mm(tmp_path):
    path = tmp_path / "cam.jpg"
    _jpeg_with_exif(path, (60, 40), {0x010F: "Acme", 0x0110: "Shooter 1"}, {0x920A: 4.5, 0xA405: 27})
    exif = read_exif_focal(path)
    assert exif == {"focal_mm": 4.5, "focal_35mm": 27.0, "make": "Acme", "model": "Shooter 1"}
    assert focal_px_from_exif(exif, 60, 40) == pytest.approx(27 / 36 * 60)
    assert focal_px_from_exif(exif, 40, 60) == pytest.approx(27 / 36 * 60)  # upright portrait


def test_exif_focal_plane_resolution(tmp_path):
    path = tmp_path / "cam.jpg"
    # 5 mm lens, 400 px/mm on a sensor image 4000 px wide, file downsized to 60 px
    _jpeg_with_exif(path, (60, 40), {}, {0x920A: 5.0, 0xA20E: 400.0, 0xA20F: 400.0, 0xA210: 4,
                                         0xA002: 4000, 0xA003: 3000})
    exif = read_exif_focal(path)
    assert exif["focal_plane_unit_mm"] == 1.0 and exif["exif_width"] == 4000
    assert focal_px_from_exif(exif, 60, 40) == pytest.approx(5.0 * 400.0 * 60 / 4000)
    inch = dict(exif, focal_plane_unit_mm=25.4, exif_width=0, exif_height=0)
    assert focal_px_from_exif(inch, 60, 40) == pytest.approx(5.0 * 400.0 / 25.4)


def test_no_exif_gives_none(tmp_path, rgb):
    Image.fromarray(rgb).save(tmp_path / "plain.jpg")
    assert read_exif_focal(tmp_path / "plain.jpg") is None
    assert focal_px_from_exif(None, 40, 24) is None
    assert focal_px_from_exif({"focal_mm": 4.0}, 40, 24) is None


def test_resized_shape_rules():
    assert resized_shape(480, 640, 320) == (240, 320)
    assert resized_shape(480, 640, 1000) == (480, 640)  # never up
    assert resized_shape(480, 640, None, 32) == (480, 640)
    assert resized_shape(481, 643, 640, 32) == (480, 640)  # multiple, capped at max_edge
    assert resized_shape(384, 512, 448, 32) == (352, 448)  # nearest multiple (336 -> 352)
    h, w = resized_shape(1000, 3000, 640, 8)
    assert w == 640 and h % 8 == 0 and h <= 1000
    assert resized_shape(10, 20, None, 32) == (32, 32)  # at least one multiple


def test_resize_longest_and_point_conversion():
    image = np.zeros((200, 300), np.float32)
    yy, xx = np.mgrid[:200, :300]
    centre = np.array([123.0, 77.0])
    image += np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * 6.0 ** 2))
    small, scale = resize_longest(image, 150, multiple=8)
    assert small.shape == (104, 144) and small.dtype == np.float32  # 100 -> 104, 150 -> 144 (cap)
    np.testing.assert_allclose(scale, [144 / 300, 104 / 200])
    # the blob's centroid moves exactly as `to_resized` says (pixel-area convention)
    ys, xs = np.mgrid[: small.shape[0], : small.shape[1]]
    centroid = np.array([(xs * small).sum(), (ys * small).sum()]) / small.sum()
    np.testing.assert_allclose(centroid, to_resized(centre, scale), atol=0.02)

    pts = np.random.default_rng(0).uniform(-0.5, 299.5, (50, 2)).astype(np.float32)
    np.testing.assert_allclose(to_original(to_resized(pts, scale), scale), pts, atol=1e-4)
    assert to_original(pts, scale).dtype == np.float32
    np.testing.assert_allclose(to_original(np.array([-0.5, -0.5]), scale), [-0.5, -0.5])

    same, unit = resize_longest(image, 400)
    assert same is image and np.all(unit == 1.0)
