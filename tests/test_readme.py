"""The documented commands are real: every ``python -m icg_lightning.<entry> ...`` line that
README, docs/*.md or a config's comments show composes against that entry's config and sets what
it says, every override written inline in README's and docs/*.md's prose names an option that
exists, and every ``make`` target README names is in the Makefile.

A renamed config option or group breaks these tests instead of leaving README wrong. Nothing is
run: composing is enough to find an option that does not exist (Hydra's configs are in struct
mode, so an unknown key is an error unless it is added with ``+``).
"""

from __future__ import annotations

import itertools
import re
import shlex
from pathlib import Path

import pytest
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override
from omegaconf import DictConfig, OmegaConf

from helpers import CONF_DIR, compose_config

REPO = CONF_DIR.parent
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
ENTRY_CONFIG = {"bench": "speed"}  # icg_lightning.bench runs icg_lightning.speed's main
ENTRIES = ("train", "eval", "predict", "export", "speed", "fast_check", "study", "teacher_cache")
OVERRIDE = re.compile(r"[+~]?[a-z_][\w./]*=\S+")

# Inline spans that look like overrides but are not command-line options: keyword arguments of
# Python calls the prose talks about (a checkpoint loaded with ``strict=True``, ...).
PYTHON_KEYWORDS = {"strict", "dynamo", "align_corners", "flush_logs_every_n_steps", "weights_only"}
# Short names the tables use for an option of one group (``resize=0.75`` in the cheaper
# teachers' table is ``teacher.resize=0.75``). Each must resolve to that group's option.
SHORT_NAMES = {
    "resize": "teacher",
    "matcher_precision": "teacher",
    "intra_target": "icg",
    "focal_normalize": "icg",
    "lambda_intra": "icg",
}


def _prose(path: Path) -> str:
    """The text outside fenced code blocks."""
    return re.sub(r"```.*?```", "", path.read_text(), flags=re.S)


def documented_commands() -> list[tuple[str, str]]:
    """``(where, command)`` for each ``python -m icg_lightning.X ...`` that README, docs/*.md and
    the configs' comments show: the lines of code blocks (comments cut off), inline spans (line
    breaks inside a span joined) and the configs' comment lines (``\\`` continuations joined)."""
    found = []

    def add(where: str, line: str) -> None:
        line = " ".join(line.split("  #")[0].split())
        if re.match(r"python -m icg_lightning\.\w", line) and (where, line) not in found:
            found.append((where, line))

    for path in DOCS:
        text = path.read_text()
        for block in re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S):
            for line in block.splitlines():
                add(path.name, line.strip())
        for span in re.findall(r"`([^`]+)`", _prose(path)):
            add(path.name, span)
    for path in sorted(CONF_DIR.rglob("*.yaml")):
        comments = [line.strip().lstrip("#").strip() for line in path.read_text().splitlines()]
        joined = "\n".join(comments).replace("\\\n", " ")
        for line in joined.splitlines():
            add(str(path.relative_to(CONF_DIR)), line)
    return found


COMMANDS = documented_commands()


def readme_commands() -> list[str]:
    return [command for where, command in COMMANDS if where == "README.md"]


def inline_overrides() -> list[str]:
    """Each inline span of README and docs/*.md made only of ``key=value`` tokens."""
    spans = []
    for path in DOCS:
        for span in re.findall(r"`([^`]+)`", _prose(path)):
            tokens = span.split()
            # ``feature_channels=net.feature_channels, feature_stride=...`` is a Python call's
            # argument list, not a command line.
            if tokens and all(OVERRIDE.fullmatch(t) and not t.endswith(",") for t in tokens):
                spans.append(" ".join(tokens))
    return sorted(set(spans))


def _compose(entry: str, overrides: list[str], root: Path) -> DictConfig:
    return compose_config(ENTRY_CONFIG.get(entry, entry), overrides, root, return_hydra_config=True)


def _alternatives(token: str) -> list[str]:
    """README's shorthand for several commands in one: ``[format=torchscript|onnx]`` (optional,
    one of), ``ablation_{baseline,intra}`` (brace expansion), ``…`` (any value)."""
    token = token.replace("…", "1")
    if token.startswith("[") and token.endswith("]"):
        key, values = token[1:-1].split("=", 1)
        return ["", *(f"{key}={v}" for v in values.split("|"))]
    braces = re.fullmatch(r"(.*)\{(.*)\}(.*)", token)
    if braces:
        return [braces[1] + v + braces[3] for v in braces[2].split(",")]
    return [token]


