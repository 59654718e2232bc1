"""The teacher cache: geometry records, the transform of stored outputs, storage, the data path."""

from __future__ import annotations

import logging

import hydra
import numpy as np
import pytest
import torch
from skimage import data as skdata

from helpers import TINY_SYNTHETIC, compose_config, make_motorcycle_batch
from icg_lightning.data.augment import RandomCropYJitter, resize_sample
from icg_lightning.data.geometry import apply_geometry, geometry_of, invert_geometry, with_shift
from icg_lightning.data.io import StereoFileError, write_image
from icg_lightning.data.transforms import PadTo, crop_sample
from icg_lightning.data.verify import sample_files
from icg_lightning.icg import ICGHeads
from icg_lightning.teacher_cache import (
    MIN_PROBABILITY,
    CachedTeacherDataset,
    TeacherCache,
    TeacherCacheMissError,
    TeacherCacheReadError,
    build_teacher,
    cache_from_config,
    entry_from_output,
    fill_cache,
    fill_order,
    sample_teacher_output,
)
from icg_lightning.teachers import AlikedLightGlue


def _sample(height=40, width=60):
    image = torch.rand(3, height, width)
    return {
        "left": image,
        "right": image.clone(),
        "disp": torch.ones(1, height, width),
        "valid": torch.ones(1, height, width, dtype=torch.bool),
        "meta": {"id": "a"},
    }


# ---------------------------------------------------------------------------------- geometry
def test_geometry_follows_crop_pad_resize_and_the_right_views_row_offset():
    sample = _sample()
    sample["left"][:, 17, 23] = 5.0  # a marked pixel, stored at (x, y) = (23, 17)
    sample["right"][:, 17, 23] = 5.0
    out = crop_sample(sample, top=5, left=8, height=30, width=40)
    out = PadTo(32, 40)(out)  # 2 rows on top
    record = geometry_of(out["meta"])
    xy = apply_geometry(record, 0, torch.tensor([[23.0, 17.0]], dtype=torch.float64))
    assert xy.tolist() == [[15.0, 14.0]]
    assert out["left"][0, 14, 15] == 5.0  # the record says where the pixel went
    # resize 32x40 -> 64x80: pixel centres map as (x + 0.5) * 2 - 0.5
    resized = resize_sample(out, (64, 80))
    xy = apply_geometry(geometry_of(resized["meta"]), 0, torch.tensor([[23.0, 17.0]]).double())
    assert xy.tolist() == [[30.5, 28.5]]
    # y jitter: the right view's record carries the row offset right_shift_y reports
    torch.manual_seed(3)
    jittered = RandomCropYJitter(crop_size=(20, 30), y_jitter=2)(_sample())
    record, shift = geometry_of(jittered["meta"]), float(jittered["meta"]["right_shift_y"])
    assert record[1, 3] - record[0, 3] == pytest.approx(shift)
    back = invert_geometry(
        record, 1, apply_geometry(record, 1, torch.tensor([[3.0, 4.0]]).double())
    )
    assert back.tolist() == [[3.0, 4.0]]


# ---------------------------------------------------------------------------------- transform
def _hand_entry():
    """A stored 20x30 pair: 4 left and 3 right keypoints, hand-made assignment."""
    interest = np.zeros((20, 30), dtype=bool)
    interest[2, 3] = interest[10, 12] = True
    packed = torch.from_numpy(np.packbits(interest.reshape(-1)))
    p = torch.tensor(
        [  # rows: left 0..3, dustbin; cols: right 0..2, dustbin
            [0.70, 0.10, 0.00, 0.20],
            [0.05, 0.80, 0.05, 0.10],
            [0.00, 0.30, 0.60, 0.10],
            [0.40, 0.00, 0.10, 0.50],
            [0.15, 0.05, 0.25, 0.00],
        ]
    )
    pairs = p[:4, :3]
    where = (pairs > 0).nonzero()
    return {
        "size": [20, 30],
        "keypoints_l": torch.tensor([[3.0, 2.0], [12.0, 10.0], [25.0, 15.0], [12.4, 10.2]]),
        "scores_l": torch.tensor([0.9, 0.5, 0.8, 0.7]),
        "keypoints_r": torch.tensor([[3.0, 2.0], [10.0, 10.0], [20.0, 15.0]]),
        "scores_r": torch.tensor([0.6, 0.9, 0.7]),
        "interest_l": packed,
        "interest_r": packed,
        "pair_index": where.to(torch.int32),
        "pair_value": pairs[where[:, 0], where[:, 1]],
        "dustbin_l": p[:4, 3],
        "dustbin_r": p[4, :3],
    }, p


