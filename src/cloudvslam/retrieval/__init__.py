"""Bag-of-binary-words retrieval: vocabulary tree, inverted index, indexing a map, retriever.

Retrieval does not import the landmark store (``cloudvslam.database``); the store calls
``indexing`` and the retriever loads from anything shaped like ``retriever.IndexedMap``.
"""

from cloudvslam.retrieval.index import BowIndex, WordHistogram
from cloudvslam.retrieval.indexing import automatic_depth, histogram_of, index_landmarks
from cloudvslam.retrieval.vocabulary import Vocabulary, train_vocabulary

__all__ = [
    "BowIndex",
    "Vocabulary",
    "WordHistogram",
    "automatic_depth",
    "histogram_of",
    "index_landmarks",
    "train_vocabulary",
]
