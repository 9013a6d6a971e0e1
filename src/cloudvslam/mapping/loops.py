"""Loop closure: bag-of-words candidates among older keyframes, verified by PnP.

Candidates come from the project's retrieval (a vocabulary tree and tf-idf index; the
database's own vocabulary when adding to a map, otherwise one trained on the new keyframes),
restricted to keyframes at least ``min_age_s`` older than the query (or of an earlier
session), and not already joined to it. A candidate is a loop when RANSAC PnP of the query
against its 3D points has enough inliers, covering enough of the image, and a large enough
share of the matches (D. Gálvez-López and J. D. Tardós, IEEE T-RO 2012, verify loops the same
way before accepting them).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import numpy as np

from cloudvslam.config import VocabularySettings
from cloudvslam.kernels import HammingKernel
from cloudvslam.mapping.depth_alignment import SurfaceCache
from cloudvslam.mapping.graph import Edge, EdgeKind, Keyframe, edge_from_pose
from cloudvslam.mapping.relative import (
    RelativePose,
    estimate_relative_pose,
    match_descriptors,
    refine_by_depth,
)
from cloudvslam.mapping.settings import (
    DepthAlignmentSettings,
    LoopSettings,
    PoseGraphSettings,
    RelativePoseSettings,
)
from cloudvslam.retrieval.index import BowIndex, WordHistogram
from cloudvslam.retrieval.indexing import automatic_depth
from cloudvslam.retrieval.vocabulary import Vocabulary, train_vocabulary

logger = logging.getLogger(__name__)

LoopProgress = Callable[[int, int], None]


class KeyframeIndex:
    """Keyframes ranked by similarity to a query image.

    With a vocabulary, ranking is bag-of-words retrieval; without one (while tracking a new
    map, before any vocabulary exists) it is the number of ratio-test matches, from one
    Hamming-kernel call over all keyframes.

    Args:
        kernel: Hamming kernel.
        relative: Matching settings (ratio test).
        vocabulary: Optional vocabulary tree.
    """

    def __init__(
        self,
        kernel: HammingKernel,
        relative: RelativePoseSettings,
        vocabulary: Vocabulary | None = None,
    ) -> None:
        self.kernel = kernel
        self.relative = relative
        self.vocabulary = vocabulary
        self.keyframes: list[Keyframe] = []
        self._bow = BowIndex(vocabulary.num_words) if vocabulary is not None else None

    def add(self, keyframe: Keyframe) -> None:
        self.keyframes.append(keyframe)
        if self._bow is not None and self.vocabulary is not None:
            histogram = WordHistogram.of(
                self.vocabulary.quantize(keyframe.observation.features.descriptors)
            )
            self._bow.add(keyframe.id, histogram)

    def rank(
        self, keyframe_or_features: Keyframe, allowed: Sequence[Keyframe], top_k: int
    ) -> list[Keyframe]:
        """The ``top_k`` keyframes of ``allowed`` most similar to a keyframe, best first."""
        if not allowed:
            return []
        features = keyframe_or_features.observation.features
        if self._bow is not None and self.vocabulary is not None:
            histogram = WordHistogram.of(self.vocabulary.quantize(features.descriptors))
            by_id = {keyframe.id: keyframe for keyframe in allowed}
            ids, _ = self._bow.query(
                histogram, top_k, np.fromiter(by_id, dtype=np.int64, count=len(by_id))
            )
            return [by_id[int(keyframe_id)] for keyframe_id in ids]
        matches = match_descriptors(
            self.kernel,
            features,
            [keyframe.observation.features for keyframe in allowed],
            self.relative,
        )
        order = sorted(range(len(allowed)), key=lambda i: (-len(matches[i]), allowed[i].id))
        return [allowed[i] for i in order[:top_k]]


def train_keyframe_vocabulary(
    keyframes: Sequence[Keyframe], settings: VocabularySettings
) -> Vocabulary:
    """A vocabulary trained on the keyframes' descriptors, as the database build would."""
    descriptors = np.concatenate([k.observation.features.descriptors for k in keyframes])
    rng = np.random.default_rng(settings.seed)
    size = min(len(descriptors), settings.max_training_descriptors)
    sample = descriptors[np.sort(rng.choice(len(descriptors), size=size, replace=False))]
    depth = settings.depth or automatic_depth(len(descriptors), size, settings.branching)
    return train_vocabulary(sample, settings.branching, depth, settings.iterations, settings.seed)


def verify_loop(
    reference: Keyframe,
    query: Keyframe,
    kernel: HammingKernel,
    relative: RelativePoseSettings,
    loops: LoopSettings,
) -> RelativePose | None:
    """The verified pose of ``query`` relative to ``reference``, or None if it is no loop."""
    matches = match_descriptors(
        kernel, query.observation.features, [reference.observation.features], relative
    )[0]
    pose = estimate_relative_pose(
        reference.observation,
        query.observation.features,
        query.observation.camera,
        matches,
        relative,
    )
    if pose is None:
        return None
    accepted = (
        pose.inliers >= loops.min_inliers
        and pose.cells >= loops.min_inlier_cells
        and pose.inlier_ratio >= loops.min_inlier_ratio
    )
    return pose if accepted else None


def detect_loops(
    keyframes: Sequence[Keyframe],
    existing: Sequence[Edge],
    index: KeyframeIndex,
    relative: RelativePoseSettings,
    loops: LoopSettings,
    pose_graph: PoseGraphSettings,
    depth: DepthAlignmentSettings,
    surfaces: SurfaceCache,
    progress: LoopProgress | None = None,
) -> tuple[list[Edge], int]:
    """Loop edges of each keyframe of the new session against older or earlier-session ones.

    Args:
        keyframes: All keyframes (an existing map's, session 0, and the new ones, session 1),
            all added to ``index``.
        existing: Edges already in the graph (pairs they join are not candidates).
        index: Ranks candidates.
        relative, loops, pose_graph, depth: Settings.
        surfaces: The keyframes' prepared depth surfaces (those the odometry kept, say).
        progress: Called as (keyframes done, total).

    Returns:
        The accepted loop edges and the number of candidates verified.
    """
    joined = {(edge.source, edge.target) for edge in existing}
    joined |= {(target, source) for source, target in joined}
    new = [keyframe for keyframe in keyframes if keyframe.session == 1]
    min_age_ns = round(loops.min_age_s * 1e9)
    accepted: list[Edge] = []
    verified = 0
    for done, query in enumerate(new, start=1):
        allowed = [
            keyframe
            for keyframe in keyframes
            if keyframe.id != query.id
            and (keyframe.id, query.id) not in joined
            and (keyframe.session == 0 or keyframe.timestamp_ns <= query.timestamp_ns - min_age_ns)
        ]
        for candidate in index.rank(query, allowed, loops.candidates):
            verified += 1
            pose = verify_loop(candidate, query, index.kernel, relative, loops)
            if pose is None:
                continue
            pose = refine_by_depth(candidate.observation, query.observation, pose, depth, surfaces)
            accepted.append(edge_from_pose(EdgeKind.LOOP, candidate.id, query.id, pose, pose_graph))
            joined |= {(candidate.id, query.id), (query.id, candidate.id)}
        if progress:
            progress(done, len(new))
    logger.info("loops: %d accepted of %d candidates verified", len(accepted), verified)
    return accepted, verified
