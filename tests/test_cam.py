"""CAM identity, mask tracing and rasterisation (tiny random networks, synthetic masks)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from damagemap import cam as camlib
from damagemap.classify.backbones import FloodClassifier
from damagemap.classify.train import choose_threads

torch.set_num_threads(choose_threads())  # 1 on a busy machine: faster than 2


@pytest.mark.parametrize("backbone", ["efficientnet_lite0", "resnet50"])
def test_cam_mean_plus_bias_is_the_logit_difference(backbone: str) -> None:
    torch.manual_seed(0)
    model = FloodClassifier(backbone).eval()
    with torch.no_grad():
        model.head.weight.normal_(0, 0.05)  # a non-trivial head
        model.head.bias.copy_(torch.tensor([0.3, -0.2]))
        x = torch.randint(0, 256, (2, 3, 64, 96), dtype=torch.uint8)
        logits, feats = model.forward_with_features(x)
        assert torch.allclose(logits, model(x), atol=1e-5)
    w, b = camlib.cam_weights(
        model.head.weight.detach().numpy(), model.head.bias.detach().numpy(), positive_index=1
    )
    for i in range(2):
        m = camlib.class_activation_map(feats[i].numpy(), w)
        assert m.shape == feats.shape[2:]
        diff = float(logits[i, 1] - logits[i, 0])
        assert m.mean() + b == pytest.approx(diff, abs=1e-4)
        # Independent computation: the paper's M_c per class, then the difference.
        f = feats[i].double()
        wt = model.head.weight.detach().double()
        per_class = torch.einsum("ck,kyx->cyx", wt, f)
        expected = (per_class[1] - per_class[0]).numpy()
        np.testing.assert_allclose(m, expected, rtol=1e-6, atol=1e-6)
        # And per class: S_c = mean M_c + b_c (Zhou et al.).
        for c in range(2):
            assert float(per_class[c].mean() + model.head.bias[c].detach()) == pytest.approx(
                float(logits[i, c]), abs=1e-4
            )


def test_cam_weights_single_logit_and_multiclass() -> None:
    w = np.arange(6, dtype=float).reshape(2, 3)
    b = np.array([1.0, 3.0])
    w1, b1 = camlib.cam_weights(w, b, 0)
    np.testing.assert_allclose(w1, w[0] - w[1])
    assert b1 == -2.0
    w3 = np.arange(9, dtype=float).reshape(3, 3)
    ww, bb = camlib.cam_weights(w3, np.array([0.0, 1.0, 2.0]), 2)
    np.testing.assert_allclose(ww, w3[2])
    assert bb == 2.0
    ws, bs = camlib.cam_weights(w[:1], b[:1], 0)
    np.testing.assert_allclose(ws, w[0])


def test_mask_to_polygons_keeps_holes_and_drops_specks() -> None:
    mask = np.zeros((200, 300), np.uint8)
    mask[20:180, 30:250] = 1  # big block
    mask[60:140, 80:200] = 0  # with a hole
    mask[90:110, 120:150] = 1  # and an island inside the hole
    mask[5:7, 290:292] = 1  # a 4-pixel speck
    polys = camlib.mask_to_polygons(mask, min_area_px=50, simplify_tolerance_px=1.0)
    assert len(polys) == 2
    big = max(polys, key=lambda p: len(p.holes))
    assert len(big.holes) == 1
    for p in polys:
        pts = np.asarray(p.exterior)
        assert pts.min() >= 0 and pts[:, 0].max() <= 300 and pts[:, 1].max() <= 200
    raster = camlib.polygons_to_mask(polys, 300, 200)
    assert set(np.unique(raster)) <= {0, 255}
    expected = mask.copy()
    expected[5:7, 290:292] = 0
    inter = np.logical_and(raster > 0, expected > 0).sum()
    union = np.logical_or(raster > 0, expected > 0).sum()
    assert inter / union > 0.99


def test_pixel_convention_full_mask() -> None:
    polys = camlib.mask_to_polygons(np.ones((40, 60), np.uint8), 0, 0)
    assert len(polys) == 1
    pts = np.asarray(polys[0].exterior)
    assert pts[:, 0].min() == 0.5 and pts[:, 0].max() == 59.5
    assert pts[:, 1].min() == 0.5 and pts[:, 1].max() == 39.5
    assert camlib.polygons_to_mask(polys, 60, 40).min() == 255


def test_cam_polygons_threshold_and_upsampling() -> None:
    grid = np.array([[2.0, -1.0, -1.0], [-1.0, -1.0, -1.0]])  # positive top-left cell only
    polys, mask = camlib.cam_polygons(
        grid, 300, 200, threshold=0.0, min_area_fraction=0.0, simplify_tolerance_px=1.0
    )
    assert len(polys) == 1 and not polys[0].holes
    ys, xs = np.nonzero(mask)
    # Cell centres at 50 and 150 px with values 2 and -1: the bilinear map crosses 0 at 116.7.
    assert 114 <= xs.max() <= 118 and 114 <= ys.max() <= 118
    assert mask[10, 10] == 255 and mask[150, 250] == 0
    none, empty = camlib.cam_polygons(grid, 300, 200, threshold=5.0)
    assert none == [] and empty.max() == 0


def test_overlay_shape() -> None:
    img = np.zeros((48, 64, 3), np.uint8)
    polys = camlib.mask_to_polygons(np.ones((480, 640), np.uint8), 0, 1)
    panel = camlib.overlay(img, (640, 480), np.zeros((2, 2)), polys, 0.9, True)
    assert panel.shape == (48, 192, 3)
