"""The package's shape as rules: which module may import which."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import yaml

import icg_lightning

PACKAGE = Path(icg_lightning.__file__).parent
LEAVES = ("models", "teachers", "icg")


def _imported_packages(path: Path) -> set[str]:
    """The first-level subpackages of icg_lightning that the module at ``path`` imports."""
    package = ["icg_lightning", *path.relative_to(PACKAGE).parts[:-1]]
    modules: list[list[str]] = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            modules += [alias.name.split(".") for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            if node.module:
                modules.append([*base, *node.module.split(".")])
            else:  # `from .. import models`: each name is a module
                modules += [[*base, alias.name] for alias in node.names]
    return {m[1] for m in modules if len(m) > 1 and m[0] == "icg_lightning"}


@pytest.mark.parametrize("leaf", LEAVES)
def test_networks_teachers_and_heads_do_not_import_each_other(leaf):
    for path in sorted((PACKAGE / leaf).rglob("*.py")):
        others = _imported_packages(path) & (set(LEAVES) - {leaf})
        assert not others, f"{path.relative_to(PACKAGE)} imports {sorted(others)}"


def test_the_rule_sees_relative_and_absolute_imports(tmp_path, monkeypatch):
    fake = PACKAGE / "icg" / "_probe_for_layout_test.py"  # never written: parsed from memory
    source = "from ..models import unary_features\nimport icg_lightning.teachers.base\n"
    monkeypatch.setattr(Path, "read_text", lambda self: source if self == fake else "")
    assert _imported_packages(fake) == {"models", "teachers"}


def test_pre_commit_runs_what_make_lint_runs():
    repo = PACKAGE.parents[1]
    makefile = (repo / "Makefile").read_text().split("\nlint:", 1)[1].split("\n\n", 1)[0]
    lint = [line.strip().replace("$(PY)", ".venv/bin/python") for line in makefile.splitlines()[1:]]
    hooks = yaml.safe_load((repo / ".pre-commit-config.yaml").read_text())["repos"][0]["hooks"]
    assert [hook["entry"] for hook in hooks] == lint