def test_cached_outputs_follow_a_crop_drop_what_leaves_it_and_move_its_mass_to_the_dustbin():
    entry, p = _hand_entry()
    # crop at (top 0, left 2) of size 14x20: left kp 2 (x=25) leaves; left kps 1 and 3 land on
    # one pixel (x 10 / 10.4, y 10 / 10.2) and only the stronger (3, score 0.7) stays; right kp
    # 2 (x=20 -> 18, y=15 -> outside 14 rows) leaves.
    record = with_shift({}, -2, 0)["geometry"]
    out = sample_teacher_output(entry, record, (14, 20), max_keypoints=4)
    # kept left, strongest first: 0 (0.9), 3 (0.7); kept right: 1 (0.9), 0 (0.6)
    assert out["kp_mask_l"].tolist() == [True, True, False, False]
    assert torch.allclose(out["keypoints_l"][:2], torch.tensor([[1.0, 2.0], [10.4, 10.2]]))
    assert out["scores_l"][:2].tolist() == pytest.approx([0.9, 0.7])
    assert torch.allclose(out["keypoints_r"][:2], torch.tensor([[8.0, 10.0], [1.0, 2.0]]))
    a = out["assignment"]
    rows, cols, dust = [0, 3], [1, 0], 4
    for i, r in enumerate(rows):
        for j, c in enumerate(cols):
            assert a[i, j] == pytest.approx(float(p[r, c]))
        # dustbin: its own plus what it had on the dropped right keypoint 2
        assert a[i, dust] == pytest.approx(float(p[r, 3] + p[r, 2]))
    for j, c in enumerate(cols):  # dustbin row: its own plus the dropped left rows 1 and 2
        assert a[dust, j] == pytest.approx(float(p[4, c] + p[1, c] + p[2, c]))
    # every kept row and column keeps its total
    assert a[:2].sum(1).tolist() == pytest.approx(p[rows].sum(1).tolist())
    assert a[:, :2].sum(0).tolist() == pytest.approx(p[:, cols].sum(0).tolist())
    assert a[dust, dust] == 0 and a[2:4].abs().sum() == 0 and a[:, 2:4].abs().sum() == 0
    # interest: the stored map shifted (pixels (3,2) -> (1,2), (12,10) -> (10,10)) + keypoints
    interest = out["interest_l"][0]
    assert set(map(tuple, interest.nonzero().tolist())) == {(2, 1), (10, 10)}


def test_cached_outputs_follow_a_downscale_and_cap_at_k():
    entry, _ = _hand_entry()
    meta = {"geometry": torch.tensor([[0.5, 0.5, -0.25, -0.25]] * 2, dtype=torch.float64)}
    out = sample_teacher_output(entry, geometry_of(meta), (10, 15), max_keypoints=2)
    # x' = x / 2 - 0.25: the two strongest of 4 distinct pixels: 0 (0.9) and 2 (0.8)
    assert torch.allclose(out["keypoints_l"], torch.tensor([[1.25, 0.75], [12.25, 7.25]]))
    assert out["assignment"].shape == (3, 3)


