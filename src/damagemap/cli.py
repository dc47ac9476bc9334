"""The ``damagemap`` command: a thin layer over the stage functions in ``damagemap.pipeline``.

Each sub-command parses options, calls one library function and prints a short summary.
User errors (:class:`damagemap.errors.DamagemapError`) become one line on stderr and exit 2.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import sys
from pathlib import Path
from typing import Any

import click

from damagemap import __version__
from damagemap.config import Settings, parse_override
from damagemap.errors import DamagemapError, describe_os_error
from damagemap.options import setting_flags, setting_option
from damagemap.progress import configure, is_quiet
from damagemap.workdir import STAGES, WorkDir

EXAMPLES = """
\b
Typical use:
  damagemap simulate sample/                      # a simulated flight with ground truth
  damagemap run sample/images --out out/          # photos -> damage polygons + map
  damagemap evaluate out/ --reference sample/truth/flood.geojson
  damagemap config --section localize             # the effective settings, as TOML
  damagemap demo                                  # all of the above, end to end

\b
-v/-q go before or after the command (damagemap run ... -q). Shell completion (click):
  bash: eval "$(_DAMAGEMAP_COMPLETE=bash_source damagemap)"   # in ~/.bashrc
  zsh:  eval "$(_DAMAGEMAP_COMPLETE=zsh_source damagemap)"    # in ~/.zshrc
  fish: _DAMAGEMAP_COMPLETE=fish_source damagemap > ~/.config/fish/completions/damagemap.fish
"""

#: The examples each command's --help ends with (commands defined in other modules keep
#: theirs when they have some).
COMMAND_EXAMPLES = {
    "ingest": [
        "damagemap ingest photos/ --out out/",
        "damagemap ingest photos/ --out out/ --ladi-metadata flood_tiny_metadata.csv",
    ],
    "georeference": [
        "damagemap georeference photos/ --out out/",
        "damagemap georeference photos/ --out out/ --horizon clip --max-area 10",
        "damagemap georeference photos/ --out out/ --dem dem.tif --gps-sigma 8",
    ],
    "detect": [
        "damagemap detect photos/ --out out/",
        "damagemap detect photos/ --out out/ --model my.safetensors --threshold 0.6",
    ],
    "run": [
        "damagemap run photos/ --out out/",
        "damagemap run photos/ --out out/ --reference flood.shp --boundary parish.geojson",
        "damagemap run photos/ --out out/ --crs EPSG:3452 --format gdb   # State Plane GIS files",
        "damagemap run photos/ --out out/ --basemap tiles.mbtiles        # offline basemap",
        "damagemap run photos/ --out out/ --detections detections.json -q",
        "damagemap --set localize.min_region_area_m2=100 run photos/ --out out/",
        "damagemap run photos/ --out out/ --cluster local:4             # 4 Dask worker processes",
        "damagemap run /shared/photos --out /shared/out --scheduler tcp://HOST:8786",
    ],
    "evaluate": [
        "damagemap evaluate out/ --reference flood.geojson",
        "damagemap evaluate out/ --reference Flood_Area.shp --boundary parish.geojson",
    ],
    "config": [
        "damagemap config",
        "damagemap --config my.toml --set localize.crs=EPSG:3452 config",
        "damagemap config --section georeference > settings.toml   # edit, then --config",
    ],
    "evaluate-classifier": [
        "damagemap evaluate-classifier A.safetensors B.safetensors --floodnet data/floodnet",
    ],
    "demo": [
        "damagemap demo",
        "damagemap demo --out /tmp/demo --open",
    ],
}


def _one_line(text: str) -> str:
    """A message as one line (file names may hold newlines; GDAL messages often do)."""
    return " ".join(text.split()) if "\n" in text or "\r" in text else text


def open_work(
    ctx: click.Context, out: Path, images_dir: Path | None = None, create: bool = True
) -> WorkDir:
    """OUT for this command: checked (:func:`damagemap.workdir.check_output_folder`) before
    anything is written, then locked until the command ends, so two commands never share it."""
    return ctx.with_resource(WorkDir.open(out, images_dir, create=create))


class _Group(click.Group):
    """Turns DamagemapError into one clear line and a non-zero exit, never a traceback."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except DamagemapError as exc:
            click.echo(f"damagemap: error: {_one_line(str(exc))}", err=True)
            sys.exit(2)
        except OSError as exc:
            # Disk full, permission denied, read-only disk, ...: something the user can fix.
            # Outputs are written atomically, so the previous files are intact.
            message = describe_os_error(exc)
            if message is None:
                raise
            click.echo(f"damagemap: error: {_one_line(message)}", err=True)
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
    help="TOML settings file (sections "
    + ", ".join(f.name for f in dataclasses.fields(Settings))
    + "; damagemap config prints one).",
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
    ctx.obj["verbose"], ctx.obj["quiet"] = verbose, quiet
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


