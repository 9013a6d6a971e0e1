"""The process transport: a pool of worker processes on this machine sharing one map.

The map is in shared memory once (``shared_memory.SharedMap``); each worker maps it
read-only. Per round the master puts the query features into a shared ring once per frame and
sends each busy worker a small message: the round, the ring slot, its tasks. A worker that dies
is reported lost (the round engine re-sends its parts) and restarted in the background; a
round the engine gave up on is skipped by the workers that still hold its tasks.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import socket
import threading
import time
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait

from cloudvslam.backends.shared_memory import (
    QueryReader,
    QueryRef,
    QueryRing,
    SharedMap,
    SharedMapSpec,
    attach_map,
    sweep_stale_files,
)
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import BackendError
from cloudvslam.search.rounds import Answer, RoundKey, TransportEvent, WorkerKey, WorkerLost
from cloudvslam.search.task import TaskSettings
from cloudvslam.types import QueryFeatures, SearchTask, TaskResult

logger = logging.getLogger(__name__)

START_TIMEOUT_S = 120.0
_ABANDONED_KEPT = 256


@dataclass(frozen=True)
class _RingSpec:
    path: str
    slots: int
    slot_bytes: int


def _worker_main(
    connection: Connection,
    map_spec: SharedMapSpec,
    ring_spec: _RingSpec,
    settings: TaskSettings,
    label: str,
) -> None:
    """Entry point of a worker process: map the shared map, then answer search messages."""
    # One thread per worker: the pool is the parallelism; nested threads would oversubscribe.
    os.environ["OMP_NUM_THREADS"] = "1"
    import cv2

    from cloudvslam.search.task import TaskRunner

    cv2.setNumThreads(1)
    try:
        landmark_map, _memory = attach_map(map_spec)
        queries = QueryReader(ring_spec.path, ring_spec.slots, ring_spec.slot_bytes)
        runner = TaskRunner(landmark_map, settings, worker=label, node=socket.gethostname())
    except Exception as error:  # reported to the master, which raises it there
        connection.send(("error", f"{label}: {error}"))
        return
    connection.send(
        (
            "ready",
            {"pid": os.getpid(), "landmarks": len(landmark_map), "kernel": runner.kernel.name},
        )
    )
    inbox = _Inbox(connection)
    while (message := inbox.next_search()) is not None:
        round_key, reference, tasks = message
        query = queries.get(reference) if isinstance(reference, QueryRef) else reference
        results: list[TaskResult] = []
        for task in tasks:
            if inbox.abandoned(round_key):
                break  # the master stopped waiting: the rest would be thrown away
            if query is None:
                results.append(TaskResult(task.part, [], label, error="query slot was reused"))
                continue
            results.append(runner.run(query, task))
        connection.send(("results", round_key, results))


class _Inbox:
    """A worker's view of its pipe: search messages in arrival order, minus abandoned rounds."""

    def __init__(self, connection: Connection) -> None:
        self._connection = connection
        self._searches: list[tuple] = []
        self._abandoned: dict[RoundKey, None] = {}
        self._stopped = False

    def _drain(self, block: bool) -> None:
        try:
            if block and not self._searches:
                self._take(self._connection.recv())
            while not self._stopped and self._connection.poll():
                self._take(self._connection.recv())
        except (EOFError, OSError):
            self._stopped = True

    def _take(self, message: tuple) -> None:
        kind = message[0]
        if kind == "stop":
            self._stopped = True
        elif kind == "abandon":
            self._abandoned[message[1]] = None
            while len(self._abandoned) > _ABANDONED_KEPT:
                del self._abandoned[next(iter(self._abandoned))]
        elif kind == "search":
            self._searches.append(message[1:])

    def next_search(self) -> tuple | None:
        """The oldest search not abandoned; None when the master stopped this worker."""
        while True:
            self._drain(block=True)
            if self._stopped:
                return None
            while self._searches:
                message = self._searches.pop(0)
                if message[0] not in self._abandoned:
                    return message

    def abandoned(self, round_key: RoundKey) -> bool:
        self._drain(block=False)
        return self._stopped or round_key in self._abandoned


@dataclass
class _Worker:
    index: int
    process: multiprocessing.process.BaseProcess
    connection: Connection
    ready: bool = False
    info: dict = field(default_factory=dict)
    restarts: int = 0
    send_lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def label(self) -> str:
        return f"process-{self.index}"