# ---------------------------------------------------------------------------------- storage
def _pair_files(folder, n=2, size=(64, 96)):
    left, right, _ = skdata.stereo_motorcycle()
    files = []
    for i in range(n):
        top, x = 100 + 60 * i, 300
        paths = {"left": folder / f"{i}_l.png", "right": folder / f"{i}_r.png"}
        write_image(paths["left"], left[top : top + size[0], x : x + size[1]])
        write_image(paths["right"], right[top : top + size[0], x : x + size[1]])
        files.append(paths)
    return files


class _Files(torch.utils.data.Dataset):
    def __init__(self, files):
        self._files = files

    def __len__(self):
        return len(self._files)

    def files(self, index):
        return self._files[index]


@pytest.fixture(scope="module")
def aliked():
    return AlikedLightGlue(max_keypoints=256)


def test_cache_round_trip_and_invalidation(tmp_path, aliked):
    files = _pair_files(tmp_path)
    settings = {"_target_": "icg_lightning.teachers.AlikedLightGlue", "max_keypoints": 256}
    cache = TeacherCache(tmp_path / "cache", settings)
    assert fill_cache(cache, _Files(files), aliked) == {
        "pairs": 2,
        "filled": 2,
        "found": 0,
        "skipped": 0,
    }
    assert fill_cache(cache, _Files(files), aliked)["found"] == 2  # the second time: all found
    assert (cache.folder / "settings.json").is_file()
    # what comes back is what the teacher gives, at the stored size
    stored = cache.load(files[0])
    from icg_lightning.teacher_cache import _read_pair

    left, right = _read_pair(files[0])
    out = aliked(left, right)
    identity = sample_teacher_output(stored, geometry_of(None), (64, 96), 256)
    for key in ("keypoints_l", "kp_mask_l", "scores_r", "interest_l", "interest_r"):
        assert torch.equal(identity[key], out[key][0]), key
    kept = out["assignment"][0] >= MIN_PROBABILITY
    kept[:, -1] = kept[-1, :] = True  # dustbins are stored whole
    assert torch.allclose(identity["assignment"], out["assignment"][0] * kept)
    # a changed setting is another folder: nothing found there
    other = TeacherCache(tmp_path / "cache", {**settings, "detection_threshold": 0.3})
    assert other.folder != cache.folder and other.load(files[0]) is None
    # a changed file misses too
    write_image(files[1]["left"], np.zeros((64, 96, 3), dtype=np.uint8))
    assert cache.load(files[1]) is None and cache.load(files[0]) is not None
    assert fill_cache(cache, _Files(files), aliked) == {
        "pairs": 2,
        "filled": 1,
        "found": 1,
        "skipped": 0,
    }


def test_a_missing_entry_says_how_to_fill_it(tmp_path):
    files = _pair_files(tmp_path, n=1)

    class _Pairs(_Files):
        def __getitem__(self, index):
            return {"left": torch.zeros(3, 64, 96), "meta": {}}

    cache = TeacherCache(tmp_path / "cache", {"max_keypoints": 8})
    with pytest.raises(TeacherCacheMissError, match="python -m icg_lightning.teacher_cache"):
        CachedTeacherDataset(_Pairs(files), cache, 8)[0]
    with pytest.raises(ValueError, match="names no left or right file"):
        cache.key({})


class _Spy(torch.nn.Module):
    """A filling teacher that records which pairs it ran (by the left image's sum) and moves."""

    def __init__(self, inner):
        super().__init__()
        self.inner, self.max_keypoints = inner, inner.max_keypoints
        self.calls, self.moves = [], 0

    def to(self, *args, **kwargs):
        self.moves += 1
        return self

    def forward(self, left, right):
        self.calls.append(int(left.sum()))
        return self.inner(left, right)


def _left_sum(files):
    from icg_lightning.teacher_cache import _read_pair

    return int(_read_pair(files)[0].sum())


