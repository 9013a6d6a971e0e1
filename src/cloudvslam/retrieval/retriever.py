"""Retrieval in front of brute-force matching: the landmarks most similar to a query image."""

from __future__ import annotations

from collections.abc import Collection
from typing import Protocol

import numpy as np

from cloudvslam.retrieval.index import BowIndex, WordHistogram
from cloudvslam.retrieval.vocabulary import Vocabulary


class IndexedMap(Protocol):
    """What a retriever loads from: a map's vocabulary and word histograms
    (``cloudvslam.database.LandmarkDatabase`` is one; retrieval does not import the store)."""

    def vocabulary(self) -> Vocabulary | None: ...

    def word_histograms(self) -> tuple[np.ndarray, list[WordHistogram]]: ...


class Retriever:
    """Ranks landmarks by bag-of-words similarity to a query.

    Args:
        vocabulary: The map's vocabulary tree.
        index: The landmarks' word histograms.
    """

    def __init__(self, vocabulary: Vocabulary, index: BowIndex) -> None:
        self.vocabulary = vocabulary
        self.index = index

    @classmethod
    def from_database(cls, database: IndexedMap) -> Retriever | None:
        """The database's retriever, or None when it has no vocabulary."""
        vocabulary = database.vocabulary()
        if vocabulary is None:
            return None
        index = BowIndex(vocabulary.num_words)
        ids, histograms = database.word_histograms()
        index.add_many(ids.tolist(), histograms)
        index.prepare()  # at load time, not in the first frame's latency
        return cls(vocabulary, index)

    def histogram(self, descriptors: np.ndarray) -> WordHistogram:
        """Words of a query image's (N, 32) descriptors."""
        return WordHistogram.of(self.vocabulary.quantize(descriptors))

    def rank(
        self, histogram: WordHistogram, top_k: int, candidate_ids: Collection[int] | None = None
    ) -> list[int]:
        """The ``top_k`` landmark ids most like the query (among ``candidate_ids``), best first."""
        candidates = None if candidate_ids is None else np.fromiter(candidate_ids, dtype=np.int64)
        ids, _ = self.index.query(histogram, top_k, candidates)
        return [int(landmark_id) for landmark_id in ids]

    def __len__(self) -> int:
        return len(self.index)
