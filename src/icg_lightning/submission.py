"""KITTI 2012 / 2015 stereo submissions: 16-bit disparity PNGs and the zip the server takes.

    python -m icg_lightning.predict ckpt_path=P data=kitti15 split=test submission=true
    python -m icg_lightning.predict ckpt_path=P data=kitti12 split=test submission=true

What is written (into ``predict``'s ``output_dir``):

* ``disp_0/<frame>_10.png`` for every test frame: uint16 ``round(d * 256)`` at the image's
  ORIGINAL size, one channel (the format of the benchmarks' ground truth, which the devkits ask
  for). 0 means "no estimate" to the server, so every finite prediction is clamped to
  ``[1, 65535]`` raw, i.e. ``[1/256, 255.996]`` px: a dense method never submits a hole, and a
  predicted disparity of 0 (or below) is sent as the smallest valid one. Only a non-finite value
  is written as 0.
* ``kitti2015_submission.zip`` / ``kitti2012_submission.zip`` holding those PNGs. The folder
  inside the zip follows each devkit's readme:

  - KITTI 2015 (``devkit_scene_flow``): "store your results in the following directories
    located in your zip's root folder: disp_0 ..." -> ``disp_0/000000_10.png ...``;
  - KITTI 2012 (``devkit_stereo_flow``): "create a zip archive of them and store your results
    in its root folder" -> ``000000_10.png ...`` at the zip's root.

  ``submission_zip_folder=disp_0`` (or ``""`` for the root) forces one layout for both years;
  ``auto`` (the default) is the devkits' choice above.

The benchmarks' test sets hold 200 (2015) and 195 (2012) frames; a submission with another
count is written all the same (a partial ``testing/`` folder, a test tree), with a warning.
"""

from __future__ import annotations

import logging
import zipfile
from pathlib import Path

import cv2
import numpy as np

from icg_lightning.data.io import StereoFileError

__all__ = [
    "KITTI_TEST_FRAMES",
    "KittiSubmission",
    "encode_kitti_disparity",
    "write_kitti_png",
    "zip_folder",
]

log = logging.getLogger(__name__)

#: Frames of each benchmark's testing folder (the ``*_10`` pairs).
KITTI_TEST_FRAMES = {2015: 200, 2012: 195}

# The devkits' layouts (module docstring): the folder inside the zip that holds the PNGs.
_DEVKIT_ZIP_FOLDER = {2015: "disp_0", 2012: ""}


def encode_kitti_disparity(disp: np.ndarray) -> np.ndarray:
    """Disparities in pixels -> the KITTI uint16 code, every finite value a valid pixel.

    Args:
        disp: float ``[H,W]`` disparity in pixels.

    Returns:
        uint16 ``[H,W]``: ``clip(round(d * 256), 1, 65535)`` where ``d`` is finite, 0 elsewhere.
        Decoding (``code / 256``) gives ``d`` within 1/512 px for ``d`` in ``[1/256, 255.996]``.
    """
    d = np.asarray(disp, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"a KITTI disparity map is [H,W], got shape {d.shape}")
    finite = np.isfinite(d)
    code = np.clip(np.round(np.where(finite, d, 0.0) * 256.0), 1, 65535)
    return np.where(finite, code, 0).astype(np.uint16)


def write_kitti_png(path: str | Path, disp: np.ndarray) -> Path:
    """Write :func:`encode_kitti_disparity` of ``disp [H,W]`` as a 1-channel 16-bit PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), encode_kitti_disparity(disp)):
        raise StereoFileError.about(path, "cannot write KITTI disparity PNG")
    return path


def zip_folder(year: int, choice: str | None = "auto") -> str:
    """The folder inside the zip for ``year``: ``"auto"`` = the devkit's, else ``choice``.

    Returns ``""`` for the zip's root, else a folder name without slashes at either end.
    """
    if year not in _DEVKIT_ZIP_FOLDER:
        raise ValueError(f"KITTI year must be 2012 or 2015, got {year!r}")
    if choice is None or choice == "auto":
        return _DEVKIT_ZIP_FOLDER[year]
    folder = str(choice).strip("/")
    if "\\" in folder or ".." in folder.split("/"):
        raise ValueError(f"submission_zip_folder must be a plain folder name, got {choice!r}")
    return folder


class KittiSubmission:
    """Collects one test split's predictions and writes the server's zip.

    Args:
        out_dir: where ``disp_0/`` and the zip go.
        year: 2015 or 2012.
        zip_layout: folder inside the zip (:func:`zip_folder`: ``"auto"``, ``"disp_0"``, ``""``).

    Usage: :meth:`add` each frame, then :meth:`finish`.
    """

    def __init__(self, out_dir: str | Path, year: int, zip_layout: str | None = "auto") -> None:
        self.year = int(year)
        self.inner = zip_folder(self.year, zip_layout)
        self.out_dir = Path(out_dir)
        self.disp_dir = self.out_dir / "disp_0"
        self.frames: dict[str, Path] = {}

    def add(self, frame_id: str, disp: np.ndarray, size: tuple[int, int]) -> Path:
        """Write ``disp_0/<frame_id>.png``.

        Args:
            frame_id: the frame's id, e.g. ``"000000_10"``.
            disp: float ``[H,W]`` disparity in pixels.
            size: the image's original ``(H, W)``; ``disp`` must have it (the server compares
                pixel by pixel with ground truth of that size).
        """
        disp = np.asarray(disp).squeeze()
        if disp.shape != tuple(size):
            raise ValueError(
                f"KITTI {self.year} {frame_id}: prediction is {disp.shape[0]}x{disp.shape[1]} "
                f"but the image is {size[0]}x{size[1]}: the server needs the original size (a "
                f"transform of the test split resized or cropped it; remove it)"
            )
        if frame_id in self.frames:
            raise ValueError(f"KITTI {self.year}: frame {frame_id} predicted twice")
        self.frames[frame_id] = path = write_kitti_png(self.disp_dir / f"{frame_id}.png", disp)
        return path

    def finish(self) -> Path:
        """Write ``kitti<year>_submission.zip`` of every added frame (sorted); returns its path."""
        if not self.frames:
            raise ValueError(f"KITTI {self.year}: no frame was predicted, nothing to submit")
        expected = KITTI_TEST_FRAMES[self.year]
        if len(self.frames) != expected:
            log.warning(
                "KITTI %d submission holds %d frames; the server's test set has %d",
                self.year, len(self.frames), expected,
            )  # fmt: skip
        path = self.out_dir / f"kitti{self.year}_submission.zip"
        # PNGs are compressed already; deflate is what every unzip and the server accept.
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            for frame_id in sorted(self.frames):
                name = f"{frame_id}.png" if not self.inner else f"{self.inner}/{frame_id}.png"
                archive.write(self.frames[frame_id], arcname=name)
        where = f"{self.inner}/" if self.inner else "the zip's root"
        log.info(
            "KITTI %d submission: %d frames in %s (%s), PNGs in %s",
            self.year, len(self.frames), path, where, self.disp_dir,
        )  # fmt: skip
        return path
