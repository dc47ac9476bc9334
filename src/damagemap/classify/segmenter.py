"""The segmentation network and its inference (what ``detect`` and a model file need; the
training and calibration live in :mod:`damagemap.classify.segment`).

:class:`FloodSegmenter`, on the same offline ImageNet EfficientNet-Lite0 (or ResNet-50)
backbone as the CAM classifier (:func:`damagemap.classify.backbones.build_features`), tapped
at output strides 8, 16 and 32 without changing the backbone: a Lite R-ASPP pixel head and
a photo head (see :mod:`damagemap.classify.segment` for the whole description).
:func:`predict_tta` runs it under test-time augmentation; :func:`photo_probability` is a
photo's probability of flood damage per the model file's ``photo_score``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from damagemap.classify.backbones import BACKBONE_INFO, build_features, build_model
from damagemap.errors import InputError

DECODERS = ("lraspp",)
PHOTO_SCORES = ("head", "quantile", "max", "area")
#: ``photo_score = area``: a pixel counts as water for the photo's share at this probability.
AREA_PIXEL_PROBABILITY = 0.5
#: The ``floor`` rule: ``area`` score with this scale at threshold 0.5, i.e. head >= 0.5 AND
#: at least 5 % of the photo's pixels >= 0.5 (nothing tuned).
FLOOR_AREA = 0.1
#: Test-time augmentations (:func:`predict_tta`; ``detect.segment_tta``, a model file's
#: ``tta``): one pass, the mean of the photo and its left-right mirror, or that mirror pair at
#: the inference size and at :data:`TTA_SCALE` times it (4 passes).
TTA_MODES = ("none", "flip", "flip+scale")
#: ``flip+scale``: the second inference scale (320 -> 400 px long side).
TTA_SCALE = 1.25


def _conv_bn_relu(cin: int, cout: int, k: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, padding=k // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class FloodSegmenter(nn.Module):
    """Backbone taps at strides 8/16/32 -> LR-ASPP pixel logit (stride 8) + photo logit."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, backbone: str, decoder: str = "lraspp", channels: int = 128) -> None:
        super().__init__()
        if backbone not in BACKBONE_INFO:
            raise InputError(f"unknown backbone {backbone!r}")
        if decoder not in DECODERS:
            raise InputError(f"unknown decoder {decoder!r} (known: {', '.join(DECODERS)})")
        self.backbone_name = backbone
        self.info = BACKBONE_INFO[backbone]
        self.features: nn.Module = build_features(backbone)
        self._tap_index = self._find_taps()
        c8, c16, c32 = self._tap_channels
        self.high = _conv_bn_relu(c32, channels)
        self.gate = nn.Conv2d(c32, channels, 1)
        self.mid = _conv_bn_relu(c16, channels)
        self.fuse = _conv_bn_relu(channels, channels, 3)
        self.cls_high = nn.Conv2d(channels, 1, 1)
        self.cls_low = nn.Conv2d(c8, 1, 1)
        self.dropout = nn.Dropout(0.2)
        self.photo = nn.Linear(c32, 1)
        nn.init.zeros_(self.photo.bias)
        nn.init.normal_(self.photo.weight, std=0.01)
        self.register_buffer(
            "mean", torch.tensor(self.info.mean).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer("std", torch.tensor(self.info.std).view(1, 3, 1, 1), persistent=False)

    # -- backbone taps -------------------------------------------------------------------

    def _stages(self) -> list[tuple[nn.Module, float]]:
        """(module, drop-connect rate) in order; each maps the previous output to the next."""
        f: Any = self.features
        if self.backbone_name == "efficientnet_lite0":
            net = f.net
            rate = float(net._global_params.drop_connect_rate or 0.0)
            n = len(net._blocks)
            stem = nn.Sequential(net._conv_stem, net._bn0, net._swish)
            stages: list[tuple[nn.Module, float]] = [(stem, 0.0)]
            stages += [(b, rate * i / n) for i, b in enumerate(net._blocks)]
            head = nn.Sequential(net._conv_head, net._bn1, net._swish)
            stages.append((head, 0.0))
            return stages
        return [(f.stem, 0.0), (f.layer1, 0.0), (f.layer2, 0.0), (f.layer3, 0.0), (f.layer4, 0.0)]

    def _find_taps(self) -> tuple[int, int, int]:
        """Indices of the last stage at strides 8, 16 and 32 (found on a dummy input)."""
        x = torch.zeros(1, 3, 64, 64)
        last: dict[int, int] = {}
        chans: dict[int, int] = {}
        was = self.features.training
        self.features.eval()
        with torch.no_grad():
            for i, (stage, _) in enumerate(self._stages()):
                x = self._run(stage, x, 0.0)
                stride = 64 // x.shape[-1]
                last[stride], chans[stride] = i, int(x.shape[1])
        self.features.train(was)
        if not {8, 16, 32} <= set(last):
            raise InputError(f"backbone {self.backbone_name} has no stride 8/16/32 outputs")
        self._tap_channels = (chans[8], chans[16], chans[32])
        return last[8], last[16], last[32]

    @staticmethod
    def _run(stage: nn.Module, x: torch.Tensor, rate: float) -> torch.Tensor:
        if rate and stage.training:
            out: torch.Tensor = stage(x, drop_connect_rate=rate)
        else:
            out = stage(x)
        return out

    def taps(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        i8, i16, i32 = self._tap_index
        outs: dict[int, torch.Tensor] = {}
        for i, (stage, rate) in enumerate(self._stages()):
            x = self._run(stage, x, rate)
            if i in (i8, i16, i32):
                outs[i] = x
            if i == i32:
                break
        return outs[i8], outs[i16], outs[i32]

    # -- forward -------------------------------------------------------------------------

    def normalize(self, images: torch.Tensor) -> torch.Tensor:
        if images.dtype == torch.uint8:
            images = images.float().div_(255.0)
        return (images - self.mean) / self.std

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(pixel logits (N, 1, H/8, W/8), photo logits (N,)) of raw RGB images."""
        f8, f16, f32 = self.taps(self.normalize(images))
        gate = torch.sigmoid(self.gate(f32.mean(dim=(2, 3), keepdim=True)))
        y = self.high(f32) * gate
        y = F.interpolate(y, size=f16.shape[-2:], mode="bilinear", align_corners=False)
        y = self.fuse(y + self.mid(f16))
        y = F.interpolate(
            self.cls_high(y), size=f8.shape[-2:], mode="bilinear", align_corners=False
        )
        pixel = y + self.cls_low(f8)
        photo = self.photo(self.dropout(f32.mean(dim=(2, 3)))).squeeze(1)
        return pixel, photo

    @torch.no_grad()
    def predict(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(pixel probabilities (N, H, W) at the input size, photo-head probabilities (N,))."""
        pixel, photo = self(images)
        up = F.interpolate(pixel, size=images.shape[-2:], mode="bilinear", align_corners=False)
        return torch.sigmoid(up[:, 0].float()), torch.sigmoid(photo.float())


def _resized(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """A batch resampled (bilinear) to ``size`` = (H, W), in its own dtype (uint8 rounded)."""
    out = F.interpolate(images.float(), size=size, mode="bilinear", align_corners=False)
    if images.dtype == torch.uint8:
        out = out.round_().clamp_(0, 255).to(torch.uint8)
    return out


def tta_passes(tta: str) -> list[tuple[float, bool]]:
    """The (scale, mirrored) passes of a test-time augmentation (:data:`TTA_MODES`)."""
    if tta not in TTA_MODES:
        raise InputError(f"segment TTA must be one of {', '.join(TTA_MODES)}, got {tta!r}")
    scales = [1.0] + ([TTA_SCALE] if tta == "flip+scale" else [])
    return [(s, m) for s in scales for m in ((False,) if tta == "none" else (False, True))]


def predict_tta(
    predict: Any, images: torch.Tensor, tta: str = "none"
) -> tuple[torch.Tensor, torch.Tensor]:
    """(pixel probabilities (N, H, W) at the input size, photo-head probabilities (N,)) of
    ``predict`` (a segmenter's :meth:`FloodSegmenter.predict`, or a stand-in with its
    contract) under test-time augmentation ``tta``: the MEAN of the passes' probabilities,
    each mapped back to the input pixels (a mirrored pass mirrored back, a rescaled pass
    resized back bilinearly). ``none`` is one plain pass. The mirror pair of a scale runs as
    one batch of 2N."""
    passes = tta_passes(tta)
    if len(passes) == 1:
        probs, heads = predict(images)
        return probs.float(), heads.float()
    n, h, w = images.shape[0], images.shape[-2], images.shape[-1]
    prob_sum = torch.zeros((n, h, w), dtype=torch.float32)
    head_sum = torch.zeros(n, dtype=torch.float32)
    for scale in sorted({s for s, _ in passes}):
        x = images if scale == 1.0 else _resized(images, (round(h * scale), round(w * scale)))
        probs, heads = predict(torch.cat([x, torch.flip(x, dims=(3,))]))
        probs, heads = probs.float().cpu(), heads.float().cpu()
        pair = probs[:n] + torch.flip(probs[n:], dims=(2,))
        if pair.shape[-2:] != (h, w):
            pair = F.interpolate(
                pair[:, None], size=(h, w), mode="bilinear", align_corners=False, antialias=True
            )[:, 0]
        prob_sum += pair
        head_sum += heads[:n] + heads[n:]
    return prob_sum / len(passes), head_sum / len(passes)


def photo_probability(
    prob_map: np.ndarray, head_prob: float, score: str, quantile: float, area: float = FLOOR_AREA
) -> float:
    """A photo's probability of flood damage (see the module docstring): the photo head's
    sigmoid (``head``), the ``quantile`` quantile of the pixel probabilities (``quantile``),
    the larger of the two (``max``: the photo is flooded when the head says so OR when at
    least ``1 - quantile`` of its pixels are at least that likely flood), or
    ``min(head, share / area)`` (``area``: the head says so AND enough of the photo is water;
    ``share`` = fraction of pixels >= :data:`AREA_PIXEL_PROBABILITY`)."""
    if score == "head":
        return float(head_prob)
    if score == "area":
        share = float((prob_map >= AREA_PIXEL_PROBABILITY).mean())
        return min(float(head_prob), min(1.0, share / area))
    q = float(np.quantile(prob_map, quantile))
    return max(float(head_prob), q) if score == "max" else q


def build_segmenter(backbone: str, pretrained: str = "imagenet") -> FloodSegmenter:
    """A segmenter whose backbone carries ImageNet (or no, or a file's) weights."""
    model = FloodSegmenter(backbone)
    if pretrained != "none":
        donor = build_model(backbone, pretrained)
        model.features.load_state_dict(donor.features.state_dict())
    return model
