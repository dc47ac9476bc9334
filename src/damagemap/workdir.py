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
import errno
import fcntl
import hashlib
import json
import logging
import os
import re
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from damagemap.errors import ACTIONABLE_ERRNOS, InputError, OutputInUseError

log = logging.getLogger("damagemap")

#: The lock file a command holds (``fcntl.flock``, exclusive) for as long as it works on OUT.
LOCK_NAME = ".lock"
#: What makes a folder a damagemap run (accepted as OUT: the command resumes it).
RUN_MARKERS: tuple[str, ...] = (".stages", "run.json", LOCK_NAME)
#: What a folder may hold and still count as empty (desktop litter, a fresh disk's lost+found).
IGNORED_ENTRIES = frozenset({".DS_Store", "Thumbs.db", "desktop.ini", "lost+found"})

#: Files inside each SfM cache level (``sfm/features-KEY/``, ``matches-KEY/``, ``cache-KEY/``):
#: the COLMAP database, what the level was built from (its key's inputs), the matched pairs.
SFM_DATABASE = "database.db"
SFM_MANIFEST = "manifest.json"
SFM_PAIRS = "pairs.txt"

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


def _make_output_folder(root: Path) -> None:
    """Create OUT (and its parents); a folder that cannot be made is a user error in one line.

    Special file systems (``/proc``, ``/sys``, a dead automount) refuse ``mkdir`` with ENOENT,
    which no other writer meets: it is named here rather than in the general errno table.
    """
    try:
        root.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise InputError(f"cannot create the output folder {root}: a file is in the way") from None
    except OSError as exc:
        # The errno table's wording (e.g. "read-only file system: give an --out on a writable
        # disk") where it knows the error; the system's text otherwise (ENOENT under /proc).
        known = ACTIONABLE_ERRNOS.get(exc.errno) if exc.errno is not None else None
        reason = known or exc.strerror or type(exc).__name__
        raise InputError(f"cannot create the output folder {root}: {reason}") from None


