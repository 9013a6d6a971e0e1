"""The doctor command: what this machine offers cloudvslam (so far: the Hamming kernels)."""

from __future__ import annotations

import json
from dataclasses import asdict
from typing import Annotated

import typer
from rich.table import Table

from cloudvslam.cli.common import console


def doctor(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """CPU, SIMD features, native kernel paths, and the Hamming kernel `auto` picks here."""
    from cloudvslam.kernels.report import describe_kernels

    report = describe_kernels()
    if as_json:
        console.print_json(json.dumps(asdict(report)))
        return
    forced = "not set" if report.forced_path is None else report.forced_path
    if report.forced_path_error:
        forced += f" ({report.forced_path_error})"
    table = Table(title="cloudvslam doctor", show_header=False)
    rows = [
        ("CPU", f"{report.cpu_model} ({report.architecture})"),
        ("SIMD flags", ", ".join(report.simd_flags) or "none of those that matter"),
        ("native extension", "built" if report.native_built else "not built"),
        ("native paths, fastest first", ", ".join(report.native_paths) or "-"),
        ("kernels available", ", ".join(report.available_kernels)),
        ("auto picks", _choice(report.auto_kernel, report.native_path)),
        ("CLOUDVSLAM_NATIVE_PATH", forced),
    ]
    for name, value in rows:
        table.add_row(name, value)
    console.print(table)


def _choice(kernel: str, native_path: str | None) -> str:
    if kernel == "native":
        return f"native, {native_path} path" if native_path else "native (its path is not usable)"
    return kernel
