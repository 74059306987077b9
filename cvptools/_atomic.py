"""Atomic file writing: write to a temporary file in the same folder, then rename over.

A temporary file is named ``.{stem}.tmp-{host}.{pid}-{random}{suffix}`` (:data:`TEMP_NAME`
matches exactly these names): the writing machine and process are part of the name, so a
later run can tell the leftovers of a killed run (``SIGKILL``, power loss) from the files a
live writer still works on, and :func:`remove_stale_temps` removes only the former. The data
is flushed to disk (``fsync``) before the rename and the folder after it, so after a crash the
target holds either its old or its new content, whole.
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
import tempfile
import time
import uuid
from collections.abc import Iterable, Iterator
from pathlib import Path

__all__ = [
    "make_folder",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "temp_path",
    "remove_stale_temps",
    "TEMP_NAME",
    "fsync_folder",
]

#: The names of this module's temporary files: ``.{stem}.tmp-{host}.{pid}-{8 random}{suffix}``.
TEMP_NAME = re.compile(
    r"\.(?P<stem>.*)\.tmp-(?P<host>[A-Za-z0-9-]{1,32})\.(?P<pid>\d{1,10})-"
    r"(?P<rand>[a-z0-9_]{8})(?P<suffix>\.[A-Za-z0-9_]{1,16})?"
)

#: A temporary file of another machine is left alone until it is this old (seconds): its
#: writer may be alive there (a shared file system), and this machine cannot ask.
FOREIGN_TEMP_AGE = 24 * 3600.0


def _host() -> str:
    name = re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:32]
    return name or "host"


def _prefix(path: Path) -> str:
    return f".{path.stem}.tmp-{_host()}.{os.getpid()}-"


def temp_path(path: str | os.PathLike, suffix: str | None = None) -> Path:
    """A new, unused temporary name beside ``path`` (nothing is created).

    For writers that must create the file themselves (``os.symlink``); :func:`atomic_path`
    is the usual way.
    """
    path = Path(path)
    sfx = path.suffix if suffix is None else suffix
    while True:
        cand = path.parent / (_prefix(path) + uuid.uuid4().hex[:8] + sfx)
        if not os.path.lexists(cand):
            return cand


def fsync_folder(folder: str | os.PathLike) -> None:
    """Flush a folder's entries (a rename, a new file) to disk; a no-op where folders cannot
    be opened (Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse fsync on folders; the rename still happened
        pass
    finally:
        os.close(fd)


def make_folder(folder: str | os.PathLike) -> Path:
    """Create ``folder`` and its missing parents (nothing when it exists).

    Raises:
        NotADirectoryError: ``folder`` or one of its parents is a file; the message names it
            (``mkdir`` would only say "File exists" or "Not a directory").
        OSError: from the file system (a missing permission, a full disk).
    """
    folder = Path(folder)
    for part in (folder, *folder.parents):
        if part.exists():
            if not part.is_dir():
                raise NotADirectoryError(f"{part}: is a file, not a folder (needed for {folder})")
            break
    folder.mkdir(parents=True, exist_ok=True)
    return folder


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    The written file is flushed to disk before the rename and the folder after it. On any
    exception the temporary file is removed and ``path`` is left untouched, so a reader never
    sees a half-written file. ``suffix`` defaults to ``path``'s own suffix (some writers pick
    the format from it).

    Raises:
        OSError: from the file system (a full disk, a missing permission, ``path`` a folder).
    """
    path = Path(path)
    make_folder(path.parent)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder; give a file name")
    fd, tmp = tempfile.mkstemp(
        prefix=_prefix(path), suffix=path.suffix if suffix is None else suffix,
        dir=path.parent,
    )
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp creates 0600 files; give the result the usual umask-based mode.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp_path, path)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        if isinstance(exc, OSError) and exc.errno is not None and exc.filename is None:
            # e.g. a full disk seen by a plain write(): say which file could not be written
            raise OSError(exc.errno, f"{path}: {exc.strerror or exc}", str(path)) from exc
        raise
    fsync_folder(path.parent)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, OSError):
        return True  # exists (another user's) or cannot tell: keep its files
    return True


def remove_stale_temps(folders: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """Remove the temporary files of dead writers from ``folders`` (not recursive).

    Only names matching :data:`TEMP_NAME` are considered: those of a process of this machine
    that no longer runs, and those of another machine older than :data:`FOREIGN_TEMP_AGE`.
    Missing folders are skipped; a file that cannot be removed is left.

    Args:
        folders: one folder or several.

    Returns:
        The removed files.
    """
    if isinstance(folders, (str, os.PathLike)):
        folders = [folders]
    host, now, removed = _host(), time.time(), []
    for folder in folders:
        try:
            entries = list(os.scandir(folder))
        except OSError:
            continue
        for entry in entries:
            m = TEMP_NAME.fullmatch(entry.name)
            if m is None:
                continue
            try:
                if entry.is_dir(follow_symlinks=False):
                    continue
                if m["host"] == host:
                    if _pid_alive(int(m["pid"])):
                        continue
                elif now - entry.stat(follow_symlinks=False).st_mtime < FOREIGN_TEMP_AGE:
                    continue
                os.unlink(entry.path)
            except OSError:
                continue
            removed.append(Path(entry.path))
    return removed
