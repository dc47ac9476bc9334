"""Oblique training and test views rendered from nadir photos and their masks.

No real oblique flood photo with a pixel mask is available, so each nadir photo (FloodNet) is
treated as a textured ground plane and photographed again by a virtual handheld camera:

- **camera model**: a pinhole camera with the field of view of a DSLR (full-frame focal
  lengths 24-85 mm, 3:2 sensor cropped to the render's aspect), tilted 30-75 deg off nadir
  (:data:`TILT_RANGE_DEG`), at a random heading and a small roll; the ground plane is the
  nadir photo (1 unit = 1 source pixel). The image of a plane through a pinhole camera is a
  homography, so the render is ``cv2.warpPerspective`` of the photo, and the mask is warped by
  the *same* homography with nearest-neighbour sampling: the oblique masks are exact.
- **scale**: the slant range to the image centre is drawn so that one render pixel covers
  0.8-3 source pixels there; the near edge is sharper, the far edge coarser (real perspective
  scale change). Ground beyond the nadir photo is its mirror image (texture and mask alike).
- **sky and haze**: rays at or above the horizon are sky (a vertical gradient, label 0: sky
  is never flood); ground is blended with the haze colour by ``1 - exp(-range / visibility)``,
  so the ground fades into the horizon.
- **photometry**: exposure (gain, gamma), white balance (per-channel gains), Gaussian or
  motion blur, sensor noise, JPEG recompression (quality 35-92).

Everything is drawn from a generator seeded by (seed, photo key, view index), so a render
is reproducible on its own, independent of the other photos. :func:`render_set` writes a
cached render set on disk (``DIR/renders-KEY/``; KEY hashes the settings and the source files),
so training epochs and the benchmark do not re-render. Renders are always tied to their
source photo (``source`` in ``index.json``): the training/validation/test split by source
photo (:func:`damagemap.classify.datasets.split_dataset`) decides which renders a model may
train on, so no view of a test photo is ever in training.
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from damagemap.errors import InputError
from damagemap.progress import log, track

#: Camera tilt off nadir (degrees).
TILT_RANGE_DEG = (30.0, 75.0)
#: Full-frame (36 x 24 mm) equivalent focal lengths of handheld DSLR zooms (mm).
FOCAL_RANGE_MM = (24.0, 85.0)
#: Render pixels per source pixel at the image centre is 1 / U(this range).
CENTRE_SCALE_RANGE = (0.8, 3.0)
RENDER_VERSION = 1

U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class ObliqueView:
    """The random parameters of one rendered view (stored in the render index)."""

    tilt_deg: float
    heading_deg: float
    roll_deg: float
    focal_35mm: float
    centre_scale: float
    centre_x: float
    centre_y: float
    visibility: float
    gain: float
    gamma: float
    white_balance: tuple[float, float, float]
    blur_sigma: float
    motion_blur_px: int
    noise_sigma: float
    jpeg_quality: int


def view_rng(seed: int, key: str, index: int) -> np.random.Generator:
    """The generator of view ``index`` of photo ``key`` (independent of every other photo)."""
    return np.random.default_rng([int(seed), zlib.crc32(key.encode("utf-8")), int(index)])


def draw_view(rng: np.random.Generator, src_w: int, src_h: int) -> ObliqueView:
    """Random camera and photometric parameters of one view."""
    return ObliqueView(
        tilt_deg=float(rng.uniform(*TILT_RANGE_DEG)),
        heading_deg=float(rng.uniform(0.0, 360.0)),
        roll_deg=float(rng.normal(0.0, 3.0)),
        # log-uniform focal length: wide and tele about equally likely
        focal_35mm=float(math.exp(rng.uniform(*np.log(FOCAL_RANGE_MM)))),
        centre_scale=float(rng.uniform(*CENTRE_SCALE_RANGE)),
        centre_x=float(rng.uniform(0.3, 0.7) * src_w),
        centre_y=float(rng.uniform(0.3, 0.7) * src_h),
        # visibility in multiples of the source photo's diagonal
        visibility=float(rng.uniform(4.0, 12.0) * math.hypot(src_w, src_h)),
        gain=float(rng.uniform(0.7, 1.3)),
        gamma=float(rng.uniform(0.8, 1.25)),
        white_balance=(
            float(rng.uniform(0.88, 1.12)),
            1.0,
            float(rng.uniform(0.88, 1.12)),
        ),
        blur_sigma=float(rng.uniform(0.3, 1.5)) if rng.random() < 0.5 else 0.0,
        motion_blur_px=int(rng.integers(3, 8)) if rng.random() < 0.2 else 0,
        noise_sigma=float(rng.uniform(0.0, 4.0)),
        jpeg_quality=int(rng.integers(35, 93)),
    )


def camera(
    view: ObliqueView, out_w: int, out_h: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(K, R, C) of the virtual camera: x_cam = R (X - C), pixel ~ K x_cam.

    World frame: ground plane z = 0 with x = source column and y = source row (so the frame is
    left-handed on the ground; z points *down* into the ground to make it right-handed).
    """
    # Focal length in pixels: a full-frame 36 mm wide sensor cropped to the render's aspect.
    f = view.focal_35mm / 36.0 * out_w
    k = np.array([[f, 0.0, out_w / 2.0], [0.0, f, out_h / 2.0], [0.0, 0.0, 1.0]])
    # World: x = column, y = row, z = into the ground (right-handed). A nadir camera has
    # camera x = world x, camera y = world y, camera z (viewing direction) = world z.
    t = math.radians(view.tilt_deg)
    h = math.radians(view.heading_deg)
    r = math.radians(view.roll_deg)
    # Tilt: rotate the viewing direction from straight down towards -y_cam (image "up").
    rx = np.array([[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]])
    rz = np.array([[math.cos(h), -math.sin(h), 0], [math.sin(h), math.cos(h), 0], [0, 0, 1]])
    rroll = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
    # camera-to-world rotation: heading about the world vertical, then tilt, then roll.
    cam_to_world = rz @ rx @ rroll
    rot = cam_to_world.T
    view_dir = cam_to_world @ np.array([0.0, 0.0, 1.0])
    # Slant range to the ground point at the image centre: one render pixel covers
    # centre_scale source pixels there (range / f = ground units per pixel, perpendicular).
    rng_c = view.centre_scale * f
    target = np.array([view.centre_x, view.centre_y, 0.0])
    centre = target - rng_c * view_dir
    return k, rot, centre