def run_one_stage(
    ctx: click.Context,
    stage: str,
    images_dir: Path,
    out: Path,
    force: tuple[str, ...],
    ladi_metadata: Path | None = None,
) -> None:
    """The body of ``ingest``, ``georeference`` and ``detect``: settings (with the command's
    setting options, :func:`setting_flags`), the locked OUT, ingest (every stage's input),
    then ``stage``, and its summary."""
    from damagemap import pipeline

    settings = load_settings(ctx, **setting_flags(ctx))
    work = open_work(ctx, out, images_dir)
    # Classifying needs no position: photos without GPS are detected too.
    result = pipeline.stage_ingest(
        work, images_dir, settings, ladi_metadata, "ingest" in force, require_gps=stage != "detect"
    )
    if stage == "georeference":
        result = pipeline.stage_georeference(work, images_dir, settings, "georeference" in force)
    elif stage == "detect":
        result = pipeline.stage_detect(work, images_dir, settings, None, "detect" in force)
    echo_summary(stage, result.summary)


out_option = click.option(
    "--out",
    "out",
    required=True,
    type=click.Path(path_type=Path),  # A file here is refused in one line (open_work).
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
    run_one_stage(ctx, "ingest", images_dir, out, force, ladi_metadata=ladi_metadata)


@cli.command()
@images_argument
@out_option
@setting_option("--mapper", setting="georeference.mapper")
@setting_option("--gps-sigma", setting="georeference.gps_sigma_horizontal_m")
@setting_option("--min-inlier-ratio", setting="georeference.min_inlier_ratio")
@setting_option("--max-area", setting="georeference.max_footprint_area_km2")
@setting_option("--max-aspect", setting="georeference.max_footprint_aspect")
@setting_option("--horizon", setting="georeference.horizon")
@setting_option("--dem", setting="georeference.dem", type=click.Path(exists=True, dir_okay=False))
@setting_option("--sift-size", setting="georeference.sift_max_image_size")
@setting_option("--registration", setting="georeference.registration")
@force_option
@click.pass_context
def georeference(
    ctx: click.Context, images_dir: Path, out: Path, force: tuple[str, ...], **_: Any
) -> None:
    """Structure from motion with GPS priors -> footprints.geojson and per-photo homographies."""
    run_one_stage(ctx, "georeference", images_dir, out, force)


@cli.command()
@images_argument
@out_option
@setting_option("--model", setting="detect.model")
@setting_option("--threshold", setting="detect.threshold")
@setting_option("--long-side", setting="detect.long_side")
@setting_option("--device", setting="detect.device", type=click.Choice(["auto", "cpu", "cuda"]))
@setting_option("--method", setting="detect.method", type=click.Choice(["cam", "segment"]))
@force_option
@click.pass_context
def detect(
    ctx: click.Context, images_dir: Path, out: Path, force: tuple[str, ...], **_: Any
) -> None:
    """Flood probability and CAM damage polygons per photo -> OUT/detections.json + masks/."""
    run_one_stage(ctx, "detect", images_dir, out, force)


@cli.command()
@images_argument
@out_option
@setting_option("--model", setting="detect.model")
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
@setting_option(
    "--format",
    "formats",
    setting="localize.formats",
    multiple=True,
    type=click.Choice(["gpkg", "gdb"]),
    help="GIS output besides GeoJSON: gpkg (always written) and gdb (Esri FileGDB,"
    " OUT/damagemap.gdb). Repeatable.",
    to_setting=lambda formats: sorted({"gpkg", *formats}),
)
@setting_option("--crs", setting="localize.crs", metavar="EPSG:XXXX")
@setting_option(
    "--basemap",
    setting="localize.basemap",
    type=click.Path(exists=True, path_type=Path),
    to_setting=lambda path: str(path.resolve()),
)
@force_option
@click.option(
    "--cluster",
    metavar="local[:N]",
    help="Run the detect parts and SfM tiles on a Dask LocalCluster of N worker processes"
    " (default N: one per core); same stage keys and files as one process (docs/cluster.md).",
)
@click.option(
    "--scheduler",
    metavar="tcp://HOST:8786",
    help="Run them on an existing Dask cluster; OUT and the photos must be on storage every"
    " worker sees at the same paths (docs/cluster.md).",
)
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
    force: tuple[str, ...],
    cluster: str | None,
    scheduler: str | None,
    **_: Any,
) -> None:
    """The whole pipeline: ingest -> detect + georeference -> localize -> GIS outputs, map.html
    and report.pdf."""
    from damagemap import pipeline

    if model and detections:
        raise click.UsageError("give --model or --detections, not both")
    if cluster and scheduler:
        raise click.UsageError("give --cluster or --scheduler, not both")
    settings = load_settings(ctx, **setting_flags(ctx))
    work = open_work(ctx, out, images_dir)
    inputs = pipeline.RunInputs(
        images_dir, detections, ladi_metadata, reference, boundary, frozenset(force)
    )
    if cluster or scheduler:
        from damagemap.cluster.run import connect, run_on_cluster

        client = ctx.with_resource(connect(cluster, scheduler, settings.cluster))
        results = run_on_cluster(work, client, inputs, settings)
    else:
        results = pipeline.run_all(work, inputs, settings)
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
    work = open_work(ctx, out, create=False)
    result = pipeline.stage_evaluate(work, settings, reference, boundary, force=True)
    pipeline.stage_report(work, settings, force=True)
    echo_summary("evaluate", result.summary)


