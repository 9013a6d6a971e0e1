"""TUM RGB-D benchmark layout: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` and image folders.

Format as published with the benchmark (J. Sturm et al., "A Benchmark for the Evaluation of
RGB-D SLAM Systems", IROS 2012; https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats):
each list line is ``timestamp filename``, ground truth lines are ``timestamp tx ty tz qx qy qz qw``
(``world_from_cam``), ``#`` starts a comment, depth PNGs are uint16 with 5000 units per metre
and 0 for no depth. Colour and depth are registered by the OpenNI driver, and the ground truth
is the colour camera's, so the rig is one camera; for the Kinects of freiburg1 and freiburg2
it has the published lens distortion (keypoints are undistorted, and depth is moved into the
undistorted image).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np

from cloudvslam.datasets.base import (
    check_frame_size,
    format_timestamp,
    image_size,
    parse_timestamp_ns,
    read_color,
    read_depth,
    read_text_file,
)
from cloudvslam.datasets.intrinsics import (
    CAMERA_FILE,
    Intrinsics,
    read_camera_file,
    write_camera_file,
)
from cloudvslam.datasets.rig import RIG_FILE, read_rig_file
from cloudvslam.errors import ConfigError, DatasetError, FrameError
from cloudvslam.geometry import pose_from_tum, tum_from_pose
from cloudvslam.images import write_image
from cloudvslam.registration import RigDepth
from cloudvslam.types import Camera, CameraRig, Frame

DEPTH_UNITS_PER_METRE = 5000.0
# The convention of TUM's associate.py: pairs further apart than this are not associated.
MAX_ASSOCIATION_NS = 20_000_000
# Pose values beyond this (metres, quaternion components) are corruption, not a trajectory.
MAX_POSE_VALUE = 1e9

# Published colour-camera calibration of the three Kinects of the benchmark, with the
# distortion d0..d4 = k1, k2, p1, p2, k3 of OpenCV's model
# (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats, "Intrinsic Camera
# Calibration of the Kinect"; freiburg3's images are published undistorted).
PUBLISHED_INTRINSICS = {
    "freiburg1": Intrinsics(517.3, 516.5, 318.6, 255.3, 0.2624, -0.9531, -0.0054, 0.0026, 1.1633),
    "freiburg2": Intrinsics(520.9, 521.0, 325.1, 249.7, 0.2312, -0.7849, -0.0033, -0.0001, 0.9172),
    "freiburg3": Intrinsics(535.4, 539.2, 320.1, 247.6),
}
_FREIBURG_PATTERN = re.compile(r"(?:freiburg|fr)([123])(?![0-9])")


@dataclass(frozen=True)
class StampedFile:
    timestamp_ns: int
    relative_path: str


def read_file_list(path: Path) -> list[StampedFile]:
    """Read ``rgb.txt`` or ``depth.txt``.

    Raises:
        DatasetError: If the file is missing, a line is not ``timestamp filename``, or a
            timestamp repeats an earlier line's (two images of one instant: the second would
            be scored against the first's ground truth).
    """
    entries = []
    line_of_stamp: dict[int, int] = {}
    for number, fields in _data_lines(path):
        if len(fields) != 2:
            raise DatasetError(f"{path}:{number}: expected 'timestamp filename', got {fields}")
        stamp = _timestamp(path, number, fields[0])
        if stamp in line_of_stamp:
            raise DatasetError(
                f"{path}:{number}: timestamp {fields[0]} repeats line {line_of_stamp[stamp]}"
            )
        line_of_stamp[stamp] = number
        entries.append(StampedFile(stamp, fields[1]))
    return entries


def read_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory (``groundtruth.txt`` or an estimate).

    Returns:
        timestamps_ns (N,) int64 and world_from_cam (N, 4, 4) float64.

    Raises:
        DatasetError: If the file is missing or a line is not 8 numbers with a valid quaternion.
    """
    timestamps, poses = [], []
    for number, fields in _data_lines(path):
        if len(fields) != 8:
            raise DatasetError(
                f"{path}:{number}: expected 'timestamp tx ty tz qx qy qz qw', "
                f"got {len(fields)} fields"
            )
        timestamp = _timestamp(path, number, fields[0])
        try:
            values = np.array([float(value) for value in fields[1:]])
            if not np.all(np.abs(values) <= MAX_POSE_VALUE):
                raise ValueError(
                    f"tx ty tz qx qy qz qw must be finite numbers within +-{MAX_POSE_VALUE:.0e}"
                )
            pose = pose_from_tum(values)
        except ValueError as error:
            raise DatasetError(f"{path}:{number}: {str(error)[:200]}") from None
        timestamps.append(timestamp)
        poses.append(pose)
    return np.array(timestamps, dtype=np.int64), np.array(poses).reshape(-1, 4, 4)


