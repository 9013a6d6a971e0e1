"""The process transport: a pool of worker processes on this machine sharing one map.

The map is in shared memory once (``shared_memory.SharedMap``); each worker maps it
read-only. Per round the master puts the query features into a shared ring once per frame and
sends each busy worker a small message: the round, the ring slot, its tasks. A worker that dies
is reported lost (the round engine re-sends its parts) and restarted in the background; a
round the engine gave up on is skipped by the workers that still hold its tasks.

A worker can also hang without dying (stopped by SIGSTOP, wedged in a call): its pipe stays
open, so nothing reports it, and a round whose parts it owns would wait for it forever when the
round has no deadline (offline runs). Every worker therefore bumps a heartbeat counter in
shared memory from a thread of its own; a watchdog thread in the master kills a worker whose
counter has not moved for ``hung_after_s`` (SIGKILL, then reaps it), reports it lost so that
its parts are re-sent, and starts a new process in its slot.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing
import os
import signal
import socket
import threading
import time
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait

from cloudvslam.backends.shared_memory import (
    HeartbeatBoard,
    HeartbeatWriter,
    QueryReader,
    QueryRef,
    QueryRing,
    SharedMap,
    SharedMapSpec,
    attach_map,
    sweep_stale_files,
)
from cloudvslam.config import BackendSettings
from cloudvslam.database.interrupts import sigint_ignored_by_children
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import BackendError
from cloudvslam.search.rounds import Answer, RoundKey, TransportEvent, WorkerKey, WorkerLost
from cloudvslam.search.task import TaskSettings
from cloudvslam.types import QueryFeatures, SearchTask, TaskResult

logger = logging.getLogger(__name__)

START_TIMEOUT_S = 120.0
# A worker whose heartbeat has not moved for this long is hung: far longer than a heartbeat
# thread waits for the CPU on a loaded machine, short enough that a round owned by a stopped
# worker waits seconds, not forever. Busy workers keep beating (the beat is a thread of its own).
_BEATS_PER_HUNG_AFTER = 10  # heartbeats (and watchdog checks) within one ``hung_after_s``
_ABANDONED_KEPT = 256


@dataclass(frozen=True)
class _RingSpec:
    path: str
    slots: int
    slot_bytes: int


@dataclass(frozen=True)
class _HeartbeatSpec:
    path: str
    slot: int
    interval_s: float


def _start_heartbeat(spec: _HeartbeatSpec) -> None:
    """Bump this worker's counter every ``interval_s`` from a daemon thread, however busy the
    worker's main thread is; the counter stops only when the whole process does."""
    writer = HeartbeatWriter(spec.path, spec.slot)

    def beat_forever() -> None:
        while True:
            writer.beat()
            time.sleep(spec.interval_s)

    threading.Thread(target=beat_forever, name="cloudvslam-heartbeat", daemon=True).start()


def _worker_main(
    connection: Connection,
    map_spec: SharedMapSpec,
    ring_spec: _RingSpec,
    heartbeat: _HeartbeatSpec,
    settings: TaskSettings,
    label: str,
) -> None:
    """Entry point of a worker process: map the shared map, then answer search messages."""
    # Ctrl-C at a terminal reaches the whole group; the master stops its workers (a worker
    # respawned by the watchdog thread, which cannot set handlers, did not inherit SIG_IGN).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # One thread per worker: the pool is the parallelism; nested threads would oversubscribe.
    os.environ["OMP_NUM_THREADS"] = "1"
    import cv2

    from cloudvslam.search.task import TaskRunner

    cv2.setNumThreads(1)
    try:
        landmark_map, _memory = attach_map(map_spec)
        queries = QueryReader(ring_spec.path, ring_spec.slots, ring_spec.slot_bytes)
        runner = TaskRunner(landmark_map, settings, worker=label, node=socket.gethostname())
        _start_heartbeat(heartbeat)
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


