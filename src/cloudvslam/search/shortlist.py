"""Retrieval as a step of the search: a large round keeps only its most similar landmarks."""

from __future__ import annotations

from cloudvslam.config import RetrievalSettings
from cloudvslam.errors import ConfigError
from cloudvslam.retrieval.index import WordHistogram
from cloudvslam.retrieval.retriever import Retriever
from cloudvslam.search.planner import split
from cloudvslam.types import Features, SearchTask, Stage


class QueryWords:
    """The bag-of-words histogram of one query, computed the first time a round needs it."""

    def __init__(self, retriever: Retriever, features: Features) -> None:
        self._retriever = retriever
        self._features = features
        self._histogram: WordHistogram | None = None

    @property
    def histogram(self) -> WordHistogram:
        if self._histogram is None:
            self._histogram = self._retriever.histogram(self._features.descriptors)
        return self._histogram


class Shortlist:
    """Keeps the landmarks of a round that bag-of-words retrieval ranks highest.

    A neighbourhood round keeps its 9-part split (a part may become empty and is dropped); a
    whole-database round is split again into ``full_parts`` parts of consecutive ids.

    Args:
        retriever: The map's retriever, or None when the database has no vocabulary.
        settings: When to use retrieval and how many landmarks each round keeps.
        full_parts: Parts of a whole-database round.

    Raises:
        ConfigError: If retrieval is required (``always``) but there is no vocabulary.
    """

    def __init__(
        self, retriever: Retriever | None, settings: RetrievalSettings, full_parts: int
    ) -> None:
        if settings.mode == "always" and retriever is None:
            raise ConfigError("retrieval mode 'always' needs a database with a vocabulary")
        self.retriever = retriever
        self.settings = settings
        self.full_parts = full_parts

    def words(self, features: Features) -> QueryWords | None:
        """The lazily computed words of a query (None without a retriever)."""
        return None if self.retriever is None else QueryWords(self.retriever, features)

    def applies(self, landmark_count: int) -> bool:
        """Whether a round of this many landmarks is shortlisted."""
        mode = self.settings.mode
        if self.retriever is None or mode == "never":
            return False
        return mode == "always" or landmark_count > self.settings.brute_force_limit

    def select(
        self, tasks: list[SearchTask], stage: Stage, words: QueryWords | None
    ) -> list[SearchTask]:
        """The round's tasks restricted to the landmarks retrieval ranks highest."""
        landmark_ids = [landmark_id for task in tasks for landmark_id in task.landmark_ids]
        if words is None or self.retriever is None or not self.applies(len(landmark_ids)):
            return tasks
        keep = self.settings.full_top_k if stage is Stage.FULL else self.settings.top_k
        kept = set(self.retriever.rank(words.histogram, keep, landmark_ids))
        if stage is Stage.FULL:
            return split(kept, self.full_parts)
        selected = [
            SearchTask(task.part, tuple(i for i in task.landmark_ids if i in kept))
            for task in tasks
        ]
        return [task for task in selected if task.landmark_ids]