def ground_homography(
    k: npt.NDArray[np.float64], rot: npt.NDArray[np.float64], centre: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """Homography source pixel (x, y, 1) on the plane z = 0 -> render pixel."""
    m = np.column_stack([rot[:, 0], rot[:, 1], -rot @ centre])
    hom = k @ m
    return np.asarray(hom / hom[2, 2], dtype=np.float64)


def _ray_geometry(
    k: npt.NDArray[np.float64],
    rot: npt.NDArray[np.float64],
    centre: npt.NDArray[np.float64],
    out_w: int,
    out_h: int,
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.float64]]:
    """(sky mask, range to the ground) per render pixel (range = inf for sky)."""
    xs, ys = np.meshgrid(np.arange(out_w) + 0.5, np.arange(out_h) + 0.5)
    pix = np.stack([xs, ys, np.ones_like(xs)], axis=-1) @ np.linalg.inv(k).T
    dirs = pix @ rot  # = (R^T d) for each pixel: world direction of the ray
    dz = dirs[..., 2]  # world z points into the ground: the ray reaches it when dz > 0
    height = -centre[2]  # camera height above the plane (z is negative above it)
    norm = np.linalg.norm(dirs, axis=-1)
    # Rays within a hair of the horizon hit the ground absurdly far away: count them as sky.
    sky = dz <= 1e-3 * norm
    with np.errstate(divide="ignore", invalid="ignore"):
        dist = np.where(sky, np.inf, height * norm / np.maximum(dz, 1e-12))
    return sky, dist


