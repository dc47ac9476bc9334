"""The segmentation detector: network, model files, calibration, training, detect --method."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from PIL import Image

from damagemap import cam as camlib
from damagemap import detect
from damagemap.classify import segment, segmenter
from damagemap.classify.datasets import PhotoDataset, Sample
from damagemap.classify.modelfile import ModelMeta, load_model, save_model
from damagemap.classify.train import TrainSettings, choose_threads, split_path
from damagemap.config import DetectSettings
from damagemap.errors import InputError
from damagemap.geo import feature, write_geojson
from damagemap.ingest import PhotoRecord
from damagemap.workdir import WorkDir

torch.set_num_threads(choose_threads())


def seg_meta(**kw: object) -> ModelMeta:
    base: dict[str, object] = dict(
        backbone="efficientnet_lite0",
        classes=["not_flooded", "flooded"],
        positive_index=1,
        input_size=64,
        mean=[0.5] * 3,
        std=[0.5] * 3,
        threshold=0.0,
        method="segment",
        pixel_threshold=0.5,
        decoder="lraspp",
    )
    base.update(kw)
    return ModelMeta(**base)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def seg_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    model = segmenter.FloodSegmenter("efficientnet_lite0").eval()
    with torch.no_grad():  # a pixel logit that is positive on part of any photo
        model.cls_low.bias.fill_(0.0)
        model.cls_low.weight.normal_(0, 2.0)
    return save_model(model, seg_meta(), tmp_path_factory.mktemp("seg") / "seg.safetensors")


def test_network_outputs_stride_8_logits_and_full_size_probabilities() -> None:
    model = segmenter.FloodSegmenter("efficientnet_lite0").eval()
    x = torch.randint(0, 255, (2, 3, 96, 128), dtype=torch.uint8)
    pixel, photo = model(x)
    assert pixel.shape == (2, 1, 12, 16) and photo.shape == (2,)
    probs, heads = model.predict(x)
    assert probs.shape == (2, 96, 128) and ((probs >= 0) & (probs <= 1)).all()
    assert ((heads >= 0) & (heads <= 1)).all()


def test_segment_model_file_round_trip(seg_model: Path) -> None:
    model, meta = load_model(seg_model)
    assert isinstance(model, segmenter.FloodSegmenter)
    assert meta.method == "segment" and meta.decoder == "lraspp" and meta.pixel_threshold == 0.5
    data = json.loads(seg_model.with_suffix(".json").read_text())
    assert data["method"] == "segment" and "cam" not in data and data["photo_score"] == "head"
    assert data["photo_area"] == 0.1
    for bad in (0.0, 1.5, "wide"):
        dst = seg_model.with_name("bad.safetensors")
        dst.write_bytes(seg_model.read_bytes())
        dst.with_suffix(".json").write_text(json.dumps({**data, "photo_area": bad}))
        with pytest.raises(InputError, match="photo_area"):
            load_model(dst)
    x = torch.randint(0, 255, (1, 3, 64, 64), dtype=torch.uint8)
    again, _ = load_model(seg_model)
    torch.testing.assert_close(model.predict(x)[0], again.predict(x)[0])


def test_photo_probability_definitions() -> None:
    m = np.zeros((10, 10), np.float32)
    m[0, :5] = 0.9  # 5 % of the photo is very likely flood
    assert segmenter.photo_probability(m, 0.3, "head", 0.99) == pytest.approx(0.3)
    assert segmenter.photo_probability(m, 0.3, "quantile", 0.99) == pytest.approx(0.9)
    assert segmenter.photo_probability(m, 0.3, "quantile", 0.9) == pytest.approx(0.0)
    # max: head OR enough flood pixels
    assert segmenter.photo_probability(m, 0.3, "max", 0.99) == pytest.approx(0.9)
    assert segmenter.photo_probability(m, 0.3, "max", 0.9) == pytest.approx(0.3)
    # area: min(head, share of pixels >= 0.5 / scale): head AND enough of the photo is water
    assert segmenter.photo_probability(m, 0.9, "area", 0.99, 0.1) == pytest.approx(0.5)
    assert segmenter.photo_probability(m, 0.3, "area", 0.99, 0.1) == pytest.approx(0.3)
    assert segmenter.photo_probability(m, 0.9, "area", 0.99, 0.02) == pytest.approx(0.9)
    assert segmenter.photo_probability(np.zeros_like(m), 1.0, "area", 0.99) == 0.0
    cal = segment.Calibration("area", 0.99, 0.5, 0.5, {}, 0.05)
    assert cal.probability(m, 0.9) == pytest.approx(0.9)


def _item(label: int, truth: np.ndarray) -> segment.SegItem:
    t = torch.from_numpy(truth.astype(np.uint8))
    return segment.SegItem("k", torch.zeros(3, *truth.shape, dtype=torch.uint8), t, label, True, t)


def test_calibration_chooses_thresholds_on_the_given_photos() -> None:
    rng = np.random.default_rng(0)
    items, preds = [], []
    for i in range(12):
        truth = np.zeros((20, 20), bool)
        if i % 3 == 0:
            truth[:, :8] = True
        # Flood pixels score 0.7, the rest 0.2 (+ noise): the best pixel threshold is between.
        m = np.where(truth, 0.7, 0.2) + rng.normal(0, 0.02, truth.shape)
        items.append(_item(int(truth.any()), truth))
        preds.append((m.astype(np.float32), 0.9 if truth.any() else 0.1))
    cal = segment.calibrate(items, preds)
    assert 0.2 < cal.threshold < 0.9
    assert 0.25 <= cal.pixel_threshold <= 0.65
    scores = segment.score_items(items, preds, cal)
    assert scores["pixel_iou"] == pytest.approx(1.0)
    assert scores["photo"]["recall"] == 1.0 and scores["photo"]["precision"] == 1.0
    assert scores["whole_photo_precision"] == pytest.approx(8 / 20)


def _photo_case() -> tuple[list[segment.SegItem], list[tuple[np.ndarray, float]]]:
    """10 flooded photos (one the head misses, but 20 % of its pixels are flood) and 10 not."""
    items, preds = [], []
    heads_pos = [0.95, 0.9, 0.9, 0.85, 0.8, 0.8, 0.75, 0.7, 0.65, 0.05]
    heads_neg = [0.6, 0.4, 0.3, 0.2, 0.1, 0.1, 0.05, 0.05, 0.02, 0.01]
    for label, heads in ((1, heads_pos), (0, heads_neg)):
        for h in heads:
            truth = np.zeros((20, 20), bool)
            if label:
                truth[:4, :] = True  # 20 % of the photo
            m = np.where(truth, 0.8, 0.1).astype(np.float32)
            items.append(_item(label, truth))
            preds.append((m, h))
    return items, preds


def test_recall_rule_keeps_photo_recall_and_adds_flood_pixels_to_the_head() -> None:
    items, preds = _photo_case()
    f1 = segment.calibrate(items, preds)  # the default rule is unchanged: best photo F1
    assert f1.scores["photo_rule"] == "max photo F1" and "photo_f1_by_score" in f1.scores
    cal = segment.calibrate(items, preds, photo_rule="recall")
    # The head alone cannot find the 10th photo; "head OR >= 1 % flood pixels" finds all 10
    # with no false alarm (not-flooded photos have no pixel above 0.1).
    assert cal.photo_score in ("max", "quantile")
    scores = segment.score_items(items, preds, cal)
    assert scores["photo"]["recall"] == 1.0 and scores["photo"]["precision"] == 1.0
    assert "photo_by_score" in cal.scores and "0.9" in cal.scores["photo_rule"]
    # Where no threshold reaches the recall, the rule still returns the most finding one.
    low = segment.calibrate(items, preds, photo_rule="recall", min_photo_recall=1.01)
    assert segment.score_items(items, preds, low)["photo"]["recall"] == 1.0
    with pytest.raises(InputError, match="photo_rule"):
        segment.calibrate(items, preds, photo_rule="auc")


def _dry_false_alarm_case() -> tuple[list[segment.SegItem], list[tuple[np.ndarray, float]]]:
    """6 flooded photos (40 % water) and 6 not: two of those the head calls flooded, one
    with a pond (20 % of its pixels look like water), one with none."""
    items, preds = [], []
    for i, (label, head, water) in enumerate(
        [(1, 0.9, 0.4)] * 5
        + [(1, 0.55, 0.4), (0, 0.8, 0.0), (0, 0.7, 0.2)]
        + [(0, 0.1, 0.0)] * 3
        + [(0, 0.3, 0.2)]
    ):
        m = np.full((10, 10), 0.1, np.float32)
        m.flat[: int(water * 100)] = 0.8
        truth = (m > 0.5) & bool(label)
        t = torch.from_numpy(truth.astype(np.uint8))
        items.append(
            segment.SegItem(str(i), torch.zeros(3, 10, 10), t, label, True, t, source=str(i))
        )
        preds.append((m, head))
    return items, preds


def test_fixed_and_floor_rules_tune_nothing_and_floor_needs_water() -> None:
    items, preds = _dry_false_alarm_case()
    fixed = segment.calibrate(items, preds, photo_rule="fixed")
    assert (fixed.photo_score, fixed.threshold) == ("head", 0.5)
    floor = segment.calibrate(items, preds, photo_rule="floor")
    assert (floor.photo_score, floor.photo_area, floor.threshold) == ("area", 0.1, 0.5)
    assert "5%" in floor.scores["photo_rule"]
    # The head's dry false alarm (no water pixel) is dropped by the floor, the pond is not.
    f, g = (segment.score_items(items, preds, c)["photo"] for c in (fixed, floor))
    assert (f["tp"], f["fp"], g["tp"], g["fp"]) == (6, 2, 6, 1)
    # The area rule is tuned like the recall rule over the head and the area scores.
    area = segment.calibrate(items, preds, photo_rule="area")
    assert area.photo_score in ("head", "area")
    assert set(area.scores["photo_by_score"]) == {"head"} | {
        f"area@{a}" for a in segment.AREA_SCALES
    }


def test_cross_validation_chooses_thresholds_without_the_held_out_photo() -> None:
    labels = [1] * 10 + [0] * 10
    heads = [0.9] * 9 + [0.3] + [0.5] + [0.2] * 9
    items, preds = [], []
    for i, (label, head) in enumerate(zip(labels, heads, strict=True)):
        water = np.zeros((4, 4), bool)
        water[:2] = True  # every photo shows water (ponds too): only the head can tell
        truth = water & bool(label)
        t = torch.from_numpy(truth.astype(np.uint8))
        items.append(
            segment.SegItem(str(i), torch.zeros(3, 4, 4), t, label, True, t, source=str(i))
        )
        preds.append((np.where(water, 0.8, 0.1).astype(np.float32), head))
    inside = segment.score_items(items, preds, segment.calibrate(items, preds, "recall"))
    assert (inside["photo"]["tp"], inside["photo"]["fp"]) == (9, 0)
    cv = segment.cross_validate(items, preds, "recall")
    # Without the 0.3 flooded photo the threshold sits above it (missed); without the 0.5
    # not-flooded one, a threshold of 0.25 finds everything, so that photo becomes a false
    # alarm: out of fold, the rule is worse than on the photos it was chosen on.
    allr = cv["all"]
    assert (allr["tp"], allr["fp"], allr["fn"], allr["tn"]) == (9, 1, 1, 9)
    assert len(cv["folds"]) == 20 and cv["nadir"]["tp"] == 9 and cv["oblique"]["tp"] == 0
    assert allr["pixel_recall"] == pytest.approx(0.9)
    assert allr["pixel_precision"] == pytest.approx(0.9)  # the false alarm's pond
    with pytest.raises(InputError, match="every fold"):
        segment.cross_validate(items[:10], preds[:10], "recall")


def test_recall_rule_prefers_precision_then_the_lowest_threshold() -> None:
    labels = np.array([1] * 10 + [0] * 10)
    scores = np.array([0.9] * 9 + [0.3] + [0.5] + [0.2] * 9)
    # Recall 90 % at precision 100 %: above the not-flooded 0.5, below the flooded 0.9.
    t, prec, rec = segment._recall_threshold(labels, scores, 0.9)
    assert (prec, rec) == (1.0, 0.9) and t == pytest.approx(0.7)
    # Recall 100 % costs one false alarm anywhere in (0.2, 0.3]: the lowest candidate.
    t, prec, rec = segment._recall_threshold(labels, scores, 1.0)
    assert (prec, rec) == (pytest.approx(10 / 11), 1.0) and t == pytest.approx(0.25)


def _floodnet_like(root: Path, n: int = 12) -> PhotoDataset:
    rng = np.random.default_rng(0)
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    samples = []
    for i in range(n):
        img = rng.integers(60, 140, (72, 96, 3), dtype=np.uint8)
        m = np.full((72, 96), 9, np.uint8)  # grass
        flooded = i % 2 == 0
        if flooded:
            m[30:, :50] = 5  # water
            img[m == 5] = (30, 60, 170)
        Image.fromarray(img).save(root / "images" / f"{i}.jpg", quality=92)
        Image.fromarray(m).save(root / "masks" / f"{i}.png")
        samples.append(
            Sample(
                str(i),
                root / "images" / f"{i}.jpg",
                int(flooded),
                mask=root / "masks" / f"{i}.png",
                mask_classes=(1, 3, 5),
            )
        )
    return PhotoDataset(samples, ["not_flooded", "flooded"], {"kind": "floodnet"})


def _tiny_settings(**kw: Any) -> TrainSettings:
    """Settings of a seconds-long segment training run on :func:`_floodnet_like` photos."""
    base: dict[str, Any] = dict(
        method="segment",
        pretrained="none",
        input_size=64,
        batch_size=4,
        seed=1,
        val_fraction=0.25,
        test_fraction=0.25,
    )
    return TrainSettings(**(base | kw))


def test_train_segmenter_writes_a_calibrated_model_and_keeps_renders_split(
    tmp_path: Path,
) -> None:
    from damagemap.classify.oblique import RenderSettings

    ds = _floodnet_like(tmp_path / "fn")
    settings = _tiny_settings(epochs=2, oblique_views=2)
    rs = RenderSettings(views_per_photo=2, width=64, height=48, source_long_side=96)
    result = segment.train_segmenter(
        ds, settings, tmp_path / "m.safetensors", tmp_path / "renders", rs
    )
    model, meta = load_model(result.model_path)
    assert meta.method == "segment" and 0 < meta.threshold < 1 and 0 < meta.pixel_threshold < 1
    assert meta.photo_score in segmenter.PHOTO_SCORES
    assert {"val_nadir", "val_oblique", "test_nadir", "test_oblique"} <= set(meta.metrics)
    split = json.loads(split_path(result.model_path).read_text())
    # Items in each part: its photos plus 2 views each, never a view of another part's photo.
    items = meta.training["items"]
    for part in ("train", "val", "test"):
        assert items[part] == 3 * len(split[part])
    assert meta.training["oblique_renders"]["count"] == 2 * len(ds.samples)
    assert len(result.history) == result.epochs_run
    # Re-thresholding with another rule keeps the weights, rewrites the decision and its
    # definition, and (score_test=False) drops the test metrics.
    weights = result.model_path.read_bytes()
    metrics = segment.recalibrate(
        result.model_path, ds, tmp_path / "renders", rs, photo_rule="floor", score_test=False
    )
    assert set(metrics) == {"calibration", "val_nadir", "val_oblique"}
    _, again = load_model(result.model_path)
    assert (again.photo_score, again.photo_area, again.threshold) == ("area", 0.1, 0.5)
    assert again.training["photo_rule"] == "floor" and result.model_path.read_bytes() == weights
    data = json.loads(result.model_path.with_suffix(".json").read_text())
    assert "photo_area" in data["segment"] and "test_nadir" not in data["metrics"]


def test_segment_training_resumes_from_its_checkpoint_and_starts_from_a_segmenter(
    tmp_path: Path,
) -> None:
    import dataclasses

    ds = _floodnet_like(tmp_path / "fn")
    base = _tiny_settings(epochs=3, time_budget_s=1e-3)  # the budget stops the first epoch
    out = tmp_path / "m.safetensors"
    ckpt = out.with_suffix(".ckpt.pt")
    first = segment.train_segmenter(ds, base, out, photo_rule="recall", lr_schedule="time")
    assert first.stopped_by == "time_budget" and first.epochs_run == 1 and ckpt.is_file()
    with pytest.raises(InputError, match="other settings"):
        segment.train_segmenter(ds, dataclasses.replace(base, resume=True, lr=1e-4), out)
    again = segment.train_segmenter(
        ds,
        dataclasses.replace(base, resume=True, time_budget_s=None),
        out,
        photo_rule="recall",
        lr_schedule="time",
    )
    assert again.stopped_by == "epochs" and [h["epoch"] for h in again.history] == [1, 2, 3]
    assert not ckpt.is_file()
    meta = load_model(out)[1]
    assert meta.training["photo_rule"] == "recall" and meta.training["lr_schedule"] == "time"
    # --pretrained SEGMENT_MODEL: every weight (heads too) is the file's.
    model, _ = load_model(out)
    start = segment._initial_segmenter("efficientnet_lite0", str(out))
    for k, v in model.state_dict().items():
        torch.testing.assert_close(start.state_dict()[k], v)
    with pytest.raises(InputError, match="lr_schedule"):
        segment.train_segmenter(ds, base, tmp_path / "x.safetensors", lr_schedule="step")


def test_segment_needs_masks(tmp_path: Path) -> None:
    ds = _floodnet_like(tmp_path / "fn", n=6)
    for s in ds.samples:
        s.mask = None
    with pytest.raises(InputError, match="masks"):
        segment.train_segmenter(
            ds, TrainSettings(method="segment", pretrained="none"), tmp_path / "m.safetensors"
        )


def _run(tmp_path: Path) -> tuple[WorkDir, Path]:
    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(2)
    feats = []
    for name, (w, h) in {"a.jpg": (96, 64), "b.jpg": (60, 80)}.items():
        Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(photos / name)
        # b.jpg has no GPS: detect classifies it all the same.
        status = "ok" if name == "a.jpg" else "no_gps"
        feats.append(feature(None, PhotoRecord(name, status, width=w, height=h).properties()))
    work = WorkDir(tmp_path / "out")
    write_geojson(work.images_geojson, feats)
    return work, photos


def test_detect_segment_writes_the_same_contract(tmp_path: Path, seg_model: Path) -> None:
    work, photos = _run(tmp_path)
    summary = detect.detect(
        work,
        photos,
        DetectSettings(model=str(seg_model), long_side=64, min_polygon_area_fraction=0.0),
    )
    assert summary["photos"] == 2
    data = json.loads(work.detections_json.read_text())
    assert detect.validate_detections(data) == []
    assert data["model"]["method"] == "segment" and data["model"]["pixel_threshold"] == 0.5
    assert any(e["polygons"] for e in data["images"])
    for e in data["images"]:
        mask = np.asarray(Image.open(work.mask_png(e["image"])))
        assert mask.shape == (e["height"], e["width"])
        np.testing.assert_array_equal(
            mask, camlib.polygons_to_mask(e["polygons"], e["width"], e["height"])
        )
        assert work.cam_overlay(e["image"]).is_file()
    # A higher pixel threshold gives less flood; the setting overrides the model's.
    detect.detect(
        work,
        photos,
        DetectSettings(
            model=str(seg_model), long_side=64, pixel_threshold=1.0, write_overlays=False
        ),
    )
    data = json.loads(work.detections_json.read_text())
    assert all(e["polygons"] == [] for e in data["images"])


def _per_pixel(images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A stand-in segmenter that is flip-equivariant by construction: each pixel's
    probability is a function of that pixel's colour only."""
    x = images.float() / 255.0
    probs = torch.sigmoid(4.0 * (x[:, 0] - x[:, 2]))
    return probs, probs.mean(dim=(1, 2))


