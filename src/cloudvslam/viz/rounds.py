"""A frame's search rounds in the ground plane: every round's square and parts, as one
``Boxes2D`` at ``EntityLayout.rounds`` (one Rerun call a frame: a call's fixed cost, ~0.3 ms
of checking and converting in Python, is most of what a box costs).

Each box's label says what it is, so that a reader groups them again:

```
round <k> <stage> square                   the square of round k (absent for the whole database)
round <k> <stage> part <p>: <n> landmarks, <worker or "no answer">, <result>
```

Squares are white (the first) or orange (expanded); parts are coloured by the worker that
answered them (grey: no answer).
"""

from __future__ import annotations

import functools
import zlib

import numpy as np
import rerun as rr

from cloudvslam.types import Stage
from cloudvslam.viz.recording import EntityLayout, landmark_colours, packed_colours
from cloudvslam.viz.trace import RoundTrace, cell_bounds

_NO_ANSWER = (120, 120, 120)
_STAGE_COLOURS = {
    Stage.NEIGHBOURHOOD: (255, 255, 255),
    Stage.EXPANDED: (255, 190, 60),
    Stage.FULL: (255, 90, 200),
    Stage.LOCAL_MAP: (120, 220, 140),
    Stage.NONE: (200, 200, 200),
}


@functools.cache
def worker_colour(worker: str) -> int:
    """A stable packed colour (``packed_colours``) per worker label (the same in every frame
    and run); grey for no worker."""
    if not worker:
        return int(packed_colours(np.array([_NO_ANSWER]))[0])
    colour = landmark_colours(np.array([zlib.crc32(worker.encode()) % 997]))
    return int(packed_colours(colour)[0])


@functools.cache
def _stage_colour(stage: Stage) -> int:
    return int(packed_colours(np.array([_STAGE_COLOURS[stage]]))[0])


def log_rounds(
    stream: rr.RecordingStream,
    layout: EntityLayout,
    rounds: list[RoundTrace],
    landmark_uv: dict[int, np.ndarray],
    shown_before: bool,
) -> bool:
    """A frame's rounds as one ``Boxes2D`` (it replaces the frame before's); the entity is
    cleared instead where the frame has no rounds and the frame before showed some. Returns
    whether rounds are shown now. The whole-database round's parts are the bounds of their
    landmarks."""
    centers: list[np.ndarray] = []
    half_sizes: list[np.ndarray] = []
    colours: list[int] = []
    labels: list[str] = []
    for trace in rounds:
        head = f"round {trace.number} {trace.stage.value}"
        if trace.center_uv is not None and trace.radius_m is not None:
            centers.append(np.asarray(trace.center_uv, np.float64))
            half_sizes.append(np.full(2, trace.radius_m))
            colours.append(_stage_colour(trace.stage))
            labels.append(f"{head} square")
        for index, part in enumerate(trace.parts):
            low, high = _part_bounds(trace, part.part, part.landmark_ids, landmark_uv)
            centers.append((low + high) / 2.0)
            half_sizes.append((high - low) / 2.0)
            colours.append(worker_colour(part.worker if part.answered else ""))
            labels.append(f"{head} part {part.part}: {_part_result(trace, index)}")
    if not centers:
        if shown_before:
            stream.log(layout.rounds, rr.Clear(recursive=False))
        return False
    stream.log(
        layout.rounds,
        rr.Boxes2D(
            centers=np.array(centers),
            half_sizes=np.array(half_sizes),
            colors=np.array(colours, np.uint32),
            labels=labels,
            show_labels=False,
        ),
    )
    return True


def _part_bounds(
    trace: RoundTrace, part: int, landmark_ids: tuple[int, ...], landmark_uv: dict[int, np.ndarray]
) -> np.ndarray:
    """(2, 2) corners of a part: its cell of the square, or the bounds of its landmarks."""
    if trace.center_uv is not None and trace.radius_m is not None:
        return cell_bounds(trace.center_uv, trace.radius_m, trace.grid, part)
    known = [landmark_uv[landmark_id] for landmark_id in landmark_ids if landmark_id in landmark_uv]
    if not known:
        return np.zeros((2, 2))
    points = np.array(known)
    return np.array([points.min(axis=0), points.max(axis=0)])


def _part_result(trace: RoundTrace, index: int) -> str:
    """``<n> landmarks, <worker>, <result>`` of a round's part."""
    part = trace.parts[index]
    where = part.worker or "no answer"
    result = part.error or (
        f"{part.best_inliers} inliers (landmark {part.best_landmark_id})"
        if part.best_landmark_id is not None
        else "no candidate"
    )
    return f"{len(part.landmark_ids)} landmarks, {where}, {result}"
