"""One rule for every path a command writes (folders, files, sockets): never lose what is there
by surprise.

* An output is never one of the command's inputs, nor a folder that holds one (paths resolved,
  so a symbolic link or ``./`` does not hide it): ``check_apart``.
* A folder is written under a new name next to its destination and moved into place when the
  work is done (``output_folder``), so an interrupted run leaves the destination as it was. An
  existing destination that is not empty is refused unless ``force`` is given; even then it is
  replaced only if cloudvslam made it for the same purpose: its marker file names the kind of
  folder (results, a synthetic scene, a demo...), never a folder of the user's, a dataset for
  instance, nor a scene when results are written.
* A single file (a trajectory, a JSON summary) is refused if it exists unless ``force`` is
  given, and is written to a temporary name in its folder, then renamed (``output_file``).
* A Unix socket may replace only a stale socket (``check_socket_path``).

Every check runs before any work starts, so that a refusal costs nothing.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import stat
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from cloudvslam.errors import ConfigError

MARKER = ".cloudvslam"
# The kinds of folder cloudvslam makes (written into their markers).
RESULTS = "results"
FLEET = "fleet"
DEMO = "demo"
SYNTHETIC_SCENE = "synthetic scene"

InputPaths = Iterable[Path | str | None]


def is_ours(path: Path) -> bool:
    """Whether ``path`` is a folder cloudvslam made (it holds the marker file)."""
    return (Path(path) / MARKER).is_file()


def folder_kind(path: Path) -> str | None:
    """What a folder cloudvslam made holds (its marker's kind); None if it is not one of ours
    or its marker is unreadable."""
    try:
        kind = json.loads((Path(path) / MARKER).read_text()).get("kind")
    except (OSError, ValueError, AttributeError):
        return None
    return kind if isinstance(kind, str) else None


def check_apart(path: Path, inputs: InputPaths) -> None:
    """Refuse an output that is one of the inputs or a folder holding one.

    Raises:
        ConfigError: If ``path`` resolves to an input, or to a folder an input lies in.
    """
    target = Path(path).resolve()
    for source in inputs:
        if source is None:
            continue
        resolved = Path(source).resolve()
        if resolved == target:
            raise ConfigError(f"{path}: is an input of this command ({source}); not writing it")
        if target in resolved.parents:
            raise ConfigError(f"{path}: holds an input of this command ({source}); not writing it")


def check_output(path: Path, force: bool, kind: str, inputs: InputPaths = ()) -> None:
    """Refuse, before any work, a destination folder that would not be replaced.

    Args:
        path: The folder to write.
        force: Replace an existing folder cloudvslam made of the same ``kind``.
        kind: What the folder will hold (as in its marker).
        inputs: The command's inputs, which the folder may neither be nor hold.

    Raises:
        ConfigError: If ``path`` is an input or holds one, is a file, or is a non-empty folder
            without ``force``, or one that cloudvslam did not make, or made for another kind.
    """
    path = Path(path)
    check_apart(path, inputs)
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        raise ConfigError(f"{path}: exists and is not a folder; not replacing it")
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
    found = folder_kind(path)
    if found != kind:
        raise ConfigError(f"{path}: holds {found or 'unknown'} files, not {kind}; not replacing it")


def write_marker(folder: Path, kind: str, **fields: object) -> None:
    """The marker that makes ``folder`` one of ours, of ``kind`` (with more ``fields``)."""
    (Path(folder) / MARKER).write_text(json.dumps({"kind": kind, **fields}) + "\n")


@contextlib.contextmanager
def output_folder(path: Path, force: bool, kind: str, inputs: InputPaths = ()) -> Iterator[Path]:
    """A new folder to write into, moved to ``path`` when the block ends without error.

    Args:
        path: The destination.
        force: Replace an existing folder cloudvslam made of the same kind.
        kind: What the folder holds (written into the marker).
        inputs: As ``check_output``.

    Raises:
        ConfigError: As ``check_output``; also if the folder cannot be written (disk full,
            permissions).
    """
    path = Path(path)
    inputs = tuple(inputs)
    check_output(path, force, kind, inputs)
    try:
        staging = Path(
            tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
        )
    except OSError as error:
        raise ConfigError(f"{path}: cannot write here ({error.strerror})") from None
    try:
        yield staging
        if not (staging / MARKER).is_file():
            write_marker(staging, kind)
        _publish(staging, path, force, kind, inputs)
    except BaseException as error:
        shutil.rmtree(staging, ignore_errors=True)
        if isinstance(error, OSError):
            raise ConfigError(f"{path}: cannot write the {kind} ({_reason(error)})") from None
        raise


def _publish(staging: Path, path: Path, force: bool, kind: str, inputs: tuple) -> None:
    os.chmod(staging, 0o777 & ~_umask())
    if path.is_dir() and any(path.iterdir()):
        check_output(path, force, kind, inputs)  # checked again: it may have changed meanwhile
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


def _reason(error: OSError) -> str:
    return error.strerror or str(error)


def fresh_folder(path: Path, force: bool, kind: str, inputs: InputPaths = ()) -> Path:
    """Empty ``path`` for a command that writes in place (checked as ``check_output``): an
    existing folder cloudvslam made of ``kind`` is removed first (with ``force``), then the
    folder is created with its marker. Call it only once every input has been validated."""
    path = Path(path)
    check_output(path, force, kind, inputs)
    try:
        if path.is_dir():
            shutil.rmtree(path)
        path.mkdir(parents=True)
        write_marker(path, kind)
    except OSError as error:
        raise ConfigError(f"{path}: cannot write the {kind} ({_reason(error)})") from None
    return path


def check_output_file(
    path: Path,
    force: bool,
    inputs: InputPaths = (),
    same_kind: Callable[[Path], bool] | None = None,
    kind: str = "file",
) -> None:
    """Refuse, before any work, a destination file that would not be replaced.

    Args:
        path: The file to write.
        force: Replace an existing file (one that ``same_kind`` accepts, if given).
        inputs: The command's inputs, which the file may not be.
        same_kind: Whether an existing file is one cloudvslam wrote for the same purpose
            (a landmark database, say); None: any regular file.
        kind: What the file holds (for the messages).

    Raises:
        ConfigError: If ``path`` is an input, is not a regular file, exists without ``force``,
            is of another kind, or its folder does not exist.
    """
    path = Path(path)
    check_apart(path, inputs)
    if path.is_symlink() or path.exists():
        if path.is_symlink() or not path.is_file():
            raise ConfigError(f"{path}: exists and is not a regular file; not replacing it")
        if not force:
            raise ConfigError(f"{path}: exists; pass --force to replace it")
        if same_kind is not None and not same_kind(path):
            raise ConfigError(f"{path}: not a {kind} cloudvslam wrote; not replacing it")
    elif not path.parent.is_dir():
        raise ConfigError(f"{path.parent}: no such folder")


@contextlib.contextmanager
def output_file(path: Path, force: bool, inputs: InputPaths = ()) -> Iterator[Path]:
    """A temporary file to write, renamed to ``path`` when the block ends without error.

    Raises:
        ConfigError: As ``check_output_file``; also if the file cannot be written.
    """
    path = Path(path)
    check_output_file(path, force, inputs)
    try:
        handle, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    except OSError as error:
        raise ConfigError(f"{path}: cannot write here ({_reason(error)})") from None
    os.close(handle)
    temporary = Path(name)
    try:
        yield temporary
        os.chmod(temporary, 0o666 & ~_umask())
        if not force and (path.exists() or path.is_symlink()):
            check_output_file(path, force)  # someone wrote it meanwhile: refused
        os.replace(temporary, path)
    except BaseException as error:
        with contextlib.suppress(FileNotFoundError):
            temporary.unlink()
        if isinstance(error, OSError):
            raise ConfigError(f"{path}: cannot write ({_reason(error)})") from None
        raise


def write_output_text(path: Path, text: str, force: bool, inputs: InputPaths = ()) -> None:
    """``text`` into ``path`` by the file rule (``output_file``)."""
    with output_file(path, force, inputs) as temporary:
        temporary.write_text(text)


def check_absent(path: Path, inputs: InputPaths = ()) -> None:
    """Refuse, before any work, a destination that must be new (a bag folder a writer
    creates itself): anything at ``path``, or a missing parent folder.

    Raises:
        ConfigError: If something exists at ``path`` or its folder does not.
    """
    path = Path(path)
    check_apart(path, inputs)
    if path.is_symlink() or path.exists():
        raise ConfigError(f"{path}: exists; write into a new path")
    if not path.parent.is_dir():
        raise ConfigError(f"{path.parent}: no such folder")


def check_socket_path(path: Path, inputs: InputPaths = ()) -> None:
    """Refuse a Unix socket path where anything but a stale socket lies.

    A socket that nobody listens on (left by a killed camera) may be replaced; a socket in
    use, a file, a folder or anything else may not.

    Raises:
        ConfigError: If ``path`` is an input, holds something that is not a socket, or a
            socket another process listens on; or its folder does not exist.
    """
    path = Path(path)
    check_apart(path, inputs)
    try:
        mode = path.lstat().st_mode
    except FileNotFoundError:
        if not path.parent.is_dir():
            raise ConfigError(f"{path.parent}: no such folder for the socket") from None
        return
    if not stat.S_ISSOCK(mode):
        raise ConfigError(f"{path}: exists and is not a socket; not replacing it")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.connect(str(path))
    except OSError:
        return  # stale: nobody listens
    finally:
        probe.close()
    raise ConfigError(f"{path}: another process listens on this socket; not replacing it")


def remove_stale_socket(path: Path) -> None:
    """Remove the stale socket at ``path`` (checked by ``check_socket_path``), if any."""
    path = Path(path)
    with contextlib.suppress(FileNotFoundError):
        if stat.S_ISSOCK(path.lstat().st_mode):
            path.unlink()
