"""The Microsoft 7-Scenes per-frame layout, one folder per sequence:
``frame-XXXXXX.color.png|jpg``, ``frame-XXXXXX.depth.png`` and ``frame-XXXXXX.pose.txt``.

As published with the dataset (J. Shotton et al., "Scene Coordinate Regression Forests for
Camera Relocalization in RGB-D Images", CVPR 2013): depth is uint16 millimetres with 0 and
65535 invalid, each pose file is a 4x4 camera-to-world matrix, frames are 30 Hz without
timestamps; the published camera (fx = fy = 585, cx = 320, cy = 240) is the depth camera's.

The Kinect v1 of 7-Scenes has two cameras. Colour and depth are not registered, and the poses
(KinectFusion, on depth) are the depth camera's (E. Brachmann et al., "On the Limits of Pseudo
Ground Truth in Visual Camera Re-localisation", ICCV 2021). The reader's rig
(``DEFAULT_RIG``): the depth camera as published; the depth-to-colour extrinsic of the LIRIS
Kinect calibration that DSAC*/ACE use for 7-Scenes (nianticlabs/ace
``datasets/setup_7scenes.py``); a colour camera calibrated by this project on the mapping
frames 0:500 of redkitchen against the published poses (radial distortion included; the
method is in docs/results.md). Frames come out in the colour camera's convention: depth
registered into the undistorted colour image, ``world_from_cam`` the colour camera's pose;
``ground_truth`` stays in the dataset's (the depth camera's) convention, with its rotation
projected onto SO(3) (the files' rotations are orthonormal to ~4e-4 only).

A ``rig.json`` in the folder (``datasets.rig``), or the ``rig`` argument, replaces the
default rig; ``intrinsics`` replaces its colour camera.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import ClassVar

import numpy as np

from cloudvslam.datasets.base import (
    check_frame_size,
    image_size,
    read_color,
    read_depth,
    read_text_file,
)
from cloudvslam.datasets.intrinsics import Intrinsics
from cloudvslam.datasets.rig import RIG_FILE, read_rig_file
from cloudvslam.errors import DatasetError, FrameError
from cloudvslam.geometry import is_rigid, nearest_rotation
from cloudvslam.registration import RigDepth
from cloudvslam.types import Camera, CameraRig, Frame

DEPTH_UNITS_PER_METRE = 1000.0
INVALID_DEPTH = (0, 65535)
FRAME_RATE_HZ = 30
MAX_POSE_VALUE = 1e9  # metres; beyond is corruption

# The published camera of 7-Scenes (Shotton et al. 2013): the depth camera's.
DEPTH_CAMERA = Camera(640, 480, 585.0, 585.0, 320.0, 240.0)
# Depth to colour of the Kinect v1 (LIRIS activities dataset calibration, as applied to
# 7-Scenes by DSAC*/ACE: nianticlabs/ace datasets/setup_7scenes.py, also nianticlabs/
# simplerecon data_scripts/7scenes_preprocessing.py): the depth camera 2.56 cm beside the
# colour camera, turned by 0.67 degrees.
COLOR_FROM_DEPTH = np.array(
    [
        [0.99996518012567637, 0.0026765126468950343, -0.0079041012313000904, -0.025558943178152542],
        [-0.00274093112813167, 0.99996302803027592, -0.0081504520778013286, 0.00010109636268061706],
        [0.0078819942130445332, 0.0081718328771890631, 0.99993554558014031, 0.0020318321729487039],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
# The colour camera: DSAC*/ACE assume fx = fy = 525 at (320, 240) without distortion. Fitted
# here instead (focal lengths, principal point, radial k1, k2; extrinsic kept) on ORB matches
# between the mapping frames 0:500 of redkitchen only, with the published poses and depth as
# truth (docs/results.md, "The camera of 7-Scenes").
COLOR_CAMERA = Camera(640, 480, 532.4, 532.8, 319.8, 240.0, k1=-0.133, k2=0.088)
DEFAULT_RIG = CameraRig(COLOR_CAMERA, DEPTH_CAMERA, COLOR_FROM_DEPTH, poses_of="depth")
_COLOR_PATTERN = re.compile(r"^frame-(\d{6})\.color\.(png|jpg)$")


class SevenScenesDataset:
    """A folder of 7-Scenes frames (one ``seq-XX`` folder, or a flat copy of one).

    Args:
        path: The folder holding ``frame-000000.color.png`` (or ``.jpg``) and its siblings.
        intrinsics: Overrides the rig's colour camera (its distortion included: none unless
            given).
        rig: Overrides the rig (else ``rig.json`` in the folder, else ``DEFAULT_RIG``).
    """

    format_name: ClassVar[str] = "7scenes"
    layout_hint: ClassVar[str] = (
        "frame-XXXXXX.color.png|jpg, frame-XXXXXX.depth.png, frame-XXXXXX.pose.txt"
    )

    def __init__(
        self, path: Path, intrinsics: Intrinsics | None = None, rig: CameraRig | None = None
    ) -> None:
        self.path = Path(path)
        colors: dict[int, Path] = {}
        for entry in self.path.iterdir():
            match = _COLOR_PATTERN.match(entry.name)
            if match:
                colors[int(match.group(1))] = entry
        if not colors:
            raise DatasetError(
                f"{self.path}: no frame-XXXXXX.color.png|jpg; expected the 7-Scenes layout"
            )
        self._numbers = sorted(colors)
        self._colors = [colors[number] for number in self._numbers]
        self.has_depth = self._depth_path(0).is_file()
        self._poses: dict[int, np.ndarray | None] = {}
        rig_file = self.path / RIG_FILE
        where = "the default 7-Scenes rig"
        if rig is not None:
            where = "the rig given"
        elif rig_file.is_file():
            rig, where = read_rig_file(rig_file), str(rig_file)
        else:
            rig = DEFAULT_RIG
        width, height = image_size(self._colors[0])
        if intrinsics is not None:
            rig = rig.with_color(intrinsics.camera(width, height))
        rig = _sized(rig, (width, height), self._sizes_of_depth(), where, rig is DEFAULT_RIG)
        self.rig = rig
        self.camera = rig.color
        self._depth_in_color = RigDepth(rig)

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        return path.is_dir() and any(_COLOR_PATTERN.match(entry.name) for entry in path.iterdir())

    def __len__(self) -> int:
        return len(self._numbers)

    def timestamp_ns(self, index: int) -> int:
        return round(self._numbers[index] * 1_000_000_000 / FRAME_RATE_HZ)

    def ground_truth(self, index: int) -> np.ndarray | None:
        """The published pose of frame ``index`` (the depth camera's, unless the rig says
        otherwise), its rotation projected onto SO(3); None without a pose file."""
        if index not in self._poses:
            self._poses[index] = self._read_pose(index)
        pose = self._poses[index]
        return None if pose is None else pose.copy()

    def raw_depth(self, index: int) -> np.ndarray | None:
        """Frame ``index``'s depth as the depth camera recorded it (``rig.depth``'s image,
        metres, NaN invalid), before registration; None without a depth file."""
        depth_file = self._depth_path(index)
        if not depth_file.is_file():
            return None
        return read_depth(depth_file, DEPTH_UNITS_PER_METRE, INVALID_DEPTH)

    def color_file(self, index: int) -> Path:
        """The file of frame ``index``'s colour image (the camera's size, as recorded)."""
        return Path(self._colors[index])

    def load_frame(self, index: int, *, with_depth: bool = True) -> Frame:
        depth = None
        if with_depth and self._depth_path(index).is_file():
            depth_file = self._depth_path(index)
            raw = read_depth(depth_file, DEPTH_UNITS_PER_METRE, INVALID_DEPTH)
            try:
                depth = self._depth_in_color.register(raw)
            except ValueError as error:
                raise FrameError(f"{depth_file}: {error}") from None
        color = read_color(self._colors[index])
        check_frame_size(color, self.camera, str(self._colors[index]))
        truth = self.ground_truth(index)
        return Frame(
            index=index,
            timestamp_ns=self.timestamp_ns(index),
            color_bgr=color,
            camera=self.camera,
            depth_m=depth,
            world_from_cam=None if truth is None else self.rig.color_pose(truth),
            source=str(self._colors[index]),
        )

    def _sizes_of_depth(self) -> tuple[int, int] | None:
        return image_size(self._depth_path(0)) if self.has_depth else None

    def _stem(self, index: int) -> Path:
        return self.path / f"frame-{self._numbers[index]:06d}"

    def _depth_path(self, index: int) -> Path:
        return self._stem(index).with_name(self._stem(index).name + ".depth.png")

    def _read_pose(self, index: int) -> np.ndarray | None:
        path = self._stem(index).with_name(self._stem(index).name + ".pose.txt")
        if not path.is_file():
            return None
        pose = read_pose_file(path)
        pose[:3, :3] = nearest_rotation(pose[:3, :3])
        return pose


def _sized(
    rig: CameraRig,
    color_size: tuple[int, int],
    depth_size: tuple[int, int] | None,
    where: str,
    scalable: bool,
) -> CameraRig:
    """The rig for images of these sizes: the default rig is scaled to a resized copy of the
    dataset (same aspect ratio); a given rig must fit the images as they are.

    Raises:
        DatasetError: If the images do not have the rig's sizes (and it cannot be scaled).
    """

    def fit(camera: Camera, size: tuple[int, int], name: str) -> Camera:
        if (camera.width, camera.height) == size:
            return camera
        factor = size[0] / camera.width
        scaled = camera.scaled(factor)
        if scalable and (scaled.width, scaled.height) == size:
            return scaled
        raise DatasetError(
            f"{where}: its {name} camera is {camera.width}x{camera.height}, but the "
            f"{name} images are {size[0]}x{size[1]}"
        )

    color = fit(rig.color, color_size, "colour")
    depth = rig.depth
    if depth is not None and depth_size is not None:
        depth = fit(depth, depth_size, "depth")
    if color is rig.color and depth is rig.depth:
        return rig
    return CameraRig(color, depth, rig.color_from_depth, rig.poses_of)


def read_pose_file(path: Path) -> np.ndarray:
    """A 7-Scenes ``frame-XXXXXX.pose.txt``: a 4x4 camera-to-world matrix, one row per line.

    Raises:
        DatasetError: Naming the file and the line, if it is not UTF-8 text of four rows of
            four finite numbers (within +-1e9) forming a rigid transform.
    """
    rows = []
    for number, line in enumerate(read_text_file(path, "pose file").splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split()
        try:
            values = [float(value) for value in fields]
        except ValueError:
            raise DatasetError(
                f"{path}:{number}: expected 4 numbers, got {line.strip()[:80]!r}"
            ) from None
        if len(values) != 4:
            raise DatasetError(f"{path}:{number}: expected 4 numbers, got {len(values)}")
        if not all(abs(value) <= MAX_POSE_VALUE for value in values):
            raise DatasetError(
                f"{path}:{number}: values must be finite numbers within +-{MAX_POSE_VALUE:.0e}"
            )
        rows.append(values)
        if len(rows) > 4:
            break
    if len(rows) != 4:
        raise DatasetError(f"{path}: expected a 4x4 matrix, got {len(rows)} rows")
    pose = np.array(rows, dtype=np.float64)
    if not is_rigid(pose):
        raise DatasetError(f"{path}: not a rigid camera-to-world transform")
    return pose
