"""The segmentation detector: a light LR-ASPP decoder and a photo head on the ImageNet backbone.

Network (:class:`FloodSegmenter`), on the same offline ImageNet EfficientNet-Lite0 (or
ResNet-50) backbone as the CAM classifier, built from :func:`damagemap.classify.backbones.build_model`
and tapped at output strides 8, 16 and 32 without changing the backbone:

- *pixel head* (``lraspp``: the Lite R-ASPP of MobileNetV3, Howard et al. 2019, with one more
  stride-16 fusion): the stride-32 features through a 1x1 conv, gated by a sigmoid of their
  global pooling (a cheap squeeze-excitation "ASPP"), upsampled and added to the stride-16
  features, a 3x3 conv, then one logit at stride 8 plus a 1x1 logit of the stride-8 features.
  Its sigmoid is the probability that a pixel is flood or water (FloodNet classes 1
  building-flooded, 3 road-flooded, 5 water; see :func:`damagemap.classify.datasets.water_pixels`).
- *photo head*: global average pooling of the stride-32 features and one linear logit, the
  probability that the photo is flooded (FloodNet's ``flooded`` flag).

A photo's probability (``detections.json`` ``probability``) is, per the model file's
``photo_score``: ``head`` = the photo head's sigmoid, ``quantile`` = the
``photo_quantile`` quantile of the pixel probabilities (``q = 0.99``: 1 % of the photo is at
least that likely flood), ``max`` = the larger of the two (head OR enough flood pixels), or
``area`` = ``min(head, share / photo_area)`` with ``share`` the fraction of the photo's
pixels whose probability is >= 0.5 (a fuzzy AND: the head says flooded AND at least
``threshold * photo_area`` of the photo is water). Which one, the decision ``threshold``
and the ``pixel_threshold`` are chosen on the VALIDATION photos (nadir + oblique renders) by
:func:`calibrate` (``photo_rule``) and stored in the model file; the test split is scored
once, after. :func:`cross_validate` scores a rule leave-one-source-photo-out. A photo's mask is
``pixel probability >= pixel_threshold`` when ``probability >= threshold``, else empty:
standing water in a photo judged not flooded is not damage.

Training (:func:`train_segmenter`): nadir photos (random resized crops, flips, 180-degree
turns, colour jitter) plus cached oblique renders of the *training* photos only
(:mod:`damagemap.classify.oblique`), soft-target BCE + Dice on the stride-8 logits,
class-balanced BCE on the photo logit, AdamW with cosine decay, early blocks frozen, best
epoch on the validation loss kept.
"""

from __future__ import annotations

import dataclasses
import math
import random
import time
import typing
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F

from damagemap.classify.backbones import freeze_batchnorm_of_frozen
from damagemap.classify.segmenter import (
    AREA_PIXEL_PROBABILITY,
    FLOOR_AREA,
    FloodSegmenter,
    build_segmenter,
    photo_probability,
    predict_tta,
    tta_passes,
)
from damagemap.config import TrainSettings
from damagemap.errors import InputError
from damagemap.progress import log, track

if TYPE_CHECKING:
    from damagemap.classify.train import LoopState

#: Candidate quantiles for ``photo_score = quantile`` (chosen on validation).
QUANTILES = (0.9, 0.95, 0.98, 0.99, 0.995)
#: Candidate ``photo_area`` scales of the ``area`` rule (chosen on validation).
AREA_SCALES = (0.02, 0.05, 0.1, 0.2)
PIXEL_THRESHOLDS = tuple(round(0.05 + 0.05 * i, 2) for i in range(19))  # 0.05 .. 0.95
#: The pixel threshold is the most precise one whose pooled validation recall is at least
#: this (the targets ask for precision at a recall >= 60 %; 70 % leaves a margin).
MIN_PIXEL_RECALL = 0.7
#: Photo decision rules of :func:`calibrate`: ``f1`` (photo score and threshold by photo F1 on
#: validation), ``recall`` (the most precise photo score and threshold whose validation
#: recall is at least :data:`MIN_PHOTO_RECALL`; ties -> the lowest threshold), ``area``
#: (``recall`` over the head and the ``area`` scores), ``fixed`` (head >= 0.5, nothing
#: tuned) or ``floor`` (``area`` at :data:`FLOOR_AREA` and 0.5, nothing tuned).
PHOTO_RULES: tuple[str, ...] = typing.get_args(typing.get_type_hints(TrainSettings)["photo_rule"])
MIN_PHOTO_RECALL = 0.9
#: Learning-rate schedules of :func:`train_segmenter`: cosine decay over the epochs, or over
#: whichever of the epochs and the time budget runs out first.
LR_SCHEDULES: tuple[str, ...] = typing.get_args(typing.get_type_hints(TrainSettings)["lr_schedule"])
#: The training settings' defaults (one source: :class:`damagemap.config.TrainSettings`).
_TRAIN_DEFAULTS = TrainSettings()


def _initial_segmenter(backbone: str, pretrained: str) -> FloodSegmenter:
    """:func:`build_segmenter`, or every weight of a segment model file named by ``pretrained``
    (to continue training a segmenter)."""
    path = Path(pretrained)
    if pretrained not in ("imagenet", "none") and path.suffix == ".safetensors" and path.is_file():
        from damagemap.classify.modelfile import load_meta, load_model

        if load_meta(path).method == "segment":
            model, meta = load_model(path)
            if meta.backbone != backbone:
                raise InputError(f"{path} is a {meta.backbone} segmenter, not {backbone}")
            return model.train()  # type: ignore[no-any-return]
    return build_segmenter(backbone, pretrained)


def _as_rng_state(state: Any) -> tuple[Any, ...]:
    """A ``random.Random`` state back from a checkpoint (lists -> tuples)."""
    version, internal, gauss = state
    return (int(version), tuple(int(v) for v in internal), gauss)


# -- data ------------------------------------------------------------------------------------