class WorkDir:
    """A run's output folder ``OUT/``."""

    def __init__(self, root: str | Path, create: bool = True) -> None:
        self.root = Path(root)
        if create:
            _make_output_folder(self.root)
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
        """``masks/NAME.png`` of a photo (``image_name`` as in images.geojson); see mask_name."""
        return self.masks_dir / self.mask_name(image_name)

    @staticmethod
    def mask_name(image_name: str) -> str:
        """File name under ``masks/`` of a photo; distinct photos get distinct names.

        - The common case, a photo directly in the photo folder named ``STEM.jpg`` (any case
          of ``.jpg``) whose ``STEM`` is plain (see :func:`_plain_name`): ``STEM.png``.
        - Anything else (a sub-folder, another extension, a name that is not plain):
          ``READABLE~HASH.png``, where ``READABLE`` is the path with ``/`` and unsafe
          characters turned into ``_`` (at most 100 bytes) and ``HASH`` the first 12 hex
          digits of the SHA-256 of the whole relative path (UTF-8).

        Plain names never contain ``~``, so the two forms cannot meet. The only photos that
        share an output are ``a.jpg`` / ``a.JPG`` (and, on a case-insensitive disk, ``A.jpg``
        / ``a.jpg``): ingest gives the later one the status ``name_conflict``.
        """
        return f"{_output_base(image_name, keep_suffix=False)}.png"

    @property
    def cam_dir(self) -> Path:
        return self.root / "cam"

    def cam_overlay(self, image_name: str) -> Path:
        """``cam/NAME.jpg`` overlay of a photo; see cam_overlay_name."""
        return self.cam_dir / self.cam_overlay_name(image_name)

    @staticmethod
    def cam_overlay_name(image_name: str) -> str:
        """File name under ``cam/``: ``NAME.jpg`` (``NAME`` the photo's file name with its
        extension) for a plain name directly in the photo folder, else ``READABLE~HASH.jpg``
        as in :meth:`mask_name` (``READABLE`` keeping the extension)."""
        return f"{_output_base(image_name, keep_suffix=True)}.jpg"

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
    def report_pdf(self) -> Path:
        return self.root / "report.pdf"

    @property
    def figures_dir(self) -> Path:
        return self.root / "figures"

    @property
    def closeup_png(self) -> Path:
        """evaluate's close-up of true and false positives of (b) and (c), in ``figures/``."""
        return self.figures_dir / "closeup.png"

    @property
    def sfm_dir(self) -> Path:
        return self.root / "sfm"

    def sfm_cache_dir(self, key: str) -> Path:
        """Cached SfM (database + raw COLMAP models) for one hash of the SfM-relevant settings."""
        return self.sfm_dir / f"cache-{key}"

    def sfm_features_dir(self, key: str) -> Path:
        """Cached SIFT features (database + manifest) for one hash of photos + SIFT settings."""
        return self.sfm_dir / f"features-{key}"

    def sfm_matches_dir(self, key: str) -> Path:
        """Cached verified matches (database + pairs + manifest) for one hash of their inputs."""
        return self.sfm_dir / f"matches-{key}"

    def sfm_register_dir(self, key: str) -> Path:
        """One SfM unit's georegistration (``result.json`` + ``models/``) for one hash of its
        SfM, settings and DEM: what a cluster worker writes per tile, the stage merges."""
        return self.sfm_dir / f"register-{key}"

    @property
    def sfm_model_dir(self) -> Path:
        """The georegistered COLMAP models of the last georeference run (one folder per model)."""
        return self.sfm_dir / "georegistered"

    @property
    def sfm_frame_json(self) -> Path:
        """The local frame of the georegistered models (CRS, each model's origin)."""
        return self.sfm_model_dir / "frame.json"

    @property
    def cluster_json(self) -> Path:
        """Tasks of the last ``run --cluster/--scheduler``: what ran where, cost, peak memory."""
        return self.root / "cluster.json"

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

    @property
    def lock_file(self) -> Path:
        return self.root / LOCK_NAME

    # -- one command at a time -----------------------------------------------------------
    @classmethod
    @contextlib.contextmanager
    def open(
        cls, root: str | Path, images_dir: str | Path | None = None, create: bool = True
    ) -> Iterator[WorkDir]:
        """The run folder of one command, checked and locked for the whole command.

        Refuses (:class:`InputError`, nothing written) a folder :func:`check_output_folder`
        rejects; with ``create=False`` the folder must already exist. Then holds
        :meth:`locked` until the ``with`` block ends.
        """
        root = Path(root)
        if not create and not root.is_dir():
            raise InputError(f"output folder not found: {root}")
        check_output_folder(root, images_dir)
        if not create and not is_damagemap_run(root):
            # An empty folder: nothing to resume or evaluate, and no lock file left in it.
            raise InputError(
                f"{root} holds no finished run: run 'damagemap run IMAGES_DIR --out {root}' first"
            )
        with folder_lock(root, create=create):
            yield cls(root, create=False)

    @contextlib.contextmanager
    def locked(self) -> Iterator[WorkDir]:
        """Hold ``OUT/.lock`` (re-entrant within this process); see :func:`folder_lock`."""
        with folder_lock(self.root, create=True):
            yield self

    def is_locked_here(self) -> bool:
        """Whether this process holds the folder's lock."""
        return _lock_key(self.root) in _HELD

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
        """Parse a JSON file; a missing, non-UTF-8 or malformed file is an InputError naming it."""
        return read_json_file(target)

    def read_json_object(self, target: str | Path) -> dict[str, Any]:
        """:meth:`read_json` for files whose top level must be an object (run.json, ...)."""
        return read_json_object(target)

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
        except (OSError, ValueError):  # ValueError: bad JSON or bytes that are not UTF-8
            log.warning("%s is damaged: the stage counts as not done", path)
            return None  # A damaged marker means "not done".
        if not isinstance(value, dict):
            log.warning("%s is not a JSON object: the stage counts as not done", path)
            return None
        return value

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
        with self.locked():  # Never while another command writes: it would lose its files.
            return self._remove_stale_temporaries()

    def _remove_stale_temporaries(self) -> list[Path]:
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


#: Characters that never appear in an output name taken verbatim from a photo's name:
#: ``~`` marks the hashed form; the others are refused by Windows, SMB and FAT disks.
_UNSAFE_IN_OUTPUT_NAME = frozenset('<>:"/\\|?*~')
#: Longest photo-derived part (UTF-8 bytes) of an output name (NAME_MAX is 255, and the
#: atomic writes add a prefix and suffix around the name).
_MAX_PLAIN_BYTES = 200


