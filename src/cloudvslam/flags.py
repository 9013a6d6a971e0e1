"""Command-line values shared by the CLI front-ends (``cloudvslam`` and ``cloudvslam ros``):
their typer options and their parsing into library values, with errors naming the flag."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cloudvslam.datasets.base import FrameSelection
from cloudvslam.datasets.intrinsics import Intrinsics
from cloudvslam.errors import ConfigError

FramesOption = Annotated[
    str | None,
    typer.Option("--frames", help="Frame range START:STOP[:STEP] (indices, STOP exclusive)."),
]
IntrinsicsOption = Annotated[
    str | None, typer.Option("--intrinsics", help="Camera fx,fy,cx,cy (overrides the dataset's).")
]
ConfigOption = Annotated[
    Path | None,
    typer.Option("--config", help="TOML or JSON settings file (sections as in config.json)."),
]


def parse_selection(text: str | None) -> FrameSelection:
    """``--frames`` as a selection.

    Raises:
        ConfigError: Naming the flag, if the text is not START:STOP[:STEP].
    """
    try:
        return FrameSelection.parse(text)
    except ValueError as error:
        raise ConfigError(f"--frames: {error}") from None


def parse_intrinsics(text: str | None) -> Intrinsics | None:
    """``--intrinsics`` as intrinsics, or None when not given.

    Raises:
        ConfigError: Naming the flag, if the text is not four numbers fx,fy,cx,cy.
    """
    if not text:
        return None
    try:
        return Intrinsics.parse(text)
    except ValueError as error:
        raise ConfigError(f"--intrinsics: {error}") from None
