"""KITTI submissions from predict: names, sizes, dtype and values in the zip; data= mode."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from helpers import compose_config
from icg_lightning.data.io import read_image, read_pfm, write_image
from icg_lightning.metrics import disparity_metrics
from icg_lightning.predict import predict
from icg_lightning.submission import encode_kitti_disparity, zip_folder
from test_predict import make_checkpoint, reference

# Frame sizes vary slightly in KITTI (375x1242, 370x1226, ...): none here is a multiple of 32.
FRAMES = {"000000_10": (50, 100), "000001_10": (45, 90), "000002_10": (52, 104)}
FOLDERS = {2015: ("image_2", "image_3"), 2012: ("colored_0", "colored_1")}
GT_FOLDERS = {2015: ("disp_occ_0", "disp_noc_0"), 2012: ("disp_occ", "disp_noc")}


def make_kitti_tree(root: Path, year: int, split: str = "testing") -> Path:
    """``root/<split>/<left>,<right>/NNNNNN_10.png`` (+ ``_11`` frames, which must be ignored).

    The training split also gets sparse 16-bit ground truth (every other row, d = 3).
    """
    rng = np.random.default_rng(year)
    left_dir, right_dir = (root / split / f for f in FOLDERS[year])
    for frame, (h, w) in FRAMES.items():
        for folder in (left_dir, right_dir):
            for suffix in ("_10", "_11"):
                name = frame.replace("_10", suffix) + ".png"
                write_image(folder / name, rng.random((h, w, 3)).astype(np.float32))
        if split == "training":
            code = np.zeros((h, w), np.uint16)
            code[::2, 3:] = 3 * 256
            for gt in GT_FOLDERS[year]:
                (root / split / gt).mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(root / split / gt / f"{frame}.png"), code)
    return root


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.ckpt")


def run(tmp_path: Path, ckpt: Path, *overrides: str) -> dict:
    common = [f"ckpt_path={ckpt}", "device=cpu", "data.num_workers=0", "progress=false"]
    return predict(compose_config("predict", [*common, *overrides], tmp_path))


def test_encode_kitti_disparity():
    d = np.array([[0.0, 1e-4, 0.5, 37.123], [300.0, np.inf, np.nan, -2.0]])
    code = encode_kitti_disparity(d)
    assert code.dtype == np.uint16
    # 0 is "invalid" to the server: only non-finite values get it, the rest is clamped to >= 1
    np.testing.assert_array_equal(code, [[1, 1, 128, round(37.123 * 256)], [65535, 0, 0, 1]])
    assert zip_folder(2015) == "disp_0" and zip_folder(2012) == ""
    assert zip_folder(2012, "disp_0/") == "disp_0"
    with pytest.raises(ValueError, match="plain folder name"):
        zip_folder(2015, "../x")


@pytest.mark.parametrize(
    ("data", "year", "layout", "prefix"),
    [
        ("kitti15", 2015, "auto", "disp_0/"),  # devkit_scene_flow: disp_0/ in the zip's root
        ("kitti12", 2012, "auto", ""),  # devkit_stereo_flow: the PNGs in the zip's root
        ("kitti12", 2012, "disp_0", "disp_0/"),
    ],
)
def test_kitti_submission_zip(tmp_path, ckpt, data, year, layout, prefix):
    root = make_kitti_tree(tmp_path / "kitti", year)
    out = tmp_path / "sub"
    result = run(
        tmp_path, ckpt, f"data={data}", f"data.root={root}", "split=test", "submission=true",
        f"submission_zip_folder={layout}", f"output_dir={out}",
    )  # fmt: skip
    zip_path = Path(result["submission"])
    assert zip_path == out / f"kitti{year}_submission.zip"
    with zipfile.ZipFile(zip_path) as archive:
        assert archive.namelist() == [f"{prefix}{frame}.png" for frame in sorted(FRAMES)]
        for frame, (h, w) in FRAMES.items():
            raw = archive.read(f"{prefix}{frame}.png")
            code = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
            assert code.dtype == np.uint16 and code.shape == (h, w)  # original size, 1 channel
            left_dir, right_dir = (root / "testing" / f for f in FOLDERS[year])
            expected = reference(ckpt, left_dir / f"{frame}.png", right_dir / f"{frame}.png")
            np.testing.assert_array_equal(code, encode_kitti_disparity(expected))
            assert code.min() >= 1  # no pixel reads as "no estimate"
            assert (out / "disp_0" / f"{frame}.png").read_bytes() == raw
    assert sorted(p.name for p in out.iterdir()) == ["disp_0", zip_path.name]  # nothing else
    assert result["pairs"] == 3 and result["failed"] == []


def test_submission_needs_the_test_split(tmp_path, ckpt):
    root = make_kitti_tree(tmp_path / "kitti", 2015, "training")
    with pytest.raises(ValueError, match="split 'all' .*: add split=test"):
        run(tmp_path, ckpt, "data=kitti15", f"data.root={root}", "submission=true")
    with pytest.raises(ValueError, match="submission=true needs a KITTI data config"):
        run(tmp_path, ckpt, "data=motorcycle", "submission=true")


def test_data_mode_with_ground_truth(tmp_path, ckpt):
    """data=kitti15 (every training pair): the usual files, the metrics on the picture."""
    root = make_kitti_tree(tmp_path / "kitti", 2015, "training")
    result = run(tmp_path, ckpt, "data=kitti15", f"data.root={root}", "kitti_format=true")
    out = tmp_path / "out" / "predictions"
    assert sorted(result["written"]) == sorted(FRAMES)
    for frame, (h, w) in FRAMES.items():
        left = root / "training" / "image_2" / f"{frame}.png"
        right = root / "training" / "image_3" / f"{frame}.png"
        pfm = read_pfm(out / f"{frame}.pfm")
        np.testing.assert_array_equal(pfm, reference(ckpt, left, right))
        code = cv2.imread(str(out / f"{frame}_kitti.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(code, encode_kitti_disparity(pfm))
        sbs = cv2.imread(str(out / f"{frame}_sbs.png"))
        assert sbs.shape == (h, 3 * w, 3)
        gt = torch.zeros(h, w)
        gt[::2, 3:] = 3.0
        expected = disparity_metrics(torch.from_numpy(pfm), gt, gt > 0)
        assert result["written"][frame]["metrics"]["epe"] == pytest.approx(float(expected["epe"]))
        assert read_image(left).shape == (h, w, 3)


def test_data_mode_bad_sample_fails_alone(tmp_path, ckpt):
    """With data.verify=false a broken test image fails its own frame; the others are written."""
    root = make_kitti_tree(tmp_path / "kitti", 2015)
    (root / "testing" / "image_3" / "000001_10.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    with pytest.raises(ValueError, match=r"1 of 3 pairs failed: 000001_10 \(cannot decode") as e:
        run(
            tmp_path, ckpt, "data=kitti15", f"data.root={root}", "split=test",
            "submission=true", "data.verify=false",
        )  # fmt: skip
    assert e.value.results["submission"] is None  # an incomplete submission is not zipped
    written = sorted(p.name for p in (tmp_path / "out" / "predictions" / "disp_0").iterdir())
    assert written == ["000000_10.png", "000002_10.png"]
    # with verification on (the default) the bad file stops the run at set-up, naming it
    with pytest.raises(Exception, match="000001_10.png"):
        run(tmp_path, ckpt, "data=kitti15", f"data.root={root}", "split=test")


def test_zip_is_readable_as_bytes(tmp_path, ckpt):
    """The zip is a plain deflate archive that Python's zipfile tests clean."""
    root = make_kitti_tree(tmp_path / "kitti", 2015)
    result = run(
        tmp_path, ckpt, "data=kitti15", f"data.root={root}", "split=test", "submission=true"
    )
    data = Path(result["submission"]).read_bytes()
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        assert archive.testzip() is None
        assert all(i.compress_type == zipfile.ZIP_DEFLATED for i in archive.infolist())