@dataclass
class SegItem:
    """One training/evaluation image in memory: uint8 (3, H, W), 0/1 water (H, W), label."""

    key: str
    image: torch.Tensor
    water: torch.Tensor
    #: Photo label (1 = flooded).
    label: int
    #: Whether the pixel target is known (FloodNet photos without a mask: photo loss only).
    has_mask: bool
    #: Flood truth for scoring: ``water`` in a flooded photo, nothing otherwise.
    truth: torch.Tensor
    oblique: bool = False
    source: str = ""


def _resize_pair(
    img: np.ndarray, mask: np.ndarray, long_side: int
) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    h, w = mask.shape
    scale = long_side / max(w, h)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    if size != (w, h):
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        mask = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
    return img, mask


def nadir_item(sample: Any, long_side: int) -> SegItem:
    from damagemap.classify.datasets import flood_truth
    from damagemap.classify.oblique import load_source

    img, water = load_source(sample, 10_000)
    h, w = water.shape
    truth = flood_truth(sample, (w, h))
    if truth.shape != (h, w):
        import cv2

        truth = cv2.resize(truth, (w, h), interpolation=cv2.INTER_NEAREST)
    img, water = _resize_pair(img, water, long_side)
    _, truth = _resize_pair(np.zeros((h, w, 3), np.uint8), truth, long_side)
    return SegItem(
        sample.key,
        torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).contiguous(),
        torch.from_numpy(water),
        int(sample.label),
        sample.mask is not None,
        torch.from_numpy(truth),
        oblique=False,
        source=sample.key,
    )


def render_item(render: Any, sample: Any, long_side: int) -> SegItem:
    import cv2

    bgr = cv2.imread(str(render.image), cv2.IMREAD_COLOR)
    water = cv2.imread(str(render.mask), cv2.IMREAD_GRAYSCALE)
    if bgr is None or water is None:
        raise InputError(f"cannot read render {render.image}")
    img, water = _resize_pair(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), water, long_side)
    water = (water > 0).astype(np.uint8)
    is_floodnet = sample.mask_classes is not None
    truth = water if (render.label == 1 or not is_floodnet) else np.zeros_like(water)
    return SegItem(
        f"{render.source}#v{render.index}",
        torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).contiguous(),
        torch.from_numpy(np.ascontiguousarray(water)),
        int(render.label),
        sample.mask is not None,
        torch.from_numpy(np.ascontiguousarray(truth)),
        oblique=True,
        source=render.source,
    )


