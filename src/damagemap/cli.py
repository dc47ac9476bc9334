"""The ``damagemap`` command: a thin layer over the stage functions in ``damagemap.pipeline``.

Each sub-command parses options, calls one library function and prints a short summary.
User errors (:class:`damagemap.errors.DamagemapError`) become one line on stderr and exit 2.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path
from typing import Any

import click

from damagemap import __version__
from damagemap.config import Settings, parse_override
from damagemap.errors import DamagemapError
from damagemap.progress import configure, is_quiet
from damagemap.workdir import STAGES, WorkDir

EXAMPLES = """
\b
Typical use:
  damagemap simulate sample/                      # a simulated flight with ground truth
  damagemap run sample/images --out out/          # photos -> damage polygons + map
  damagemap evaluate out/ --reference sample/truth/flood.geojson
  damagemap demo                                  # all of the above, end to end
"""


class _Group(click.Group):
    """Turns DamagemapError into one clear line and a non-zero exit, never a traceback."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except DamagemapError as exc:
            click.echo(f"damagemap: error: {exc}", err=True)
            sys.exit(2)
        except KeyboardInterrupt:
            click.echo("damagemap: interrupted; rerun the same command to resume", err=True)
            sys.exit(130)


@click.group(cls=_Group, epilog=EXAMPLES)
@click.version_option(__version__, prog_name="damagemap")
@click.option("-v", "--verbose", is_flag=True, help="Log details (debug level).")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors; no progress bars.")
@click.option(
    "--config",
    "config_path",
    type=click.Path(dir_okay=False, path_type=Path),
    help="TOML settings file (sections ingest, georeference, detect, localize, evaluate).",
)
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="SECTION.KEY=VALUE",
    help="Override one setting, e.g. --set georeference.min_inlier_ratio=0.3 (repeatable).",
)
@click.pass_context
def cli(
    ctx: click.Context,
    verbose: bool,
    quiet: bool,
    config_path: Path | None,
    overrides: tuple[str, ...],
) -> None:
    """Georeferenced flood-damage polygons from oblique aerial photos.

    The method of Garcia Franceschini, Liu & Amin (2021): a CNN classifier and its class
    activation map estimate damage in each photo; structure from motion with GPS priors and an
    upright ground plane gives each photo an image-to-ground homography; the damage polygons
    are mapped to the ground, merged, and scored against a reference flood extent.
    """
    configure(verbose=verbose, quiet=quiet)
    ctx.ensure_object(dict)
    ctx.obj["config_path"] = config_path
    ctx.obj["overrides"] = dict(parse_override(o) for o in overrides)


def load_settings(ctx: click.Context, **flag_overrides: Any) -> Settings:
    """Settings from defaults, --config, --set and the command's own flags (None = not given)."""
    overrides = dict(ctx.obj.get("overrides", {}))
    overrides.update({k: v for k, v in flag_overrides.items() if v is not None})
    return Settings.load(ctx.obj.get("config_path"), overrides)


def echo_summary(title: str, summary: dict[str, Any]) -> None:
    if is_quiet():
        return
    click.echo(f"{title}:")
    for key, value in summary.items():
        if isinstance(value, dict | list):
            value = json.dumps(value)
        click.echo(f"  {key}: {value}")


out_option = click.option(
    "--out",
    "out",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Output folder of the run (created; rerunning resumes).",
)
force_option = click.option(
    "--force",
    "force",
    multiple=True,
    type=click.Choice(STAGES),
    help="Redo this stage (and those after it) even if it finished before. Repeatable.",
)
images_argument = click.argument(
    "images_dir", type=click.Path(exists=True, file_okay=False, path_type=Path)
)


