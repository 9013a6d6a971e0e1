"""The entity layout of a cloudvslam recording, and the functions that log into it.

Three spaces, each with one subtree per robot (so a fleet's robots show and hide by name):

```
world/map/landmarks                      Points3D, static: the map's points, coloured by landmark
world/map/keyframes/<id>                 Transform3D + Pinhole, static: the keyframes' frusta
world/robots/<robot>/camera              Transform3D: the estimated pose (+ its Pinhole)
world/robots/<robot>/camera/image        EncodedImage: the query frame (undistorted)
world/robots/<robot>/camera/image/keypoints  Points2D: inliers green, outliers red (or grey)
world/robots/<robot>/position            Points3D: this frame's estimate, coloured by error
world/robots/<robot>/path/estimate|truth LineStrips3D, static: the whole paths
plane/map/landmarks                      Points2D, static: keyframe positions in the ground plane
plane/robots/<robot>/search/round_<k>/square  Boxes2D: round k's neighbourhood
plane/robots/<robot>/search/round_<k>/parts   Boxes2D: its parts, coloured by worker
plane/robots/<robot>/position            Points2D: this frame's estimate, coloured by error
metrics/robots/<robot>/latency_ms       Scalars: one series per stage (``LATENCY_SERIES``)
metrics/robots/<robot>/{inliers,rounds,dropped}  Scalars
```

Every per-frame entity is logged on the ``frame`` timeline (the frame's index) and the
``time`` timeline (its capture time). The rounds of the frame before are cleared at each
frame, so a frame shows its own rounds only.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.search.plane import GroundPlane
from cloudvslam.types import TIMING_STAGES, Camera, LocalizationResult, Stage, Status
from cloudvslam.viz.trace import RoundTrace, cell_bounds

FRAME_TIMELINE = "frame"
TIME_TIMELINE = "time"
MAP_LANDMARKS = "world/map/landmarks"
MAP_KEYFRAMES = "world/map/keyframes"
PLANE_LANDMARKS = "plane/map/landmarks"
MAX_MAP_POINTS = 200_000  # more are thinned evenly: the viewer stays responsive
ERROR_SCALE_M = 0.5  # errors from 0 (green) to this (red) and beyond
JPEG_QUALITY = 85
LATENCY_SERIES = (*TIMING_STAGES, "end_to_end")  # the series of ``latency_ms``, in order

_INLIER = (40, 200, 80)
_OUTLIER = (230, 60, 50)
_PLAIN = (200, 200, 200)
_NO_ANSWER = (120, 120, 120)
_STAGE_COLOURS = {
    Stage.NEIGHBOURHOOD: (255, 255, 255),
    Stage.EXPANDED: (255, 190, 60),
    Stage.FULL: (255, 90, 200),
}


@dataclass(frozen=True)
class EntityLayout:
    """Where one robot's entities go (see the module docstring)."""

    robot: str = "robot"
    _part: str = field(init=False, repr=False, default="")

    def __post_init__(self) -> None:
        object.__setattr__(self, "_part", rr.escape_entity_path_part(self.robot))

    @property
    def camera(self) -> str:
        return f"world/robots/{self._part}/camera"

    @property
    def image(self) -> str:
        return f"{self.camera}/image"

    @property
    def keypoints(self) -> str:
        return f"{self.image}/keypoints"

    @property
    def position_3d(self) -> str:
        return f"world/robots/{self._part}/position"

    @property
    def position_2d(self) -> str:
        return f"plane/robots/{self._part}/position"

    def path_3d(self, which: str) -> str:
        """``which``: ``estimate`` or ``truth``."""
        return f"world/robots/{self._part}/path/{which}"

    @property
    def search(self) -> str:
        return f"plane/robots/{self._part}/search"

    def round(self, number: int) -> str:
        return f"{self.search}/round_{number}"

    def metric(self, name: str) -> str:
        return f"metrics/robots/{self._part}/{name}"


