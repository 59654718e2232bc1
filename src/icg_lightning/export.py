"""Export the bare network of a training checkpoint (ICG heads and teacher never included).

    python -m icg_lightning.export ckpt_path=PATH                      # format=weights (default)
    python -m icg_lightning.export ckpt_path=PATH format=torchscript   # traced TorchScript
    python -m icg_lightning.export ckpt_path=PATH format=onnx          # needs pip install .[export]

``weights`` writes ``state_dict`` (the baseline's own keys), ``model_config`` and ``kind:
network`` (what tells it from a training checkpoint); it loads with
``strict=True`` into the network built from that config, which has the baseline's parameter count.

``torchscript`` and ``onnx`` write a graph of :class:`ExportedStereo`: the network in eval mode
behind the evaluation's test-time padding. It takes ``left, right`` ``float32 [B,3,H,W]`` RGB in
``[0,1]`` (the network normalises them itself, as in PyTorch) and returns the left disparity
``float32 [B,1,H,W]`` in pixels, what ``StereoLitModule.predict_disparity`` returns: the inputs are
padded (replicate, top and right) to a multiple of ``pad_multiple`` inside the graph and the
prediction is cropped back. Batch, ``H`` and ``W`` are dynamic in both formats: the graph is
traced on one example (``input_size``), and the sizes it reads are recorded as operations, not as
constants (``tests/test_export.py`` runs each export at a second size, and at a width below
``max_disp``). The number of IGEV-Stereo's GRU iterations (``valid_iters``) is fixed at export
time. The cost-volume loops of GwcNet / IGEV unroll all ``max_disp/4`` slices whatever the
example's width, each written without the width in its indices
(:mod:`icg_lightning.models.blocks.cost_volume`), so an image narrower than ``max_disp`` runs too.

After writing, the file is run on the Middlebury Motorcycle pair (scikit-image's copy, centre
cropped or resized to ``input_size``) and compared with the PyTorch network: the command prints
``max |export - pytorch| = X px`` and fails when ``X`` exceeds ``tolerance``.

Measured at the default ``input_size`` (500x741, the graph pads to 512x768), 1 CPU thread, max
``|export - pytorch|``: TorchScript 0 px for every model; ONNX (onnxruntime 1.32) 3.3e-4 px for a
trained GwcNet-cpu, 0.035 / 0.015 px for GwcNet-g / -gc, 1.3e-4 px for IGEV-Stereo (32 GRU
iterations), 5.7e-5 px for IGEV-cpu (the last four random weights with BatchNorm statistics
recalibrated on the pair), 6.9e-5 px for a trained TinyStereo. A random network with its
initial BatchNorm statistics is no test: GwcNet-gc's costs then reach 1e11 and its soft-argmin
is an argmax that float rounding flips (68 px).

Why tracing and the TorchScript-based ONNX exporter (``dynamo=False``):

* ``torch.jit.script`` refuses both baselines (``Hourglass3d`` indexes a shape tuple it cannot
  type, the models return dicts of lists); tracing needs no model change.
* The dynamo exporter (``dynamo=True``, PyTorch's default) needs ``onnxscript`` as a further
  dependency. Tried on ``gwcnet_cpu`` at 64x128 (torch 2.13, onnxscript 0.7.2): a static export
  took 13 s, explicit dynamic ``Dim`` s failed in ``torch.export`` (``Invalid ranges``), and
  ``Dim.AUTO`` worked but took 67 s; the TorchScript-based exporter writes the same dynamic-size
  graph in 2.5 s. Both TorchScript and this exporter are deprecated in recent PyTorch (they still
  work in 2.13); the numerical check after every export says whether a newer release still does.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
import torch.nn.functional as F
from omegaconf import DictConfig, OmegaConf
from torch import Tensor, nn

from icg_lightning.checkpoints import EXPORTED_KIND, build_network, load_checkpoint
from icg_lightning.utils import entry_point, tune_cpu

log = logging.getLogger(__name__)

__all__ = [
    "FORMATS",
    "DEFAULT_FILENAMES",
    "ExportError",
    "ExportedStereo",
    "export",
    "export_from_config",
    "export_module",
    "export_network",
    "motorcycle_pair",
    "run_exported",
]

FORMATS = ("weights", "torchscript", "onnx")
# the file each format writes into the run folder when no `output` is given
DEFAULT_FILENAMES = {"weights": "net.pt", "torchscript": "net.torchscript.pt", "onnx": "net.onnx"}
ONNX_MISSING = (
    "format=onnx needs the optional `export` extra (onnx, onnxruntime): "
    "pip install '.[export]'  (or: pip install onnx onnxruntime)"
)


class ExportError(ValueError):
    """A network cannot be exported in a format, or its export disagrees with PyTorch."""


def export_network(ckpt_path: str | Path, output: str | Path) -> Path:
    """Write the bare network of ``ckpt_path`` to ``output``; returns the path."""
    ckpt = load_checkpoint(ckpt_path)
    net = build_network(ckpt)
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    exported = {"state_dict": net.state_dict(), "model_config": ckpt["model_config"]}
    exported["kind"] = EXPORTED_KIND  # what tells the file from a training checkpoint
    torch.save(exported, output)
    n_params = sum(p.numel() for p in net.parameters())
    log.info("exported %s (%d parameters) to %s", type(net).__name__, n_params, output)
    return output


class ExportedStereo(nn.Module):
    """The network as the exported graph runs it: pad, ``net(left, right)["disp"]``, crop.

    The padding is computed from the input's size inside ``forward`` (``H % m`` on the traced
    size, not a Python constant), so the traced graph pads any size correctly; it is the padding of
    :func:`icg_lightning.padding.pad_to_multiple` (replicate, top and right).

    Args:
        net: a network of the model contract, put in eval mode.
        pad_multiple: ``m``; the network sees ``H, W`` rounded up to multiples of ``m``.

    Shapes:
        ``left, right [B,3,H,W]`` in ``[0,1]`` -> disparity ``[B,1,H,W]`` in pixels.
    """

    def __init__(self, net: nn.Module, pad_multiple: int = 32) -> None:
        super().__init__()
        if pad_multiple < 1:
            raise ValueError(f"pad_multiple must be >= 1, got {pad_multiple}")
        self.net = net.eval()
        self.pad_multiple = int(pad_multiple)

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        m = self.pad_multiple
        pad_h = (m - left.shape[-2] % m) % m
        pad_w = (m - left.shape[-1] % m) % m
        pads = (0, pad_w, pad_h, 0)  # F.pad order: left, right, top, bottom
        left = F.pad(left, pads, mode="replicate")
        right = F.pad(right, pads, mode="replicate")
        disp = self.net(left, right)["disp"]
        return disp[..., pad_h:, : disp.shape[-1] - pad_w]


def motorcycle_pair(size: Sequence[int] | None = None) -> tuple[Tensor, Tensor]:
    """The Middlebury 2014 Motorcycle pair (scikit-image's copy, 500x741) at ``size``.

    Args:
        size: ``(H, W)``; ``None`` keeps 500x741. A size that fits is a centre crop (real pixels,
            real disparities); a larger one is a bilinear resize of the whole pair.

    Returns:
        ``(left, right)``, each ``float32 [1,3,H,W]`` RGB in ``[0,1]``.
    """
    from icg_lightning.data.motorcycle import MotorcycleDataset

    sample = MotorcycleDataset()[0]
    left, right = sample["left"][None], sample["right"][None]
    if size is None:
        return left, right
    h, w = (int(s) for s in size)
    h0, w0 = left.shape[-2:]
    if h <= h0 and w <= w0:
        top, lft = (h0 - h) // 2, (w0 - w) // 2
        return left[..., top : top + h, lft : lft + w], right[..., top : top + h, lft : lft + w]
    resize = lambda x: F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False)  # noqa: E731
    return resize(left), resize(right)


def _require_onnx() -> tuple[Any, Any]:
    """``(onnx, onnxruntime)``, or an :class:`ExportError` saying how to install them."""
    try:
        import onnx
        import onnxruntime
    except ImportError as error:
        raise ExportError(ONNX_MISSING) from error
    return onnx, onnxruntime


@contextlib.contextmanager
def _quiet_export_warnings() -> Iterator[None]:
    """Silence what tracing says about every shape check it turns into a constant.

    ``TracerWarning`` s come from the networks' input checks (``H % 16`` and the like), which
    the padding in :class:`ExportedStereo` always satisfies; TorchScript's and the legacy ONNX
    exporter's deprecation notices are stated once in the log. The numerical check after the
    export is the real test of the graph.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=FutureWarning)
        warnings.filterwarnings("ignore", category=UserWarning, module=r"torch\.onnx")
        yield


