"""Indexing a map for retrieval: train a vocabulary on its descriptors, write each histogram.

This module knows nothing of SQLite: it works through ``IndexRows``, which the landmark store
implements inside its own transaction (``cloudvslam.database.writer``). So the dependency goes
one way only, from the store to retrieval.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol

import numpy as np

from cloudvslam.config import VocabularySettings
from cloudvslam.errors import DatabaseError
from cloudvslam.retrieval.index import WordHistogram
from cloudvslam.retrieval.vocabulary import Vocabulary, train_vocabulary
from cloudvslam.types import PhaseProgress


class IndexRows(Protocol):
    """The rows of a map being indexed, inside one open transaction."""

    def descriptor_counts(self) -> dict[int, int]:
        """Landmark id -> number of descriptors, for every landmark."""
        ...

    def iter_descriptors(self) -> Iterator[tuple[int, np.ndarray]]:
        """(landmark id, (N, 32) uint8 descriptors) of every landmark, by ascending id."""
        ...

    def set_vocabulary(self, vocabulary: Vocabulary, trained_on: int) -> None:
        """Store the vocabulary (replacing one) and drop histograms of an older one."""
        ...

    def add_words(self, landmark_id: int, histogram: WordHistogram) -> None: ...


def histogram_of(vocabulary: Vocabulary, descriptors: np.ndarray) -> WordHistogram:
    """The word histogram of one image's (N, 32) descriptors."""
    return WordHistogram.of(vocabulary.quantize(descriptors))


def index_landmarks(
    rows: IndexRows, settings: VocabularySettings, progress: PhaseProgress | None = None
) -> Vocabulary:
    """Train a vocabulary on a sample of the landmarks' descriptors, store it, index them all.

    Args:
        rows: The map's rows inside an open transaction.
        settings: Tree shape, sample size, seed.
        progress: Called with (phase, done, total).

    Raises:
        DatabaseError: If the map has no descriptors to train on.
    """
    counts = rows.descriptor_counts()
    total = int(sum(counts.values()))
    if total == 0:
        raise DatabaseError("cannot train a vocabulary: the database has no descriptors")
    rng = np.random.default_rng(settings.seed)
    sample_size = min(total, settings.max_training_descriptors)
    chosen = np.sort(rng.choice(total, size=sample_size, replace=False))
    sample, offset = [], 0
    for _, descriptors in rows.iter_descriptors():
        local = chosen[(chosen >= offset) & (chosen < offset + len(descriptors))] - offset
        sample.append(descriptors[local])
        offset += len(descriptors)
    depth = settings.depth or automatic_depth(total, sample_size, settings.branching)
    vocabulary = train_vocabulary(
        np.concatenate(sample),
        settings.branching,
        depth,
        settings.iterations,
        settings.seed,
        progress=(lambda done, levels: progress("vocabulary levels", done, levels))
        if progress
        else None,
    )
    rows.set_vocabulary(vocabulary, trained_on=sample_size)
    for done, (landmark_id, descriptors) in enumerate(list(rows.iter_descriptors()), start=1):
        rows.add_words(landmark_id, histogram_of(vocabulary, descriptors))
        if progress:
            progress("indexing landmarks", done, len(counts))
    return vocabulary


def automatic_depth(total_descriptors: int, training_descriptors: int, branching: int) -> int:
    """Levels giving about one word per 20 map descriptors and 5 training descriptors per word
    (deep enough to separate places, shallow enough that words are trained), within 2..6."""
    target_words = max(branching, min(total_descriptors / 20, training_descriptors / 5))
    return int(np.clip(round(np.log(target_words) / np.log(branching)), 2, 6))
