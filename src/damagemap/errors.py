"""Errors a user can act on. The CLI prints them as one line and exits non-zero."""

from __future__ import annotations

import errno
import os


class DamagemapError(Exception):
    """A problem with the user's input or settings (never a bug): shown without a traceback."""


class InputError(DamagemapError):
    """Bad or missing input data (folder, photo, reference file)."""


class ConfigError(DamagemapError):
    """An invalid setting, TOML file or CLI override."""


class OutputInUseError(InputError):
    """Another damagemap command holds the output folder's lock."""


#: OSError numbers a user can act on (free space, fix permissions, pick another folder), with
#: what to tell them. Anything else is a bug and keeps its traceback.
ACTIONABLE_ERRNOS: dict[int, str] = {
    errno.ENOSPC: "no space left on the device: free some space, then rerun the same command "
    "to resume",
    errno.EDQUOT: "disk quota exceeded: free some space, then rerun the same command to resume",
    errno.EFBIG: "file too large for this file system or the file size limit (ulimit -f)",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.EROFS: "read-only file system: give an --out on a writable disk",
    errno.ENOTDIR: "not a folder (a file stands where a folder is needed)",
    errno.EISDIR: "is a folder (a file was expected)",
    errno.ENAMETOOLONG: "file name too long: use a shorter --out path or file names",
    errno.ELOOP: "too many levels of symbolic links",
    errno.EMFILE: "too many open files (raise ulimit -n)",
    errno.EIO: "input/output error: the disk or network share failed",
    errno.EXDEV: "cannot rename across file systems",
    errno.ENOLCK: "no locks available (a network file system without locking?): "
    "give an --out on a local disk",
}


def describe_os_error(exc: BaseException) -> str | None:
    """One line for an OSError (or one it was raised from) a user can act on; None otherwise."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        if isinstance(current, OSError) and current.errno in ACTIONABLE_ERRNOS:
            what = ACTIONABLE_ERRNOS[current.errno]
            where = " -> ".join(
                os.fsdecode(f) for f in (current.filename, current.filename2) if f is not None
            )
            return f"{where}: {what}" if where else what
        text = str(current)
        if "No space left on device" in text or "database or disk is full" in text:
            return f"{ACTIONABLE_ERRNOS[errno.ENOSPC]} ({text.splitlines()[0] if text else ''})"
        current = current.__cause__ or current.__context__
    return None
