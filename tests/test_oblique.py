"""Oblique renders of nadir photos: camera geometry, exact masks, sky, determinism, split."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from damagemap.classify import oblique
from damagemap.classify.datasets import PhotoDataset, Sample, split_dataset
from damagemap.errors import InputError

W, H = 160, 120


def _view(**kw: object) -> oblique.ObliqueView:
    base = oblique.draw_view(oblique.view_rng(0, "x", 0), 400, 300)
    neutral = dict(
        gain=1.0,
        gamma=1.0,
        white_balance=(1.0, 1.0, 1.0),
        blur_sigma=0.0,
        motion_blur_px=0,
        noise_sigma=0.0,
        roll_deg=0.0,
    )
    return dataclasses.replace(base, **{**neutral, **kw})  # type: ignore[arg-type]


def _source() -> tuple[np.ndarray, np.ndarray]:
    """A 400 x 300 photo with a checkerboard 'flood' mask (50 px cells)."""
    yy, xx = np.mgrid[0:300, 0:400]
    mask = (((xx // 50) + (yy // 50)) % 2).astype(np.uint8)
    img = np.stack([mask * 200 + 20, 100 + 0 * mask, 60 + 0 * mask], -1).astype(np.uint8)
    return img, mask


def test_drawn_views_stay_in_the_documented_ranges() -> None:
    for i in range(200):
        v = oblique.draw_view(oblique.view_rng(3, "photo", i), 1000, 750)
        assert oblique.TILT_RANGE_DEG[0] <= v.tilt_deg <= oblique.TILT_RANGE_DEG[1]
        assert oblique.FOCAL_RANGE_MM[0] <= v.focal_35mm <= oblique.FOCAL_RANGE_MM[1]
        assert 0 <= v.heading_deg < 360 and 35 <= v.jpeg_quality <= 92


def test_homography_matches_ray_plane_intersection() -> None:
    view = _view(tilt_deg=55.0, heading_deg=130.0, roll_deg=4.0, focal_35mm=35.0)
    k, rot, centre = oblique.camera(view, W, H)
    hom = oblique.ground_homography(k, rot, centre)
    # The centre pixel looks at the chosen ground point.
    p = np.linalg.inv(hom) @ np.array([W / 2, H / 2, 1.0])
    np.testing.assert_allclose(p[:2] / p[2], [view.centre_x, view.centre_y], atol=1e-6)
    # Any ground point projects through K R (X - C) where the homography says.
    for gx, gy in [(10.0, 20.0), (300.0, 50.0), (150.0, 280.0)]:
        cam = rot @ (np.array([gx, gy, 0.0]) - centre)
        pix = k @ cam
        h = hom @ np.array([gx, gy, 1.0])
        np.testing.assert_allclose(pix[:2] / pix[2], h[:2] / h[2], rtol=1e-9)
    # Tilt: the angle between the optical axis and the downward vertical.
    axis = rot.T @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(axis[2])) == pytest.approx(55.0)


def test_render_mask_is_the_exact_warp_of_the_source_mask() -> None:
    img, mask = _source()
    view = _view(tilt_deg=40.0, heading_deg=20.0, focal_35mm=50.0, centre_scale=1.2)
    _, warped, sky = oblique.render_view(img, mask, view, W, H)
    assert not sky.any()
    k, rot, centre = oblique.camera(view, W, H)
    inv = np.linalg.inv(oblique.ground_homography(k, rot, centre))
    checked = 0
    for y in range(0, H, 7):
        for x in range(0, W, 7):
            s = inv @ np.array([x, y, 1.0])
            sx, sy = s[:2] / s[2]
            # Away from cell edges and inside the photo, nearest-neighbour is unambiguous.
            if (
                1 < sx < 399
                and 1 < sy < 299
                and min(sx % 50, 50 - sx % 50, sy % 50, 50 - sy % 50) > 1
            ):
                assert warped[y, x] == mask[int(round(sy)), int(round(sx))]
                checked += 1
    assert checked > 100
    assert set(np.unique(warped)) <= {0, 1}


def test_sky_above_the_horizon_is_never_flood() -> None:
    img, _ = _source()
    flood = np.ones((300, 400), np.uint8)  # everything on the ground is flood
    view = _view(tilt_deg=75.0, focal_35mm=24.0)
    rgb, warped, sky = oblique.render_view(img, flood, view, W, H)
    assert sky[0].all() and not sky[-1].any(), "the top row is sky, the bottom row ground"
    assert not warped[sky > 0].any() and warped[sky == 0].all()
    # Haze: the far ground just below the horizon is brighter/greyer than the near ground.
    first_ground = int(np.argmax(~sky.any(axis=1)))
    assert rgb[first_ground + 1].mean() > rgb[-1].mean()
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8


def test_renders_are_deterministic_per_photo_and_view() -> None:
    img, mask = _source()
    a = oblique.draw_view(oblique.view_rng(0, "p1", 2), 400, 300)
    b = oblique.draw_view(oblique.view_rng(0, "p1", 2), 400, 300)
    c = oblique.draw_view(oblique.view_rng(0, "p2", 2), 400, 300)
    assert a == b and a != c
    ra = oblique.render_view(img, mask, a, W, H)
    rb = oblique.render_view(img, mask, b, W, H)
    for x, y in zip(ra, rb, strict=True):
        np.testing.assert_array_equal(x, y)


def _dataset(root: Path, n: int = 10) -> PhotoDataset:
    rng = np.random.default_rng(0)
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    samples = []
    for i in range(n):
        img = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
        m = np.zeros((60, 80), np.uint8)
        m[20:, :30] = 5 if i % 2 == 0 else 9  # FloodNet class ids: 5 water, 9 grass
        Image.fromarray(img).save(root / "images" / f"{i}.jpg")
        Image.fromarray(m).save(root / "masks" / f"{i}.png")
        samples.append(
            Sample(
                str(i),
                root / "images" / f"{i}.jpg",
                int(i % 2 == 0),
                mask=root / "masks" / f"{i}.png",
                mask_classes=(1, 3, 5),
            )
        )
    return PhotoDataset(samples, ["not_flooded", "flooded"], {"kind": "floodnet"})


def test_render_set_is_cached_and_split_by_source_photo(tmp_path: Path) -> None:
    ds = _dataset(tmp_path / "fn")
    rs = oblique.RenderSettings(views_per_photo=3, width=64, height=48, source_long_side=80)
    renders = oblique.render_set(ds.samples, tmp_path / "cache", rs)
    assert len(renders) == 30 and all(r.image.is_file() and r.mask.is_file() for r in renders)
    first = renders[0].image.stat().st_mtime_ns
    again = oblique.render_set(ds.samples, tmp_path / "cache", rs)
    assert [r.image for r in again] == [r.image for r in renders]
    assert renders[0].image.stat().st_mtime_ns == first, "the cached set is reused"
    # Masks hold the flood/water classes (FloodNet 5 = water) as 0/1, sky cleared.
    for r in renders:
        m = np.asarray(Image.open(r.mask))
        assert set(np.unique(m)) <= {0, 1}
        if r.label == 0:
            assert not m.any(), "grass is not water"
    split = split_dataset(ds.samples, seed=0, val_fraction=0.2, test_fraction=0.2)
    parts = oblique.split_renders(renders, split)
    assert sum(len(v) for v in parts.values()) == len(renders)
    train_sources = {r.source for r in parts["train"]}
    assert train_sources.isdisjoint(split["test"]) and train_sources.isdisjoint(split["val"])
    assert {r.source for r in parts["test"]} == set(split["test"])
    leaky = {**split, "train": split["train"] + split["test"][:1]}
    with pytest.raises(InputError, match="leak"):
        oblique.split_renders(renders, leaky)