def _plain_name(name: str) -> bool:
    """True when ``name`` can be an output file name as it is: printable (no control or
    format characters, valid UTF-8), none of ``<>:"/\\|?*~``, not hidden (leading ``.``),
    no trailing space or dot, at most 200 bytes of UTF-8."""
    return (
        bool(name)
        and not name.startswith(".")
        and not name.endswith((" ", "."))
        and all(c.isprintable() and c not in _UNSAFE_IN_OUTPUT_NAME for c in name)
        and len(name.encode("utf-8", "surrogateescape")) <= _MAX_PLAIN_BYTES
    )


def _output_base(image_name: str, keep_suffix: bool) -> str:
    """Output file name (without its own extension) of a photo; see WorkDir.mask_name."""
    name = image_name.rsplit("/", 1)[-1]
    stem, dot, suffix = name.rpartition(".")
    if "/" not in image_name:
        if keep_suffix and _plain_name(name):
            return name
        if not keep_suffix and dot and stem and suffix.lower() == "jpg" and _plain_name(stem):
            return stem
    digest = hashlib.sha256(image_name.encode("utf-8", "surrogateescape")).hexdigest()[:12]
    shown = image_name
    if not keep_suffix and dot and stem:
        shown = image_name[: len(image_name) - len(suffix) - 1]
    readable = "".join(
        c if c.isprintable() and c not in _UNSAFE_IN_OUTPUT_NAME else "_" for c in shown
    ).lstrip(". ")
    raw = readable.encode("utf-8", "surrogateescape")[:100]
    readable = raw.decode("utf-8", "ignore").rstrip(" .")
    return f"{readable}~{digest}"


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
    """Write ``data`` to a temporary beside ``target``, fsync it, rename it over ``target``.

    Any failure (disk full, file size limit, a failing fsync or rename) leaves ``target`` as it
    was and no temporary; the OSError then names ``target``, not the temporary.
    """
    target = Path(target)
    try:
        with atomic_path(target) as tmp, open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        if exc.errno is None:
            raise
        raise OSError(exc.errno, exc.strerror or os.strerror(exc.errno), str(target)) from exc
    return target


def write_text_atomic(target: str | Path, text: str) -> Path:
    return write_bytes_atomic(target, text.encode("utf-8"))


def write_json_atomic(target: str | Path, value: Any) -> Path:
    return write_text_atomic(target, json.dumps(value, indent=1, allow_nan=False) + "\n")


# -- reading JSON -------------------------------------------------------------------------------


def read_json_file(target: str | Path) -> Any:
    """Parse a JSON file; missing, unreadable, non-UTF-8 or malformed: InputError naming it."""
    path = Path(target)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise InputError(f"{path} not found: run the stage that writes it first") from None
    except IsADirectoryError:
        raise InputError(f"{path} is a folder, not a JSON file") from None
    except UnicodeDecodeError as exc:
        raise InputError(
            f"{path} is not UTF-8 text (byte {exc.start}): not a JSON file from damagemap"
        ) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path} is not valid JSON: {exc}") from None
    except RecursionError:
        raise InputError(f"{path} is not valid JSON: nested too deeply") from None


def read_json_object(target: str | Path) -> dict[str, Any]:
    """:func:`read_json_file` for a file whose top level must be a JSON object."""
    value = read_json_file(target)
    if not isinstance(value, dict):
        raise InputError(
            f"{target} must hold a JSON object, not {type(value).__name__} "
            "(damaged? delete it or rerun with a new --out)"
        )
    return value


# -- which folders may be a run's OUT -------------------------------------------------------


def is_damagemap_run(folder: Path) -> bool:
    """Whether ``folder`` holds a run damagemap wrote (stage markers, run.json or its lock)."""
    return any((folder / name).exists() for name in RUN_MARKERS)


