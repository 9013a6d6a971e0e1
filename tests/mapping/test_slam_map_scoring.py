"""A run on a SLAM map, scored against ground truth: the map lives in a frame of its own, so
`localize`'s summary and plot and `evaluate` score it after the map's own alignment onto the
ground truth (fitted on its keyframes, never on the queries), say so, and ask for `--align`
when the map is gone."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from mapping_helpers import NoTruth

from cloudvslam.building import build_database
from cloudvslam.config import LocalizationConfig
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.errors import DatasetError
from cloudvslam.evaluation import MAP_FIT
from cloudvslam.pipeline import evaluate_path, localize_dataset
from cloudvslam.results import CONFIG_FILE, METRICS_FILE, read_json


@pytest.fixture(scope="module")
def slam_run(small_room, small_room_lap, tmp_path_factory):
    folder = tmp_path_factory.mktemp("slam_run")
    database = folder / "map.db"
    build_database(
        NoTruth(open_dataset(small_room)),
        database,
        selection=FrameSelection(0, small_room_lap),
        poses="slam",
    )
    queries = FrameSelection(small_room_lap, small_room_lap + 45, 3)
    run = localize_dataset(small_room, database, folder / "run", LocalizationConfig(), queries)
    return run, database


def test_localize_scores_a_slam_map_after_its_own_alignment(slam_run):
    run, _ = slam_run
    evaluation = run.evaluation
    assert evaluation.aligned and evaluation.alignment_fit == MAP_FIT
    assert evaluation.success_of_queries["10cm_10deg"] > 0.9  # a map from the images alone
    assert evaluation.translation_m.median < 0.05
    # Unaligned, the same run is off by the map's whole frame (it starts at its first camera).
    assert evaluation.ate_rmse_m > 0.2
    metrics = read_json(run.out / METRICS_FILE)
    assert metrics["map_alignment"]["keyframes"] >= 10
    assert metrics["map_alignment"]["rmse_m"] < 0.03
    assert read_json(run.out / CONFIG_FILE)["run"]["map_poses"] == "slam"


def test_evaluate_reproduces_it_and_asks_for_align_without_the_map(slam_run, small_room, tmp_path):
    run, database = slam_run
    again = evaluate_path(run.out, small_room)
    assert again.alignment_fit == MAP_FIT
    assert again.success_of_queries == run.evaluation.success_of_queries
    np.testing.assert_allclose(again.translation_m.median, run.evaluation.translation_m.median)
    moved = tmp_path / "elsewhere.db"
    shutil.move(database, moved)
    try:
        with pytest.raises(DatasetError, match=r"built by SLAM.*pass --align"):
            evaluate_path(run.out, small_room)
        fitted = evaluate_path(run.out, small_room, align=True)  # on the run itself
        assert fitted.aligned and fitted.alignment_fit == "positions"
        assert fitted.success_of_queries["10cm_10deg"] > 0.9
    finally:
        shutil.move(moved, database)