@dataclass(eq=False)
class _Worker:
    index: int
    process: multiprocessing.process.BaseProcess
    connection: Connection
    ready: bool = False
    info: dict = field(default_factory=dict)
    restarts: int = 0
    send_lock: threading.Lock = field(default_factory=threading.Lock)
    beat_seen: tuple[int, float] | None = None  # the watchdog's last counter, and since when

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
        hung_after_s: A worker whose heartbeat stops this long is killed and replaced.

    Raises:
        BackendError: If the workers cannot start, or ``hung_after_s`` is not a positive
            number of seconds.
    """

    name = "process"

    def __init__(
        self,
        landmark_map: LandmarkMap,
        task_settings: TaskSettings,
        workers: int,
        start_timeout_s: float = START_TIMEOUT_S,
        hung_after_s: float = BackendSettings().hung_after_s,  # its one home: the settings
    ) -> None:
        if workers < 1:
            raise BackendError(f"the process backend needs at least one worker, got {workers}")
        if not (math.isfinite(hung_after_s) and hung_after_s > 0):
            raise BackendError(
                f"the process backend's hung_after_s must be a positive number of seconds, "
                f"got {hung_after_s}"
            )
        self._hung_after_s = hung_after_s
        self._beat_interval_s = hung_after_s / _BEATS_PER_HUNG_AFTER
        self._stopping = threading.Event()
        self._watchdog: threading.Thread | None = None
        self._beats: HeartbeatBoard | None = None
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
            self._beats = HeartbeatBoard(workers)
            self._workers = [self._spawn(index) for index in range(workers)]
            for worker in self._workers:
                self._await_ready(worker, start_timeout_s)
            self._watchdog = threading.Thread(
                target=self._watch, name="cloudvslam-process-watchdog", daemon=True
            )
            self._watchdog.start()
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

    def wait_for_workers(self, timeout_s: float, count: int = 1) -> list[WorkerKey]:
        """Wait (at most ``timeout_s``) until ``count`` workers are usable (restarted ones
        become usable here or in ``poll``); return the usable ones."""
        give_up = time.perf_counter() + timeout_s
        while len(self.workers()) < count:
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
                logger.warning(
                    "%s died (exit code %s); restarting it", worker.label, worker.process.exitcode
                )
                self._replace(worker)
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
        self._stopping.set()
        if self._watchdog is not None:
            self._watchdog.join()
            self._watchdog = None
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
        for shared in (self._ring, self._map, self._beats):
            if shared is not None:
                shared.close()
        self._ring = self._map = self._beats = None

    def _spawn(self, index: int) -> _Worker:
        assert self._map is not None and self._beats is not None
        parent, child = self._context.Pipe(duplex=True)
        heartbeat = _HeartbeatSpec(str(self._beats.path), index, self._beat_interval_s)
        process = self._context.Process(
            target=_worker_main,
            args=(
                child,
                self._map.spec,
                self._ring_spec,
                heartbeat,
                self._task_settings,
                f"process-{index}",
            ),
            name=f"cloudvslam-process-{index}",
            daemon=True,
        )
        with sigint_ignored_by_children():  # Ctrl-C is the master's; workers leave with it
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

    def _replace(self, dead: _Worker) -> None:
        """Reap a dead worker and start a new process in its slot (receive lock held)."""
        with dead.send_lock:  # a send blocked on the dead pipe has failed by now
            dead.connection.close()
        dead.process.join(timeout=5)
        replacement = self._spawn(dead.index)
        replacement.restarts = dead.restarts + 1
        self._workers[self._workers.index(dead)] = replacement

    def _watch(self) -> None:
        """The watchdog thread: kill and replace workers whose heartbeat stopped."""
        previous = time.monotonic()
        while not self._stopping.wait(self._beat_interval_s):
            now = time.monotonic()
            # If this thread itself did not run for a while (the machine was suspended or
            # overloaded), silence since then proves nothing: start counting anew.
            starved = now - previous > self._hung_after_s / 2
            previous = now
            for worker in list(self._workers):
                silent_s = self._silence(worker, now, restart_count=starved)
                if silent_s > self._hung_after_s:
                    self._replace_hung(worker, silent_s)

    def _silence(self, worker: _Worker, now: float, restart_count: bool) -> float:
        """How long a ready worker's heartbeat has not moved (0 for one still starting)."""
        if not worker.ready or self._beats is None:
            return 0.0
        count = self._beats.count(worker.index)
        if restart_count or worker.beat_seen is None or worker.beat_seen[0] != count:
            worker.beat_seen = (count, now)
            return 0.0
        return now - worker.beat_seen[1]

    def _replace_hung(self, worker: _Worker, silent_s: float) -> None:
        with self._receive_lock:
            if not any(current is worker for current in self._workers):
                return  # already replaced (it died meanwhile) or the pool is closing
            logger.warning(
                "%s (pid %s) hung: no heartbeat for %.1f s; killed it and started a new process",
                worker.label,
                worker.process.pid,
                silent_s,
            )
            worker.process.kill()  # SIGKILL ends a stopped process too
            self._events.append(
                WorkerLost(worker.index, f"hung (no heartbeat for {silent_s:.1f} s), killed")
            )
            self._replace(worker)
