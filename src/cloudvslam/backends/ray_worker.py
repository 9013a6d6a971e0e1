"""What runs on the cluster nodes: the search worker actor and the per-node map loader.

A worker is a Ray actor holding a ``TaskRunner`` over the whole landmark map. It gets the map
as an object of Ray's object store: numpy arrays there are read-only views of the node's shared
memory, so every worker on a node reads one copy of the map, however many workers there are.
That object comes either from the master (``ray.put`` once) or from ``load_map_on_node``, a
task run once per node that reads the database from a path that node can read.
"""

from __future__ import annotations

import collections
import os
import threading
import time
from pathlib import Path

import ray

from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.search.task import TaskRunner, TaskSettings
from cloudvslam.types import Camera, Features, QueryFeatures, SearchTask, TaskResult

LATENCY_WINDOW = 200  # tasks (and calls) kept for the latency percentiles

# Ray sets no thread limits on an actor that asks for no CPU; the workers are the parallelism,
# so nested OpenMP / OpenCV threads would only oversubscribe the cores.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@ray.remote(num_cpus=0)
def load_map_on_node(database_path: str) -> LandmarkMap:
    """Read a database into a ``LandmarkMap``; its result stays in this node's object store."""
    return LandmarkMap.load(Path(database_path))


def memory_of_process(pid: int | str = "self") -> dict[str, int]:
    """Resident (RSS), proportional (PSS) and unique (USS) bytes of a process, from smaps_rollup.

    Shared memory of the object store counts in RSS and, split among its readers, in PSS; USS
    is what the process holds alone. Empty where /proc is not available.
    """
    fields = {"Rss": "rss", "Pss": "pss", "Private_Clean": "uss", "Private_Dirty": "uss"}
    memory = {"rss": 0, "pss": 0, "uss": 0}
    try:
        with open(f"/proc/{pid}/smaps_rollup") as rollup:
            for line in rollup:
                key, _, rest = line.partition(":")
                if key in fields:
                    memory[fields[key]] += int(rest.split()[0]) * 1024
    except OSError:
        return {}
    return memory


def percentiles(values: collections.abc.Iterable[float]) -> dict[str, float | None]:
    ordered = sorted(values)
    if not ordered:
        return {"p50": None, "p95": None}

    def at(share: float) -> float:
        return ordered[min(len(ordered) - 1, round(share * (len(ordered) - 1)))]

    return {"p50": at(0.50), "p95": at(0.95)}


@ray.remote(num_cpus=0, max_restarts=0, max_task_retries=0, concurrency_groups={"control": 1})
class SearchWorker:
    """One search worker: answers search calls in order; ``stats`` answers alongside.

    Args:
        label: Name recorded in every ``TaskResult`` (``ray-3``).
        generation: How many workers held this slot before (0 for the first).
        landmark_map: The map (an object-store reference, resolved by Ray on arrival).
        settings: Matching and verification settings.
        map_source: Where the map came from, for status displays.
    """

    def __init__(
        self,
        label: str,
        generation: int,
        landmark_map: LandmarkMap,
        settings: TaskSettings,
        map_source: str,
    ) -> None:
        started = time.perf_counter()
        os.environ.update(WORKER_ENV)
        import cv2

        cv2.setNumThreads(1)
        context = ray.get_runtime_context()
        self._node_ip = ray.util.get_node_ip_address()
        self._runner = TaskRunner(landmark_map, settings, worker=label, node=self._node_ip)
        self._info = {
            "label": label,
            "generation": generation,
            "actor_id": context.get_actor_id(),
            "node_id": context.get_node_id(),
            "node_ip": self._node_ip,
            "pid": os.getpid(),
            "landmarks": len(landmark_map),
            "bytes": landmark_map.nbytes(),
            "shared_map": not landmark_map.descriptors.flags.writeable,
            "kernel": self._runner.kernel.name,
            "map_source": map_source,
            "started_unix": time.time(),
        }
        self._lock = threading.Lock()
        self._task_ms: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW)
        self._call_ms: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW)
        self._round_trip_ms: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW)
        self._tasks_served = 0
        self._calls_served = 0
        self._cancelled = 0
        self._info["load_ms"] = (time.perf_counter() - started) * 1e3

    def ready(self) -> dict:
        """What this worker holds and where it runs; answering means it is ready."""
        return dict(self._info)

    def search(
        self,
        round_id: int,
        header: tuple[int, int, tuple],
        features: Features,
        tasks: list[tuple[int, tuple[int, ...]]],
        previous_round_trip_ms: float | None = None,
    ) -> tuple[int, list[TaskResult]]:
        """Run ``tasks`` for one query; stops early when the master cancels the call.

        Args:
            round_id: The master's round, echoed back so no answer lands in another round.
            header: Frame index, timestamp and camera fields (``Camera`` order) of the query.
            features: The query features (an object-store reference, resolved on arrival).
            tasks: The parts this worker searches in this round, as (part, landmark ids).
            previous_round_trip_ms: The master's round-trip time of this worker's last call,
                kept here so that ``stats`` can show it to other processes.
        """
        started = time.perf_counter()
        frame_index, timestamp_ns, camera = header
        query = QueryFeatures(frame_index, timestamp_ns, Camera(*camera), features)
        context = ray.get_runtime_context()
        results = []
        for part, landmark_ids in tasks:
            if context.is_canceled():
                with self._lock:
                    self._cancelled += 1
                break
            task_started = time.perf_counter()
            results.append(self._runner.run(query, SearchTask(part, tuple(landmark_ids))))
            with self._lock:
                self._task_ms.append((time.perf_counter() - task_started) * 1e3)
                self._tasks_served += 1
        with self._lock:
            self._calls_served += 1
            self._call_ms.append((time.perf_counter() - started) * 1e3)
            if previous_round_trip_ms is not None:
                self._round_trip_ms.append(previous_round_trip_ms)
        return round_id, results

    @ray.method(concurrency_group="control")
    def stats(self) -> dict:
        """Holdings, placement, load and recent latency (per task, per call, round trip)."""
        with self._lock:
            stats = dict(self._info)
            stats.update(
                tasks_served=self._tasks_served,
                calls_served=self._calls_served,
                calls_cancelled=self._cancelled,
                task_ms=percentiles(self._task_ms),
                call_ms=percentiles(self._call_ms),
                round_trip_ms=percentiles(self._round_trip_ms),
                window=LATENCY_WINDOW,
            )
        stats["memory"] = memory_of_process()
        return stats
