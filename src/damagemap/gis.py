"""GIS file I/O: multi-layer GeoPackage / FileGDB writing and reading any GDAL vector format.

Everything goes through ``pyogrio.raw`` (GDAL) with shapely geometries, without pandas.
Writes are atomic: all layers go into a temporary dataset beside the target, which then
replaces the target in one rename, so a killed process never leaves a half-written GPKG or
``.gdb`` folder behind.

A GeoPackage opens styled in QGIS: each layer's description goes into
``gpkg_contents.description`` and a QML + SLD style per layer into the ``layer_styles``
table (the QGIS convention, :mod:`damagemap.styles`); yes/no columns are real GPKG
booleans (OGR's boolean subtype). FileGDB has no boolean type: there they are 0/1 integers.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyogrio
import pyogrio.raw
import shapely
from pyproj import CRS
from shapely.geometry.base import BaseGeometry

from damagemap.errors import InputError

#: GDAL driver per output format name (``--format``).
DRIVERS = {"gpkg": "GPKG", "gdb": "OpenFileGDB"}


@dataclass
class Layer:
    """One vector layer to write: geometries (all of one type) and typed attribute columns.

    Column values may be str, int, float, bool or None; lists and dicts are stored as JSON
    text because neither GPKG nor FileGDB has list fields.
    """

    name: str
    geometry_type: str  # "Point", "MultiPolygon", ...
    geometries: list[BaseGeometry | None] = field(default_factory=list)
    columns: dict[str, list[Any]] = field(default_factory=dict)
    #: numpy dtype per column for an empty layer's schema (values decide otherwise).
    dtypes: dict[str, str] = field(default_factory=dict)
    #: One line for ``gpkg_contents.description`` and the layer's style.
    description: str = ""

    def __post_init__(self) -> None:
        for key, values in self.columns.items():
            if len(values) != len(self.geometries):
                raise ValueError(
                    f"layer {self.name}: column {key} has {len(values)} values for {len(self.geometries)} features"
                )


def _column_array(values: list[Any], fmt: str = "gpkg") -> tuple[np.ndarray, np.ndarray | None]:
    """A numpy column GDAL can write (int32 / float64 / bool / object strings) and its null mask.

    Booleans are GPKG booleans (numpy bool, null through the mask); FileGDB has no boolean
    type, so there they are 0/1 integers (null = NaN as float).
    """
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool | np.bool_) for v in present):
        if fmt != "gdb":
            mask = np.array([v is None for v in values], dtype=bool)
            arr = np.array([bool(v) if v is not None else False for v in values], dtype=bool)
            return arr, (mask if mask.any() else None)
        if len(present) == len(values):
            return np.array([int(v) for v in values], dtype=np.int32), None
        return np.array(
            [math.nan if v is None else float(v) for v in values], dtype=np.float64
        ), None
    return _plain_column(values), None


#: ``json.dumps(v, separators=(",", ":"))`` without building an encoder per value.
_JSON_ENCODE = json.JSONEncoder(separators=(",", ":")).encode


def _plain_column(values: list[Any]) -> np.ndarray:
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        if len(present) == len(values) and all(-(2**31) <= v < 2**31 for v in present):
            # int32: FileGDB writes int64 as float unless targeting ArcGIS Pro 3.2+.
            return np.array(values, dtype=np.int32)
        return np.array([math.nan if v is None else float(v) for v in values], dtype=np.float64)
    if present and all(isinstance(v, int | float) and not isinstance(v, bool) for v in present):
        return np.array([math.nan if v is None else float(v) for v in values], dtype=np.float64)
    out = np.empty(len(values), dtype=object)
    for i, v in enumerate(values):
        if v is None:
            out[i] = None
        elif isinstance(v, list | tuple | dict):
            out[i] = _JSON_ENCODE(v)
        else:
            out[i] = str(v)
    return out


def _layer_wkb(geometries: list[BaseGeometry | None], geometry_type: str) -> np.ndarray:
    """WKB of every geometry (None and empty: null), in vectorised calls (the same bytes as
    one ``to_wkb`` at a time); polygons become multipolygons in a MultiPolygon layer (one
    type per layer)."""
    wkb = np.full(len(geometries), None, dtype=object)
    present = [i for i, g in enumerate(geometries) if g is not None]
    if not present:
        return wkb
    arr = np.empty(len(present), dtype=object)
    arr[:] = [geometries[i] for i in present]
    live = ~shapely.is_empty(arr)
    idx, arr = np.asarray(present)[live], arr[live]
    if geometry_type == "MultiPolygon":
        single = np.flatnonzero(shapely.get_type_id(arr) == 3)
        if len(single):
            arr[single] = shapely.multipolygons(arr[single], indices=np.arange(len(single)))
    wkb[idx] = shapely.to_wkb(arr)
    return wkb


#: How a caller replaces a file atomically: a context manager yielding a temporary path
#: beside the target that replaces it on success (``WorkDir.atomic_path``).
AtomicPath = Callable[[Path], AbstractContextManager[Path]]


def write_layers(
    target: str | Path,
    layers: Sequence[Layer],
    crs: CRS | str,
    fmt: str = "gpkg",
    *,
    atomic_path: AtomicPath,
) -> Path:
    """Write ``layers`` into one dataset at ``target``, replaced through ``atomic_path``.

    Temporaries a killed earlier run left beside ``target`` are the run folder's to sweep
    (``WorkDir.remove_stale_temporaries``, before each stage).
    """
    driver = DRIVERS[fmt]
    crs_text = crs.to_wkt() if isinstance(crs, CRS) else CRS.from_user_input(crs).to_wkt()
    target = Path(target)
    # SQLite would fsync after every layer (about 0.1 s each): the dataset is a temporary
    # file renamed into place only when complete, so one fsync at the end is enough.
    previous = pyogrio.get_gdal_config_option("OGR_SQLITE_SYNCHRONOUS")
    pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": "OFF"})
    try:
        with atomic_path(target) as tmp:
            try:
                _write_all(tmp, layers, driver, crs_text)
            except (pyogrio.errors.DataSourceError, pyogrio.errors.DataLayerError):
                _raise_if_disk_full(target.parent)
                raise
            if fmt == "gpkg":
                from damagemap.styles import write_layer_styles

                write_layer_styles(tmp, layers)
            _fsync_tree(tmp)
    finally:
        pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": previous})
    return target


def _raise_if_disk_full(folder: Path) -> None:
    """GDAL reports a full disk (or the ``ulimit -f`` limit) as a failed SQL or feature write,
    not as an OSError: probe with 1 MiB while the failed temporary still holds its space, and
    raise the probe's OSError (ENOSPC, EFBIG, EDQUOT: one line in the CLI) if it fails too."""
    probe = folder / f".damagemap-disk-probe-{os.getpid()}"
    try:
        with open(probe, "wb") as fh:
            fh.write(bytes(1 << 20))
            fh.flush()
            os.fsync(fh.fileno())
    finally:
        probe.unlink(missing_ok=True)


