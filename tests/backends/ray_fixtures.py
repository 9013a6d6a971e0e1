"""A real multi-node Ray cluster on loopback addresses for the Ray backend tests.

The head (127.0.0.2) and a second node (127.0.0.3, with a resource ``node2`` of its own) are
``ray start`` processes, so placement over nodes, a killed worker and a lost node are the real
thing. Every process they start is ended after the tests, failed or not; only this cluster's
processes are touched (its nodes run in sessions of their own), never another Ray here.

Test modules import what they need from here (``from ray_fixtures import ...``).
"""

from __future__ import annotations

import os
import secrets

import pytest
from testing.requirements import skip_or_fail

# One token for the whole test session: Ray's client caches the token it first read.
SESSION_TOKEN = secrets.token_hex(16)


def require_ray() -> None:
    """Skip the calling test module when Ray is not importable; under CI=true, fail instead
    (as tests/conftest.py's ``skip_or_fail`` does for data and system parts)."""
    try:
        import ray  # noqa: F401
    except ImportError as error:
        reason = f"ray is not importable ({error}); pip install 'cloudvslam[ray]'"
        skip_or_fail(reason)


@pytest.fixture(scope="module")
def ray_cluster():
    """A head node and one more node, 1 CPU each; the token is in RAY_AUTH_TOKEN meanwhile."""
    from testing.ray_cluster import LoopbackCluster

    saved = {key: os.environ.get(key) for key in ("RAY_AUTH_TOKEN", "RAY_ADDRESS")}
    os.environ.pop("RAY_ADDRESS", None)
    os.environ["RAY_AUTH_TOKEN"] = SESSION_TOKEN
    cluster = LoopbackCluster(token=SESSION_TOKEN)
    try:
        cluster.start(num_cpus=1, resources={"head_node": 1})
        cluster.add_node(num_cpus=1, resources={"node2": 1})
        yield cluster
    finally:
        _disconnect()
        cluster.stop()
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    leftover = cluster.leftover_processes()
    assert not leftover, f"Ray processes left running: {leftover}"


def _disconnect() -> None:
    import ray

    if ray.is_initialized():
        ray.shutdown()


def listening_processes(pids: set[int]) -> dict[str, set[str]]:
    """Addresses that processes ``pids`` listen on in the machine's network namespace
    (init's), by process name."""
    inodes: dict[str, str] = {}
    for table in ("/proc/1/net/tcp", "/proc/1/net/tcp6"):
        with open(table) as lines:
            next(lines)
            for line in lines:
                fields = line.split()
                if fields[3] == "0A":  # LISTEN
                    inodes[fields[9]] = fields[1]
    found: dict[str, set[str]] = {}
    for pid in pids:
        try:
            with open(f"/proc/{pid}/comm") as comm:
                name = comm.read().strip()
            for fd in os.listdir(f"/proc/{pid}/fd"):
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
                if target.startswith("socket:[") and target[8:-1] in inodes:
                    found.setdefault(name, set()).add(inodes[target[8:-1]])
        except OSError:
            continue
    return found


def descendants(root: int) -> set[int]:
    """``root`` and every process below it."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as stat:
                    parent = int(stat.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(parent, []).append(int(entry))
    found, todo = set(), [root]
    while todo:
        pid = todo.pop()
        found.add(pid)
        todo.extend(children.get(pid, []))
    return found
