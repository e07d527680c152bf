"""Ground-truth spatial memory images: the paper's write module (section 4.1.3).

The memory image shows the path travelled since the latest landmark, seen from
above: a red line for the path, a blue square at its start (the latest
landmark) and a blue disk at the current position. It is ``200 x 200`` pixels
and always drawn *from the image centre*: the path's start sits at the centre,
so there is room in every direction. North is up, east is right.

Scale. The paper starts at 5 metres per pixel and "incrementally increases the
scale" whenever a new point would land closer than 10 pixels to the border. We
make "incrementally" exact and reproducible:

* ``policy="double"`` (default): the scale is ``initial * 2**k`` with the
  smallest ``k >= 0`` that fits the whole path. Doubling gives a handful of
  discrete scales (5, 10, 20, 40 ... m/px), so images of different paths at the
  same scale are directly comparable, and the scale value a model receives
  beside the image takes few distinct values.
* ``policy="minimal"``: the smallest scale ``>= initial`` that fits, i.e.
  ``max(initial, extent / (size / 2 - margin))``.

A point fits when it lies at least ``margin`` pixels inside the border, in
continuous pixel coordinates where the image spans ``[0, size]`` and its
centre is ``size / 2``. So with the defaults a path fits at scale ``s`` exactly
when ``max(|dx|, |dy|) <= 90 * s`` metres from its start (450 m at 5 m/px).
Because a path only grows as the agent walks, the per-step scales of one
sub-route never decrease.

The renderer uses PIL's C drawing primitives on a palette image (3 colours),
which is what makes >= 500 images per second on one core easy; the palette
PNGs it writes are also small and fast to encode.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.geo import LocalProjection
from core.io import write_bytes

from .errors import ConfigError

#: Paper section 4.1.3: a 200 x 200 image, 5 m per pixel at first, a 10-pixel margin.
IMAGE_SIZE = 200
INITIAL_SCALE_M_PER_PX = 5.0
MARGIN_PX = 10

BACKGROUND = (255, 255, 255)
PATH_RED = (255, 0, 0)
MARKER_BLUE = (0, 0, 255)
#: Palette indices of the three colours.
_BG, _RED, _BLUE = 0, 1, 2

POLICIES = ("double", "minimal")


@dataclass(frozen=True)
class MemoryStyle:
    """How a memory image is drawn; the defaults follow the paper."""

    size: int = IMAGE_SIZE
    initial_scale: float = INITIAL_SCALE_M_PER_PX
    margin: int = MARGIN_PX
    policy: str = "double"
    line_width: int = 2
    #: Half the side of the start square and the radius of the current-position disk, in pixels.
    marker_px: int = 3

    def __post_init__(self):
        problems = []
        if self.size < 2 * self.margin + 2:
            problems.append(f"size {self.size!r} leaves no room inside a margin of {self.margin!r} pixels")
        if not self.initial_scale > 0:
            problems.append(f"initial_scale must be positive, got {self.initial_scale!r}")
        if self.policy not in POLICIES:
            problems.append(f"policy must be one of {POLICIES}, got {self.policy!r}")
        if problems:
            msg = "Memory image style: " + "; ".join(problems) + "."
            raise ConfigError(msg)

    @property
    def reach_px(self) -> float:
        """How far from the centre, in pixels, a point may lie and still fit."""
        return self.size / 2 - self.margin


@dataclass(frozen=True)
class MemoryImage:
    """One rendered memory image and the scale it was drawn at."""

    image: np.ndarray  # (size, size) uint8 palette indices: 0 background, 1 red path, 2 blue markers
    scale_m_per_px: float
    start_px: tuple[float, float]  # (col, row) of the start, continuous pixel coordinates
    current_px: tuple[float, float]

    def rgb(self) -> np.ndarray:
        """Return the image as (size, size, 3) uint8 RGB."""
        lut = np.array([BACKGROUND, PATH_RED, MARKER_BLUE], dtype=np.uint8)
        return lut[np.minimum(self.image, 2)]

    def png_bytes(self) -> bytes:
        """Encode as a palette PNG (deterministic bytes for the same image)."""
        return encode_png(self.image)


def scale_for_extent(extent_m: float, style: MemoryStyle = MemoryStyle()) -> float:
    """Return the scale (m/px) at which a path reaching ``extent_m`` from its start fits."""
    reach = style.reach_px
    s = style.initial_scale
    if extent_m <= reach * s:
        return s
    if style.policy == "minimal":
        return extent_m / reach
    k = math.ceil(math.log2(extent_m / (reach * s)))
    # Guard against floating-point edges of log2 in both directions.
    while extent_m > reach * s * 2.0**k:
        k += 1
    while k > 0 and extent_m <= reach * s * 2.0 ** (k - 1):
        k -= 1
    return s * 2.0**k


def path_extent_m(xy_m: np.ndarray) -> float:
    """Return the largest |dx| or |dy| of any point from the first one, in metres."""
    xy = np.asarray(xy_m, dtype=float)
    if xy.size == 0:
        return 0.0
    d = np.abs(xy - xy[0])
    return float(d.max())


def xy_from_latlon(lat, lon) -> np.ndarray:
    """Project a path to local metres (x east, y north) relative to its first point."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    if lat.size == 0:
        return np.zeros((0, 2))
    proj = LocalProjection(lat[0], lon[0])
    x, y = proj.to_xy(lat, lon)
    return np.column_stack([x, y])


