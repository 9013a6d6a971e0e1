"""The recording of a run, read back with the Rerun SDK: one row per frame where the frame log
has one, the search's rounds and parts as the search ran them, the map, the paths."""

from __future__ import annotations

import json
import shutil
import sys

import cv2
import numpy as np
import pytest
from testing.rrd_rows import at_frame, cleared, read_rows, rounds_at

from cloudvslam.database import LandmarkMap
from cloudvslam.errors import ConfigError
from cloudvslam.results import read_frame_log
from cloudvslam.search.plane import GroundPlane
from cloudvslam.types import Camera, LocalizationResult, Stage, Status
from cloudvslam.viz import require_rerun
from cloudvslam.viz.frames import FrameRecorder, FrameView
from cloudvslam.viz.live import LiveLogger, open_file_stream
from cloudvslam.viz.recording import (
    JPEG_QUALITY,
    LATENCY_SERIES,
    MAP_KEYFRAMES,
    MAP_LANDMARKS,
    PLANE_LANDMARKS,
    EntityLayout,
    ImageUndistortion,
    log_query_image,
)
from cloudvslam.viz.trace import PartTrace, RoundTrace
from cloudvslam.viz.view import record_run

ROBOT = EntityLayout("robot")
GREEN = (40, 200, 80)


def rgb(packed: int) -> tuple[int, int, int]:
    """Rerun's 0xRRGGBBAA colour as (r, g, b)."""
    return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255


def test_every_frame_has_its_scalars_on_the_frame_timeline(live_run):
    rows = read_rows(live_run.rrd)
    rounds = rows[f"/{ROBOT.metric('rounds')}"]
    inliers = rows[f"/{ROBOT.metric('inliers')}"]
    latency = rows[f"/{ROBOT.metric('latency_ms')}"]
    total = LATENCY_SERIES.index("total")
    frames = [result.frame_index for result in live_run.results]
    assert [at for at, _ in rounds] == frames
    assert [values["Scalars:scalars"][0] for _, values in rounds] == [
        result.rounds for result in live_run.results
    ]
    assert [values["Scalars:scalars"][0] for _, values in inliers] == [
        result.inliers for result in live_run.results
    ]
    assert [
        values["Scalars:scalars"][total] for at, values in latency if at is not None
    ] == pytest.approx([result.timings_ms["total"] for result in live_run.results])
    assert len(rows[f"/{ROBOT.image}"]) == len(frames)


def test_the_rounds_and_their_parts_are_the_searchs(live_run):
    rows = read_rows(live_run.rrd)
    stages = {trace.stage for trace in live_run.rounds}
    assert {"full", "neighbourhood", "expanded"} <= stages  # the run shows every kind
    for result in live_run.results:
        traced = [trace for trace in live_run.rounds if trace.frame_index == result.frame_index]
        logged = rounds_at(rows, ROBOT, result.frame_index)  # a frame's replace the last's
        assert sorted(logged) == list(range(result.rounds)) == list(range(len(traced)))
        for number, trace in enumerate(traced):
            shown = logged[number]
            assert shown.stage == trace.stage
            assert [part.part for part in shown.parts] == list(trace.parts)
            if trace.radius_m is None:  # the whole database: parts only
                assert shown.square is None
            else:
                assert shown.square is not None
                assert shown.square[1] == [pytest.approx(trace.radius_m)] * 2


def test_a_frame_without_rounds_clears_the_frame_befores(tmp_path):
    parts = (PartTrace(0, (1, 2), "w1@n", 12, 1, None), PartTrace(3, (4,), "", 0, None, "lost"))
    centre = np.array([1.0, 2.0])
    square = RoundTrace(0, 0, Stage.NEIGHBOURHOOD, centre, 0.5, 3, parts, 1, 12, None, None)
    stream = open_file_stream(tmp_path / "rounds.rrd")
    recorder = FrameRecorder(stream, ROBOT, _flat_plane())
    for index, rounds in enumerate(([square], [], [], [square])):
        recorder.record(FrameView(LocalizationResult(index, index, Status.LOST), rounds=rounds))
    recorder.finish()
    stream.disconnect()
    rows = read_rows(tmp_path / "rounds.rrd")
    shown = [rounds_at(rows, ROBOT, index) for index in range(4)]
    assert [sorted(rounds) for rounds in shown] == [[0], [], [], [0]]
    assert [cleared(rows, f"/{ROBOT.rounds}", index) for index in range(4)] == [
        False, True, False, False
    ]  # fmt: skip
    [first] = shown[0].values()
    # Parts 0 and 3 of a 3 x 3 cut of the 1 m square centred at (1, 2): cells 1/3 m wide.
    assert first.square == ([1.0, 2.0], [0.5, 0.5])
    assert [(part.part, part.worker) for part in first.parts] == [(0, "w1@n"), (3, "no answer")]
    sixth = 1.0 / 6.0
    assert first.parts[0].center == pytest.approx([0.5 + sixth, 1.5 + sixth])
    assert first.parts[1].center == pytest.approx([0.5 + sixth, 1.5 + 3 * sixth])
    assert first.parts[1].half_size == pytest.approx([sixth, sixth])


