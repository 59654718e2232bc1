"""Rebuild the bare network from a training checkpoint or an exported weights file.

Two formats are read:

* a Lightning checkpoint written by ``train``: ``state_dict`` holds ``net.*`` (and the ICG heads'
  ``icg.*``, ignored here), ``model_config`` the resolved ``cfg.model``;
* an exported file written by ``export``: ``state_dict`` is the bare network's own state dict,
  ``model_config`` the same config.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from icg_lightning.utils import user_error

__all__ = [
    "CheckpointError",
    "load_checkpoint",
    "network_state_dict",
    "build_network",
    "build_icg_heads",
    "instantiate_for_weights",
    "load_network_weights",
    "INIT_ONLY_OPTIONS",
]

# Options of ``cfg.model`` that only initialise a network trained from scratch (IGEV's ImageNet
# backbone file). A network rebuilt to receive a checkpoint's weights does not need them, and
# the file a run was trained with is often gone where its checkpoint is used.
INIT_ONLY_OPTIONS = ("backbone_weights",)


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or not one of this project's. Names the file."""


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a training checkpoint or an exported network file (CPU tensors).

    Raises:
        CheckpointError: the file is missing, cannot be unpickled (truncated, corrupt, not a
            torch file), or holds no ``state_dict``; the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:  # torch raises many types for a corrupt file
        raise CheckpointError(
            f"cannot read checkpoint {path}: {type(error).__name__}: {error} (the file is "
            f"truncated or corrupt: use another checkpoint, e.g. the run's last.ckpt)"
        ) from error
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointError(
            f"{path} is neither a training checkpoint nor an exported network file"
        )
    return ckpt


#: ``kind`` of the files ``export`` writes: the bare network's weights and its ``model_config``.
EXPORTED_KIND = "network"