def _augment(
    item: SegItem, out_hw: tuple[int, int], rng: random.Random, nadir_flips: bool, jitter: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random resized crop to ``out_hw`` + flips (+ 180-degree turns for nadir) + colour."""
    img, water = item.image, item.water
    _, h, w = img.shape
    oh, ow = out_hw
    smin = 0.35 if not item.oblique else 0.6
    for _ in range(10):
        area = rng.uniform(smin, 1.0) * h * w
        ratio = (ow / oh) * math.exp(rng.uniform(-0.15, 0.15))
        cw = round(math.sqrt(area * ratio))
        ch = round(math.sqrt(area / ratio))
        if cw <= w and ch <= h:
            break
    else:
        cw, ch = w, h
    x0, y0 = rng.randint(0, w - cw), rng.randint(0, h - ch)
    crop = img[:, y0 : y0 + ch, x0 : x0 + cw].float()[None]
    wcrop = water[y0 : y0 + ch, x0 : x0 + cw].float()[None, None]
    crop = F.interpolate(crop, size=out_hw, mode="bilinear", align_corners=False, antialias=True)
    wcrop = F.interpolate(wcrop, size=out_hw, mode="nearest")
    if rng.random() < 0.5:
        crop, wcrop = crop.flip(-1), wcrop.flip(-1)
    if nadir_flips and not item.oblique and rng.random() < 0.5:
        crop, wcrop = crop.flip(-2), wcrop.flip(-2)
    if jitter > 0:
        b = 1 + rng.uniform(-jitter, jitter)
        c = 1 + rng.uniform(-jitter, jitter)
        s = 1 + rng.uniform(-jitter, jitter)
        mean = crop.mean()
        crop = (crop - mean) * c + mean * b
        grey = crop.mean(dim=1, keepdim=True)
        crop = grey + (crop - grey) * s
    return crop[0].clamp(0, 255) / 255.0, wcrop[0, 0]


def _loss(
    pixel: torch.Tensor,
    photo: torch.Tensor,
    water: torch.Tensor,
    has_mask: torch.Tensor,
    labels: torch.Tensor,
    photo_pos_weight: float,
) -> torch.Tensor:
    """Soft-target BCE + Dice on the stride-8 logits (photos with masks) + photo BCE."""
    target = F.adaptive_avg_pool2d(water[:, None], (int(pixel.shape[-2]), int(pixel.shape[-1])))
    sel = has_mask.bool()
    loss = F.binary_cross_entropy_with_logits(
        photo, labels.float(), pos_weight=torch.tensor(photo_pos_weight)
    )
    if sel.any():
        p, t = pixel[sel], target[sel]
        bce = F.binary_cross_entropy_with_logits(p, t)
        prob = torch.sigmoid(p)
        inter = (prob * t).sum()
        dice = 1 - (2 * inter + 1) / (prob.sum() + t.sum() + 1)
        loss = loss + bce + 0.5 * dice
    return loss


# -- evaluation and calibration -------------------------------------------------------------


@torch.no_grad()
def predict_items(
    model: FloodSegmenter, items: list[SegItem], batch_size: int = 8, tta: str = "none"
) -> list[tuple[np.ndarray, float]]:
    """(pixel probability map at the item's size, photo-head probability) per item, under
    test-time augmentation ``tta`` (:func:`predict_tta`), as ``detect`` computes them."""
    was = model.training
    model.eval()
    groups: dict[tuple[int, int], list[int]] = {}
    for i, it in enumerate(items):
        groups.setdefault(tuple(it.image.shape[1:]), []).append(i)  # type: ignore[arg-type]
    out: list[tuple[np.ndarray, float]] = [(np.zeros(0), 0.0)] * len(items)
    for idx in groups.values():
        for start in range(0, len(idx), batch_size):
            part = idx[start : start + batch_size]
            probs, heads = predict_tta(
                model.predict, torch.stack([items[i].image for i in part]), tta
            )
            for j, i in enumerate(part):
                out[i] = (probs[j].numpy().astype(np.float32), float(heads[j]))
    model.train(was)
    return out


@dataclass
class Calibration:
    """Decision settings chosen on validation photos."""

    photo_score: str = "head"
    photo_quantile: float = 0.99
    threshold: float = 0.5
    pixel_threshold: float = 0.5
    #: What the choice scored on validation.
    scores: dict[str, Any] = field(default_factory=dict)
    #: ``photo_score = area``: the water share at which the area score reaches 1.
    photo_area: float = FLOOR_AREA

    def probability(self, prob_map: np.ndarray, head_prob: float) -> float:
        """The photo probability these settings define (:func:`photo_probability`)."""
        return photo_probability(
            prob_map, head_prob, self.photo_score, self.photo_quantile, self.photo_area
        )


def _f1(tp: int, fp: int, fn: int) -> float:
    return 2 * tp / (2 * tp + fp + fn) if tp else 0.0


def _best_threshold(labels: np.ndarray, scores: np.ndarray) -> tuple[float, float]:
    """(threshold, F1) maximising photo F1; ties -> the higher threshold (more precise)."""
    cands = np.unique(scores)
    mids = np.concatenate([[0.5], (cands[:-1] + cands[1:]) / 2 if len(cands) > 1 else []])
    best = (0.5, -1.0)
    for t in sorted(set(float(m) for m in mids)):
        pred = scores >= t
        tp = int((pred & (labels == 1)).sum())
        fp = int((pred & (labels == 0)).sum())
        fn = int((~pred & (labels == 1)).sum())
        f1 = _f1(tp, fp, fn)
        if f1 >= best[1]:
            best = (t, f1)
    return float(min(max(best[0], 1e-4), 0.9999)), best[1]


def _recall_threshold(
    labels: np.ndarray, scores: np.ndarray, min_recall: float
) -> tuple[float, float, float]:
    """(threshold, precision, recall): the most precise threshold whose recall is at least
    ``min_recall``; ties -> the higher recall, then the LOWER threshold (a margin for photos
    unlike the validation ones). Candidates: midpoints between distinct scores and 0.5."""
    cands = np.unique(scores)
    mids = set(float(m) for m in ((cands[:-1] + cands[1:]) / 2 if len(cands) > 1 else []))
    mids.add(0.5)
    best: tuple[float, float, float] | None = None  # (precision, recall, -threshold)
    for t in sorted(mids):
        pred = scores >= t
        tp = int((pred & (labels == 1)).sum())
        fp = int((pred & (labels == 0)).sum())
        fn = int((~pred & (labels == 1)).sum())
        rec = tp / (tp + fn) if tp + fn else 0.0
        prec = tp / (tp + fp) if tp + fp else 0.0
        if rec >= min_recall and (best is None or (prec, rec, -t) > best):
            best = (prec, rec, -t)
    if best is None:  # no threshold reaches the recall: the one that finds the most
        t = float(cands.min()) if len(cands) else 0.5
        pred = scores >= t
        tp = int((pred & (labels == 1)).sum())
        best = (tp / max(1, int(pred.sum())), tp / max(1, int((labels == 1).sum())), -t)
    prec, rec, neg_t = best
    return float(min(max(-neg_t, 1e-4), 0.9999)), prec, rec


@dataclass
class ItemStats:
    """What calibration needs of one validation item, computed once: its label, photo-head
    probability, pixel-probability quantiles (:data:`QUANTILES`), water share (pixels >=
    :data:`AREA_PIXEL_PROBABILITY`) and, per pixel threshold, (tp, fp, fn) of its mask
    against the flood truth when the photo is judged flooded (fn = truth when it is not)."""

    label: int
    head: float
    quantiles: dict[float, float]
    share: float
    counts: dict[float, tuple[int, int, int]]
    truth_pixels: int

    def score(self, score: str, param: float) -> float:
        if score == "head":
            return self.head
        if score == "area":
            return min(self.head, min(1.0, self.share / param))
        q = self.quantiles[param]
        return max(self.head, q) if score == "max" else q


def item_stats(items: list[SegItem], preds: list[tuple[np.ndarray, float]]) -> list[ItemStats]:
    """:class:`ItemStats` of each (item, prediction)."""
    out = []
    for it, (m, h) in zip(items, preds, strict=True):
        truth = it.truth.numpy().astype(bool)
        qs = np.quantile(m, QUANTILES)
        counts = {}
        n_truth = int(truth.sum())
        for pt in PIXEL_THRESHOLDS:
            pred = m >= pt
            tp = int((pred & truth).sum())
            counts[pt] = (tp, int(pred.sum()) - tp, n_truth - tp)
        out.append(
            ItemStats(
                int(it.label),
                float(h),
                {q: float(v) for q, v in zip(QUANTILES, qs, strict=True)},
                float((m >= AREA_PIXEL_PROBABILITY).mean()),
                counts,
                n_truth,
            )
        )
    return out


def calibrate(
    items: list[SegItem],
    preds: list[tuple[np.ndarray, float]],
    photo_rule: str = _TRAIN_DEFAULTS.photo_rule,
    min_photo_recall: float = MIN_PHOTO_RECALL,
) -> Calibration:
    """Choose the photo score, decision threshold and pixel threshold on validation items.

    Photo decision (``photo_rule``): ``f1`` = the photo score (``head`` or a ``quantile``)
    and threshold with the best photo F1; ``recall`` = among ``head``, ``quantile`` and
    ``max`` (head OR enough flood pixels) at every quantile, the most precise score and
    threshold whose photo recall is at least ``min_photo_recall`` (ties: higher recall, then
    ``head``, then the lower threshold); ``area`` = the same over ``head`` and ``area`` at
    every :data:`AREA_SCALES`; ``fixed`` = head at 0.5; ``floor`` = ``area`` at
    :data:`FLOOR_AREA` and 0.5 (nothing tuned). Then the pixel threshold: the most precise one
    (pooled pixels of the gated masks against the flood truth) whose recall is at least
    :data:`MIN_PIXEL_RECALL`; the IoU-best one when none reaches that recall."""
    return calibrate_stats(item_stats(items, preds), photo_rule, min_photo_recall)


def calibrate_stats(
    stats: list[ItemStats],
    photo_rule: str = _TRAIN_DEFAULTS.photo_rule,
    min_photo_recall: float = MIN_PHOTO_RECALL,
) -> Calibration:
    """:func:`calibrate` on precomputed :func:`item_stats`."""
    if photo_rule not in PHOTO_RULES:
        raise InputError(f"photo_rule must be one of {', '.join(PHOTO_RULES)}, got {photo_rule!r}")
    score, param, thr, table = _choose_photo_score(stats, photo_rule, min_photo_recall)
    quantile = param if score in ("quantile", "max") else 0.99
    area = param if score == "area" else FLOOR_AREA
    gate = [st.score(score, param) >= thr for st in stats]
    prec_by_t, rec_by_t, iou_by_t = _gated_pixel_scores(stats, gate)
    ok = [t for t in PIXEL_THRESHOLDS if rec_by_t[t] >= MIN_PIXEL_RECALL]
    if ok:
        pixel_t = max(ok, key=lambda k: (prec_by_t[k], iou_by_t[k], -k))
    else:
        pixel_t = max(iou_by_t, key=lambda k: (iou_by_t[k], k))
    rule_text = {
        "f1": "max photo F1",
        "recall": f"max photo precision at recall >= {min_photo_recall}",
        "area": f"max photo precision at recall >= {min_photo_recall} (head or area scores)",
        "fixed": "photo head >= 0.5",
        "floor": f"photo head >= 0.5 and >= {FLOOR_AREA / 2:.0%} of pixels >= "
        f"{AREA_PIXEL_PROBABILITY}",
    }[photo_rule]
    return Calibration(
        score,
        quantile,
        thr,
        pixel_t,
        {
            ("photo_f1_by_score" if photo_rule == "f1" else "photo_by_score"): table,
            "photo_rule": rule_text,
            "rule": f"max pixel precision at recall >= {MIN_PIXEL_RECALL}",
            "gated_by_pixel_threshold": {
                str(t): {
                    "precision": round(prec_by_t[t], 4),
                    "recall": round(rec_by_t[t], 4),
                    "iou": round(iou_by_t[t], 4),
                }
                for t in PIXEL_THRESHOLDS
            },
        },
        area,
    )


def _photo_options(photo_rule: str) -> list[tuple[str, float]]:
    """The (photo score, parameter) candidates of ``photo_rule``, in order of preference."""
    if photo_rule in ("fixed", "floor"):
        return [("head", 0.0)] if photo_rule == "fixed" else [("area", FLOOR_AREA)]
    if photo_rule == "area":
        return [("head", 0.0)] + [("area", a) for a in AREA_SCALES]
    options = [("head", 0.0)] + [("quantile", q) for q in QUANTILES]
    if photo_rule == "recall":
        options += [("max", q) for q in QUANTILES]
    return options


def _choose_photo_score(
    stats: list[ItemStats], photo_rule: str, min_photo_recall: float
) -> tuple[str, float, float, dict[str, Any]]:
    """(photo score, its parameter, threshold, what each candidate scored) by
    ``photo_rule`` (see :func:`calibrate`)."""
    labels = np.array([st.label for st in stats])
    best: tuple[float, ...] = (-1.0,)
    score, param, thr = "head", 0.0, 0.5
    table: dict[str, Any] = {}
    for rank, (sc, qq) in enumerate(_photo_options(photo_rule)):
        s = np.array([st.score(sc, qq) for st in stats])
        name = f"{sc}{'' if sc == 'head' else f'@{qq}'}"
        if photo_rule == "f1":
            t, f1 = _best_threshold(labels, s)
            table[name] = round(f1, 4)
            key: tuple[float, ...] = (f1,)
        else:
            if photo_rule in ("fixed", "floor"):
                t = 0.5
                pred = s >= t
                tp = int((pred & (labels == 1)).sum())
                prec = tp / max(1, int(pred.sum()))
                rec = tp / max(1, int((labels == 1).sum()))
            else:
                t, prec, rec = _recall_threshold(labels, s, min_photo_recall)
            table[name] = {
                "threshold": round(t, 4),
                "precision": round(prec, 4),
                "recall": round(rec, 4),
            }
            key = (float(rec >= min_photo_recall), prec, rec, -rank)
        if key > best:
            best = key
            score, param, thr = sc, qq, t
    return score, param, thr, table


def _gated_pixel_scores(
    stats: list[ItemStats], gate: list[bool]
) -> tuple[dict[float, float], dict[float, float], dict[float, float]]:
    """Pooled pixel (precision, recall, IoU) per :data:`PIXEL_THRESHOLDS` of the masks of
    the photos ``gate`` judges flooded (the others' flood truth counts as missed)."""
    iou_by_t: dict[float, float] = {}
    prec_by_t: dict[float, float] = {}
    rec_by_t: dict[float, float] = {}
    for pt in PIXEL_THRESHOLDS:
        tp = fp = fn = 0
        for st, g in zip(stats, gate, strict=True):
            if g:
                a, b, c = st.counts[pt]
                tp, fp, fn = tp + a, fp + b, fn + c
            else:
                fn += st.truth_pixels
        iou_by_t[pt] = tp / (tp + fp + fn) if tp + fp + fn else 0.0
        prec_by_t[pt] = tp / (tp + fp) if tp + fp else 0.0
        rec_by_t[pt] = tp / (tp + fn) if tp + fn else 0.0
    return prec_by_t, rec_by_t, iou_by_t


def cross_validate(
    items: list[SegItem],
    preds: list[tuple[np.ndarray, float]],
    photo_rule: str,
    min_photo_recall: float = MIN_PHOTO_RECALL,
) -> dict[str, Any]:
    """Leave-one-source-photo-out score of a photo rule: for each source photo, the rule's
    thresholds are chosen (:func:`calibrate`) on the items of every OTHER source photo and
    applied to this photo's items (the photo and its renders). Returns out-of-fold photo
    precision / recall (tp, fp, fn, tn) and pooled pixel precision / recall / IoU for
    ``nadir``, ``oblique`` and ``all`` items, and the thresholds chosen per fold."""
    stats = item_stats(items, preds)
    sources = sorted({it.source for it in items})
    acc = {
        k: dict.fromkeys(("tp", "fp", "fn", "tn", "ptp", "pfp", "pfn"), 0)
        for k in ("nadir", "oblique", "all")
    }
    folds = []
    for src in sources:
        held = [i for i, it in enumerate(items) if it.source == src]
        rest = [st for it, st in zip(items, stats, strict=True) if it.source != src]
        if not any(st.label for st in rest) or all(st.label for st in rest):
            raise InputError("cross-validation needs flooded and not-flooded photos in every fold")
        cal = calibrate_stats(rest, photo_rule, min_photo_recall)
        param = cal.photo_area if cal.photo_score == "area" else cal.photo_quantile
        folds.append(
            {
                "source": src,
                "score": cal.photo_score,
                "param": param,
                "threshold": cal.threshold,
                "pixel_threshold": cal.pixel_threshold,
            }
        )
        for i in held:
            st = stats[i]
            flooded = st.score(cal.photo_score, param) >= cal.threshold
            a, b, c = st.counts[cal.pixel_threshold] if flooded else (0, 0, st.truth_pixels)
            for k in ("oblique" if items[i].oblique else "nadir", "all"):
                r = acc[k]
                r[
                    "tp"
                    if st.label and flooded
                    else "fp"
                    if flooded
                    else "fn"
                    if st.label
                    else "tn"
                ] += 1
                r["ptp"] += a
                r["pfp"] += b
                r["pfn"] += c
    out: dict[str, Any] = {"rule": photo_rule, "folds": folds}
    for k, r in acc.items():
        tp, fp, fn = r["tp"], r["fp"], r["fn"]
        ptp, pfp, pfn = r["ptp"], r["pfp"], r["pfn"]
        out[k] = {
            **r,
            "photo_precision": tp / (tp + fp) if tp + fp else None,
            "photo_recall": tp / (tp + fn) if tp + fn else None,
            "pixel_precision": ptp / (ptp + pfp) if ptp + pfp else None,
            "pixel_recall": ptp / (ptp + pfn) if ptp + pfn else None,
            "pixel_iou": ptp / (ptp + pfp + pfn) if ptp + pfp + pfn else None,
        }
    return out


def recalibrate(
    model_path: str | Path,
    dataset: Any,
    render_root: str | Path | None = None,
    render_settings: Any = None,
    photo_rule: str = _TRAIN_DEFAULTS.photo_rule,
    score_test: bool = True,
    tta: str | None = None,
) -> dict[str, Any]:
    """Re-choose a segment model's thresholds on its validation photos (nadir + oblique
    renders of the validation photos) with :func:`calibrate` (``photo_rule``), rescore val
    (and test unless ``score_test`` is false: its metrics are then dropped) and rewrite the
    model description; the weights are unchanged. ``tta``: the test-time augmentation the
    probabilities are computed with and the model file records (its ``tta``, the default of
    ``detect``); None keeps the model's own."""
    import json

    from damagemap.classify.modelfile import ModelMeta, load_model, meta_path
    from damagemap.classify.oblique import RenderSettings, render_set, split_renders
    from damagemap.classify.train import split_path
    from damagemap.workdir import write_json_atomic

    model_path = Path(model_path)
    model, meta = load_model(model_path)
    split = json.loads(split_path(model_path).read_text(encoding="utf-8"))
    by_key = {s.key: s for s in dataset.samples}
    items: dict[str, list[SegItem]] = {
        part: [nadir_item(by_key[k], meta.input_size) for k in split[part]]
        for part in (("val", "test") if score_test else ("val",))
    }
    if render_root is not None:
        recorded = (meta.training.get("oblique_renders") or {}).get("settings")
        rs = render_settings or (
            RenderSettings(**recorded)
            if recorded
            else RenderSettings(seed=int(split.get("seed", 0)))
        )
        parts = split_renders(
            render_set(dataset.samples, render_root, rs),
            {k: split[k] for k in ("train", "val", "test")},
        )
        for part in items:
            items[part] += [render_item(r, by_key[r.source], meta.input_size) for r in parts[part]]
    tta = meta.tta if tta is None else tta
    tta_passes(tta)  # validates
    preds = {part: predict_items(model, items[part], tta=tta) for part in items}
    cal = calibrate(items["val"], preds["val"], photo_rule=photo_rule)
    metrics: dict[str, Any] = {"calibration": cal.scores}
    for part in items:
        for kind, sel in (("nadir", False), ("oblique", True)):
            chosen = [i for i, it in enumerate(items[part]) if it.oblique == sel]
            if chosen:
                metrics[f"{part}_{kind}"] = score_items(
                    [items[part][i] for i in chosen], [preds[part][i] for i in chosen], cal
                )
    mp = meta_path(model_path)
    data = json.loads(mp.read_text(encoding="utf-8"))
    data.update(
        {
            "threshold": cal.threshold,
            "pixel_threshold": cal.pixel_threshold,
            "photo_score": cal.photo_score,
            "photo_quantile": cal.photo_quantile,
            "photo_area": cal.photo_area,
            "tta": tta,
            "metrics": metrics,
        }
    )
    data["training"] = {**data.get("training", {}), "photo_rule": photo_rule}
    data["training"]["recalibrated"] = True
    data["segment"] = ModelMeta.from_json(data, str(mp)).to_json()["segment"]  # the definition
    write_json_atomic(mp, data)
    return metrics


def score_items(
    items: list[SegItem], preds: list[tuple[np.ndarray, float]], cal: Calibration
) -> dict[str, Any]:
    """Photo accuracy/precision/recall and pooled pixel precision/recall/IoU of the gated
    masks against the flood truth, beside marking the whole photo of every flooded photo."""
    from damagemap.classify.train import binary_metrics

    probs = [cal.probability(m, h) for m, h in preds]
    photo = binary_metrics([it.label for it in items], probs, cal.threshold)
    tp = fp = fn = 0
    truth_total = 0
    pixels_flooded = 0
    for it, (m, _), p in zip(items, preds, probs, strict=True):
        truth = it.truth.numpy().astype(bool)
        pred = (m >= cal.pixel_threshold) if p >= cal.threshold else np.zeros_like(truth)
        tp += int((pred & truth).sum())
        fp += int((pred & ~truth).sum())
        fn += int((~pred & truth).sum())
        truth_total += int(truth.sum())
        if it.label == 1:
            pixels_flooded += truth.size
    return {
        "photo": photo,
        "pixel_precision": tp / (tp + fp) if tp + fp else None,
        "pixel_recall": tp / (tp + fn) if tp + fn else None,
        "pixel_iou": tp / (tp + fp + fn) if tp + fp + fn else None,
        "whole_photo_precision": truth_total / pixels_flooded if pixels_flooded else None,
    }


# -- training --------------------------------------------------------------------------------


def train_segmenter(
    dataset: Any,
    settings: Any,
    out_model_path: str | Path,
    render_root: str | Path | None = None,
    render_settings: Any = None,
    photo_rule: str | None = None,
    lr_schedule: str | None = None,
) -> Any:
    """Train a :class:`FloodSegmenter` on ``dataset`` (+ oblique renders of its training
    photos when ``render_root`` is given) and write the model file; returns a TrainResult.

    ``settings.pretrained`` may also name a segment model file: training then starts from
    all of its weights (backbone and heads). ``photo_rule`` (:func:`calibrate`'s) and
    ``lr_schedule`` (``epochs`` = cosine decay over ``settings.epochs``; ``time`` = over
    whichever of the epochs and ``settings.time_budget_s`` runs out first, so a run the
    budget stops still ends at a low learning rate) default to the settings' own and, given,
    replace them. A checkpoint ``NAME.ckpt.pt`` is written
    after every epoch; ``settings.resume`` continues from it when the settings and split
    match (it is kept when the time budget stopped training, removed otherwise)."""
    from damagemap.classify.datasets import split_dataset
    from damagemap.classify.modelfile import save_model
    from damagemap.classify.train import (
        choose_threads,
        finish_checkpoint,
        resolve_device,
        split_path,
    )
    from damagemap.workdir import write_json_atomic

    settings = _segment_settings(settings, photo_rule, lr_schedule)
    started = time.perf_counter()
    out_model_path = Path(out_model_path)
    if out_model_path.suffix != ".safetensors":
        raise InputError(f"model file must end in .safetensors: {out_model_path}")
    if not any(s.mask is not None for s in dataset.samples):
        raise InputError(
            "the segment method needs pixel masks (FloodNet masks/ or a simulated flight's truth)"
        )
    threads = choose_threads(settings.num_threads)
    torch.set_num_threads(threads)
    torch.manual_seed(settings.seed)
    rng = random.Random(settings.seed)
    device = resolve_device(settings.device)
    was_det = torch.are_deterministic_algorithms_enabled()
    if settings.deterministic:
        torch.use_deterministic_algorithms(True)
    try:
        split = split_dataset(
            dataset.samples, settings.seed, settings.val_fraction, settings.test_fraction
        )
        write_json_atomic(split_path(out_model_path), {"seed": settings.seed, **split})
        items, renders = _load_seg_items(dataset, settings, split, render_root, render_settings)
        run = _segment_run(settings, items, out_model_path, split, device, threads, rng, started)
        loop = _resume_segment(run)
        _segment_epochs(run, loop)
        run.model.load_state_dict(loop.best_state)
        run.model.eval()
        cal, metrics = _calibrate_and_score(run.model, items, settings.photo_rule)
        seconds = time.perf_counter() - started
        meta = _segment_meta(
            run, loop, dataset, renders, cal, metrics, seconds, split_path(out_model_path).name
        )
        save_model(run.model, meta, out_model_path, half=settings.half)
        finish_checkpoint(run.ckpt, loop.stopped_by, loop.epoch)
    finally:
        torch.use_deterministic_algorithms(was_det)
    return loop.result(out_model_path, metrics, seconds, split)


def _segment_settings(settings: Any, photo_rule: str | None, lr_schedule: str | None) -> Any:
    """``settings`` with ``photo_rule`` and ``lr_schedule`` (the settings' own when None),
    both checked."""
    photo_rule = settings.photo_rule if photo_rule is None else photo_rule
    lr_schedule = settings.lr_schedule if lr_schedule is None else lr_schedule
    if photo_rule not in PHOTO_RULES:
        raise InputError(f"photo_rule must be one of {', '.join(PHOTO_RULES)}, got {photo_rule!r}")
    if lr_schedule not in LR_SCHEDULES:
        raise InputError(
            f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {lr_schedule!r}"
        )
    return dataclasses.replace(settings, photo_rule=photo_rule, lr_schedule=lr_schedule)


def _load_seg_items(
    dataset: Any,
    settings: Any,
    split: dict[str, list[str]],
    render_root: str | Path | None,
    render_settings: Any,
) -> tuple[dict[str, list[SegItem]], tuple[Any, int] | None]:
    """The items of each split part in memory (training ones at 1.25x the input size, for
    the random crops): its nadir photos, then the oblique renders of those photos when
    ``render_root`` is given; and (render settings, number of renders), None without."""
    by_key = {s.key: s for s in dataset.samples}
    long_side = settings.input_size
    cache_side = round(long_side * 1.25)
    items: dict[str, list[SegItem]] = {}
    for part in ("train", "val", "test"):
        cache = cache_side if part == "train" else long_side
        items[part] = [
            nadir_item(by_key[k], cache)
            for k in track(split[part], f"load {part}", total=len(split[part]), unit="photo")
        ]
    if render_root is None:
        return items, None
    from damagemap.classify.oblique import RenderSettings, render_set, split_renders

    rs = render_settings or RenderSettings(
        views_per_photo=max(1, settings.oblique_views), seed=settings.seed
    )
    renders = render_set(dataset.samples, render_root, rs)
    by_part = split_renders(renders, split)
    for part in ("train", "val", "test"):
        cache = cache_side if part == "train" else long_side
        for r in by_part[part]:
            items[part].append(render_item(r, by_key[r.source], cache))
    return items, (rs, len(renders))


@dataclass
class _SegmentRun:
    """What one segmenter training run holds fixed while its epochs go by."""

    settings: Any
    split: dict[str, list[str]]
    items: dict[str, list[SegItem]]
    model: FloodSegmenter
    opt: torch.optim.Optimizer
    base_lrs: list[float]
    train_items: list[SegItem]
    #: The items early stopping watches: validation, or training when there are none.
    val_items: list[SegItem]
    #: Times each training item is shown per epoch (3 for flooded, 1 otherwise).
    weights: list[int]
    photo_pos_weight: float
    #: (height, width) of the training crops.
    out_hw: tuple[int, int]
    device: torch.device
    threads: int
    rng: random.Random
    started: float
    ckpt: Path
    ckpt_key: dict[str, Any]


def _segment_run(
    settings: Any,
    items: dict[str, list[SegItem]],
    out_model_path: Path,
    split: dict[str, list[str]],
    device: torch.device,
    threads: int,
    rng: random.Random,
    started: float,
) -> _SegmentRun:
    """The class balance, the network (early stages frozen) and its AdamW optimizer (heads
    at ``lr``, unfrozen stages at ``lr * backbone_lr_factor``)."""
    from damagemap.classify.train import checkpoint_path

    train_items = items["train"]
    if len({it.label for it in train_items}) < 2:
        raise InputError("training split needs photos of both classes")
    n_pos = sum(it.label for it in train_items)
    model = _initial_segmenter(settings.backbone, settings.pretrained).to(device)
    stages = model._stages()
    frozen = min(settings.frozen_blocks, len(stages))
    for i, (stage, _) in enumerate(stages):
        for p in stage.parameters():
            p.requires_grad = i >= frozen
    backbone_params = [p for s, _ in stages[frozen:] for p in s.parameters()]
    backbone_ids = {id(p) for s, _ in stages for p in s.parameters()}
    head_params = [p for p in model.parameters() if id(p) not in backbone_ids]
    opt = torch.optim.AdamW(
        [
            {"params": head_params, "lr": settings.lr},
            {"params": backbone_params, "lr": settings.lr * settings.backbone_lr_factor},
        ],
        weight_decay=settings.weight_decay,
    )
    long_side = settings.input_size
    return _SegmentRun(
        settings=settings,
        split=split,
        items=items,
        model=model,
        opt=opt,
        base_lrs=[g["lr"] for g in opt.param_groups],
        train_items=train_items,
        val_items=items["val"] or train_items,
        # Flooded photos are rare (FloodNet: 1 in 8): show each flooded item 3x per epoch.
        weights=[3 if it.label == 1 else 1 for it in train_items],
        photo_pos_weight=(len(train_items) - n_pos) / max(1, n_pos),
        out_hw=(round(long_side * 3 / 4) // 8 * 8, long_side // 8 * 8),
        device=device,
        threads=threads,
        rng=rng,
        started=started,
        ckpt=checkpoint_path(out_model_path),
        ckpt_key={"settings": settings.key(), "split": split, "lr_schedule": settings.lr_schedule},
    )


def _resume_segment(run: _SegmentRun) -> LoopState:
    """The loop state (:func:`damagemap.classify.train.start_loop`), with the batch-order
    generator's state restored too when resuming."""
    from damagemap.classify.train import start_loop

    loop, state = start_loop(
        run.ckpt, {"key": run.ckpt_key}, run.model, run.opt, run.device, run.settings.resume
    )
    if state is not None:
        run.rng.setstate(_as_rng_state(state["rng"]))
    return loop


def _segment_epochs(run: _SegmentRun, loop: LoopState) -> None:
    """Train from ``loop.start_epoch`` until the epochs, the time budget or the patience run
    out: cosine decay (by epochs or by time), a validation loss and a checkpoint per epoch."""
    from damagemap.classify.train import set_cosine_lr

    settings = run.settings
    epoch_started = time.perf_counter()
    for epoch in range(loop.start_epoch, settings.epochs):
        loop.epoch = epoch
        prog = epoch / max(1, settings.epochs)
        if (
            settings.lr_schedule == "time"
            and settings.time_budget_s is not None
            and epoch > loop.start_epoch
        ):
            # Progress by time: the budget spent so far plus the next epoch (estimated by
            # the mean epoch of this run) over the budget.
            per_epoch = (time.perf_counter() - epoch_started) / (epoch - loop.start_epoch)
            spent = time.perf_counter() - run.started
            prog = max(prog, min(1.0, (spent + 0.5 * per_epoch) / settings.time_budget_s))
        set_cosine_lr(run.opt, run.base_lrs, prog)
        run.model.train()
        freeze_batchnorm_of_frozen(run.model)
        train_loss, out_of_time = _segment_epoch(run, epoch, _epoch_order(run))
        val_loss = _eval_loss(run.model, run.val_items, run.photo_pos_weight)
        loop.history.append({"epoch": epoch + 1, "train_loss": train_loss, "val_loss": val_loss})
        log.info("epoch %d: train loss %.4f, val loss %.4f", epoch + 1, train_loss, val_loss)
        loop.keep_if_best(epoch, val_loss, run.model)
        loop.save(run.ckpt, run.model, run.opt, rng=run.rng.getstate(), key=run.ckpt_key)
        if out_of_time:
            loop.stopped_by = "time_budget"
            break
        if epoch - loop.best_epoch >= settings.patience:
            loop.stopped_by = "early_stopping"
            break


def _epoch_order(run: _SegmentRun) -> list[int]:
    """The shuffled training item indices of one epoch: every nadir photo (3x flooded) and
    ``oblique_views_per_epoch`` random views of each photo's renders (3x for flooded)."""
    items, rng = run.train_items, run.rng
    order = [i for i, w in enumerate(run.weights) if not items[i].oblique for _ in range(w)]
    by_source: dict[str, list[int]] = {}
    for i, it in enumerate(items):
        if it.oblique:
            by_source.setdefault(it.source, []).append(i)
    for views in by_source.values():
        k = run.settings.oblique_views_per_epoch * (3 if items[views[0]].label else 1)
        order += rng.sample(views, min(k, len(views)))
    rng.shuffle(order)
    return order


def _segment_epoch(run: _SegmentRun, epoch: int, order: list[int]) -> tuple[float, bool]:
    """One pass over ``order`` in augmented batches: (mean training loss, whether the time
    budget ran out, which ends the pass early)."""
    from damagemap.classify.train import optimise_pass

    settings, items, device = run.settings, run.train_items, run.device
    n_batches = math.ceil(len(order) / settings.batch_size)

    def losses() -> Iterator[tuple[torch.Tensor, int]]:
        for b in track(range(n_batches), f"epoch {epoch + 1}/{settings.epochs}", total=n_batches):
            idx = order[b * settings.batch_size : (b + 1) * settings.batch_size]
            pairs = [
                _augment(items[i], run.out_hw, run.rng, settings.vflip, settings.color_jitter)
                for i in idx
            ]
            x = torch.stack([p[0] for p in pairs]).to(device)
            water = torch.stack([p[1] for p in pairs]).to(device)
            has = torch.tensor([items[i].has_mask for i in idx], device=device)
            lab = torch.tensor([items[i].label for i in idx], device=device)
            pixel, photo = run.model(x)
            yield _loss(pixel, photo, water, has, lab, run.photo_pos_weight), len(idx)

    return optimise_pass(losses(), run.opt, settings, run.started)


def _calibrate_and_score(
    model: FloodSegmenter, items: dict[str, list[SegItem]], photo_rule: str
) -> tuple[Calibration, dict[str, Any]]:
    """:func:`calibrate` on the validation items (the training ones when there are none),
    then :func:`score_items` of the val and test nadir and oblique items."""
    val_items = items["val"] or items["train"]
    val_preds = predict_items(model, val_items)
    cal = calibrate(val_items, val_preds, photo_rule=photo_rule)
    metrics: dict[str, Any] = {"calibration": cal.scores}
    for part in ("val", "test"):
        if not items[part]:
            continue
        preds = val_preds if part == "val" else predict_items(model, items[part])
        for kind, sel in (("nadir", False), ("oblique", True)):
            chosen = [i for i, it in enumerate(items[part]) if it.oblique == sel]
            if chosen:
                metrics[f"{part}_{kind}"] = score_items(
                    [items[part][i] for i in chosen], [preds[i] for i in chosen], cal
                )
    return cal, metrics


def _segment_meta(
    run: _SegmentRun,
    loop: LoopState,
    dataset: Any,
    renders: tuple[Any, int] | None,
    cal: Calibration,
    metrics: dict[str, Any],
    seconds: float,
    split_file: str,
) -> Any:
    """The model file description of a trained segmenter, its calibration and its run."""
    from damagemap.classify.modelfile import ModelMeta

    settings, model = run.settings, run.model
    return ModelMeta(
        backbone=settings.backbone,
        classes=list(dataset.classes),
        positive_index=1,
        input_size=settings.input_size,
        mean=list(model.info.mean),
        std=list(model.info.std),
        threshold=cal.threshold,
        method="segment",
        pixel_threshold=cal.pixel_threshold,
        photo_score=cal.photo_score,
        photo_quantile=cal.photo_quantile,
        photo_area=cal.photo_area,
        decoder="lraspp",
        training={
            "data": dataset.source,
            "oblique_renders": (
                None
                if renders is None
                else {"settings": dataclasses.asdict(renders[0]), "count": renders[1]}
            ),
            "settings": dataclasses.asdict(settings),
            "split": {k: len(v) for k, v in run.split.items()},
            "split_file": split_file,
            "items": {k: len(v) for k, v in run.items.items()},
            "best_epoch": loop.best_epoch + 1,
            "epochs_run": loop.epoch + 1,
            "stopped_by": loop.stopped_by,
            "seconds": round(seconds, 1),
            "device": str(run.device),
            "num_threads": run.threads,
            "history": loop.history,
            "lr_schedule": settings.lr_schedule,
            "photo_rule": settings.photo_rule,
        },
        metrics=metrics,
    )


@torch.no_grad()
def _eval_loss(model: FloodSegmenter, items: list[SegItem], photo_pos_weight: float) -> float:
    was = model.training
    model.eval()
    total, n = 0.0, 0
    groups: dict[tuple[int, ...], list[SegItem]] = {}
    for it in items:
        groups.setdefault(tuple(it.image.shape), []).append(it)
    for group in groups.values():
        for start in range(0, len(group), 8):
            part = group[start : start + 8]
            pixel, photo = model(torch.stack([it.image for it in part]))
            loss = _loss(
                pixel,
                photo,
                torch.stack([it.water.float() for it in part]),
                torch.tensor([it.has_mask for it in part]),
                torch.tensor([it.label for it in part]),
                photo_pos_weight,
            )
            total += float(loss) * len(part)
            n += len(part)
    model.train(was)
    return total / max(1, n)
