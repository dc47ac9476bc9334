"""Fine-tuning a flood classifier: augmentation, class balance, early stopping, checkpoints.

:func:`train_classifier` is the Python API (the ``damagemap train`` command and the demo call
it). It splits the photos (seeded, stratified 80/10/10, saved with the model), caches the
decoded, downscaled photos in memory (decoding a JPEG costs more than a CPU forward pass of a
small network at 320 px), fine-tunes with augmentation suited to aerial photos, stops early on
the validation loss, and writes the best epoch as a model file with val/test metrics.

Augmentation: random resized crops, horizontal flips, and for nadir photos vertical flips and
90-degree rotations (an aerial view has no "up"; for oblique photos with a horizon turn
``rotate90``/``vflip`` off), small rotations and colour jitter (sun, haze, camera white
balance). Class imbalance: the cross-entropy is weighted by inverse class frequency.
Training first updates only the head for ``warmup_epochs`` (so random head gradients do not
wreck the pretrained features), then also the backbone except its first ``frozen_blocks``
stages (cheaper on CPU, and early filters transfer unchanged).

Its settings, with their defaults, are :class:`damagemap.config.TrainSettings`.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import random
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image
from torch import nn

from damagemap.classify.backbones import (
    FloodClassifier,
    build_model,
    freeze_batchnorm_of_frozen,
    set_trainable,
)
from damagemap.classify.datasets import PhotoDataset, Sample, split_dataset
from damagemap.classify.modelfile import ModelMeta, save_model
from damagemap.config import TrainSettings
from damagemap.errors import ConfigError, InputError
from damagemap.progress import log, track
from damagemap.workdir import atomic_path, write_json_atomic


@dataclass
class TrainResult:
    model_path: Path
    #: {"val": {...}, "test": {...}} at the model's threshold (see :func:`binary_metrics`).
    metrics: dict[str, Any]
    epochs_run: int
    best_epoch: int
    seconds: float
    split_counts: dict[str, int]
    history: list[dict[str, float]] = field(default_factory=list)
    stopped_by: str = "epochs"


# -- metrics ---------------------------------------------------------------------------------


def roc_auc(labels: Sequence[int], scores: Sequence[float]) -> float | None:
    """Area under the ROC curve (Mann-Whitney U with tie correction); None for one class."""
    y = np.asarray(labels, dtype=int)
    s = np.asarray(scores, dtype=float)
    n_pos, n_neg = int(y.sum()), int((1 - y).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s), dtype=float)
    sorted_s = s[order]
    i = 0
    while i < len(s):  # average ranks over ties
        j = i
        while j + 1 < len(s) and sorted_s[j + 1] == sorted_s[i]:
            j += 1
        ranks[order[i : j + 1]] = (i + j) / 2.0 + 1.0
        i = j + 1
    u = ranks[y == 1].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def binary_metrics(
    labels: Sequence[int], probs: Sequence[float], threshold: float
) -> dict[str, Any]:
    """Accuracy, precision, recall, F1, ROC AUC and the confusion counts."""
    y = np.asarray(labels, dtype=int)
    p = np.asarray(probs, dtype=float)
    pred = (p >= threshold).astype(int)
    tp = int(((pred == 1) & (y == 1)).sum())
    fp = int(((pred == 1) & (y == 0)).sum())
    fn = int(((pred == 0) & (y == 1)).sum())
    tn = int(((pred == 0) & (y == 0)).sum())
    n = len(y)
    precision = tp / (tp + fp) if tp + fp else None
    recall = tp / (tp + fn) if tp + fn else None
    f1 = (
        2 * precision * recall / (precision + recall)
        if precision and recall
        else (0.0 if precision is not None and recall is not None else None)
    )
    return {
        "n": n,
        "positives": int(y.sum()),
        "accuracy": (tp + tn) / n if n else None,
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "roc_auc": roc_auc(y.tolist(), p.tolist()),
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "tn": tn,
        "threshold": threshold,
    }


# -- data ------------------------------------------------------------------------------------


def load_rgb(path: Path, long_side: int) -> torch.Tensor:
    """Photo as uint8 (3, H, W) with its long side = ``long_side`` (aspect kept, no EXIF turn).

    The EXIF orientation is deliberately not applied: detection works on the stored pixels,
    the same ones structure from motion sees.
    """
    try:
        with Image.open(path) as src:
            src.draft("RGB", (long_side, long_side))  # JPEG: decode at a reduced scale, faster
            rgb = src.convert("RGB")
        w, h = rgb.size
        scale = long_side / max(w, h)
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        rgb = rgb.resize(size, Image.Resampling.BILINEAR, reducing_gap=2.0)
        arr = np.asarray(rgb, dtype=np.uint8).copy()
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read photo {path}: {exc}") from None
    return torch.from_numpy(arr).permute(2, 0, 1).contiguous()


class PhotoCache:
    """Decoded, downscaled photos, kept in memory when ``enabled``."""

    def __init__(self, long_side: int, enabled: bool = True) -> None:
        self.long_side = long_side
        self.enabled = enabled
        self._store: dict[Path, torch.Tensor] = {}

    def get(self, path: Path) -> torch.Tensor:
        hit = self._store.get(path)
        if hit is not None:
            return hit
        img = load_rgb(path, self.long_side)
        if self.enabled:
            self._store[path] = img
        return img


def _augmenter(settings: TrainSettings) -> Any:
    from torchvision.transforms import v2

    ops: list[Any] = [
        v2.RandomResizedCrop(
            settings.input_size,
            scale=(settings.crop_scale_min, 1.0),
            ratio=(3 / 4, 4 / 3),
            antialias=True,
        )
    ]
    if settings.hflip:
        ops.append(v2.RandomHorizontalFlip())
    if settings.vflip:
        ops.append(v2.RandomVerticalFlip())
    if settings.rotate_degrees > 0:
        ops.append(v2.RandomRotation(settings.rotate_degrees))
    if settings.color_jitter > 0:
        j = settings.color_jitter
        ops.append(v2.ColorJitter(brightness=j, contrast=j, saturation=j, hue=min(0.05, j / 5)))
    return v2.Compose(ops)


def _train_batches(
    samples: list[Sample], cache: PhotoCache, settings: TrainSettings, rng: random.Random
) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    aug = _augmenter(settings)
    order = list(range(len(samples)))
    rng.shuffle(order)
    for start in range(0, len(order), settings.batch_size):
        idx = order[start : start + settings.batch_size]
        imgs = []
        for i in idx:
            img = aug(cache.get(samples[i].path))
            if settings.rotate90:
                img = torch.rot90(img, rng.randrange(4), dims=(1, 2))
            imgs.append(img)
        yield torch.stack(imgs), torch.tensor([samples[i].label for i in idx])


def _eval_batches(
    samples: list[Sample], cache: PhotoCache, batch_size: int
) -> Iterator[tuple[list[int], torch.Tensor]]:
    """Batches of photos with equal shapes (kept at their aspect ratio), in sample order."""
    groups: dict[tuple[int, int], list[int]] = {}
    images: dict[int, torch.Tensor] = {}
    for i, s in enumerate(samples):
        img = cache.get(s.path)
        images[i] = img
        groups.setdefault((img.shape[1], img.shape[2]), []).append(i)
    for idx in groups.values():
        for start in range(0, len(idx), batch_size):
            part = idx[start : start + batch_size]
            yield part, torch.stack([images[i] for i in part])


@torch.no_grad()
def predict_probabilities(
    model: FloodClassifier,
    samples: list[Sample],
    cache: PhotoCache,
    device: torch.device,
    positive_index: int = 1,
    batch_size: int = 8,
) -> list[float]:
    """Positive-class probability of each sample (softmax), in sample order."""
    was_training = model.training
    model.eval()
    out = [0.0] * len(samples)
    for idx, batch in _eval_batches(samples, cache, batch_size):
        probs = (
            torch.softmax(model(batch.to(device)).float(), dim=1)[:, positive_index].cpu().tolist()
        )
        for i, p in zip(idx, probs, strict=True):
            out[i] = float(p)
    model.train(was_training)
    return out


def _loss_on(
    model: FloodClassifier,
    samples: list[Sample],
    cache: PhotoCache,
    device: torch.device,
    weights: torch.Tensor,
    batch_size: int,
) -> tuple[float, list[float]]:
    probs = predict_probabilities(model, samples, cache, device, batch_size=batch_size)
    y = torch.tensor([s.label for s in samples])
    p = torch.tensor(probs).clamp(1e-6, 1 - 1e-6)
    logp = torch.stack([torch.log(1 - p), torch.log(p)], dim=1)
    loss = nn.functional.nll_loss(logp, y, weight=weights.cpu())
    return float(loss), probs


def choose_threads(requested: int = 0) -> int:
    """Torch CPU threads: ``requested`` if > 0, else the cores left idle by other processes.

    On an oversubscribed machine (load average >= cores), torch's OpenMP threads spin waiting
    for each other and two threads run several times *slower* than one (measured: 11 s vs
    1.7 s for one EfficientNet-Lite0 batch on 2 shared cores), so automatic mode then uses 1.
    """
    if requested > 0:
        return requested
    cores = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = 0.0
    return max(1, min(cores, int(cores - load + 0.5)))


def resolve_device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device cuda requested but CUDA is not available")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def checkpoint_path(model_path: Path) -> Path:
    return Path(model_path).with_suffix(".ckpt.pt")


def save_checkpoint(
    ckpt: Path,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    best_state: dict[str, torch.Tensor],
    best_loss: float,
    best_epoch: int,
    epoch: int,
    history: list[dict[str, float]],
    **extra: Any,
) -> None:
    """The end-of-epoch checkpoint of both trainers; ``extra`` holds the fields that
    :func:`load_checkpoint` must match (settings, split) and trainer-specific state."""
    with atomic_path(ckpt) as tmp:
        torch.save(
            {
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "best_state": best_state,
                "best_loss": best_loss,
                "best_epoch": best_epoch,
                "epoch": epoch,
                "history": history,
                **extra,
            },
            tmp,
        )


def load_checkpoint(
    ckpt: Path,
    match: dict[str, Any],
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    device: torch.device,
) -> dict[str, Any]:
    """Restore ``model`` and ``optimizer`` from a :func:`save_checkpoint` file whose fields
    equal ``match`` (else one InputError line); returns the whole saved state."""
    state: Any = torch.load(ckpt, map_location=device, weights_only=True)
    if any(state.get(k) != v for k, v in match.items()):
        raise InputError(
            f"{ckpt} was written with other settings or data; remove it or drop --resume"
        )
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    log.info("resuming from %s after epoch %d", ckpt, int(state["epoch"]) + 1)
    return dict(state)


def finish_checkpoint(ckpt: Path, stopped_by: str, epoch: int) -> None:
    """Keep the checkpoint when the time budget cut training short (``resume`` continues
    from it), remove it otherwise."""
    if stopped_by == "time_budget":
        log.info("time budget reached after epoch %d; %s kept for --resume", epoch + 1, ckpt)
    else:
        ckpt.unlink(missing_ok=True)


def split_path(model_path: Path) -> Path:
    return Path(model_path).with_suffix(".split.json")


def set_cosine_lr(optimizer: torch.optim.Optimizer, base_lrs: list[float], progress: float) -> None:
    """Each parameter group's learning rate on the cosine from its base (``progress`` 0) to
    0 (``progress`` 1)."""
    for g, lr0 in zip(optimizer.param_groups, base_lrs, strict=True):
        g["lr"] = lr0 * 0.5 * (1 + math.cos(math.pi * progress))


def optimise_pass(
    losses: Iterable[tuple[torch.Tensor, int]],
    optimizer: torch.optim.Optimizer,
    settings: TrainSettings,
    started: float,
) -> tuple[float, bool]:
    """One optimiser step per (batch loss, batch size) of ``losses``, computed as the pass
    draws them: (mean training loss, whether the time budget ran out, which ends the pass
    early)."""
    total, seen = 0.0, 0
    for loss, n in losses:
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        total += float(loss.detach()) * n
        seen += n
        if budget_spent(settings, started):
            return total / max(1, seen), True
    return total / max(1, seen), False


def budget_spent(settings: TrainSettings, started: float) -> bool:
    """Whether a run that began at ``started`` (``time.perf_counter()``) has used up
    ``settings.time_budget_s`` (never, without one)."""
    return (
        settings.time_budget_s is not None
        and time.perf_counter() - started > settings.time_budget_s
    )


@dataclass
class LoopState:
    """What the epoch loop of both trainers carries from epoch to epoch: the best epoch so
    far (weights, loss, index), the history, and how and where the loop ended."""

    best_state: dict[str, torch.Tensor]
    best_loss: float = math.inf
    best_epoch: int = -1
    history: list[dict[str, float]] = field(default_factory=list)
    start_epoch: int = 0
    #: The last epoch run (``start_epoch - 1`` before the first).
    epoch: int = -1
    stopped_by: str = "epochs"

    def keep_if_best(self, epoch: int, val_loss: float, model: nn.Module) -> None:
        if val_loss < self.best_loss:
            self.best_loss, self.best_epoch = val_loss, epoch
            self.best_state = copy.deepcopy(model.state_dict())

    def result(
        self, model_path: Path, metrics: dict[str, Any], seconds: float, split: dict[str, Any]
    ) -> TrainResult:
        """The :class:`TrainResult` of a finished loop (epochs counted from 1)."""
        return TrainResult(
            model_path=model_path,
            metrics=metrics,
            epochs_run=self.epoch + 1,
            best_epoch=self.best_epoch + 1,
            seconds=seconds,
            split_counts={k: len(v) for k, v in split.items()},
            history=self.history,
            stopped_by=self.stopped_by,
        )

    def save(
        self, ckpt: Path, model: nn.Module, optimizer: torch.optim.Optimizer, **extra: Any
    ) -> None:
        """:func:`save_checkpoint` of this state after epoch :attr:`epoch`."""
        save_checkpoint(
            ckpt,
            model,
            optimizer,
            self.best_state,
            self.best_loss,
            self.best_epoch,
            self.epoch,
            self.history,
            **extra,
        )


def start_loop(
    ckpt: Path,
    match: dict[str, Any],
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    device: torch.device,
    resume: bool,
) -> tuple[LoopState, dict[str, Any] | None]:
    """The loop state of a fresh run or (``resume`` and ``ckpt`` exists) the checkpointed
    one, restored by :func:`load_checkpoint`; also returns the checkpoint's whole state (None
    when not resuming) for the trainer's own fields."""
    loop = LoopState(best_state=copy.deepcopy(model.state_dict()))
    state = None
    if resume and ckpt.is_file():
        state = load_checkpoint(ckpt, match, model, optimizer, device)
        loop.best_state = state["best_state"]
        loop.best_loss, loop.best_epoch = float(state["best_loss"]), int(state["best_epoch"])
        loop.history = list(state["history"])
        loop.start_epoch = int(state["epoch"]) + 1
    loop.epoch = loop.start_epoch - 1
    return loop, state


