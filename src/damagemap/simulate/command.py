"""``damagemap simulate OUT_DIR``: a simulated oblique flight with exact ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from damagemap.config import FlightSpec
from damagemap.errors import InputError
from damagemap.options import command_settings, setting_help, setting_option

#: ``damagemap simulate``'s flags and the FlightSpec fields they set (type, help and the
#: default shown come from the field: :class:`damagemap.options.SettingOption`).
_FLAGS: list[tuple[str, str]] = [
    ("--images", "images"),
    ("--lines", "lines"),
    ("--sorties", "sorties"),
    ("--sortie-heading-step", "sortie_heading_step_deg"),
    ("--sortie-offset", "sortie_offset_m"),
    ("--sortie-gap", "sortie_gap_s"),
    ("--agl", "agl_m"),
    ("--heading", "heading_deg"),
    ("--line-spacing", "line_spacing_m"),
    ("--spacing", "spacing_m"),
    ("--overlap", "overlap"),
    ("--spacing-jitter", "spacing_jitter"),
    ("--side", "side"),
    ("--horizon-fraction", "horizon_fraction"),
    ("--yaw-jitter", "yaw_jitter_deg"),
    ("--roll-jitter", "roll_jitter_deg"),
    ("--width", "width"),
    ("--height", "height"),
    ("--focal-mm", "focal_mm"),
    ("--sensor-width-mm", "sensor_width_mm"),
    ("--k1", "k1"),
    ("--k2", "k2"),
    ("--jpeg-quality", "jpeg_quality"),
    ("--noise", "noise_sigma"),
    ("--blur", "blur_sigma_max"),
    ("--exposure-jitter", "exposure_jitter"),
    ("--gps-sigma", "gps_sigma_h_m"),
    ("--gps-sigma-v", "gps_sigma_v_m"),
    ("--lat", "lat"),
    ("--lon", "lon"),
    ("--ground-elevation", "ground_elevation_m"),
    ("--dem-relief", "dem_relief_m"),
    ("--flood-fraction", "flood_fraction"),
    ("--ground-resolution", "ground_resolution_m"),
    ("--max-texels", "max_texels"),
    ("--fine-resolution", "fine_resolution_m"),
    ("--max-fine-texels", "max_fine_texels"),
    ("--max-range", "max_range_m"),
    ("--speed", "speed_mps"),
    ("--start-time", "start_time"),
    ("--seed", "seed"),
]


def _options(func: Any) -> Any:
    for flag, name in reversed(_FLAGS):
        func = setting_option(flag, name, setting=f"simulate.{name}")(func)
    return func


def _tilt_help() -> str:
    """--tilt's help: the tilt fields' documentation and defaults (it sets both)."""
    spec = FlightSpec()
    return (
        f"{setting_help('simulate.tilt_min_deg')} [settings simulate.tilt_min_deg, "
        f"simulate.tilt_max_deg, default: {spec.tilt_min_deg:g} {spec.tilt_max_deg:g}]"
    )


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
    help=_tilt_help(),
)
@_options
@click.option("--overwrite", is_flag=True, help="Replace a flight already in OUT_DIR.")
@click.pass_context
def simulate_command(
    ctx: click.Context,
    out_dir: Path,
    tilt: tuple[float, float] | None,
    overwrite: bool,
    **_: Any,
) -> None:
    """Render a simulated oblique flight over a flooded landscape into OUT_DIR.

    A seeded procedural landscape (fields, roads, houses, trees, a river with its flood and a
    pond) near Baton Rouge is photographed by a handheld camera out of the side window of a
    fixed-wing aircraft. The ground truth (true cameras, footprints, flood extent, per-photo
    flood masks) is written beside the photos so every stage can be scored.
    """
    from damagemap.progress import log
    from damagemap.simulate.flight import simulate_flight

    tilts = dict(zip(("tilt_min_deg", "tilt_max_deg"), sorted(tilt), strict=True)) if tilt else {}
    spec = command_settings(ctx, "simulate", **tilts)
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
