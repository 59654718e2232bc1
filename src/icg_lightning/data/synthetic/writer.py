"""The synthetic set on disk: written once, in the FlyingThings3D finalpass layout, with a
manifest that says which settings made it."""

from __future__ import annotations

import fcntl
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path

from tqdm import tqdm

from icg_lightning.data.io import write_image, write_pfm

from .render import make_pair

__all__ = ["MANIFEST_NAME", "SYNTHETIC_VERSION", "ensure_synthetic"]

log = logging.getLogger(__name__)

#: Bump when the generator changes so that cached sets are regenerated.
SYNTHETIC_VERSION = 1
MANIFEST_NAME = "synthetic_manifest.json"


def _settings_path(root: Path) -> Path:
    return root / MANIFEST_NAME


def _check_settings(height, width, num_shapes, frames_per_sequence) -> None:
    """``ValueError`` naming the ``data.prepare`` option, instead of numpy's or Python's error
    from deep inside the renderer (or, for a negative count, a set without shapes)."""
    for option, value in (("height", height), ("width", width)):
        if int(value) < 1:
            raise ValueError(f"data.prepare.{option} must be at least 1 px, got {value}")
    if int(frames_per_sequence) < 1:
        raise ValueError(
            f"data.prepare.frames_per_sequence must be at least 1, got {frames_per_sequence}"
        )
    counts = [num_shapes] if isinstance(num_shapes, int) else list(num_shapes)
    ordered = isinstance(num_shapes, int) or (len(counts) == 2 and counts[0] <= counts[1])
    if not ordered or min(int(n) for n in counts) < 0:
        raise ValueError(
            f"data.prepare.num_shapes must be a count >= 0 or an inclusive [min, max] with "
            f"0 <= min <= max, got {num_shapes}"
        )


def ensure_synthetic(root, num_train: int = 400, num_test: int = 40, height: int = 160,
                     width: int = 320, max_disp: float = 64, seed: int = 0,
                     num_shapes: int | tuple[int, int] = (5, 12), frames_per_sequence: int = 10,
                     progress: bool = True) -> Path:  # fmt: skip
    """Write the synthetic set once into ``root`` in the FlyingThings3D finalpass layout.

    Pair ``i`` of a split goes to sequence ``i // frames_per_sequence`` of letter ``A``, frame
    ``6 + i % frames_per_sequence`` (FlyingThings3D numbers its ten frames 0006-0015)::

        root/FlyingThings3D/frames_finalpass/{TRAIN,TEST}/A/0000/{left,right}/0006.png
        root/FlyingThings3D/disparity/{TRAIN,TEST}/A/0000/{left,right}/0006.pfm
        root/synthetic_manifest.json  (version + settings; written last = "complete")

    The set is generated in a temporary folder inside ``root`` and renamed into place, and the
    manifest is written after that, so an interrupted run never leaves a set that looks complete.
    An unchanged manifest makes the call a no-op; any changed setting regenerates. Pair ``i``'s
    seed is ``(seed, split, i)``, so a pair does not depend on the split sizes.

    Returns:
        ``root`` as a Path.
    """
    _check_settings(height, width, num_shapes, frames_per_sequence)
    root = Path(root)
    settings = {"version": SYNTHETIC_VERSION, "num_train": int(num_train),
                "num_test": int(num_test), "height": int(height), "width": int(width),
                "max_disp": float(max_disp), "seed": int(seed), "num_shapes": num_shapes
                if isinstance(num_shapes, int) else [int(n) for n in num_shapes],
                "frames_per_sequence": int(frames_per_sequence)}  # fmt: skip
    manifest = _settings_path(root)
    if _up_to_date(root, settings):
        return root
    root.mkdir(parents=True, exist_ok=True)
    # Several runs started at once on one root (a sweep, a study) must not generate into each
    # other's folders: the first takes the lock and generates, the others wait, then find the
    # set up to date.
    with open(root / ".synthetic.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if _up_to_date(root, settings):
            return root
        for stale in root.glob(".synthetic-tmp-*"):  # left behind by an interrupted run
            shutil.rmtree(stale, ignore_errors=True)
        log.info("generating synthetic stereo set in %s: %s", root, settings)
        tmp = Path(tempfile.mkdtemp(prefix=".synthetic-tmp-", dir=root))
        jobs = [("TRAIN", 0, i) for i in range(num_train)] + [
            ("TEST", 1, i) for i in range(num_test)
        ]
        for split, split_id, i in tqdm(jobs, desc="synthetic stereo", disable=not progress):
            pair = make_pair((seed, split_id, i), height, width, max_disp, num_shapes=num_shapes)
            seq = f"{i // frames_per_sequence:04d}"
            name = f"{6 + i % frames_per_sequence:04d}"
            for view in ("left", "right"):
                rel = Path(split, "A", seq, view)
                write_image(
                    tmp / "FlyingThings3D/frames_finalpass" / rel / f"{name}.png", pair[view]
                )
                write_pfm(
                    tmp / "FlyingThings3D/disparity" / rel / f"{name}.pfm", pair[f"disp_{view}"]
                )
        manifest.unlink(missing_ok=True)  # from here on the old set is no longer "complete"
        if (root / "FlyingThings3D").exists():
            os.replace(root / "FlyingThings3D", tmp / "old")
        os.replace(tmp / "FlyingThings3D", root / "FlyingThings3D")
        (tmp / MANIFEST_NAME).write_text(json.dumps({"settings": settings, "pairs": len(jobs)}))
        os.replace(tmp / MANIFEST_NAME, manifest)
        shutil.rmtree(tmp, ignore_errors=True)
    log.info("synthetic set ready: %d train / %d test pairs in %s", num_train, num_test, root)
    return root


def _up_to_date(root: Path, settings: dict) -> bool:
    """Whether ``root`` holds a complete set generated with exactly ``settings``."""
    manifest = _settings_path(root)
    if manifest.is_file() and (root / "FlyingThings3D").is_dir():
        try:
            if json.loads(manifest.read_text()).get("settings") == settings:
                log.info("synthetic set up to date in %s", root)
                return True
        except json.JSONDecodeError:
            pass
    return False
