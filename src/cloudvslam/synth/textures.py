"""Procedural surface textures with many distinctive corners for ORB.

A texture is multi-scale value noise in a random palette, covered with shapes of varied size,
colour and kind (rectangles, circles, lines, polygon glyphs, text) and a few "posters" with
dense content (bit grids, text lines). Every texture draws from its own random stream
``(seed, stream)``, so two surfaces never share a pattern and nothing repeats as a tile.

A texture is a pure function of its ``Texture`` record: any process can draw it again, byte for
byte, which lets scenes texture their surfaces lazily and lets render workers start from the
scene description alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

# Wavelengths (metres) and weights of the noise octaves under the shapes.
NOISE_OCTAVES_M = ((0.6, 0.5), (0.18, 0.3), (0.05, 0.2))
SHAPES_PER_M2 = 45.0
POSTERS_PER_M2 = 0.4
SHAPE_SIZE_M = (0.025, 0.3)
# Mip levels kept per texture: level k is 2**k times coarser (see render.py).
MIP_LEVELS = 3
# Enough for the surfaces in view of a camera in the largest scene, a few hundred MB at most.
CACHE_TEXTURES = 160

_FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
    cv2.FONT_HERSHEY_SCRIPT_SIMPLEX,
)
_LETTERS = "ABCDEFGHJKLMNPQRSTUVWXYZ0123456789#&%@+"


@dataclass(frozen=True)
class Texture:
    """A procedural texture, drawn on first use.

    Attributes:
        seed: Seed of the scene.
        stream: Number of the surface within its scene; selects its own random stream.
        width_px: Image width (along the surface's u axis).
        height_px: Image height (along the surface's v axis).
        pixels_per_metre: Resolution on the surface.
    """

    seed: int
    stream: int
    width_px: int
    height_px: int
    pixels_per_metre: float

    @classmethod
    def for_surface(
        cls, seed: int, stream: int, size_u: float, size_v: float, pixels_per_metre: float
    ) -> Texture:
        """The texture covering a ``size_u`` x ``size_v`` metre surface."""
        width = max(2, math.ceil(size_u * pixels_per_metre))
        height = max(2, math.ceil(size_v * pixels_per_metre))
        return cls(seed, stream, width, height, pixels_per_metre)

    def image(self) -> np.ndarray:
        """The (height_px, width_px, 3) uint8 BGR image (shared, read-only)."""
        return texture_levels(self)[0]


@lru_cache(maxsize=CACHE_TEXTURES)
def texture_levels(texture: Texture) -> tuple[np.ndarray, ...]:
    """The texture image and its coarser mip levels (each halved by ``cv2.pyrDown``)."""
    levels = [draw_texture(texture)]
    for _ in range(1, MIP_LEVELS):
        levels.append(cv2.pyrDown(levels[-1]))
    for level in levels:
        level.flags.writeable = False
    return tuple(levels)


def draw_texture(texture: Texture) -> np.ndarray:
    """Draw ``texture`` as a new (height_px, width_px, 3) uint8 BGR image."""
    rng = np.random.default_rng([texture.seed, texture.stream])
    height, width = texture.height_px, texture.width_px
    per_metre = texture.pixels_per_metre
    image = _noise_background(rng, height, width, per_metre)
    area_m2 = height * width / per_metre**2
    for _ in range(rng.poisson(area_m2 * SHAPES_PER_M2)):
        _draw_shape(rng, image, per_metre)
    posters = rng.poisson(area_m2 * POSTERS_PER_M2) + (1 if area_m2 > 1.5 else 0)
    for _ in range(posters):
        _draw_poster(rng, image, per_metre)
    # A slight blur, as through a lens: no single-texel detail that aliases when sampled.
    return cv2.GaussianBlur(image, (0, 0), 0.6)


def _random_color(rng: np.random.Generator, lightness: tuple[int, int] = (25, 235)) -> tuple:
    hue = int(rng.integers(0, 180))
    saturation = int(rng.integers(40, 256))
    value = int(rng.integers(*lightness))
    hsv = np.array([[[hue, saturation, value]]], dtype=np.uint8)
    return tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0])


def _value_noise(rng: np.random.Generator, height: int, width: int, cell_px: float) -> np.ndarray:
    """Smooth noise in about [0, 1] with blobs of about ``cell_px`` pixels, (height, width)."""
    cell = max(2, round(cell_px))
    grid = rng.random((height // cell + 3, width // cell + 3), dtype=np.float32)
    size = (grid.shape[1] * cell, grid.shape[0] * cell)
    smooth = cv2.resize(grid, size, interpolation=cv2.INTER_CUBIC)
    offset_y, offset_x = (int(v) for v in rng.integers(0, cell, size=2))
    return smooth[offset_y : offset_y + height, offset_x : offset_x + width]


def _noise_background(
    rng: np.random.Generator, height: int, width: int, per_metre: float
) -> np.ndarray:
    """Two colours mixed by multi-scale noise, in a few flat steps.

    Flat steps rather than a continuous blend: the contours give corners at every scale, and
    flat areas keep the PNG files small and quick to write.
    """
    first, second = (np.array(_random_color(rng), np.float32) for _ in range(2))
    mix = sum(
        weight * _value_noise(rng, height, width, wavelength * per_metre)
        for wavelength, weight in NOISE_OCTAVES_M
    )
    mix = np.clip((mix - 0.5) * rng.uniform(2.0, 3.5) + 0.5, 0.0, 1.0)
    steps = int(rng.integers(2, 5))
    mix = (np.round(mix * steps) / steps)[..., None]
    image = first * (1.0 - mix) + second * mix
    return np.clip(image, 0, 255).astype(np.uint8)


def _draw_shape(rng: np.random.Generator, image: np.ndarray, per_metre: float) -> None:
    height, width = image.shape[:2]
    # Log-uniform sizes: as many small shapes as large ones per octave, so every ORB level
    # (and every viewing distance) finds corners.
    size = per_metre * math.exp(rng.uniform(*np.log(SHAPE_SIZE_M)))
    half = max(2, int(size / 2))
    centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
    color = _random_color(rng)
    thickness = int(rng.choice([-1, -1, 1, 2, 3]))
    kind = rng.integers(0, 6)
    if kind == 0:
        aspect = rng.uniform(0.3, 1.0)
        corner = (centre[0] + half, centre[1] + int(half * aspect))
        cv2.rectangle(image, centre, corner, color, thickness, cv2.LINE_AA)
    elif kind == 1:
        cv2.circle(image, centre, half, color, thickness, cv2.LINE_AA)
    elif kind == 2:
        angle = float(rng.uniform(0, 360))
        axes = (half, max(1, int(half * rng.uniform(0.2, 0.8))))
        cv2.ellipse(image, centre, axes, angle, 0, 360, color, thickness, cv2.LINE_AA)
    elif kind == 3:
        end = centre + rng.integers(-2 * half, 2 * half + 1, size=2)
        cv2.line(image, centre, (int(end[0]), int(end[1])), color, max(1, half // 6), cv2.LINE_AA)
    elif kind == 4:
        # A glyph: a random polygon, filled (a blob) or drawn as a stroke.
        offsets = rng.integers(-half, half + 1, size=(rng.integers(3, 7), 2))
        points = (np.asarray(centre) + offsets).astype(np.int32).reshape(-1, 1, 2)
        if thickness < 0:
            cv2.fillPoly(image, [points], color, cv2.LINE_AA)
        else:
            cv2.polylines(image, [points], bool(rng.integers(0, 2)), color, thickness, cv2.LINE_AA)
    else:
        _draw_text(rng, image, centre, half, color)


def _draw_text(
    rng: np.random.Generator,
    image: np.ndarray,
    origin: tuple,
    half: int,
    color: tuple,
    letters: tuple[int, int] = (1, 5),
) -> None:
    text = "".join(rng.choice(list(_LETTERS), size=rng.integers(*letters)))
    font = int(rng.choice(_FONTS))
    # Hershey fonts are about 22 px tall at scale 1.
    scale = max(0.3, 2 * half / 22.0)
    thickness = max(1, int(scale * rng.uniform(1.0, 2.5)))
    cv2.putText(image, text, origin, font, scale, color, thickness, cv2.LINE_AA)


def _draw_poster(rng: np.random.Generator, image: np.ndarray, per_metre: float) -> None:
    """A framed sheet with dense content, drawn apart and pasted so nothing spills over."""
    height, width = image.shape[:2]
    poster_w = max(8, int(rng.uniform(0.3, 0.9) * per_metre))
    poster_h = max(8, int(rng.uniform(0.3, 1.0) * per_metre))
    poster = np.empty((poster_h, poster_w, 3), np.uint8)
    poster[:] = _random_color(rng, (10, 90))
    border = max(2, poster_w // 30)
    inner = (border, border, poster_w - border, poster_h - border)
    cv2.rectangle(poster, inner[:2], inner[2:], _random_color(rng, (170, 250)), -1)
    if rng.integers(0, 2) == 0:
        _draw_bit_grid(rng, poster, inner)
    else:
        _draw_text_lines(rng, poster, inner)
    left = int(rng.integers(-poster_w // 4, max(1, width - poster_w // 2)))
    top = int(rng.integers(-poster_h // 4, max(1, height - poster_h // 2)))
    x0, y0 = max(left, 0), max(top, 0)
    x1, y1 = min(left + poster_w, width), min(top + poster_h, height)
    if x1 > x0 and y1 > y0:
        image[y0:y1, x0:x1] = poster[y0 - top : y1 - top, x0 - left : x1 - left]


def _draw_bit_grid(rng: np.random.Generator, image: np.ndarray, box: tuple) -> None:
    """A grid of random cells, like a fiducial marker: corners at every cell boundary."""
    left, top, right, bottom = box
    cells = int(rng.integers(4, 10))
    margin = (right - left) // 10
    step = max(2, (min(right - left, bottom - top) - 2 * margin) // cells)
    color = _random_color(rng, (0, 110))
    bits = rng.random((cells, cells)) < 0.5
    for row, column in zip(*np.nonzero(bits), strict=True):
        x, y = left + margin + column * step, top + margin + row * step
        cv2.rectangle(image, (int(x), int(y)), (int(x + step - 1), int(y + step - 1)), color, -1)


def _draw_text_lines(rng: np.random.Generator, image: np.ndarray, box: tuple) -> None:
    left, top, _, bottom = box
    line_height = max(8, int((bottom - top) / rng.integers(3, 8)))
    color = _random_color(rng, (0, 120))
    y = top + line_height
    while y < bottom - line_height // 3:
        origin = (left + line_height // 4, y)
        _draw_text(rng, image, origin, int(line_height * 0.35), color, letters=(3, 12))
        y += line_height
