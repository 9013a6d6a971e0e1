"""The interface every dataset reader implements, and frame-range selection."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import ClassVar, Protocol

import cv2
import numpy as np

from cloudvslam.errors import DatasetError, FrameError
from cloudvslam.types import Camera, CameraRig, Frame


class Dataset(Protocol):
    """A sequence of frames in time order, read lazily from disk.

    Readers open their index files eagerly (so that malformed files fail at once, naming the
    file and line) and decode images only in ``load_frame``.

    Conventions: ``rig`` is the sensor (colour and depth cameras, their extrinsic, which
    camera the ground truth describes); ``camera`` is ``rig.color``. Frames come out in the
    colour camera's convention (``Frame``: depth registered into the undistorted colour image,
    ``world_from_cam`` the colour camera's pose); ``ground_truth`` is in the dataset's own
    convention, as its files have it (``rig.color_pose`` converts), so that trajectories
    written in that convention compare with it directly.
    """

    format_name: ClassVar[str]
    layout_hint: ClassVar[str]
    path: Path
    camera: Camera
    rig: CameraRig
    has_depth: bool

    @classmethod
    def detect(cls, path: Path) -> bool:
        """Whether ``path`` looks like this format (cheap: file names only)."""
        ...

    def __len__(self) -> int: ...

    def timestamp_ns(self, index: int) -> int: ...

    def ground_truth(self, index: int) -> np.ndarray | None:
        """The pose (4, 4) of frame ``index`` in the dataset's convention (``rig.poses_of``),
        rotation on SO(3), or None where there is none."""
        ...

    def load_frame(self, index: int, *, with_depth: bool = True) -> Frame:
        """Decode frame ``index``.

        Raises:
            FrameError: If an image of that frame cannot be read.
        """
        ...


@dataclass(frozen=True)
class FrameSelection:
    """Indices ``START:STOP[:STEP]`` into a sequence, STOP exclusive, like a Python slice."""

    start: int | None = None
    stop: int | None = None
    step: int | None = None

    @classmethod
    def parse(cls, text: str | None) -> FrameSelection:
        """Parse ``"START:STOP[:STEP]"`` (each part optional); None or "" selects everything.

        Raises:
            ValueError: If the text is not of that form or the step is not positive.
        """
        if not text:
            return cls()
        parts = text.split(":")
        if len(parts) not in (2, 3):
            raise ValueError(f"frame range {text!r} is not START:STOP[:STEP]")
        try:
            values = [int(part) if part.strip() else None for part in parts]
        except ValueError:
            raise ValueError(f"frame range {text!r} has a part that is not an integer") from None
        step = values[2] if len(values) == 3 else None
        if step is not None and step <= 0:
            raise ValueError(f"frame range {text!r}: STEP must be positive")
        return cls(values[0], values[1], step)

    def indices(self, length: int) -> range:
        return range(length)[slice(self.start, self.stop, self.step)]

    def __str__(self) -> str:
        text = (
            f"{'' if self.start is None else self.start}:{'' if self.stop is None else self.stop}"
        )
        return text + (f":{self.step}" if self.step is not None else "")


def iter_frames(
    dataset: Dataset, selection: FrameSelection | None = None, *, with_depth: bool = True
) -> Iterator[Frame]:
    """Frames of ``dataset`` selected by ``selection``, in time order."""
    for index in (selection or FrameSelection()).indices(len(dataset)):
        yield dataset.load_frame(index, with_depth=with_depth)


# Timestamps must fit int64 nanoseconds with room for association windows: |t| <= 9e9 s
# (about the year 2255). Longer texts are not timestamps; checking both before any arithmetic
# keeps a line like 1e999999999 from building a billion-digit integer.
MAX_TIMESTAMP_S = 9_000_000_000
_MAX_TIMESTAMP_TEXT = 64


def parse_timestamp_ns(text: str) -> int:
    """Seconds as written in dataset files (``1305031102.175304``) to integer nanoseconds.

    Decimal arithmetic keeps all digits, so that timestamps survive a round trip exactly;
    digits beyond the nanosecond are rounded (half to even).

    Raises:
        ValueError: If the text is not a finite number of seconds within +-9e9 (int64 ns).
    """
    if len(text) > _MAX_TIMESTAMP_TEXT:
        raise ValueError(f"{text[:20]!r}... ({len(text)} characters) is not a timestamp in seconds")
    try:
        seconds = Decimal(text)
    except (InvalidOperation, ValueError):
        raise ValueError(f"{text!r} is not a timestamp") from None
    if not seconds.is_finite():
        raise ValueError(f"{text!r} is not a finite timestamp")
    if seconds.is_zero() or seconds.adjusted() < -10:
        return 0  # below half a nanosecond (and the sign of zero does not matter)
    if seconds.adjusted() > 10 or abs(seconds) > MAX_TIMESTAMP_S:
        raise ValueError(
            f"{text!r} is out of range: timestamps are seconds within +-{MAX_TIMESTAMP_S:.0e}"
        )
    return int((seconds * 1_000_000_000).to_integral_value())


def format_timestamp(timestamp_ns: int) -> str:
    """Integer nanoseconds to seconds with 9 decimals, the inverse of ``parse_timestamp_ns``."""
    sign = "-" if timestamp_ns < 0 else ""
    whole, fraction = divmod(abs(timestamp_ns), 1_000_000_000)
    return f"{sign}{whole}.{fraction:09d}"


def read_text_file(path: Path, what: str = "file") -> str:
    """A UTF-8 text file of a dataset.

    Raises:
        DatasetError: If it cannot be read or is not UTF-8, naming the file and the byte.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as error:
        raise DatasetError(f"{path}: cannot read {what} ({error.strerror or error})") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as error:
        line = data[: error.start].count(b"\n") + 1
        raise DatasetError(
            f"{path}:{line}: not UTF-8 text (byte {data[error.start]:#04x} at offset "
            f"{error.start}); expected a text {what}"
        ) from None