def test_fill_order_gives_each_process_its_share_first_then_the_rest_from_the_ends():
    assert fill_order(7) == [0, 1, 2, 3, 4, 5, 6]
    assert fill_order(7, 0, 2) == [0, 2, 4, 6, 5, 3, 1]
    assert fill_order(7, 1, 2) == [1, 3, 5, 6, 4, 2, 0]
    # rank 1 of 3: its share [1, 4], then rank 2's [2, 5] and rank 0's [0, 3, 6], reversed
    assert fill_order(7, 1, 3) == [1, 4, 5, 2, 6, 3, 0]
    assert fill_order(2, 2, 3) == [0, 1]  # a rank with no share of its own still helps
    with pytest.raises(ValueError, match="rank 2 is not one of 2"):
        fill_order(7, 2, 2)


def test_a_second_process_fills_its_share_first_and_moves_no_teacher_when_all_is_found(
    tmp_path, aliked
):
    files = _pair_files(tmp_path, n=3)
    sums = [_left_sum(f) for f in files]
    assert len(set(sums)) == 3
    cache = TeacherCache(tmp_path / "cache", {"max_keypoints": 256})
    second = _Spy(aliked)
    # process 1 of 2 alone (its partner not started yet): pair 1, then pair 2, then pair 0
    assert fill_cache(cache, _Files(files), second, rank=1, world_size=2)["filled"] == 3
    assert second.calls == [sums[1], sums[2], sums[0]] and second.moves == 1
    # a process that finds every entry runs nothing and moves nothing (no GPU context)
    first = _Spy(aliked)
    assert fill_cache(cache, _Files(files), first, rank=0, world_size=2)["found"] == 3
    assert first.calls == [] and first.moves == 0


def test_a_concatenation_of_datasets_is_cached_through_its_parts(tmp_path, aliked):
    # KittiMixDataset is a ConcatDataset of two KittiDataset: the cache looks through it
    files = _pair_files(tmp_path, n=3)
    mix = torch.utils.data.ConcatDataset([_Files(files[:1]), _Files(files[1:])])
    cache = TeacherCache(tmp_path / "cache", {"max_keypoints": 256})
    assert fill_cache(cache, mix, aliked) == {"pairs": 3, "filled": 3, "found": 0, "skipped": 0}

    class _Pairs(_Files):
        def __getitem__(self, index):
            return {"left": torch.zeros(3, 64, 96), "meta": {}}

    mix = torch.utils.data.ConcatDataset([_Pairs(files[:1]), _Pairs(files[1:])])
    sample = CachedTeacherDataset(mix, cache, 256)[2]
    direct = sample_teacher_output(cache.load(files[2]), geometry_of(None), (64, 96), 256)
    assert torch.equal(sample["teacher"]["keypoints_l"], direct["keypoints_l"])


def test_an_unreadable_entry_names_its_file_and_a_failed_write_leaves_nothing(tmp_path, aliked):
    files = _pair_files(tmp_path, n=1)
    cache = TeacherCache(tmp_path / "cache", {"max_keypoints": 256})
    fill_cache(cache, _Files(files), aliked)
    path = cache.path(files[0])
    path.write_bytes(path.read_bytes()[:100])  # a truncated copy
    with pytest.raises(TeacherCacheReadError, match=str(path)):
        cache.load(files[0])
    path.unlink()

    class _Unwritable:
        def __reduce_ex__(self, protocol):
            raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        cache.store(files[0], {"keypoints_l": _Unwritable()})
    assert sorted(p.name for p in cache.folder.iterdir()) == ["settings.json"]


def test_weights_left_null_are_keyed_by_the_packaged_files(tmp_path, monkeypatch):
    import os

    import icg_lightning.teachers.weights as weights

    package = tmp_path / "pretrained_weights"
    package.mkdir()
    (package / "aliked-n16.pth").write_bytes(b"v1")
    monkeypatch.setattr(weights, "packaged_weights_dir", lambda: package)
    settings = {"max_keypoints": 8, "detector_weights": None, "matcher_weights": None}
    before = TeacherCache(tmp_path / "cache", settings)
    assert before.settings["packaged_weights"]["aliked-n16.pth"]["size"] == 2
    os.utime(package / "aliked-n16.pth", ns=(1, 1))  # another release of the package
    assert TeacherCache(tmp_path / "cache", settings).folder != before.folder
    explicit = {"max_keypoints": 8, "detector_weights": str(package / "aliked-n16.pth")}
    assert "packaged_weights" not in TeacherCache(tmp_path / "cache", explicit).settings


