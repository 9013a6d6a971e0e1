"""Connecting to Ray, and what the cluster backend needs to know about its nodes.

Everything cloudvslam puts on a cluster lives in one Ray namespace (``cloudvslam``) under
named actors, so that another process (``cloudvslam cluster status``) can find the workers of a
running localization and ask them how they are doing.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
from dataclasses import dataclass
from typing import Any

from cloudvslam.backends.ray import private_network
from cloudvslam.errors import BackendError, ConfigError

logger = logging.getLogger(__name__)

NAMESPACE = "cloudvslam"
ACTOR_PREFIX = "cloudvslam"  # named actors: cloudvslam-<run>-node-<node id>-g<generation>
REACH_TIMEOUT_S = 5.0
# The node address of a local Ray. Not 127.0.0.1 on Linux: Ray "resolves" that one to the
# machine's outward address by probing a route to 8.8.8.8:53 (and would advertise what it
# finds); any other loopback address it takes as given, so the node stays on loopback. (Only
# Linux answers on all of 127.0.0.0/8; elsewhere Ray keeps 127.0.0.1 without probing.)
LOCAL_ADDRESS = "127.0.0.2" if sys.platform.startswith("linux") else "127.0.0.1"
# Every Ray process started from here (GCS, raylet, workers inherit this process's
# environment) is told not to collect or send usage statistics.
NO_USAGE_STATS = {"RAY_USAGE_STATS_ENABLED": "0"}

# Ray's client threads (gRPC) start with the first ``ray.init`` of a process and stay, in the
# network namespace they started in: a later local Ray in a private namespace would be out of
# their reach, so only the first connection of a process may use one.
_initialized_before = False


@dataclass
class RayConnection:
    """How this process is attached to Ray, so that closing undoes exactly what opening did.

    Attributes:
        address: The address asked for; None for a Ray started here.
        started_local: This process started a local single-node Ray (stopped on disconnect).
        owns_connection: This process called ``ray.init`` (and so calls ``ray.shutdown``).
    """

    address: str | None
    started_local: bool
    owns_connection: bool

    def disconnect(self) -> None:
        """Leave the cluster; a local Ray started by ``connect`` stops with it."""
        import ray

        if self.owns_connection and ray.is_initialized():
            ray.shutdown()
        self.owns_connection = False


def connect(
    address: str | None, num_cpus: int | None = None, runtime_env: dict | None = None
) -> RayConnection:
    """Attach this process to Ray.

    Args:
        address: None starts a local Ray on this machine, listening on loopback only
            (``num_cpus`` logical CPUs, default all, no dashboard); ``auto`` finds a running
            cluster on this machine; ``HOST:PORT`` is the head's GCS address;
            ``ray://HOST:10001`` goes through the Ray Client (needs ``ray[client]``). A process
            already attached (``ray.init`` called by the caller) is reused as it is.

    Raises:
        ConfigError: For a ``ray://`` address without the Ray Client installed.
        BackendError: If the cluster cannot be reached or refuses the connection.
    """
    import ray

    if ray.is_initialized():
        logger.info("reusing this process's Ray connection (address %s ignored)", address)
        return RayConnection(address, started_local=False, owns_connection=False)
    if address and address.startswith("ray://"):
        try:
            import grpc  # noqa: F401  (the Ray Client runs over gRPC)
        except ImportError:
            raise ConfigError(
                f"{address}: ray:// addresses go through the Ray Client, which is not installed; "
                "pip install 'ray[client]', or use the head's HOST:PORT from a cluster node"
            ) from None
    if address and address not in ("auto", "local") and not address.startswith("ray://"):
        check_reachable(address)
    options: dict[str, Any] = {
        "namespace": NAMESPACE,
        "runtime_env": runtime_env,
        "logging_level": logging.WARNING,
        "log_to_driver": False,
    }
    global _initialized_before
    os.environ.update(NO_USAGE_STATS)
    try:
        if address is None:
            _start_local(num_cpus, options)
        else:
            _initialized_before = True
            ray.init(address=address, **options)
    except ray.exceptions.AuthenticationError as error:
        raise BackendError(
            f"Ray cluster at {address} refused the connection: {error}. Put the cluster's token "
            "in ~/.ray/auth_token or RAY_AUTH_TOKEN (see docs/cluster.md)"
        ) from None
    except (ConnectionError, TimeoutError, RuntimeError, ValueError) as error:
        target = address or "a local Ray"
        raise BackendError(f"cannot connect to {target}: {error}") from None
    logger.info("connected to Ray at %s", address or "a new local instance")
    return RayConnection(address, address is None, owns_connection=True)


def _start_local(num_cpus: int | None, options: dict[str, Any]) -> None:
    """Start a Ray serving only this process: in a network namespace of its own where this
    process may make one (Ray's servers listen on every interface), else with a warning."""
    import ray

    global _initialized_before
    network = None if _initialized_before else private_network.enter()
    _initialized_before = True
    if network is None:
        logger.warning(
            "the local Ray listens on every interface of this machine (Ray offers no "
            "loopback-only option; run as root for a private network namespace, or "
            "see docs/cluster.md); its token authenticates clients"
        )
    try:
        ray.init(
            address="local",
            num_cpus=num_cpus or os.cpu_count(),
            include_dashboard=False,
            _node_ip_address=LOCAL_ADDRESS,
            **options,
        )
    finally:
        # Ray's processes and its client threads, started by ``ray.init``, stay in the private
        # namespace; this thread goes back, so that what it opens later (the TCP server of
        # ``serve``, the threads it starts) is in the machine's namespace, reachable by robots.
        if network is not None:
            network.leave()


def check_reachable(address: str, timeout_s: float = REACH_TIMEOUT_S) -> None:
    """Fail fast on a GCS address nobody answers at (``ray.init`` would retry for minutes).

    Raises:
        ConfigError: If the address is not HOST:PORT.
        BackendError: If nothing accepts a TCP connection there, or what does is not a Ray head.
    """
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(
            f"{address}: not a Ray address; expected auto, HOST:PORT or ray://HOST:10001"
        )
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s) as probe:
            # A Ray head's GCS is a gRPC server: it answers HTTP/2's connection preface with a
            # SETTINGS frame (type 4, RFC 9113 section 3.4). Anything else is not a Ray head,
            # and ray.init would retry against it for minutes.
            probe.sendall(_HTTP2_PREFACE + _HTTP2_EMPTY_SETTINGS)
            probe.settimeout(timeout_s)
            answer = probe.recv(9)
    except TimeoutError:
        raise BackendError(
            f"{address} accepts connections but does not answer as a Ray cluster within "
            f"{timeout_s:.0f} s; is it the head's GCS port (see docs/cluster.md)?"
        ) from None
    except OSError as error:
        raise BackendError(
            f"cannot connect to the Ray cluster at {address}: {error.strerror or error}; is "
            "`ray start --head` running there, and is the port open (see docs/cluster.md)?"
        ) from None
    if len(answer) < 4 or answer[3] != _HTTP2_SETTINGS:
        raise BackendError(
            f"{address} answers, but not as a Ray cluster (no gRPC); is it the head's GCS "
            "port (6379 by default)?"
        )


_HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
_HTTP2_EMPTY_SETTINGS = b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"
_HTTP2_SETTINGS = 0x04


@dataclass(frozen=True)
class NodeInfo:
    """One node of the cluster, as the GCS sees it.

    Attributes:
        node_id: Ray's hex node id.
        ip: The node's address.
        alive: False once the GCS has declared the node dead.
        is_head: Whether it runs the GCS.
        resources: Total resources (CPU, memory, object_store_memory, custom ones).
    """

    node_id: str
    ip: str
    alive: bool
    is_head: bool
    resources: dict

    @property
    def label(self) -> str:
        """Short name for logs: the IP, which is what operators know their VMs by."""
        return self.ip


def list_nodes() -> list[NodeInfo]:
    """Every node the GCS knows, alive or dead, head first, then by IP."""
    import ray

    nodes = [
        NodeInfo(
            node_id=node["NodeID"],
            ip=node["NodeManagerAddress"],
            alive=bool(node["Alive"]),
            is_head="node:__internal_head__" in node.get("Resources", {}),
            resources=dict(node.get("Resources", {})),
        )
        for node in ray.nodes()
    ]
    return sorted(nodes, key=lambda node: (not node.is_head, node.ip, node.node_id))


def eligible_nodes(node_resource: str | None = None) -> list[NodeInfo]:
    """Alive nodes that may hold workers: those offering ``node_resource`` if it is given,
    else every node with a CPU (a robot that joined with ``--num-cpus=0`` gets no workers)."""
    return [
        node
        for node in list_nodes()
        if node.alive
        and (
            node.resources.get(node_resource, 0) > 0
            if node_resource
            else node.resources.get("CPU", 0) > 0
        )
    ]