def check_output_folder(
    root: str | Path,
    images_dir: str | Path | None = None,
    markers: tuple[str, ...] = RUN_MARKERS,
    what: str = "a damagemap run",
) -> None:
    """Refuse an OUT where a run must not write; reads only, writes nothing.

    Refused: OUT that is the photo folder, lies inside it or contains it (outputs among the
    photos, or photos among the outputs); a path through a file; a non-empty folder that is
    not ``what`` (none of ``markers`` in it), e.g. a data set's own ``masks/`` folder. Accepted:
    a folder that does not exist yet, an empty one, and an existing run (which resumes).
    """
    root = Path(root)
    # The first part of the path that exists must be a folder (``--out notes.txt/run``).
    probe = root
    while not probe.exists() and not probe.is_symlink() and probe != probe.parent:
        probe = probe.parent
    if probe.is_symlink() and not probe.exists():
        raise InputError(f"--out {root}: {probe} is a broken symbolic link")
    if not probe.is_dir():
        what_is = "is a file" if probe == root else f"lies below the file {probe}"
        raise InputError(f"--out {root} {what_is}, not a folder")
    if images_dir is not None:
        out_real = Path(os.path.realpath(root))
        photos_real = Path(os.path.realpath(images_dir))
        if out_real == photos_real:
            raise InputError(
                f"--out {root} is the photo folder: outputs would land among the photos; "
                "give another folder"
            )
        if out_real.is_relative_to(photos_real):
            if root.is_dir() and is_damagemap_run(root):
                # A run an older damagemap made there: ingest still leaves it out of its scan,
                # so it resumes; new runs may not start there.
                log.warning(
                    "%s is inside the photo folder %s; this run resumes, but move it out "
                    "(new runs are refused there)",
                    root,
                    images_dir,
                )
            else:
                raise InputError(
                    f"--out {root} is inside the photo folder {images_dir}: its outputs would "
                    "be read as photos; give a folder outside it"
                )
        if photos_real.is_relative_to(out_real):
            raise InputError(
                f"--out {root} contains the photo folder {images_dir}: a run would write among "
                "the photos; give a folder that does not hold them"
            )
    if root.is_dir():
        try:
            entries = [p.name for p in root.iterdir() if p.name not in IGNORED_ENTRIES]
        except PermissionError:
            raise InputError(f"--out {root}: permission denied (cannot list the folder)") from None
        if entries and not any(name in entries for name in markers):
            shown = ", ".join(sorted(entries)[:3]) + (", ..." if len(entries) > 3 else "")
            raise InputError(
                f"--out {root} is not empty and not {what} (it holds {shown}): "
                "give an empty or new folder"
            )


# -- the lock ---------------------------------------------------------------------------------

#: Locks this process holds: resolved folder -> [file descriptor, depth].
_HELD: dict[str, list[int]] = {}
_HELD_GUARD = threading.Lock()


def _lock_key(root: Path) -> str:
    return os.path.realpath(root)


def _lock_holder(fd: int) -> str:
    with contextlib.suppress(OSError, ValueError):
        text = os.pread(fd, 32, 0).decode("ascii").strip()
        if text.isdigit():
            return f"pid {text}"
    return "pid unknown"


@contextlib.contextmanager
def folder_lock(root: str | Path, create: bool = True) -> Iterator[None]:
    """Hold ``root/.lock`` exclusively (``fcntl.flock``, non-blocking) inside the block.

    Another process holding it is an :class:`OutputInUseError` naming its pid, raised before
    anything is written. Re-entrant within one process (the CLI holds it for the whole command
    and each stage takes it again). ``create`` makes the folder (and the lock file) first.
    The lock file stays (deleting it would let two processes lock two different files).
    """
    root = Path(root)
    key = _lock_key(root)
    with _HELD_GUARD:
        held = _HELD.get(key)
        if held is not None:
            held[1] += 1
    if held is not None:
        try:
            yield
        finally:
            with _HELD_GUARD:
                held[1] -= 1
        return
    if create:
        _make_output_folder(root)
    path = root / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        holder = _lock_holder(fd)
        os.close(fd)
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise OutputInUseError(
                f"{root} is in use by another damagemap command ({holder}); "
                "wait for it to finish or use another --out"
            ) from None
        raise
    with contextlib.suppress(OSError):  # The pid is informative only (a full disk may refuse it).
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    with _HELD_GUARD:
        _HELD[key] = [fd, 1]
    try:
        yield
    finally:
        with _HELD_GUARD:
            entry = _HELD[key]
            entry[1] -= 1
            if entry[1] == 0:
                del _HELD[key]
                os.close(fd)
