"""The query image the logger records: a dataset's own file as it is (where the camera has
distortion too, its keypoints re-distorted onto it: the image mode ``raw``, the default), or,
in the mode ``undistorted``, undistorted and shown at ``DECODED_IMAGE_SCALE``."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from testing.rrd_rows import read_rows

from cloudvslam.datasets import open_dataset
from cloudvslam.errors import ConfigError
from cloudvslam.search.plane import GroundPlane
from cloudvslam.types import Camera, LocalizationResult, Status
from cloudvslam.viz.frames import FrameRecorder, FrameView
from cloudvslam.viz.image_files import ImageFile, read_image_file
from cloudvslam.viz.live import LiveLogger, open_file_stream
from cloudvslam.viz.recording import (
    DECODED_IMAGE_SCALE,
    DEFAULT_IMAGE_MODE,
    JPEG_QUALITY,
    EntityLayout,
)

ROBOT = EntityLayout("robot")
FRAMES = (1, 4)


def _flat_plane() -> GroundPlane:
    return GroundPlane(np.zeros(3), np.eye(3)[:2])


def _color_files(folder) -> list:
    """The colour files of a TUM folder, in order, as its rgb.txt lists them."""
    lines = (folder / "rgb.txt").read_text().splitlines()
    return [folder / line.split()[1] for line in lines if line and not line.startswith("#")]


def _record_frames(dataset_folder, rrd, image_mode: str = DEFAULT_IMAGE_MODE) -> list[dict]:
    """``FRAMES`` of the dataset through the live logger, as a run hands them on; the image
    rows read back."""
    stream = open_file_stream(rrd)
    recorder = FrameRecorder(stream, ROBOT, _flat_plane(), image_mode=image_mode)
    logger = LiveLogger(recorder, open_dataset(dataset_folder))
    for done, index in enumerate(FRAMES, start=1):
        logger.progress(done, len(FRAMES), LocalizationResult(index, index, Status.LOST))
    logger.close()
    stream.disconnect()
    assert logger.failure is None
    return [values for _, values in read_rows(rrd)[f"/{ROBOT.image}"]]


def test_an_undistorted_datasets_files_are_logged_as_they_are(tiny_room, tmp_path):
    assert not open_dataset(tiny_room).camera.has_distortion
    files = _color_files(tiny_room)
    images = _record_frames(tiny_room, tmp_path / "files.rrd")
    assert len(images) == len(FRAMES)
    for index, values in zip(FRAMES, images, strict=True):
        assert bytes(values["EncodedImage:blob"][0]) == files[index].read_bytes()
        suffix = files[index].suffix.lower().lstrip(".").replace("jpg", "jpeg")
        assert values["EncodedImage:media_type"] == [f"image/{suffix}"]


def _distorted_copy(tiny_room, folder, **distortion: float) -> Camera:
    """A copy of the room in ``folder`` whose camera has ``distortion``; its camera."""
    shutil.copytree(tiny_room, folder)
    fields = json.loads((folder / "camera.json").read_text())
    (folder / "camera.json").write_text(json.dumps({**fields, **distortion}))
    camera = open_dataset(folder).camera
    assert camera.has_distortion
    return camera


def test_a_distorted_datasets_files_are_logged_raw_with_the_keypoints_distorted(
    tiny_room, tmp_path
):
    folder = tmp_path / "distorted"
    camera = _distorted_copy(tiny_room, folder, k1=-0.2, k2=0.05, p1=0.002, p2=-0.003, k3=0.01)
    dataset = open_dataset(folder)
    u, v = np.meshgrid(np.linspace(0, camera.width - 1, 9), np.linspace(0, camera.height - 1, 7))
    keypoints_uv = np.stack([u.ravel(), v.ravel()], axis=1)  # undistorted, to the corners
    stream = open_file_stream(tmp_path / "raw.rrd")
    recorder = FrameRecorder(stream, ROBOT, _flat_plane())  # the default mode: raw
    for index in FRAMES:
        result = LocalizationResult(index, index, Status.LOST)
        stored = read_image_file(dataset, index)
        recorder.record(FrameView(result, keypoints_uv=keypoints_uv, image_file=stored))
    recorder.finish()
    stream.disconnect()
    rows = read_rows(tmp_path / "raw.rrd")
    files = _color_files(folder)
    images = [values for _, values in rows[f"/{ROBOT.image}"]]
    assert [bytes(values["EncodedImage:blob"][0]) for values in images] == [
        files[index].read_bytes() for index in FRAMES
    ]
    x, y = (
        (keypoints_uv[:, 0] - camera.cx) / camera.fx,
        (keypoints_uv[:, 1] - camera.cy) / camera.fy,
    )
    expected = np.stack(_brown_conrady(camera, x, y), axis=1)
    # The formula is OpenCV's model.
    rays = np.column_stack([x, y, np.ones(len(x))])
    opencv, _ = cv2.projectPoints(
        rays, np.zeros(3), np.zeros(3), camera.matrix(), camera.distortion
    )
    assert np.abs(opencv.reshape(-1, 2) - expected).max() < 1e-6
    assert np.abs(expected - keypoints_uv).max() > 5.0  # the lens moves the corners
    for _, points in rows[f"/{ROBOT.keypoints}"]:
        logged = np.asarray(points["Points2D:positions"], np.float64)
        assert np.abs(logged - expected).max() < 1e-3
    pinholes = [
        values["Pinhole:resolution"]
        for _, values in rows[f"/{ROBOT.camera}"]
        if values.get("Pinhole:resolution") is not None
    ]
    assert pinholes == [[[camera.width, camera.height]]]  # the frustum of the full image


def test_a_distorted_datasets_files_are_undistorted_in_that_mode(tiny_room, tmp_path):
    folder = tmp_path / "distorted"
    camera = _distorted_copy(tiny_room, folder, k1=-0.2, k2=0.05)
    files = _color_files(folder)
    for index in FRAMES:  # smooth images, that every resampling gives alike
        cv2.imwrite(str(files[index]), _waves(camera.width, camera.height, phase=index))
    images = _record_frames(folder, tmp_path / "undistorted.rrd", image_mode="undistorted")
    shown = camera.scaled(DECODED_IMAGE_SCALE)
    for index, values in zip(FRAMES, images, strict=True):
        blob = bytes(values["EncodedImage:blob"][0])
        assert blob != files[index].read_bytes()
        assert values["EncodedImage:media_type"] == ["image/jpeg"]
        image = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape[:2] == (shown.height, shown.width)
        original = cv2.imread(str(files[index]), cv2.IMREAD_COLOR)
        undistorted = _jpeg_round_trip(
            cv2.remap(original, *_source_pixels(camera, shown), cv2.INTER_LINEAR)
        )
        as_stored = _jpeg_round_trip(
            cv2.resize(original, (shown.width, shown.height), interpolation=cv2.INTER_AREA)
        )
        error = _mean_difference(image, undistorted)
        print(
            f"frame {index}: {error:.2f} grey levels from the undistorted image, "
            f"{_mean_difference(image, as_stored):.2f} from the stored one"
        )
        assert error < 4.0  # grey levels: interpolation and rounding, not another image
        assert _mean_difference(image, as_stored) > 5 * error  # undistorted, not as stored


def _waves(width: int, height: int, phase: float) -> np.ndarray:
    """(height, width, 3) uint8 BGR: waves 24 pixels long, a different phase per channel."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    channels = [
        128 + 60 * np.sin(2 * np.pi * u / 24 + phase + shift) + 60 * np.cos(2 * np.pi * v / 24)
        for shift in (0.0, 2.0, 4.0)
    ]
    return np.clip(np.stack(channels, axis=2), 0, 255).astype(np.uint8)


