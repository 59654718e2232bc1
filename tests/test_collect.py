import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from collect import collect, markdown_table  # noqa: E402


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
