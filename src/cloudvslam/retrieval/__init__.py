"""Bag-of-binary-words retrieval: vocabulary tree, inverted index, retriever."""

from cloudvslam.retrieval.index import BowIndex, WordHistogram
from cloudvslam.retrieval.vocabulary import Vocabulary, train_vocabulary

__all__ = ["BowIndex", "Vocabulary", "WordHistogram", "train_vocabulary"]