def pixels_from_xy(xy_m: np.ndarray, scale: float, style: MemoryStyle = MemoryStyle()) -> np.ndarray:
    """Map metres relative to the path start to continuous pixel coordinates (col, row)."""
    xy = np.asarray(xy_m, dtype=float)
    c = style.size / 2
    rel = xy - xy[0]
    return np.column_stack([c + rel[:, 0] / scale, c - rel[:, 1] / scale])


def render_memory(xy_m: np.ndarray, style: MemoryStyle = MemoryStyle(), *, scale: float | None = None) -> MemoryImage:
    """Draw the path ``xy_m`` (metres, x east, y north; first point = start) as a memory image.

    The scale is chosen by ``style.policy`` unless ``scale`` is given.
    """
    from PIL import Image, ImageDraw

    xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
    if len(xy) == 0:
        msg = "A memory image needs a path of at least one point, got an empty path."
        raise ValueError(msg)
    if scale is None:
        scale = scale_for_extent(path_extent_m(xy), style)
    px = pixels_from_xy(xy, scale, style)
    img = Image.new("P", (style.size, style.size), _BG)
    draw = ImageDraw.Draw(img)
    if len(px) > 1:
        draw.line([(float(a), float(b)) for a, b in px], fill=_RED, width=style.line_width)
    m = style.marker_px
    (sx, sy), (cx, cy) = px[0], px[-1]
    draw.rectangle([sx - m, sy - m, sx + m, sy + m], fill=_BLUE)
    draw.ellipse([cx - m, cy - m, cx + m, cy + m], fill=_BLUE)
    arr = np.asarray(img, dtype=np.uint8)
    return MemoryImage(
        image=arr,
        scale_m_per_px=float(scale),
        start_px=(float(sx), float(sy)),
        current_px=(float(cx), float(cy)),
    )


def render_memory_steps(xy_m: np.ndarray, style: MemoryStyle = MemoryStyle()) -> list[MemoryImage]:
    """Return one memory image per step: the path from its start up to each point."""
    xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
    # The running extent makes each step's scale the one the write module would
    # have grown to by then (it never shrinks within a sub-route).
    ext = np.maximum.accumulate(np.abs(xy - xy[0]).max(axis=1)) if len(xy) else []
    return [render_memory(xy[: i + 1], style, scale=scale_for_extent(float(e), style)) for i, e in enumerate(ext)]


def encode_png(image: np.ndarray, *, level: int = 1) -> bytes:
    """Encode a palette-index image as an 8-bit palette PNG; the same array always gives the same bytes.

    Written directly (signature, IHDR, PLTE, one IDAT, IEND; filter type 0 on
    every row) because PIL's generic encoder costs several times the drawing.
    """
    arr = np.ascontiguousarray(image, dtype=np.uint8)
    h, w = arr.shape
    raw = np.zeros((h, w + 1), dtype=np.uint8)
    raw[:, 1:] = arr  # each row starts with its filter byte (0 = none)

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return b"".join([
        b"\x89PNG\r\n\x1a\n",
        chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 3, 0, 0, 0)),
        chunk(b"PLTE", bytes([*BACKGROUND, *PATH_RED, *MARKER_BLUE])),
        chunk(b"IDAT", zlib.compress(raw.tobytes(), level)),
        chunk(b"IEND", b""),
    ])


def write_memory_png(path: str | Path, memory: MemoryImage) -> None:
    """Write a memory image atomically as a palette PNG."""
    write_bytes(path, memory.png_bytes())


def load_memory_rgb(path: str | Path) -> np.ndarray:
    """Read a memory PNG back as (H, W, 3) uint8 RGB."""
    from PIL import Image

    with Image.open(path) as img:
        return np.asarray(img.convert("RGB"))
