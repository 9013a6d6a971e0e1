"""The entity layout of a cloudvslam recording, and the functions that log into it.

Three spaces, each with one subtree per robot (so a fleet's robots show and hide by name):

```
world/map/landmarks                      Points3D, static: the map's points, coloured by landmark
world/map/keyframes/<id>                 Transform3D + Pinhole, static: the keyframes' frusta
world/robots/<robot>/camera              Transform3D: the estimated pose (+ its Pinhole)
world/robots/<robot>/camera/image        EncodedImage: the query frame (as recorded, or undistorted)
world/robots/<robot>/camera/image/keypoints  Points2D: inliers green, outliers red (or grey)
world/robots/<robot>/position            Points3D: this frame's estimate, coloured by error
world/robots/<robot>/path/estimate|truth LineStrips3D, static: the whole paths
plane/map/landmarks                      Points2D, static: keyframe positions in the ground plane
plane/robots/<robot>/search/rounds      Boxes2D: the frame's rounds, squares and parts (``rounds``)
plane/robots/<robot>/position            Points2D: this frame's estimate, coloured by error
metrics/robots/<robot>/latency_ms       Scalars: one series per stage (``LATENCY_SERIES``)
metrics/robots/<robot>/{inliers,rounds,dropped}  Scalars
```

Every per-frame entity is logged on the ``frame`` timeline (the frame's index) and the
``time`` timeline (its capture time). A frame's rounds replace the frame before's (a frame
without rounds clears them), so a frame shows its own rounds only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import ConfigError
from cloudvslam.features import distort_points
from cloudvslam.search.plane import GroundPlane
from cloudvslam.types import TIMING_STAGES, Camera

FRAME_TIMELINE = "frame"
TIME_TIMELINE = "time"
MAP_LANDMARKS = "world/map/landmarks"
MAP_KEYFRAMES = "world/map/keyframes"
PLANE_LANDMARKS = "plane/map/landmarks"
MAX_MAP_POINTS = 200_000  # more are thinned evenly: the viewer stays responsive
ERROR_SCALE_M = 0.5  # errors from 0 (green) to this (red) and beyond
JPEG_QUALITY = 85
# Images the viewer must decode (to undistort them, or given as arrays) are shown at this
# scale: a quarter of the pixels to remap and encode. A dataset's file shown as recorded is
# logged as it is, at full size (``image_files``).
DECODED_IMAGE_SCALE = 0.5
# How a dataset's file from a camera with distortion is shown: "raw", its bytes as recorded
# (nothing decoded, the keypoints re-distorted onto it), or "undistorted", decoded,
# undistorted and encoded again at ``DECODED_IMAGE_SCALE`` (its pixels meet the frustum's).
IMAGE_MODES = ("raw", "undistorted")
DEFAULT_IMAGE_MODE = "raw"
LATENCY_SERIES = (*TIMING_STAGES, "end_to_end")  # the series of ``latency_ms``, in order

_INLIER = (40, 200, 80)
_OUTLIER = (230, 60, 50)
_PLAIN = (200, 200, 200)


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

    @property
    def rounds(self) -> str:
        return f"{self.search}/rounds"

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


def error_colours(errors_m: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 from green (0 m) to red (``ERROR_SCALE_M`` and beyond); grey where the
    error is unknown (NaN: no ground truth)."""
    share = np.clip(np.asarray(errors_m, dtype=np.float64) / ERROR_SCALE_M, 0.0, 1.0)
    colours = np.stack([255 * share, 200 * (1 - share), np.full_like(share, 60)], axis=1)
    colours[~np.isfinite(share)] = _PLAIN
    return colours.astype(np.uint8)


def packed_colours(colours_rgb: np.ndarray) -> np.ndarray:
    """(N,) uint32 0xRRGGBBAA (opaque) of (N, 3) uint8 RGB: Rerun takes these as they are
    (per-frame entities log them so, instead of having Rerun convert every colour)."""
    rgb = np.asarray(colours_rgb, np.uint32).reshape(-1, 3)
    return (rgb[:, 0] << 24) | (rgb[:, 1] << 16) | (rgb[:, 2] << 8) | np.uint32(255)


