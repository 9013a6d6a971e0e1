#!/usr/bin/env python3
"""Check the package's import graph: no cycles (between modules, and between the top-level
packages and modules), and the core imports no front-end or transport.

Every ``import`` of a ``cloudvslam`` module counts, those inside functions too (a lazy import
is still a dependency), except those under ``if TYPE_CHECKING:``. A package's ``__init__`` is
not an edge of its submodules (Python imports it on the way; what it imports is its own
edge). Prints what it finds and exits 1 on a cycle or a forbidden import, so CI can run it:

    python scripts/check_architecture.py [--sizes]
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections.abc import Iterator
from pathlib import Path

SOURCE = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "cloudvslam"

# The algorithm: frames in, poses out. It never imports how it is run or reached.
CORE = (
    "cloudvslam.types",
    "cloudvslam.errors",
    "cloudvslam.config",
    "cloudvslam.geometry",
    "cloudvslam.features",
    "cloudvslam.matching",
    "cloudvslam.pose",
    "cloudvslam.localization",
    "cloudvslam.search",
    "cloudvslam.database",
    "cloudvslam.retrieval",
    "cloudvslam.datasets",
    "cloudvslam.kernels",
    "cloudvslam.mapping",
    "cloudvslam.registration",
    "cloudvslam.images",
)
# Transports and front-ends: the core imports none of them.
OUTER = (
    "cloudvslam.backends",
    "cloudvslam.ros",
    "cloudvslam.ros2",
    "cloudvslam.remote",
    "cloudvslam.cli",
    "cloudvslam.pipeline",
    "cloudvslam.fleet",
    "cloudvslam.camera",
    "cloudvslam.playback",
)
SIZE_LIMIT = 400
# Package-level cycles still to be removed; any other one fails (none is known: building a map
# moved from database to building, above database and mapping).
KNOWN_PACKAGE_CYCLES: list[list[str]] = []


def modules() -> dict[str, Path]:
    found = {}
    for path in sorted((SOURCE / PACKAGE).rglob("*.py")):
        parts = path.relative_to(SOURCE).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        found[name] = path
    return found


def _in(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == prefix or name.startswith(prefix + ".") for prefix in prefixes)


def imports_of(name: str, path: Path, known: dict[str, Path]) -> Iterator[tuple[str, int]]:
    """(imported module, line) of every cloudvslam import of a module."""
    tree = ast.parse(path.read_text(), str(path))
    skipped: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skipped.update(id(child) for body in node.body for child in ast.walk(body))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            folder = SOURCE.joinpath(*base.split("."))
            targets = [
                f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base
                for alias in node.names
                # A compiled submodule (the native kernel) is a leaf, not its package.
                if not any(folder.glob(f"{alias.name}.*.so"))
                and not (folder / f"{alias.name}.c").is_file()
            ]
        else:
            continue
        for target in targets:
            if target.startswith(PACKAGE):
                while target not in known and "." in target:
                    target = target.rpartition(".")[0]
                if target != name:
                    yield target, node.lineno


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = [0]

    def visit(node: str) -> None:
        index[node] = low[node] = counter[0]
        counter[0] += 1
        stack.append(node)
        on_stack.add(node)
        for successor in sorted(graph.get(node, ())):
            if successor not in index:
                visit(successor)
                low[node] = min(low[node], low[successor])
            elif successor in on_stack:
                low[node] = min(low[node], index[successor])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    sys.setrecursionlimit(10_000)
    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """The import graph between top-level parts (``cloudvslam.backends``, ``cloudvslam.ros``,
    ``cloudvslam.assembly``...): the package layout must be acyclic too, not only its
    modules."""

    def top(name: str) -> str:
        return ".".join(name.split(".")[:2])

    packages: dict[str, set[str]] = {}
    for name, targets in graph.items():
        edges = packages.setdefault(top(name), set())
        edges.update(top(target) for target in targets if top(target) != top(name))
    return packages


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", action="store_true", help="also list modules over 400 lines")
    args = parser.parse_args()
    known = modules()
    graph: dict[str, set[str]] = {name: set() for name in known}
    problems: list[str] = []
    for name, path in known.items():
        for target, line in imports_of(name, path, known):
            graph[name].add(target)
            problem = f"{path.relative_to(SOURCE.parent)}:{line}: core {name} imports {target}"
            if _in(name, CORE) and _in(target, OUTER) and problem not in problems:
                problems.append(problem)
    for component in cycles(graph):
        problems.append("import cycle: " + " -> ".join(component))
    for component in cycles(package_graph(graph)):
        text = " <-> ".join(component)
        if component in KNOWN_PACKAGE_CYCLES:
            print(f"known package import cycle, to be removed (issue 21 §6): {text}")
        else:
            problems.append("package import cycle: " + text)
    edges = sum(len(targets) for targets in graph.values())
    print(f"{len(known)} modules, {edges} import edges")
    if args.sizes:
        for path in known.values():
            lines = len(path.read_text().splitlines())
            if lines > SIZE_LIMIT:
                print(f"  {lines:5d} lines  {path.relative_to(SOURCE.parent)}")
    for problem in problems:
        print(problem)
    if problems:
        print(f"{len(problems)} architecture problems")
        return 1
    print("no cycles but the known ones above; the core imports no transport or front-end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
