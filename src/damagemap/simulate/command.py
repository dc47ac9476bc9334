"""``damagemap simulate OUT_DIR``: a simulated oblique flight with exact ground truth."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import click

from damagemap.errors import InputError

# (flag, FlightSpec field, click type, help). Defaults come from FlightSpec itself.
_OPTIONS: list[tuple[str, str, Any, str]] = [
    ("--images", "images", int, "Number of photos."),
    ("--lines", "lines", int, "Number of near-straight flight lines (flown back and forth)."),
    (
        "--sorties",
        "sorties",
        int,
        "Separate flights over the same area, each of --lines lines, hours apart.",
    ),
    (
        "--sortie-heading-step",
        "sortie_heading_step_deg",
        float,
        "Each sortie's lines turn by this much from the previous sortie's, deg.",
    ),
    (
        "--sortie-offset",
        "sortie_offset_m",
        float,
        "Shift between consecutive sorties' tracks (along the look direction), metres.",
    ),
    ("--sortie-gap", "sortie_gap_s", float, "Time between sorties, seconds."),
    ("--agl", "agl_m", float, "Height above ground, metres (150-900 m is typical)."),
    ("--heading", "heading_deg", float, "Direction of travel of the first line, deg from north."),
    ("--line-spacing", "line_spacing_m", float, "Distance between flight lines, metres."),
    (
        "--spacing",
        "spacing_m",
        float,
        "Mean distance between photos, metres (default: from --overlap).",
    ),
    (
        "--overlap",
        "overlap",
        float,
        "Target forward overlap at the near edge of the frame (auto spacing).",
    ),
    (
        "--spacing-jitter",
        "spacing_jitter",
        float,
        "Irregular spacing: each gap is mean x U(1-j, 1+j).",
    ),
    ("--side", "side", click.Choice(["right", "left"]), "Window the photographer shoots from."),
    (
        "--horizon-fraction",
        "horizon_fraction",
        float,
        "Share of photos tilted up to show the horizon and sky.",
    ),
    ("--yaw-jitter", "yaw_jitter_deg", float, "Look-direction jitter, deg (1 sigma)."),
    (
        "--roll-jitter",
        "roll_jitter_deg",
        float,
        "Roll jitter about the optical axis, deg (1 sigma).",
    ),
    ("--width", "width", int, "Image width in pixels."),
    ("--height", "height", int, "Image height in pixels (default: 2/3 of the width)."),
    ("--focal-mm", "focal_mm", float, "Focal length, mm."),
    ("--sensor-width-mm", "sensor_width_mm", float, "Sensor width, mm (36 = full frame)."),
    ("--k1", "k1", float, "Radial distortion k1 (COLMAP RADIAL)."),
    ("--k2", "k2", float, "Radial distortion k2 (COLMAP RADIAL)."),
    ("--jpeg-quality", "jpeg_quality", int, "JPEG quality 1-100."),
    ("--noise", "noise_sigma", float, "Sensor noise, DN (1 sigma)."),
    ("--blur", "blur_sigma_max", float, "Maximum defocus blur, px (Gaussian sigma)."),
    ("--exposure-jitter", "exposure_jitter", float, "Exposure change between photos (+- share)."),
    (
        "--gps-sigma",
        "gps_sigma_h_m",
        float,
        "EXIF GPS error per horizontal axis, metres (1 sigma).",
    ),
    ("--gps-sigma-v", "gps_sigma_v_m", float, "EXIF GPS altitude error, metres (1 sigma)."),
    ("--lat", "lat", float, "Latitude of the site centre (WGS84)."),
    ("--lon", "lon", float, "Longitude of the site centre (WGS84)."),
    (
        "--ground-elevation",
        "ground_elevation_m",
        float,
        "Ground height above mean sea level, metres.",
    ),
    (
        "--dem-relief",
        "dem_relief_m",
        float,
        "Gentle relief amplitude, metres (0 = flat; writes truth/dem.tif).",
    ),
    ("--flood-fraction", "flood_fraction", float, "Share of the simulated area that is flooded."),
    (
        "--ground-resolution",
        "ground_resolution_m",
        float,
        "Texture resolution, metres per texel (coarsened to fit --max-texels).",
    ),
    (
        "--max-texels",
        "max_texels",
        int,
        "Texel budget of the texture (memory ~50 bytes each while generating).",
    ),
    (
        "--fine-resolution",
        "fine_resolution_m",
        float,
        "Resolution of the finer texture near the track, metres per texel.",
    ),
    ("--max-fine-texels", "max_fine_texels", int, "Texel budget of the finer texture (0 = none)."),
    (
        "--max-range",
        "max_range_m",
        float,
        "Masks and footprints stop at this distance from the camera, metres.",
    ),
    ("--speed", "speed_mps", float, "Ground speed, m/s (for the timestamps)."),
    ("--start-time", "start_time", str, "Capture time of the first photo (ISO 8601)."),
    ("--seed", "seed", int, "Random seed (same seed, same flight, byte for byte)."),
]


def _options(func: Any) -> Any:
    defaults = {f.name: f.default for f in dataclasses.fields(_spec_class())}
    for flag, name, typ, text in reversed(_OPTIONS):
        default = defaults[name]
        shown = "auto" if default is None else default
        func = click.option(flag, name, type=typ, default=None, help=f"{text} [default: {shown}]")(
            func
        )
    return func


def _spec_class() -> Any:
    from damagemap.simulate.flight import FlightSpec

    return FlightSpec


@click.command(
    "simulate",
    epilog="""
