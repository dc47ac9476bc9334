"""The one module that knows the layout of a run's output folder (like OpenSfM's ``DataSet``).

Every file a stage writes goes through :class:`WorkDir`: paths are properties here and
nowhere else, writes are atomic (temporary file in the same folder, then ``os.replace``), and
each finished stage leaves a completion marker ``OUT/.stages/STAGE.json`` with the key it ran
with. A stage's key hashes its settings section and the keys of the stages it depends on, so
a changed setting redoes that stage and everything after it, and a rerun after a crash skips
what finished.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from damagemap.errors import InputError

#: Stage names, in pipeline order, with the stages each depends on.
STAGE_DEPENDENCIES: dict[str, tuple[str, ...]] = {
    "ingest": (),
    "detect": ("ingest",),
    "georeference": ("ingest",),
    "localize": ("detect", "georeference"),
    "evaluate": ("localize",),
    "report": ("localize",),
}
STAGES: tuple[str, ...] = tuple(STAGE_DEPENDENCIES)


def downstream_of(stage: str) -> list[str]:
    """``stage`` and every stage that (transitively) depends on it, in pipeline order."""
    out = {stage}
    for name in STAGES:
        if any(dep in out for dep in STAGE_DEPENDENCIES[name]):
            out.add(name)
    return [s for s in STAGES if s in out]


class WorkDir:
    """A run's output folder ``OUT/``."""

    def __init__(self, root: str | Path, create: bool = True) -> None:
        self.root = Path(root)
        if create:
            self.root.mkdir(parents=True, exist_ok=True)
        elif not self.root.is_dir():
            raise InputError(f"output folder not found: {self.root}")

    # -- public file contracts -----------------------------------------------------------
    @property
    def images_geojson(self) -> Path:
        return self.root / "images.geojson"

    @property
    def footprints_geojson(self) -> Path:
        return self.root / "footprints.geojson"

    @property
    def georeference_json(self) -> Path:
        return self.root / "georeference.json"

    @property
    def detections_json(self) -> Path:
        return self.root / "detections.json"

    @property
    def masks_dir(self) -> Path:
        return self.root / "masks"

    def mask_png(self, image_name: str) -> Path:
        return self.masks_dir / f"{Path(image_name).stem}.png"

    @property
    def cam_dir(self) -> Path:
        return self.root / "cam"

    def cam_overlay(self, image_name: str) -> Path:
        return self.cam_dir / f"{Path(image_name).name}.jpg"

    @property
    def damage_geojson(self) -> Path:
        return self.root / "damage.geojson"

    @property
    def damage_footprints_geojson(self) -> Path:
        return self.root / "damage_footprints.geojson"

    @property
    def damage_points_geojson(self) -> Path:
        return self.root / "damage_points.geojson"

    @property
    def gpkg(self) -> Path:
        return self.root / "damagemap.gpkg"

    @property
    def gdb(self) -> Path:
        return self.root / "damagemap.gdb"

    @property
    def report_json(self) -> Path:
        return self.root / "report.json"

    @property
    def evaluation_json(self) -> Path:
        return self.root / "evaluation.json"

    @property
    def evaluation_md(self) -> Path:
        return self.root / "evaluation.md"

    @property
    def map_html(self) -> Path:
        return self.root / "map.html"

    @property
    def figures_dir(self) -> Path:
        return self.root / "figures"

    @property
    def sfm_dir(self) -> Path:
        return self.root / "sfm"

    def sfm_cache_dir(self, key: str) -> Path:
        """Cached SfM (database + raw COLMAP models) for one hash of the SfM-relevant settings."""
        return self.sfm_dir / f"cache-{key}"

    @property
    def sfm_model_dir(self) -> Path:
        """The georegistered COLMAP models of the last georeference run (one folder per model)."""
        return self.sfm_dir / "georegistered"

    @property
    def config_toml(self) -> Path:
        return self.root / "config.toml"

    @property
    def run_json(self) -> Path:
        """Where the run's inputs (photo folder, model, detections file) are recorded."""
        return self.root / "run.json"

    @property
    def stages_dir(self) -> Path:
        return self.root / ".stages"

    def stage_marker(self, stage: str) -> Path:
        return self.stages_dir / f"{stage}.json"

    # -- atomic writes -------------------------------------------------------------------
    @contextlib.contextmanager
    def atomic_path(self, target: str | Path) -> Iterator[Path]:
        """Yield a temporary path beside ``target``; it replaces ``target`` only on success.

        For libraries that write files themselves (GDAL, OpenCV, matplotlib). The temporary
        name keeps the extension so drivers picked by suffix still work.
        """
        with atomic_path(target) as tmp:
            yield tmp

    def write_text(self, target: str | Path, text: str) -> Path:
        return write_text_atomic(target, text)

    def write_bytes(self, target: str | Path, data: bytes) -> Path:
        return write_bytes_atomic(target, data)

    def write_json(self, target: str | Path, value: Any) -> Path:
        return write_json_atomic(target, value)

    def read_json(self, target: str | Path) -> Any:
        path = Path(target)
        try:
            return json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(f"{path} not found: run the stage that writes it first") from None
        except json.JSONDecodeError as exc:
            raise InputError(f"{path} is not valid JSON: {exc}") from None

    # -- stage markers -------------------------------------------------------------------
    def stage_key(self, stage: str, own_key: str) -> str:
        """Key of ``stage``: its own settings/inputs key plus the keys of its dependencies."""
        from damagemap.config import hash_jsonable

        deps = {d: (self.marker(d) or {}).get("key") for d in STAGE_DEPENDENCIES[stage]}
        return hash_jsonable({"own": own_key, "deps": deps})

    def marker(self, stage: str) -> dict[str, Any] | None:
        path = self.stage_marker(stage)
        if not path.exists():
            return None
        try:
            value = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            return None  # A damaged marker means "not done".
        return value if isinstance(value, dict) else None

    def is_done(self, stage: str, key: str) -> bool:
        marker = self.marker(stage)
        return marker is not None and marker.get("key") == key

    def mark_done(self, stage: str, key: str, summary: dict[str, Any] | None = None) -> None:
        self.write_json(
            self.stage_marker(stage),
            {"stage": stage, "key": key, "finished": time.time(), "summary": summary or {}},
        )

    def invalidate(self, stage: str) -> None:
        """Forget ``stage`` and everything downstream of it (used by ``--force STAGE``)."""
        for name in downstream_of(stage):
            with contextlib.suppress(FileNotFoundError):
                self.stage_marker(name).unlink()

    def remove_stale_temporaries(self) -> list[Path]:
        """Delete the temporaries a killed earlier process left (``.NAME.XXXXXXXX.tmp.EXT``).

        Looks in OUT and its direct sub-folders (where every output lives, the SfM cache
        folders included). A run folder has one writer at a time, so any such file is an
        orphan; call this only before a stage runs, never while one writes.
        """
        if not self.root.is_dir():
            return []
        removed = []
        for pattern in ("*", "*/*"):
            for stale in self.root.glob(pattern):
                if not _TEMPORARY.match(stale.name):
                    continue
                if stale.is_dir() and not stale.is_symlink():
                    import shutil

                    shutil.rmtree(stale, ignore_errors=True)
                else:
                    stale.unlink(missing_ok=True)
                removed.append(stale)
        return removed


