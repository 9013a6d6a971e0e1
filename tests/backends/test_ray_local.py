"""A local Ray started by the backend (as ``localize`` and ``serve --backend ray`` start it):
it answers, stays out of the machine's network, asks nobody for an outside address, collects no
usage statistics, and leaves the thread that started it in the machine's network namespace, so
that a TCP server opened there afterwards (``serve``'s) is reachable by robots.

The local Ray runs in a process of its own: the private namespace is for a process's first Ray
(its gRPC threads stay in the namespace they started in), and this test process may have used
Ray before.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest
from ray_fixtures import SESSION_TOKEN, descendants, listening_processes, require_ray

require_ray()

REPORT_PREFIX = "report "
_LOCAL_RAY_THEN_SERVE = """
import json, os, socket, sys
import numpy as np
from cloudvslam.assembly import task_settings_of
from cloudvslam.backends.base import SearchBackend
from cloudvslam.backends.inline import inline_backend
from cloudvslam.backends.ray.transport import RayTransport
from cloudvslam.config import LocalizationConfig
from cloudvslam.database import LandmarkMap
from cloudvslam.types import Camera, Features, Landmark, QueryFeatures, SearchTask

camera = Camera(64, 48, 50.0, 50.0, 32.0, 24.0)
rng = np.random.default_rng(0)
features = Features(
    rng.uniform(0, 60, (50, 2)).astype(np.float32), rng.integers(0, 256, (50, 32), dtype=np.uint8)
)
landmarks = LandmarkMap.from_landmarks([Landmark(0, 0, np.eye(4), camera, features)])
settings = task_settings_of(LocalizationConfig())
query, tasks = QueryFeatures(0, 0, camera, features), [SearchTask(0, (0,))]

def answered(backend):
    return [(c.landmark_id, c.inliers, c.matches) for r in backend.search(query, tasks).results
            for c in r.candidates]

before = os.readlink("/proc/thread-self/ns/net")
backend = SearchBackend(RayTransport("in-memory", settings, 1, landmark_map=landmarks))
after = os.readlink("/proc/thread-self/ns/net")
report = {"before": before, "after": after, "ray": answered(backend),
          "inline": answered(inline_backend(landmarks, settings))}
server = socket.create_server(("127.0.0.1", 0))  # on this thread, as `serve` opens its server
report["port"] = server.getsockname()[1]
print("report " + json.dumps(report), flush=True)
server.settimeout(60)
try:
    connection, _ = server.accept()
    connection.sendall(b"hello")
    connection.close()
except TimeoutError:
    pass
sys.stdin.readline()
backend.close()
"""


@pytest.fixture(scope="module")
def local_ray(tmp_path_factory):
    """The child process with its local Ray up: (child, its report, what it printed before
    the report on stdout, the file of its stderr)."""
    output = tmp_path_factory.mktemp("local_ray") / "output.txt"
    with open(output, "w") as sink:
        child = subprocess.Popen(
            [sys.executable, "-c", _LOCAL_RAY_THEN_SERVE],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=sink,
            text=True,
            env={**os.environ, "RAY_AUTH_TOKEN": SESSION_TOKEN},
        )
    try:
        lines = []
        while not (line := child.stdout.readline()).startswith(REPORT_PREFIX):
            assert line, "the child ended before reporting:\n" + output.read_text()
            lines.append(line)
        yield child, json.loads(line[len(REPORT_PREFIX) :]), "".join(lines), output
        child.stdin.write("stop\n")
        child.stdin.flush()
        assert child.wait(timeout=120) == 0
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()


def test_a_server_opened_after_a_local_ray_is_reachable_from_the_machine(local_ray):
    _, report, _, _ = local_ray
    assert report["ray"] == report["inline"] and report["ray"]  # Ray answers from this thread
    assert report["after"] == report["before"]  # the thread is back in its namespace
    with socket.create_connection(("127.0.0.1", report["port"]), timeout=30) as robot:
        robot.settimeout(30)
        assert robot.recv(5) == b"hello"


def test_a_local_ray_listens_on_nothing_outside(local_ray):
    """None of the local Ray's servers listens in the machine's network namespace (Ray itself
    binds every interface); only the server the child opened afterwards does."""
    if os.geteuid() != 0:
        pytest.skip("a private network namespace needs root (the backend warns instead)")
    child, report, _, _ = local_ray
    processes = descendants(child.pid)
    names = set()
    for pid in processes:
        with open(f"/proc/{pid}/comm") as comm:
            names.add(comm.read().strip())
    assert {"gcs_server", "raylet"} <= names  # the local Ray is up, below the child
    with open(f"/proc/{child.pid}/comm") as comm:
        child_name = comm.read().strip()
    loopback_port = f"0100007F:{report['port']:04X}"  # 127.0.0.1 in /proc/net/tcp
    assert listening_processes(processes) == {child_name: {loopback_port}}


def test_a_local_ray_probes_no_outside_address_and_collects_no_usage_stats(local_ray):
    _, _, stdout, stderr = local_ray
    printed = stdout + stderr.read_text(errors="replace")
    assert "external connectivity" not in printed  # Ray's probe of 8.8.8.8:53
    assert "usage stats" not in printed.lower()
