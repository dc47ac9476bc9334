"""Labelled photo collections for training and testing the classifier.

Sources (each returns a :class:`PhotoDataset`):

- :func:`load_ladi` — LADI crowd answers (schemes A/B/C, any label) + metadata + local photos;
- :func:`load_folders` — one sub-folder per class (``flooded/``, ``not_flooded/``);
- :func:`load_floodnet` — FloodNet photos with ``labels.csv`` (``image_id, flooded, has_mask``);
- :func:`load_simulated` — a simulated flight (``images/*.jpg`` + ``truth/masks/STEM.png``);
  a photo is positive when at least ``min_flood_fraction`` of its mask is flood.

:func:`split_dataset` makes the seeded, stratified 80/10/10 split by photo.
"""

from __future__ import annotations

import csv
import os
import random
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np
from PIL import Image

from damagemap.classify import labels as ladi_labels
from damagemap.config import LabelledDataSettings
from damagemap.errors import InputError
from damagemap.progress import log

PHOTO_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
#: FloodNet classes that are flood or water: building-flooded, road-flooded, water.
FLOODNET_WATER_CLASSES = (1, 3, 5)


@dataclass
class Sample:
    """One labelled photo."""

    #: Unique id within the dataset (relative path, S3 key or FloodNet id); the split uses it.
    key: str
    path: Path
    #: Training target: 1 = the positive (damage) class.
    label: int
    #: Labels under other schemes (LADI: {"A": .., "B": .., "C": ..}), for cross-evaluation.
    labels: dict[str, int] = field(default_factory=dict)
    #: Pixel truth, when the source has it (FloodNet masks, simulated truth masks).
    mask: Path | None = None
    #: Stratum for the split; defaults to ``label``. LADI uses scheme A for every scheme so the
    #: three models share the same test photos, as in the paper's Table 3.
    stratum: int | None = None
    #: Class ids of ``mask`` that are flood/water (FloodNet: 1, 3, 5); None = a 0/255 mask.
    mask_classes: tuple[int, ...] | None = None


@dataclass
class PhotoDataset:
    samples: list[Sample]
    #: [negative class, positive class].
    classes: list[str]
    #: Description stored in the model metadata (kind, paths, label, scheme, counts).
    source: dict[str, Any]

    def __post_init__(self) -> None:
        if not self.samples:
            raise InputError(
                f"no labelled photos found ({self.source.get('kind')}: {self.source.get('root', '')})"
            )
        keys = [s.key for s in self.samples]
        if len(set(keys)) != len(keys):
            raise InputError("duplicate photo keys in the dataset")

    @property
    def positives(self) -> int:
        return sum(s.label for s in self.samples)

    def counts(self) -> dict[str, int]:
        return {
            "photos": len(self.samples),
            "positive": self.positives,
            "negative": len(self.samples) - self.positives,
        }


def _photos_in(folder: Path) -> list[Path]:
    return sorted(
        p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in PHOTO_EXTENSIONS
    )


def load_folders(
    root: str | Path, positive: str = "flooded", negative: str = "not_flooded"
) -> PhotoDataset:
    """Photos in ``root/positive/`` (label 1) and ``root/negative/`` (label 0), searched recursively."""
    root = Path(root)
    pos_dir, neg_dir = root / positive, root / negative
    for d in (pos_dir, neg_dir):
        if not d.is_dir():
            raise InputError(
                f"class folder not found: {d} (expected {positive}/ and {negative}/ under {root})"
            )
    samples = [Sample(p.relative_to(root).as_posix(), p, 1) for p in _photos_in(pos_dir)]
    samples += [Sample(p.relative_to(root).as_posix(), p, 0) for p in _photos_in(neg_dir)]
    ds = PhotoDataset(samples, [negative, positive], {"kind": "folders", "root": str(root)})
    ds.source.update(ds.counts())
    return ds


