"""SHA-256 of files and open streams: the one hashing helper of the package.

Stage keys identify models, detection files and references by :func:`file_digest`; ingest
fingerprints each photo with :func:`stream_digest` while it has the file open. Lowest layer:
imports nothing of damagemap but its errors.
"""

from __future__ import annotations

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
