"""``damagemap train`` and ``damagemap evaluate-classifier`` (registered in cli.py).

torch is imported inside the command functions so ``damagemap --help`` stays fast.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from damagemap.errors import InputError

_existing_dir = click.Path(exists=True, file_okay=False, path_type=Path)
_existing_file = click.Path(exists=True, dir_okay=False, path_type=Path)


def data_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """Options that pick one labelled photo source (LADI, class folders, FloodNet, simulated)."""
    options = [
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
        click.option(
            "--label",
            default="damage:flood/water",
            show_default=True,
            help="LADI label used as the positive class.",
        ),
        click.option(
            "--scheme",
            type=click.Choice(["A", "B", "C"]),
            default="A",
            show_default=True,
            help="LADI label scheme (paper appendix): A B>1, B B>2, C B>1 and B/w above the median.",
        ),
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
        click.option(
            "--min-flood-fraction",
            type=float,
            default=0.05,
            show_default=True,
            help="Simulated: positive when this share of the truth mask is flood.",
        ),
    ]
    for option in reversed(options):
        func = option(func)
    return func


def load_dataset(
    ladi_responses: Path | None,
    ladi_metadata: Path | None,
    images_root: Path | None,
    label: str,
    scheme: str,
    folders: Path | None,
    floodnet: Path | None,
    simulated: Path | None,
    min_flood_fraction: float,
) -> Any:
    """The one data source the options name (a :class:`PhotoDataset`)."""
    from damagemap.classify import datasets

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
        return datasets.load_ladi(ladi_responses, images_root, ladi_metadata, label, scheme)
    if folders:
        return datasets.load_folders(folders)
    if floodnet:
        return datasets.load_floodnet(floodnet)
    assert simulated is not None
    return datasets.load_simulated(simulated, min_flood_fraction)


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
@click.option(
    "--backbone",
    type=click.Choice(["efficientnet_lite0", "resnet50"]),
    default="efficientnet_lite0",
    show_default=True,
)
@click.option(
    "--pretrained",
    default="imagenet",
    show_default=True,
    help="imagenet, none, or a weights file / damagemap model to start from.",
)
@click.option(
    "--input-size", type=int, default=320, show_default=True, help="Training crop size (pixels)."
)
@click.option("--epochs", type=int, default=12, show_default=True)
@click.option("--batch-size", type=int, default=16, show_default=True)
@click.option(
    "--lr", type=float, default=2e-3, show_default=True, help="Head learning rate (backbone: x0.1)."
)
@click.option(
    "--warmup-epochs", type=int, default=1, show_default=True, help="Epochs training only the head."
)
@click.option(
    "--frozen-blocks",
    type=int,
    default=0,
    show_default=True,
    help="Early backbone stages kept frozen.",
)
@click.option(
    "--patience", type=int, default=4, show_default=True, help="Early stopping patience (epochs)."
)
@click.option(
    "--threshold",
    type=float,
    default=0.5,
    show_default=True,
    help="Decision threshold stored in the model.",
)
@click.option(
    "--seed", type=int, default=0, show_default=True, help="Seed of the split and the training."
)
@click.option(
    "--method",
    type=click.Choice(["cam", "segment"]),
    default="cam",
    show_default=True,
    help="cam: classifier + class activation map (image labels); segment: pixel head (needs masks).",
)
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
    default=6,
    show_default=True,
    help="Oblique renders per photo (--oblique --method segment).",
)
@click.option(
    "--oblique-views-per-epoch",
    type=int,
    default=2,
    show_default=True,
    help="Renders of each training photo shown per epoch (3x for flooded photos).",
)
@click.option(
    "--render-cache",
    type=click.Path(file_okay=False, path_type=Path),
    help="Folder for the cached oblique renders (default: oblique-renders/ beside --out).",
)
@click.option(
    "--photo-rule",
    type=click.Choice(["f1", "recall", "area", "fixed", "floor"]),
    default="f1",
    show_default=True,
    help="segment: how validation chooses the photo decision: best photo F1; recall = the most "
    "precise rule (head, pixel quantile, or head OR enough flood pixels) at photo recall >= 90 %; "
    "area = the same over head AND enough water pixels; fixed = head >= 0.5; floor = head >= 0.5 "
    "AND >= 5 % of pixels >= 0.5 (fixed and floor tune nothing).",
)
@click.option(
    "--lr-schedule",
    type=click.Choice(["epochs", "time"]),
    default="epochs",
    show_default=True,
    help="segment: cosine decay over the epochs, or over whichever of the epochs and "
    "--time-budget ends first.",
)
@click.option("--half", is_flag=True, help="Store weights as float16.")
@click.option("--resume", is_flag=True, help="Continue from NAME.ckpt.pt when the settings match.")
@click.option("--time-budget", type=float, help="Stop training after this many seconds.")
@click.option(
    "--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True
)
@click.option(
    "--threads",
    type=int,
    default=0,
    show_default=True,
    help="CPU threads for torch (0 = the idle cores, 1 on a busy machine).",
)
@click.option(
    "--no-cache", is_flag=True, help="Decode photos every epoch instead of keeping them in memory."
)
def train_command(
    out_model: Path,
    backbone: str,
    pretrained: str,
    input_size: int,
    epochs: int,
    batch_size: int,
    lr: float,
    warmup_epochs: int,
    frozen_blocks: int,
    patience: int,
    threshold: float,
    seed: int,
    method: str,
    oblique: bool,
    oblique_views: int,
    oblique_views_per_epoch: int,
    render_cache: Path | None,
    photo_rule: str,
    lr_schedule: str,
    half: bool,
    resume: bool,
    time_budget: float | None,
    device: str,
    threads: int,
    no_cache: bool,
    **data: Any,
) -> None:
    """Fine-tune a flood classifier or segmenter (seeded 80/10/10 split; metrics written with
    the model).

    \b
    Examples:
      damagemap train --floodnet data/floodnet --out flood.safetensors
      damagemap train --floodnet data/floodnet --method segment --oblique --input-size 320 \\
          --frozen-blocks 6 --out flood_segment.safetensors
    """
    from damagemap.classify.train import TrainSettings, train_classifier

    dataset = load_dataset(**data)
    segment_oblique = method == "segment" and oblique
    settings = TrainSettings(
        backbone=backbone,
        pretrained=pretrained,
        input_size=input_size,
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        warmup_epochs=warmup_epochs,
        frozen_blocks=frozen_blocks,
        patience=patience,
        threshold=threshold,
        seed=seed,
        vflip=not oblique or method == "segment",
        rotate90=not oblique or method == "segment",
        method=method,
        oblique_views=oblique_views if segment_oblique else 0,
        oblique_views_per_epoch=oblique_views_per_epoch,
        half=half,
        resume=resume,
        time_budget_s=time_budget,
        device=device,
        num_threads=threads,
        cache_images=not no_cache,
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
            photo_rule=photo_rule,
            lr_schedule=lr_schedule,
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
@click.option(
    "--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True
)
def evaluate_classifier_command(
    models: tuple[Path, ...], split_name: str, json_out: Path | None, device: str, **data: Any
) -> None:
    """Score models on their test split: rows = train scheme, columns = test scheme (paper's Table 3)."""
    from damagemap.classify.evaluation import evaluate_models, format_table

    dataset = load_dataset(**data)
    table = evaluate_models(list(models), dataset, split_name, device)
    click.echo(format_table(table))
    if json_out is not None:
        from damagemap.workdir import write_json_atomic

        write_json_atomic(json_out, table)
        click.echo(f"written: {json_out}")
    if not table["rows"]:
        raise InputError("no model could be evaluated")
