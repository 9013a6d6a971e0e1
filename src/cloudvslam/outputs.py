"""One rule for every command that writes a folder: never lose what is there by surprise.

A command writes into a new folder next to its destination and moves it into place only when
the work is done, so an interrupted run leaves the destination as it was. An existing
destination that is not empty is refused unless ``force`` is given; even then it is replaced
only if cloudvslam made it (it holds the marker file written into every folder cloudvslam
makes), never a folder of the user's, a dataset for instance.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from cloudvslam.errors import ConfigError

MARKER = ".cloudvslam"


def is_ours(path: Path) -> bool:
    """Whether ``path`` is a folder cloudvslam made (it holds the marker file)."""
    return (Path(path) / MARKER).is_file()


def check_output(path: Path, force: bool) -> None:
    """Refuse, before any work, a destination that would not be replaced.

    Raises:
        ConfigError: If ``path`` is a file, or a non-empty folder without ``force``, or a
            non-empty folder that cloudvslam did not make.
    """
    path = Path(path)
    if path.is_file() or path.is_symlink():
        raise ConfigError(f"{path}: exists and is not a folder")
    if not path.is_dir() or not any(path.iterdir()):
        if not path.parent.is_dir():
            raise ConfigError(f"{path.parent}: no such folder")
        return
    if not force:
        raise ConfigError(f"{path}: exists and is not empty; pass --force to replace it")
    if not is_ours(path):
        raise ConfigError(
            f"{path}: not a folder cloudvslam made (no {MARKER} file); not replacing it"
        )


@contextlib.contextmanager
def output_folder(path: Path, force: bool, kind: str) -> Iterator[Path]:
    """A new folder to write into, moved to ``path`` when the block ends without error.

    Args:
        path: The destination.
        force: Replace an existing folder cloudvslam made.
        kind: What the folder holds (written into the marker).

    Raises:
        ConfigError: As ``check_output``.
    """
    path = Path(path)
    check_output(path, force)
    staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    try:
        yield staging
        (staging / MARKER).write_text(json.dumps({"kind": kind}) + "\n")
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    _publish(staging, path, force)


def _publish(staging: Path, path: Path, force: bool) -> None:
    os.chmod(staging, 0o777 & ~_umask())
    if path.is_dir() and any(path.iterdir()):
        check_output(path, force)  # still ours (checked again: it may have changed meanwhile)
        retired = path.with_name(f".{path.name}.old-{os.getpid()}")
        os.replace(path, retired)
        os.replace(staging, path)
        shutil.rmtree(retired, ignore_errors=True)
        return
    with contextlib.suppress(FileNotFoundError):
        path.rmdir()  # an empty folder
    os.replace(staging, path)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def fresh_folder(path: Path, force: bool, kind: str) -> Path:
    """Empty ``path`` for a command that writes in place (checked as ``check_output``): an
    existing folder cloudvslam made is removed first (with ``force``), then the folder is
    created with its marker. Call it only once every input has been validated."""
    path = Path(path)
    check_output(path, force)
    if path.is_dir():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    (path / MARKER).write_text(json.dumps({"kind": kind}) + "\n")
    return path
