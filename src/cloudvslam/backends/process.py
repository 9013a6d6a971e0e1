"""The process backend: a pool of worker processes on this machine, each holding the map.

Each worker loads the database once at start. Per round the master sends every busy worker
the query once with its list of tasks and gathers the answers; a worker that dies has its
tasks re-sent to a live worker (counted as retries) and is restarted in the background.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path

from cloudvslam.backends.base import SearchRound
from cloudvslam.config import BackendSettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import BackendError
from cloudvslam.search.task import TaskSettings
from cloudvslam.types import QueryFeatures, SearchTask, TaskResult

logger = logging.getLogger(__name__)

_START_TIMEOUT_S = 120.0


def _worker_main(
    connection: Connection, database_path: str, settings: TaskSettings, label: str
) -> None:
    """Entry point of a worker process: load the map, then answer search messages."""
    # One thread per worker: the pool is the parallelism; nested threads would oversubscribe.
    os.environ["OMP_NUM_THREADS"] = "1"
    import cv2

    from cloudvslam.search.task import TaskRunner

    cv2.setNumThreads(1)
    try:
        landmark_map = LandmarkMap.load(Path(database_path))
        runner = TaskRunner(landmark_map, settings, worker=label, node=socket.gethostname())
    except Exception as error:  # reported to the master, which raises it there
        connection.send(("error", f"{label}: {error}"))
        return
    connection.send(
        (
            "ready",
            {
                "pid": os.getpid(),
                "landmarks": len(landmark_map),
                "bytes": landmark_map.nbytes(),
                "kernel": runner.kernel.name,
            },
        )
    )
    inbox = _Inbox(connection)
    while (work := inbox.next_round()) is not None:
        round_id, query, tasks = work
        results = []
        for task in tasks:
            if inbox.superseded(round_id):
                break  # the master gave up on this round: the rest would be thrown away
            results.append(runner.run(query, task))
            tasks.extend(inbox.more_tasks(round_id))
        connection.send(("results", round_id, results))


class _Inbox:
    """The worker's view of its pipe: rounds arrive in order; a newer round means the master
    gave up on the current one; more tasks of the current round are failover re-sends."""

    def __init__(self, connection: Connection) -> None:
        self._connection = connection
        self._queued: list[tuple] = []
        self._stopped = False

    def _drain(self, block: bool) -> None:
        try:
            if block and not self._queued:
                self._queued.append(self._connection.recv())
            while self._connection.poll():
                self._queued.append(self._connection.recv())
        except (EOFError, OSError):
            self._stopped = True
        if any(message[0] == "stop" for message in self._queued):
            self._stopped = True

    def next_round(self) -> tuple[int, object, list] | None:
        """The newest round's query and all its tasks; None when the master stopped us."""
        self._drain(block=True)
        if self._stopped or not self._queued:
            return None
        newest = max(message[1] for message in self._queued)
        messages = [message for message in self._queued if message[1] == newest]
        self._queued = []
        return newest, messages[0][2], [task for message in messages for task in message[3]]

    def superseded(self, round_id: int) -> bool:
        self._drain(block=False)
        return self._stopped or any(message[1] > round_id for message in self._queued)

    def more_tasks(self, round_id: int) -> list:
        """Tasks of ``round_id`` re-sent while it runs (taken out of the queue)."""
        extra = [message for message in self._queued if message[1] == round_id]
        self._queued = [message for message in self._queued if message[1] != round_id]
        return [task for message in extra for task in message[3]]


@dataclass
class _Worker:
    index: int
    process: multiprocessing.process.BaseProcess
    connection: Connection
    ready: bool = False
    info: dict = field(default_factory=dict)
    restarts: int = 0

    @property
    def label(self) -> str:
        return f"process-{self.index}"