_PACKED_PLAIN, _PACKED_INLIER, _PACKED_OUTLIER = packed_colours(
    np.array([_PLAIN, _INLIER, _OUTLIER])
)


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
    """Undistorts one camera's images (as ``cv2.undistort``) and scales them by ``scale``, in
    one remap with maps computed once: ``cv2.undistort`` computes them again at every call,
    most of its time. ``shown_camera`` is the camera of the images it gives.

    Args:
        camera: The camera whose images it is given.
        scale: The size of the images it gives, relative to ``camera``'s.
        input_scale: The size of the images it is given, relative to ``camera``'s (a JPEG
            decoded at a reduced size, ``image_files.decode_image_file``).

    Raises:
        ConfigError: If a scale is not in (0, 1].
    """

    def __init__(self, camera: Camera, scale: float = 1.0, input_scale: float = 1.0) -> None:
        self.check_scale(scale)
        self.check_scale(input_scale)
        self.camera = camera
        self.scale = scale
        self.input_scale = input_scale
        self.shown_camera = camera if scale == 1.0 else camera.scaled(scale)
        given = camera if input_scale == 1.0 else camera.scaled(input_scale)
        self._resize = (given.width, given.height) != (
            self.shown_camera.width,
            self.shown_camera.height,
        )
        self._maps = None
        if camera.has_distortion:
            shown = self.shown_camera
            self._maps = cv2.initUndistortRectifyMap(
                given.matrix(),
                given.distortion,
                None,
                shown.matrix(),
                (shown.width, shown.height),
                cv2.CV_16SC2,
            )

    @staticmethod
    def check_scale(scale: float) -> None:
        """Raises ConfigError unless ``scale`` is in (0, 1]."""
        if not (math.isfinite(scale) and 0.0 < scale <= 1.0):
            raise ConfigError(f"the viewer's image scale {scale!r} is not in (0, 1]")

    def apply(self, color_bgr: np.ndarray) -> np.ndarray:
        """(h, w, 3) the undistorted image at ``shown_camera``'s size, from one at
        ``input_scale`` (the image itself where there is nothing to undistort or resize)."""
        if self._maps is not None:
            return cv2.remap(color_bgr, self._maps[0], self._maps[1], cv2.INTER_LINEAR)
        if not self._resize:
            return color_bgr
        size = (self.shown_camera.width, self.shown_camera.height)
        return cv2.resize(color_bgr, size, interpolation=cv2.INTER_AREA)

    def keypoints(self, keypoints_uv: np.ndarray) -> np.ndarray:
        """(N, 2) undistorted pixels of ``camera`` as pixels of ``shown_camera`` (pixel
        centres kept, as ``Camera.scaled``)."""
        if self.shown_camera is self.camera:
            return keypoints_uv
        factor = self.shown_camera.fx / self.camera.fx
        return (np.asarray(keypoints_uv, np.float64) + 0.5) * factor - 0.5


def check_image_mode(mode: str) -> None:
    """Raises ConfigError unless ``mode`` is one of ``IMAGE_MODES``."""
    if mode not in IMAGE_MODES:
        raise ConfigError(f"the viewer's image mode {mode!r} is none of {', '.join(IMAGE_MODES)}")


class RawImage:
    """One camera's images as it recorded them (not undistorted): undistorted keypoints are
    drawn where its lens put them, by its own distortion model (``features.distort_points``).

    Args:
        camera: The camera whose images are shown; ``shown_camera`` is the same.
    """

    def __init__(self, camera: Camera) -> None:
        self.camera = camera
        self.shown_camera = camera

    def keypoints(self, keypoints_uv: np.ndarray) -> np.ndarray:
        """(N, 2) undistorted pixels of ``camera`` as pixels of its raw image."""
        if not self.camera.has_distortion:
            return keypoints_uv
        return distort_points(keypoints_uv, self.camera)


def log_query_image(
    stream: rr.RecordingStream,
    layout: EntityLayout,
    color_bgr: np.ndarray,
    undistortion: ImageUndistortion,
) -> None:
    """The query frame as JPEG, undistorted (so that the undistorted keypoints lie on it), at
    the size of ``undistortion.shown_camera``."""
    color_bgr = undistortion.apply(color_bgr)
    ok, encoded = cv2.imencode(".jpg", color_bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if ok:
        log_encoded_image(stream, layout, encoded.tobytes(), "image/jpeg")


def log_encoded_image(
    stream: rr.RecordingStream, layout: EntityLayout, contents: bytes, media_type: str
) -> None:
    """The query frame as encoded bytes (a JPEG or PNG file's), logged as they are."""
    stream.log(layout.image, rr.EncodedImage(contents=contents, media_type=media_type))


def log_keypoints(
    stream: rr.RecordingStream,
    layout: EntityLayout,
    keypoints_uv: np.ndarray,
    inlier_indices: np.ndarray | None,
) -> None:
    """The query's keypoints: inliers of the best candidate green, the others red; all grey
    when the inliers are unknown (``inlier_indices`` None)."""
    colours = np.full(len(keypoints_uv), _PACKED_PLAIN, np.uint32)
    if inlier_indices is not None:
        colours[:] = _PACKED_OUTLIER
        colours[np.asarray(inlier_indices, dtype=np.int64)] = _PACKED_INLIER
    stream.log(layout.keypoints, rr.Points2D(keypoints_uv, colors=colours, radii=1.5))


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
