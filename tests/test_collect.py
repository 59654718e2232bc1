import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from collect import collect, markdown_table


def _job(root, num, overrides, results):
    job = root / str(num)
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    (job / "results.json").write_text(json.dumps(results))


def test_sweep_becomes_a_table(tmp_path):
    _job(tmp_path, 0, ["+experiment=ablation_full", "icg=none"], {"data": {"test/epe": 0.765}})
    _job(tmp_path, 1, ["+experiment=ablation_full", "icg=full"], {"data": {"test/epe": 0.597}})
    rows = collect(tmp_path)
    assert [r["test/epe"] for r in rows] == [0.765, 0.597]
    table = markdown_table(rows, ["test/epe"])
    assert table.splitlines()[2] == "| 0 | icg=none | data | 0.765 |"
    assert table.splitlines()[3] == "| 1 | icg=full | data | 0.597 |"


def test_not_a_sweep_folder_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="results.json"):
        collect(tmp_path)


def _paper_job(root, num, choices, overrides, results):
    _job(root, num, overrides, results)
    runtime = {"hydra": {"runtime": {"choices": choices}}}
    (root / str(num) / ".hydra" / "hydra.yaml").write_text(json.dumps(runtime))  # JSON is YAML


def test_paper_values_stand_beside_ours(tmp_path):
    sceneflow = {
        "data": "sceneflow",
        "model": "gwcnet_gc",
        "icg": "full",
        "experiment": "ablation_full",
        "teacher": "superpoint_superglue",
    }
    ours = {"test/epe": 0.700, "test/bad3": 3.10, "test_noc/epe": 0.400, "test_occ/epe": 2.50}
    _paper_job(
        tmp_path, 0, sceneflow, ["+experiment=ablation_full", "icg=none"], {"sceneflow": ours}
    )
    _paper_job(
        tmp_path, 1, sceneflow, ["+experiment=ablation_full", "icg=intra_soft"], {"sceneflow": ours}
    )
    intra = dict(sceneflow, icg="intra", experiment="decoder_intra")
    _paper_job(
        tmp_path, 2, intra, ["+experiment=decoder_intra", "icg.intra_layers=4"], {"sceneflow": ours}
    )
    _paper_job(
        tmp_path, 3, sceneflow, ["icg.lambda_intra=10"], {"sceneflow": ours}
    )  # not the paper's
    synthetic = dict(sceneflow, data="synthetic")
    _paper_job(tmp_path, 4, synthetic, ["icg=none"], {"synthetic": ours})
    # not the paper's either: another network, another teacher, another recipe
    _paper_job(tmp_path, 5, dict(sceneflow, model="gwcnet_cpu"), [], {"sceneflow": ours})
    _paper_job(tmp_path, 6, dict(sceneflow, teacher="aliked_lightglue"), [], {"sceneflow": ours})
    _paper_job(tmp_path, 7, sceneflow, ["trainer.max_epochs=4"], {"sceneflow": ours})
    # the paper's, where the data are and how many GPUs share the batch say nothing of it
    where = ["data.root=/d", "trainer.devices=8", "data.batch_size=2", "icg=none"]
    _paper_job(tmp_path, 8, dict(sceneflow, teacher="none"), where, {"sceneflow": ours})
    rows = collect(tmp_path)
    assert [r["paper"] for r in rows[5:8]] == [None, None, None]
    assert rows[8]["paper"][0] == "Table 4, gwcnet none / Table 6"
    assert rows[0]["paper"][0] == "Table 4, gwcnet none / Table 6"
    assert rows[1]["paper"] == (
        "Table 4, gwcnet intra_soft",
        {"test/epe": 0.608, "test/bad3": 2.56},
    )
    assert rows[2]["paper"][0] == "Table 7, intra 4 layers"
    assert rows[3]["paper"] is None and rows[4]["paper"] is None
    table = markdown_table(rows, ["test/epe", "test_occ/epe"]).splitlines()
    assert table[0] == (
        "| job | overrides | benchmark | test/epe | test_occ/epe | paper test/epe | Δ test/epe "
        "| paper test_occ/epe | Δ test_occ/epe | paper row |"
    )
    # 0.700 - 0.765 and 2.50 - 2.58 (Table 6, GwcNet baseline)
    assert table[2].endswith("| 0.765 | -0.065 | 2.580 | -0.080 | Table 4, gwcnet none / Table 6 |")
    assert table[4].endswith("| 0.623 | +0.077 |  |  | Table 7, intra 4 layers |")
    assert table[6].endswith("|  |  |  |  |  |")