def default_blueprint(robots: list[str]) -> rrb.Blueprint:
    """The viewer's layout: the map and paths in 3D and the search in the ground plane on the
    left; each robot's image and its plots on the right; the side panels folded away."""
    layouts = [EntityLayout(robot) for robot in robots]
    right: list[rrb.Container | rrb.View] = [
        rrb.Spatial2DView(origin=layout.image, name=f"{layout.robot}: query image")
        for layout in layouts
    ]
    plots = [
        rrb.TimeSeriesView(origin=layout.metric("latency_ms"), name=f"{layout.robot}: latency (ms)")
        for layout in layouts
    ]
    counts = [
        view
        for layout in layouts
        for view in (
            rrb.TimeSeriesView(origin=layout.metric("inliers"), name=f"{layout.robot}: inliers"),
            rrb.TimeSeriesView(
                contents=[layout.metric("rounds"), layout.metric("dropped")],
                name=f"{layout.robot}: rounds, dropped frames",
            ),
        )
    ]
    right.append(rrb.Grid(*plots, *counts))
    left = rrb.Vertical(
        rrb.Spatial3DView(origin="world", name="map, keyframes and paths"),
        rrb.Spatial2DView(origin="plane", name="search in the ground plane"),
        row_shares=[3, 2],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(*right), column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def landmark_colours(landmark_ids: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 distinct colours, one per id (golden-ratio hues: neighbours differ)."""
    hues = np.mod(np.asarray(landmark_ids, dtype=np.float64) * 0.618033988749895, 1.0)
    hsv = np.stack([hues * 179.0, np.full_like(hues, 200.0), np.full_like(hues, 230.0)], axis=1)
    return cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0]


def worker_colour(worker: str) -> tuple[int, int, int]:
    """A stable colour per worker label (the same in every frame and run)."""
    if not worker:
        return _NO_ANSWER
    red, green, blue = landmark_colours(np.array([zlib.crc32(worker.encode()) % 997]))[0]
    return int(red), int(green), int(blue)


def error_colours(errors_m: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 from green (0 m) to red (``ERROR_SCALE_M`` and beyond); grey where the
    error is unknown (NaN: no ground truth)."""
    share = np.clip(np.asarray(errors_m, dtype=np.float64) / ERROR_SCALE_M, 0.0, 1.0)
    colours = np.stack([255 * share, 200 * (1 - share), np.full_like(share, 60)], axis=1)
    colours[~np.isfinite(share)] = _PLAIN
    return colours.astype(np.uint8)


def set_frame_time(stream: rr.RecordingStream, frame_index: int, timestamp_ns: int) -> None:
    stream.set_time(FRAME_TIMELINE, sequence=frame_index)
    stream.set_time(TIME_TIMELINE, timestamp=np.datetime64(int(timestamp_ns), "ns"))


def log_map(stream: rr.RecordingStream, landmark_map: LandmarkMap, plane: GroundPlane) -> None:
    """The map, static: its points coloured by landmark, the keyframes' frusta, and the
    keyframe positions in the ground plane."""
    counts = np.diff(landmark_map.offsets)
    owners = np.repeat(landmark_map.ids, counts)
    valid = np.all(np.isfinite(landmark_map.points_world), axis=1)
    stride = max(1, int(np.ceil(valid.sum() / MAX_MAP_POINTS)))
    chosen = np.flatnonzero(valid)[::stride]
    stream.log(
        MAP_LANDMARKS,
        rr.Points3D(
            landmark_map.points_world[chosen],
            colors=landmark_colours(owners[chosen]),
            radii=0.01,
        ),
        static=True,
    )
    for row, landmark_id in enumerate(landmark_map.ids):
        camera = landmark_map.cameras[landmark_map.camera_index[row]]
        entity = f"{MAP_KEYFRAMES}/{int(landmark_id)}"
        log_pose(stream, entity, landmark_map.world_from_cam[row], static=True)
        log_pinhole(
            stream, entity, camera, 0.1, tuple(landmark_colours(np.array([landmark_id]))[0])
        )
    uv = plane.project(landmark_map.positions_xyz) if len(landmark_map) else np.zeros((0, 2))
    stream.log(
        PLANE_LANDMARKS,
        rr.Points2D(
            uv,
            colors=landmark_colours(landmark_map.ids),
            radii=0.03,
            labels=[str(int(landmark_id)) for landmark_id in landmark_map.ids],
            show_labels=False,
        ),
        static=True,
    )


def log_pose(
    stream: rr.RecordingStream, entity: str, world_from_cam: np.ndarray, static: bool = False
) -> None:
    stream.log(
        entity,
        rr.Transform3D(translation=world_from_cam[:3, 3], mat3x3=world_from_cam[:3, :3]),
        static=static,
    )


def log_pinhole(
    stream: rr.RecordingStream,
    entity: str,
    camera: Camera,
    plane_distance_m: float,
    colour: tuple[int, ...] | None = None,
) -> None:
    """The camera's frustum (static: intrinsics do not change along a run)."""
    stream.log(
        entity,
        rr.Pinhole(
            image_from_camera=camera.matrix(),
            resolution=[camera.width, camera.height],
            image_plane_distance=plane_distance_m,
            color=colour,
        ),
        static=True,
    )


class ImageUndistortion:
    """Undistorts one camera's images (as ``cv2.undistort``) with maps computed once:
    ``cv2.undistort`` computes them again at every call, most of its time."""

    def __init__(self, camera: Camera) -> None:
        self.camera = camera
        self._maps = None
        if camera.has_distortion:
            self._maps = cv2.initUndistortRectifyMap(
                camera.matrix(),
                camera.distortion,
                None,
                camera.matrix(),
                (camera.width, camera.height),
                cv2.CV_16SC2,
            )

    def apply(self, color_bgr: np.ndarray) -> np.ndarray:
        """(H, W, 3) the undistorted image (the image itself without distortion)."""
        if self._maps is None:
            return color_bgr
        return cv2.remap(color_bgr, self._maps[0], self._maps[1], cv2.INTER_LINEAR)


def log_query_image(
    stream: rr.RecordingStream,
    layout: EntityLayout,
    color_bgr: np.ndarray,
    undistortion: ImageUndistortion,
) -> None:
    """The query frame as JPEG, undistorted (so that the undistorted keypoints lie on it)."""
    color_bgr = undistortion.apply(color_bgr)
    ok, encoded = cv2.imencode(".jpg", color_bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if ok:
        stream.log(
            layout.image, rr.EncodedImage(contents=encoded.tobytes(), media_type="image/jpeg")
        )


def log_keypoints(
    stream: rr.RecordingStream,
    layout: EntityLayout,
    keypoints_uv: np.ndarray,
    inlier_indices: np.ndarray | None,
) -> None:
    """The query's keypoints: inliers of the best candidate green, the others red; all grey
    when the inliers are unknown (``inlier_indices`` None)."""
    colours = np.tile(np.array(_PLAIN, np.uint8), (len(keypoints_uv), 1))
    if inlier_indices is not None:
        colours[:] = _OUTLIER
        colours[np.asarray(inlier_indices, dtype=np.int64)] = _INLIER
    stream.log(layout.keypoints, rr.Points2D(keypoints_uv, colors=colours, radii=1.5))


def clear_rounds(stream: rr.RecordingStream, layout: EntityLayout, shown: int) -> None:
    """Clear the ``shown`` rounds of the frame before (squares and parts)."""
    for number in range(shown):
        for name in ("square", "parts"):
            stream.log(f"{layout.round(number)}/{name}", rr.Clear(recursive=False))


def log_rounds(
    stream: rr.RecordingStream,
    layout: EntityLayout,
    rounds: list[RoundTrace],
    landmark_uv: dict[int, np.ndarray],
) -> None:
    """A frame's rounds: each round's square and its parts, coloured by worker (grey: no
    answer), labelled with the part's result; the whole-database round's parts as the
    bounds of their landmarks."""
    for trace in rounds:
        colour = _STAGE_COLOURS.get(trace.stage, _PLAIN)
        if trace.center_uv is not None and trace.radius_m is not None:
            stream.log(
                f"{layout.round(trace.number)}/square",
                rr.Boxes2D(
                    centers=[trace.center_uv],
                    half_sizes=[[trace.radius_m, trace.radius_m]],
                    colors=[colour],
                    labels=[f"round {trace.number}: {trace.stage.value}"],
                    show_labels=False,
                ),
            )
        bounds = [
            _part_bounds(trace, part.part, part.landmark_ids, landmark_uv) for part in trace.parts
        ]
        stream.log(
            f"{layout.round(trace.number)}/parts",
            rr.Boxes2D(
                mins=[low for low, _ in bounds],
                sizes=[high - low for low, high in bounds],
                colors=[
                    worker_colour(part.worker if part.answered else "") for part in trace.parts
                ],
                labels=[_part_label(trace, index) for index in range(len(trace.parts))],
                show_labels=False,
            ),
        )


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


def _part_label(trace: RoundTrace, index: int) -> str:
    part = trace.parts[index]
    where = part.worker or "no answer"
    result = part.error or (
        f"{part.best_inliers} inliers (landmark {part.best_landmark_id})"
        if part.best_landmark_id is not None
        else "no candidate"
    )
    size = len(part.landmark_ids)
    return f"{trace.stage.value} part {part.part}: {size} landmarks, {where}, {result}"


def log_position(
    stream: rr.RecordingStream,
    layout: EntityLayout,
    plane: GroundPlane,
    world_from_cam: np.ndarray,
    error_m: float,
) -> None:
    """This frame's estimate, in 3D and in the ground plane, coloured by its error."""
    colour = error_colours(np.array([error_m]))
    xyz = world_from_cam[:3, 3][None]
    stream.log(layout.position_3d, rr.Points3D(xyz, colors=colour, radii=0.03))
    stream.log(layout.position_2d, rr.Points2D(plane.project(xyz), colors=colour, radii=0.04))


def log_path(
    stream: rr.RecordingStream,
    layout: EntityLayout,
    which: str,
    positions_xyz: np.ndarray,
    errors_m: np.ndarray | None = None,
) -> None:
    """A whole path (static), as segments coloured by the error at their start (estimate) or
    black-and-white (truth)."""
    if len(positions_xyz) < 2:
        return
    segments = np.stack([positions_xyz[:-1], positions_xyz[1:]], axis=1)
    colours = (
        error_colours(errors_m[:-1])
        if errors_m is not None
        else np.tile(np.array([235, 235, 235], np.uint8), (len(segments), 1))
    )
    stream.log(
        layout.path_3d(which), rr.LineStrips3D(segments, colors=colours, radii=0.008), static=True
    )


def log_series_names(stream: rr.RecordingStream, layout: EntityLayout) -> None:
    """The names of the latency plot's series (static, once per robot)."""
    stream.log(layout.metric("latency_ms"), rr.SeriesLines(names=LATENCY_SERIES), static=True)


def log_scalars(
    stream: rr.RecordingStream, layout: EntityLayout, result: LocalizationResult, dropped: int
) -> None:
    """Per-stage latency (ms; NaN where the frame has none, a gap in its series), inliers,
    rounds, and the frames dropped so far."""
    latency = [result.timings_ms.get(stage, float("nan")) for stage in LATENCY_SERIES]
    stream.log(layout.metric("latency_ms"), rr.Scalars(latency))
    if result.status is not Status.DROPPED:
        stream.log(layout.metric("inliers"), rr.Scalars(float(result.inliers)))
        stream.log(layout.metric("rounds"), rr.Scalars(float(result.rounds)))
    stream.log(layout.metric("dropped"), rr.Scalars(float(dropped)))
