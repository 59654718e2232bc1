"""The synthetic generator: exact disparity, consistency, occlusions, determinism, on-disk set."""

import json

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from icg_lightning.data.sceneflow import SceneFlowDataset, occlusion_from_disparities
from icg_lightning.data.synthetic import MANIFEST_NAME, ensure_synthetic, make_pair
from icg_lightning.data.transforms import RandomCrop

H, W, MAX_DISP = 64, 128, 24
# Warp check tolerances (per-pixel max over RGB, on non-occluded pixels >= 2 px from any depth
# edge and whose right position is inside the image). Measured at this size over seeds 0-29:
# the exact disparity gives mean <= 0.0034 and p99 <= 0.045 (30/30 pass); the disparity + 1 px
# fails in 25/30 (the other 5 scenes are smooth enough for 1 px to hide), and in seeds 0-2 used
# here. At 256x512 (seeds 0-5): mean 0.0002-0.0013, p99 0.004-0.017.
MEAN_TOL, P99_TOL = 0.005, 0.05


@pytest.fixture(scope="module")
def pairs():
    return [make_pair(seed, H, W, MAX_DISP) for seed in range(3)]


def warp_errors(left, right, disp, occ):
    """|left - right warped by disp| on interior visible pixels. Arrays HxWx3 / HxW."""
    height, width = disp.shape
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    x_r = xs - disp
    grid = torch.from_numpy(np.stack([2 * x_r / (width - 1) - 1, 2 * ys / (height - 1) - 1], -1))
    right_t = torch.from_numpy(np.ascontiguousarray(right)).permute(2, 0, 1)[None]
    warped = F.grid_sample(right_t, grid[None].float(), align_corners=True)[0].permute(1, 2, 0)
    err = np.abs(warped.numpy() - left).max(-1)
    edges = np.zeros((height, width), np.uint8)
    jump_x, jump_y = np.abs(np.diff(disp, axis=1)) > 0.5, np.abs(np.diff(disp, axis=0)) > 0.5
    edges[:, 1:] |= jump_x
    edges[:, :-1] |= jump_x
    edges[1:] |= jump_y
    edges[:-1] |= jump_y
    kernel = np.ones((5, 5), np.uint8)
    visible = (~occ).astype(np.uint8)
    keep = (cv2.erode(visible, kernel) > 0) & (cv2.dilate(edges, kernel) == 0) & (x_r >= 1)
    assert keep.mean() > 0.3  # the check must cover a good part of the image
    return err[keep]


def test_pair_types_and_ranges(pairs):
    for p in pairs:
        assert set(p) == {"left", "right", "disp_left", "disp_right", "occ_left"}
        for key in ("left", "right"):
            assert p[key].shape == (H, W, 3) and p[key].dtype == np.float32
            assert p[key].min() >= 0.0 and p[key].max() <= 1.0
        for key in ("disp_left", "disp_right"):
            assert p[key].shape == (H, W) and p[key].dtype == np.float32
            assert p[key].min() >= 1.0 and p[key].max() <= MAX_DISP
        assert p["occ_left"].dtype == bool


def test_warp_by_left_gt_reproduces_left(pairs):
    for p in pairs:
        err = warp_errors(p["left"], p["right"], p["disp_left"], p["occ_left"])
        assert err.mean() < MEAN_TOL and np.percentile(err, 99) < P99_TOL
        # a disparity one pixel off must fail the same check
        off = warp_errors(p["left"], p["right"], p["disp_left"] + 1.0, p["occ_left"])
        assert off.mean() > MEAN_TOL or np.percentile(off, 99) > P99_TOL


def test_left_right_disparity_consistency(pairs):
    for p in pairs:
        d_l, d_r, occ = p["disp_left"], p["disp_right"], p["occ_left"]
        xs = np.arange(W)[None, :] - d_l
        col = np.clip(np.round(xs), 0, W - 1).astype(int)
        d_r_at = np.take_along_axis(d_r, col, axis=1)
        # the same surface point seen from the right: equal up to the plane slope over 0.5 px
        diff = np.abs(d_l - d_r_at)[~occ]
        assert np.mean(diff < 0.2) > 0.98