def _single_runs(tokens: list[str]) -> list[list[str]]:
    """The overrides of each job a (multirun) command line stands for."""
    jobs = []
    for combo in itertools.product(*map(_alternatives, tokens)):
        parsed = OverridesParser.create().parse_overrides([t for t in combo if t])
        per_override = [
            [f"{o.get_key_element()}={v}" for v in o.sweep_string_iterator()]
            if o.is_sweep_override()
            else [o.input_line]
            for o in parsed
        ]
        jobs.extend(list(job) for job in itertools.product(*per_override))
    return jobs


def _assert_applied(cfg: DictConfig, override: Override) -> None:
    """The composed config says what the override said."""
    key = override.key_or_group
    if (CONF_DIR / key).is_dir():  # a config group: the choice Hydra recorded
        if override.is_delete():
            assert key not in cfg, override.input_line
        else:
            assert cfg.hydra.runtime.choices[key] == override.value(), override.input_line
        return
    if override.is_delete():
        assert OmegaConf.select(cfg, key, default="<absent>") == "<absent>", override.input_line
        return
    value = OmegaConf.select(cfg, key, throw_on_missing=False)
    if isinstance(value, DictConfig) or OmegaConf.is_list(value):
        value = OmegaConf.to_container(value)
    assert value == override.value(), (override.input_line, value)


@pytest.mark.parametrize(("where", "command"), COMMANDS, ids=[f"{w}: {c}" for w, c in COMMANDS])
def test_documented_command_composes_and_sets_what_it_says(tmp_path, where, command):
    # ``<run>`` in a path is a placeholder; Hydra's grammar does not take ``<``.
    text = command.replace("<the killed run's folder>", "RUN_DIR")
    tokens = shlex.split(re.sub(r"(?<=/)<[^>=]*>(?=/)", "RUN", text))
    entry = tokens[2].removeprefix("icg_lightning.")
    assert entry in ENTRIES or entry in ENTRY_CONFIG, (where, command)
    # ``model=gwcnet_g ...`` (more options elided) and ``model=<name>`` (a placeholder for an
    # option) say nothing to check.
    args = [t for t in tokens[3:] if "=" in t and not re.search(r"=<[^>]*>$", t)]
    for job in _single_runs(args):
        cfg = _compose(entry, job, tmp_path)
        for override in OverridesParser.create().parse_overrides(job):
            _assert_applied(cfg, override)


def test_readme_shows_every_entry_point():
    shown = {c.split()[2].removeprefix("icg_lightning.") for c in readme_commands()}
    assert shown >= set(ENTRIES) - {"speed"} | {"bench"}


@pytest.mark.parametrize("span", inline_overrides())
def test_inline_override_names_a_real_option(tmp_path, span):
    """Composes against some entry's config, with some option of the group its key names; a
    table's short name must be its group's option; a Python keyword argument is left alone."""
    tokens = span.split()
    keys = [t.lstrip("+~").split("=", 1)[0] for t in tokens]
    if all(k in PYTHON_KEYWORDS for k in keys):
        return
    tokens = [f"{SHORT_NAMES[k]}.{t}" if k in SHORT_NAMES else t for k, t in zip(keys, tokens)]
    # ``teacher.superglue_weights=...`` is an option of one teacher: try each of the group's.
    groups = {k.split(".")[0] for k in keys if (CONF_DIR / k.split(".")[0]).is_dir()}
    contexts = [[]] + [
        [f"{group}={p.stem}"] for group in sorted(groups) for p in (CONF_DIR / group).glob("*.yaml")
    ]
    errors = {}
    for job in _single_runs(tokens):
        for entry, context in itertools.product(ENTRIES, contexts):
            try:
                _compose(entry, context + job, tmp_path)
                break
            except Exception as error:  # noqa: BLE001 - collected and reported below
                errors[entry] = f"{type(error).__name__}: {error}"
        else:
            raise AssertionError(f"{span!r} ({job}) composes against no entry: {errors}")


def test_short_names_are_not_options_of_another_group(tmp_path):
    """A short name of the tables is unambiguous: no other group of ``train`` has that key."""
    cfg = _compose("train", ["teacher=aliked_lightglue", "icg=full"], tmp_path)
    for name, group in SHORT_NAMES.items():
        owners = [
            g for g in ("model", "teacher", "icg", "data", "optim", "trainer") if name in cfg[g]
        ]
        assert owners == [group], (name, owners)


def test_readme_make_targets_exist():
    makefile = (REPO / "Makefile").read_text()
    targets = set(re.findall(r"^([a-z][\w-]*):", makefile, flags=re.M))
    text = (REPO / "README.md").read_text()
    named = set(re.findall(r"(?:^|`)make ([a-z][\w-]*)", text, flags=re.M))
    assert named, "README names no make target"
    assert named <= targets, named - targets