def _to_log_file(message: str) -> None:
    """Write ``message`` to the run's log file only (the console has it from ``print``)."""
    record = log.makeRecord(log.name, logging.INFO, __file__, 0, message, None, None)
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler):
            handler.handle(record)


def _write_torchscript(
    module: ExportedStereo, example: tuple[Tensor, Tensor], output: Path, meta: dict
) -> None:
    traced = torch.jit.trace(module, example, check_trace=False)
    # the model config and the I/O convention travel inside the archive (torch.jit.load(...,
    # _extra_files={"export.json": ""}) reads them back)
    torch.jit.save(traced, str(output), _extra_files={"export.json": json.dumps(meta)})


def _write_onnx(
    module: ExportedStereo, example: tuple[Tensor, Tensor], output: Path, meta: dict, opset: int
) -> None:
    onnx, _ = _require_onnx()
    axes = {0: "batch", 2: "height", 3: "width"}
    torch.onnx.export(
        module,
        example,
        str(output),
        dynamo=False,  # see the module docstring: no onnxscript, dynamic H/W in seconds
        input_names=["left", "right"],
        output_names=["disp"],
        dynamic_axes={"left": axes, "right": axes, "disp": axes},
        opset_version=opset,
        do_constant_folding=True,
    )
    model = onnx.load(str(output))
    onnx.checker.check_model(model)
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value)
    onnx.save(model, str(output))