def _ramp(images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A stand-in that is NOT flip-equivariant: probability = the column's position, photo
    head = the left half's mean colour."""
    n, _, h, w = images.shape
    probs = torch.linspace(0.0, 1.0, w).expand(n, h, w).clone()
    return probs, images[..., : w // 2].float().mean(dim=(1, 2, 3)) / 255.0


def test_tta_maps_passes_back_and_averages_them() -> None:
    x = torch.randint(0, 255, (2, 3, 24, 40), dtype=torch.uint8)
    assert [segmenter.tta_passes(t) for t in segmenter.TTA_MODES] == [
        [(1.0, False)],
        [(1.0, False), (1.0, True)],
        [(1.0, False), (1.0, True), (1.25, False), (1.25, True)],
    ]
    # A flip-equivariant model: the mirrored pass, mirrored back, is the plain pass exactly.
    plain, head = segmenter.predict_tta(_per_pixel, x, "none")
    flip, flip_head = segmenter.predict_tta(_per_pixel, x, "flip")
    torch.testing.assert_close(flip, plain, rtol=0, atol=1e-7)
    torch.testing.assert_close(flip_head, head, rtol=0, atol=1e-7)
    # A model that is not: the mean of the pass and the mirrored-back mirrored pass.
    ramp, ramp_head = segmenter.predict_tta(_ramp, x, "flip")
    torch.testing.assert_close(ramp, torch.full_like(ramp, 0.5), rtol=0, atol=1e-6)
    left = x[..., :20].float().mean(dim=(1, 2, 3)) / 255.0
    right = x[..., 20:].float().mean(dim=(1, 2, 3)) / 255.0
    torch.testing.assert_close(ramp_head, (left + right) / 2, rtol=0, atol=1e-6)
    # A constant photo: every pass (both scales) gives the same map, so does their mean.
    const = torch.full((1, 3, 24, 40), 200, dtype=torch.uint8)
    const[:, 2] = 40
    p1, _ = segmenter.predict_tta(_per_pixel, const, "none")
    p4, _ = segmenter.predict_tta(_per_pixel, const, "flip+scale")
    assert p4.shape == p1.shape == (1, 24, 40)
    torch.testing.assert_close(p4, p1, rtol=0, atol=1e-6)
    with pytest.raises(InputError, match="TTA"):
        segmenter.predict_tta(_per_pixel, x, "rotate")


def test_tta_of_a_network_is_the_mean_of_its_augmented_passes() -> None:
    torch.manual_seed(1)
    model = segmenter.FloodSegmenter("efficientnet_lite0").eval()
    with torch.no_grad():
        model.cls_low.weight.normal_(0, 2.0)
    x = torch.randint(0, 255, (2, 3, 48, 64), dtype=torch.uint8)
    p0, h0 = model.predict(x)
    p1, h1 = model.predict(torch.flip(x, dims=(3,)))
    got, got_head = segmenter.predict_tta(model.predict, x, "flip")
    torch.testing.assert_close(got, (p0 + torch.flip(p1, dims=(2,))) / 2, rtol=0, atol=1e-5)
    torch.testing.assert_close(got_head, (h0 + h1) / 2, rtol=0, atol=1e-5)
    assert (got - p0).abs().max() > 1e-3  # a random network is not mirror-symmetric
    big = segmenter._resized(x, (60, 80))
    assert big.dtype == torch.uint8 and big.shape == (2, 3, 60, 80)
    p2, h2 = model.predict(big)
    p3, h3 = model.predict(torch.flip(big, dims=(3,)))
    back = torch.nn.functional.interpolate(
        (p2 + torch.flip(p3, dims=(2,)))[:, None], size=(48, 64), mode="bilinear", antialias=True
    )[:, 0]
    got4, got4_head = segmenter.predict_tta(model.predict, x, "flip+scale")
    torch.testing.assert_close(got4, (p0 + torch.flip(p1, dims=(2,)) + back) / 4, rtol=0, atol=1e-5)
    torch.testing.assert_close(got4_head, (h0 + h1 + h2 + h3) / 4, rtol=0, atol=1e-5)
    # predict_items (calibration, cross-validation, benchmarks) computes the same.
    items = [
        segment.SegItem("k", x[i], torch.zeros(48, 64, dtype=torch.uint8), 1, False, None)  # type: ignore[arg-type]
        for i in range(2)
    ]
    preds = segment.predict_items(model, items, tta="flip")
    np.testing.assert_allclose(preds[1][0], got[1].numpy(), atol=1e-5)
    assert preds[1][1] == pytest.approx(float(got_head[1]), abs=1e-5)


def test_detect_segment_tta_setting_model_default_and_record(
    tmp_path: Path, seg_model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    used: list[str] = []
    real = segmenter.predict_tta

    def spy(predict: Any, images: torch.Tensor, tta: str = "none") -> Any:
        used.append(tta)
        return real(predict, images, tta)

    monkeypatch.setattr(segmenter, "predict_tta", spy)
    common: dict[str, Any] = dict(
        model=str(seg_model), min_polygon_area_fraction=0.0, write_overlays=False
    )
    for tta in (None, "flip", "flip+scale"):
        used.clear()
        (tmp_path / str(tta)).mkdir()
        work, photos = _run(tmp_path / str(tta))
        detect.detect(work, photos, DetectSettings(**common, segment_tta=tta))
        data = json.loads(work.detections_json.read_text())
        assert detect.validate_detections(data) == []
        # Unset: the model file's own (a file without "tta" is "none"); one call per batch.
        assert data["model"]["tta"] == (tta or "none")
        assert used == [tta or "none"] * 2
    # A model file calibrated with flip: detect uses it unless told otherwise.
    flipped = tmp_path / "flipped.safetensors"
    flipped.write_bytes(seg_model.read_bytes())
    data = json.loads(seg_model.with_suffix(".json").read_text())
    flipped.with_suffix(".json").write_text(json.dumps({**data, "tta": "flip"}))
    for setting, expected in ((None, "flip"), ("none", "none")):
        used.clear()
        (tmp_path / f"model-{setting}").mkdir()
        work, photos = _run(tmp_path / f"model-{setting}")
        settings = DetectSettings(**{**common, "model": str(flipped)}, segment_tta=setting)
        detect.detect(work, photos, settings)
        assert json.loads(work.detections_json.read_text())["model"]["tta"] == expected
        assert used == [expected] * 2
    flipped.with_suffix(".json").write_text(json.dumps({**data, "tta": "vflip"}))
    with pytest.raises(InputError, match="'tta'"):
        load_model(flipped)


def test_segment_tta_setting_is_checked_and_keyed() -> None:
    import dataclasses

    from damagemap.config import Settings, keyed_values
    from damagemap.errors import ConfigError

    for bad in ("vflip", "", "FLIP", 1):
        with pytest.raises(ConfigError, match="segment_tta"):
            DetectSettings(segment_tta=bad)  # type: ignore[arg-type]
    keys = set()
    for tta in (None, "none", "flip", "flip+scale"):
        s = Settings()
        s.detect = DetectSettings(segment_tta=tta)
        keys.add(s.section_hash("detect"))
    assert len(keys) == 4  # a changed TTA redoes detect
    # Unset stays out of the key: runs made before the setting existed keep their key.
    names = [f.name for f in dataclasses.fields(DetectSettings)]
    assert "segment_tta" not in keyed_values(DetectSettings(), names)
    assert keyed_values(DetectSettings(segment_tta="flip"), names)["segment_tta"] == "flip"


def test_detect_method_must_match_the_model(tmp_path: Path, seg_model: Path) -> None:
    work, photos = _run(tmp_path)
    with pytest.raises(InputError, match="segment model"):
        detect.detect(work, photos, DetectSettings(model=str(seg_model), method="cam"))


def test_train_command_method_segment(tmp_path: Path) -> None:
    """`damagemap train --simulated SIM --method segment` writes a segment model."""
    from click.testing import CliRunner

    from damagemap.cli import cli

    sim = tmp_path / "sim"
    rng = np.random.default_rng(0)
    (sim / "images").mkdir(parents=True)
    (sim / "truth" / "masks").mkdir(parents=True)
    for i in range(10):
        img = rng.integers(60, 140, (48, 64, 3), dtype=np.uint8)
        mask = np.zeros((48, 64), np.uint8)
        if i % 2 == 0:
            mask[20:, :30] = 255
            img[mask > 0] = (30, 60, 170)
        Image.fromarray(img).save(sim / "images" / f"IMG_{i:04d}.jpg")
        Image.fromarray(mask).save(sim / "truth" / "masks" / f"IMG_{i:04d}.png")
    out = tmp_path / "m.safetensors"
    args = ["train", "--simulated", str(sim), "--method", "segment", "--pretrained", "none"]
    args += ["--input-size", "64", "--epochs", "1", "--batch-size", "4", "--out", str(out)]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert "val_nadir" in result.output
    _, meta = load_model(out)
    assert meta.method == "segment"