GWCNET_FULL = {
    "data": "sceneflow",
    "model": "gwcnet_gc",
    "icg": "full",
    "experiment": "ablation_full",
    "teacher": "superpoint_superglue",
}


@pytest.mark.parametrize(
    ("choices", "overrides"),
    [  # each changes the recipe (a review found them all labelled as paper rows)
        ({}, ["+experiment=ablation_full", "optim=cpu_default"]),
        ({}, ["+experiment=ablation_full", "trainer=cpu"]),
        ({"experiment": "sceneflow_igev"}, ["+experiment=sceneflow_igev", "model=gwcnet_gc"]),
        ({"model": "igev_stereo", "experiment": "sceneflow_igev"}, ["data=sceneflow"]),
        ({}, ["+experiment=ablation_full", "protocol.min_valid_share=0"]),
        ({}, ["+experiment=ablation_full", "init_from=/x.ckpt", "test_weights=last"]),
        ({}, ["+experiment=ablation_full", "trainer.devices=8"]),  # 8 x 16 pairs a step
        ({"experiment": None}, ["data=sceneflow", "model=gwcnet_gc", "icg=full"]),
        ({"experiment": "decoder_cross"}, ["+experiment=decoder_cross", "icg.intra_layers=1"]),
        ({"experiment": "decoder_intra", "icg": "intra"}, ["icg.cross_layers=2"]),
    ],
)
def test_a_recipe_change_is_not_a_paper_row(tmp_path, choices, overrides):
    choices = {k: v for k, v in {**GWCNET_FULL, **choices}.items() if v is not None}
    _paper_job(tmp_path, 0, choices, overrides, {"sceneflow": {"test/epe": 0.6}})
    assert collect(tmp_path)[0]["paper"] is None


@pytest.mark.parametrize(
    ("batch", "devices", "nodes", "precision", "row"),
    [
        (4, 4, 1, "32-true", "Table 4, gwcnet full / Table 6"),  # trainer=ddp, 16 in all
        (2, 4, 2, "32-true", "Table 4, gwcnet full / Table 6"),  # trainer=ddp_multinode
        (16, 4, 1, "32-true", None),  # 64 pairs a step: what trainer=ddp alone gives
        (4, 4, 1, "bf16-mixed", None),
    ],
)
def test_the_total_batch_and_precision_come_from_the_job_s_config(
    tmp_path, batch, devices, nodes, precision, row
):
    _paper_job(
        tmp_path,
        0,
        GWCNET_FULL,
        [
            "+experiment=ablation_full",
            "trainer=ddp",
            f"data.batch_size={batch}",
            "hydra/launcher=slurm",
        ],
        {"sceneflow": {}},
    )
    config = {
        "data": {"batch_size": batch},
        "trainer": {"devices": devices, "num_nodes": nodes, "precision": precision},
    }
    (tmp_path / "0" / ".hydra" / "config.yaml").write_text(json.dumps(config))
    paper = collect(tmp_path)[0]["paper"]
    assert (paper[0] if paper else None) == row


def test_a_resumed_job_is_read_from_its_first_sitting(tmp_path):
    """Hydra writes ``.hydra/`` again at every launch: a resumed (or refused) sitting's command
    replaced the job's own, and the job lost its paper row (review, 2026-12-22)."""
    sceneflow = {"data": "sceneflow", "model": "gwcnet_gc", "icg": "full",
                 "experiment": "ablation_full", "teacher": "superpoint_superglue"}  # fmt: skip
    ours = {"test/epe": 0.700}
    launched = ["+experiment=ablation_full", "icg=none"]
    # the job as a later sitting left it: .hydra/ holds the resume's command
    _paper_job(tmp_path, 0, sceneflow, [*launched, "ckpt_path=last", "trainer.max_epochs=-1"],
               {"sceneflow": ours})  # fmt: skip
    job = tmp_path / "0"
    (job / "run_info.sitting0.json").write_text(json.dumps({"overrides": launched}))
    (job / "run_info.json").write_text(json.dumps({"overrides": [*launched, "ckpt_path=last"]}))
    (row,) = collect(tmp_path)
    assert row["overrides"] == launched
    assert row["paper"][0] == "Table 4, gwcnet none / Table 6"
    # one sitting: its run_info; ckpt_path alone says nothing of the recipe
    (job / "run_info.sitting0.json").unlink()
    (row,) = collect(tmp_path)
    assert row["overrides"] == [*launched, "ckpt_path=last"]
    assert row["paper"][0] == "Table 4, gwcnet none / Table 6"
