"""What every command of the CLI shares: consoles, progress bars, layered settings, numbers."""

from __future__ import annotations

import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.text import Text

# Markup off: messages hold paths, topics and settings with square brackets ("[search]").
console = Console(markup=False, highlight=False, soft_wrap=True)
error_console = Console(stderr=True, markup=False, highlight=False, soft_wrap=True)


def say(console_: Console, label: str, style: str, text: str) -> None:
    """``label`` in ``style``, then ``text`` as it is."""
    console_.print(Text.assemble((label, style), " ", text))


@contextmanager
def frame_progress(description: str, total: int | None = None):
    """A progress display of frames, updated as ``update(done, total, result?)``. It starts at
    the first update, so that a command that fails before its first frame (a backend or a
    master that does not start) prints its error line alone."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[status]}"),
        console=error_console,
        transient=False,
    )
    tasks: list[Any] = []  # the one task, once the first update came
    started = threading.Lock()

    def update(done: int, total: int, *extra: Any) -> None:
        with started:
            if not tasks:
                progress.start()
                tasks.append(progress.add_task(description, total=total, status=""))
        status = ""
        if extra and hasattr(extra[0], "status"):
            result = extra[0]
            status = f"{result.status.value} {result.stage.value} {result.inliers} inliers"
        progress.update(tasks[0], completed=done, total=total, status=status)

    try:
        yield update
    finally:
        if tasks:
            progress.stop()


@contextmanager
def phase_progress():
    """A progress display for work in phases, updated as ``update(phase, done, total)``."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=error_console,
    ) as progress:
        tasks: dict[str, Any] = {}

        def update(phase: str, done: int, total: int) -> None:
            if phase not in tasks:
                tasks[phase] = progress.add_task(phase, total=total)
            progress.update(tasks[phase], completed=done, total=total)

        yield update


def localization_config(config_file: Path | None, overrides: dict[str, Any] | None = None):
    """Defaults < config file < flags, as one validated ``LocalizationConfig``.

    Args:
        config_file: TOML or JSON with sections as in ``config.json``.
        overrides: Flag values by dotted setting name (``"backend.name"``); None values are
            flags the user did not give.
    """
    from cloudvslam import config as settings_module

    flags: dict = {}
    for dotted, value in (overrides or {}).items():
        if value is not None:
            section, key = dotted.split(".")
            flags.setdefault(section, {})[key] = value
    file_layer = settings_module.load_config_file(config_file) if config_file else {}
    return settings_module.make_settings(settings_module.LocalizationConfig, file_layer, flags)


def value_text(value: float | None, fmt: str) -> str:
    """A number as ``fmt``; ``-`` where there is none (no frame had that value)."""
    if value is None or (isinstance(value, float) and value != value):
        return "-"
    return fmt.format(value)


@contextmanager
def sigterm_as_interrupt():
    """SIGTERM (kill, a service manager) stops a long command as Ctrl-C does: cleanly."""
    import signal

    from cloudvslam.database.interrupts import Terminated

    def interrupt(*_: object) -> None:
        raise Terminated

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
