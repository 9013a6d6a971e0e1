"""An ``.rrd`` read back with the Rerun SDK's chunk reader: every row of every entity."""

from __future__ import annotations

from collections import defaultdict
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