\b
Examples:
  damagemap simulate sim/                          # 24 oblique photos, 450 m above ground
  damagemap simulate sim/ --images 60 --lines 2 --agl 300 --tilt 40 70
  damagemap simulate sim/ --horizon-fraction 0.3 --gps-sigma 10 --seed 7
  damagemap simulate sim/ --dem-relief 15 --k1 -0.05   # terrain and lens distortion
  damagemap simulate sim/ --images 800 --lines 2 --sorties 4   # a response: 4 sorties
\b
Writes OUT_DIR/images/*.jpg (EXIF: GPS with error, time, focal length, camera) and
OUT_DIR/truth/: cameras.json (true pose and intrinsics; conventions inside), footprints.geojson,
flood.geojson, boundary.geojson, standing_water.geojson (a pond: water but not damage),
masks/NAME.png (255 = flooded ground in that photo).
""",
)
@click.argument("out_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--tilt",
    nargs=2,
    type=float,
    default=None,
    metavar="MIN MAX",
    help="Off-nadir tilt range, deg (0 = straight down). [default: "
    f"{_spec_class().tilt_min_deg:g} {_spec_class().tilt_max_deg:g}]",
)
@_options
@click.option("--overwrite", is_flag=True, help="Replace a flight already in OUT_DIR.")
def simulate_command(
    out_dir: Path, tilt: tuple[float, float] | None, overwrite: bool, **values: Any
) -> None:
    """Render a simulated oblique flight over a flooded landscape into OUT_DIR.

    A seeded procedural landscape (fields, roads, houses, trees, a river with its flood and a
    pond) near Baton Rouge is photographed by a handheld camera out of the side window of a
    fixed-wing aircraft. The ground truth (true cameras, footprints, flood extent, per-photo
    flood masks) is written beside the photos so every stage can be scored.
    """
    from damagemap.progress import log
    from damagemap.simulate.flight import simulate_flight

    spec_cls = _spec_class()
    kwargs = {k: v for k, v in values.items() if v is not None}
    if tilt is not None:
        kwargs["tilt_min_deg"], kwargs["tilt_max_deg"] = sorted(tilt)
    spec = spec_cls(**kwargs)
    _prepare(out_dir, overwrite)
    sim = simulate_flight(out_dir, spec)
    n_h = sum(c.horizon for c in sim.cameras)
    log.info(
        "simulate: %d photos (%d with horizon) in %s, flood %.0f%% of %.2f km2, texture %.2f m/px, %.1f s",
        len(sim.images), n_h, sim.images_dir, 100 * sim.stats["flood_fraction"],
        sim.boundary.area / 1e6, sim.stats["texture_resolution_m"], sim.stats["seconds_total"],
    )  # fmt: skip
    click.echo(str(sim.root))


def _prepare(out_dir: Path, overwrite: bool) -> None:
    """Refuse to mix two flights in one folder; with --overwrite remove the old photos/truth."""
    images = out_dir / "images"
    truth = out_dir / "truth"
    old = sorted(images.glob("*.jpg")) if images.is_dir() else []
    if old and not overwrite:
        raise InputError(
            f"{images} already holds {len(old)} photos: pass --overwrite or choose another folder"
        )
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir} is a file, not a folder")
    for path in old:
        path.unlink()
    if (truth / "masks").is_dir():
        for path in (truth / "masks").glob("*.png"):
            path.unlink()
