"""The docs' tables of figures, made from the JSON a benchmark wrote (issue 24: every figure a
doc quotes is printed by a named bench script at a recorded commit).

A generated region of a doc (README.md, docs/*.md) starts with a marker naming the JSON file
(committed under docs/figures/) and the function that renders it, and ends with its closing
marker::

    <!-- figures: docs/figures/ros_two_stages.json bench.bench_ros:markdown_table -->
    ...the caption (script, commit, CPU) and the table, generated...
    <!-- /figures -->

The renderer takes the JSON's data and gives the table's lines; the caption comes from the
JSON's provenance, so the doc always says which commit and CPU made the figures. Workflow: run
the benchmark with ``--out docs/figures/NAME.json`` at a clean commit, then
``python -m bench.doc_figures --write``, and commit both. ``python -m bench.doc_figures``
(``--check``, the default) fails on a table that differs from its JSON; tests/test_doc_figures.py
runs the same check.
"""

from __future__ import annotations

import argparse
import importlib
import json
import re
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OPENING = re.compile(r"^<!-- figures: (?P<json>\S+) (?P<renderer>[\w.]+:\w+) -->$")
CLOSING = "<!-- /figures -->"


class FiguresError(Exception):
    """A generated region that cannot be made: a missing JSON, renderer or closing marker."""


@dataclass(frozen=True)
class Region:
    """One generated region of a doc: its lines ``start`` (the opening marker) to ``end``
    (the closing marker), the JSON it comes from and its renderer (``module:function``)."""

    root: Path
    doc: Path
    start: int
    end: int
    json_path: Path
    renderer: str

    @property
    def where(self) -> str:
        return f"{self.doc.relative_to(self.root)}:{self.start + 1}"


def doc_files(root: Path = ROOT) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def regions(doc: Path, root: Path = ROOT) -> Iterator[Region]:
    """The generated regions of ``doc`` (a file under ``root``), in order.

    Raises:
        FiguresError: For an opening marker without its closing one.
    """
    lines = doc.read_text().splitlines()
    for number, line in enumerate(lines):
        opening = OPENING.match(line.strip())
        if opening is None:
            continue
        end = next((n for n in range(number + 1, len(lines)) if lines[n] == CLOSING), None)
        if end is None:
            raise FiguresError(f"{doc.relative_to(root)}:{number + 1}: no {CLOSING} after it")
        yield Region(root, doc, number, end, root / opening["json"], opening["renderer"])


def load_figures(region: Region) -> dict:
    """The JSON of a region.

    Raises:
        FiguresError: If it is missing or not JSON.
    """
    try:
        return json.loads(region.json_path.read_text())
    except FileNotFoundError:
        raise FiguresError(f"{region.where}: {region.json_path} does not exist") from None
    except json.JSONDecodeError as error:
        raise FiguresError(f"{region.where}: {region.json_path} is not JSON ({error})") from None


def renderer_of(region: Region) -> Callable[[dict], list[str]]:
    """The table function named by a region (a benchmark module's).

    Raises:
        FiguresError: If the module or the function does not exist.
    """
    module_name, function_name = region.renderer.split(":")
    try:
        function = getattr(importlib.import_module(module_name), function_name)
    except (ImportError, AttributeError) as error:
        raise FiguresError(f"{region.where}: no renderer {region.renderer} ({error})") from None
    return function


def caption(region: Region, data: dict) -> str:
    """The line above a table: the script, the JSON, the commit (and whether the tree was
    clean) and the CPU."""
    git, cpu = data["git"], data["cpu"]
    state = "clean" if not git["dirty"] else "with uncommitted changes"
    script = region.renderer.split(":")[0].replace(".", "/") + ".py"
    flags = ", ".join(cpu["simd_flags"]) or "no SIMD flags"
    return (
        f"*Figures: `{script}`, commit {git['commit'][:7]} ({state}), {cpu['model']} "
        f"({flags}); JSON `{region.json_path.relative_to(region.root)}`.*"
    )


def rendered(region: Region) -> list[str]:
    """What the region's lines between its markers should be."""
    data = load_figures(region)
    return [caption(region, data), "", *renderer_of(region)(data)]


def written(region: Region) -> list[str]:
    return region.doc.read_text().splitlines()[region.start + 1 : region.end]


def stale(root: Path = ROOT) -> list[str]:
    """Where a doc's generated region differs from its JSON (empty: all agree)."""
    return [
        region.where
        for doc in doc_files(root)
        for region in regions(doc, root)
        if written(region) != rendered(region)
    ]


def write(root: Path = ROOT) -> int:
    """Regenerate every region from its JSON; the number of docs changed."""
    changed = 0
    for doc in doc_files(root):
        lines = doc.read_text().splitlines()
        for region in reversed(list(regions(doc, root))):  # from the end: earlier lines stay put
            lines[region.start + 1 : region.end] = rendered(region)
        text = "\n".join(lines) + "\n"
        if text != doc.read_text():
            doc.write_text(text)
            changed += 1
    return changed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--write", action="store_true", help="Regenerate the tables (default: check them)."
    )
    args = parser.parse_args()
    try:
        if args.write:
            print(f"{write()} doc(s) changed")
            return
        differing = stale()
    except FiguresError as error:
        sys.exit(f"error: {error}")
    if differing:
        sys.exit("tables that differ from their JSON: " + ", ".join(differing))
    print("every generated table equals its JSON")


if __name__ == "__main__":
    main()