def _fsync_tree(path: Path) -> None:
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
    for f in files:
        fd = os.open(f, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _write_all(tmp: Path, layers: Sequence[Layer], driver: str, crs_text: str) -> None:
    """Create the dataset with the first layer, then append the others."""
    fmt = "gdb" if driver == DRIVERS["gdb"] else "gpkg"
    for i, layer in enumerate(layers):
        wkb = _layer_wkb(layer.geometries, layer.geometry_type)
        names = list(layer.columns)
        data: list[np.ndarray] = []
        masks: list[np.ndarray | None] = []
        for n in names:
            if not layer.columns[n] and n in layer.dtypes:
                data.append(np.array([], dtype=layer.dtypes[n]))
                masks.append(None)
            else:
                arr, mask = _column_array(layer.columns[n], fmt)
                data.append(arr)
                masks.append(mask)
        options = {"DESCRIPTION": layer.description} if fmt == "gpkg" and layer.description else {}
        with warnings.catch_warnings():
            # GDAL warns about FileGDB field-width details that do not change the values.
            warnings.simplefilter("ignore", RuntimeWarning)
            pyogrio.raw.write(
                str(tmp),
                wkb,
                data,
                names,
                layer=layer.name,
                driver=driver,
                geometry_type=layer.geometry_type,
                crs=crs_text,
                append=i > 0,
                field_mask=masks if any(m is not None for m in masks) else None,
                layer_options=options or None,
            )


@dataclass
class VectorData:
    """Geometries (None for empty records) and attributes read from a GDAL vector source."""

    geometries: list[BaseGeometry | None]
    columns: dict[str, list[Any]]
    crs: CRS | None
    layer: str


def read_vector(
    path: str | Path, layer: str | None = None, what: str = "vector file"
) -> VectorData:
    """Read one layer of any GDAL vector source (file or folder) into shapely geometries.

    Without ``layer``, a single-layer source is read; a multi-layer source uses its first
    layer with polygon geometry (the usual case for a flood extent or boundary).
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{what} not found: {path}")
    if not path.is_file() and not path.is_dir():  # GDAL would block reading a FIFO for ever
        raise InputError(f"{what} {path} is not a regular file or folder")
    try:
        if layer is None:
            available = pyogrio.list_layers(str(path))
            if len(available) == 0:
                raise InputError(f"{what} {path} has no layers")
            polygonal = [str(n) for n, t in available if t and "Polygon" in str(t)]
            layer = polygonal[0] if polygonal else str(available[0][0])
        meta, _fids, wkb, fields = pyogrio.raw.read(str(path), layer=layer)
    except (pyogrio.errors.DataSourceError, pyogrio.errors.DataLayerError) as exc:
        raise InputError(f"cannot read {what} {path}: {str(exc).splitlines()[0]}") from None
    # A record GEOS cannot build (a ring of NaN coordinates never closes) reads as empty.
    geoms: list[BaseGeometry | None] = [
        None if b is None else shapely.from_wkb(b, on_invalid="ignore")
        for b in (wkb if wkb is not None else [])
    ]
    names = [str(n) for n in meta.get("fields", [])]
    columns = {n: list(col.tolist()) for n, col in zip(names, fields, strict=False)}
    crs_text = meta.get("crs")
    crs = CRS.from_user_input(crs_text) if crs_text else None
    return VectorData(geoms, columns, crs, layer)
