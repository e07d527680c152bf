"""The renderer's textures: façade colours and styles, sign boards drawn with PIL, and their atlas.

Everything here is decided by stable hashes of OSM ids and names (not Python's
salted ``hash``), so a region renders the same on every machine and in every
process. Sign boards are drawn on first use (PIL text in the bundled DejaVu
font, two mip levels) and cached on the scene's ``_Signs``; per panorama,
``pack_atlas`` flattens the textures of the signs in view into the arrays the
shading kernel samples (see ``_kernels._sign_rgb``).
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SIGN_TEX_H = 40  # texture rows per sign board (level 0; level 1 is half)
SIGN_TEXT_FRAC = 0.62  # text cap height as a share of the board height

FACADE_PALETTE = np.array([
    (222, 196, 140), (236, 224, 178), (232, 226, 212), (196, 196, 190), (214, 160, 140),
    (178, 196, 170), (168, 92, 70), (240, 238, 232), (170, 186, 198), (140, 110, 86),
    (226, 186, 110), (206, 214, 220),
], dtype=np.float32) / 255.0
SIGN_PALETTE = [
    (196, 36, 40), (28, 84, 168), (18, 128, 70), (228, 128, 16), (116, 44, 140), (16, 134, 148),
    (200, 50, 120), (70, 70, 76), (150, 100, 36), (244, 196, 24), (28, 28, 32), (236, 236, 228),
]
SIGN_KIND = {
    "restaurant": (176, 30, 36), "cafe": (110, 66, 36), "bar": (96, 28, 100), "pub": (30, 80, 46),
    "fast_food": (232, 118, 16), "pharmacy": (18, 140, 64), "bank": (18, 52, 130),
    "hotel": (24, 40, 100), "museum": (120, 84, 30), "supermarket": (200, 30, 30),
    "convenience": (20, 110, 170), "clothes": (30, 30, 34), "books": (140, 30, 50),
}


def _hash01(*parts: Any) -> np.ndarray:
    """Stable uniform numbers in [0, 1) from any printable key (not Python's salted hash)."""
    digest = hashlib.blake2b("|".join(str(p) for p in parts).encode("utf-8"), digest_size=16).digest()
    return np.frombuffer(digest, dtype=np.uint16).astype(np.float64) / 65536.0


def _parse_colour(value: Any) -> tuple[float, float, float] | None:
    """Read an OSM ``building:colour`` value ("white", "#aabbcc", "light_grey;red") as RGB in [0, 1]."""
    from PIL import ImageColor

    if not isinstance(value, str) or not value.strip():
        return None
    first = value.split(";")[0].strip().lower().replace("_", "").replace(" ", "")
    if not first.startswith("#") and all(c in "0123456789abcdef" for c in first) and len(first) in (3, 6):
        first = "#" + first  # "aabbcc" without the hash is common in OSM
    try:
        r, g, b = ImageColor.getrgb(first)[:3]
    except ValueError:
        return None
    return (r / 255.0, g / 255.0, b / 255.0)


def facade_looks(osm_id: np.ndarray, colours: list) -> tuple[np.ndarray, np.ndarray]:
    """Return each building's façade colour (n x 3, RGB in [0, 1]) and window style (n x 4).

    The colour is the building's ``building:colour`` when it parses, else a
    stable pick from ``FACADE_PALETTE`` by its OSM id; the style columns are
    storey height, window column spacing, window width and window height (the
    last two as shares of the spacing and the storey), also hashed from the id.
    """
    n = len(osm_id)
    b_col = np.zeros((n, 3), np.float64)
    b_style = np.zeros((n, 4), np.float64)  # storey, column spacing, window width, window height
    for i in range(n):
        h = _hash01("building", osm_id[i])
        rgb = _parse_colour(colours[i])
        if rgb is None:
            rgb = FACADE_PALETTE[int(h[0] * len(FACADE_PALETTE))] * (0.94 + 0.12 * h[1])
        b_col[i] = np.clip(rgb, 0, 1)
        b_style[i] = (3.0 + 0.4 * h[2], 2.6 + 1.0 * h[3], 0.34 + 0.22 * h[4], 0.38 + 0.2 * h[5])
    return b_col, b_style


@functools.lru_cache(maxsize=1)
def _font_path() -> str | None:
    """A TrueType font with good Latin coverage.

    matplotlib (a dependency) ships DejaVu Sans, so the same font, hence the same
    pixels, is used on every machine; system fonts are only a fallback.
    """
    try:
        import matplotlib

        bundled = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans-Bold.ttf"
        if bundled.exists():
            return str(bundled)
    except ImportError:  # pragma: no cover - matplotlib is a core dependency
        pass
    candidates = [
        "/usr/share/fonts/truetype/dejavu/DejaVuSans-Bold.ttf",
        "/usr/share/fonts/TTF/DejaVuSans-Bold.ttf",
        "/usr/share/fonts/dejavu/DejaVuSans-Bold.ttf",
        "/System/Library/Fonts/Supplemental/Arial Bold.ttf",
        "C:/Windows/Fonts/arialbd.ttf",
    ]
    for c in candidates:
        if Path(c).exists():
            return c
    found = sorted(Path("/usr/share/fonts").rglob("*.ttf")) if Path("/usr/share/fonts").exists() else []
    return str(found[0]) if found else None


@functools.lru_cache(maxsize=64)
def _font(size: int):
    """The sign font at ``size`` pixels (PIL's default font when no TrueType font is found)."""
    from PIL import ImageFont

    path = _font_path()
    if path is not None:
        return ImageFont.truetype(path, size)
    return ImageFont.load_default(size=size)


def _sign_colour(category: str, kind: str) -> tuple[int, int, int]:
    """A sign's background colour: the kind's house colour when it has one, else a stable pick."""
    if kind in SIGN_KIND:
        return SIGN_KIND[kind]
    return SIGN_PALETTE[int(_hash01("sign", category, kind)[0] * len(SIGN_PALETTE))]


def _text_width_em(text: str) -> float:
    """Width of ``text`` in units of the font size (for sizing sign boards)."""
    return _font(100).getlength(text) / 100.0


def _render_sign(name: str, rgb: tuple[int, int, int], width_m: float, height_m: float) -> np.ndarray:
    """Draw one sign board: coloured background, darker frame, the name centred."""
    from PIL import Image, ImageDraw

    th = SIGN_TEX_H
    tw = max(8, int(round(th * width_m / height_m)))
    bg = tuple(int(v) for v in rgb)
    lum = 0.299 * bg[0] + 0.587 * bg[1] + 0.114 * bg[2]
    fg = (20, 20, 20) if lum > 150 else (250, 250, 245)
    frame = tuple(int(v * 0.6) for v in bg)
    img = Image.new("RGB", (tw, th), frame)
    ImageDraw.Draw(img).rectangle([2, 2, tw - 3, th - 3], fill=bg)
    size = max(8, int(round(th * SIGN_TEXT_FRAC * 1.3)))  # font size ~ 1.3 x cap height
    font = _font(size)
    text_w = int(np.ceil(font.getlength(name))) + 2
    text = Image.new("RGB", (text_w, th), bg)
    ImageDraw.Draw(text).text((text_w / 2, th / 2), name, font=font, fill=fg, anchor="mm")
    avail = tw - 8
    if text_w > avail:  # squeeze long names horizontally rather than cut them
        text = text.resize((avail, th), Image.Resampling.LANCZOS)
        text_w = avail
    img.paste(text, ((tw - text_w) // 2, 0))
    ImageDraw.Draw(img).rectangle([0, 0, tw - 1, th - 1], outline=frame, width=2)
    return np.asarray(img, dtype=np.uint8)


@dataclass
class _Signs:
    """Sign boards sorted by wall (freestanding ones, ``wall == -1``, first); textures are drawn on first use.

    ``u0 .. u1`` is the board's extent along its wall in metres (for a post: the
    lateral extent around its centre), ``z0 .. z1`` its height above the ground.
    """

    wall: np.ndarray
    u0: np.ndarray
    u1: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    poi: np.ndarray  # row in Scene.pois
    x: np.ndarray  # post position for a freestanding sign (wall == -1), else nan
    y: np.ndarray
    name: list[str]
    rgb: list[tuple[int, int, int]]
    textures: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)

    def texture(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (level-0 texture, level-1 texture, mean colour) of sign ``i``."""
        if i not in self.textures:
            from PIL import Image

            tex0 = _render_sign(self.name[i], self.rgb[i], float(self.u1[i] - self.u0[i]),
                                float(self.z1[i] - self.z0[i]))
            h, w = tex0.shape[:2]
            tex1 = np.asarray(
                Image.fromarray(tex0).resize((max(1, w // 2), max(1, h // 2)), Image.Resampling.BOX), dtype=np.uint8
            )
            self.textures[i] = (tex0, tex1, tex0.reshape(-1, 3).mean(axis=0).astype(np.float32) / 255.0)
        return self.textures[i]


def pack_atlas(signs: _Signs, sign_ids: np.ndarray) -> tuple[np.ndarray, ...]:
    """Pack the textures of signs ``sign_ids`` into one flat atlas for the shading kernel.

    Returns ``(a_off, a_tw, a_th, a_mean, atlas)``: per slot ``q`` (the position
    in ``sign_ids``) and mip level, the offset of the texture in ``atlas`` (flat
    RGB uint8), its width and height in texels, and the slot's mean colour.
    """
    n = max(1, len(sign_ids))
    a_off = np.zeros((n, 2), np.int64)
    a_tw = np.ones((n, 2), np.int64)
    a_th = np.ones((n, 2), np.int64)
    a_mean = np.zeros((n, 3), np.float64)
    chunks, off = [], 0
    for q, j in enumerate(sign_ids):
        tex0, tex1, mean = signs.texture(int(j))
        for lvl, tex in enumerate((tex0, tex1)):
            a_off[q, lvl] = off
            a_th[q, lvl], a_tw[q, lvl] = tex.shape[:2]
            chunks.append(tex.reshape(-1))
            off += tex.size
        a_mean[q] = mean
    atlas = np.concatenate(chunks) if chunks else np.zeros(3, np.uint8)
    return a_off, a_tw, a_th, a_mean, atlas