# -- training --------------------------------------------------------------------------------


def train_classifier(
    dataset: PhotoDataset, settings: TrainSettings, out_model_path: str | Path
) -> TrainResult:
    """Fine-tune a classifier on ``dataset`` and write ``out_model_path`` (.safetensors + .json).

    Also writes ``NAME.split.json`` (the photo keys of each split) and, while training,
    ``NAME.ckpt.pt`` (a weights-only checkpoint after every epoch; removed at the end unless
    the time budget stopped training, so ``resume`` can continue it).
    """
    was_deterministic = torch.are_deterministic_algorithms_enabled()
    if settings.deterministic:
        torch.use_deterministic_algorithms(True)
    try:
        return _train_classifier(dataset, settings, Path(out_model_path))
    finally:
        torch.use_deterministic_algorithms(was_deterministic)


@dataclass
class _ClassifierRun:
    """What one classifier training run holds fixed while its epochs go by."""

    settings: TrainSettings
    model: FloodClassifier
    optimizer: torch.optim.Optimizer
    base_lrs: list[float]
    criterion: nn.Module
    #: Class weights of the loss (inverse frequency or ones), on ``device``.
    weights: torch.Tensor
    #: The number of feature blocks, and how many of the first stay frozen after warm-up.
    n_blocks: int
    frozen: int
    train_s: list[Sample]
    #: The photos early stopping watches: validation, or training when there is none.
    monitor: list[Sample]
    cache: PhotoCache
    eval_cache: PhotoCache
    device: torch.device
    rng: random.Random
    started: float
    ckpt: Path
    ckpt_match: dict[str, Any]