def write_trajectory(path: Path, timestamps_ns: Iterable[int], poses: Iterable[np.ndarray]) -> None:
    """Write poses as a TUM trajectory file (``timestamp tx ty tz qx qy qz qw``)."""
    lines = ["# timestamp tx ty tz qx qy qz qw (world_from_cam)"]
    for timestamp, pose in zip(timestamps_ns, poses, strict=True):
        values = " ".join(f"{value:.9f}" for value in tum_from_pose(pose))
        lines.append(f"{format_timestamp(timestamp)} {values}")
    path.write_text("\n".join(lines) + "\n")


def associate_one_to_one(first_ns: np.ndarray, second_ns: np.ndarray, max_ns: int) -> np.ndarray:
    """Pair timestamps greedily by smallest difference, each used once (TUM's associate.py).

    Returns:
        For each element of ``first_ns``, the index into ``second_ns`` or -1.
    """
    pairs = []
    order = np.argsort(second_ns)
    sorted_second = second_ns[order]
    for i, stamp in enumerate(first_ns):
        # Only neighbours within max_ns can pair, so look at a window of the sorted list.
        low = np.searchsorted(sorted_second, stamp - max_ns, side="left")
        high = np.searchsorted(sorted_second, stamp + max_ns, side="right")
        for j in range(low, high):
            pairs.append((abs(int(sorted_second[j]) - int(stamp)), i, int(order[j])))
    pairs.sort()
    result = np.full(len(first_ns), -1, dtype=np.int64)
    used = set()
    for _, i, j in pairs:
        if result[i] < 0 and j not in used:
            result[i] = j
            used.add(j)
    return result


def associate_nearest(query_ns: np.ndarray, reference_ns: np.ndarray, max_ns: int) -> np.ndarray:
    """For each query timestamp the index of the nearest reference within ``max_ns``, or -1."""
    result = np.full(len(query_ns), -1, dtype=np.int64)
    if len(reference_ns) == 0:
        return result
    order = np.argsort(reference_ns)
    sorted_reference = reference_ns[order]
    positions = np.searchsorted(sorted_reference, query_ns)
    for i, (stamp, position) in enumerate(zip(query_ns, positions, strict=True)):
        best, best_difference = -1, max_ns + 1
        for j in (position - 1, position):
            if 0 <= j < len(sorted_reference):
                difference = abs(int(sorted_reference[j]) - int(stamp))
                if difference < best_difference:
                    best, best_difference = int(order[j]), difference
        result[i] = best
    return result