def read_json_file(path: Path, what: str = "JSON file", problem: str = "not JSON") -> object:
    """The JSON value of a UTF-8 text file.

    Raises:
        DatasetError: As ``read_text_file``, or ``path[:line]: {problem} (why)`` if the text
            is not JSON (or nests too deep).
    """
    text = read_text_file(path, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise DatasetError(f"{path}:{error.lineno}: {problem} ({error.msg})") from None
    except (ValueError, RecursionError) as error:
        raise DatasetError(f"{path}: {problem} ({str(error)[:200]})") from None


def check_frame_size(image: np.ndarray, camera: Camera, source: str) -> None:
    """The rule for every reader: a frame must have its sequence camera's size.

    Intrinsics are only valid at the image size they were calibrated for; a frame of another
    size (a stray 1280x960 image in a 640x480 sequence) would be localized with the wrong
    intrinsics, so it is rejected rather than guessed at.

    Raises:
        FrameError: Naming the frame and both sizes.
    """
    height, width = image.shape[:2]
    if (width, height) != (camera.width, camera.height):
        raise FrameError(
            f"{source}: image is {width}x{height}, but the camera of this sequence is "
            f"{camera.width}x{camera.height}; every frame must have the camera's size"
        )


def read_color(path: Path) -> np.ndarray:
    """A colour image as (H, W, 3) uint8 BGR.

    Raises:
        FrameError: If the file is missing or cannot be decoded.
    """
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FrameError(f"{path}: cannot read colour image (missing or not an image)")
    return image


def read_depth(path: Path, units_per_metre: float, invalid: tuple[int, ...] = (0,)) -> np.ndarray:
    """A 16-bit depth PNG as (H, W) float32 metres, NaN where the value is in ``invalid``.

    Raises:
        FrameError: If the file is missing, cannot be decoded or is not single-channel 16-bit.
    """
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise FrameError(f"{path}: cannot read depth image (missing or not an image)")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise FrameError(
            f"{path}: depth must be single-channel 16-bit, got {raw.dtype} {raw.shape}"
        )
    depth = raw.astype(np.float32) / np.float32(units_per_metre)
    for value in invalid:  # one or two values: comparisons beat np.isin's sort by far
        depth[raw == value] = np.nan
    return depth


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file.

    Raises:
        DatasetError: If it cannot be read.
    """
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DatasetError(f"{path}: cannot read image to learn the image size")
    return int(image.shape[1]), int(image.shape[0])