def test_teacher_config_options_of_the_cache():
    cfg = {
        "_target_": "icg_lightning.teachers.AlikedLightGlue",
        "max_keypoints": 64,
        "cache": None,
        "cache_keypoints": 128,
    }
    assert cache_from_config(cfg) is None
    # a teacher config with its cache options still instantiates (cfg.module builds it so)
    teacher = hydra.utils.instantiate({**cfg, "cache": "/tmp/somewhere"})
    assert teacher.cache == "/tmp/somewhere" and teacher.cache_keypoints == 128
    filler = build_teacher(cfg, max_keypoints=128)  # the filling teacher: K of the cache
    assert isinstance(filler, AlikedLightGlue) and filler.max_keypoints == 128
    assert filler.cache is None
    cache = cache_from_config({**cfg, "cache": "/tmp/somewhere"})
    assert cache.max_keypoints == 128 and "cache" not in cache.settings


# ---------------------------------------------------------------------------------- agreement
def test_cache_against_the_teacher_on_the_crop_motorcycle():
    """Teacher on two 128x256 Motorcycle crops vs the full pair's cached outputs cropped.

    Figures (README, "Teacher cache"), K = 512 on the crop, 2048 stored: the share of the
    crop-teacher's keypoints with a cached keypoint within 1 px, and the ICG losses of one
    fixed student on both targets.
    """
    left, right, _ = skdata.stereo_motorcycle()

    def planes(image):
        return torch.from_numpy(image).permute(2, 0, 1).float()[None] / 255

    entry = entry_from_output(AlikedLightGlue(max_keypoints=2048)(planes(left), planes(right)))
    batch = make_motorcycle_batch()  # crops (top, left) = (100, 300), (250, 420)
    on_crop = AlikedLightGlue(max_keypoints=512)(batch["left"], batch["right"])
    cached = [
        sample_teacher_output(entry, with_shift({}, -x, -top)["geometry"], (128, 256), 512)
        for top, x in ((100, 300), (250, 420))
    ]
    from_cache = {k: torch.stack([c[k] for c in cached]) for k in cached[0]}
    agree = []
    for side in ("l", "r"):
        for i in range(2):
            a = on_crop[f"keypoints_{side}"][i][on_crop[f"kp_mask_{side}"][i]]
            b = from_cache[f"keypoints_{side}"][i][from_cache[f"kp_mask_{side}"][i]]
            agree.append((torch.cdist(a, b).min(1).values <= 1.0).float().mean())
    agreement = float(torch.stack(agree).mean())
    torch.manual_seed(0)
    heads = ICGHeads(feature_channels=32)
    feats = torch.randn(2, 32, 32, 64), torch.randn(2, 32, 32, 64)
    crop_losses, _ = heads(*feats, on_crop, batch)
    cache_losses, _ = heads(*feats, from_cache, batch)
    differences = {
        k: abs(float(cache_losses[k].detach()) / float(crop_losses[k].detach()) - 1)
        for k in crop_losses
    }
    print(f"within 1 px: {agreement:.3f}; loss relative differences {differences}")  # noqa: T201
    assert 0.6 < agreement < 1.0  # measured 0.75: the crop's context changes ALIKED's maxima
    assert all(d < 0.5 for d in differences.values()), differences


