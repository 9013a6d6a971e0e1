"""One search task, as a worker runs it: match the query against each landmark of the task,
verify the best-matched ones geometrically, return the top-k candidates."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from cloudvslam.config import MatchSettings, SearchSettings, VerifySettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import CloudVslamError
from cloudvslam.kernels import HammingKernel, Knn2Result, make_kernel
from cloudvslam.kernels.probed import ProbedQuery, knn2_probed, nearest_nodes, probed_pairs
from cloudvslam.matching import (
    Matches,
    covered_cells,
    mutual_filter,
    ratio_test,
    verify_fundamental,
    verify_pnp,
)
from cloudvslam.search.ranking import rank
from cloudvslam.types import Candidate, QueryFeatures, SearchTask, TaskResult


@dataclass(frozen=True)
class TaskSettings:
    """What a worker needs to know to run tasks; sent to every worker once.

    Attributes:
        match, verify: Matching and verification settings.
        candidates: Ranked candidates a task returns (``SearchSettings.candidates``, its
            one home).
    """

    match: MatchSettings = field(default_factory=MatchSettings)
    verify: VerifySettings = field(default_factory=VerifySettings)
    candidates: int = SearchSettings.model_fields["candidates"].default


class ProbedQueries:
    """The last query's vocabulary nodes, arranged for matching (``ProbedQuery``), built once
    for all the tasks of that query; runners on several threads may share one.

    Args:
        centroids: (N, 32) the map's node centroids (``LandmarkMap.node_centroids``).
        probes: Nodes each query descriptor is compared in.
    """

    def __init__(self, centroids: np.ndarray, probes: int) -> None:
        self._centroids = centroids
        self._probes = probes
        self._lock = threading.Lock()
        self._last: tuple[bytes, ProbedQuery] | None = None

    def of(self, descriptors: np.ndarray) -> ProbedQuery:
        key = descriptors.tobytes()
        with self._lock:  # another thread building the same query's: wait for it
            if self._last is None or self._last[0] != key:
                nodes = nearest_nodes(descriptors, self._centroids, self._probes)
                self._last = (key, ProbedQuery.build(descriptors, nodes, len(self._centroids)))
            return self._last[1]


class TaskRunner:
    """Runs search tasks against an in-memory landmark map.

    Args:
        landmark_map: The landmarks this worker holds.
        settings: Matching and verification settings.
        kernel: Hamming kernel; by default the fastest exact one available.
        worker: Label recorded in every result.
        node: Host or node recorded in every result.
        probed: The prepared queries to share with other runners (by default its own).
    """

    def __init__(
        self,
        landmark_map: LandmarkMap,
        settings: TaskSettings,
        kernel: HammingKernel | None = None,
        worker: str = "inline",
        node: str = "",
        probed: ProbedQueries | None = None,
    ) -> None:
        self.map = landmark_map
        self.settings = settings
        self.kernel = kernel or make_kernel(settings.match.kernel)
        self.worker = worker
        self.node = node
        self.vocabulary_guided = (
            settings.match.strategy == "vocabulary" and landmark_map.has_vocabulary_nodes
        )
        self.probed = probed or ProbedQueries(
            landmark_map.node_centroids, settings.match.vocabulary_probes
        )

    def run(self, query: QueryFeatures, task: SearchTask) -> TaskResult:
        """Search one task. Known errors (an id this worker lacks) become ``TaskResult.error``."""
        try:
            return self._run(query, task)
        except CloudVslamError as error:
            return TaskResult(task.part, [], self.worker, self.node, error=str(error))

    def _run(self, query: QueryFeatures, task: SearchTask) -> TaskResult:
        match, verify = self.settings.match, self.settings.verify
        started = time.perf_counter()
        rows = self.map.rows(task.landmark_ids)
        descriptors, offsets = self.map.gather(rows)
        knn, pairs = self._nearest(query, rows, descriptors, offsets)
        per_landmark: list[tuple[int, Matches]] = []
        for segment, row in enumerate(rows):
            matches = ratio_test(
                knn.best_index[segment],
                knn.best_distance[segment],
                knn.second_distance[segment],
                int(offsets[segment]),
                match.ratio,
                match.max_distance,
            )
            if match.mutual and len(matches):
                matches = self._mutual(query, row, matches)
                pairs += len(query.features) * int(
                    self.map.offsets[row + 1] - self.map.offsets[row]
                )
            per_landmark.append((int(row), matches))
        matched = time.perf_counter()

        # Verification is the expensive part: only the best-matched landmarks get it.
        order = sorted(
            range(len(per_landmark)),
            key=lambda i: (-len(per_landmark[i][1]), int(self.map.ids[per_landmark[i][0]])),
        )
        candidates = []
        for i in order[: verify.verify_top]:
            row, matches = per_landmark[i]
            if len(matches) < verify.min_matches:
                continue
            candidates.append(self._verify(query, row, matches))
        candidates = rank(candidate for candidate in candidates if candidate.inliers > 0)
        finished = time.perf_counter()
        return TaskResult(
            part=task.part,
            candidates=candidates[: self.settings.candidates],
            worker=self.worker,
            node=self.node,
            matching_ms=(matched - started) * 1e3,
            verification_ms=(finished - matched) * 1e3,
            landmarks_searched=len(rows),
            pairs=pairs,
        )

    def _nearest(
        self, query: QueryFeatures, rows: np.ndarray, descriptors: np.ndarray, offsets: np.ndarray
    ) -> tuple[Knn2Result, int]:
        """The two nearest landmark descriptors of each query descriptor, per landmark: among
        all of them (brute force), or in the query descriptor's nearest vocabulary nodes; and
        how many pairs that compared."""
        if not self.vocabulary_guided:
            knn = self.kernel.knn2(query.features.descriptors, descriptors, offsets)
            return knn, len(query.features) * len(descriptors)
        probed = self.probed.of(query.features.descriptors)
        train_nodes = self.map.gather_nodes(rows)
        knn = knn2_probed(self.kernel, probed, descriptors, offsets, train_nodes)
        return knn, probed_pairs(probed.nodes, train_nodes)

    def _mutual(self, query: QueryFeatures, row: int, matches: Matches) -> Matches:
        start, stop = self.map.offsets[row], self.map.offsets[row + 1]
        reverse = self.kernel.knn2(
            self.map.descriptors[start:stop],
            query.features.descriptors,
            np.array([0, len(query.features)], dtype=np.int64),
        )
        return mutual_filter(matches, reverse.best_index[0])

    def _verify(self, query: QueryFeatures, row: int, matches: Matches) -> Candidate:
        verify = self.settings.verify
        start, stop = self.map.offsets[row], self.map.offsets[row + 1]
        use_pnp = verify.method == "pnp" or (
            verify.method == "auto" and bool(self.map.has_points[row])
        )
        if use_pnp and self.map.has_points[row]:
            result = verify_pnp(
                query.features.keypoints_uv,
                self.map.points_world[start:stop],
                matches,
                query.camera,
                verify.reprojection_px,
                verify.iterations,
                verify.confidence,
                verify.min_matches,
                verify.pnp_solver,
            )
        else:
            result = verify_fundamental(
                query.features.keypoints_uv,
                self.map.keypoints_uv[start:stop],
                matches,
                verify.reprojection_px,
                verify.iterations,
                verify.confidence,
                verify.min_matches,
            )
        inliers = result.inliers
        inlier_uv = query.features.keypoints_uv[matches.query_indices[inliers]]
        if covered_cells(inlier_uv, query.camera) < verify.min_inlier_cells:
            inliers = np.zeros_like(inliers)
        return Candidate(
            landmark_id=int(self.map.ids[row]),
            inliers=int(inliers.sum()),
            matches=len(matches),
            query_indices=matches.query_indices[inliers],
            landmark_indices=matches.landmark_indices[inliers],
            cam_from_world=result.cam_from_world,
        )