def _train_classifier(
    dataset: PhotoDataset, settings: TrainSettings, out_model_path: Path
) -> TrainResult:
    started = time.perf_counter()
    if out_model_path.suffix != ".safetensors":
        raise InputError(f"model file must end in .safetensors: {out_model_path}")
    threads = choose_threads(settings.num_threads)
    torch.set_num_threads(threads)
    # Seeds every generator training draws from: torch's global one (head init,
    # torchvision's random augmentation) here, and ``rng`` (batch order) below.
    torch.manual_seed(settings.seed)
    rng = random.Random(settings.seed)
    device = resolve_device(settings.device)
    split, (train_s, val_s, test_s) = _split_photos(dataset, settings)
    run = _classifier_run(settings, out_model_path, split, train_s, val_s, device, rng, started)
    loop, _ = start_loop(
        run.ckpt, run.ckpt_match, run.model, run.optimizer, device, settings.resume
    )
    _classifier_epochs(run, loop)
    model = run.model
    model.load_state_dict(loop.best_state)
    model.eval()
    metrics = _classifier_metrics(run, val_s, test_s)
    seconds = time.perf_counter() - started
    meta = ModelMeta(
        backbone=settings.backbone,
        classes=list(dataset.classes),
        positive_index=1,
        input_size=settings.input_size,
        mean=list(model.info.mean),
        std=list(model.info.std),
        threshold=settings.threshold,
        training={
            "data": dataset.source,
            "settings": dataclasses.asdict(settings),
            "split": {k: len(v) for k, v in split.items()},
            "split_file": split_path(out_model_path).name,
            "best_epoch": loop.best_epoch + 1,
            "epochs_run": loop.epoch + 1,
            "stopped_by": loop.stopped_by,
            "seconds": round(seconds, 1),
            "device": str(device),
            "num_threads": threads,
            "deterministic": settings.deterministic,
            "history": loop.history,
        },
        metrics=metrics,
    )
    save_model(model, meta, out_model_path, half=settings.half)
    finish_checkpoint(run.ckpt, loop.stopped_by, loop.epoch)
    return loop.result(out_model_path, metrics, seconds, split)


