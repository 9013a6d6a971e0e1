"""What runs on the cluster nodes: one search actor per node, and the per-node map loader.

A node's ``NodeWorker`` hosts the search workers placed on that node (the paper's workers are
its threads): one call per node and round carries all the parts of that node's workers, and
the actor runs them in parallel on its threads. One call per node instead of one per worker is
what keeps a round's fan-out at about one actor call (see ``bench/bench_ray.py``).

A node whose raylet dies (a lost VM, a crash) leaves its worker processes running until they
notice, about a second later, or longer where Ray's health checks are slow: they would go on
answering from a node the cluster has lost. So every call first checks that this actor's raylet
(its parent process) is still there, and the actor ends itself if not; the master then sees the
actor die and moves its workers.

The map arrives as an object of Ray's object store: numpy arrays there are read-only views of
the node's shared memory, so the map is held once per node. That object comes either from the
master (``ray.put`` once) or from ``load_map_on_node``, a task run once per node that reads the
database from a path that node can read.
"""

from __future__ import annotations

import collections
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import ray

import cloudvslam as cloudvslam_package
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.evaluation import percentile_summary
from cloudvslam.search.task import ProbedQueries, TaskRunner, TaskSettings
from cloudvslam.types import Camera, Features, QueryFeatures, SearchTask, TaskResult

LATENCY_WINDOW = 200  # tasks (and calls) kept for the latency percentiles
ABANDONED_KEPT = 256  # abandoned rounds remembered

# Ray sets no thread limits on an actor that asks for no CPU; the workers are the parallelism,
# so nested OpenMP / OpenCV threads would only oversubscribe the cores.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

# Concurrent search calls per node actor: rounds of several robots run side by side.
SEARCH_CALLS_PER_NODE = 8

Entry = tuple[int, int, tuple[int, ...]]
"""One part of a call: (worker slot, part, landmark ids)."""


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


