"""File formats of the stereo benchmarks: PFM, KITTI 16-bit PNG, 8/16-bit images.

Every reader raises an error that names the file when it is missing or cannot be decoded, so a
broken download never surfaces as a bare traceback from deep inside a data loader.

Conventions:
    * images are returned as float32 ``HxWx3`` RGB in ``[0, 1]``;
    * disparities as float32 ``HxW`` with the top row first (PFM stores rows bottom-to-top);
    * KITTI disparity PNGs hold ``round(d * 256)`` as uint16, 0 meaning "no ground truth".
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "StereoFileError",
    "read_image",
    "write_image",
    "read_pfm",
    "write_pfm",
    "read_kitti_disparity",
    "write_kitti_disparity",
    "read_mask_png",
]


class StereoFileError(OSError):
    """A dataset file is missing or cannot be decoded. The message names the file."""


def _require(path: Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise StereoFileError(f"missing file: {path}")
    return path


def read_image(path: str | Path) -> np.ndarray:
    """Read an 8- or 16-bit image as float32 RGB ``HxWx3`` in ``[0, 1]``.

    Grayscale images are replicated to three channels; an alpha channel is dropped.
    """
    path = _require(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise StereoFileError(f"cannot decode image: {path}")
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img.astype(np.float32) / scale


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Write an RGB image (float in ``[0, 1]`` or uint8, ``HxWx3`` or ``HxW``) as 8-bit PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), img):
        raise StereoFileError(f"cannot write image: {path}")


_PFM_DIMS = re.compile(rb"^\s*(\d+)\s+(\d+)\s*$")


def read_pfm(path: str | Path) -> np.ndarray:
    """Read a PFM file (``PF`` colour or ``Pf`` grayscale, either byte order).

    Returns:
        float32 ``HxW`` (``Pf``) or ``HxWx3`` (``PF``), top row first. ``inf`` values
        (Middlebury's "unknown") are kept as they are.
    """
    path = _require(path)
    with open(path, "rb") as f:
        header = f.readline().rstrip()
        if header == b"PF":
            channels = 3
        elif header == b"Pf":
            channels = 1
        else:
            raise StereoFileError(f"not a PFM file (header {header[:8]!r}): {path}")
        dims = f.readline()
        while dims.startswith(b"#"):  # comments are allowed by some writers
            dims = f.readline()
        match = _PFM_DIMS.match(dims)
        if match is None:
            raise StereoFileError(f"malformed PFM size line {dims[:32]!r}: {path}")
        width, height = int(match.group(1)), int(match.group(2))
        try:
            scale = float(f.readline().strip())
        except ValueError as err:
            raise StereoFileError(f"malformed PFM scale line: {path}") from err
        endian = "<" if scale < 0 else ">"
        raw = f.read()
        # A download cut at an odd byte must still give the "truncated" error, not numpy's.
        data = np.frombuffer(raw[: len(raw) - len(raw) % 4], dtype=endian + "f4")
    expected = width * height * channels
    if data.size < expected:
        raise StereoFileError(
            f"truncated PFM: {data.size} values, expected {expected} ({width}x{height}x{channels}): {path}"
        )
    shape = (height, width, 3) if channels == 3 else (height, width)
    # PFM stores the bottom row first.
    return np.ascontiguousarray(np.flipud(data[:expected].reshape(shape))).astype(np.float32)


def write_pfm(path: str | Path, array: np.ndarray, little_endian: bool = True) -> None:
    """Write a float32 ``HxW`` or ``HxWx3`` array (top row first) as PFM, in either byte order."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = np.asarray(array, dtype=np.float32)
    if arr.ndim == 3 and arr.shape[2] == 3:
        header = b"PF"
    elif arr.ndim == 2:
        header = b"Pf"
    else:
        raise ValueError(f"write_pfm expects HxW or HxWx3, got shape {arr.shape}")
    height, width = arr.shape[:2]
    endian = "<" if little_endian else ">"
    scale = -1.0 if little_endian else 1.0
    with open(path, "wb") as f:
        f.write(header + b"\n")
        f.write(f"{width} {height}\n".encode())
        f.write(f"{scale}\n".encode())
        f.write(np.flipud(arr).astype(endian + "f4").tobytes())


def read_kitti_disparity(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a KITTI 2012/2015 disparity PNG (uint16, ``d * 256``, 0 = no ground truth).

    Returns:
        ``(disp, valid)``: float32 ``HxW`` disparity in pixels and bool ``HxW`` mask.
    """
    path = _require(path)
    raw = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
    if raw is None:
        raise StereoFileError(f"cannot decode KITTI disparity PNG: {path}")
    if raw.dtype != np.uint16:
        raise StereoFileError(f"KITTI disparity must be a 16-bit PNG, got {raw.dtype}: {path}")
    disp = raw.astype(np.float32) / 256.0
    return disp, raw > 0


def write_kitti_disparity(path: str | Path, disp: np.ndarray) -> None:
    """Write a disparity map in the KITTI submission format: uint16 ``round(d * 256)``.

    Non-finite and non-positive values are written as 0 ("no disparity").
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    d = np.asarray(disp, dtype=np.float64)
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    raw = np.clip(np.round(d * 256.0), 0, 65535).astype(np.uint16)
    if not cv2.imwrite(str(path), raw):
        raise StereoFileError(f"cannot write KITTI disparity PNG: {path}")


def read_mask_png(path: str | Path, threshold: int = 255) -> np.ndarray:
    """Read a mask PNG as bool ``HxW``: True where the pixel value is ``>= threshold``.

    Middlebury's ``mask0nocc.png`` is 255 for non-occluded, 128 for occluded, 0 for unknown.
    """
    path = _require(path)
    raw = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if raw is None:
        raise StereoFileError(f"cannot decode mask PNG: {path}")
    return raw >= threshold
