"""SHA-256 of files and open streams: the one hashing helper of the package.

Stage keys identify models, detection files and references by :func:`file_digest` (datasets
with their sidecars, a DEM or a reference layer, by :func:`vector_digest`); ingest
fingerprints each photo with :func:`stream_digest` while it has the file open. Lowest layer:
imports nothing of damagemap but its errors.
"""

from __future__ import annotations

import glob
import hashlib
from pathlib import Path
from typing import BinaryIO

from damagemap.errors import InputError

#: Bytes read at a time (photos and models are hashed without loading them whole).
CHUNK_BYTES = 1 << 20


def stream_digest(fh: BinaryIO, chunk: int = CHUNK_BYTES) -> str:
    """SHA-256 (hex) of what is left to read in ``fh``; the caller rewinds it if needed."""
    h = hashlib.sha256()
    while block := fh.read(chunk):
        h.update(block)
    return h.hexdigest()


def file_digest(path: str | Path, chunk: int = CHUNK_BYTES) -> str:
    """SHA-256 of a file's bytes (identifies models and detection files in stage keys)."""
    if not Path(path).is_file():  # missing, a folder, or a FIFO (reading one blocks for ever)
        raise InputError(f"{path} is not a regular file")
    with open(path, "rb") as fh:
        return stream_digest(fh, chunk)


def vector_digest(path: Path) -> list[tuple[str, str]] | str:
    """Digest of a dataset: every file of a folder (a .gdb, a folder of shapefiles) or a file
    and its sidecars (``x.shp`` with ``x.prj``, ``x.dbf``; ``x.tif`` with ``x.tfw``,
    ``x.tif.aux.xml``); the path when absent. Names are matched literally (``flood[2016].shp``
    is no glob pattern), so an edit of any of these files changes the digest."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.rglob("*") if p.is_file())
    elif path.is_file():
        siblings = path.parent.glob(f"{glob.escape(path.stem)}.*")
        files = sorted({path, *(p for p in siblings if p.is_file())})
    else:
        return str(path)
    return [
        (p.relative_to(path if path.is_dir() else path.parent).as_posix(), file_digest(p))
        for p in files
    ]