#: Names made by :func:`_tmp_beside` (``tempfile.mkstemp`` uses 8 of ``[a-z0-9_]``), with the
#: sidecars GDAL adds (``-journal``, ``-wal``).
_TEMPORARY = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp(\.[^.]+)?(-[a-z]+)?$")


def _tmp_beside(target: Path) -> Path:
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(
        prefix=f".{target.stem}.", suffix=f".tmp{target.suffix}", dir=target.parent
    )
    os.close(fd)
    return Path(name)


@contextlib.contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """Temporary path beside ``target`` that replaces it on success (see WorkDir.atomic_path)."""
    target = Path(target)
    tmp = _tmp_beside(target)
    tmp.unlink()  # Some writers (GDAL) refuse to overwrite an existing file.
    try:
        yield tmp
        if tmp.is_dir():
            import shutil

            if target.exists():
                shutil.rmtree(target) if target.is_dir() else target.unlink()
            tmp.rename(target)
        else:
            os.replace(tmp, target)
    except BaseException:
        if tmp.is_dir():
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        raise


def write_bytes_atomic(target: str | Path, data: bytes) -> Path:
    target = Path(target)
    with atomic_path(target) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    return target


def write_text_atomic(target: str | Path, text: str) -> Path:
    return write_bytes_atomic(target, text.encode("utf-8"))


def write_json_atomic(target: str | Path, value: Any) -> Path:
    return write_text_atomic(target, json.dumps(value, indent=1, allow_nan=False) + "\n")