class TumDataset:
    """A TUM RGB-D sequence folder.

    Args:
        path: The folder holding ``rgb.txt``.
        intrinsics: Overrides the camera; otherwise ``camera.json`` in the folder, or the
            published values of the Kinect named by the folder or the ``# file:`` header.
        rig: Overrides the rig (else ``rig.json`` in the folder, else one registered camera
            as above); ``intrinsics`` still replaces its colour camera.
    """

    format_name: ClassVar[str] = "tum"
    layout_hint: ClassVar[str] = "rgb.txt (+ depth.txt, groundtruth.txt) beside rgb/ and depth/"

    def __init__(
        self, path: Path, intrinsics: Intrinsics | None = None, rig: CameraRig | None = None
    ) -> None:
        self.path = Path(path)
        rgb_list = self.path / "rgb.txt"
        if not rgb_list.is_file():
            raise DatasetError(f"{self.path}: no rgb.txt; expected the TUM RGB-D layout")
        self._colors = read_file_list(rgb_list)
        if not self._colors:
            raise DatasetError(f"{rgb_list}: lists no images")
        self._stamps = np.array([entry.timestamp_ns for entry in self._colors], dtype=np.int64)
        if np.any(np.diff(self._stamps) < 0):
            raise DatasetError(f"{rgb_list}: timestamps are not in time order")

        depth_list = self.path / "depth.txt"
        self._depths: list[StampedFile] = read_file_list(depth_list) if depth_list.is_file() else []
        depth_stamps = np.array([entry.timestamp_ns for entry in self._depths], dtype=np.int64)
        self._depth_of = associate_one_to_one(self._stamps, depth_stamps, MAX_ASSOCIATION_NS)
        self.has_depth = bool(np.any(self._depth_of >= 0))

        truth_file = self.path / "groundtruth.txt"
        self._truth_of = np.full(len(self._colors), -1, dtype=np.int64)
        self._truth_poses = np.zeros((0, 4, 4))
        if truth_file.is_file():
            truth_stamps, self._truth_poses = read_trajectory(truth_file)
            self._truth_of = associate_nearest(self._stamps, truth_stamps, MAX_ASSOCIATION_NS)

        if rig is None and (self.path / RIG_FILE).is_file():
            rig = read_rig_file(self.path / RIG_FILE)
        if rig is None:
            rig = CameraRig.registered(self._find_camera(intrinsics))
        elif intrinsics is not None:
            width, height = image_size(self.path / self._colors[0].relative_path)
            rig = rig.with_color(intrinsics.camera(width, height))
        self.rig = rig
        self.camera = rig.color
        self._depth_in_color = RigDepth(rig)

    @classmethod
    def detect(cls, path: Path) -> bool:
        return (Path(path) / "rgb.txt").is_file()

    def __len__(self) -> int:
        return len(self._colors)

    def timestamp_ns(self, index: int) -> int:
        return int(self._stamps[index])

    def ground_truth(self, index: int) -> np.ndarray | None:
        """The ground-truth pose of frame ``index`` in the dataset's convention (TUM: the
        colour camera's), or None."""
        truth = self._truth_of[index]
        return None if truth < 0 else self._truth_poses[truth].copy()

    def color_file(self, index: int) -> Path:
        """The file of frame ``index``'s colour image (the camera's size, as recorded)."""
        return self.path / self._colors[index].relative_path

    def load_frame(self, index: int, *, with_depth: bool = True) -> Frame:
        entry = self._colors[index]
        depth = None
        if with_depth and self._depth_of[index] >= 0:
            depth_file = self.path / self._depths[self._depth_of[index]].relative_path
            raw = read_depth(depth_file, DEPTH_UNITS_PER_METRE, invalid=(0,))
            try:
                depth = self._depth_in_color.register(raw)
            except ValueError as error:
                raise FrameError(f"{depth_file}: {error}") from None
        color = read_color(self.path / entry.relative_path)
        check_frame_size(color, self.camera, str(self.path / entry.relative_path))
        truth = self.ground_truth(index)
        return Frame(
            index=index,
            timestamp_ns=entry.timestamp_ns,
            color_bgr=color,
            camera=self.camera,
            depth_m=depth,
            world_from_cam=None if truth is None else self.rig.color_pose(truth),
            source=str(self.path / entry.relative_path),
        )

    def _find_camera(self, intrinsics: Intrinsics | None) -> Camera:
        camera_file = self.path / CAMERA_FILE
        if intrinsics is None and camera_file.is_file():
            return read_camera_file(camera_file)
        width, height = image_size(self.path / self._colors[0].relative_path)
        if intrinsics is None:
            intrinsics = self._published_intrinsics()
        if intrinsics is None:
            raise DatasetError(
                f"{self.path}: unknown camera; pass --intrinsics fx,fy,cx,cy, add a {CAMERA_FILE}, "
                "or use a folder named after its Kinect (freiburg1/2/3)"
            )
        return intrinsics.camera(width, height)

    def _published_intrinsics(self) -> Intrinsics | None:
        names = [self.path.resolve().name.lower()]
        for line in (self.path / "rgb.txt").read_text(errors="replace").splitlines()[:5]:
            if line.startswith("#") and "file:" in line:
                names.append(line.lower())
        for name in names:
            match = _FREIBURG_PATTERN.search(name)
            if match:
                return PUBLISHED_INTRINSICS[f"freiburg{match.group(1)}"]
        return None