def render_view(
    image: U8, flood: U8, view: ObliqueView, out_w: int, out_h: int
) -> tuple[U8, U8, U8]:
    """(RGB render, flood mask 0/1, sky mask 0/1) of one view of a nadir photo.

    ``image`` is RGB (H, W, 3), ``flood`` a 0/1 mask of the same size. The flood mask is the
    source mask warped by the same homography (nearest neighbour) with sky pixels cleared.
    """
    src_h, src_w = flood.shape
    if image.shape[:2] != flood.shape:
        raise ValueError(f"image {image.shape[:2]} and mask {flood.shape} differ in size")
    k, rot, centre = camera(view, out_w, out_h)
    hom = ground_homography(k, rot, centre)
    sky, dist = _ray_geometry(k, rot, centre, out_w, out_h)
    # Pre-blur the source where the render minifies strongly (cheap anti-aliasing): the
    # centre scale is the typical minification; the far field is then covered by haze.
    src: Any = image
    if view.centre_scale > 1.5:
        sigma = 0.5 * (view.centre_scale - 1.0)
        src = cv2.GaussianBlur(image, (0, 0), sigma)
    rgb = cv2.warpPerspective(
        src, hom, (out_w, out_h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101
    )
    mask = cv2.warpPerspective(
        flood, hom, (out_w, out_h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REFLECT_101
    )
    rng = np.random.default_rng(zlib.crc32(json.dumps(asdict(view)).encode()))
    haze_col = np.array([200, 205, 212], dtype=np.float64) * rng.uniform(0.85, 1.05)
    out = rgb.astype(np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        alpha = np.where(sky, 1.0, 1.0 - np.exp(-dist / view.visibility))
    out = out * (1 - alpha[..., None]) + haze_col * alpha[..., None]
    if sky.any():
        # Sky: brighter and bluer upwards, haze colour at the horizon.
        rows = np.nonzero(sky.any(axis=1))[0]
        top_col = np.array([120, 160, 215], dtype=np.float64) * rng.uniform(0.85, 1.1)
        span = max(1, rows.max() + 1)
        frac = (np.arange(out_h, dtype=np.float64) / span).clip(0, 1)[:, None, None]
        sky_rgb = top_col * (1 - frac) + haze_col * frac
        out = np.where(sky[..., None], np.broadcast_to(sky_rgb, out.shape), out)
    # Exposure and white balance.
    out = 255.0 * (np.clip(out * view.gain, 0, 255) / 255.0) ** view.gamma
    out = out * np.array(view.white_balance)[None, None, :]
    img: Any = np.clip(out, 0, 255).astype(np.uint8)
    if view.blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), view.blur_sigma)
    if view.motion_blur_px > 0:
        kern: Any = np.zeros((view.motion_blur_px, view.motion_blur_px), np.float32)
        kern[view.motion_blur_px // 2, :] = 1.0 / view.motion_blur_px
        centre_px = (view.motion_blur_px / 2 - 0.5, view.motion_blur_px / 2 - 0.5)
        turn = cv2.getRotationMatrix2D(centre_px, float(rng.uniform(0, 180)), 1.0)
        kern = cv2.warpAffine(kern, turn, kern.shape[::-1])
        kern /= max(float(kern.sum()), 1e-6)
        img = np.asarray(cv2.filter2D(img, -1, kern), dtype=np.uint8)
    if view.noise_sigma > 0:
        noise = rng.normal(0.0, view.noise_sigma, img.shape)
        img = np.clip(img.astype(np.float64) + noise, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, view.jpeg_quality]
    )
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if decoded is None:
        raise RuntimeError("JPEG decoding failed")
    rgb_out = np.ascontiguousarray(cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    flood_out = np.where(sky, 0, mask).astype(np.uint8)
    return rgb_out, flood_out, sky.astype(np.uint8)


# -- render sets on disk ---------------------------------------------------------------------


@dataclass(frozen=True)
class RenderSettings:
    """What a render set depends on (its cache key)."""

    views_per_photo: int = 8
    width: int = 448
    height: int = 336
    seed: int = 0
    #: Long side the source photo is decoded at before warping.
    source_long_side: int = 1000

    def __post_init__(self) -> None:
        if self.views_per_photo < 1:
            raise InputError("oblique views per photo must be >= 1")
        if min(self.width, self.height) < 32:
            raise InputError("oblique render size must be at least 32 x 32")


@dataclass
class Render:
    """One rendered view on disk."""

    source: str
    index: int
    image: Path
    mask: Path
    label: int


def _source_signature(samples: list[Any]) -> list[tuple[str, int, int, int]]:
    out = []
    for s in samples:
        st = s.path.stat()
        ms = s.mask.stat().st_size if s.mask is not None else -1
        out.append((s.key, int(st.st_size), int(st.st_mtime_ns), ms))
    return out


def render_set_key(samples: list[Any], settings: RenderSettings) -> str:
    from damagemap.config import hash_jsonable

    return hash_jsonable(
        {
            "version": RENDER_VERSION,
            "settings": asdict(settings),
            "sources": _source_signature(samples),
        }
    )[:16]


def load_source(sample: Any, long_side: int) -> tuple[U8, U8]:
    """(RGB image, 0/1 flood mask) of a sample at ``long_side`` (mask by nearest neighbour)."""
    from damagemap.classify.datasets import flood_target

    bgr = cv2.imread(str(sample.path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"cannot read photo {sample.path}")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    h, w = rgb.shape[:2]
    flood = flood_target(sample, (w, h))
    if flood.shape != (h, w):  # a few FloodNet masks are not at their photo's aspect ratio
        flood = cv2.resize(flood, (w, h), interpolation=cv2.INTER_NEAREST)
    scale = long_side / max(w, h)
    if scale < 1.0:
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        flood = cv2.resize(flood, size, interpolation=cv2.INTER_NEAREST)
    return np.ascontiguousarray(rgb), flood


def render_set(
    samples: list[Any], root: str | Path, settings: RenderSettings | None = None
) -> list[Render]:
    """Render (or reuse) ``views_per_photo`` oblique views of every sample under ``root``.

    The set lives in ``root/renders-KEY/`` with ``index.json`` written last (a killed render
    is redone). Each view's file name carries its source key, so views are never separated
    from the photo they come from.
    """
    settings = settings or RenderSettings()
    key = render_set_key(samples, settings)
    folder = Path(root) / f"renders-{key}"
    index = folder / "index.json"
    if index.is_file():
        data = json.loads(index.read_text(encoding="utf-8"))
        renders = [
            Render(r["source"], r["index"], folder / r["image"], folder / r["mask"], r["label"])
            for r in data["renders"]
        ]
        if all(r.image.is_file() and r.mask.is_file() for r in renders):
            return renders
    from damagemap.workdir import atomic_path, write_json_atomic

    folder.mkdir(parents=True, exist_ok=True)
    renders = []
    rows = []
    for s in track(samples, "oblique renders", total=len(samples), unit="photo"):
        rgb, flood = load_source(s, settings.source_long_side)
        safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in s.key)
        for i in range(settings.views_per_photo):
            view = draw_view(view_rng(settings.seed, s.key, i), flood.shape[1], flood.shape[0])
            img, mask, _sky = render_view(rgb, flood, view, settings.width, settings.height)
            name = f"{safe}_{zlib.crc32(s.key.encode()):08x}_v{i:02d}"
            img_path, mask_path = folder / f"{name}.jpg", folder / f"{name}.png"
            with atomic_path(img_path) as tmp:
                cv2.imwrite(
                    str(tmp), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95]
                )
            with atomic_path(mask_path) as tmp:
                cv2.imwrite(str(tmp), mask)
            renders.append(Render(s.key, i, img_path, mask_path, int(s.label)))
            rows.append(
                {
                    "source": s.key,
                    "index": i,
                    "image": img_path.name,
                    "mask": mask_path.name,
                    "label": int(s.label),
                    "view": asdict(view),
                }
            )
    write_json_atomic(index, {"key": key, "settings": asdict(settings), "renders": rows})
    log.info("rendered %d oblique views into %s", len(renders), folder)
    return renders


def renders_of(renders: list[Render], keys: set[str] | list[str]) -> list[Render]:
    """The renders whose source photo is one of ``keys`` (e.g. a split's photos)."""
    wanted = set(keys)
    return [r for r in renders if r.source in wanted]


def split_renders(renders: list[Render], split: dict[str, list[str]]) -> dict[str, list[Render]]:
    """Renders per split part, by their SOURCE photo's part; refuses a split in which one
    photo is in two parts (its views would leak from training into evaluation)."""
    parts = {name: set(keys) for name, keys in split.items()}
    names = list(parts)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            shared = parts[a] & parts[b]
            if shared:
                raise InputError(
                    f"photos {sorted(shared)[:3]} are in both the {a} and {b} splits: "
                    "their oblique views would leak between them"
                )
    return {name: renders_of(renders, keys) for name, keys in parts.items()}