class ProcessBackend:
    """A pool of ``workers`` processes.

    Args:
        database_path: Database every worker loads.
        task_settings: Matching and verification settings.
        workers: Number of processes.

    Raises:
        BackendError: If the workers cannot start (e.g. the database cannot be read).
    """

    name = "process"

    def __init__(self, database_path: Path, task_settings: TaskSettings, workers: int) -> None:
        self._database_path = str(database_path)
        self._task_settings = task_settings
        self._context = multiprocessing.get_context("spawn")
        self._round = 0
        self._workers: list[_Worker] = []
        try:
            self._workers = [self._spawn(index) for index in range(workers)]
            for worker in self._workers:
                self._await_ready(worker, _START_TIMEOUT_S)
        except BaseException:
            self.close()
            raise

    @classmethod
    def from_settings(
        cls,
        settings: BackendSettings,
        database_path: Path,
        task_settings: TaskSettings,
        landmark_map: LandmarkMap | None = None,
    ) -> ProcessBackend:
        return cls(database_path, task_settings, settings.workers)

    @property
    def parallelism(self) -> int:
        return len(self._workers)

    def search(
        self, query: QueryFeatures, tasks: Sequence[SearchTask], deadline_s: float | None = None
    ) -> SearchRound:
        started = time.perf_counter()
        deadline = None if deadline_s is None else started + deadline_s
        self._round += 1
        self._collect_restarted()
        live = [worker for worker in self._workers if worker.ready]
        if not live and tasks:
            live = self._wait_for_any_ready(deadline)
        if not live:
            return SearchRound([], partial=bool(tasks), missing_parts=sorted(t.part for t in tasks))
        owner: dict[int, _Worker] = {}
        pending = {task.part: task for task in tasks}
        retries: dict[int, int] = {}
        for position, task in enumerate(tasks):
            owner[task.part] = live[position % len(live)]
        for worker in {id(w): w for w in owner.values()}.values():
            self._send(worker, query, [task for task in tasks if owner[task.part] is worker])

        results: dict[int, TaskResult] = {}
        while pending:
            remaining = None if deadline is None else deadline - time.perf_counter()
            if remaining is not None and remaining <= 0:
                break
            busy = {id(owner[part]): owner[part] for part in pending}
            ready = wait([worker.connection for worker in busy.values()], timeout=remaining)
            for connection in ready:
                worker = next(w for w in busy.values() if w.connection is connection)
                try:
                    message = connection.recv()
                except (EOFError, OSError):
                    self._reassign(worker, query, pending, owner, retries, deadline)
                    continue
                if message[0] == "results" and message[1] == self._round:
                    for result in message[2]:
                        if result.part in pending:
                            result.retries = retries.get(result.part, 0)
                            results[result.part] = result
                            del pending[result.part]
        return SearchRound(
            results=list(results.values()),
            partial=bool(pending),
            missing_parts=sorted(pending),
            retries=sum(retries.values()),
            elapsed_ms=(time.perf_counter() - started) * 1e3,
        )

    def describe(self) -> dict:
        return {
            "backend": self.name,
            "workers": [
                {
                    "worker": worker.label,
                    "node": socket.gethostname(),
                    "pid": worker.info.get("pid"),
                    "alive": worker.process.is_alive(),
                    "ready": worker.ready,
                    "landmarks": worker.info.get("landmarks"),
                    "bytes": worker.info.get("bytes"),
                    "kernel": worker.info.get("kernel"),
                    "restarts": worker.restarts,
                }
                for worker in self._workers
            ],
        }

    def kill_worker(self, index: int) -> None:
        """Kill one worker process (for fault-injection tests and demos)."""
        self._workers[index].process.kill()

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

    def _spawn(self, index: int) -> _Worker:
        parent, child = self._context.Pipe(duplex=True)
        process = self._context.Process(
            target=_worker_main,
            args=(child, self._database_path, self._task_settings, f"process-{index}"),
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

    def _send(self, worker: _Worker, query: QueryFeatures, tasks: list[SearchTask]) -> bool:
        try:
            worker.connection.send(("search", self._round, query, tasks))
            return True
        except (OSError, ValueError):
            return False

    def _reassign(
        self,
        dead: _Worker,
        query: QueryFeatures,
        pending: dict[int, SearchTask],
        owner: dict[int, _Worker],
        retries: dict[int, int],
        deadline: float | None,
    ) -> None:
        logger.warning("%s died (exit code %s); restarting it", dead.label, dead.process.exitcode)
        orphans = [pending[part] for part in pending if owner[part] is dead]
        self._restart(dead)
        live = [worker for worker in self._workers if worker.ready]
        if not live:
            live = self._wait_for_any_ready(deadline)
            if not live:
                return
        for position, task in enumerate(orphans):
            target = live[position % len(live)]
            owner[task.part] = target
            retries[task.part] = retries.get(task.part, 0) + 1
        for worker in {id(owner[t.part]): owner[t.part] for t in orphans}.values():
            self._send(worker, query, [task for task in orphans if owner[task.part] is worker])

    def _restart(self, dead: _Worker) -> None:
        dead.connection.close()
        dead.process.join(timeout=1)
        replacement = self._spawn(dead.index)
        replacement.restarts = dead.restarts + 1
        self._workers[self._workers.index(dead)] = replacement

    def _collect_restarted(self) -> None:
        for worker in self._workers:
            if not worker.ready and worker.connection.poll(0):
                try:
                    self._await_ready(worker, 0)
                except BackendError as error:
                    logger.error("restart failed: %s", error)

    def _wait_for_any_ready(self, deadline: float | None) -> list[_Worker]:
        starting = [worker for worker in self._workers if not worker.ready]
        timeout = _START_TIMEOUT_S if deadline is None else max(0.0, deadline - time.perf_counter())
        ready = wait([worker.connection for worker in starting], timeout=timeout)
        for worker in starting:
            if worker.connection in ready:
                self._await_ready(worker, 0)
        live = [worker for worker in self._workers if worker.ready]
        if not live and deadline is None:
            raise BackendError("no process worker is alive")
        return live
