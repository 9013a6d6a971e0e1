"""Bag-of-words retrieval: tf-idf weighted word histograms and an inverted index.

Scores are DBoW2's L1 score between L1-normalised tf-idf vectors,
s(a, b) = 1 - |a - b|_1 / 2 = sum over shared words of min(a_w, b_w)
(Gálvez-López and Tardós, IEEE T-RO 2012; tf-idf after Sivic and Zisserman, ICCV 2003).
Document frequencies and the landmark count live in the inverted lists, so adding landmarks
only appends to the lists of their words; the weights follow at load time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass
class WordHistogram:
    """The distinct words of one image and how often each occurs."""

    words: np.ndarray  # (W,) int32, ascending
    counts: np.ndarray  # (W,) int32

    @classmethod
    def of(cls, word_ids: np.ndarray) -> WordHistogram:
        words, counts = np.unique(np.asarray(word_ids, dtype=np.int32), return_counts=True)
        return cls(words.astype(np.int32), counts.astype(np.int32))

    @property
    def total(self) -> int:
        return int(self.counts.sum())


class BowIndex:
    """An inverted index from words to the landmarks that contain them.

    Args:
        num_words: Size of the vocabulary.
    """

    def __init__(self, num_words: int) -> None:
        self.num_words = num_words
        self.landmark_ids = np.zeros(0, dtype=np.int64)
        self._histograms: list[WordHistogram] = []
        self._dirty = True
        # Built by _prepare: CSR of (word -> landmark rows, weights)
        self._starts = np.zeros(num_words + 1, dtype=np.int64)
        self._rows = np.zeros(0, dtype=np.int32)
        self._weights = np.zeros(0, dtype=np.float32)
        self._idf = np.zeros(num_words, dtype=np.float32)

    def __len__(self) -> int:
        return len(self._histograms)

    def add(self, landmark_id: int, histogram: WordHistogram) -> None:
        """Index one landmark."""
        self.landmark_ids = np.append(self.landmark_ids, np.int64(landmark_id))
        self._histograms.append(histogram)
        self._dirty = True

    def add_many(self, landmark_ids: Sequence[int], histograms: Sequence[WordHistogram]) -> None:
        self.landmark_ids = np.concatenate(
            [self.landmark_ids, np.asarray(landmark_ids, dtype=np.int64)]
        )
        self._histograms.extend(histograms)
        self._dirty = True

    def prepare(self) -> None:
        """Build the inverted lists now (otherwise the first query does)."""
        self._prepare()

    def histogram(self, landmark_id: int) -> WordHistogram:
        row = int(np.nonzero(self.landmark_ids == landmark_id)[0][0])
        return self._histograms[row]

    def document_frequency(self) -> np.ndarray:
        """(V,) number of indexed landmarks containing each word."""
        frequency = np.zeros(self.num_words, dtype=np.int64)
        for histogram in self._histograms:
            frequency[histogram.words] += 1
        return frequency

    def query(
        self, histogram: WordHistogram, top_k: int, candidate_ids: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The ``top_k`` landmarks most similar to ``histogram``, best first.

        Args:
            histogram: Words of the query image.
            top_k: How many to return.
            candidate_ids: Restrict the answer to these landmark ids (e.g. a neighbourhood).

        Returns:
            Landmark ids (K,) int64 and their scores (K,) in [0, 1], highest first; ties in
            score go to the lower landmark id.
        """
        self._prepare()
        scores = self.scores(histogram)
        if candidate_ids is not None and len(candidate_ids) < len(scores):
            allowed = np.zeros(len(scores), dtype=bool)
            allowed[self._rows_of(np.asarray(candidate_ids, dtype=np.int64))] = True
            scores[~allowed] = -1.0
        if top_k < len(scores):
            # Everything scoring at least the k-th best, then an exact ordering of those few.
            threshold = np.partition(scores, len(scores) - top_k)[len(scores) - top_k]
            rows = np.nonzero(scores >= threshold)[0]
        else:
            rows = np.arange(len(scores))
        order = rows[np.lexsort((self.landmark_ids[rows], -scores[rows]))]
        order = order[scores[order] >= 0][:top_k]
        return self.landmark_ids[order], scores[order]

    def _rows_of(self, landmark_ids: np.ndarray) -> np.ndarray:
        positions = np.searchsorted(self._sorted_ids, landmark_ids)
        positions = np.clip(positions, 0, len(self._sorted_ids) - 1)
        known = self._sorted_ids[positions] == landmark_ids
        return self._sorted_order[positions[known]]

    def scores(self, histogram: WordHistogram) -> np.ndarray:
        """(L,) L1 scores of every indexed landmark against the query histogram."""
        self._prepare()
        scores = np.zeros(len(self._histograms), dtype=np.float64)
        query_vector = self._idf[histogram.words] * histogram.counts
        norm = query_vector.sum()
        if norm <= 0 or not len(self._histograms):
            return scores
        query_vector = query_vector / norm
        starts, stops = self._starts[histogram.words], self._starts[histogram.words + 1]
        lengths = stops - starts
        if lengths.sum() == 0:
            return scores
        positions = np.repeat(starts - np.cumsum(lengths) + lengths, lengths) + np.arange(
            lengths.sum()
        )
        contributions = np.minimum(np.repeat(query_vector, lengths), self._weights[positions])
        return np.bincount(
            self._rows[positions], weights=contributions, minlength=len(self._histograms)
        )

    def _prepare(self) -> None:
        if not self._dirty:
            return
        count = len(self._histograms)
        frequency = self.document_frequency()
        with np.errstate(divide="ignore"):
            self._idf = np.where(
                frequency > 0, np.log(count / np.maximum(frequency, 1)), 0.0
            ).astype(np.float32)
        sizes = np.array([len(histogram.words) for histogram in self._histograms], dtype=np.int64)
        rows = np.repeat(np.arange(count, dtype=np.int32), sizes)
        words = (
            np.concatenate([h.words for h in self._histograms]) if count else np.zeros(0, np.int32)
        )
        counts = (
            np.concatenate([h.counts for h in self._histograms]) if count else np.zeros(0, np.int32)
        )
        weights = self._idf[words] * counts
        norms = np.bincount(rows, weights=weights, minlength=count)
        weights = (weights / np.maximum(norms[rows], 1e-12)).astype(np.float32)
        order = np.argsort(words, kind="stable")
        self._rows = rows[order]
        self._weights = weights[order]
        self._sorted_order = np.argsort(self.landmark_ids, kind="stable")
        self._sorted_ids = self.landmark_ids[self._sorted_order]
        self._starts = np.concatenate(
            [[0], np.cumsum(np.bincount(words, minlength=self.num_words))]
        ).astype(np.int64)
        self._dirty = False