def load_floodnet(root: str | Path) -> PhotoDataset:
    """FloodNet: ``images/ID.jpg``, ``labels.csv`` (image_id, flooded, has_mask), ``masks/ID.png``."""
    root = Path(root)
    table = root / "labels.csv"
    if not table.is_file():
        raise InputError(f"FloodNet labels not found: {table}")
    samples = []
    escaped = 0  # rows whose image_id would leave the data root (../x, /abs)
    with open(table, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames is None or not {"image_id", "flooded"} <= set(reader.fieldnames):
            raise InputError(f"{table}: expected columns image_id, flooded[, has_mask]")
        for row in reader:
            image_id = (row["image_id"] or "").strip()
            inside = [_within_root(root / "images", f"{image_id}{ext}") for ext in (".jpg", ".png")]
            if not image_id or any(c is None for c in inside):
                escaped += 1
                log.warning(
                    "FloodNet image_id %r in labels.csv leaves %s (or is empty); skipped",
                    image_id,
                    root / "images",
                )
                continue
            path = next((c for c in inside if c is not None and c.is_file()), None)
            if path is None:
                log.warning("FloodNet photo %s listed in labels.csv is missing; skipped", image_id)
                continue
            mask = _within_root(root / "masks", f"{image_id}.png")  # None: a link out
            samples.append(
                Sample(
                    image_id,
                    path,
                    int(row["flooded"]),
                    mask=mask if mask is not None and mask.is_file() else None,
                    mask_classes=FLOODNET_WATER_CLASSES,
                )
            )
    ds = PhotoDataset(
        samples,
        ["not_flooded", "flooded"],
        {"kind": "floodnet", "root": str(root), "licence": "CDLA-Permissive-1.0"},
    )
    ds.source["paths_outside_root"] = escaped
    ds.source.update(ds.counts())
    return ds


def water_pixels(sample: Sample, size: tuple[int, int]) -> np.ndarray:
    """0/1 uint8 (H, W) of the pixels the mask calls flood or water (FloodNet classes 1, 3
    and 5 in any photo; a 0/255 mask's foreground), at the mask's own size; zeros when the
    sample has no mask (FloodNet: a photo without mask is one labelled not flooded).

    This is the *pixel* target of the segmentation head: standing water in a photo labelled
    not flooded is still water here; whether it is flood is the photo-level decision (see
    :func:`flood_truth`)."""
    w, h = size
    if sample.mask is None:
        return np.zeros((h, w), dtype=np.uint8)
    with Image.open(sample.mask) as im:
        arr = np.asarray(im if sample.mask_classes is not None else im.convert("L"))
    if arr.ndim == 3:
        arr = arr[..., 0]
    out = np.isin(arr, sample.mask_classes) if sample.mask_classes is not None else arr > 127
    return out.astype(np.uint8)


def flood_truth(sample: Sample, size: tuple[int, int]) -> np.ndarray:
    """0/1 uint8 flood truth of a photo for scoring damage pixels: the water/flood pixels of
    a photo labelled flooded; nothing in a photo labelled not flooded (for FloodNet, water in
    a photo not flooded is a pond, a river in its bed, a pool: not flood damage)."""
    m = water_pixels(sample, size)
    if sample.mask_classes is not None and sample.label == 0:
        return np.zeros_like(m)
    return m


def flood_target(sample: Sample, size: tuple[int, int]) -> np.ndarray:
    """The segmentation head's pixel target (see :func:`water_pixels`)."""
    return water_pixels(sample, size)


def flood_fraction(mask_path: Path) -> float:
    """Share of pixels > 127 in a 0/255 mask."""
    with Image.open(mask_path) as im:
        arr = np.asarray(im.convert("L"))
    return float((arr > 127).mean())


def load_simulated(
    root: str | Path, min_flood_fraction: float = LabelledDataSettings.min_flood_fraction
) -> PhotoDataset:
    """A simulated flight: ``images/*.jpg`` with ``truth/masks/STEM.png`` (0/255 flood masks)."""
    root = Path(root)
    images, masks = root / "images", root / "truth" / "masks"
    if not images.is_dir() or not masks.is_dir():
        raise InputError(f"{root} is not a simulated flight (needs images/ and truth/masks/)")
    if not 0.0 < min_flood_fraction < 1.0:
        raise InputError("min_flood_fraction must be in (0, 1)")
    samples = []
    for p in _photos_in(images):
        m = masks / f"{p.stem}.png"
        if not m.is_file():
            log.warning("no truth mask for %s; skipped", p.name)
            continue
        samples.append(
            Sample(
                p.relative_to(images).as_posix(),
                p,
                int(flood_fraction(m) >= min_flood_fraction),
                mask=m,
            )
        )
    ds = PhotoDataset(
        samples,
        ["not_flooded", "flooded"],
        {"kind": "simulated", "root": str(root), "min_flood_fraction": min_flood_fraction},
    )
    ds.source.update(ds.counts())
    return ds


def _within_root(root: Path, relative: str) -> Path | None:
    """``root / relative`` when it stays inside ``root`` once resolved, else None.

    Paths in a training table are data, not trusted: ``../x.jpg``, an absolute path (which
    ``root / path`` would return as it is), a NUL byte or a symbolic link leading out of the
    root all give None, and the row is skipped and counted (``paths_outside_root``).
    """
    if not relative or "\x00" in relative or Path(relative).is_absolute():
        return None
    candidate = root / relative
    try:
        resolved = candidate.resolve()
        base = root.resolve()
    except (OSError, RuntimeError, ValueError):
        return None
    return candidate if resolved.is_relative_to(base) else None


def _s3_key(value: str) -> str:
    """``s3://ladi/Images/x.jpg`` or ``https://ladi.s3...amazonaws.com/Images/x.jpg`` -> ``Images/x.jpg``."""
    value = value.strip()
    if value.startswith("s3://"):
        return value[5:].split("/", 1)[1] if "/" in value[5:] else ""
    if "://" in value:
        return urlparse(value).path.lstrip("/")
    return value.lstrip("/")


def read_ladi_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """``{url: row}`` from ``ladi_images_metadata.csv`` (columns url, s3_path, ...; optional local_path)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"LADI metadata file not found: {path}")
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames is None or "url" not in reader.fieldnames:
                raise InputError(f"{path}: expected a 'url' column (LADI images metadata)")
            return {row["url"].strip(): row for row in reader if isinstance(row.get("url"), str)}
    except (UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path} is not a readable UTF-8 CSV file: {exc}") from None


def load_ladi(
    responses: str | Path,
    images_root: str | Path,
    metadata: str | Path | None = None,
    label: str = LabelledDataSettings.ladi_label,
    scheme: str = LabelledDataSettings.ladi_scheme,
) -> PhotoDataset:
    """LADI photos labelled for ``label`` under ``scheme``; every scheme's label is kept too.

    A photo is found under ``images_root`` by its S3 key (``Images/FEMA_CAP/...``, with or
    without the bucket name in front), the metadata's ``local_path`` column, or else its file
    name anywhere below the root. Photos not found locally are skipped (and counted).
    """
    if scheme not in ladi_labels.SCHEMES:
        raise InputError(f"unknown label scheme {scheme!r} (A, B or C)")
    root = Path(images_root)
    if not root.is_dir():
        raise InputError(f"LADI photo folder not found: {root}")
    answers = ladi_labels.read_responses(responses)
    counts = ladi_labels.label_counts(answers, label)
    meta = read_ladi_metadata(metadata) if metadata is not None else {}
    by_name: dict[str, list[Path]] = defaultdict(list)
    for p in _photos_in(root):
        if _within_root(root, p.relative_to(root).as_posix()) is not None:  # no link out
            by_name[p.name].append(p)
    samples: list[Sample] = []
    missing = 0
    escaped = 0  # rows whose s3_path/local_path would leave the root (../x, /abs, a link out)
    for url in sorted(answers):
        row = meta.get(url, {})
        key = _s3_key(row.get("s3_path") or url)
        relatives = [key, f"ladi/{key}"]
        if (row.get("local_path") or "").strip():
            relatives.insert(0, row["local_path"].strip())
        candidates = [_within_root(root, r) for r in relatives]
        if not key or any(c is None for c in candidates):
            escaped += 1
            log.warning("LADI: the path of %s leaves %s (or is empty); skipped", url, root)
            continue
        # os.path.isfile: False (not OSError) for a name too long for the file system.
        path = next((c for c in candidates if c is not None and os.path.isfile(c)), None)
        if path is None:
            found = by_name.get(Path(key).name, [])
            path = found[0] if len(found) == 1 else None
        if path is None:
            missing += 1
            continue
        per_scheme = ladi_labels.all_scheme_labels(counts, url)
        samples.append(
            Sample(key, path, per_scheme[scheme], labels=per_scheme, stratum=per_scheme["A"])
        )
    if missing:
        log.warning(
            "LADI: %d of %d photos with answers are not under %s; skipped",
            missing,
            len(answers),
            root,
        )
    target = label.split(":", 1)[-1]
    ds = PhotoDataset(
        samples,
        [f"not_{target}", label],
        {
            "kind": "ladi",
            "responses": str(responses),
            "metadata": str(metadata) if metadata else None,
            "root": str(root),
            "label": label,
            "scheme": scheme,
            "median_ratio": counts.median_ratio,
            "missing_photos": missing,
            "paths_outside_root": escaped,
            "licence": "LADI (BSD-3-Clause / MIT); photos: Civil Air Patrol via FEMA",
        },
    )
    ds.source.update(ds.counts())
    return ds


def split_dataset(
    samples: list[Sample], seed: int = 0, val_fraction: float = 0.1, test_fraction: float = 0.1
) -> dict[str, list[str]]:
    """Seeded, stratified split by photo: ``{"train": keys, "val": keys, "test": keys}``.

    Each stratum (class) is shuffled and cut separately; a class with at least 3 photos puts at
    least one in each of val and test, so metrics exist even for a rare positive class.
    """
    if not (0 <= val_fraction < 1 and 0 <= test_fraction < 1 and val_fraction + test_fraction < 1):
        raise InputError("val and test fractions must be in [0, 1) and sum to less than 1")
    rng = random.Random(seed)
    strata: dict[int, list[str]] = defaultdict(list)
    for s in sorted(samples, key=lambda s: s.key):
        strata[s.label if s.stratum is None else s.stratum].append(s.key)
    out: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for stratum in sorted(strata):
        keys = strata[stratum]
        rng.shuffle(keys)
        n = len(keys)
        n_test = round(n * test_fraction)
        n_val = round(n * val_fraction)
        if n >= 3:
            n_test = max(n_test, 1 if test_fraction > 0 else 0)
            n_val = max(n_val, 1 if val_fraction > 0 else 0)
        out["test"] += keys[:n_test]
        out["val"] += keys[n_test : n_test + n_val]
        out["train"] += keys[n_test + n_val :]
    return {k: sorted(v) for k, v in out.items()}
