"""``damagemap train`` and ``damagemap evaluate-classifier`` (registered in cli.py).

torch is imported inside the command functions so ``damagemap --help`` stays fast.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from damagemap.config import TRAIN_OBLIQUE_VIEWS, TrainSettings
from damagemap.errors import InputError
from damagemap.options import command_settings, setting_option

_existing_dir = click.Path(exists=True, file_okay=False, path_type=Path)
_existing_file = click.Path(exists=True, dir_okay=False, path_type=Path)


def data_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """Options that pick one labelled photo source (LADI, class folders, FloodNet, simulated)."""
    options: list[Callable[[Callable[..., Any]], Callable[..., Any]]] = [
        click.option(
            "--ladi-responses",
            type=_existing_file,
            help="LADI ladi_aggregated_responses.tsv (img_url, WorkerId, Answer).",
        ),
        click.option(
            "--ladi-metadata",
            type=_existing_file,
            help="LADI ladi_images_metadata.csv (joins url to s3_path).",
        ),
        click.option(
            "--images",
            "images_root",
            type=_existing_dir,
            help="Local copy of the LADI photos (matched by S3 key or file name).",
        ),
        setting_option("--label", setting="data.ladi_label"),
        setting_option("--scheme", setting="data.ladi_scheme"),
        click.option(
            "--folders",
            type=_existing_dir,
            help="Folder with flooded/ and not_flooded/ sub-folders.",
        ),
        click.option(
            "--floodnet", type=_existing_dir, help="FloodNet folder (images/, labels.csv, masks/)."
        ),
        click.option(
            "--simulated", type=_existing_dir, help="Simulated flight (images/ + truth/masks/)."
        ),
        setting_option("--min-flood-fraction", setting="data.min_flood_fraction"),
    ]
    for option in reversed(options):
        func = option(func)
    return func


def load_dataset(
    ctx: click.Context,
    ladi_responses: Path | None,
    ladi_metadata: Path | None,
    images_root: Path | None,
    folders: Path | None,
    floodnet: Path | None,
    simulated: Path | None,
    **_: Any,
) -> Any:
    """The one data source the options name (a :class:`PhotoDataset`), labelled by the
    ``data`` settings (:class:`damagemap.config.LabelledDataSettings`) the options give."""
    from damagemap.classify import datasets

    data = command_settings(ctx, "data")

    given = [
        n
        for n, v in (
            ("--ladi-responses", ladi_responses),
            ("--folders", folders),
            ("--floodnet", floodnet),
            ("--simulated", simulated),
        )
        if v
    ]
    if len(given) != 1:
        raise click.UsageError(
            "give exactly one of --ladi-responses, --folders, --floodnet, --simulated"
            + (f" (got {', '.join(given)})" if given else "")
        )
    if ladi_responses:
        if images_root is None:
            raise click.UsageError("--ladi-responses needs --images ROOT (the local LADI photos)")
        return datasets.load_ladi(
            ladi_responses, images_root, ladi_metadata, data.ladi_label, data.ladi_scheme
        )
    if folders:
        return datasets.load_folders(folders)
    if floodnet:
        return datasets.load_floodnet(floodnet)
    assert simulated is not None
    return datasets.load_simulated(simulated, data.min_flood_fraction)


def _fmt(v: Any) -> str:
    return "-" if v is None else f"{100 * v:.0f}"


@click.command("train")
@data_options
@click.option(
    "--out",
    "out_model",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="Model file to write (NAME.safetensors; NAME.json beside it).",
)
@setting_option("--backbone", setting="train.backbone")
@setting_option("--pretrained", setting="train.pretrained")
@setting_option("--input-size", setting="train.input_size")
@setting_option("--epochs", setting="train.epochs")
@setting_option("--batch-size", setting="train.batch_size")
@setting_option("--lr", setting="train.lr")
@setting_option("--warmup-epochs", setting="train.warmup_epochs")
@setting_option("--frozen-blocks", setting="train.frozen_blocks")
@setting_option("--patience", setting="train.patience")
@setting_option("--threshold", setting="train.threshold")
@setting_option("--seed", setting="train.seed")
@setting_option("--method", setting="train.method")
@click.option(
    "--oblique",
    is_flag=True,
    help="With --method segment: also train on oblique views rendered from every training "
    "photo and its mask (camera tilt 30-75 deg, horizon, haze; split by source photo). "
    "With cam: the photos are oblique (no vertical flips or 90-degree turns).",
)
@click.option(
    "--oblique-views",
    type=int,
    default=TRAIN_OBLIQUE_VIEWS,
    show_default=True,
    help="Oblique renders per photo (--oblique --method segment; setting train.oblique_views).",
)
@setting_option("--oblique-views-per-epoch", setting="train.oblique_views_per_epoch")
@click.option(
    "--render-cache",
    type=click.Path(file_okay=False, path_type=Path),
    help="Folder for the cached oblique renders (default: oblique-renders/ beside --out).",
)
@setting_option("--photo-rule", setting="train.photo_rule")
@setting_option("--lr-schedule", setting="train.lr_schedule")
@setting_option("--half", setting="train.half", is_flag=True)
@setting_option("--resume", setting="train.resume", is_flag=True)
@setting_option("--time-budget", setting="train.time_budget_s")
@setting_option("--device", setting="train.device")
@setting_option("--threads", setting="train.num_threads")
@setting_option(
    "--no-cache",
    setting="train.cache_images",
    is_flag=True,
    help="Decode photos every epoch instead of keeping them in memory.",
    to_setting=lambda no_cache: not no_cache,
)
@click.pass_context
def train_command(
    ctx: click.Context,
    out_model: Path,
    oblique: bool,
    oblique_views: int,
    render_cache: Path | None,
    **values: Any,
) -> None:
    """Fine-tune a flood classifier or segmenter (seeded 80/10/10 split; metrics written with
    the model).

    \b
    Examples:
      damagemap train --floodnet data/floodnet --out flood.safetensors
      damagemap train --floodnet data/floodnet --method segment --oblique --input-size 320 \\
          --frozen-blocks 6 --out flood_segment.safetensors
    """
    from damagemap.classify.train import train_classifier

    dataset = load_dataset(ctx, **values)
    method = values["method"] or TrainSettings.method
    segment_oblique = method == "segment" and oblique
    # Oblique cam photos have a horizon: no vertical flips or 90-degree turns.
    nadir_augmentation = not oblique or method == "segment"
    settings = command_settings(
        ctx,
        "train",
        vflip=nadir_augmentation,
        rotate90=nadir_augmentation,
        oblique_views=oblique_views if segment_oblique else 0,
    )
    click.echo(f"training on {dataset.counts()} ({dataset.source['kind']})", err=True)
    if method == "segment":
        from damagemap.classify.segment import train_segmenter

        if oblique_views < 1:
            raise click.UsageError("--oblique-views must be >= 1")
        cache = render_cache or Path(out_model).parent / "oblique-renders"
        result = train_segmenter(
            dataset,
            settings,
            out_model,
            cache if segment_oblique else None,
        )
        _echo_segment(result)
        return
    result = train_classifier(dataset, settings, out_model)
    click.echo(f"model: {result.model_path}")
    click.echo(
        f"  split: {result.split_counts}; epochs run {result.epochs_run} (best {result.best_epoch}, stopped by {result.stopped_by}); {result.seconds:.0f} s"
    )
    for name in ("val", "test"):
        m = result.metrics.get(name)
        if m:
            click.echo(
                f"  {name}: accuracy {_fmt(m['accuracy'])}%  precision {_fmt(m['precision'])}%  recall {_fmt(m['recall'])}%  "
                f"F1 {_fmt(m['f1'])}%  ROC AUC {m['roc_auc'] if m['roc_auc'] is None else round(m['roc_auc'], 3)}  (n={m['n']}, positives={m['positives']})"
            )


def _echo_segment(result: Any) -> None:
    click.echo(f"model: {result.model_path}")
    click.echo(
        f"  split: {result.split_counts}; epochs run {result.epochs_run} (best {result.best_epoch}, stopped by {result.stopped_by}); {result.seconds:.0f} s"
    )
    for name, m in result.metrics.items():
        if not isinstance(m, dict) or "photo" not in m:
            continue
        p = m["photo"]
        click.echo(
            f"  {name}: photos accuracy {_fmt(p['accuracy'])}% precision {_fmt(p['precision'])}% "
            f"recall {_fmt(p['recall'])}%; pixels precision {_fmt(m['pixel_precision'])}% "
            f"recall {_fmt(m['pixel_recall'])}% IoU {_fmt(m['pixel_iou'])}% "
            f"(whole photo {_fmt(m['whole_photo_precision'])}%)  (n={p['n']}, flooded={p['positives']})"
        )


@click.command("evaluate-classifier")
@click.argument("models", nargs=-1, required=True, type=_existing_file)
@data_options
@click.option(
    "--split",
    "split_name",
    type=click.Choice(["test", "val", "all"]),
    default="test",
    show_default=True,
    help="Photos to score (from each model's saved split).",
)
@click.option(
    "--json",
    "json_out",
    type=click.Path(dir_okay=False, path_type=Path),
    help="Also write the table as JSON.",
)
@setting_option("--device", setting="train.device")
@click.pass_context
def evaluate_classifier_command(
    ctx: click.Context,
    models: tuple[Path, ...],
    split_name: str,
    json_out: Path | None,
    **data: Any,
) -> None:
    """Score models on their test split: rows = train scheme, columns = test scheme (paper's Table 3)."""
    from damagemap.classify.evaluation import evaluate_models, format_table

    dataset = load_dataset(ctx, **data)
    device = command_settings(ctx, "train").device
    table = evaluate_models(list(models), dataset, split_name, device)
    click.echo(format_table(table))
    if json_out is not None:
        from damagemap.workdir import write_json_atomic

        write_json_atomic(json_out, table)
        click.echo(f"written: {json_out}")
    if not table["rows"]:
        raise InputError("no model could be evaluated")