JPEG_QUALITY = 95
# Colour file formats ``write_tum_sequence`` writes, with their OpenCV encoder parameters.
COLOR_FORMATS: dict[str, list[int]] = {
    "png": [cv2.IMWRITE_PNG_COMPRESSION, 1],
    "jpg": [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY],
}


def write_tum_sequence(
    folder: Path,
    frames: Iterable[Frame],
    *,
    source: str = "cloudvslam",
    color_format: str = "png",
) -> int:
    """Write frames in the TUM RGB-D layout, with ``camera.json``; return the frame count.

    Colour goes to ``rgb/<timestamp>.png`` (lossless, as TUM's) or, with ``color_format``
    "jpg", to ``rgb/<timestamp>.jpg`` at quality ``JPEG_QUALITY`` (lossy, as 7-Scenes' colour;
    a textured image's JPEG is smaller and several times faster to decode than its PNG);
    depth (if any) to ``depth/<timestamp>.png`` as uint16 at 5000 units per metre (0 =
    invalid), poses to ``groundtruth.txt``.

    Raises:
        ConfigError: If ``color_format`` is neither "png" nor "jpg".
    """
    if color_format not in COLOR_FORMATS:
        known = ", ".join(COLOR_FORMATS)
        raise ConfigError(f"color_format={color_format!r} is unknown; known: {known}")
    folder = Path(folder)
    (folder / "rgb").mkdir(parents=True, exist_ok=True)
    rgb_lines = [f"# color images\n# file: '{source}'\n# timestamp filename"]
    depth_lines = [f"# depth maps\n# file: '{source}'\n# timestamp filename"]
    stamps, poses = [], []
    camera: Camera | None = None
    for frame in frames:
        stamp = format_timestamp(frame.timestamp_ns)
        camera = frame.camera
        color_name = f"rgb/{stamp}.{color_format}"
        write_image(folder / color_name, frame.color_bgr, COLOR_FORMATS[color_format])
        rgb_lines.append(f"{stamp} {color_name}")
        if frame.depth_m is not None:
            (folder / "depth").mkdir(exist_ok=True)
            depth = np.nan_to_num(frame.depth_m, nan=0.0) * DEPTH_UNITS_PER_METRE
            depth_raw = np.clip(np.round(depth), 0, 65535).astype(np.uint16)
            write_image(
                folder / "depth" / f"{stamp}.png", depth_raw, [cv2.IMWRITE_PNG_COMPRESSION, 1]
            )
            depth_lines.append(f"{stamp} depth/{stamp}.png")
        if frame.world_from_cam is not None:
            stamps.append(frame.timestamp_ns)
            poses.append(frame.world_from_cam)
    if camera is None:
        raise DatasetError(f"{folder}: no frames to write")
    (folder / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    if len(depth_lines) > 1:
        (folder / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    if poses:
        write_trajectory(folder / "groundtruth.txt", stamps, poses)
    write_camera_file(folder, camera)
    return len(rgb_lines) - 1


def _data_lines(path: Path) -> Iterable[tuple[int, list[str]]]:
    text = read_text_file(path, "list")
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            yield number, stripped.split()


def _timestamp(path: Path, number: int, text: str) -> int:
    try:
        return parse_timestamp_ns(text)
    except ValueError as error:
        raise DatasetError(f"{path}:{number}: {error}") from None
