"""The database's files: opening SQLite read-only or for writing, recovering a hot journal, and
publishing a finished build atomically.

A database is written to a temporary file next to its destination inside one transaction and
published when complete: without ``overwrite`` by a hard link, which fails if the destination
exists (so of two builds racing to one path exactly one wins), with it by an atomic rename.
An interrupted build leaves no half database behind, and the temporary files of builds that
were killed (their names carry the writer's host and pid) are swept by the next build.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import logging
import os
import secrets
import socket
import sqlite3
from pathlib import Path
from typing import Any

from cloudvslam.database.schema import (
    MAX_VALUE_BYTES,
)
from cloudvslam.errors import DatabaseError

logger = logging.getLogger(__name__)

PARTIAL_SUFFIX = ".partial"
# sqlite3 raises UnicodeDecodeError itself when an error message holds bytes of a corrupt file.
SQLITE_ERRORS = (sqlite3.Error, UnicodeDecodeError)


def sqlite_uri(path: Path, mode: str) -> str:
    """A ``file:`` URI of ``path`` for ``sqlite3.connect(..., uri=True)``.

    Every character that means something in a URI (``%``, ``#``, ``?``, spaces, non-ASCII)
    is percent-encoded, so the name opens exactly that file and no other.

    Args:
        mode: ``ro``, ``rw`` or ``rwc``.
    """
    return f"{Path(path).resolve().as_uri()}?mode={mode}"


def connect(path: Path, mode: str, **options: Any) -> sqlite3.Connection:
    """Open ``path`` through an escaped URI (``sqlite_uri``) with the given mode.

    Values longer than ``MAX_VALUE_BYTES`` are refused by SQLite itself: a corrupt record
    header can claim a gigabyte-long BLOB, which SQLite would otherwise allocate and fill by
    following a (possibly looping) overflow chain.
    """
    connection = sqlite3.connect(sqlite_uri(path, mode), uri=True, **options)
    connection.setlimit(sqlite3.SQLITE_LIMIT_LENGTH, MAX_VALUE_BYTES)
    return connection


def journal_path(path: Path) -> Path:
    """The rollback journal SQLite keeps beside a database during a write transaction."""
    return Path(path).with_name(Path(path).name + "-journal")


def recover_hot_journal(path: Path) -> None:
    """Roll back the write a killed process left unfinished (its hot journal), if any.

    A SIGKILL, a crash or a full disk in the middle of a transaction leaves
    ``NAME-journal`` holding the pages as they were; until one connection with write access
    rolls them back, read-only opens fail. This is that connection.

    Raises:
        DatabaseError: If the file or its folder is not writable here (with what to do).
    """
    path = Path(path)
    journal = journal_path(path)
    if not journal.exists():
        return
    if not (os.access(path, os.W_OK) and os.access(path.parent, os.W_OK)):
        raise DatabaseError(
            f"{path}: an interrupted write left {journal.name} beside it, and this location is "
            "read-only, so it cannot be rolled back here. Do not delete either file: open the "
            "database once where it is writable (e.g. `cloudvslam db info` as its owner), or "
            f"copy {path.name} and {journal.name} together into a writable folder and use the "
            "copy"
        )
    logger.warning(
        "%s: rolling back a write that was interrupted (hot journal %s)", path, journal.name
    )
    try:
        connection = connect(path, "rw")
        try:
            connection.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()
        finally:
            connection.close()
    except SQLITE_ERRORS as error:
        raise DatabaseError(f"{path}: cannot roll back the interrupted write ({error})") from None


def host_token() -> str:
    """8 hex digits naming this host in temporary file names (host names may hold dots)."""
    return hashlib.blake2b(socket.gethostname().encode(), digest_size=4).hexdigest()


def _partial_prefix(path: Path) -> str:
    return f".{path.name}."


def create_partial(path: Path) -> Path:
    """A new empty temporary file beside ``path``: ``.NAME.<host>-<pid>-<random>.partial``.

    Created with mode 0o666 so that the kernel applies the user's umask (``mkstemp`` would
    make it 0o600 and the published database unreadable to the user's group).
    """
    for _ in range(100):
        token = f"{host_token()}-{os.getpid()}-{secrets.token_hex(4)}"
        candidate = path.with_name(f"{_partial_prefix(path)}{token}{PARTIAL_SUFFIX}")
        try:
            handle = os.open(candidate, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
        except FileExistsError:
            continue
        os.close(handle)
        return candidate
    raise DatabaseError(f"{path.parent}: cannot create a temporary file for {path.name}")


def sweep_stale_partials(path: Path) -> list[Path]:
    """Delete the temporary files of builds of ``path`` whose writer process is gone.

    Only files named by this host's writers (``.NAME.<host>-<pid>-<random>.partial`` and
    their journals) whose pid no longer runs are deleted; another running build's file,
    another host's, or a file of unknown origin is left alone.

    Returns:
        The files deleted.
    """
    path = Path(path)
    prefix, host = _partial_prefix(path), host_token()
    removed: list[Path] = []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        name = entry.name
        if not name.startswith(prefix):
            continue
        token = name[len(prefix) :]
        for suffix in (PARTIAL_SUFFIX + "-journal", PARTIAL_SUFFIX):
            if token.endswith(suffix):
                token = token[: -len(suffix)]
                break
        else:
            continue
        parts = token.split("-")
        if len(parts) != 3 or parts[0] != host or not parts[1].isdigit():
            continue
        pid = int(parts[1])
        if _process_alive(pid):
            continue
        with contextlib.suppress(FileNotFoundError):
            entry.unlink()
            removed.append(entry)
            logger.info("removed %s, left by build process %d that is gone", entry, pid)
    return removed


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, another user's
    except OverflowError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    with contextlib.suppress(OSError, IndexError):
        # A killed process nobody has waited for yet is a zombie: gone all the same.
        return stat.read_text().rsplit(")", 1)[1].split()[0] != "Z"
    return True


def publish(temporary: Path, path: Path, overwrite: bool) -> None:
    """Move the finished temporary file to ``path``: exclusively unless ``overwrite``.

    A check for ``path`` followed by a rename would let two builds both succeed, the second
    silently replacing the first; a hard link fails when ``path`` exists.

    Raises:
        DatabaseError: If ``path`` exists and ``overwrite`` is false (the temporary is deleted).
    """
    if overwrite:
        os.replace(temporary, path)
        return
    try:
        os.link(temporary, path)
    except FileExistsError:
        temporary.unlink()
        raise DatabaseError(
            f"{path}: exists (another build published it while this one ran); "
            "pass --force to overwrite it"
        ) from None
    except OSError as error:
        if error.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK):
            raise
        # No hard links on this file system: claim the name exclusively, then rename over it.
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
        except FileExistsError:
            temporary.unlink()
            raise DatabaseError(f"{path}: exists; pass --force to overwrite it") from None
        os.replace(temporary, path)
        return
    temporary.unlink()