def _split_photos(
    dataset: PhotoDataset, settings: TrainSettings
) -> tuple[dict[str, list[str]], tuple[list[Sample], list[Sample], list[Sample]]]:
    """The seeded split (photo keys per part) and its (train, val, test) samples."""
    split = split_dataset(
        dataset.samples, settings.seed, settings.val_fraction, settings.test_fraction
    )
    by_key = {s.key: s for s in dataset.samples}
    train_s = [by_key[k] for k in split["train"]]
    val_s = [by_key[k] for k in split["val"]]
    test_s = [by_key[k] for k in split["test"]]
    if not train_s or len({s.label for s in train_s}) < 2:
        raise InputError(f"training split needs photos of both classes (have {dataset.counts()})")
    return split, (train_s, val_s, test_s)


def _classifier_run(
    settings: TrainSettings,
    out_model_path: Path,
    split: dict[str, list[str]],
    train_s: list[Sample],
    val_s: list[Sample],
    device: torch.device,
    rng: random.Random,
    started: float,
) -> _ClassifierRun:
    """Build the network (the split file is written once it is), the weighted loss, the
    optimizer (head at ``lr``, unfrozen blocks at ``lr * backbone_lr_factor``) and caches."""
    model = build_model(settings.backbone, settings.pretrained, num_classes=2).to(device)
    write_json_atomic(split_path(out_model_path), {"seed": settings.seed, **split})
    n_pos = sum(s.label for s in train_s)
    n_neg = len(train_s) - n_pos
    if settings.class_weighting == "balanced":
        weights = torch.tensor(
            [len(train_s) / (2 * n_neg), len(train_s) / (2 * n_pos)], dtype=torch.float32
        )
    else:
        weights = torch.ones(2)
    weights = weights.to(device)
    criterion = nn.CrossEntropyLoss(weight=weights)
    blocks = model.feature_blocks()
    frozen = min(settings.frozen_blocks, len(blocks))
    head_params = list(model.head.parameters())
    backbone_params = [p for b in blocks[frozen:] for p in b.parameters()]
    optimizer = torch.optim.AdamW(
        [
            {"params": head_params, "lr": settings.lr},
            {"params": backbone_params, "lr": settings.lr * settings.backbone_lr_factor},
        ],
        weight_decay=settings.weight_decay,
    )
    return _ClassifierRun(
        settings=settings,
        model=model,
        optimizer=optimizer,
        base_lrs=[g["lr"] for g in optimizer.param_groups],
        criterion=criterion,
        weights=weights,
        n_blocks=len(blocks),
        frozen=frozen,
        train_s=train_s,
        # Early stopping on the training loss when there is no validation set (tiny datasets).
        monitor=val_s or train_s,
        cache=PhotoCache(round(settings.input_size * 1.25), settings.cache_images),
        eval_cache=PhotoCache(settings.input_size, settings.cache_images),
        device=device,
        rng=rng,
        started=started,
        ckpt=checkpoint_path(out_model_path),
        ckpt_match={"settings_key": settings.key(), "split": split},
    )


