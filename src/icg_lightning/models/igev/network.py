"""IGEV-Stereo (Xu et al., CVPR 2023) with the ``features()`` / ``decode()`` split of this project.

Faithful to the official ``gangweiX/IGEV`` (IGEV-Stereo): MobileNetV2-100 feature pyramid
upsampled to 1/4 and concatenated with a small stem (96 channels), ``conv`` + ``desc`` match
features, an 8-group correlation volume regularised by a feature-guided 3D hourglass (the
geometry encoding volume), soft-argmin initial disparity, and ConvGRU iterations that read the
Combined Geometry Encoding Volume, with learned convex upsampling. 12,598,114 parameters at the
defaults (``count_parameters``), the official count. Loaded with the same weights (official keys
via :func:`convert_official_state_dict`), eval and training outputs matched the official code to
4e-5 px at 128x256 (checked against gangweiX/IGEV with a timm stand-in; not vendored here).

Choices where the official code leaves room:
- Input is ``[0,1]`` RGB; the network maps it to ``2x-1`` (the official ``2*(x/255)-1``).
- H and W must be multiples of 32, in training and at eval alike (a ``ValueError`` says so), as
  GwcNet refuses what it cannot take: padding is the caller's, in one place,
  :meth:`icg_lightning.module.StereoLitModule.predict_disparity` (replicate, top/right, where the
  official pads symmetrically). In training, padding would shift the features the ICG heads
  sample at keypoints, so training crops are made to size instead.
- ``freeze_bn`` keeps every ``BatchNorm2d`` in eval mode whenever ``.train()`` is called, exactly
  the layers the official ``freeze_bn()`` freezes; the 3D BatchNorms keep training, as there.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..backbones.mobilenetv2 import MobileNetV2Features, load_timm_weights
from ..blocks import build_gwc_volume, disparity_regression
from .geometry import (
    BasicConv,
    BasicConvIN,
    CombinedGeoEncodingVolume,
    Conv2x,
    FeatureAtt,
    GuidedHourglass,
    context_upsample,
)
from .update import BasicMultiUpdateBlock, MultiBasicEncoder

__all__ = ["IGEVFeature", "IGEVStereo", "igev_sequence_loss"]

log = logging.getLogger(__name__)

GWC_GROUPS = 8


def igev_sequence_loss(
    init_disp: Tensor,
    disp_preds: Sequence[Tensor],
    disp_gt: Tensor,
    valid: Tensor,
    gamma: float = 0.9,
    max_disp: int = 192,
) -> Tensor:
    """IGEV's training loss: smooth-L1 on the initial disparity + gamma-weighted L1 per iteration.

    ``loss = SL1(init) + sum_i g**(N-1-i) * L1(pred_i)`` with ``g = gamma ** (15 / (N-1))`` (so the
    first of 22 predictions weighs ``0.9**15`` whatever N is); every term is a mean over the pixels
    with ``valid & |gt| < max_disp``, as in the official ``sequence_loss``.

    Args:
        init_disp: ``[B,1,H,W]`` upsampled initial disparity.
        disp_preds: ``N >= 1`` predictions ``[B,1,H,W]``, first to last iteration.
        disp_gt: ``[B,1,H,W]`` ground truth.
        valid: ``[B,1,H,W]`` bool (or float, ``>= 0.5`` counts as valid).
        gamma: decay per iteration for a 16-step schedule.
        max_disp: pixels with ``|gt| >= max_disp`` are ignored.

    Returns:
        Scalar. With ``N == 1`` the single prediction weighs 1 (the official divides by zero);
        with no valid pixel the loss is an exact zero that keeps the graph (the official is NaN).
    """
    if len(disp_preds) < 1:
        raise ValueError("igev_sequence_loss needs at least one iteration prediction")
    mask = (valid >= 0.5) if valid.dtype != torch.bool else valid
    mask = mask & (disp_gt.abs() < max_disp)
    if not mask.any():
        return init_disp.sum() * 0.0 + sum(p.sum() for p in disp_preds) * 0.0
    gt = disp_gt[mask]
    loss = F.smooth_l1_loss(init_disp[mask], gt, reduction="mean")
    n = len(disp_preds)
    decay = gamma ** (15 / (n - 1)) if n > 1 else 1.0
    for i, pred in enumerate(disp_preds):
        loss = loss + decay ** (n - 1 - i) * (pred[mask] - gt).abs().mean()
    return loss


class IGEVFeature(nn.Module):
    """MobileNetV2 pyramid refined top-down to 1/4: ``[x4 48, x8 64, x16 192, x32 160]`` channels.

    ``backbone`` holds timm's ``mobilenetv2_100`` layout (see ``backbones/mobilenetv2.py``).
    """

    def __init__(self) -> None:
        super().__init__()
        self.backbone = MobileNetV2Features()
        c = self.backbone.out_channels  # (16, 24, 32, 96, 160)
        self.deconv32_16 = Conv2x(c[4], c[3], deconv=True, instance_norm=True)
        self.deconv16_8 = Conv2x(2 * c[3], c[2], deconv=True, instance_norm=True)
        self.deconv8_4 = Conv2x(2 * c[2], c[1], deconv=True, instance_norm=True)
        self.conv4 = BasicConvIN(2 * c[1], 2 * c[1], kernel_size=3, padding=1)

    def forward(self, x: Tensor) -> list[Tensor]:
        """``x [B,3,H,W]`` in ``[-1,1]`` -> maps at 1/4, 1/8, 1/16, 1/32."""
        _, x4, x8, x16, x32 = self.backbone(x)
        x16 = self.deconv32_16(x32, x16)
        x8 = self.deconv16_8(x16, x8)
        x4 = self.conv4(self.deconv8_4(x8, x4))
        return [x4, x8, x16, x32]


def _stem(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        BasicConvIN(cin, cout, kernel_size=3, stride=2, padding=1),
        nn.Conv2d(cout, cout, 3, 1, 1, bias=False),
        nn.InstanceNorm2d(cout),
        nn.ReLU(),
    )


class IGEVStereo(nn.Module):
    """IGEV-Stereo network.

    Args:
        max_disp: disparity range of the geometry volume at full resolution; a multiple of 32 (the
            hourglass halves the 1/4-resolution range three times).
        train_iters: GRU iterations in training mode (official 22).
        valid_iters: GRU iterations in eval mode (official 32).
        corr_levels: pyramid levels of the combined volume.
        corr_radius: lookup radius at each level.
        n_gru_layers: 1-3 GRU levels (1/4, 1/8, 1/16).
        hidden_dims: hidden (= context) channels per level; all equal, as the official model's
            indexing requires.
        backbone_weights: local timm ``mobilenetv2_100`` checkpoint, or ``None`` for random init.
        freeze_bn: keep ``BatchNorm2d`` layers in eval mode in training (official recipe), from
            construction on and again after every ``train()``.
        compile: ``torch.compile`` this network's ``features`` and ``decode`` for training
            (``model.compile=true``; ``train.apply_fast_paths`` does it, as for
            ``fast.compile``). Only recorded here (``compile_requested``): the constructed network
            is the plain one, and evaluation and export build it plain.

    ``forward(left, right)`` with ``[B,3,H,W]`` in ``[0,1]`` returns ``{"disp": [B,1,H,W]}`` in eval
    and additionally ``"disp_preds"`` (upsampled initial disparity, then one per iteration) in
    training.
    """

    feature_stride = 4
    feature_channels = 96
    pad_multiple = 32

    def __init__(
        self,
        max_disp: int = 192,
        train_iters: int = 22,
        valid_iters: int = 32,
        corr_levels: int = 2,
        corr_radius: int = 4,
        n_gru_layers: int = 3,
        hidden_dims: Sequence[int] = (128, 128, 128),
        backbone_weights: str | Path | None = None,
        freeze_bn: bool = True,
        compile: bool = False,
    ) -> None:
        super().__init__()
        self.compile_requested = bool(compile)
        hidden_dims = tuple(int(d) for d in hidden_dims)
        if max_disp % 32 != 0 or max_disp <= 0:
            raise ValueError(f"max_disp must be a positive multiple of 32, got {max_disp}")
        if len(hidden_dims) != 3 or len(set(hidden_dims)) != 1:
            raise ValueError(f"hidden_dims must be three equal values, got {hidden_dims}")
        if n_gru_layers not in (1, 2, 3):
            raise ValueError(f"n_gru_layers must be 1, 2 or 3, got {n_gru_layers}")
        for option, value in (("train_iters", train_iters), ("valid_iters", valid_iters)):
            if int(value) < 1:
                raise ValueError(f"{option} must be at least 1 GRU iteration, got {value}")
        self.max_disp = max_disp
        self.train_iters = train_iters
        self.valid_iters = valid_iters
        self.corr_levels = corr_levels
        self.corr_radius = corr_radius
        self.n_gru_layers = n_gru_layers
        self.keep_bn_frozen = freeze_bn

        self.cnet = MultiBasicEncoder(output_dims=[hidden_dims, hidden_dims])
        geo_planes = corr_levels * (2 * corr_radius + 1) * (GWC_GROUPS + 1)
        self.update_block = BasicMultiUpdateBlock(hidden_dims, n_gru_layers, geo_planes)
        self.context_zqr_convs = nn.ModuleList(
            nn.Conv2d(hidden_dims[i], 3 * hidden_dims[i], 3, padding=1) for i in range(n_gru_layers)
        )
        self.feature = IGEVFeature()
        self.stem_2 = _stem(3, 32)
        self.stem_4 = _stem(32, 48)
        self.spx = nn.Sequential(nn.ConvTranspose2d(64, 9, kernel_size=4, stride=2, padding=1))
        self.spx_2 = Conv2x(24, 32, deconv=True, instance_norm=True)
        self.spx_4 = nn.Sequential(
            BasicConvIN(96, 24, kernel_size=3, stride=1, padding=1),
            nn.Conv2d(24, 24, 3, 1, 1, bias=False),
            nn.InstanceNorm2d(24),
            nn.ReLU(),
        )
        self.spx_2_gru = Conv2x(32, 32, deconv=True)
        self.spx_gru = nn.Sequential(nn.ConvTranspose2d(64, 9, kernel_size=4, stride=2, padding=1))
        self.conv = BasicConvIN(96, 96, kernel_size=3, padding=1, stride=1)
        self.desc = nn.Conv2d(96, 96, kernel_size=1)
        self.corr_stem = BasicConv(8, 8, is_3d=True, kernel_size=3, stride=1, padding=1)
        self.corr_feature_att = FeatureAtt(8, 96)
        self.cost_agg = GuidedHourglass(8)
        self.classifier = nn.Conv3d(8, 1, 3, 1, 1, bias=False)

        # By name, not by type: Lightning's sync_batchnorm (trainer=ddp) replaces every
        # BatchNorm by an nn.SyncBatchNorm, which is not a BatchNorm2d and no longer says
        # whether it was 2-D or 3-D; the names stay.
        self.frozen_bn_names = tuple(
            name for name, m in self.named_modules() if isinstance(m, nn.BatchNorm2d)
        )
        # Levels that fewer than three GRU layers never run keep their official keys (so
        # checkpoints still map), but take no gradient: DDP (find_unused_parameters=False) stops at
        # the second step on a trainable parameter that got none.
        for unused in self._unused_levels():
            unused.requires_grad_(False)
        # Frozen from the start, not only in `train()`: Lightning (>= 2.2) no longer calls
        # `.train()` when fitting, so a network built in training mode would otherwise update
        # its BatchNorm statistics for the whole run (Lightning then warns that these layers are
        # in eval mode at the start of training: here that is the recipe).
        if freeze_bn:
            self.freeze_bn()
        if backbone_weights is not None:
            load_timm_weights(self.feature.backbone, backbone_weights)
        else:
            log.warning(
                "IGEVStereo: no backbone_weights given, MobileNetV2 starts from random weights; "
                "accuracy will be lower than with timm's ImageNet weights (model.backbone_weights)"
            )

    def _unused_levels(self) -> list[nn.Module]:
        """The 1/8 and 1/16 parts that ``n_gru_layers`` below 3 leaves out of the forward."""
        cnet, update = self.cnet, self.update_block
        unused = []
        if self.n_gru_layers < 3:
            unused += [cnet.layer5, cnet.outputs16, update.gru16]
        if self.n_gru_layers < 2:
            unused += [cnet.layer4, cnet.outputs08, update.gru08]
        return unused

    def freeze_bn(self) -> None:
        """Put every layer built as a ``BatchNorm2d`` in eval mode (running statistics used, not
        updated), also after ``nn.SyncBatchNorm.convert_sync_batchnorm`` replaced it."""
        for name in self.frozen_bn_names:
            self.get_submodule(name).eval()

    def train(self, mode: bool = True) -> IGEVStereo:
        super().train(mode)
        if mode and self.keep_bn_frozen:
            self.freeze_bn()
        return self

    def _check_size(self, image: Tensor) -> None:
        h, w = image.shape[-2:]
        if h % self.pad_multiple or w % self.pad_multiple:
            raise ValueError(
                f"IGEVStereo needs H and W divisible by {self.pad_multiple}, got {h}x{w}: crop the "
                f"training samples, or pad (StereoLitModule.predict_disparity does at test time)"
            )

    def features(self, left: Tensor, right: Tensor) -> tuple[dict, dict]:
        """Match features of both views.

        Args:
            left, right: ``[B,3,H,W]`` in ``[0,1]``.

        Returns:
            ``(feats_l, feats_r)``; both hold ``"unary"`` ``[B,96,H/4,W/4]`` (the ``desc(conv(.))``
            features the volumes are built from). The left dict also holds ``"pyramid"`` (the
            1/4..1/32 guidance maps) and ``"stem_2x"`` ``[B,32,H/2,W/2]``.
        """
        self._check_size(left)
        self._check_size(right)
        out = []
        for image in (left, right):
            image = 2 * image - 1
            pyramid = self.feature(image)
            stem_2x = self.stem_2(image)
            pyramid[0] = torch.cat((pyramid[0], self.stem_4(stem_2x)), 1)
            out.append(
                {"unary": self.desc(self.conv(pyramid[0])), "pyramid": pyramid, "stem_2x": stem_2x}
            )
        return out[0], {"unary": out[1]["unary"]}

    def upsample_disp(self, disp: Tensor, mask_feat: Tensor, stem_2x: Tensor) -> Tensor:
        """1/4-res ``disp [B,1,h,w]`` -> full-res ``[B,1,4h,4w]`` with weights from the GRU state."""
        weights = F.softmax(self.spx_gru(self.spx_2_gru(mask_feat, stem_2x)), 1)
        return context_upsample(disp * 4.0, weights.float())

    def decode(
        self, feats_l: dict, feats_r: dict, left: Tensor, right: Tensor, iters: int | None = None
    ) -> dict[str, Tensor | list[Tensor]]:
        """Disparity from the features (see class docstring for the output).

        Args:
            feats_l, feats_r: from :meth:`features`.
            left: ``[B,3,H,W]`` in ``[0,1]`` (the context network reads it); ``right`` is unused.
            iters: GRU iterations; default ``train_iters`` / ``valid_iters`` by mode.
        """
        del right
        if iters is None:
            iters = self.train_iters if self.training else self.valid_iters
        image = 2 * left - 1
        match_l, match_r = feats_l["unary"], feats_r["unary"]
        pyramid, stem_2x = feats_l["pyramid"], feats_l["stem_2x"]

        num_disp = self.max_disp // 4
        volume = build_gwc_volume(match_l, match_r, num_disp, GWC_GROUPS)
        volume = self.corr_feature_att(self.corr_stem(volume), pyramid[0])
        geo_volume = self.cost_agg(volume, pyramid)
        # float32 softmax, as CUDA autocast runs it (the CPU's autocast keeps it bfloat16)
        prob = F.softmax(self.classifier(geo_volume).squeeze(1).float(), dim=1)
        init_disp = disparity_regression(prob, num_disp).float()
        del prob, volume

        levels = self.cnet(image, num_layers=self.n_gru_layers)
        net = [torch.tanh(level[0]) for level in levels]
        inp = [
            list(conv(torch.relu(level[1])).chunk(3, dim=1))
            for level, conv in zip(levels, self.context_zqr_convs)
        ]

        # The lookup runs in float32 even under autocast: bf16 sampling positions lose sub-pixel
        # precision at disparities above 64.
        with torch.autocast(device_type=match_l.device.type, enabled=False):
            geo_fn = CombinedGeoEncodingVolume(
                match_l, match_r, geo_volume, self.corr_levels, self.corr_radius
            )
        b, _, h, w = match_l.shape
        coords = torch.arange(w, device=match_l.device, dtype=torch.float32)
        coords = coords.view(1, 1, w, 1).expand(b, h, w, 1)
        disp, preds = init_disp, []
        for itr in range(iters):
            disp = disp.detach()  # as RAFT: each step is supervised, no gradient through the chain
            with torch.autocast(device_type=match_l.device.type, enabled=False):
                geo = geo_fn(disp, coords)
            net, mask_feat, delta = self.update_block(net, inp, geo, disp)
            disp = disp + delta.float()
            if self.training or itr == iters - 1:
                preds.append(self.upsample_disp(disp, mask_feat, stem_2x))

        if not self.training:
            return {"disp": preds[-1]}
        spx = self.spx(self.spx_2(self.spx_4(pyramid[0]), stem_2x))
        init_up = context_upsample(init_disp * 4.0, F.softmax(spx, 1).float())
        preds = [init_up, *preds]
        return {"disp": preds[-1], "disp_preds": preds}

    def forward(self, left: Tensor, right: Tensor, iters: int | None = None) -> dict:
        """``decode(*features(left, right), left, right)``."""
        feats_l, feats_r = self.features(left, right)
        return self.decode(feats_l, feats_r, left, right, iters=iters)

    def disparity_loss(self, out: dict, disp_gt: Tensor, valid: Tensor) -> Tensor:
        """The official sequence loss on ``out["disp_preds"]``; see :func:`igev_sequence_loss`."""
        preds = out["disp_preds"]
        return igev_sequence_loss(preds[0], preds[1:], disp_gt, valid, max_disp=self.max_disp)