def network_state_dict(ckpt: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The bare network's weights: ``net.*`` of a training checkpoint, or the whole exported dict.

    ``export`` marks its files (``kind: network``, :data:`EXPORTED_KIND`): their keys are the
    network's own even when a submodule is called ``net``, whose keys lost every other one when
    any ``net.`` key meant a training checkpoint. Otherwise a training checkpoint is told by
    Lightning's own keys, or (files written by hand, exports from before the mark) by every key
    being the module's, ``net.*`` or ``icg.*``.
    """
    state = ckpt["state_dict"]
    if ckpt.get("kind") == EXPORTED_KIND:
        return dict(state)
    lightning = "pytorch-lightning_version" in ckpt or "global_step" in ckpt
    if lightning or (state and all(str(k).startswith(("net.", "icg.")) for k in state)):
        return {k[len("net.") :]: v for k, v in state.items() if k.startswith("net.")}
    return dict(state)


def _load_error(error: RuntimeError) -> str:
    """torch's ``load_state_dict`` error in one line: its first line is only the header
    ("Error(s) in loading state_dict for X:"); the missing, unexpected or misshapen keys follow."""
    message = " ".join(str(error).split())
    return message if len(message) <= 400 else message[:400] + " ..."


@contextmanager
def _no_random_init_warning():
    """Drop IGEV's "starts from random weights" warning: untrue here, trained weights follow."""
    logger = logging.getLogger("icg_lightning.models.igev.network")

    def drop(record: logging.LogRecord) -> bool:
        return "no backbone_weights given" not in record.getMessage()

    logger.addFilter(drop)
    try:
        yield
    finally:
        logger.removeFilter(drop)


def instantiate_for_weights(model_cfg: DictConfig | dict) -> nn.Module:
    """The network of ``model_cfg``, built to receive trained weights: its
    :data:`INIT_ONLY_OPTIONS` are set to ``None`` (a checkpoint of the IGEV recipe names an
    ImageNet file that need not exist where the checkpoint is read)."""
    cfg = OmegaConf.create(
        OmegaConf.to_container(model_cfg, resolve=True)
        if isinstance(model_cfg, DictConfig)
        else model_cfg
    )
    for option in INIT_ONLY_OPTIONS:
        if cfg.get(option) is not None:
            cfg[option] = None
    with _no_random_init_warning():
        return hydra.utils.instantiate(cfg)


def build_network(ckpt: dict[str, Any], model_cfg: DictConfig | dict | None = None) -> nn.Module:
    """Instantiate the network from ``model_cfg`` (or the checkpoint's) and load it strictly;
    options that only initialise (:data:`INIT_ONLY_OPTIONS`) are ignored."""
    if model_cfg is None:
        model_cfg = ckpt.get("model_config")
        if model_cfg is None:
            raise ValueError(
                "the checkpoint holds no model_config: give the architecture with model=NAME"
            )
    net = instantiate_for_weights(model_cfg)
    load_network_weights(net, ckpt)
    return net.eval()


def load_network_weights(net: nn.Module, ckpt: dict[str, Any]) -> None:
    """Load ``ckpt``'s network weights into ``net`` strictly; :class:`CheckpointError` in one
    line when they are another model's."""
    try:
        net.load_state_dict(network_state_dict(ckpt), strict=True)
    except RuntimeError as error:
        raise CheckpointError(
            f"the checkpoint's weights do not fit {type(net).__name__}: {_load_error(error)} (a "
            f"checkpoint of another model? give its architecture with model=NAME)"
        ) from error


# Names of the heads' code before a rename, as checkpoints written earlier hold them.
_RENAMED_TARGETS = {"icg_lightning.icg.ICG": "icg_lightning.icg.ICGHeads"}
_RENAMED_KEY_PARTS = {".qkv_q.": ".to_q.", ".qkv_kv.": ".to_kv."}


def renamed_key(key: str) -> str:
    """A heads' state-dict key (without ``icg.``) under the names the code uses now."""
    for old, new in _RENAMED_KEY_PARTS.items():
        key = key.replace(old, new)
    return key


def heads_state_dict(state: Mapping[str, Any]) -> dict[str, Any]:
    """The ICG heads' entries of a training checkpoint's ``state_dict``: ``icg.*`` without the
    prefix, under the names the code uses now (:func:`renamed_key`)."""
    return {renamed_key(k[len("icg.") :]): v for k, v in state.items() if str(k).startswith("icg.")}


def _run_config(ckpt_path: Path | None) -> DictConfig | None:
    """The config of the run that wrote ``ckpt_path``: its ``config_resolved.yaml`` or
    ``.hydra/config.yaml``, found in the checkpoint's folder or up to three folders above
    (``<run>/checkpoints/last.ckpt``, ``<run>/csv/checkpoints/...``)."""
    if ckpt_path is None:
        return None
    for folder in list(Path(ckpt_path).resolve().parents)[:4]:
        for name in ("config_resolved.yaml", ".hydra/config.yaml"):
            if (folder / name).is_file():
                return OmegaConf.load(folder / name)
    return None


def build_icg_heads(
    ckpt: dict[str, Any], net: nn.Module, ckpt_path: str | Path | None = None
) -> tuple[nn.Module | None, nn.Module | None, str]:
    """The trained ICG heads and the teacher of a training checkpoint, to draw what they learned.

    Inference never needs them; ``eval`` uses them for its pictures. The heads' and teacher's
    configs come from the checkpoint (``icg_config`` / ``teacher_config``, written by ``train``)
    or, for a checkpoint written before those keys existed, from its run folder's config. The
    heads' weights are the checkpoint's ``icg.*``, loaded strictly.

    Returns:
        ``(icg, teacher, "")``, or ``(None, None, why)`` when the checkpoint has no ICG heads
        (an ``icg=none`` run, an exported network), their configs cannot be found, or the
        teacher cannot be built (its weight files are not at the paths training used: they
        are only needed for these pictures).
    """
    state = heads_state_dict(ckpt["state_dict"])
    if not state:
        return None, None, "the checkpoint holds no ICG heads (icg=none, or an exported network)"
    icg_cfg, teacher_cfg = ckpt.get("icg_config"), ckpt.get("teacher_config")
    if icg_cfg is None or teacher_cfg is None:
        run_cfg = _run_config(Path(ckpt_path) if ckpt_path is not None else None)
        if run_cfg is None or run_cfg.get("icg") is None or run_cfg.get("teacher") is None:
            return None, None, "no icg / teacher config in the checkpoint or its run folder"
        icg_cfg = OmegaConf.to_container(run_cfg.icg, resolve=True)
        teacher_cfg = OmegaConf.to_container(run_cfg.teacher, resolve=True)
    icg_cfg = dict(icg_cfg)
    icg_cfg["_target_"] = _RENAMED_TARGETS.get(icg_cfg["_target_"], icg_cfg["_target_"])
    icg = hydra.utils.instantiate(OmegaConf.create(icg_cfg))
    if not isinstance(icg, nn.Module):  # a partial waiting for the network's feature shape
        icg = icg(feature_channels=net.feature_channels, feature_stride=net.feature_stride)
    try:
        icg.load_state_dict(state, strict=True)
    except RuntimeError as error:
        raise CheckpointError(
            f"the checkpoint's ICG heads do not fit their config: {_load_error(error)}"
        ) from error
    try:
        teacher = hydra.utils.instantiate(OmegaConf.create(teacher_cfg))
    except Exception as error:
        cause = user_error(error)
        if cause is None:
            raise
        message = " ".join(str(cause).split())
        return None, None, f"the checkpoint's teacher cannot be built here ({message})"
    return icg.eval(), teacher, ""