@cli.command()
@images_argument
@out_option
@click.option(
    "--ladi-metadata",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="LADI-style CSV (url/s3_path, gps_lat, gps_lon, gps_alt, timestamp) used for photos without GPS EXIF.",
)
@force_option
@click.pass_context
def ingest(
    ctx: click.Context,
    images_dir: Path,
    out: Path,
    ladi_metadata: Path | None,
    force: tuple[str, ...],
) -> None:
    """Read GPS, time and optics of every photo in IMAGES_DIR into OUT/images.geojson."""
    from damagemap import pipeline

    settings = load_settings(ctx)
    work = WorkDir(out)
    result = pipeline.stage_ingest(work, images_dir, settings, ladi_metadata, "ingest" in force)
    echo_summary("ingest", result.summary)


@cli.command()
@images_argument
@out_option
@click.option("--mapper", type=click.Choice(["incremental", "global"]), help="COLMAP mapper.")
@click.option(
    "--gps-sigma", type=float, help="Horizontal GPS error, 1 sigma in metres (default 4)."
)
@click.option(
    "--min-inlier-ratio",
    type=float,
    help="Keep photos with at least this homography inlier share (0.2).",
)
@click.option(
    "--max-area", type=float, help="gamma_area: drop footprints larger than this many km2 (5)."
)
@click.option(
    "--max-aspect", type=float, help="gamma_aspect: drop footprints more elongated than this (4)."
)
@click.option(
    "--horizon",
    type=click.Choice(["drop", "clip"]),
    help="Drop photos that see the horizon, or clip them.",
)
@click.option(
    "--dem",
    type=click.Path(exists=True, dir_okay=False),
    help="DEM GeoTIFF (any CRS, heights in metres): footprints and damage polygons are ray-cast onto it.",
)
@click.option(
    "--sift-size", type=int, help="SIFT on photos downscaled to this long side in pixels (1600)."
)
@click.option(
    "--registration",
    type=click.Choice(["upright", "plain"]),
    help="upright: ground plane + up-vector (default); plain: GPS similarity only (baseline).",
)
@force_option
@click.pass_context
def georeference(
    ctx: click.Context,
    images_dir: Path,
    out: Path,
    mapper: str | None,
    gps_sigma: float | None,
    min_inlier_ratio: float | None,
    max_area: float | None,
    max_aspect: float | None,
    horizon: str | None,
    dem: str | None,
    sift_size: int | None,
    registration: str | None,
    force: tuple[str, ...],
) -> None:
    """Structure from motion with GPS priors -> footprints.geojson and per-photo homographies."""
    from damagemap import pipeline

    settings = load_settings(
        ctx,
        **{
            "georeference.mapper": mapper,
            "georeference.gps_sigma_horizontal_m": gps_sigma,
            "georeference.min_inlier_ratio": min_inlier_ratio,
            "georeference.max_footprint_area_km2": max_area,
            "georeference.max_footprint_aspect": max_aspect,
            "georeference.horizon": horizon,
            "georeference.dem": dem,
            "georeference.sift_max_image_size": sift_size,
            "georeference.registration": registration,
        },
    )
    work = WorkDir(out)
    pipeline.stage_ingest(work, images_dir, settings, None, "ingest" in force)
    result = pipeline.stage_georeference(work, images_dir, settings, "georeference" in force)
    echo_summary("georeference", result.summary)


@cli.command()
@images_argument
@out_option
@click.option(
    "--model", help="Model file (.safetensors + .json); default: the shipped FloodNet model."
)
@click.option(
    "--threshold",
    type=float,
    help="Decision threshold on the flood probability (default: the model's).",
)
@click.option("--long-side", type=int, help="Inference size: long side in pixels (448).")
@click.option(
    "--device", type=click.Choice(["auto", "cpu", "cuda"]), help="Where to run the network."
)
@force_option
@click.pass_context
def detect(
    ctx: click.Context,
    images_dir: Path,
    out: Path,
    model: str | None,
    threshold: float | None,
    long_side: int | None,
    device: str | None,
    force: tuple[str, ...],
) -> None:
    """Flood probability and CAM damage polygons per photo -> OUT/detections.json + masks/."""
    from damagemap import pipeline

    settings = load_settings(
        ctx,
        **{
            "detect.model": model,
            "detect.threshold": threshold,
            "detect.long_side": long_side,
            "detect.device": device,
        },
    )
    work = WorkDir(out)
    pipeline.stage_ingest(work, images_dir, settings, None, "ingest" in force)
    result = pipeline.stage_detect(work, images_dir, settings, None, "detect" in force)
    echo_summary("detect", result.summary)


