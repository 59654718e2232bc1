"""Export: weights (unchanged), TorchScript and ONNX graphs that match PyTorch, clear failures.

Tolerances: TorchScript runs the same kernels as PyTorch, so its graph must agree to 1e-4 px
(measured: 0); onnxruntime computes the convolutions its own way, so ONNX must agree to
``ONNX_TOL`` = 0.05 px, half the command's default tolerance (measured on these random weights
and sizes: up to 0.016 px for GwcNet, 2e-5 px for IGEV and TinyStereo). The weights are seeded
random ones: a random GwcNet-cpu's costs span a few hundred per pixel, so its soft-argmin is
nearly an argmax and the most sensitive of the three to rounding.
"""

from __future__ import annotations

import json
import sys

import hydra
import pytest
import torch
from omegaconf import OmegaConf

from helpers import CONF_DIR, compose_config
from icg_lightning.checkpoints import build_network, load_checkpoint
from icg_lightning.export import (
    DEFAULT_FILENAMES,
    ExportedStereo,
    ExportError,
    export,
    export_from_config,
    export_module,
    export_network,
    motorcycle_pair,
    run_exported,
)
from icg_lightning.module import StereoLitModule
from icg_lightning.utils import entry_point

TS_TOL = 1e-4
ONNX_TOL = 0.05
SIZE = (64, 128)  # the export / check size of these tests (W >= every max_disp used here)
OTHER = (2, 50, 70)  # batch, H, W of the second run: another batch and a size the graph pads
# batch, H, W of a third run: narrower than every model's max_disp (64, 96), padded to 32, so
# the cost-volume slices of d >= 8 are empty (a review found the graphs broke there)
NARROW = (1, 40, 30)


def _model_config(name: str) -> dict:
    return OmegaConf.to_container(OmegaConf.load(CONF_DIR / "model" / f"{name}.yaml"))


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """A fake training checkpoint per model: random network weights ``net.*`` plus ICG keys."""
    root = tmp_path_factory.mktemp("ckpts")
    paths = {}
    for name in ("gwcnet_cpu", "tiny_example", "igev_cpu"):
        torch.manual_seed(0)
        config = _model_config(name)
        net = hydra.utils.instantiate(config)
        state = {f"net.{k}": v for k, v in net.state_dict().items()}
        state["icg.intra.head.weight"] = torch.zeros(16, 8, 1, 1)  # must never reach an export
        paths[name] = root / f"{name}.ckpt"
        torch.save({"state_dict": state, "model_config": config}, paths[name])
    return paths


def _other_pair(size: tuple[int, int, int] = OTHER) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(1)
    b, h, w = size
    return torch.rand(b, 3, h, w, generator=gen), torch.rand(b, 3, h, w, generator=gen)


def _assert_runs_like_pytorch(net, path, fmt: str, tolerance: float) -> None:
    """The graph is not fixed to the traced size or batch, nor to widths of at least max_disp."""
    for size in (OTHER, NARROW):
        left, right = _other_pair(size)
        with torch.no_grad():
            expected = ExportedStereo(net)(left, right)
        exported = run_exported(path, fmt, left, right)
        assert exported.shape == expected.shape and (exported - expected).abs().max() <= tolerance


def test_weights_format_is_the_bare_state_dict(checkpoints, tmp_path):
    ckpt = load_checkpoint(checkpoints["gwcnet_cpu"])
    result = export(checkpoints["gwcnet_cpu"], tmp_path / "w.pt", "weights")
    written = torch.load(result["path"], weights_only=False)
    assert set(written) == {"state_dict", "model_config", "kind"} and written["kind"] == "network"
    assert written["model_config"] == ckpt["model_config"]
    expected = {k[len("net.") :]: v for k, v in ckpt["state_dict"].items() if k.startswith("net.")}
    assert written["state_dict"].keys() == expected.keys()  # no icg.* key
    assert all(torch.equal(written["state_dict"][k], v) for k, v in expected.items())
    bare = hydra.utils.instantiate(_model_config("gwcnet_cpu"))
    bare.load_state_dict(written["state_dict"], strict=True)
    assert result["parameters"] == sum(p.numel() for p in bare.parameters()) == 1_074_096
    # the function the command always called writes the same file
    again = torch.load(export_network(checkpoints["gwcnet_cpu"], tmp_path / "x.pt"))
    assert all(torch.equal(again["state_dict"][k], v) for k, v in written["state_dict"].items())