# ---------------------------------------------------------------------------------- training
def test_training_with_a_cache_fills_it_and_never_calls_the_teacher(
    tmp_path, data_dir, monkeypatch
):
    from icg_lightning import train as train_module
    from icg_lightning.module import StereoLitModule

    cache_dir = tmp_path / "teacher_cache"
    cfg = compose_config(
        "train",
        [
            *TINY_SYNTHETIC,
            "debug=fdr",
            "test=false",
            f"teacher.cache={cache_dir}",
            "teacher.max_keypoints=64",
            "teacher.cache_keypoints=128",
        ],
        tmp_path,
        data_dir,
    )
    seen, training = [], []
    compute, run_teacher = StereoLitModule.compute_losses, StereoLitModule.run_teacher

    def spy(self, batch):
        seen.append(batch["teacher"]["assignment"].shape)
        training.append(True)
        try:
            return compute(self, batch)
        finally:
            training.pop()

    def no_teacher(self, left, right):  # validation's pictures may run it, a training step not
        assert not training, "the teacher ran in a training step although the cache holds it"
        return run_teacher(self, left, right)

    monkeypatch.setattr(StereoLitModule, "compute_losses", spy)
    monkeypatch.setattr(StereoLitModule, "run_teacher", no_teacher)
    train_module.train(cfg)
    entries = list(cache_dir.glob("*/*.pt"))
    assert len(entries) == 6  # TINY_SYNTHETIC's training pairs
    assert seen and seen[0] == (2, 65, 65)


def test_the_fill_command_fills_the_training_set_once(tmp_path, data_dir):
    from icg_lightning.teacher_cache import fill_for_training

    cache_dir = tmp_path / "cache"
    overrides = [
        *TINY_SYNTHETIC,
        f"teacher.cache={cache_dir}",
        "teacher.cache_keypoints=32",
    ]
    cfg = compose_config("teacher_cache", overrides, tmp_path, data_dir)
    datamodule = hydra.utils.instantiate(cfg.data)
    cache = fill_for_training(cfg.teacher, datamodule, "cpu")
    assert cache.max_keypoints == 32 and len(list(cache.folder.glob("*.pt"))) == 6
    again = fill_cache(cache, datamodule.datasets["train"]["train"], AlikedLightGlue(32))
    assert again == {"pairs": 6, "filled": 0, "found": 6, "skipped": 0}
    off = compose_config("teacher_cache", TINY_SYNTHETIC, tmp_path, data_dir)
    assert fill_for_training(off.teacher, hydra.utils.instantiate(off.data)) is None


def test_a_pair_that_fails_to_read_is_skipped_with_on_error_skip(tmp_path, aliked):
    files = _pair_files(tmp_path, n=3)
    write_image(files[1]["right"], np.zeros((32, 96, 3), dtype=np.uint8))  # another size
    (tmp_path / "2_l.png").write_bytes(b"not a png")
    cache = TeacherCache(tmp_path / "cache", {"_target_": "x", "max_keypoints": 256})
    with pytest.raises(StereoFileError, match=r"size mismatch: .*1_l\.png \(64, 96\), .*1_r"):
        fill_cache(cache, _Files(files), aliked)
    stats = fill_cache(cache, _Files(files), aliked, on_error="skip")
    assert stats == {"pairs": 3, "filled": 0, "found": 1, "skipped": 2}  # pair 0 came first
    with pytest.raises(ValueError, match="on_error must be raise or skip"):
        fill_cache(cache, _Files(files), aliked, on_error="ignore")


@pytest.mark.parametrize("on_error", ["raise", "skip"])
def test_training_s_fill_follows_data_on_error(tmp_path, on_error):
    """train fills the cache before fit: with data.on_error=skip one bad training image must not
    stop the run there (its samples are skipped when drawn)."""
    from icg_lightning.teacher_cache import fill_for_training

    overrides = [
        *TINY_SYNTHETIC,
        f"teacher.cache={tmp_path / 'cache'}",
        "teacher.cache_keypoints=32",
        "data.verify=false",
        f"data.on_error={on_error}",
    ]
    cfg = compose_config("teacher_cache", overrides, tmp_path, tmp_path / "data")
    datamodule = hydra.utils.instantiate(cfg.data)
    datamodule.prepare_data()
    datamodule.setup("fit")
    bad = sample_files(datamodule.datasets["train"]["train"], 2)["left"]
    bad.write_bytes(b"not a png")
    if on_error == "raise":
        with pytest.raises(StereoFileError, match="cannot decode image"):
            fill_for_training(cfg.teacher, datamodule, "cpu")
    else:
        cache = fill_for_training(cfg.teacher, datamodule, "cpu")
        assert len(list(cache.folder.glob("*.pt"))) == 5