def test_occlusions_exist_and_match_the_consistency_rule(pairs):
    for p in pairs:
        occ = p["occ_left"]
        assert 0.01 < occ.mean() < 0.6
        # pixels that leave the right image on the left are occluded
        assert occ[p["disp_left"] > np.arange(W)[None, :]].all()
        rule = occlusion_from_disparities(p["disp_left"], p["disp_right"])
        # they differ only on sub-pixel slivers at occlusion borders
        assert np.mean(rule == occ) > 0.97
        assert np.mean(rule[occ]) > 0.9


def test_determinism():
    a, b, c = make_pair(7, 32, 64, 16), make_pair(7, 32, 64, 16), make_pair(8, 32, 64, 16)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["left"], c["left"])
    assert not np.array_equal(a["disp_left"], c["disp_left"])
    with pytest.raises(ValueError, match="max_disp >= 8"):
        make_pair(0, 32, 64, 4)


def test_the_smallest_max_disp_it_takes_renders():
    # below 12.5 the background's range could run backwards: 18 of 100 seeds raised at 8
    for seed in range(40):
        pair = make_pair(seed, 16, 32, 8, num_shapes=(1, 2))
        assert pair["disp_left"].min() >= 1.0 and pair["disp_left"].max() <= 8.0


def test_random_crop_keeps_views_and_disparity_aligned(pairs):
    p = pairs[0]
    sample = {
        "left": torch.from_numpy(p["left"]).permute(2, 0, 1),
        "right": torch.from_numpy(p["right"]).permute(2, 0, 1),
        "disp": torch.from_numpy(p["disp_left"])[None],
        "occ": torch.from_numpy(p["occ_left"])[None],
        "meta": {"size": torch.tensor([H, W])},
    }
    torch.manual_seed(3)
    crop = RandomCrop(40, 96)(sample)
    top, left = crop["meta"]["crop"].tolist()
    assert crop["left"].shape == (3, 40, 96) and crop["occ"].shape == (1, 40, 96)
    assert torch.equal(crop["disp"][0], sample["disp"][0, top : top + 40, left : left + 96])
    # left x and right x shift together, so disparities need no change and the warp still holds
    err = warp_errors(
        crop["left"].permute(1, 2, 0).numpy(),
        crop["right"].permute(1, 2, 0).numpy(),
        crop["disp"][0].numpy(),
        crop["occ"][0].numpy() | (crop["disp"][0].numpy() > np.arange(96)[None, :]),
    )
    assert err.mean() < MEAN_TOL and np.percentile(err, 99) < P99_TOL
    with pytest.raises(ValueError, match="smaller than the crop 80x96"):
        RandomCrop(80, 96)(sample)


def test_ensure_synthetic_layout_readback_and_cache(tmp_path):
    root = tmp_path / "syn"
    kwargs = dict(num_train=3, num_test=2, height=32, width=64, max_disp=16, seed=5)
    ensure_synthetic(root, frames_per_sequence=2, progress=False, **kwargs)
    base = root / "FlyingThings3D"
    assert (base / "frames_finalpass/TRAIN/A/0001/right/0006.png").is_file()
    assert (base / "disparity/TRAIN/A/0000/right/0007.pfm").is_file()
    assert (base / "disparity/TEST/A/0000/left/0007.pfm").is_file()
    assert not (base / "frames_finalpass/TRAIN/A/0001/left/0007.png").exists()
    assert not list(root.glob(".synthetic-tmp-*"))
    manifest = json.loads((root / MANIFEST_NAME).read_text())
    assert manifest["settings"]["num_train"] == 3 and manifest["pairs"] == 5

    ds = SceneFlowDataset(root, split="train", subsets=["FlyingThings3D"], name="synthetic")
    assert len(ds) == 3 and len(SceneFlowDataset(root, split="test")) == 2
    sample = ds[1]  # TRAIN/A/0000/0007 = pair (seed, 0, 1)
    assert sample["meta"]["id"] == "FlyingThings3D/TRAIN/A/0000/0007"
    assert sample["meta"]["dataset"] == "synthetic"
    ref = make_pair((5, 0, 1), 32, 64, 16)
    left = sample["left"].permute(1, 2, 0).numpy()
    assert np.abs(left - ref["left"]).max() <= 0.5 / 255 + 1e-6  # 8-bit PNG quantisation
    np.testing.assert_array_equal(sample["disp"][0].numpy(), ref["disp_left"])  # PFM: exact
    np.testing.assert_array_equal(sample["disp_right"][0].numpy(), ref["disp_right"])
    assert sample["valid"].all()

    png = base / "frames_finalpass/TRAIN/A/0000/left/0006.png"
    stamp = png.stat().st_mtime_ns
    ensure_synthetic(root, frames_per_sequence=2, progress=False, **kwargs)  # unchanged: no-op
    assert png.stat().st_mtime_ns == stamp
    ensure_synthetic(root, frames_per_sequence=2, progress=False, **{**kwargs, "num_train": 2})
    assert len(SceneFlowDataset(root, split="train")) == 2
    assert json.loads((root / MANIFEST_NAME).read_text())["settings"]["num_train"] == 2


