"""``python -m icg_lightning.fast_check``: the fast-path comparisons a GPU session runs, here on
the CPU in a small configuration (the values must meet tests/test_fast_paths.py's tolerances)."""

from __future__ import annotations

import json

import pytest
import torch

from helpers import compose_config, make_motorcycle_batch
from icg_lightning.fast_check import (
    compare_disparities,
    markdown_block,
    motorcycle_crops,
    run_fast_check,
    write_record,
)

SMALL = [
    "models=[gwcnet_cpu]",
    "batch=1",
    "size=[64,128]",
    "compile_backend=aot_eager",  # inductor compiles for minutes on 2 cores
    "teacher.max_keypoints=16",
    "threads=1",
]


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fast_check")
    cfg = compose_config("fast_check", SMALL, tmp)
    record = run_fast_check(cfg, "python -m icg_lightning.fast_check (test)")
    write_record(record, tmp / "out", tmp / "fast_check.md")
    return record, tmp


def test_every_path_against_the_plain_one_within_the_cpu_tolerances(record):
    rec, _ = record
    assert rec["machine"]["device"] == "cpu" and rec["settings"]["size"] == [64, 128]
    entry = rec["models"]["gwcnet_cpu"]
    assert entry["parameters"] == 1_074_096
    assert {"bf16-mixed", "channels_last", "compile"} <= set(entry)
    for path in ("bf16-mixed", "channels_last", "compile"):
        e = entry[path]
        assert 0 <= e["mean_px"] <= e["max_px"] and 0 <= e["over_1px"] <= 1
        assert e["first_s"] > 0 and e["second_s"] > 0
    assert entry["channels_last"]["max_px"] < 0.02  # test_fast_paths.LAYOUT_TOLERANCE_PX
    assert entry["compile"]["max_px"] < 1e-3  # aot_eager, as in test_fast_paths
    assert entry["bf16-mixed"]["mean_px"] < 1.0  # test_fast_paths.BF16_TOLERANCE (gwcnet_cpu)
    assert entry["bf16-mixed"]["mean_px"] > 0  # bfloat16 really ran
    losses = entry["icg_losses_bf16"]
    assert set(losses) == {"disp", "intra", "cross_soft", "cross_hard", "total"}
    for name, term in losses.items():
        assert term["dtype"] == "float32", name
        assert term["rel_diff"] < 0.02, (name, term)


def test_record_is_written_as_json_and_markdown(record):
    rec, tmp = record
    assert json.loads((tmp / "out" / "fast_check.json").read_text()) == rec
    text = (tmp / "fast_check.md").read_text()
    assert text.startswith("# Fast-path checks")
    block = markdown_block(rec)
    assert block in text
    compiled = rec["models"]["gwcnet_cpu"]["compile"]
    assert (
        f"| `gwcnet_cpu` | compile | {compiled['mean_px']:.4f} | {compiled['max_px']:.4f} |"
        in block
    )
    assert "ICG step under bf16-mixed against float32: disp float32" in block


def test_crops_are_the_test_batch_at_its_size():
    crops = motorcycle_crops(2, (128, 256), torch.device("cpu"))
    reference = make_motorcycle_batch()
    for key in ("left", "right", "disp", "valid"):
        assert torch.equal(crops[key], reference[key]), key
    four = motorcycle_crops(4, (256, 512), torch.device("cpu"))
    assert four["left"].shape == (4, 3, 256, 512) and four["disp"].shape == (4, 1, 256, 512)
    assert not torch.equal(four["left"][2], four["left"][3])


def test_compare_disparities_by_hand():
    plain = torch.zeros(1, 1, 2, 2)
    fast = torch.tensor([[[[0.5, -2.0], [0.0, 1.5]]]])
    assert compare_disparities(plain, fast) == {"mean_px": 1.0, "max_px": 2.0, "over_1px": 0.5}


def test_bad_options_are_named(tmp_path):
    with pytest.raises(ValueError, match="batch must be 1-4"):
        motorcycle_crops(5, (64, 128), torch.device("cpu"))
    with pytest.raises(ValueError, match="does not fit the Motorcycle pair"):
        motorcycle_crops(1, (600, 128), torch.device("cpu"))
    cfg = compose_config("fast_check", [*SMALL, "models=[nope]"], tmp_path)
    with pytest.raises(ValueError, match="unknown model 'nope'"):
        run_fast_check(cfg)
    cfg = compose_config("fast_check", [*SMALL, "paths_to_check=[fp8]", "icg=none"], tmp_path)
    with pytest.raises(ValueError, match="unknown fast path 'fp8'"):
        run_fast_check(cfg)