def _classifier_epochs(run: _ClassifierRun, loop: LoopState) -> None:
    """Train from ``loop.start_epoch`` until the epochs, the time budget or the patience run
    out: warm-up (head only), cosine decay, a validation pass and a checkpoint per epoch."""
    settings, model, optimizer = run.settings, run.model, run.optimizer
    for epoch in range(loop.start_epoch, settings.epochs):
        loop.epoch = epoch
        warm = epoch < settings.warmup_epochs
        set_trainable(model, run.n_blocks if warm else run.frozen)
        # Cosine decay after warm-up.
        progress = max(0, epoch - settings.warmup_epochs) / max(
            1, settings.epochs - settings.warmup_epochs
        )
        set_cosine_lr(optimizer, run.base_lrs, progress)
        model.train()
        freeze_batchnorm_of_frozen(model)
        train_loss, out_of_time = _classifier_epoch(run, epoch)
        val_loss, val_probs = _loss_on(
            model, run.monitor, run.eval_cache, run.device, run.weights, settings.batch_size
        )
        val_m = binary_metrics([s.label for s in run.monitor], val_probs, settings.threshold)
        loop.history.append(
            {
                "epoch": epoch + 1,
                "train_loss": train_loss,
                "val_loss": val_loss,
                "val_accuracy": val_m["accuracy"] or 0.0,
                "val_f1": val_m["f1"] or 0.0,
            }
        )
        log.info(
            "epoch %d: train loss %.4f, val loss %.4f, val acc %.3f, val F1 %s",
            epoch + 1,
            train_loss,
            val_loss,
            val_m["accuracy"],
            val_m["f1"],
        )
        loop.keep_if_best(epoch, val_loss, model)
        loop.save(run.ckpt, model, optimizer, **run.ckpt_match)
        if out_of_time:
            loop.stopped_by = "time_budget"
            break
        if epoch - loop.best_epoch >= settings.patience and not warm:
            loop.stopped_by = "early_stopping"
            break


