"""A few frames of the small room localized with the viewer on, and the recordings read back
with the Rerun SDK (its chunk reader: every row of every entity, with its frame)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest
from small_run import SETTINGS, frames_of

from cloudvslam.assembly import load_map, make_localizer, started_backend
from cloudvslam.config import LocalizationConfig
from cloudvslam.datasets import open_dataset
from cloudvslam.pipeline import localize_dataset
from cloudvslam.playback import run_sequence
from cloudvslam.types import LocalizationResult


@dataclass
class TracedRound:
    """A round as the search's trace hook saw it (independent of the viewer's records)."""

    frame_index: int
    stage: str
    parts: tuple[int, ...]
    radius_m: float | None


@dataclass
class LiveRun:
    rrd: Path
    results: list[LocalizationResult]
    rounds: list[TracedRound]


class _Tee:
    """Passes each round to the viewer's recorder and keeps its own plain copy."""

    def __init__(self, recorder) -> None:
        self.recorder = recorder
        self.rounds: list[TracedRound] = []

    def round_done(self, query, plan, answer, ranked) -> None:
        parts = tuple(task.part for task in plan.tasks)
        self.rounds.append(TracedRound(query.frame_index, plan.stage.value, parts, plan.radius_m))
        self.recorder.round_done(query, plan, answer, ranked)


@pytest.fixture(scope="session")
def live_run(small_room, small_room_db, small_room_lap, tmp_path_factory) -> LiveRun:
    """The frames localized with ``--viz rrd``'s session (its logger thread, its trace)."""
    from cloudvslam.viz.session import start_viz

    config = LocalizationConfig.model_validate(SETTINGS)
    selection = frames_of(small_room_lap)
    out = tmp_path_factory.mktemp("viz_live") / "run"
    session = start_viz("rrd", out, small_room, small_room_db, selection, config.search.plane)
    loaded = load_map(small_room_db)
    with started_backend(config, small_room_db, loaded) as backend:
        localizer = make_localizer(loaded, config, backend)
        tee = _Tee(session.logger.search_recorder)
        localizer.search.trace = tee
        record = run_sequence(
            open_dataset(small_room),
            localizer,
            selection,
            progress=session.logger.progress,
            with_depth=localizer.needs_depth,  # as ``localize`` runs it
        )
    out.mkdir()
    rrd = session.close(out)
    assert rrd == out / "recording.rrd"
    assert session.logger.cpu_s > 0  # the logger thread's CPU time, for bench_localization
    return LiveRun(rrd, record.results, tee.rounds)


@pytest.fixture(scope="session")
def results_folder(small_room, small_room_db, small_room_lap, tmp_path_factory) -> Path:
    """The same frames localized by ``localize`` (no viewer): a results folder."""
    out = tmp_path_factory.mktemp("viz_run") / "run"
    config = LocalizationConfig.model_validate(SETTINGS)
    localize_dataset(small_room, small_room_db, out, config, frames_of(small_room_lap))
    return out
