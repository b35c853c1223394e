"""Crash-safe file writes: a temporary file in the same folder, fsync, ``os.replace``, fsync of the folder.

Readers see the old content or the new, never half a file, even if the writer is killed; after the
function returns the new content also survives a power loss (the folder entry is synced too). Disk-full
and permission problems come back as :class:`StorageError` (a :class:`~afp.errors.UserError`) naming the
path and the fix, and leave the target untouched.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Iterator

from afp.errors import UserError

_DISK_FULL = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}
_UNWRITABLE = {errno.EACCES, errno.EPERM, errno.EROFS}


class StorageError(UserError, OSError):
    """A file could not be written (disk full, read-only or unwritable folder)."""


class DiskFullError(StorageError):
    """No space left on the device (ENOSPC/EDQUOT)."""


class UnwritableError(StorageError):
    """The folder is read-only or not writable by this user."""


def _errno_of(e: BaseException) -> int | None:
    if isinstance(e, OSError) and e.errno is not None:
        return e.errno
    text = str(e)  # safetensors reports Rust I/O errors as text: "... Os { code: 28, kind: StorageFull ..."
    if "code: 28" in text or "No space left" in text:
        return errno.ENOSPC
    if "code: 13" in text or "Permission denied" in text:
        return errno.EACCES
    return None


@contextlib.contextmanager
def storage_errors(path: Path | str, what: str = "write") -> Iterator[None]:
    """Turn disk-full and permission errors raised inside into one-line :class:`StorageError`\\ s."""
    try:
        yield
    except StorageError:
        raise
    except Exception as e:  # re-raised unchanged unless it is a storage problem
        code = _errno_of(e)
        if code in _DISK_FULL:
            raise DiskFullError(f"no space left on the device to {what} {path}: free some space or choose "
                                "another output folder") from e
        if code in _UNWRITABLE:
            raise UnwritableError(f"cannot {what} {path}: the folder is not writable ({os.strerror(code)}); "
                                  "fix its permissions or choose another output folder") from e
        if code == errno.ENOTDIR or (code == errno.EEXIST and _file_in_path(path) is not None):
            raise UnwritableError(f"cannot {what} {path}: part of the path is a file, not a folder; "
                                  "choose another output folder") from e
        raise


def _file_in_path(path: Path | str) -> Path | None:
    """The first existing ancestor of ``path`` that is not a folder (``mkdir(parents=True)`` then fails with EEXIST)."""
    for parent in Path(path).parents:
        if parent.exists():
            return None if parent.is_dir() else parent
    return None


def fsync_file(path: Path | str) -> None:
    """Flush a written file's data to the disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: Path | str) -> None:
    """Flush a folder's entries (renames, new files) to the disk; a no-op where folders cannot be synced."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse fsync on folders (EINVAL); nothing more can be done there
        pass
    finally:
        os.close(fd)


def fsync_tree(path: Path | str) -> None:
    """fsync every file and folder under ``path`` (before it is renamed into place)."""
    for root, _dirs, files in os.walk(path):
        for f in files:
            fsync_file(os.path.join(root, f))
        fsync_dir(root)


def sha256_file(path: Path | str, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def atomic_write_with(path: Path | str, write: Callable[[Path], None]) -> None:
    """Have ``write(tmp)`` fill a temporary file, then fsync it and move it onto ``path`` atomically."""
    path = Path(path)
    with storage_errors(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        tmp = Path(name)
        try:
            write(tmp)
            fsync_file(tmp)
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        fsync_dir(path.parent)


@contextlib.contextmanager
def replacing_dir(tmp: Path, final: Path) -> Iterator[Path]:
    """Fill the folder ``tmp`` inside the block; then it replaces ``final`` with one rename (an old ``final``
    is removed first). On any error ``tmp`` is deleted and ``final`` is left as it was."""
    try:
        yield tmp
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(data)

    atomic_write_with(path, write)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def remove_stale_temps(folder: Path | str, prefixes: tuple[str, ...]) -> list[Path]:
    """Delete leftovers of writers that were killed mid-write (names starting with ``prefixes``)."""
    folder = Path(folder)
    removed: list[Path] = []
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        if p.name.startswith(prefixes):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p)
    return removed
