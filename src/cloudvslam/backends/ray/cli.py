"""``cloudvslam cluster ...``: the Ray cluster the ray backend runs on.

Mounted by the main CLI as ``app.add_typer(ray.cli.app, name="cluster")``; Ray is imported
inside the commands only.
"""

from __future__ import annotations

import json
from typing import Annotated, Literal

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(help="Inspect the Ray cluster of the ray backend.", no_args_is_help=True)
console = Console()


@app.callback()
def _cluster() -> None:
    """The Ray cluster the ray backend runs on (see docs/cluster.md)."""


def _mib(value: float | None) -> str:
    return "-" if value is None else f"{value / 2**20:.0f}"


def _ms(stats: dict) -> str:
    p50, p95 = stats.get("p50"), stats.get("p95")
    if p50 is None:
        return "-"
    return f"{p50:.1f} / {p95:.1f}"


@app.command()
def status(
    address: Annotated[
        str,
        typer.Option(
            help="Cluster address: auto (a cluster on this machine), HOST:PORT or ray://HOST:10001."
        ),
    ] = "auto",
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of tables.")] = False,
    timeout: Annotated[float, typer.Option(help="Seconds to wait for each worker's answer.")] = 5.0,
) -> None:
    """Nodes, cloudvslam workers, what each holds, and recent latency per worker."""
    from cloudvslam.backends.ray.status import collect_status, print_whole_table

    cluster = collect_status(address, timeout)
    if as_json:
        console.print_json(json.dumps(cluster.to_dict(), default=str))
        return

    nodes = Table(title=f"Ray nodes at {cluster.address}")
    for column in ("node", "ip", "alive", "CPUs", "memory MiB", "object store MiB", "resources"):
        nodes.add_column(column, justify="right" if "MiB" in column or column == "CPUs" else "left")
    nodes.add_column("workers", justify="right")
    for node in cluster.nodes:
        nodes.add_row(
            node.node_id[:8] + (" (head)" if node.head else ""),
            node.ip,
            "yes" if node.alive else "[red]dead[/]",
            f"{node.cpus:g}",
            _mib(node.memory_bytes),
            _mib(node.object_store_bytes),
            ", ".join(f"{key}={value:g}" for key, value in node.custom_resources.items()) or "-",
            str(node.workers),
        )
    print_whole_table(console, nodes)

    if not cluster.workers:
        console.print("no cloudvslam workers are running on this cluster")
        return
    workers = Table(title="cloudvslam search actors, one per node (latency over their last tasks)")
    columns: tuple[tuple[str, Literal["left", "right"]], ...] = (
        ("run", "left"),
        ("actor on", "left"),
        ("threads", "right"),
        ("landmarks", "right"),
        ("map MiB", "right"),
        ("kernel", "left"),
        ("tasks", "right"),
        ("task ms p50/p95", "right"),
        ("call ms p50/p95", "right"),
        ("RSS/USS MiB", "right"),
        ("restarts", "right"),
    )
    for column, justify in columns:
        workers.add_column(column, justify=justify)
    sources: dict[str, str] = {}
    for worker in cluster.workers:
        if not worker.answered:
            workers.add_row(worker.run, worker.name, f"[red]{worker.error}[/]", *["-"] * 8)
            continue
        sources[worker.run] = worker.map_source
        memory = worker.memory
        workers.add_row(
            worker.run,
            worker.node_ip,
            str(worker.threads),
            str(worker.landmarks),
            _mib(worker.bytes) + (" shared" if worker.shared_map else ""),
            worker.kernel,
            str(worker.tasks_served),
            _ms(worker.task_ms),
            _ms(worker.call_ms),
            f"{_mib(memory.get('rss'))}/{_mib(memory.get('uss'))}" if memory else "-",
            str(worker.generation),
        )
    print_whole_table(console, workers)
    for run, source in sorted(sources.items()):
        console.print(f"run {run}: map from {source}")
    for service in cluster.feature_services:
        console.print(f"feature extraction service: {service}")


if __name__ == "__main__":  # `python -m cloudvslam.backends.ray.cli status`, before it is mounted
    app()
