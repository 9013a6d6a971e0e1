"""An ``.rrd`` read back with the Rerun SDK's chunk reader: every row of every entity."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cloudvslam.viz.recording import EntityLayout

Rows = dict[str, list[tuple[int | None, dict]]]


def read_rows(path: Path) -> Rows:
    """Every entity's rows of an ``.rrd``: (frame or None for static, {column: value})."""
    from rerun.chunk import RrdReader

    rows: Rows = defaultdict(list)
    for chunk in RrdReader(path).stream().to_chunks():
        table = chunk.to_record_batch().to_pydict()
        frames = table.get("frame", [None] * chunk.num_rows)
        for row in range(chunk.num_rows):
            values = {name: column[row] for name, column in table.items() if ":" in name}
            rows[chunk.entity_path].append((frames[row], values))
    for entity_rows in rows.values():
        entity_rows.sort(key=lambda row: -1 if row[0] is None else row[0])
    return dict(rows)


def at_frame(rows: Rows, entity: str, frame: int) -> list[dict]:
    return [values for at, values in rows.get(entity, []) if at == frame]


def frames_and_rounds(rows: Rows, layout: EntityLayout) -> list[tuple[int | None, float]]:
    """(frame, search rounds) of every frame one robot's recording logged."""
    return [
        (at, values["Scalars:scalars"][0]) for at, values in rows[f"/{layout.metric('rounds')}"]
    ]


@dataclass
class PartBox:
    """One part of a round as its box was logged."""

    part: int
    center: list[float]
    half_size: list[float]
    worker: str  # "no answer" where none came
    label: str


@dataclass
class RoundBoxes:
    """One round of a frame as its boxes were logged (``EntityLayout.rounds``)."""

    stage: str
    square: tuple[list[float], list[float]] | None = None  # centre, half size; None: none
    parts: list[PartBox] = field(default_factory=list)


def rounds_at(rows: Rows, layout: EntityLayout, frame: int) -> dict[int, RoundBoxes]:
    """The rounds one robot showed at ``frame``, by number, from their boxes' labels
    (``round <k> <stage> square`` / ``round <k> <stage> part <p>: <n> landmarks, <worker>,
    <result>``); none where the frame logged none or cleared them."""
    found: dict[int, RoundBoxes] = {}
    for values in at_frame(rows, f"/{layout.rounds}", frame):
        if values.get("Boxes2D:half_sizes") is None:
            continue  # a clear
        for center, half_size, label in zip(
            values["Boxes2D:centers"],
            values["Boxes2D:half_sizes"],
            values["Boxes2D:labels"],
            strict=True,
        ):
            head, _, result = label.partition(": ")
            word, number, stage, kind, *part = head.split(" ")
            assert word == "round" and kind in ("square", "part"), label
            shown = found.setdefault(int(number), RoundBoxes(stage))
            if kind == "square":
                shown.square = (center, half_size)
            else:
                worker = result.split(", ")[1]
                shown.parts.append(PartBox(int(part[0]), center, half_size, worker, label))
    return found


def cleared(rows: Rows, entity: str, frame: int) -> bool:
    """Whether ``entity`` was cleared at ``frame``."""
    return any(
        values.get("Clear:is_recursive") is not None for values in at_frame(rows, entity, frame)
    )


def assert_node_recording(out: Path) -> int:
    """A ROS node's ``--out OUT --viz rrd`` recording against its results folder: every frame
    of ``OUT/frames.csv`` that was not dropped is logged with its search rounds and its image,
    the map is there, and no staging file is left beside ``OUT``. Returns those frames' count.
    """
    from cloudvslam.results import read_frame_log
    from cloudvslam.types import Status
    from cloudvslam.viz.recording import MAP_LANDMARKS, EntityLayout

    logged = [row for row in read_frame_log(out / "frames.csv") if row.status is not Status.DROPPED]
    rows = read_rows(out / "recording.rrd")
    robot = EntityLayout("robot")
    assert frames_and_rounds(rows, robot) == [(row.frame_index, row.rounds) for row in logged]
    assert [at for at, _ in rows[f"/{robot.image}"]] == [row.frame_index for row in logged]
    assert f"/{MAP_LANDMARKS}" in rows
    assert not [path for path in out.parent.iterdir() if ".viz-" in path.name]
    return len(logged)