@cli.command("config")
@click.option(
    "--section",
    type=click.Choice([f.name for f in dataclasses.fields(Settings)]),
    help="Print only this section.",
)
@click.pass_context
def config_command(ctx: click.Context, section: str | None) -> None:
    """Print the effective settings (defaults, then --config FILE, then --set) as TOML.

    The output is a valid --config file; settings without a value (TOML has no null) are
    listed as comments.
    """
    settings = load_settings(ctx)
    click.echo(settings_toml(settings, section), nl=False)


def settings_toml(settings: Settings, section: str | None = None) -> str:
    """``settings`` as TOML, one table per section, unset (None) values as comments."""

    import tomli_w

    chunks = []
    for f in dataclasses.fields(settings):
        if section is not None and f.name != section:
            continue
        values = dataclasses.asdict(getattr(settings, f.name))
        body = tomli_w.dumps({k: v for k, v in values.items() if v is not None})
        unset = "".join(f"# {k} = (unset)\n" for k, v in values.items() if v is None)
        chunks.append(f"[{f.name}]\n{body}{unset}")
    return "\n".join(chunks)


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


def _verbosity(ctx: click.Context, param: click.Parameter, value: bool) -> None:
    """-v/-q given after the command: the same as before it."""
    if not value or param.name is None:
        return
    obj = ctx.ensure_object(dict)
    obj[param.name] = True
    configure(verbose=bool(obj.get("verbose")), quiet=bool(obj.get("quiet")))


def _finish_commands(group: click.Group) -> None:
    """Every command: -v/-q accepted after it too, and examples at the end of its --help."""
    for name, command in group.commands.items():
        taken = {o for p in command.params for o in getattr(p, "opts", [])}
        for opts, dest, text in (
            (
                ["-v", "--verbose"],
                "verbose",
                "Log details (debug level); same as before the command.",
            ),
            (["-q", "--quiet"], "quiet", "Only warnings and errors; no progress bars."),
        ):
            if not taken & set(opts):
                command.params.append(
                    click.Option(
                        [*opts, dest],
                        is_flag=True,
                        expose_value=False,
                        is_eager=True,
                        callback=_verbosity,
                        show_default=False,
                        help=text,
                    )
                )
        if not command.epilog and name in COMMAND_EXAMPLES:
            command.epilog = "\b\nExamples:\n" + "\n".join(
                f"  {line}" for line in COMMAND_EXAMPLES[name]
            )


_finish_commands(cli)


def main() -> None:
    import signal

    # Past a file size limit (ulimit -f) a write fails with EFBIG, reported in one line,
    # instead of the process being killed by SIGXFSZ with half a file.
    if hasattr(signal, "SIGXFSZ"):
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    cli(prog_name="damagemap")


if __name__ == "__main__":
    main()
