import numpy as np
import pytest

from cloudvslam.retrieval.index import BowIndex, WordHistogram
from cloudvslam.retrieval.vocabulary import train_vocabulary


def clustered_descriptors(centres=40, per_centre=60, flip_probability=0.04, seed=0):
    """Descriptors around random centres: each is its centre with a few bits flipped."""
    rng = np.random.default_rng(seed)
    centre_bits = rng.integers(0, 2, (centres, 256), dtype=np.uint8)
    labels = np.repeat(np.arange(centres), per_centre)
    bits = centre_bits[labels] ^ (rng.random((len(labels), 256)) < flip_probability).astype(
        np.uint8
    )
    return np.packbits(bits, axis=1), labels


def test_descriptors_of_one_cluster_share_words_and_clusters_do_not():
    descriptors, labels = clustered_descriptors()
    vocabulary = train_vocabulary(descriptors, branching=8, depth=2, seed=1)
    assert vocabulary.num_words >= 40
    words = vocabulary.quantize(descriptors)
    # Each centre's descriptors should land (mostly) in one word of its own.
    majority = {}
    purity = []
    for label in range(40):
        values, counts = np.unique(words[labels == label], return_counts=True)
        majority[label] = values[np.argmax(counts)]
        purity.append(counts.max() / counts.sum())
    assert np.mean(purity) > 0.9
    assert len(set(majority.values())) >= 36  # distinct centres, distinct words


def test_quantize_is_deterministic_and_chunk_independent():
    descriptors, _ = clustered_descriptors(seed=3)
    vocabulary = train_vocabulary(descriptors, branching=5, depth=3, seed=2)
    again = train_vocabulary(descriptors, branching=5, depth=3, seed=2)
    np.testing.assert_array_equal(vocabulary.centroids, again.centroids)
    whole = vocabulary.quantize(descriptors)
    pieces = np.concatenate(
        [vocabulary.quantize(descriptors[i : i + 7]) for i in range(0, len(descriptors), 7)]
    )
    np.testing.assert_array_equal(whole, pieces)


def test_small_training_sets_give_one_word_per_descriptor():
    descriptors, _ = clustered_descriptors(centres=3, per_centre=2)
    vocabulary = train_vocabulary(descriptors, branching=10, depth=3)
    assert vocabulary.num_words == 6
    assert sorted(vocabulary.quantize(descriptors)) == list(range(6))


def test_l1_score_against_hand_computed_values():
    # 3 landmarks over 4 words. idf = log(3 / df): word 0 in all (idf 0), word 1 in two
    # landmarks (log 1.5), words 2 and 3 in one (log 3).
    index = BowIndex(4)
    index.add(10, WordHistogram(np.array([0, 1]), np.array([2, 1])))
    index.add(11, WordHistogram(np.array([0, 1, 2]), np.array([1, 1, 1])))
    index.add(12, WordHistogram(np.array([0, 3]), np.array([1, 3])))
    query = WordHistogram(np.array([1, 2]), np.array([1, 1]))
    a, b = np.log(1.5), np.log(3.0)
    q = np.array([a, b]) / (a + b)  # query weights of words 1 and 2
    expected = {
        10: min(q[0], 1.0),  # landmark 10: only word 1 has weight, normalised to 1
        11: min(q[0], a / (a + b)) + min(q[1], b / (a + b)),
        12: 0.0,
    }
    ids, scores = index.query(query, top_k=3)
    assert ids.tolist() == [11, 10, 12]
    for landmark_id, score in zip(ids, scores, strict=True):
        assert score == pytest.approx(expected[int(landmark_id)])
    restricted, _ = index.query(query, top_k=3, candidate_ids=np.array([10, 12]))
    assert restricted.tolist() == [10, 12]


def test_an_index_grown_one_landmark_at_a_time_scores_like_one_built_at_once():
    rng = np.random.default_rng(5)
    histograms = [WordHistogram.of(rng.integers(0, 50, 40)) for _ in range(30)]
    at_once = BowIndex(50)
    at_once.add_many(list(range(30)), histograms)
    grown = BowIndex(50)
    query = WordHistogram.of(rng.integers(0, 50, 40))
    for landmark_id, histogram in enumerate(histograms):
        grown.add(landmark_id, histogram)
        grown.scores(query)  # used between additions
    np.testing.assert_allclose(grown.scores(query), at_once.scores(query))