def run_exported(path: str | Path, fmt: str, left: Tensor, right: Tensor) -> Tensor:
    """Run an exported file on one pair; ``[B,1,H,W]`` disparity as a CPU tensor.

    Args:
        path: a file written by :func:`export` with ``format=fmt``.
        fmt: ``"torchscript"`` or ``"onnx"`` (``onnxruntime``'s CPU provider).
        left, right: ``float32 [B,3,H,W]`` in ``[0,1]``.
    """
    if fmt == "torchscript":
        with _quiet_export_warnings(), torch.no_grad():
            graph = torch.jit.load(str(path), map_location="cpu").eval()
            return graph(left, right)
    if fmt == "onnx":
        _, ort = _require_onnx()
        options = ort.SessionOptions()
        options.intra_op_num_threads = torch.get_num_threads()  # the same cores PyTorch uses
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        feed = {"left": left.numpy(), "right": right.numpy()}
        return torch.from_numpy(np.asarray(session.run(None, feed)[0]))
    raise ValueError(f"run_exported reads torchscript or onnx files, got format={fmt!r}")


def export_module(
    net: nn.Module,
    output: str | Path,
    fmt: str,
    input_size: Sequence[int] = (500, 741),
    pad_multiple: int = 32,
    opset: int = 17,
    check: bool = True,
    tolerance: float = 0.1,
    model_config: dict | None = None,
) -> dict[str, Any]:
    """Write ``net`` as a TorchScript or ONNX graph of :class:`ExportedStereo`; check it.

    Args:
        net: a network of the model contract (``max_disp``, ``net(left, right)["disp"]``).
        output: the file to write.
        fmt: ``"torchscript"`` or ``"onnx"``.
        input_size: ``(H, W)`` of the Motorcycle pair the graph is traced with and checked on.
        pad_multiple: in-graph padding multiple (32, the evaluation's).
        opset: ONNX opset (IGEV's ``grid_sample`` needs >= 16).
        check: run the written file on the pair and compare with ``net``.
        tolerance: largest accepted ``max |export - pytorch|`` in pixels.
        model_config: stored in the file's metadata (``export.json`` / ONNX ``metadata_props``).

    Returns:
        ``{"path", "format", "parameters", "max_abs_diff", "mean_abs_diff" (px; None without a
        check), "input_size"}``.

    Raises:
        ExportError: missing onnx extra, too narrow an ``input_size``, a network that cannot be
            traced / exported (one line: the exporter's first line), a check above ``tolerance``.
    """
    if fmt not in ("torchscript", "onnx"):
        raise ExportError(f"export_module writes torchscript or onnx, got format={fmt!r}")
    if fmt == "onnx":
        _require_onnx()  # before the (slow) trace
    if len(input_size) != 2 or min(int(s) for s in input_size) < 1:
        raise ExportError(f"input_size must be [H, W] with H, W >= 1, got {list(input_size)}")
    h, w = (int(s) for s in input_size)
    output = Path(output)
    name = type(net).__name__
    module = ExportedStereo(net, pad_multiple).eval()
    n_params = sum(p.numel() for p in net.parameters())
    example = motorcycle_pair((h, w))
    meta = {
        "model_config": model_config,
        "network": name,
        "parameters": n_params,
        "inputs": "left, right: float32 [B,3,H,W] RGB in [0,1]; any B, H, W",
        "output": "disp: float32 [B,1,H,W], left disparity in pixels",
        "pad_multiple": pad_multiple,
        "traced_size": [h, w],
    }
    output.parent.mkdir(parents=True, exist_ok=True)
    log.info(
        "exporting %s (%d parameters) as %s, traced on the Motorcycle pair at %dx%d "
        "(TorchScript and the TorchScript-based ONNX exporter are deprecated in recent PyTorch; "
        "the check below verifies the result)",
        name, n_params, fmt, h, w,
    )  # fmt: skip
    start = time.perf_counter()
    try:
        with _quiet_export_warnings(), torch.no_grad():
            if fmt == "torchscript":
                _write_torchscript(module, example, output, meta)
            else:
                _write_onnx(module, example, output, meta, opset)
    except ExportError:
        raise
    except Exception as error:  # tracing / exporting raise many types: all become one line
        first = (str(error).strip().splitlines() or [""])[0]
        raise ExportError(
            f"cannot export {name} as {fmt}: {type(error).__name__}: {first}"
        ) from error
    log.info("wrote %s in %.1f s", output, time.perf_counter() - start)

    result = {"path": output, "format": fmt, "parameters": n_params, "max_abs_diff": None,
              "mean_abs_diff": None, "input_size": [h, w]}  # fmt: skip
    if not check:
        return result
    start = time.perf_counter()
    with torch.no_grad():
        expected = module(*example)
    exported = run_exported(output, fmt, *example)
    if exported.shape != expected.shape:
        raise ExportError(
            f"the exported {fmt} graph returned {tuple(exported.shape)}, PyTorch "
            f"{tuple(expected.shape)}"
        )
    error = (exported - expected).abs()
    diff = float(error.max())
    result["max_abs_diff"], result["mean_abs_diff"] = diff, float(error.mean())
    # the mean tells a few flipped soft-argmin peaks (large max, tiny mean) from a broken graph
    line = (
        f"max |export - pytorch| = {diff:.3g} px (mean {float(error.mean()):.2g} px; {fmt}, "
        f"{name}, Motorcycle pair at {h}x{w})"
    )
    print(line)  # noqa: T201 - the command's answer, on stdout
    _to_log_file(line)
    log.info("checked in %.1f s", time.perf_counter() - start)
    if not diff <= tolerance:  # also catches NaN
        raise ExportError(
            f"the {fmt} export of {name} disagrees with PyTorch: max |export - pytorch| = "
            f"{diff:.3g} px > tolerance {tolerance} px (file kept: {output})"
        )
    return result