@cli.command()
@images_argument
@out_option
@click.option("--model", help="Model file for detection (default: the shipped FloodNet model).")
@click.option(
    "--detections",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Use this detections.json (from any detector or a human) instead of running the classifier.",
)
@click.option(
    "--ladi-metadata",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="LADI-style GPS CSV.",
)
@click.option(
    "--reference",
    type=click.Path(exists=True, path_type=Path),
    help="Also evaluate against this flood extent.",
)
@click.option(
    "--boundary",
    type=click.Path(exists=True, path_type=Path),
    help="Evaluation boundary (area of interest).",
)
@click.option(
    "--format",
    "formats",
    multiple=True,
    type=click.Choice(["gpkg", "gdb"]),
    help="GIS output besides GeoJSON: gpkg (always written) and gdb (Esri FileGDB, OUT/damagemap.gdb). Repeatable.",
)
@force_option
@click.pass_context
def run(
    ctx: click.Context,
    images_dir: Path,
    out: Path,
    model: str | None,
    detections: Path | None,
    ladi_metadata: Path | None,
    reference: Path | None,
    boundary: Path | None,
    formats: tuple[str, ...],
    force: tuple[str, ...],
) -> None:
    """The whole pipeline: ingest -> detect + georeference -> localize -> GIS outputs and map."""
    from damagemap import pipeline

    if model and detections:
        raise click.UsageError("give --model or --detections, not both")
    fmt = sorted({"gpkg", *formats}) if formats else None
    settings = load_settings(ctx, **{"detect.model": model, "localize.formats": fmt})
    work = WorkDir(out)
    results = pipeline.run_all(
        work, images_dir, settings, detections, ladi_metadata, reference, boundary, set(force)
    )
    for r in results:
        echo_summary(r.stage + (" (cached)" if r.skipped else ""), r.summary)


@cli.command()
@click.argument("out", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option(
    "--reference",
    required=True,
    type=click.Path(exists=True, path_type=Path),
    help="Reference flood extent (any GDAL vector format, any CRS).",
)
@click.option(
    "--boundary",
    type=click.Path(exists=True, path_type=Path),
    help="Area of interest (any GDAL vector format, any CRS); default: none, every estimate counts (recall is always measured within the area the used photos see).",
)
@click.pass_context
def evaluate(ctx: click.Context, out: Path, reference: Path, boundary: Path | None) -> None:
    """Score a finished run in OUT against a reference extent (never redoes SfM)."""
    from damagemap import pipeline

    settings = load_settings(ctx)
    work = WorkDir(out, create=False)
    result = pipeline.stage_evaluate(work, settings, reference, boundary, force=True)
    pipeline.stage_report(work, settings, force=True)
    echo_summary("evaluate", result.summary)


# Commands defined beside the code they drive (each keeps its heavy imports inside the function).
# --- command registry ---
_REGISTERED_COMMANDS = (
    ("damagemap.simulate.command", "simulate_command"),
    ("damagemap.classify.command", "train_command"),
    ("damagemap.classify.command", "evaluate_classifier_command"),
    ("damagemap.demo", "demo_command"),
)
for _module, _name in _REGISTERED_COMMANDS:
    cli.add_command(getattr(importlib.import_module(_module), _name))
# --- end command registry ---


def main() -> None:
    cli(prog_name="damagemap")


if __name__ == "__main__":
    main()