@ray.remote(  # type: ignore[call-overload]  # Ray's stubs lack concurrency_groups
    num_cpus=0,
    max_restarts=0,
    max_task_retries=0,
    concurrency_groups={"search": SEARCH_CALLS_PER_NODE, "control": 1},
)
class NodeWorker:
    """The search workers of one node.

    Args:
        label: Name recorded in every ``TaskResult`` with the worker's slot (``ray-3``).
        generation: How many actors held this node's place before (0 for the first).
        threads: Parts run at once (the workers placed on this node, at most its CPUs).
        landmark_map: The map (an object-store reference, resolved by Ray on arrival).
        settings: Matching and verification settings.
        map_source: Where the map came from, for status displays.
    """

    def __init__(
        self,
        label: str,
        generation: int,
        threads: int,
        landmark_map: LandmarkMap,
        settings: TaskSettings,
        map_source: str,
    ) -> None:
        started = time.perf_counter()
        self._raylet_pid = os.getppid()
        os.environ.update(WORKER_ENV)
        import cv2

        cv2.setNumThreads(1)
        context = ray.get_runtime_context()
        self._node_ip = ray.util.get_node_ip_address()
        self._map = landmark_map
        self._settings = settings
        self._runners: dict[int, TaskRunner] = {}
        self._probed = ProbedQueries(landmark_map.node_centroids, settings.match.vocabulary_probes)
        self._threads = max(1, threads)
        self._pool = ThreadPoolExecutor(self._threads, thread_name_prefix="cloudvslam-search")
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
            "kernel": self._runner(0).kernel.name,
            "map_source": map_source,
            # Where this actor's cloudvslam came from: installed, or shipped by Ray.
            "code": str(Path(cloudvslam_package.__file__).resolve().parent),
            "started_unix": time.time(),
        }
        self._lock = threading.Lock()
        self._abandoned: collections.OrderedDict[tuple, None] = collections.OrderedDict()
        self._task_ms: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW)
        self._call_ms: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW)
        self._tasks_served = 0
        self._calls_served = 0
        self._skipped = 0
        self._info["load_ms"] = (time.perf_counter() - started) * 1e3

    def _end_if_orphaned(self) -> None:
        """End this process if its raylet is gone (it was reparented): its node is lost."""
        if os.getppid() != self._raylet_pid:
            os._exit(1)

    def _runner(self, slot: int) -> TaskRunner:
        if slot not in self._runners:
            self._runners[slot] = TaskRunner(
                self._map,
                self._settings,
                worker=f"ray-{slot}",
                node=self._node_ip,
                probed=self._probed,  # the slots' threads prepare each query once
            )
        return self._runners[slot]

    @ray.method(concurrency_group="control")
    def ready(self, threads: int | None = None) -> dict:
        """What this node's workers hold and where they run; answering means ready.

        Args:
            threads: A new number of parts run at once (when workers moved here).
        """
        self._end_if_orphaned()
        if threads is not None and threads != self._threads:
            self._threads = max(1, threads)
            self._pool = ThreadPoolExecutor(self._threads, thread_name_prefix="cloudvslam-search")
        return dict(self._info, threads=self._threads)

    @ray.method(concurrency_group="search")
    def search(
        self,
        round_key: tuple[int, int],
        header: tuple[int, int, tuple],
        keypoints_uv: np.ndarray,
        descriptors: np.ndarray,
        entries: list[Entry],
    ) -> tuple[tuple[int, int], list[tuple[int, TaskResult]]]:
        """Run one round's parts of this node's workers, in parallel on its threads.

        Args:
            round_key: The master's round, echoed back so no answer lands in another round.
            header: Frame index, timestamp and camera fields (``Camera`` order) of the query.
            keypoints_uv, descriptors: The query features, (N, 2) float32 and (N, 32) uint8.
            entries: (worker slot, part, landmark ids) of each part.

        Returns:
            The round key and (slot, result) of each part run; parts of a round the master
            abandoned meanwhile are skipped.
        """
        self._end_if_orphaned()
        started = time.perf_counter()
        frame_index, timestamp_ns, camera = header
        query = QueryFeatures(
            frame_index, timestamp_ns, Camera(*camera), Features(keypoints_uv, descriptors)
        )

        def run(entry: Entry) -> tuple[int, TaskResult] | None:
            slot, part, landmark_ids = entry
            with self._lock:
                if round_key in self._abandoned:
                    self._skipped += 1
                    return None
            task_started = time.perf_counter()
            result = self._runner(slot).run(query, SearchTask(part, tuple(landmark_ids)))
            with self._lock:
                self._task_ms.append((time.perf_counter() - task_started) * 1e3)
                self._tasks_served += 1
            return slot, result

        if self._threads == 1 or len(entries) == 1:
            answers = [run(entry) for entry in entries]  # no hand-off to a thread
        else:
            answers = list(self._pool.map(run, entries))
        with self._lock:
            self._calls_served += 1
            self._call_ms.append((time.perf_counter() - started) * 1e3)
        return round_key, [answer for answer in answers if answer is not None]

    @ray.method(concurrency_group="control")
    def abandon(self, round_key: tuple[int, int]) -> None:
        """The master stopped waiting for this round: skip its parts not yet started."""
        with self._lock:
            self._abandoned[round_key] = None
            while len(self._abandoned) > ABANDONED_KEPT:
                self._abandoned.popitem(last=False)

    @ray.method(concurrency_group="control")
    def stats(self) -> dict:
        """Holdings, placement, load and recent latency (per task and per call)."""
        self._end_if_orphaned()
        with self._lock:
            stats = dict(self._info)
            stats.update(
                threads=self._threads,
                tasks_served=self._tasks_served,
                calls_served=self._calls_served,
                parts_skipped=self._skipped,
                task_ms=percentile_summary(self._task_ms),
                call_ms=percentile_summary(self._call_ms),
                window=LATENCY_WINDOW,
            )
        stats["memory"] = memory_of_process()
        return stats
