"""Every command and subcommand of the CLI answers --help (users start there)."""

from __future__ import annotations

import typer.main
from typer.testing import CliRunner

from cloudvslam.cli import app


def command_paths() -> list[list[str]]:
    paths: list[list[str]] = []

    def walk(command, path: list[str]) -> None:
        paths.append(path)
        for name, sub in sorted(getattr(command, "commands", {}).items()):
            walk(sub, [*path, name])

    walk(typer.main.get_command(app), [])
    return paths


def test_every_command_answers_help():
    runner = CliRunner()
    paths = command_paths()
    assert ["localize"] in paths and ["db", "add"] in paths and ["ros", "localize"] in paths
    failures = {}
    for path in paths:
        result = runner.invoke(app, [*path, "--help"])
        if result.exit_code != 0 or "Usage" not in result.output:
            failures[" ".join(path) or "(top)"] = (result.exit_code, repr(result.exception))
    assert not failures, failures