def _classifier_epoch(run: _ClassifierRun, epoch: int) -> tuple[float, bool]:
    """One pass over the shuffled, augmented training photos: (mean training loss, whether
    the time budget ran out, which ends the pass early)."""
    settings = run.settings
    n_batches = math.ceil(len(run.train_s) / settings.batch_size)

    def losses() -> Iterator[tuple[torch.Tensor, int]]:
        for images, labels in track(
            _train_batches(run.train_s, run.cache, settings, run.rng),
            f"epoch {epoch + 1}/{settings.epochs}",
            total=n_batches,
            unit="batch",
        ):
            images, labels = images.to(run.device), labels.to(run.device)
            yield run.criterion(run.model(images), labels), len(labels)

    return optimise_pass(losses(), run.optimizer, settings, run.started)


def _classifier_metrics(
    run: _ClassifierRun, val_s: list[Sample], test_s: list[Sample]
) -> dict[str, Any]:
    """:func:`binary_metrics` of the val and test photos (LADI: also per label scheme)."""
    metrics: dict[str, Any] = {}
    threshold = run.settings.threshold
    for name, part in (("val", val_s), ("test", test_s)):
        if not part:
            continue
        probs = predict_probabilities(
            run.model, part, run.eval_cache, run.device, batch_size=run.settings.batch_size
        )
        metrics[name] = binary_metrics([s.label for s in part], probs, threshold)
        if part[0].labels:  # LADI: also score against the other label schemes (Table 3)
            metrics[f"{name}_by_scheme"] = {
                sch: binary_metrics([s.labels[sch] for s in part], probs, threshold)
                for sch in part[0].labels
            }
    return metrics
