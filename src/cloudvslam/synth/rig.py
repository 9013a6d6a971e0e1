"""A synthetic sequence from a sensor with two cameras, in the 7-Scenes layout: a known answer
for the camera rig (registration, distortion, pose conventions).

Each frame: colour rendered by the colour camera (then distorted by its lens model), depth by
the depth camera where the rig puts it (``world_from_depth = world_from_color @
color_from_depth``), poses in the rig's convention (``CameraRig.dataset_pose``: for a rig like
7-Scenes', the depth camera's), and ``rig.json`` beside them, so that the 7-Scenes reader uses
this rig. Frames are stamped ``index / 30`` s by that reader, whatever ``fps`` says.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from cloudvslam.datasets.rig import RIG_FILE, write_rig_file
from cloudvslam.errors import ConfigError
from cloudvslam.features import undistort_keypoints
from cloudvslam.images import write_image
from cloudvslam.synth.generate import SynthSettings, make_scene, make_trajectory, render_frame
from cloudvslam.types import Camera, CameraRig

DEPTH_UNITS_PER_METRE = 1000.0  # 7-Scenes: millimetres


def distort_image(image: np.ndarray, camera: Camera) -> np.ndarray:
    """The raw image a lens with ``camera``'s distortion would give of a pinhole ``image``.

    Each raw pixel samples the pinhole image where its undistorted coordinates fall
    (``features.undistort_keypoints``), bilinearly.
    """
    if not camera.has_distortion:
        return image
    columns, rows = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    raw = np.column_stack([columns.ravel(), rows.ravel()]).astype(np.float64)
    pinhole = undistort_keypoints(raw, camera).reshape(camera.height, camera.width, 2)
    return cv2.remap(
        image,
        pinhole[..., 0].astype(np.float32),
        pinhole[..., 1].astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
    )


def synthesize_rig_sequence(folder: Path, settings: SynthSettings, rig: CameraRig) -> int:
    """Render a sequence seen by ``rig`` and write it in the 7-Scenes layout.

    Args:
        folder: Output folder (created; must be empty or missing).
        settings: Scene, walk and frame rate (its camera fields are not used: the rig's are).
        rig: The sensor; its depth camera (or, registered, the colour camera) renders depth.

    Returns:
        The number of frames written.

    Raises:
        ConfigError: If ``folder`` holds files.
    """
    folder = Path(folder)
    if folder.exists() and any(folder.iterdir()):
        raise ConfigError(f"{folder}: not empty")
    folder.mkdir(parents=True, exist_ok=True)
    scene = make_scene(settings)
    trajectory = make_trajectory(settings, scene)
    depth_camera = rig.depth or rig.color.pinhole()
    color_from_depth = np.eye(4) if rig.color_from_depth is None else rig.color_from_depth
    for index, world_from_color in enumerate(trajectory.world_from_cam):
        color, _ = render_frame(scene, rig.color.pinhole(), world_from_color)
        _, depth = render_frame(scene, depth_camera, world_from_color @ color_from_depth)
        stem = folder / f"frame-{index:06d}"
        write_image(f"{stem}.color.png", distort_image(color, rig.color))
        millimetres = np.nan_to_num(depth, nan=0.0) * DEPTH_UNITS_PER_METRE
        write_image(f"{stem}.depth.png", np.clip(np.round(millimetres), 0, 65534).astype(np.uint16))
        np.savetxt(f"{stem}.pose.txt", rig.dataset_pose(world_from_color), fmt="%.12f")
    write_rig_file(folder / RIG_FILE, rig)
    return len(trajectory)
