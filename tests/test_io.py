"""File formats: PFM (both byte orders, PF/Pf, row order), KITTI PNG, images, error messages."""

import struct

import cv2
import numpy as np
import pytest

from icg_lightning.data.io import (
    StereoFileError,
    read_image,
    read_kitti_disparity,
    read_mask_png,
    read_pfm,
    write_image,
    write_kitti_disparity,
    write_pfm,
)


@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("channels", [1, 3])
def test_pfm_round_trip(tmp_path, little_endian, channels):
    rng = np.random.default_rng(0)
    shape = (5, 7) if channels == 1 else (5, 7, 3)
    arr = rng.normal(size=shape).astype(np.float32) * 100
    arr.flat[3] = np.inf  # Middlebury's "unknown" must survive
    path = tmp_path / "x.pfm"
    write_pfm(path, arr, little_endian=little_endian)
    header = path.read_bytes().split(b"\n")[:3]
    assert header[0] == (b"Pf" if channels == 1 else b"PF")
    assert header[1] == b"7 5"
    assert float(header[2]) == (-1.0 if little_endian else 1.0)
    out = read_pfm(path)
    assert out.dtype == np.float32 and out.shape == shape
    np.testing.assert_array_equal(out, arr)


def test_pfm_asymmetric_array_is_not_flipped(tmp_path):
    arr = np.arange(12, dtype=np.float32).reshape(3, 4)  # top-left 0, bottom-right 11
    write_pfm(tmp_path / "a.pfm", arr)
    out = read_pfm(tmp_path / "a.pfm")
    assert out[0, 0] == 0 and out[0, 3] == 3 and out[2, 0] == 8 and out[2, 3] == 11


@pytest.mark.parametrize("little_endian", [True, False])
def test_pfm_handwritten_bytes_bottom_row_first(tmp_path, little_endian):
    # A 2x3 image whose TOP row is [1,2,3] and bottom row [4,5,6]: the file stores 4,5,6 first.
    fmt = ("<" if little_endian else ">") + "6f"
    scale = b"-1.0" if little_endian else b"1.0"
    data = b"Pf\n3 2\n" + scale + b"\n" + struct.pack(fmt, 4, 5, 6, 1, 2, 3)
    (tmp_path / "h.pfm").write_bytes(data)
    np.testing.assert_array_equal(read_pfm(tmp_path / "h.pfm"), [[1, 2, 3], [4, 5, 6]])


def test_pfm_errors_name_the_file(tmp_path):
    missing = tmp_path / "nope.pfm"
    with pytest.raises(StereoFileError, match="missing file: .*nope.pfm"):
        read_pfm(missing)
    bad = tmp_path / "bad.pfm"
    bad.write_bytes(b"P6\n3 2\n255\n")
    with pytest.raises(StereoFileError, match="not a PFM file.*bad.pfm"):
        read_pfm(bad)
    short = tmp_path / "short.pfm"
    short.write_bytes(b"Pf\n3 2\n-1.0\n" + struct.pack("<3f", 1, 2, 3))
    with pytest.raises(StereoFileError, match="truncated PFM: 3 values, expected 6.*short.pfm"):
        read_pfm(short)
    # cut in the middle of a float (an interrupted download): still the named error
    short.write_bytes(b"Pf\n3 2\n-1.0\n" + struct.pack("<3f", 1, 2, 3) + b"\x00\x01")
    with pytest.raises(StereoFileError, match="truncated PFM.*short.pfm"):
        read_pfm(short)
    with pytest.raises(ValueError, match="HxW or HxWx3"):
        write_pfm(tmp_path / "w.pfm", np.zeros((2, 2, 2)))


def test_kitti_png_round_trip_exact(tmp_path):
    disp = np.array([[0.0, 1.0, 2.5], [100.001, -3.0, np.nan], [np.inf, 0.002, 255.99]], np.float32)
    path = tmp_path / "d.png"
    write_kitti_disparity(path, disp)
    raw = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
    assert raw.dtype == np.uint16
    # round(d * 256); 0 for d <= 0, nan and inf; 0.002 * 256 = 0.512 rounds to 1.
    np.testing.assert_array_equal(raw, [[0, 256, 640], [25600, 0, 0], [0, 1, 65533]])
    out, valid = read_kitti_disparity(path)
    np.testing.assert_array_equal(out, raw.astype(np.float32) / 256)
    np.testing.assert_array_equal(valid, raw > 0)


def test_kitti_png_errors(tmp_path):
    with pytest.raises(StereoFileError, match="missing file: .*d.png"):
        read_kitti_disparity(tmp_path / "d.png")
    corrupt = tmp_path / "c.png"
    corrupt.write_bytes(b"\x89PNG garbage")
    with pytest.raises(StereoFileError, match="cannot decode KITTI disparity PNG: .*c.png"):
        read_kitti_disparity(corrupt)
    eight_bit = tmp_path / "e.png"
    cv2.imwrite(str(eight_bit), np.ones((2, 2), np.uint8))
    with pytest.raises(StereoFileError, match="must be a 16-bit PNG.*e.png"):
        read_kitti_disparity(eight_bit)


def test_image_round_trip_rgb_order_and_errors(tmp_path):
    img = np.zeros((2, 3, 3), np.float32)
    img[0, 0] = (1.0, 0.0, 0.0)  # pure red must come back as red (RGB, not BGR)
    img[1, 2] = (0.2, 0.4, 0.6)
    write_image(tmp_path / "i.png", img)
    out = read_image(tmp_path / "i.png")
    assert out.dtype == np.float32 and out.shape == (2, 3, 3)
    np.testing.assert_allclose(out, np.round(img * 255) / 255, atol=1e-7)
    cv2.imwrite(str(tmp_path / "g16.png"), np.full((2, 2), 65535, np.uint16))
    np.testing.assert_array_equal(read_image(tmp_path / "g16.png"), np.ones((2, 2, 3)))
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(StereoFileError, match="cannot decode image: .*bad.png"):
        read_image(tmp_path / "bad.png")
    with pytest.raises(StereoFileError, match="missing file: .*none.png"):
        read_image(tmp_path / "none.png")


def test_mask_png_threshold(tmp_path):
    cv2.imwrite(str(tmp_path / "m.png"), np.array([[255, 128, 0]], np.uint8))
    np.testing.assert_array_equal(read_mask_png(tmp_path / "m.png"), [[True, False, False]])
    np.testing.assert_array_equal(read_mask_png(tmp_path / "m.png", 128), [[True, True, False]])