def export(ckpt_path: str | Path, output: str | Path, fmt: str = "weights", **options: Any) -> dict:
    """Export the bare network of ``ckpt_path`` (a training checkpoint or a weights file).

    Args:
        ckpt_path: the checkpoint; its ICG heads (``icg.*``) are never read.
        output: the file to write.
        fmt: one of :data:`FORMATS`. ``weights`` is :func:`export_network` (no check: the file
            is the network's own state dict); the others go to :func:`export_module`.
        **options: :func:`export_module`'s ``input_size``, ``pad_multiple``, ``opset``,
            ``check``, ``tolerance`` (ignored for ``weights``).

    Returns:
        :func:`export_module`'s dict (for ``weights``: ``max_abs_diff`` and ``input_size`` are
        None).
    """
    if fmt not in FORMATS:
        raise ExportError(f"unknown export format={fmt!r}; options: {', '.join(FORMATS)}")
    if fmt == "weights":
        path = export_network(ckpt_path, output)
        n_params = sum(p.numel() for p in build_network(load_checkpoint(path)).parameters())
        return {"path": path, "format": fmt, "parameters": n_params, "max_abs_diff": None,
                "mean_abs_diff": None, "input_size": None}  # fmt: skip
    if fmt == "onnx":
        _require_onnx()  # before reading a large checkpoint
    ckpt = load_checkpoint(ckpt_path)
    net = build_network(ckpt)
    return export_module(net, output, fmt, model_config=ckpt.get("model_config"), **options)


def export_from_config(cfg: DictConfig) -> dict[str, Any]:
    """What ``python -m icg_lightning.export`` does with its composed ``cfg``."""
    tune_cpu(cfg)
    fmt = cfg.get("format", "weights")
    if fmt not in FORMATS:
        raise ExportError(f"unknown export format={fmt!r}; options: {', '.join(FORMATS)}")
    output = cfg.get("output") or Path(cfg.paths.output_dir) / DEFAULT_FILENAMES[fmt]
    if fmt == "weights":  # exactly what the command always did
        return {"path": export_network(cfg.ckpt_path, output), "format": fmt}
    return export(
        cfg.ckpt_path,
        output,
        fmt,
        input_size=list(OmegaConf.to_container(cfg.input_size)),
        pad_multiple=int(cfg.pad_multiple),
        opset=int(cfg.opset),
        check=bool(cfg.check),
        tolerance=float(cfg.tolerance),
    )


@hydra.main(version_base="1.3", config_path="../../conf", config_name="export")
@entry_point
def main(cfg: DictConfig) -> None:
    export_from_config(cfg)


if __name__ == "__main__":
    main()
