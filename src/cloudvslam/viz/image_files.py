"""A frame's colour image as its dataset stores it: the file's own bytes, for the viewer to
log as they are (no decoding, no encoding: the image mode ``raw``, and any camera without
distortion), or to decode at the size it is shown where it undistorts them.

Only readers whose frames are image files, one file per frame at the camera's size, are
known here (``color_file``); any other dataset (a bag, a downscaling wrapper) is decoded.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cloudvslam.datasets import Dataset
from cloudvslam.datasets.seven_scenes import SevenScenesDataset
from cloudvslam.datasets.tum import TumDataset
from cloudvslam.types import Camera

MEDIA_TYPES = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png"}
# JPEG decodes at these reduced sizes directly (libjpeg's DCT scaling): less to decode, no
# resize after.
_REDUCED_JPEG = {
    0.5: cv2.IMREAD_REDUCED_COLOR_2,
    0.25: cv2.IMREAD_REDUCED_COLOR_4,
    0.125: cv2.IMREAD_REDUCED_COLOR_8,
}


@dataclass(frozen=True)
class ImageFile:
    """An encoded colour image as it is stored.

    Attributes:
        contents: The file's bytes.
        media_type: ``image/jpeg`` or ``image/png``.
        camera: The camera that took it (the image has its size).
    """

    contents: bytes
    media_type: str
    camera: Camera


def color_file(dataset: Dataset, index: int) -> Path | None:
    """Where frame ``index``'s colour image is stored as one file at the camera's size; None
    for other datasets (a bag; a wrapper that resizes its frames)."""
    if isinstance(dataset, SevenScenesDataset | TumDataset):
        return dataset.color_file(index)
    return None


def read_image_file(dataset: Dataset, index: int) -> ImageFile | None:
    """Frame ``index``'s colour file as it is stored; None where the dataset stores no such
    file, its format is not JPEG or PNG, or it cannot be read (the caller decodes the frame
    instead, which reports the problem)."""
    path = color_file(dataset, index)
    if path is None:
        return None
    media_type = MEDIA_TYPES.get(path.suffix.lower())
    if media_type is None:
        return None
    try:
        return ImageFile(path.read_bytes(), media_type, dataset.camera)
    except OSError:
        return None


def decode_image_file(image_file: ImageFile, scale: float) -> tuple[np.ndarray, float] | None:
    """(H, W, 3) uint8 BGR the image, and its size relative to its camera's: a JPEG is
    decoded at ``scale`` where its decoder can (1/2, 1/4, 1/8), anything else at full size.
    None if it cannot be decoded."""
    contents = np.frombuffer(image_file.contents, np.uint8)
    reduced = _REDUCED_JPEG.get(scale) if image_file.media_type == "image/jpeg" else None
    if reduced is not None:
        image = cv2.imdecode(contents, reduced)
        shown = image_file.camera.scaled(scale)
        if image is not None and image.shape[:2] == (shown.height, shown.width):
            return image, scale
    image = cv2.imdecode(contents, cv2.IMREAD_COLOR)
    return None if image is None else (image, 1.0)
