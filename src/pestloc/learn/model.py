"""Mask R-CNN models (torchvision) for larva instance masks; needs the ``torch`` extra.

Two configurations share one builder:

- ``resnet50``: the reference paper's ResNet50-FPN Mask R-CNN (anchor sizes
  32-512, aspect ratios 0.5/1/2, torchvision's heads), for whole images on a
  GPU; ``--weights`` can start it from a local torchvision state dict.
- ``lite`` (the shipped model): a small from-scratch backbone for crops on a
  CPU robot. Five stages (strides 2-32, 16-96 channels, 1-2 convs each, batch
  norm), a 48-channel FPN on strides 8-32 (+ a max-pooled level), anchors
  16-256 with aspect ratios 1:4 to 4:1 (bodies 6-28 px wide and 40-220 px
  long at full resolution), a 256-wide box head, and a finer mask head:
  RoIAlign to 28x28 and 56x56 masks instead of torchvision's 14 / 28, because
  a 28x28 mask stretched over the box of a long diagonal body a few pixels
  wide cannot reach a high IoU. The stride-8 finest level keeps the network
  about 4x cheaper than one with a stride-4 level; the segmenter's
  refinement against the image restores the mask edges.

`ExportWrapper` runs the network on one normalised crop and returns boxes,
scores and the low-resolution mask probabilities, without torchvision's
full-image mask pasting: pestloc pastes each mask into its box itself
(`pestloc.segmentation.maskrcnn`), which is cheaper and identical in torch
and ONNX Runtime.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import asdict, dataclass

import torch
from torch import nn
from torchvision.models.detection import MaskRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
from torchvision.ops.feature_pyramid_network import FeaturePyramidNetwork, LastLevelMaxPool

from .roi_pool import SeparableMultiScaleRoIAlign

BACKBONES = ("lite", "resnet50")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of a pestloc Mask R-CNN (saved with every checkpoint and ONNX file)."""

    backbone: str = "lite"
    in_channels: int = 1                 # grey NIR; 3 for colour or ImageNet weights
    crop_px: int = 256                   # training crop side; inference crops are 96-320 px
    fpn_channels: int = 48
    stage_channels: tuple[int, ...] = (16, 32, 48, 64, 96)
    stage_depths: tuple[int, ...] = (1, 1, 2, 2, 2)   # 3x3 convs per stage (the first one strides)
    fpn_first_stage: int = 2             # stage 1 = stride 4, 2 = stride 8: the FPN's finest level
    anchor_sizes: tuple[int, ...] = (16, 48, 128, 256)   # one per FPN level, the max-pooled one last
    aspect_ratios: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0)
    box_head_px: int = 256
    mask_roi_px: int = 28                # mask head input; masks are twice this
    mask_head_channels: int = 32
    image_mean: float = 0.5              # on images scaled to 0..1
    image_std: float = 0.25
    max_detections: int = 20
    score_threshold: float = 0.05        # detections kept in training-time evaluation
    export_score_threshold: float = 0.3  # at inference: the mask head runs only on these
    export_max_detections: int = 100     # per network call (a mosaic of many crops)
    export_rpn_pre_nms: int = 1000       # proposals per FPN level before NMS, at inference
    export_rpn_post_nms: int = 500

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ValueError(f"`backbone` must be one of {BACKBONES}, got {self.backbone!r}")
        if self.in_channels not in (1, 3):
            raise ValueError(f"`in_channels` must be 1 or 3, got {self.in_channels}")
        if self.backbone == "resnet50" and self.in_channels != 3:
            raise ValueError("the resnet50 backbone takes 3 channels (`in_channels=3`)")
        if self.crop_px % 32 or self.crop_px < 64:
            raise ValueError(f"`crop_px` must be a multiple of 32 and >= 64, got {self.crop_px}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        known = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()
                 if k in cls.__dataclass_fields__}
        return cls(**known)

    @classmethod
    def reference(cls) -> ModelConfig:
        """The reference paper's ResNet50-FPN configuration (whole images, 3 channels)."""
        return cls(backbone="resnet50", in_channels=3, crop_px=1024, fpn_channels=256, fpn_first_stage=1,
                   anchor_sizes=(32, 64, 128, 256, 512), aspect_ratios=(0.5, 1.0, 2.0), box_head_px=1024,
                   mask_roi_px=14, mask_head_channels=256, max_detections=100)


