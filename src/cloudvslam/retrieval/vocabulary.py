"""A vocabulary tree of binary words, trained on the map's own ORB descriptors.

Hierarchical k-majority clustering: k-means where centroids are the bitwise majority of their
members and distances are Hamming (C. Grana et al., "A Fast Approach for Integrating ORB
Descriptors in the Bag of Words Model", SPIE 2013), arranged as a tree of ``branching``
children over ``depth`` levels as in DBoW2 (D. Gálvez-López and J. D. Tardós, "Bags of Binary
Words for Fast Place Recognition in Image Sequences", IEEE T-RO 2012). The leaves are the words.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cloudvslam.kernels.probed import descend_tree
from cloudvslam.types import DESCRIPTOR_BYTES

logger = logging.getLogger(__name__)

_QUANTIZE_CHUNK = 131_072


@dataclass
class Vocabulary:
    """A tree of binary centroids; node 0 is the root.

    Attributes:
        branching: Children per inner node (k).
        depth: Levels below the root (L).
        centroids: (N, 32) uint8 centroid of each node (the root's is unused).
        children: (N, k) int32 child node ids, -1 where absent; a leaf has none.
        word_of_node: (N,) int32 word id of each leaf, -1 for inner nodes.
    """

    branching: int
    depth: int
    centroids: np.ndarray
    children: np.ndarray
    word_of_node: np.ndarray

    @property
    def num_words(self) -> int:
        return int(self.word_of_node.max()) + 1 if len(self.word_of_node) else 0

    def quantize(self, descriptors: np.ndarray) -> np.ndarray:
        """The word of each descriptor: descend the tree to the nearest child at every level.

        Args:
            descriptors: (N, 32) uint8.

        Returns:
            (N,) int32 word ids.
        """
        return self.word_of_node[self.descend(descriptors, self.depth)]

    def descend(self, descriptors: np.ndarray, levels: int) -> np.ndarray:
        """The node each descriptor reaches after ``levels`` steps down the tree (to the
        nearest child, the first on a tie), stopping early at a leaf.

        Args:
            descriptors: (N, 32) uint8.

        Returns:
            (N,) int32 node ids, among ``nodes_at(levels)``.
        """
        descriptors = np.ascontiguousarray(descriptors, dtype=np.uint8)
        compiled = descend_tree(descriptors, self.centroids, self.children, levels)
        if compiled is not None:
            return compiled
        nodes = np.zeros(len(descriptors), dtype=np.int32)
        centroid_words = np.ascontiguousarray(self.centroids).view(np.uint64)
        for start in range(0, len(descriptors), _QUANTIZE_CHUNK):
            chunk = descriptors[start : start + _QUANTIZE_CHUNK].view(np.uint64)
            node = np.zeros(len(chunk), dtype=np.int32)
            for _ in range(levels):
                children = self.children[node]  # (n, k)
                inner = children[:, 0] >= 0
                if not inner.any():
                    break
                rows = np.nonzero(inner)[0]
                candidates = children[rows]
                distances = np.bitwise_count(
                    np.bitwise_xor(
                        chunk[rows][:, None, :], centroid_words[np.maximum(candidates, 0)]
                    )
                ).sum(axis=2, dtype=np.int32)
                distances[candidates < 0] = 1 << 20
                node[rows] = candidates[np.arange(len(rows)), np.argmin(distances, axis=1)]
            nodes[start : start + len(chunk)] = node
        return nodes

    def nodes_at(self, levels: int) -> np.ndarray:
        """Every node a descent of ``levels`` steps can end at (the nodes of that level and
        the leaves above it), ascending."""
        nodes = np.array([0], dtype=np.int32)
        for _ in range(levels):
            children = self.children[nodes]
            inner = children[:, 0] >= 0
            if not inner.any():
                break
            below = children[inner].ravel()
            nodes = np.concatenate([nodes[~inner], below[below >= 0]])
        return np.sort(nodes).astype(np.int32)


def train_vocabulary(
    descriptors: np.ndarray,
    branching: int = 10,
    depth: int = 4,
    iterations: int = 8,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> Vocabulary:
    """Train a vocabulary tree by hierarchical k-majority clustering.

    A node with no more than ``branching`` descriptors gets one leaf per descriptor (DBoW2's
    rule), so small training sets give fewer words than ``branching ** depth``.

    Args:
        descriptors: (N, 32) uint8 training descriptors (a sample of the map's).
        branching: Children per node.
        depth: Levels.
        iterations: Lloyd iterations per node.
        seed: Seed of k-means++ seeding.
        progress: Called with (levels done, depth).

    Raises:
        ValueError: If there are no descriptors or the tree shape is invalid.
    """
    if len(descriptors) == 0:
        raise ValueError("a vocabulary needs training descriptors")
    if branching < 2 or depth < 1:
        raise ValueError(f"vocabulary shape k={branching}, L={depth} is invalid (k >= 2, L >= 1)")
    rng = np.random.default_rng(seed)
    descriptors = np.ascontiguousarray(descriptors, dtype=np.uint8)
    centroids = [np.zeros(DESCRIPTOR_BYTES, dtype=np.uint8)]
    children: list[list[int]] = [[]]
    level_nodes = [(0, np.arange(len(descriptors)))]
    for level in range(depth):
        next_level = []
        for node, members in level_nodes:
            if len(members) <= 1 and level > 0:
                continue
            groups = _cluster(descriptors[members], branching, iterations, rng)
            for centroid, group in groups:
                child = len(centroids)
                centroids.append(centroid)
                children.append([])
                children[node].append(child)
                next_level.append((child, members[group]))
        level_nodes = next_level
        if progress:
            progress(level + 1, depth)
    node_count = len(centroids)
    children_array = np.full((node_count, branching), -1, dtype=np.int32)
    for node, child_list in enumerate(children):
        children_array[node, : len(child_list)] = child_list
    leaves = children_array[:, 0] < 0
    leaves[0] = node_count == 1
    word_of_node = np.full(node_count, -1, dtype=np.int32)
    word_of_node[leaves] = np.arange(int(leaves.sum()), dtype=np.int32)
    vocabulary = Vocabulary(
        branching, depth, np.array(centroids, dtype=np.uint8), children_array, word_of_node
    )
    logger.info("vocabulary: %d words from %d descriptors", vocabulary.num_words, len(descriptors))
    return vocabulary


def _cluster(
    descriptors: np.ndarray, k: int, iterations: int, rng: np.random.Generator
) -> list[tuple[np.ndarray, np.ndarray]]:
    """k-majority clustering of one node's descriptors: (centroid, member positions) pairs."""
    if len(descriptors) <= k:
        return [(descriptors[i].copy(), np.array([i])) for i in range(len(descriptors))]
    words = descriptors.view(np.uint64)
    # k-means++ seeding: each next seed drawn with probability proportional to distance squared.
    seeds = [int(rng.integers(len(descriptors)))]
    nearest = _distances(words, words[seeds[0]][None])[:, 0].astype(np.float64)
    for _ in range(1, k):
        weights = nearest**2
        total = weights.sum()
        if total <= 0:
            break
        choice = int(rng.choice(len(descriptors), p=weights / total))
        seeds.append(choice)
        nearest = np.minimum(nearest, _distances(words, words[choice][None])[:, 0])
    centres = descriptors[seeds].copy()
    assignment = np.full(len(descriptors), -1)
    bits = np.unpackbits(descriptors, axis=1)
    for _ in range(iterations):
        new_assignment = np.argmin(_distances(words, centres.view(np.uint64)), axis=1)
        if np.array_equal(new_assignment, assignment):
            break
        assignment = new_assignment
        for cluster in range(len(centres)):
            members = assignment == cluster
            if members.any():
                centres[cluster] = np.packbits(bits[members].mean(axis=0) >= 0.5)
    groups = [(centres[c], np.nonzero(assignment == c)[0]) for c in range(len(centres))]
    return [(centre, members) for centre, members in groups if len(members)]


def _distances(words: np.ndarray, centre_words: np.ndarray) -> np.ndarray:
    """(N, C) Hamming distances between (N, 4) and (C, 4) uint64 descriptor words."""
    return np.bitwise_count(np.bitwise_xor(words[:, None, :], centre_words[None, :, :])).sum(
        axis=2, dtype=np.int32
    )
