"""Retrieval on synthetic scenes, and the index in the database file across additions."""

import sqlite3

import numpy as np
import pytest

from cloudvslam.building import add_to_database, build_database
from cloudvslam.database import LandmarkDatabase, LandmarkMap
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.features import FeatureExtractor
from cloudvslam.retrieval.index import WordHistogram
from cloudvslam.retrieval.retriever import Retriever


def test_retrieval_finds_the_true_place(small_room, small_room_db, small_room_lap):
    dataset = open_dataset(small_room)
    with LandmarkDatabase(small_room_db) as database:
        retriever = Retriever.from_database(database)
        ids, poses = database.poses()
        extractor = FeatureExtractor.from_settings(database.feature_settings)
    positions = poses[:, :3, 3]
    hits, queries = 0, 0
    for index in range(small_room_lap, len(dataset), 3):
        frame = dataset.load_frame(index, with_depth=False)
        ranked = retriever.rank(
            retriever.histogram(extractor.extract(frame.color_bgr).descriptors), top_k=3
        )
        # The true place: the landmark nearest in position and viewing direction.
        distance = np.linalg.norm(positions - frame.world_from_cam[:3, 3], axis=1)
        facing = poses[:, :3, 2] @ frame.world_from_cam[:3, 2]
        true_place = int(ids[np.argmin(distance - 0.5 * facing)])
        hits += true_place in ranked
        queries += 1
    assert queries >= 30
    assert hits / queries >= 0.9


def test_added_landmarks_are_indexed_with_the_stored_vocabulary(
    small_room, small_room_lap, tmp_path
):
    dataset = open_dataset(small_room)
    path = tmp_path / "map.db"
    half = small_room_lap // 2
    build_database(dataset, path, selection=FrameSelection(0, half))
    before = LandmarkDatabase(path)
    vocabulary = before.vocabulary()
    old_ids, old_histograms = before.word_histograms()
    before.close()

    summary = add_to_database(dataset, path, FrameSelection(half, small_room_lap))
    assert summary.landmarks > 5
    with LandmarkDatabase(path) as after:
        np.testing.assert_array_equal(
            after.vocabulary().centroids, vocabulary.centroids
        )  # not retrained
        ids, histograms = after.word_histograms()
        assert len(ids) == len(after) == len(old_ids) + summary.landmarks
        for landmark_id, histogram in zip(ids, histograms, strict=True):
            expected = WordHistogram.of(
                vocabulary.quantize(after.read_landmark(int(landmark_id)).features.descriptors)
            )
            np.testing.assert_array_equal(histogram.words, expected.words)
            np.testing.assert_array_equal(histogram.counts, expected.counts)
        for landmark_id, histogram in zip(old_ids, old_histograms, strict=True):
            np.testing.assert_array_equal(
                after.word_histograms()[1][int(np.nonzero(ids == landmark_id)[0][0])].words,
                histogram.words,
            )
        # A query from the added part finds an added landmark first.
        retriever = Retriever.from_database(after)
        added = set(int(i) for i in ids) - set(int(i) for i in old_ids)
        landmark_map = LandmarkMap.load(path)
        probe = landmark_map.landmark(max(added))
        assert retriever.rank(retriever.histogram(probe.features.descriptors), top_k=1) == [
            max(added)
        ]


def test_a_failed_addition_leaves_the_database_as_it_was(small_room, tmp_path):
    dataset = open_dataset(small_room)
    path = tmp_path / "map.db"
    build_database(dataset, path, selection=FrameSelection(0, 30))
    with LandmarkDatabase(path) as database:
        count, histograms = len(database), len(database.word_histograms()[0])

    class InterruptedDataset(type(dataset)):
        """The same sequence, with Ctrl-C pressed while frame 50 is read."""

        def load_frame(self, index, *, with_depth=True):
            if index >= 50:
                raise KeyboardInterrupt
            return super().load_frame(index, with_depth=with_depth)

    with pytest.raises(KeyboardInterrupt):
        add_to_database(InterruptedDataset(small_room), path, FrameSelection(30, 90))
    with LandmarkDatabase(path) as database:
        assert len(database) == count and len(database.word_histograms()[0]) == histograms
        assert database.integrity_problems() == []
    connection = sqlite3.connect(path)
    assert connection.execute("SELECT value FROM metadata WHERE key = 'landmark_count'").fetchone()[
        0
    ] == str(count)