def test_a_checkpoint_of_the_igev_recipe_loads_without_its_imagenet_file(
    checkpoints, tmp_path, caplog
):
    """The IGEV recipe requires model.backbone_weights=PATH and the checkpoint's model_config
    keeps it; rebuilding to load trained weights must not need that file (nor warn of random
    weights)."""
    from icg_lightning.predict import _with_max_disp

    ckpt = load_checkpoint(checkpoints["igev_cpu"])
    ckpt["model_config"]["backbone_weights"] = str(tmp_path / "gone" / "mobilenetv2_100.pth")
    torch.save(ckpt, tmp_path / "recipe.ckpt")
    with caplog.at_level("WARNING"):
        net = build_network(load_checkpoint(tmp_path / "recipe.ckpt"))
        wider = _with_max_disp(net, OmegaConf.create(ckpt["model_config"]), 64)
    assert "random weights" not in caplog.text
    expected = {k[len("net.") :]: v for k, v in ckpt["state_dict"].items() if k.startswith("net.")}
    for loaded in (net, wider):
        assert all(torch.equal(loaded.state_dict()[k], v) for k, v in expected.items())
    result = export(tmp_path / "recipe.ckpt", tmp_path / "net.pt", "weights")
    assert result["parameters"] == sum(p.numel() for p in net.parameters())
    # a network built from scratch without the file still warns
    with caplog.at_level("WARNING"):
        hydra.utils.instantiate(_model_config("igev_cpu"))
    assert "starts from random weights" in caplog.text


def test_command_defaults_weights_to_net_pt(checkpoints, tmp_path):
    cfg = compose_config("export", [f"ckpt_path={checkpoints['tiny_example']}"], tmp_path)
    assert cfg.format == "weights" and cfg.output is None
    result = export_from_config(cfg)
    assert result["path"] == tmp_path / "out" / "net.pt"
    assert set(torch.load(result["path"], weights_only=False)) == {
        "state_dict",
        "model_config",
        "kind",
    }
    assert DEFAULT_FILENAMES == {
        "weights": "net.pt",
        "torchscript": "net.torchscript.pt",
        "onnx": "net.onnx",
    }


def test_wrapper_is_the_evaluation_predict_path():
    torch.manual_seed(0)
    net = hydra.utils.instantiate(_model_config("tiny_example")).eval()
    left, right = _other_pair()
    with torch.no_grad():
        ours = ExportedStereo(net, 32)(left, right)
        module = StereoLitModule(net, eval_pad_multiple=32).eval()
        assert torch.equal(ours, module.predict_disparity(left, right))
    assert ours.shape == (2, 1, 50, 70)


@pytest.mark.parametrize("model", ["gwcnet_cpu", "tiny_example", "igev_cpu"])
def test_torchscript_matches_pytorch(checkpoints, tmp_path, model, capsys):
    result = export(checkpoints[model], tmp_path / "net.ts", "torchscript", input_size=SIZE)
    assert result["max_abs_diff"] <= TS_TOL
    assert "max |export - pytorch| = " in capsys.readouterr().out
    net = build_network(load_checkpoint(checkpoints[model]))
    n_net = sum(p.numel() for p in net.parameters())
    graph = torch.jit.load(str(result["path"]))
    assert sum(p.numel() for p in graph.parameters()) == n_net == result["parameters"]  # no heads
    extra = {"export.json": ""}
    torch.jit.load(str(result["path"]), _extra_files=extra)
    assert json.loads(extra["export.json"])["model_config"] == _model_config(model)
    _assert_runs_like_pytorch(net, result["path"], "torchscript", TS_TOL)


@pytest.mark.parametrize("model", ["gwcnet_cpu", "tiny_example", "igev_cpu"])
def test_onnx_matches_pytorch(checkpoints, tmp_path, model):
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    result = export(checkpoints[model], tmp_path / "net.onnx", "onnx", input_size=SIZE)
    assert result["max_abs_diff"] <= ONNX_TOL
    graph = onnx.load(str(result["path"]))
    names = [i.name for i in graph.graph.input]
    assert names == ["left", "right"] and [o.name for o in graph.graph.output] == ["disp"]
    dims = [d.dim_param for d in graph.graph.input[0].type.tensor_type.shape.dim]
    assert dims == ["batch", "", "height", "width"]
    meta = {p.key: json.loads(p.value) for p in graph.metadata_props}
    assert meta["model_config"] == _model_config(model)
    net = build_network(load_checkpoint(checkpoints[model]))
    assert meta["parameters"] == sum(p.numel() for p in net.parameters())
    _assert_runs_like_pytorch(net, result["path"], "onnx", ONNX_TOL)