def test_interrupted_generation_is_redone(tmp_path):
    root = tmp_path / "syn"
    kwargs = dict(num_train=1, num_test=1, height=32, width=64, max_disp=16, progress=False)
    ensure_synthetic(root, **kwargs)
    (root / MANIFEST_NAME).unlink()  # as if killed before the manifest was written
    (root / ".synthetic-tmp-dead").mkdir()
    png = root / "FlyingThings3D/frames_finalpass/TEST/A/0000/left/0006.png"
    stamp = png.stat().st_mtime_ns
    ensure_synthetic(root, **kwargs)
    assert (root / MANIFEST_NAME).is_file() and png.stat().st_mtime_ns != stamp
    assert not (root / ".synthetic-tmp-dead").exists()


def test_concurrent_generation_into_one_root(tmp_path, monkeypatch):
    # Runs of a sweep or a study started together: one generates, the others wait for it.
    import threading

    import icg_lightning.data.synthetic.writer as synthetic

    made = []
    real_make_pair = synthetic.make_pair

    def counting_make_pair(*args, **kwargs):
        made.append(args[0])
        return real_make_pair(*args, **kwargs)

    monkeypatch.setattr(synthetic, "make_pair", counting_make_pair)

    settings = dict(num_train=12, num_test=2, height=32, width=64, max_disp=12, progress=False)
    errors = []

    def generate():
        try:
            ensure_synthetic(tmp_path, **settings)
        except Exception as error:  # noqa: BLE001 - collected for the assertion
            errors.append(error)

    import time

    threads = [threading.Thread(target=generate) for _ in range(3)]
    threads[0].start()
    # The others start while the first is writing into its temporary folder (the case that
    # once deleted a running generation's folder).
    deadline = time.time() + 10
    while not list(tmp_path.glob(".synthetic-tmp-*")) and time.time() < deadline:
        time.sleep(0.005)
    for t in threads[1:]:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert len(made) == 14  # generated once, not once per caller
    assert json.loads((tmp_path / MANIFEST_NAME).read_text())["pairs"] == 14
    assert len(SceneFlowDataset(tmp_path, "train", subsets=["FlyingThings3D"])) == 12
    assert not list(tmp_path.glob(".synthetic-tmp-*"))


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ({"num_shapes": [3]}, r"num_shapes must be a count >= 0 or an inclusive \[min, max\]"),
        ({"num_shapes": [12, 5]}, r"num_shapes .* 0 <= min <= max, got \[12, 5\]"),
        ({"num_shapes": -1}, r"num_shapes .* got -1"),
        ({"frames_per_sequence": 0}, r"data.prepare.frames_per_sequence must be at least 1, got 0"),
        ({"height": 0}, r"data.prepare.height must be at least 1 px, got 0"),
    ],
)
def test_bad_settings_are_named_before_anything_is_rendered(tmp_path, setting, message):
    # an IndexError, numpy's "low >= high", a ZeroDivisionError, "zero-size array", or (for a
    # negative count) a set without shapes, before
    args = {"num_train": 1, "num_test": 0, "height": 32, "width": 48, "max_disp": 16}
    with pytest.raises(ValueError, match=message):
        ensure_synthetic(tmp_path, progress=False, **{**args, **setting})
    assert not (tmp_path / "FlyingThings3D").exists()