def test_each_part_names_the_worker_the_frame_log_names(live_run):
    rows = read_rows(live_run.rrd)
    for result in live_run.results:
        answered = set()
        for shown in rounds_at(rows, ROBOT, result.frame_index).values():
            for part in shown.parts:
                answered.add(f"{shown.stage[0]}{part.part}:{part.worker}")
        assert answered == set(result.workers.split())


def test_inliers_of_the_best_candidate_are_green(live_run):
    rows = read_rows(live_run.rrd)
    for result in live_run.results:
        [keypoints] = at_frame(rows, f"/{ROBOT.keypoints}", result.frame_index)
        colours = [rgb(colour) for colour in keypoints["Points2D:colors"]]
        assert len(colours) == result.num_features
        assert colours.count(GREEN) == result.inliers


def test_the_map_and_the_paths(live_run, small_room_db):
    rows = read_rows(live_run.rrd)
    landmark_map = LandmarkMap.load(small_room_db)
    [(_, points)] = rows[f"/{MAP_LANDMARKS}"]
    assert (
        len(points["Points3D:positions"])
        == np.all(np.isfinite(landmark_map.points_world), axis=1).sum()
    )
    keyframes = {entity for entity in rows if entity.startswith(f"/{MAP_KEYFRAMES}/")}
    assert keyframes == {f"/{MAP_KEYFRAMES}/{landmark_id}" for landmark_id in landmark_map.ids}
    assert len(rows[f"/{PLANE_LANDMARKS}"][0][1]["Points2D:positions"]) == len(landmark_map)
    localized = sum(result.status is Status.OK for result in live_run.results)
    [(_, estimate)] = rows[f"/{ROBOT.path_3d('estimate')}"]
    [(_, truth)] = rows[f"/{ROBOT.path_3d('truth')}"]
    assert len(estimate["LineStrips3D:strips"]) == localized - 1
    assert len(truth["LineStrips3D:strips"]) == len(live_run.results) - 1


def test_tracing_changes_nothing_of_the_run(live_run, results_folder):
    logged = read_frame_log(results_folder / "frames.csv")
    fields = ("frame_index", "status", "stage", "rounds", "inliers", "workers")
    assert [[getattr(result, name) for name in fields] for result in live_run.results] == [
        [getattr(result, name) for name in fields] for result in logged
    ]


def test_a_results_folder_is_rebuilt_with_the_same_rounds(live_run, results_folder, tmp_path):
    path = tmp_path / "rebuilt.rrd"
    stream = open_file_stream(path)
    notes = record_run(stream, results_folder)
    stream.disconnect()
    assert any("replanned" in note for note in notes)
    rebuilt, live = read_rows(path), read_rows(live_run.rrd)
    for result in live_run.results:
        frame = result.frame_index
        replanned, searched = rounds_at(rebuilt, ROBOT, frame), rounds_at(live, ROBOT, frame)
        assert replanned.keys() == searched.keys()
        for number, shown in replanned.items():
            if searched[number].square is None:
                continue  # the whole database: the shortlist (not replayed) picked its parts
            assert shown.square is not None
            assert np.allclose(shown.square, searched[number].square)
            for name in ("center", "half_size"):
                assert np.allclose(_boxes(shown, name), _boxes(searched[number], name))
            assert _workers(shown) == _workers(searched[number])
        [keypoints] = at_frame(rebuilt, f"/{ROBOT.keypoints}", frame)
        assert {rgb(colour) for colour in keypoints["Points2D:colors"]} == {(200, 200, 200)}
    assert "/notes" in rebuilt