def test_missing_onnx_extra_is_one_line(checkpoints, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # `import onnxruntime` now fails
    with pytest.raises(ExportError, match=r"pip install '\.\[export\]'"):
        export(checkpoints["tiny_example"], tmp_path / "n.onnx", "onnx", input_size=SIZE)
    cfg = compose_config(
        "export", [f"ckpt_path={checkpoints['tiny_example']}", "format=onnx"], tmp_path
    )
    with pytest.raises(SystemExit) as done:
        entry_point(export_from_config)(cfg)
    assert done.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: format=onnx needs the optional `export`")
    assert "pip install onnx onnxruntime" in err[0]
    assert not (tmp_path / "out" / "net.onnx").exists()


def test_refusals_say_why(checkpoints, tmp_path):
    with pytest.raises(ExportError, match="unknown export format='tflite'"):
        export(checkpoints["tiny_example"], tmp_path / "n", "tflite")
    with pytest.raises(ExportError, match=r"disagrees with PyTorch.*> tolerance -1"):
        export(
            checkpoints["tiny_example"], tmp_path / "n.ts", "torchscript", input_size=SIZE,
            tolerance=-1.0,
        )  # fmt: skip


class _SpectralNet(torch.nn.Module):
    """A contract-shaped net using an FFT, which the ONNX exporter has no translation for."""

    max_disp = 16

    def forward(self, left, right):
        disp = torch.fft.rfft2(left - right).abs().mean(1, keepdim=True)
        return {"disp": torch.nn.functional.interpolate(disp, size=left.shape[-2:])}


def test_a_graph_traced_narrower_than_max_disp_runs_wider_images(checkpoints, tmp_path):
    # at W=32 a loop of min(D, w) slices would have unrolled 8 of GwcNet-cpu's 16 (the export
    # used to refuse such a size); the trace unrolls all 16
    result = export(
        checkpoints["gwcnet_cpu"], tmp_path / "n.ts", "torchscript", input_size=(64, 32)
    )
    assert result["max_abs_diff"] <= TS_TOL
    net = build_network(load_checkpoint(checkpoints["gwcnet_cpu"]))
    left, right = _other_pair()
    with torch.no_grad():
        expected = ExportedStereo(net)(left, right)
    assert (
        run_exported(result["path"], "torchscript", left, right) - expected
    ).abs().max() <= TS_TOL


def test_unexportable_network_is_one_clear_line(tmp_path):
    pytest.importorskip("onnxruntime")
    with pytest.raises(ExportError) as error:
        export_module(_SpectralNet(), tmp_path / "s.onnx", "onnx", input_size=(32, 32))
    message = str(error.value)
    assert message.startswith("cannot export _SpectralNet as onnx: ")
    assert "fft" in message and "\n" not in message


def test_motorcycle_pair_crops_and_resizes():
    full_l, _ = motorcycle_pair()
    assert full_l.shape == (1, 3, 500, 741)
    left, right = motorcycle_pair((64, 128))
    assert left.shape == right.shape == (1, 3, 64, 128)
    assert torch.equal(left, full_l[..., 218:282, 306:434])  # the centre crop: real pixels
    assert motorcycle_pair((512, 768))[0].shape == (1, 3, 512, 768)


def test_exported_weights_of_a_network_with_a_submodule_called_net_load_whole():
    """Only a training checkpoint's keys lose their ``net.`` prefix: an exported network with a
    submodule named ``net`` kept only those keys, and the error that followed named no key."""
    from torch import nn

    from icg_lightning.checkpoints import CheckpointError, load_network_weights, network_state_dict

    class Wrapped(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net, self.head = nn.Linear(2, 2), nn.Linear(2, 1)

    exported = {"state_dict": Wrapped().state_dict(), "model_config": {}}
    assert set(network_state_dict(exported)) == {
        "net.weight",
        "net.bias",
        "head.weight",
        "head.bias",
    }
    load_network_weights(Wrapped(), exported)
    training = {
        "state_dict": {"net.weight": torch.ones(1), "icg.x": torch.ones(1)},
        "global_step": 3,
    }
    assert set(network_state_dict(training)) == {"weight"}
    with pytest.raises(
        CheckpointError, match=r"do not fit Wrapped: .*Missing key\(s\).*head.weight"
    ):
        load_network_weights(Wrapped(), training)


def test_an_exported_wrapper_whose_every_key_starts_with_net_loads_whole():
    from torch import nn

    from icg_lightning.checkpoints import load_network_weights

    class Wrapper(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = nn.Sequential(nn.Linear(2, 2))

    exported = {"state_dict": Wrapper().state_dict(), "model_config": {}, "kind": "network"}
    load_network_weights(Wrapper(), exported)