def _cached_sample(sample: dict, entry: dict, max_keypoints: int = 4) -> dict:
    """``sample`` through :class:`CachedTeacherDataset` with ``entry`` as its stored output."""

    class _One(torch.utils.data.Dataset):
        def __len__(self):
            return 1

        def __getitem__(self, index):
            return dict(sample)

        def files(self, index):
            return {"left": "l.png", "right": "r.png"}

    class _Stored:
        folder = "nowhere"

        def load(self, files):
            return entry

    return CachedTeacherDataset(_One(), _Stored(), max_keypoints=max_keypoints)[0]


def test_cached_keypoints_do_not_land_on_padto_s_padding():
    """Padded pixels replicate the crop's border; the stored content beyond the crop is not
    there, so a stored keypoint that maps onto them is dropped (a review found them kept)."""
    entry, p = _hand_entry()
    sample = crop_sample(_sample(20, 30), top=0, left=0, height=16, width=22)
    sample = PadTo(18, 26)(sample)  # 2 rows on top, 4 columns on the right
    assert sample["meta"]["pad"].tolist() == [0, 4, 2, 0]

    out = _cached_sample(sample, entry)["teacher"]
    # left, strongest first: 0 (3, 2) -> (3, 4); 2 (25, 15) -> (25, 17) is on a padded column;
    # 3 (12.4, 10.2) -> (12.4, 12.2) keeps its pixel against 1 (0.5 < 0.7)
    kept = out["keypoints_l"][out["kp_mask_l"]]
    assert torch.allclose(kept, torch.tensor([[3.0, 4.0], [12.4, 12.2]]))
    assert out["interest_l"][0, :, 22:].sum() == 0 and out["interest_l"][0, :2].sum() == 0
    # the dropped keypoint's mass went to the right keypoints' dustbins: columns keep totals
    # (right, strongest first: 1, 2, 0, all inside the content)
    assert out["kp_mask_r"].tolist() == [True, True, True, False]
    assert torch.allclose(out["assignment"][:, :3].sum(0), p[:, [1, 2, 0]].sum(0))


def test_a_sample_moved_without_a_geometry_record_is_refused():
    """The cache follows only transforms that compose ``meta["geometry"]``: a sample of another
    size with no record got the stored frame's targets, silently (a review's 2x downscale)."""
    entry, _ = _hand_entry()
    moved = _sample(10, 15)
    moved["meta"] = {k: v for k, v in moved.get("meta", {}).items() if k != "geometry"}

    with pytest.raises(
        ValueError, match=r"is 10x15, its stored pair 20x30, .* records no geometry"
    ):
        _cached_sample(moved, entry)
    stored = _sample(20, 30)  # the stored size and no record: the identity, accepted
    stored["meta"] = {k: v for k, v in stored.get("meta", {}).items() if k != "geometry"}
    assert _cached_sample(stored, entry)["teacher"]["kp_mask_l"].any()


def test_a_cache_holding_fewer_keypoints_than_training_is_named(caplog):
    cfg = {"_target_": "x", "max_keypoints": 512, "cache": "/tmp/c", "cache_keypoints": 256}
    with caplog.at_level(logging.WARNING):
        assert cache_from_config(cfg).max_keypoints == 256
    assert "cache_keypoints (256) is below teacher.max_keypoints (512)" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        cache_from_config({**cfg, "cache_keypoints": 1024})
    assert "cache_keypoints" not in caplog.text