def _workers(shown) -> list[str]:
    """Each part's worker (the replanned labels know no inliers)."""
    return [part.worker for part in shown.parts]


def _boxes(shown, name: str) -> list[list[float]]:
    return [getattr(part, name) for part in shown.parts]


def test_a_run_whose_dataset_and_map_moved_is_shown_from_its_log(results_folder, tmp_path):
    moved = tmp_path / "run"
    shutil.copytree(results_folder, moved)
    config = json.loads((moved / "config.json").read_text())
    config["run"]["dataset"] = str(tmp_path / "gone")
    config["run"]["database"] = str(tmp_path / "gone.db")
    (moved / "config.json").write_text(json.dumps(config))
    stream = open_file_stream(tmp_path / "moved.rrd")
    notes = record_run(stream, moved)
    stream.disconnect()
    assert [note.split(":")[0] for note in notes[:2]] == ["dataset not shown", "map not shown"]
    rows = read_rows(tmp_path / "moved.rrd")
    logged = read_frame_log(moved / "frames.csv")
    assert [values["Scalars:scalars"] for _, values in rows[f"/{ROBOT.metric('rounds')}"]] == [
        [result.rounds] for result in logged
    ]
    assert f"/{ROBOT.image}" not in rows and f"/{MAP_LANDMARKS}" not in rows


def test_each_robot_of_a_fleet_has_its_own_tree(tmp_path):
    path = tmp_path / "fleet.rrd"
    stream = open_file_stream(path)
    for robot, frames in (("alpha", 3), ("beta/2", 2)):
        recorder = FrameRecorder(stream, EntityLayout(robot), _flat_plane())
        for index in range(frames):
            result = LocalizationResult(index, index * 10**8, Status.LOST, rounds=1)
            recorder.record(FrameView(result))
        recorder.flush()  # the scalars it gathered (FrameColumns) are sent
    stream.disconnect()
    rows = read_rows(path)
    assert len(rows["/metrics/robots/alpha/rounds"]) == 3
    assert len(rows["/metrics/robots/beta\\/2/rounds"]) == 2  # a slash stays in the name


def test_a_broken_logger_never_stops_the_run(tmp_path, caplog):
    class Broken(FrameRecorder):
        def record(self, view):
            raise RuntimeError("disk full")

    stream = open_file_stream(tmp_path / "broken.rrd")
    logger = LiveLogger(Broken(stream, EntityLayout(), _flat_plane()))
    for index in range(3):
        logger.progress(index + 1, 3, LocalizationResult(index, index, Status.LOST))
    logger.close()
    stream.disconnect()
    assert isinstance(logger.failure, RuntimeError)
    assert "disk full" in caplog.text


def test_the_image_is_undistorted_as_opencv_undistorts_it(tmp_path):
    """The maps computed once give cv2.undistort's image, frame after frame."""
    camera = Camera(160, 120, 140.0, 141.0, 80.5, 59.5, k1=-0.13, k2=0.09, p1=0.001)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (120, 160, 3), dtype=np.uint8) for _ in range(2)]
    stream = open_file_stream(tmp_path / "images.rrd")
    undistortion = ImageUndistortion(camera)
    for index, image in enumerate(images):
        stream.set_time("frame", sequence=index)
        log_query_image(stream, ROBOT, image, undistortion)
    stream.disconnect()
    logged = [
        values["EncodedImage:blob"][0]
        for _, values in read_rows(tmp_path / "images.rrd")[f"/{ROBOT.image}"]
    ]
    for image, blob in zip(images, logged, strict=True):
        expected = cv2.undistort(image, camera.matrix(), camera.distortion)
        assert not np.array_equal(expected, image)  # the lens does distort
        _, jpeg = cv2.imencode(".jpg", expected, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        assert bytes(blob) == jpeg.tobytes()


def test_without_rerun_the_message_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun raises ImportError
    with pytest.raises(ConfigError) as raised:
        require_rerun()
    assert "pip install 'cloudvslam[viz]'" in str(raised.value)
    assert "\n" not in str(raised.value)


def _flat_plane() -> GroundPlane:
    return GroundPlane(np.zeros(3), np.eye(3)[:2])