class ProcessTransport:
    """A pool of ``workers`` processes holding one shared copy of the map.

    Args:
        landmark_map: The map (copied once into shared memory).
        task_settings: Matching and verification settings.
        workers: Number of processes.
        start_timeout_s: How long to wait for the workers at start.

    Raises:
        BackendError: If the workers cannot start.
    """

    name = "process"

    def __init__(
        self,
        landmark_map: LandmarkMap,
        task_settings: TaskSettings,
        workers: int,
        start_timeout_s: float = START_TIMEOUT_S,
    ) -> None:
        if workers < 1:
            raise BackendError(f"the process backend needs at least one worker, got {workers}")
        self._task_settings = task_settings
        self._context = multiprocessing.get_context("spawn")
        self._workers: list[_Worker] = []
        self._events: list[TransportEvent] = []
        self._receive_lock = threading.Lock()
        self._map: SharedMap | None = None
        self._ring: QueryRing | None = None
        sweep_stale_files()
        try:
            self._map = SharedMap(landmark_map)
            self._ring = QueryRing()
            self._ring_spec = _RingSpec(
                str(self._ring.path), self._ring.slots, self._ring.slot_bytes
            )
            self._workers = [self._spawn(index) for index in range(workers)]
            for worker in self._workers:
                self._await_ready(worker, start_timeout_s)
        except BaseException:
            self.close()
            raise

    def workers(self) -> list[WorkerKey]:
        return [worker.index for worker in self._workers if worker.ready]

    def send(
        self, round_key: RoundKey, query: QueryFeatures, work: Mapping[WorkerKey, list[SearchTask]]
    ) -> None:
        assert self._ring is not None
        reference: QueryRef | QueryFeatures = self._ring.put(query) or query
        for index, tasks in work.items():
            worker = self._workers[int(index)]
            try:
                with worker.send_lock:
                    worker.connection.send(("search", round_key, reference, tasks))
            except (OSError, ValueError) as error:
                with self._receive_lock:
                    self._events.append(WorkerLost(index, f"cannot send ({error})"))

    def poll(self, timeout_s: float) -> list[TransportEvent]:
        with self._receive_lock:
            if not self._events:
                self._collect(timeout_s)
            events, self._events = self._events, []
        return events

    def wait_for_workers(self, timeout_s: float) -> list[WorkerKey]:
        give_up = time.perf_counter() + timeout_s
        while not self.workers():
            remaining = give_up - time.perf_counter()
            if remaining <= 0:
                break
            with self._receive_lock:
                self._collect(min(remaining, 0.1))
        return self.workers()

    def abandon(self, round_key: RoundKey, workers: Collection[WorkerKey]) -> None:
        for index in workers:
            worker = self._workers[int(index)]
            with contextlib.suppress(OSError, ValueError), worker.send_lock:
                worker.connection.send(("abandon", round_key))

    def _collect(self, timeout_s: float) -> None:
        """Receive what the workers sent within ``timeout_s`` (receive lock held)."""
        by_connection = {id(worker.connection): worker for worker in self._workers}
        connections = [worker.connection for worker in self._workers]
        for connection in wait(connections, timeout=timeout_s):
            worker = by_connection[id(connection)]
            try:
                message = worker.connection.recv()
            except (EOFError, OSError):
                self._events.append(
                    WorkerLost(worker.index, f"exited (exit code {worker.process.exitcode})")
                )
                self._restart(worker)
                continue
            if message[0] == "results":
                self._events.append(Answer(message[1], worker.index, message[2]))
            elif message[0] == "ready":
                worker.ready, worker.info = True, message[1]
                logger.info("%s is up (pid %s)", worker.label, message[1].get("pid"))
            elif message[0] == "error":
                logger.error("%s could not start: %s", worker.label, message[1])

    def kill_worker(self, index: int) -> None:
        """Kill one worker process (for fault-injection tests and demos)."""
        self._workers[index].process.kill()

    def describe(self) -> dict:
        return {
            "backend": self.name,
            "shared_map_bytes": self._map.nbytes if self._map else 0,
            "workers": [
                {
                    "worker": worker.label,
                    "node": socket.gethostname(),
                    "pid": worker.info.get("pid"),
                    "alive": worker.process.is_alive(),
                    "ready": worker.ready,
                    "landmarks": worker.info.get("landmarks"),
                    "kernel": worker.info.get("kernel"),
                    "restarts": worker.restarts,
                }
                for worker in self._workers
            ],
        }

    def close(self) -> None:
        for worker in self._workers:
            with contextlib.suppress(OSError, ValueError):
                worker.connection.send(("stop",))
        for worker in self._workers:
            worker.process.join(timeout=5)
            if worker.process.is_alive():
                worker.process.kill()
                worker.process.join(timeout=5)
            worker.connection.close()
        self._workers = []
        for shared in (self._ring, self._map):
            if shared is not None:
                shared.close()
        self._ring = self._map = None

    def _spawn(self, index: int) -> _Worker:
        assert self._map is not None
        parent, child = self._context.Pipe(duplex=True)
        process = self._context.Process(
            target=_worker_main,
            args=(child, self._map.spec, self._ring_spec, self._task_settings, f"process-{index}"),
            name=f"cloudvslam-process-{index}",
            daemon=True,
        )
        process.start()
        child.close()
        return _Worker(index, process, parent)

    def _await_ready(self, worker: _Worker, timeout_s: float) -> None:
        if not worker.connection.poll(timeout_s):
            raise BackendError(f"{worker.label} did not start within {timeout_s:.0f} s")
        try:
            kind, payload = worker.connection.recv()
        except (EOFError, OSError):
            raise BackendError(
                f"{worker.label} exited while starting (exit code {worker.process.exitcode})"
            ) from None
        if kind == "error":
            raise BackendError(payload)
        worker.ready, worker.info = True, payload

    def _restart(self, dead: _Worker) -> None:
        logger.warning("%s died (exit code %s); restarting it", dead.label, dead.process.exitcode)
        dead.connection.close()
        dead.process.join(timeout=1)
        replacement = self._spawn(dead.index)
        replacement.restarts = dead.restarts + 1
        self._workers[self._workers.index(dead)] = replacement
