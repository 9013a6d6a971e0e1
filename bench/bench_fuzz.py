"""The long fuzz run: every target of tests/fuzz/targets.py with many inputs, timed one by one.

For each target (a parser or decoder with a hypothesis strategy of inputs) it counts the
inputs run, the "foreign" exceptions (anything but the errors the code documents, or a failed
round trip) and the slowest input. The normal test run does 200 inputs per target; this does
``--examples`` (10,000 by default). Zero foreign exceptions is the goal; a slow input is a
parser that does too much work on pathological text.

    python -m bench.bench_fuzz --examples 10000 --seed 0 --out bench/results/fuzz.json
    python -m bench.bench_fuzz --targets "camera.json,wire result" --examples 500
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import importlib.util
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

from hypothesis import HealthCheck, Phase, given, seed, settings
from rich.console import Console
from rich.table import Table

from bench.common import provenance, write_json

REPOSITORY = Path(__file__).resolve().parents[1]
TARGETS_FILE = REPOSITORY / "tests" / "fuzz" / "targets.py"
SLOW_MS = 1000.0  # inputs slower than this are kept in full in the JSON
FULL_INPUT_CHARS = 20_000
RETIMED = 5  # slowest inputs timed again at the end


@dataclass
class Foreign:
    """One input that raised what it must not."""

    exception: str
    message: str
    input: str
    where: str
    full_input: str = ""


@dataclass
class TargetRun:
    target: str
    inputs: int = 0
    foreign: int = 0
    allowed_errors: int = 0
    slowest_ms: float = 0.0  # the slowest inputs timed again, best of 3
    slowest_input: str = ""
    first_pass_slowest_ms: float = 0.0
    seconds: float = 0.0
    examples: list[Foreign] = field(default_factory=list)
    slow_inputs: list[str] = field(default_factory=list)  # over SLOW_MS, in full


def load_targets() -> dict:
    """The targets module of the test suite, loaded by path (tests/ is not a package)."""
    name = "cloudvslam_fuzz_targets"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, TARGETS_FILE)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name].all_targets()


def run_target(target, examples: int, random_seed: int, keep: int = 5) -> TargetRun:
    """Run one target on ``examples`` generated inputs; never stops at a failure."""
    run = TargetRun(target.name)
    started = time.perf_counter()

    @seed(random_seed)
    @settings(
        max_examples=examples,
        deadline=None,
        database=None,
        phases=[Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(target.strategy)
    def one_input(value):
        run.inputs += 1
        began = time.perf_counter()
        try:
            target.check(value)
        except target.allowed:
            run.allowed_errors += 1
        except Exception as error:  # the property's violations: count, keep a few
            run.foreign += 1
            if len(run.examples) < keep:
                frame = traceback.extract_tb(error.__traceback__)[-1]
                run.examples.append(
                    Foreign(
                        type(error).__name__,
                        str(error).splitlines()[0][:200] if str(error) else "",
                        target.describe(value),
                        f"{Path(frame.filename).name}:{frame.lineno}",
                        repr(value)[:FULL_INPUT_CHARS],
                    )
                )
        elapsed_ms = (time.perf_counter() - began) * 1000
        if elapsed_ms > SLOW_MS and len(run.slow_inputs) < keep:
            run.slow_inputs.append(f"{elapsed_ms:.0f} ms: {repr(value)[:FULL_INPUT_CHARS]}")
        run.first_pass_slowest_ms = max(run.first_pass_slowest_ms, elapsed_ms)
        heapq.heappush(slowest, (elapsed_ms, run.inputs, value))  # inputs: a unique tie-break
        if len(slowest) > RETIMED:
            heapq.heappop(slowest)

    slowest: list[tuple[float, int, object]] = []
    one_input()
    # On a shared machine one slow call is often the scheduler, not the input: the slowest
    # few inputs are timed again, best of three, and the worst of those is reported.
    for _, _, value in slowest:
        best = min(_time_ms(target, value) for _ in range(3))
        if best > run.slowest_ms:
            run.slowest_ms, run.slowest_input = best, target.describe(value)
    run.seconds = time.perf_counter() - started
    return run


def _time_ms(target, value) -> float:
    began = time.perf_counter()
    with contextlib.suppress(Exception):
        target.check(value)
    return (time.perf_counter() - began) * 1000


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=10_000, help="inputs per target")
    parser.add_argument("--seed", type=int, default=0, help="hypothesis seed (reproducible)")
    parser.add_argument("--targets", default="", help="comma-separated target names (default all)")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    arguments = parser.parse_args(argv)

    targets = load_targets()
    chosen = [name.strip() for name in arguments.targets.split(",") if name.strip()] or list(
        targets
    )
    unknown = [name for name in chosen if name not in targets]
    if unknown:
        parser.error(f"unknown targets {unknown}; known: {', '.join(targets)}")

    console = Console(width=180)
    runs = []
    started = time.perf_counter()
    for name in chosen:
        console.print(f"[dim]{name}: {arguments.examples} inputs...[/]")
        runs.append(run_target(targets[name], arguments.examples, arguments.seed))
    total_seconds = time.perf_counter() - started

    table = Table(title=f"fuzz: {arguments.examples} inputs per target, seed {arguments.seed}")
    for column in ("target", "inputs", "foreign exceptions", "slowest (ms)", "slowest input"):
        # slowest: the 5 slowest inputs of the run timed again (best of 3), the worst of them
        table.add_column(
            column, justify="right" if column in ("inputs", "slowest (ms)") else "left"
        )
    for run in runs:
        foreign = f"[red]{run.foreign}[/]" if run.foreign else "0"
        slowest = run.slowest_input
        slowest = slowest if len(slowest) <= 80 else slowest[:77] + "..."
        table.add_row(run.target, str(run.inputs), foreign, f"{run.slowest_ms:.1f}", slowest)
    console.print(table)
    for run in runs:
        for example in run.examples:
            console.print(
                f"[red]{run.target}[/]: {example.exception} at {example.where}: "
                f"{example.message} <- {example.input}"
            )
    console.print(f"total {total_seconds:.0f} s, {sum(run.foreign for run in runs)} foreign")

    if arguments.out:
        write_json(
            arguments.out,
            {
                "benchmark": "fuzz",
                "examples_per_target": arguments.examples,
                "seed": arguments.seed,
                **provenance("hypothesis", "rosbags"),
                "seconds": total_seconds,
                "targets": [asdict(run) for run in runs],
            },
        )
        console.print(f"wrote {arguments.out}")


if __name__ == "__main__":
    main()