def _stage(c_in: int, c_out: int, depth: int = 2) -> nn.Sequential:
    """A stride-2 3x3 conv, then ``depth - 1`` more 3x3 convs; batch norm and ReLU after each."""
    layers: list[nn.Module] = []
    for k in range(depth):
        layers += [nn.Conv2d(c_in if k == 0 else c_out, c_out, 3, 2 if k == 0 else 1, 1, bias=False),
                   nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class LiteBackbone(nn.Module):
    """Five stride-2 stages (strides 2-32); an FPN over the stages from `fpn_first_stage` on."""

    def __init__(self, in_channels: int, stage_channels: tuple[int, ...], fpn_channels: int,
                 stage_depths: tuple[int, ...] = (2, 2, 2, 2, 2), fpn_first_stage: int = 1) -> None:
        super().__init__()
        if len(stage_channels) != 5 or len(stage_depths) != 5:
            raise ValueError(f"`stage_channels` and `stage_depths` need 5 values, got {stage_channels}, {stage_depths}")
        if not 1 <= fpn_first_stage <= 3:
            raise ValueError(f"`fpn_first_stage` must be 1, 2 or 3, got {fpn_first_stage}")
        chans = (in_channels,) + tuple(stage_channels)
        self.stages = nn.ModuleList(_stage(a, b, d) for a, b, d in zip(chans[:-1], chans[1:], stage_depths))
        self.first = fpn_first_stage
        self.fpn = FeaturePyramidNetwork(list(stage_channels[fpn_first_stage:]), fpn_channels,
                                         extra_blocks=LastLevelMaxPool())
        self.out_channels = fpn_channels
        self.levels = [str(i) for i in range(5 - fpn_first_stage)]

    def forward(self, x: torch.Tensor) -> OrderedDict[str, torch.Tensor]:
        feats = OrderedDict()
        for i, stage in enumerate(self.stages):
            x = stage(x)
            if i >= self.first:
                feats[str(i - self.first)] = x
        return self.fpn(feats)


def _resnet50_backbone(cfg: ModelConfig, trainable_layers: int):
    from torchvision.models import resnet50
    from torchvision.models.detection.backbone_utils import _resnet_fpn_extractor
    from torchvision.ops import misc

    body = resnet50(weights=None, norm_layer=misc.FrozenBatchNorm2d if trainable_layers < 5 else nn.BatchNorm2d)
    return _resnet_fpn_extractor(body, trainable_layers)


def build_model(cfg: ModelConfig = ModelConfig(), *, trainable_backbone_layers: int = 5) -> MaskRCNN:
    """A torchvision `MaskRCNN` for one class (larva) plus background, with random weights.

    ``trainable_backbone_layers`` (resnet50 only, 0-5) keeps the first
    stages frozen, as torchvision does when it starts from ImageNet weights.
    """
    if cfg.backbone == "lite":
        backbone = LiteBackbone(cfg.in_channels, cfg.stage_channels, cfg.fpn_channels,
                                cfg.stage_depths, cfg.fpn_first_stage)
        levels = backbone.levels
    else:
        backbone = _resnet50_backbone(cfg, trainable_backbone_layers)
        levels = ["0", "1", "2", "3"]
    C = backbone.out_channels
    n_maps = len(levels) + 1                     # + the max-pooled level
    sizes = tuple(cfg.anchor_sizes)
    if len(sizes) != n_maps:
        raise ValueError(f"`anchor_sizes` needs {n_maps} values (one per feature map), got {sizes}")
    anchors = AnchorGenerator(tuple((s,) for s in sizes), (tuple(cfg.aspect_ratios),) * n_maps)
    box_pool = SeparableMultiScaleRoIAlign(levels, 7, 2)     # torchvision's pooling but in training
    mask_pool = SeparableMultiScaleRoIAlign(levels, cfg.mask_roi_px, 2)
    lite = cfg.backbone == "lite"
    mask_ch = cfg.mask_head_channels
    return MaskRCNN(
        backbone, num_classes=None,
        min_size=cfg.crop_px, max_size=cfg.crop_px,
        image_mean=[cfg.image_mean] * cfg.in_channels, image_std=[cfg.image_std] * cfg.in_channels,
        rpn_anchor_generator=anchors,
        rpn_pre_nms_top_n_train=600 if lite else 2000, rpn_post_nms_top_n_train=300 if lite else 2000,
        rpn_pre_nms_top_n_test=300 if lite else 1000, rpn_post_nms_top_n_test=100 if lite else 1000,
        box_batch_size_per_image=128 if lite else 512,
        box_roi_pool=box_pool, box_head=TwoMLPHead(C * 49, cfg.box_head_px),
        box_predictor=FastRCNNPredictor(cfg.box_head_px, 2),
        box_score_thresh=cfg.score_threshold, box_detections_per_img=cfg.max_detections,
        mask_roi_pool=mask_pool, mask_head=MaskRCNNHeads(C, (mask_ch,) * 4, 1),
        mask_predictor=MaskRCNNPredictor(mask_ch, mask_ch, 2),
    )


class ExportWrapper(nn.Module):
    """One crop in, detections out, without resizing or mask pasting.

    Input: ``(1, in_channels, H, W)`` float32 in 0..255, H and W multiples
    of 32. Outputs: ``boxes`` (N, 4) ``x0, y0, x1, y1`` in crop pixels,
    ``scores`` (N,), ``masks`` (N, 2 * mask_roi_px, 2 * mask_roi_px)
    probabilities of the larva class over each box.
    """

    def __init__(self, model: MaskRCNN, cfg: ModelConfig) -> None:
        super().__init__()
        self.model = model
        model.roi_heads.score_thresh = cfg.export_score_threshold
        model.roi_heads.detections_per_img = cfg.export_max_detections
        model.rpn._pre_nms_top_n["testing"] = cfg.export_rpn_pre_nms
        model.rpn._post_nms_top_n["testing"] = cfg.export_rpn_post_nms
        self.register_buffer("mean", torch.full((1, cfg.in_channels, 1, 1), cfg.image_mean * 255.0))
        self.register_buffer("std", torch.full((1, cfg.in_channels, 1, 1), cfg.image_std * 255.0))

    def forward(self, image: torch.Tensor):
        x = (image - self.mean) / self.std
        size = x.shape[-2:]                     # kept symbolic under tracing: any input size exports
        feats = self.model.backbone(x)
        images = ImageList(x, [(size[0], size[1])])
        proposals, _ = self.model.rpn(images, feats)
        dets, _ = self.model.roi_heads(feats, proposals, images.image_sizes)
        d = dets[0]
        return d["boxes"], d["scores"], d["masks"][:, 0]


def checkpoint_dict(model: MaskRCNN, cfg: ModelConfig, **extra) -> dict:
    """What `save_checkpoint` writes: weights, the architecture and training state."""
    return {"format": "pestloc-maskrcnn", "version": 1, "config": cfg.to_dict(),
            "state_dict": model.state_dict(), **extra}


def load_checkpoint(path) -> tuple[MaskRCNN, ModelConfig, dict]:
    """Rebuild a model from a pestloc checkpoint; clear `InputError` for anything else."""
    from ..errors import InputError

    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise InputError(f"model file {path} does not exist") from None
    except Exception as e:  # torch raises many kinds for a corrupt file
        raise InputError(f"cannot read model file {path}: {type(e).__name__}: {str(e)[:120]}") from None
    if not isinstance(ck, dict) or ck.get("format") != "pestloc-maskrcnn":
        raise InputError(f"{path} is not a pestloc Mask R-CNN checkpoint (made by `pestloc train`)")
    cfg = ModelConfig.from_dict(ck["config"])
    model = build_model(cfg, trainable_backbone_layers=int(ck.get("trainable_backbone_layers", 5)))
    try:
        model.load_state_dict(ck["state_dict"])
    except RuntimeError as e:
        raise InputError(f"{path}: weights do not fit the model's architecture: {str(e)[:200]}") from None
    return model, cfg, ck


class TorchRunner:
    """Runs a torch model on one crop like `pestloc.segmentation.maskrcnn.OnnxRunner` does."""

    def __init__(self, model: MaskRCNN, cfg: ModelConfig) -> None:
        self.wrapper = ExportWrapper(model, cfg)
        self.in_channels = cfg.in_channels

    def __call__(self, crop):
        was_training = self.wrapper.training
        self.wrapper.eval()
        try:
            with torch.no_grad():
                b, s, m = self.wrapper(torch.tensor(crop, dtype=torch.float32))
        finally:
            self.wrapper.train(was_training)
        return b.numpy(), s.numpy(), m.numpy()
