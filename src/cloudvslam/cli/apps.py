"""The typer apps; ``cli/__init__`` registers the commands of ``data``, ``run`` and ``cloud``."""

from __future__ import annotations

import typer

app = typer.Typer(
    name="cloudvslam",
    help="Realtime visual localization against a landmark database, searched by parallel workers.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
db_app = typer.Typer(help="Inspect, extend and index landmark databases.", no_args_is_help=True)
app.add_typer(db_app, name="db")