def _jpeg_round_trip(image: np.ndarray) -> np.ndarray:
    """The image as the viewer's JPEG (at ``JPEG_QUALITY``) gives it back."""
    _, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return cv2.imdecode(encoded, cv2.IMREAD_COLOR)


def _source_pixels(camera: Camera, shown: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(h, w) float32 x and y maps: where each pixel of the undistorted ``shown`` camera lies
    in ``camera``'s distorted image (Brown-Conrady: k1, k2, k3 radial; p1, p2 tangential)."""
    u, v = np.meshgrid(np.arange(shown.width), np.arange(shown.height))
    map_x, map_y = _brown_conrady(camera, (u - shown.cx) / shown.fx, (v - shown.cy) / shown.fy)
    return map_x.astype(np.float32), map_y.astype(np.float32)


def _brown_conrady(camera: Camera, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of ``camera``'s raw image where the lens puts normalised points (x, y):
    k1, k2, k3 radial, p1, p2 tangential."""
    r2 = x * x + y * y
    radial = 1 + camera.k1 * r2 + camera.k2 * r2**2 + camera.k3 * r2**3
    x_d = x * radial + 2 * camera.p1 * x * y + camera.p2 * (r2 + 2 * x * x)
    y_d = y * radial + camera.p1 * (r2 + 2 * y * y) + 2 * camera.p2 * x * y
    return camera.fx * x_d + camera.cx, camera.fy * y_d + camera.cy


def _mean_difference(first: np.ndarray, second: np.ndarray) -> float:
    return float(np.mean(np.abs(first.astype(np.float64) - second.astype(np.float64))))


def test_keypoints_are_drawn_at_the_scale_of_the_image_shown(tmp_path):
    camera = Camera(160, 120, 140.0, 141.0, 80.5, 59.5, k1=-0.13, k2=0.09)
    jpeg = cv2.imencode(".jpg", np.full((120, 160, 3), 90, np.uint8))[1].tobytes()
    keypoints_uv = np.array([[0.0, 0.0], [80.5, 59.5], [159.0, 119.0], [33.25, 71.5]])
    stream = open_file_stream(tmp_path / "keypoints.rrd")
    recorder = FrameRecorder(stream, ROBOT, _flat_plane(), image_mode="undistorted")
    result = LocalizationResult(0, 0, Status.LOST)
    recorder.record(FrameView(result, keypoints_uv=keypoints_uv, image_file=_file(jpeg, camera)))
    recorder.finish()
    stream.disconnect()
    rows = read_rows(tmp_path / "keypoints.rrd")
    [(_, points)] = rows[f"/{ROBOT.keypoints}"]
    # Where the shown camera (Camera.scaled) sees the point the full camera sees at (u, v).
    shown = camera.scaled(DECODED_IMAGE_SCALE)
    expected_u = (keypoints_uv[:, 0] - camera.cx) * shown.fx / camera.fx + shown.cx
    expected_v = (keypoints_uv[:, 1] - camera.cy) * shown.fy / camera.fy + shown.cy
    assert np.asarray(points["Points2D:positions"]) == pytest.approx(
        np.stack([expected_u, expected_v], axis=1), abs=1e-4
    )
    pinholes = [
        values["Pinhole:resolution"]
        for _, values in rows[f"/{ROBOT.camera}"]
        if values.get("Pinhole:resolution") is not None
    ]
    assert pinholes == [[[shown.width, shown.height]]]  # the frustum of the image shown


def _file(contents: bytes, camera: Camera) -> ImageFile:
    return ImageFile(contents, "image/jpeg", camera)


def test_an_unknown_image_mode_is_refused(tmp_path):
    stream = open_file_stream(tmp_path / "unused.rrd")
    with pytest.raises(ConfigError, match="image mode 'rectified' is none of raw, undistorted"):
        FrameRecorder(stream, ROBOT, _flat_plane(), image_mode="rectified")
    stream.disconnect()


@pytest.mark.parametrize("scale", [0.0, 1.5, float("nan")])
def test_an_image_scale_outside_0_1_is_refused(scale, tmp_path):
    stream = open_file_stream(tmp_path / "unused.rrd")
    with pytest.raises(ConfigError, match="image scale"):
        FrameRecorder(stream, ROBOT, _flat_plane(), image_scale=scale)
    stream.disconnect()
