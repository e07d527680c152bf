"""The ``render`` provider: offline street-level panoramas drawn from OSM geometry.

Real imagery cannot be reached from the build machines, so the pipeline renders
its own 360-degree views from the graph stage's buildings, POIs, trees and
streets. The result is a stand-in for Street View (``provider = render``,
licensed ODbL like the data it is drawn from), good enough that places look
different and that named shop signs make some views better landmarks than
others.

How it works (numpy plus three small numba kernels, single-threaded):

1. ``Scene`` projects everything to local metres once: building rings become
   wall segments (exteriors counter-clockwise, holes clockwise, so the outward
   normal is on the right and a sign's text reads left to right from outside),
   split into pieces of at most 20 m and bucketed in a uniform grid. Every named
   shop / amenity / tourism POI becomes a sign board on the nearest wall within
   20 m, or, with no wall near or no room left on it, a board on a post.
2. Per panorama, the grid gives the wall pieces, trees and posts within the
   radius. Each front-facing piece is rasterised column by column: the ray of
   every image column inside the piece's angular span is intersected with it,
   and the vertical span from the ground ``atan(-cam_h / d)`` to the top
   ``atan((h - cam_h) / d)`` is written through a depth buffer. The nearest
   surface wins per pixel, so a building in front occludes the one behind and a
   taller one behind shows above it. (This is the column ray caster with an
   unbounded per-column hit list: the depth buffer replaces "keep the K nearest
   hits and paint far to near", with no K to tune.) Trees (trunk and crown) and
   sign posts are camera-facing billboards in the same depth buffer.
3. A shading pass colours every pixel: façade colour (``building:colour`` or a
   stable per-building colour) with windows on a grid in the wall's own (u, z)
   metres, sign textures (PIL text, two mip levels) on their walls, Lambert
   shade from a fixed sun, the ground from a per-panorama 0.5 m raster of the
   street network (asphalt, lighter sidewalks and façade pavements), a sky dome
   with clouds, and haze towards the horizon colour with distance.

Image conventions are those of ``projection.py``: column ``c`` looks at
compass bearing ``heading + ((c + 0.5) / W - 0.5) * 360``.
"""

from __future__ import annotations

import functools
import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numba
import numpy as np
import pandas as pd

from core.errors import InputFileError
from core.geo import LocalProjection
from .base import PanoRequest, PanoResult

log = logging.getLogger(__name__)

LICENSE = "ODbL-1.0"
ATTRIBUTION = "© OpenStreetMap contributors (rendered)"

# --- Geometry and look. Distances in metres. ---------------------------------
WALL_PIECE_M = 20.0  # long walls are split so the grid can use midpoints
GRID_CELL_M = 50.0
SIGN_SNAP_M = 20.0  # a POI further than this from any wall gets no façade sign
SIGN_H_M = 1.2  # sign board height
SIGN_TEXT_FRAC = 0.62  # text cap height as a share of the board height
POST_Z_M = 2.0  # freestanding boards: bottom edge and height
POST_H_M = 0.9
POST_RADIUS_M = 120.0
SIGN_TEX_H = 40  # texture rows per sign board (level 0; level 1 is half)
TREE_RADIUS_M = 120.0
GROUND_RES_M = 0.5
GROUND_N = 512  # ground raster is GROUND_N x GROUND_N cells around the camera
SIDEWALK_M = 2.5
FACADE_PAVING_M = 3.5  # paved strip along every wall
FOG_M = 320.0  # e-folding distance of the haze

GROUND_PALETTE = np.array([(0.47, 0.51, 0.40), (0.64, 0.62, 0.59), (0.31, 0.31, 0.33)])  # other, paving, asphalt
SKY_TOP = (0.36, 0.56, 0.84)
SKY_HORIZON = (0.80, 0.86, 0.92)
SUN_AZIMUTH_DEG = 215.0  # afternoon sun from the south-west (northern hemisphere)
SUN_ELEVATION_DEG = 35.0

# Carriageway widths by OSM highway class (OSM wiki "Key:highway"; typical
# European lane counts x 3 m). Value 2 = asphalt, 1 = paving (sidewalk, plaza).
ROAD_WIDTH_M = {
    "motorway": 14.0, "motorway_link": 7.0, "trunk": 12.0, "trunk_link": 7.0,
    "primary": 11.0, "primary_link": 7.0, "secondary": 9.0, "secondary_link": 6.0,
    "tertiary": 8.0, "tertiary_link": 6.0, "unclassified": 6.0, "residential": 6.0,
    "living_street": 5.0, "service": 4.0, "road": 6.0, "busway": 7.0,
}
PAVED_WIDTH_M = {"pedestrian": 8.0, "footway": 2.5, "path": 2.0, "cycleway": 2.5, "steps": 3.0,
                 "corridor": 2.5, "track": 3.0, "bridleway": 2.0, "trail": 1.5}
NO_SIDEWALK = {"motorway", "motorway_link", "trunk", "trunk_link"}

# Amenity kinds that are street furniture, not a business with a sign on a wall.
NOT_A_SIGN = {
    "parking", "parking_entrance", "parking_space", "bicycle_parking", "motorcycle_parking",
    "bench", "waste_basket", "waste_disposal", "recycling", "fountain", "clock", "drinking_water",
    "taxi", "bicycle_rental", "charging_station", "vending_machine", "post_box", "telephone",
    "shelter", "grave_yard", "toilets", "atm", "bus_station", "ferry_terminal",
}
SIGN_CATEGORIES = ("shop", "amenity", "tourism")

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
TREE_GREENS = np.array([(60, 110, 48), (74, 124, 52), (52, 96, 56), (88, 130, 60)], np.float32) / 255.0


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
    from PIL import ImageFont

    path = _font_path()
    if path is not None:
        return ImageFont.truetype(path, size)
    return ImageFont.load_default(size=size)


def _sign_colour(category: str, kind: str) -> tuple[int, int, int]:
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


class _Grid:
    """Uniform grid over item midpoints; ``query`` returns items near a point, sorted."""

    def __init__(self, x: np.ndarray, y: np.ndarray, *, pad: float, cell: float = GRID_CELL_M):
        self.n = len(x)
        self.pad = float(pad)
        self.cell = float(cell)
        self.x, self.y = np.asarray(x, float), np.asarray(y, float)
        if self.n == 0:
            self.x0 = self.y0 = 0.0
            self.nx = self.ny = 1
            self.start = np.zeros(2, np.int64)
            self.order = np.zeros(0, np.int64)
            return
        self.x0, self.y0 = float(self.x.min()), float(self.y.min())
        ix = ((self.x - self.x0) // cell).astype(np.int64)
        iy = ((self.y - self.y0) // cell).astype(np.int64)
        self.nx, self.ny = int(ix.max()) + 1, int(iy.max()) + 1
        key = ix * self.ny + iy
        self.order = np.argsort(key, kind="stable")
        self.start = np.searchsorted(key[self.order], np.arange(self.nx * self.ny + 1))

    def query(self, x: float, y: float, radius: float) -> np.ndarray:
        if self.n == 0:
            return np.zeros(0, np.int64)
        r = radius + self.pad
        ix0 = max(0, int((x - r - self.x0) // self.cell))
        ix1 = min(self.nx - 1, int((x + r - self.x0) // self.cell))
        iy0 = max(0, int((y - r - self.y0) // self.cell))
        iy1 = min(self.ny - 1, int((y + r - self.y0) // self.cell))
        if ix0 > ix1 or iy0 > iy1:
            return np.zeros(0, np.int64)
        cells = (np.arange(ix0, ix1 + 1)[:, None] * self.ny + np.arange(iy0, iy1 + 1)[None, :]).ravel()
        starts, ends = self.start[cells], self.start[cells + 1]
        lengths = ends - starts
        total = int(lengths.sum())
        if total == 0:
            return np.zeros(0, np.int64)
        # Concatenate the cells' slices of ``order`` without a Python loop.
        offs = np.repeat(starts - np.cumsum(lengths) + lengths, lengths) + np.arange(total)
        idx = self.order[offs]
        keep = (self.x[idx] - x) ** 2 + (self.y[idx] - y) ** 2 <= r * r
        return np.sort(idx[keep])


def _as_frame(df, name: str, required: tuple[str, ...]) -> pd.DataFrame:
    if df is None:
        return pd.DataFrame({c: [] for c in required})
    if not isinstance(df, pd.DataFrame):
        msg = f"{name} must be a DataFrame or GeoDataFrame, got {type(df).__name__}."
        raise TypeError(msg)
    missing = [c for c in required if c not in df.columns]
    if missing:
        msg = f"{name} lacks the column(s) {missing!r} (see docs/ARTIFACTS.md); it has {list(df.columns)!r}."
        raise InputFileError(msg)
    return df


def _geometry_wgs84(df: pd.DataFrame):
    """The geometry column as a shapely array in lon/lat, reprojecting a GeoDataFrame if needed."""
    geom = df.geometry if hasattr(df, "geometry") and "geometry" in df.columns else df["geometry"]
    crs = getattr(geom, "crs", None)
    if crs is not None and not crs.equals("EPSG:4326"):
        geom = geom.to_crs(4326)
    return np.asarray(geom.values if hasattr(geom, "values") else geom, dtype=object)


def _point_xy(df: pd.DataFrame, proj: LocalProjection) -> tuple[np.ndarray, np.ndarray]:
    import shapely

    if len(df) == 0:
        return np.zeros(0), np.zeros(0)
    geoms = _geometry_wgs84(df)
    pts = shapely.point_on_surface(geoms)
    lon, lat = shapely.get_x(pts), shapely.get_y(pts)
    return proj.to_xy(lat, lon)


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

            tex0 = _render_sign(self.name[i], self.rgb[i], float(self.u1[i] - self.u0[i]), float(self.z1[i] - self.z0[i]))
            h, w = tex0.shape[:2]
            tex1 = np.asarray(
                Image.fromarray(tex0).resize((max(1, w // 2), max(1, h // 2)), Image.Resampling.BOX), dtype=np.uint8
            )
            self.textures[i] = (tex0, tex1, tex0.reshape(-1, 3).mean(axis=0).astype(np.float32) / 255.0)
        return self.textures[i]


class Scene:
    """The renderable world of one region, in local metres around ``origin``.

    Takes the graph stage's tables (docs/ARTIFACTS.md): ``buildings`` (geometry,
    ``height_m``, ``colour``, ``osm_id``), ``pois`` (geometry, ``category``,
    ``kind``, ``name``, ``brand``), ``trees`` (geometry), and ``edges`` (``u``,
    ``v``, ``highway``) with ``nodes`` (``node_id``, ``lat``, ``lon``). Any of
    them may be ``None`` or empty, as long as buildings or nodes fix the origin.
    """

    def __init__(self, *, buildings, pois=None, trees=None, edges=None, nodes=None,
                 origin: tuple[float, float] | None = None):
        import shapely

        buildings = _as_frame(buildings, "buildings", ("geometry",))
        pois = _as_frame(pois, "pois", ("geometry",))
        trees = _as_frame(trees, "trees", ("geometry",))
        edges = _as_frame(edges, "edges", ("u", "v"))
        nodes = _as_frame(nodes, "nodes", ("node_id", "lat", "lon"))
        self.buildings = buildings.reset_index(drop=True)
        self.pois = pois.reset_index(drop=True)

        bgeoms = _geometry_wgs84(self.buildings) if len(self.buildings) else np.zeros(0, object)
        if origin is None:
            if len(bgeoms):
                minx, miny, maxx, maxy = shapely.total_bounds(bgeoms)
            elif len(nodes):
                minx, maxx, miny, maxy = nodes.lon.min(), nodes.lon.max(), nodes.lat.min(), nodes.lat.max()
            else:
                msg = "The scene has neither buildings nor nodes; there is nothing to render."
                raise InputFileError(msg)
            origin = ((miny + maxy) / 2.0, (minx + maxx) / 2.0)
        self.origin = (float(origin[0]), float(origin[1]))
        self.proj = LocalProjection(*self.origin)

        self._build_buildings(bgeoms)
        self._build_roads(edges, nodes)
        self._build_signs()
        self._build_trees(trees)
        log.info(
            "Scene: %s buildings, %s wall pieces, %s signs, %s trees, %s street segments",
            f"{len(self.buildings):,}", f"{len(self.p_wall):,}", f"{len(self.signs.wall):,}",
            f"{len(self.t_x):,}", f"{len(self.r_x0):,}",
        )

    # --- construction ---------------------------------------------------------
    @classmethod
    def from_graph_dir(cls, path: str | Path) -> Scene:
        """Load a scene from the graph stage's folder (``buildings.parquet`` and friends)."""
        import geopandas as gpd

        path = Path(path)
        if not (path / "buildings.parquet").exists():
            msg = f"{str(path / 'buildings.parquet')!r} does not exist; run the graph stage first."
            raise InputFileError(msg)

        def geo(name):
            p = path / name
            return gpd.read_parquet(p) if p.exists() else None

        def plain(name):
            p = path / name
            return pd.read_parquet(p) if p.exists() else None

        return cls(buildings=geo("buildings.parquet"), pois=geo("pois.parquet"), trees=geo("trees.parquet"),
                   edges=plain("edges.parquet"), nodes=plain("nodes.parquet"))

    def _build_buildings(self, geoms: np.ndarray) -> None:
        import shapely

        b = self.buildings
        n = len(b)
        height = pd.to_numeric(b["height_m"], errors="coerce").to_numpy(float) if "height_m" in b else np.full(n, 10.0)
        height = np.where(np.isfinite(height) & (height > 0), height, 10.0)
        osm_id = b["osm_id"].to_numpy(np.int64) if "osm_id" in b else np.arange(n, dtype=np.int64)
        self.b_h = height.astype(np.float64)
        self.b_osm_id = osm_id
        cols = b["colour"].tolist() if "colour" in b else [None] * n
        self.b_col = np.zeros((n, 3), np.float64)
        self.b_style = np.zeros((n, 4), np.float64)  # storey, column spacing, window width, window height
        for i in range(n):
            h = _hash01("building", osm_id[i])
            rgb = _parse_colour(cols[i])
            if rgb is None:
                rgb = FACADE_PALETTE[int(h[0] * len(FACADE_PALETTE))] * (0.94 + 0.12 * h[1])
            self.b_col[i] = np.clip(rgb, 0, 1)
            self.b_style[i] = (3.0 + 0.4 * h[2], 2.6 + 1.0 * h[3], 0.34 + 0.22 * h[4], 0.38 + 0.2 * h[5])

        # Every ring of every polygon becomes walls; vectorised through shapely.
        if n:
            parts, part_bld = shapely.get_parts(geoms, return_index=True)
            polys = parts[shapely.get_type_id(parts) == 3]
            part_bld = part_bld[shapely.get_type_id(parts) == 3]
            rings, ring_poly = shapely.get_rings(polys, return_index=True)
            coords, ring_of = shapely.get_coordinates(rings, return_index=True)
        else:
            rings, ring_poly, coords, ring_of, part_bld = (np.zeros(0),) * 2 + (np.zeros((0, 2)),) + (np.zeros(0, int),) * 2
        x, y = self.proj.to_xy(coords[:, 1], coords[:, 0]) if len(coords) else (np.zeros(0), np.zeros(0))
        same = ring_of[1:] == ring_of[:-1]  # consecutive vertices of one ring form a wall
        x0, y0, x1, y1 = x[:-1][same], y[:-1][same], x[1:][same], y[1:][same]
        wring = ring_of[:-1][same]
        # Orientation: exteriors counter-clockwise, holes clockwise, so the outside of the
        # building is always on the right of a wall's direction.
        if len(rings):
            area = np.zeros(len(rings))
            np.add.at(area, wring, x0 * y1 - x1 * y0)
            first_ring = np.r_[True, ring_poly[1:] != ring_poly[:-1]]
            flip = np.where(first_ring, area < 0, area > 0)[wring]
            x0, x1 = np.where(flip, x1, x0), np.where(flip, x0, x1)
            y0, y1 = np.where(flip, y1, y0), np.where(flip, y0, y1)
            wbld = part_bld[ring_poly[wring]]
        else:
            wbld = np.zeros(0, np.int64)
        length = np.hypot(x1 - x0, y1 - y0)
        ok = length > 0.05
        self.w_x0, self.w_y0, self.w_x1, self.w_y1 = x0[ok], y0[ok], x1[ok], y1[ok]
        self.w_len = length[ok]
        self.w_bld = wbld[ok].astype(np.int64)
        self.w_nx = (self.w_y1 - self.w_y0) / self.w_len  # outward normal = direction turned right
        self.w_ny = -(self.w_x1 - self.w_x0) / self.w_len

        # Pieces of at most WALL_PIECE_M, remembering where they sit on their wall.
        k = np.maximum(1, np.ceil(self.w_len / WALL_PIECE_M)).astype(np.int64)
        wall = np.repeat(np.arange(len(k)), k)
        j = np.arange(len(wall)) - np.repeat(np.cumsum(k) - k, k)
        t0, t1 = j / k[wall], (j + 1) / k[wall]
        dx, dy = self.w_x1 - self.w_x0, self.w_y1 - self.w_y0
        self.p_wall = wall
        self.p_x0 = self.w_x0[wall] + t0 * dx[wall]
        self.p_y0 = self.w_y0[wall] + t0 * dy[wall]
        self.p_x1 = self.w_x0[wall] + t1 * dx[wall]
        self.p_y1 = self.w_y0[wall] + t1 * dy[wall]
        self.p_u0 = t0 * self.w_len[wall]
        self.p_len = (t1 - t0) * self.w_len[wall]
        self.p_h = self.b_h[self.w_bld[wall]]
        self.wall_grid = _Grid((self.p_x0 + self.p_x1) / 2, (self.p_y0 + self.p_y1) / 2, pad=WALL_PIECE_M / 2 + 1)

    def _build_signs(self) -> None:
        """Attach every named shop / amenity / tourism POI to a wall, or give it a sign post.

        A POI goes on the nearest wall within ``SIGN_SNAP_M`` (it is usually mapped
        inside its building or at its door), centred on the POI's projection onto
        the wall, shifted along the wall or up a storey to avoid signs already
        there. A POI with no wall near (a kiosk, an artwork, a café in a park) or
        no room left on its wall gets a freestanding board on a post, facing the
        viewer, a metre out from the façade in the latter case.
        """
        import shapely

        p = self.pois
        n = len(p)
        self.signs = _Signs(*(np.zeros(0, t) for t in (np.int64, float, float, float, float, np.int64, float, float)), [], [])
        self.w_sign_start = np.zeros(len(self.w_len) + 1, np.int64)
        self.posts = np.zeros(0, np.int64)
        self.post_grid = _Grid(np.zeros(0), np.zeros(0), pad=0.0)
        if n == 0:
            p = pd.DataFrame({"name": pd.Series([], dtype=object), "category": pd.Series([], dtype=object),
                              "kind": pd.Series([], dtype=object), "geometry": pd.Series([], dtype=object)})
        name = p["name"].astype(object) if "name" in p else pd.Series([None] * n)
        if "brand" in p:
            name = name.where(name.notna() & (name.astype(str).str.strip() != ""), p["brand"].astype(object))
        category = p["category"].astype(str) if "category" in p else pd.Series(["shop"] * n)
        kind = p["kind"].astype(str) if "kind" in p else pd.Series([""] * n)
        keep = (
            name.notna().to_numpy()
            & (name.astype(str).str.strip() != "").to_numpy()
            & category.isin(SIGN_CATEGORIES).to_numpy()
            & ~((category == "amenity") & kind.isin(NOT_A_SIGN)).to_numpy()
        )
        rows = np.flatnonzero(keep)
        px, py = _point_xy(p.iloc[rows], self.proj)
        wall_of = np.full(rows.size, -1, np.int64)
        usable = np.flatnonzero((self.w_len >= 2.5) & (self.b_h[self.w_bld] >= SIGN_H_M + 1.0))
        if usable.size:
            lines = shapely.linestrings(np.stack([
                np.stack([self.w_x0[usable], self.w_y0[usable]], 1),
                np.stack([self.w_x1[usable], self.w_y1[usable]], 1)], 1))
            qi, ti = shapely.STRtree(lines).query_nearest(shapely.points(px, py), max_distance=SIGN_SNAP_M, all_matches=False)
            wall_of[qi] = usable[ti]
        if len(self.w_len):
            w = np.maximum(wall_of, 0)
            ex, ey = self.w_x1[w] - self.w_x0[w], self.w_y1[w] - self.w_y0[w]
            L = self.w_len[w]
            uc = np.clip(((px - self.w_x0[w]) * ex + (py - self.w_y0[w]) * ey) / L, 0.0, L)
        else:  # no walls at all: every sign stands on a post
            w = ex = ey = L = uc = np.zeros(rows.size)

        out = {k: [] for k in ("wall", "u0", "u1", "z0", "z1", "poi", "x", "y", "name", "rgb")}

        def add(wall, lo, hi, z0, z1, i, x, y, text):
            row = int(rows[i])
            for key, val in (("wall", wall), ("u0", lo), ("u1", hi), ("z0", z0), ("z1", z1), ("poi", row),
                             ("x", x), ("y", y), ("name", text),
                             ("rgb", _sign_colour(str(category.iloc[row]), str(kind.iloc[row])))):
                out[key].append(val)

        # Greedy placement, wall by wall, left to right along each wall.
        occupied: dict[tuple[int, int], list[tuple[float, float]]] = {}
        for i in np.lexsort((rows, uc, wall_of)):
            text = str(name.iloc[int(rows[i])]).strip()
            board = _text_width_em(text) * SIGN_H_M * SIGN_TEXT_FRAC * 1.3 + 0.6
            wl = int(wall_of[i])
            if wl >= 0:
                h = float(self.b_h[self.w_bld[wl]])
                width = min(16.0, max(2.5, board), float(L[i]) - 0.3)
                base = 3.2 if h >= 6.0 else max(0.3, h - SIGN_H_M - 0.4)
                placed = False
                for level in range(2):
                    z0 = base + 1.8 * level
                    if z0 + SIGN_H_M > h - 0.2:
                        break
                    lo = float(np.clip(uc[i] - width / 2, 0.15, max(0.15, L[i] - 0.15 - width)))
                    taken = occupied.setdefault((wl, level), [])
                    for a, b in sorted(taken):
                        if lo < b + 0.3 and lo + width > a - 0.3:
                            lo = b + 0.3
                    if lo + width <= L[i] - 0.15:
                        taken.append((lo, lo + width))
                        add(wl, lo, lo + width, z0, z0 + SIGN_H_M, i, np.nan, np.nan, text)
                        placed = True
                        break
                if placed:
                    continue
                # No room on the wall: a post a metre in front of the façade.
                t = uc[i] / max(L[i], 1e-9)
                x = self.w_x0[w[i]] + t * ex[i] + 1.0 * self.w_nx[w[i]]
                y = self.w_y0[w[i]] + t * ey[i] + 1.0 * self.w_ny[w[i]]
            else:
                x, y = float(px[i]), float(py[i])
            width = min(6.0, max(1.5, board * POST_H_M / SIGN_H_M))
            add(-1, -width / 2, width / 2, POST_Z_M, POST_Z_M + POST_H_M, i, float(x), float(y), text)

        self._add_building_names(out, set(out["name"]))
        if not out["wall"]:
            return
        srt = np.argsort(np.asarray(out["wall"]), kind="stable")
        arr = {k: np.asarray(out[k])[srt] for k in ("wall", "u0", "u1", "z0", "z1", "poi", "x", "y")}
        self.signs = _Signs(arr["wall"].astype(np.int64), arr["u0"].astype(float), arr["u1"].astype(float),
                            arr["z0"].astype(float), arr["z1"].astype(float), arr["poi"].astype(np.int64),
                            arr["x"].astype(float), arr["y"].astype(float),
                            [out["name"][i] for i in srt], [out["rgb"][i] for i in srt])
        self.w_sign_start = np.searchsorted(self.signs.wall, np.arange(len(self.w_len) + 1)).astype(np.int64)
        self.posts = np.flatnonzero(self.signs.wall < 0)
        self.post_grid = _Grid(self.signs.x[self.posts], self.signs.y[self.posts], pad=0.0)

    def _add_building_names(self, out: dict, taken: set[str]) -> None:
        """Letter each named building's name high on its street-facing wall (``poi = -1``).

        Named buildings (a museum, a department store, a ministry) are what people
        give as landmarks. The board goes on the wall of at least 6 m whose
        outside is nearest to a street, below the roof line; a name some POI sign
        already shows is not repeated.
        """
        import shapely

        if "name" not in self.buildings or len(self.w_len) == 0:
            return
        names = self.buildings["name"].astype(object)
        named = [i for i, v in enumerate(names) if isinstance(v, str) and v.strip() and v.strip() not in taken]
        if not named:
            return
        walls = np.flatnonzero(np.isin(self.w_bld, named) & (self.w_len >= 6.0))
        if walls.size == 0:
            return
        mx = (self.w_x0[walls] + self.w_x1[walls]) / 2 + 2.0 * self.w_nx[walls]
        my = (self.w_y0[walls] + self.w_y1[walls]) / 2 + 2.0 * self.w_ny[walls]
        if len(self.r_x0):
            streets = shapely.STRtree(shapely.linestrings(np.stack([
                np.stack([self.r_x0, self.r_y0], 1), np.stack([self.r_x1, self.r_y1], 1)], 1)))
            _, dist = streets.query_nearest(shapely.points(mx, my), return_distance=True, all_matches=False)
        else:
            dist = np.zeros(walls.size)
        # Per building: the nearest-to-street wall, the longer one on ties.
        order = np.lexsort((-self.w_len[walls], np.round(dist, 1), self.w_bld[walls]))
        first = np.r_[True, self.w_bld[walls][order][1:] != self.w_bld[walls][order][:-1]]
        for w in walls[order][first]:
            b = int(self.w_bld[w])
            h, L = float(self.b_h[b]), float(self.w_len[w])
            board_h = 1.5
            if h < 7.0:
                continue
            text = str(names.iloc[b]).strip()
            width = min(L - 1.0, _text_width_em(text) * board_h * SIGN_TEXT_FRAC * 1.3 + 0.8)
            z0 = h - 0.6 - board_h
            rgb = tuple(int(v) for v in np.clip(self.b_col[b] * 255 * 0.45, 0, 255))
            for key, val in (("wall", int(w)), ("u0", (L - width) / 2), ("u1", (L + width) / 2), ("z0", z0),
                             ("z1", z0 + board_h), ("poi", -1), ("x", np.nan), ("y", np.nan), ("name", text), ("rgb", rgb)):
                out[key].append(val)

    def _build_trees(self, trees: pd.DataFrame) -> None:
        self.t_x, self.t_y = _point_xy(trees, self.proj)
        ids = trees["osm_id"].to_numpy() if "osm_id" in trees and len(trees) else np.arange(len(self.t_x))
        h = np.array([_hash01("tree", i)[:4] for i in ids]).reshape(-1, 4)
        self.t_rad = 1.8 + 1.6 * h[:, 0]
        self.t_trunk = 2.2 + 1.6 * h[:, 1]
        self.t_zc = self.t_trunk + 0.75 * self.t_rad
        self.t_col = TREE_GREENS[(h[:, 2] * len(TREE_GREENS)).astype(int) % len(TREE_GREENS)] * (0.9 + 0.2 * h[:, 3:4])
        self.t_col = self.t_col.astype(np.float32).reshape(-1, 3)
        self.tree_grid = _Grid(self.t_x, self.t_y, pad=0.0)

    def _build_roads(self, edges: pd.DataFrame, nodes: pd.DataFrame) -> None:
        if len(edges) and len(nodes):
            lat = pd.Series(nodes["lat"].to_numpy(float), index=nodes["node_id"].to_numpy(np.int64))
            lon = pd.Series(nodes["lon"].to_numpy(float), index=nodes["node_id"].to_numpy(np.int64))
            u, v = edges["u"].to_numpy(np.int64), edges["v"].to_numpy(np.int64)
            a, b = np.minimum(u, v), np.maximum(u, v)
            hw = edges["highway"].astype(str).to_numpy() if "highway" in edges else np.full(len(u), "residential")
            # Edges come in both directions; draw each street segment once.
            _, first = np.unique(np.stack([a, b], 1), axis=0, return_index=True)
            first = np.sort(first)
            ok = np.isin(a[first], lat.index) & np.isin(b[first], lat.index)
            first = first[ok]
            x0, y0 = self.proj.to_xy(lat.loc[a[first]].to_numpy(), lon.loc[a[first]].to_numpy())
            x1, y1 = self.proj.to_xy(lat.loc[b[first]].to_numpy(), lon.loc[b[first]].to_numpy())
            hw = hw[first]
        else:
            x0 = y0 = x1 = y1 = np.zeros(0)
            hw = np.zeros(0, dtype=object)
        road_w = np.array([ROAD_WIDTH_M.get(h, 0.0) for h in hw])
        paved_w = np.array([PAVED_WIDTH_M.get(h, 0.0) for h in hw])
        walk_w = np.where(road_w > 0, np.where(np.isin(hw, list(NO_SIDEWALK)), road_w, road_w + 2 * SIDEWALK_M), paved_w)
        unknown = (road_w == 0) & (paved_w == 0)
        road_w[unknown] = 5.0  # an unlisted class: draw it as a narrow street
        walk_w[unknown] = 5.0 + 2 * SIDEWALK_M
        self.r_x0, self.r_y0, self.r_x1, self.r_y1 = x0, y0, x1, y1
        self.r_road_half = road_w / 2.0
        self.r_walk_half = walk_w / 2.0
        half_len = np.hypot(x1 - x0, y1 - y0) / 2.0
        pad = float(half_len.max() + walk_w.max()) if len(half_len) else 0.0
        self.road_grid = _Grid((x0 + x1) / 2, (y0 + y1) / 2, pad=pad)

    # --- queries --------------------------------------------------------------
    def xy(self, lat: float, lon: float) -> tuple[float, float]:
        x, y = self.proj.to_xy(lat, lon)
        return float(x), float(y)


# --- numba kernels -----------------------------------------------------------
# What a pixel shows (``kbuf``); ``idbuf`` holds the index within that kind's
# per-panorama arrays, ``tbuf`` the position along the wall (0..1) or the
# lateral offset in metres for a billboard.
K_NONE, K_WALL, K_CROWN, K_TRUNK, K_BOARD, K_POLE = 0, 1, 2, 3, 4, 5
@numba.njit(cache=True)
def _raster_walls(x0, y0, x1, y1, h, sin_az, cos_az, heading, cam_h, zbuf, kbuf, idbuf, tbuf, col_d, col_w):
    """Depth-buffer every front-facing wall piece into the image, column by column."""
    H, W = zbuf.shape
    two_pi = 2.0 * np.pi
    for i in range(x0.size):
        ax, ay, bx, by = x0[i], y0[i], x1[i], y1[i]
        ex, ey = bx - ax, by - ay
        cpe = ax * ey - ay * ex  # cross(p0, e): negative when the camera sees the outside
        if cpe >= 0.0:
            continue
        a0 = np.arctan2(ax, ay)  # compass azimuth of the endpoints
        a1 = np.arctan2(bx, by)
        span = (a1 - a0) % two_pi
        xs = (((a0 - heading) / two_pi + 0.5) % 1.0) * W
        c_first = int(np.ceil(xs - 0.5))
        c_last = int(np.floor(xs + span / two_pi * W - 0.5))
        top_rel = h[i] - cam_h
        for cc in range(c_first, c_last + 1):
            c = cc % W
            rx, ry = sin_az[c], cos_az[c]
            den = rx * ey - ry * ex  # cross(r, e)
            if den >= 0.0:
                continue
            t = (ax * ry - ay * rx) / den
            s = cpe / den
            if t < 0.0:
                t = 0.0
            elif t > 1.0:
                t = 1.0
            if s < 0.3:
                s = 0.3
            y_top = (0.5 - np.arctan(top_rel / s) / np.pi) * H
            y_bot = (0.5 - np.arctan(-cam_h / s) / np.pi) * H
            r0 = max(0, int(np.ceil(y_top - 0.5)))
            r1 = min(H - 1, int(np.floor(y_bot - 0.5)))
            for r in range(r0, r1 + 1):
                if s < zbuf[r, c]:
                    zbuf[r, c] = s
                    kbuf[r, c] = K_WALL
                    idbuf[r, c] = i
                    tbuf[r, c] = t
            if s < col_d[c]:
                col_d[c] = s
                col_w[c] = i


@numba.njit(cache=True)
def _raster_trees(tx, ty, rad, trunk, zc, sin_az, cos_az, heading, cam_h, zbuf, kbuf, idbuf, tbuf):
    """Depth-buffer trees as camera-facing billboards: a trunk and an elliptic crown."""
    H, W = zbuf.shape
    two_pi = 2.0 * np.pi
    for k in range(tx.size):
        D = np.hypot(tx[k], ty[k])
        R = rad[k]
        if D < R + 0.5:
            continue
        a = np.arctan2(tx[k], ty[k])
        half = np.arcsin(R / D)
        xs = (((a - half - heading) / two_pi + 0.5) % 1.0) * W
        c_first = int(np.ceil(xs - 0.5))
        c_last = int(np.floor(xs + 2.0 * half / two_pi * W - 0.5))
        for cc in range(c_first, c_last + 1):
            c = cc % W
            # Lateral offset and depth of the column's ray at the tree.
            o = tx[k] * cos_az[c] - ty[k] * sin_az[c]
            s = tx[k] * sin_az[c] + ty[k] * cos_az[c]
            if s <= 0.3 or abs(o) >= R:
                continue
            hh = np.sqrt(R * R - o * o)
            d = s - 0.6 * hh
            r0 = max(0, int(np.ceil((0.5 - np.arctan((zc[k] + hh - cam_h) / d) / np.pi) * H - 0.5)))
            r1 = min(H - 1, int(np.floor((0.5 - np.arctan((zc[k] - 0.85 * hh - cam_h) / d) / np.pi) * H - 0.5)))
            for r in range(r0, r1 + 1):
                if d < zbuf[r, c]:
                    zbuf[r, c] = d
                    kbuf[r, c] = K_CROWN
                    idbuf[r, c] = k
                    tbuf[r, c] = o
            tr = 0.12 + 0.05 * R
            if abs(o) < tr:
                r0 = max(0, int(np.ceil((0.5 - np.arctan((zc[k] - 0.3 * R - cam_h) / s) / np.pi) * H - 0.5)))
                r1 = min(H - 1, int(np.floor((0.5 - np.arctan(-cam_h / s) / np.pi) * H - 0.5)))
                for r in range(r0, r1 + 1):
                    if s < zbuf[r, c]:
                        zbuf[r, c] = s
                        kbuf[r, c] = K_TRUNK
                        idbuf[r, c] = k
                        tbuf[r, c] = o


@numba.njit(cache=True)
def _raster_posts(px, py, u0, u1, z0, z1, sin_az, cos_az, heading, cam_h, zbuf, kbuf, idbuf, tbuf):
    """Depth-buffer freestanding sign boards: camera-facing billboards on one or two poles."""
    H, W = zbuf.shape
    two_pi = 2.0 * np.pi
    for k in range(px.size):
        D = np.hypot(px[k], py[k])
        if D < 1.0:
            continue
        a = np.arctan2(px[k], py[k])
        half = np.arctan(max(-u0[k], u1[k]) / D)
        xs = (((a - half - heading) / two_pi + 0.5) % 1.0) * W
        c_first = int(np.ceil(xs - 0.5))
        c_last = int(np.floor(xs + 2.0 * half / two_pi * W - 0.5))
        legs = 0.4 * (u1[k] - u0[k]) if u1[k] - u0[k] > 2.5 else 0.0
        for cc in range(c_first, c_last + 1):
            c = cc % W
            cosd = px[k] * sin_az[c] / D + py[k] * cos_az[c] / D  # cos of the angle off the board centre
            if cosd <= 0.1:
                continue
            s = D / cosd  # where the ray meets the board's plane
            o = (px[k] * cos_az[c] - py[k] * sin_az[c]) / D * -s  # lateral position on the board
            if o < u0[k] or o >= u1[k]:
                continue
            r0 = max(0, int(np.ceil((0.5 - np.arctan((z1[k] - cam_h) / s) / np.pi) * H - 0.5)))
            r1 = min(H - 1, int(np.floor((0.5 - np.arctan((z0[k] - cam_h) / s) / np.pi) * H - 0.5)))
            for r in range(r0, r1 + 1):
                if s < zbuf[r, c]:
                    zbuf[r, c] = s
                    kbuf[r, c] = K_BOARD
                    idbuf[r, c] = k
                    tbuf[r, c] = o
            if abs(abs(o) - legs) < 0.05:
                r0 = r1 + 1
                r1 = min(H - 1, int(np.floor((0.5 - np.arctan(-cam_h / s) / np.pi) * H - 0.5)))
                for r in range(max(0, r0), r1 + 1):
                    if s < zbuf[r, c]:
                        zbuf[r, c] = s
                        kbuf[r, c] = K_POLE
                        idbuf[r, c] = k
                        tbuf[r, c] = o


@numba.njit(cache=True)
def _sign_rgb(q, fx, fy, foot, a_off, a_tw, a_th, a_mean, atlas, sh):
    """Sample sign texture ``q`` at (fx, fy) in [0, 1); pick the level by the pixel footprint."""
    texel = sh / a_th[q, 0]
    lvl = 0 if foot < 1.6 * texel else 1
    tw = a_tw[q, lvl]
    th = a_th[q, lvl]
    tx = min(tw - 1, max(0, int(fx * tw)))
    ty = min(th - 1, max(0, int(fy * th)))
    o = a_off[q, lvl] + (ty * tw + tx) * 3
    blend = min(1.0, max(0.0, (foot / texel - 4.0) / 4.0))  # beyond legibility: its mean colour
    return (_mix(atlas[o] / 255.0, a_mean[q, 0], blend),
            _mix(atlas[o + 1] / 255.0, a_mean[q, 1], blend),
            _mix(atlas[o + 2] / 255.0, a_mean[q, 2], blend))


@numba.njit(cache=True)
def _raster_ground(img, x0, y0, x1, y1, half_w, value, res):
    """Paint capsules (segments with a half width) into a camera-centred raster, keeping the max value."""
    N = img.shape[0]
    c0 = N / 2.0
    for i in range(x0.size):
        ax, ay, bx, by, hw = x0[i], y0[i], x1[i], y1[i], half_w[i]
        if hw <= 0.0:
            continue
        ex, ey = bx - ax, by - ay
        ll = ex * ex + ey * ey
        j0 = max(0, int(np.floor((min(ax, bx) - hw) / res + c0)))
        j1 = min(N - 1, int(np.floor((max(ax, bx) + hw) / res + c0)))
        i0 = max(0, int(np.floor(c0 - (max(ay, by) + hw) / res)))
        i1 = min(N - 1, int(np.floor(c0 - (min(ay, by) - hw) / res)))
        for ii in range(i0, i1 + 1):
            py = (c0 - ii - 0.5) * res
            for jj in range(j0, j1 + 1):
                px = (jj + 0.5 - c0) * res
                t = 0.0
                if ll > 0.0:
                    t = ((px - ax) * ex + (py - ay) * ey) / ll
                    t = min(1.0, max(0.0, t))
                dx = px - ax - t * ex
                dy = py - ay - t * ey
                if dx * dx + dy * dy <= hw * hw and img[ii, jj] < value:
                    img[ii, jj] = value


@numba.njit(cache=True)
def _hash2(ix, iy, seed):
    """Integer hash of a grid cell to [0, 1)."""
    h = (ix * 374761393 + iy * 668265263 + seed * 1442695041) & 0xFFFFFFFF
    h = ((h ^ (h >> 13)) * 1274126177) & 0xFFFFFFFF
    h = h ^ (h >> 16)
    return (h & 0xFFFF) / 65536.0


@numba.njit(cache=True)
def _value_noise(x, y, seed):
    """Bilinearly interpolated lattice noise in [0, 1), smooth across cells."""
    ix = int(np.floor(x))
    iy = int(np.floor(y))
    fx = x - ix
    fy = y - iy
    fx = fx * fx * (3.0 - 2.0 * fx)
    fy = fy * fy * (3.0 - 2.0 * fy)
    a = _hash2(ix, iy, seed)
    b = _hash2(ix + 1, iy, seed)
    c = _hash2(ix, iy + 1, seed)
    d = _hash2(ix + 1, iy + 1, seed)
    return (a + (b - a) * fx) * (1.0 - fy) + (c + (d - c) * fx) * fy


@numba.njit(cache=True)
def _mix(a, b, t):
    return a + (b - a) * t


@numba.njit(cache=True)
def _shade(out, zbuf, kbuf, idbuf, tbuf, sin_az, cos_az, tanp, cam_h, cam_x, cam_y,
           p_wall, p_u0, p_len,
           w_bld, w_len, w_nx, w_ny, w_sign_start,
           b_col, b_h, b_style,
           s_u0, s_u1, s_z0, s_z1, s_slot,
           a_off, a_tw, a_th, a_mean, atlas,
           t_rad, t_zc, t_col, post_sign,
           ground, g_res, g_pal,
           sky, sky_col, sky_hor, sun, fog_m,
           col_sign, col_sign_d, col_sign_rows, px_bld):
    H, W = zbuf.shape
    N = ground.shape[0]
    g0 = N / 2.0
    px_m = 2.0 * np.pi / W  # angular size of a pixel, radians
    for r in range(H):
        tp = tanp[r]
        for c in range(W):
            kind = kbuf[r, c]
            pid = idbuf[r, c]
            s = zbuf[r, c]
            cr = 0.0
            cg = 0.0
            cb = 0.0
            dist = 0.0
            px_bld[r, c] = -1
            if kind == K_WALL:  # ---- a wall
                w = p_wall[pid]
                b = w_bld[w]
                px_bld[r, c] = b
                u = p_u0[pid] + tbuf[r, c] * p_len[pid]
                z = cam_h + s * tp
                hb = b_h[b]
                lam = w_nx[w] * sun[0] + w_ny[w] * sun[1]
                if lam < 0.0:
                    lam = 0.0
                shade = 0.58 + 0.42 * lam
                cr = b_col[b, 0]
                cg = b_col[b, 1]
                cb = b_col[b, 2]
                storey = b_style[b, 0]
                spacing = b_style[b, 1]
                ww = b_style[b, 2]
                wh = b_style[b, 3]
                L = w_len[w]
                foot = s * px_m  # metres per pixel at this distance
                # Windows sit on a grid in the wall's own (u, z) metres.
                ncol = np.floor(L / spacing)
                glass = 0.0
                frame = 0.0
                area = 0.0
                tint = 1.0
                if ncol >= 1.0 and hb >= 4.0:
                    lu = u - (L - ncol * spacing) / 2.0
                    if lu >= 0.0 and lu < ncol * spacing:
                        ci = np.floor(lu / spacing)
                        du = abs(lu - (ci + 0.5) * spacing)
                        kf = np.floor(z / storey)
                        dz = z - (kf + 0.55) * storey
                        if kf == 0.0:  # shop fronts on the ground floor
                            hw = 0.4 * spacing
                            hz = 0.31 * storey
                            dz = z - 0.45 * storey
                            area = 0.8 * 0.62
                        else:
                            hw = ww * spacing / 2.0
                            hz = wh * storey / 2.0
                            area = ww * wh
                            if z >= hb - 0.6:
                                hw = 0.0
                        if du < hw and abs(dz) < hz:
                            glass = 1.0
                            if du > hw - 0.09 or abs(dz) > hz - 0.09:
                                frame = 1.0
                            tint = 0.8 + 0.45 * _hash2(int(ci), int(kf), b)
                # Far away the pattern is below a pixel: fade to its average.
                fade = min(1.0, max(0.0, (foot - 0.12) / 0.3))
                gw = glass * (1.0 - fade) + area * fade
                refl = (0.5 - 0.5 * tp) * tint
                gr, gg, gb = 0.2 + 0.16 * refl, 0.25 + 0.18 * refl, 0.32 + 0.22 * refl
                if frame > 0.0 and fade < 1.0:
                    gr, gg, gb = 0.82, 0.81, 0.78
                cr = _mix(cr, gr, gw)
                cg = _mix(cg, gg, gw)
                cb = _mix(cb, gb, gw)
                if z > hb - 0.35 or z < 0.35:  # cornice and plinth
                    cr *= 0.72
                    cg *= 0.72
                    cb *= 0.72
                occl = 0.86 + 0.14 * min(1.0, z / 4.0)  # a little darker near the ground
                shade *= occl
                cr *= shade
                cg *= shade
                cb *= shade
                # Signs on this wall.
                for j in range(w_sign_start[w], w_sign_start[w + 1]):
                    if u >= s_u0[j] and u < s_u1[j] and z >= s_z0[j] and z < s_z1[j]:
                        q = s_slot[j]
                        if q < 0:
                            break
                        sr, sg, sb = _sign_rgb(q, (u - s_u0[j]) / (s_u1[j] - s_u0[j]), (s_z1[j] - z) / (s_z1[j] - s_z0[j]),
                                               foot, a_off, a_tw, a_th, a_mean, atlas, s_z1[j] - s_z0[j])
                        lit = 0.86 + 0.14 * lam
                        cr, cg, cb = sr * lit, sg * lit, sb * lit
                        if s < col_sign_d[c]:
                            col_sign_d[c] = s
                            col_sign[c] = j
                        col_sign_rows[c] += 1
                        break
                dist = s
            elif kind == K_CROWN or kind == K_TRUNK:  # ---- a tree
                k = pid
                z = cam_h + s * tp
                o = tbuf[r, c]
                if kind == K_TRUNK:
                    side = 0.75 + 0.25 * (o / (0.12 + 0.05 * t_rad[k]))
                    cr, cg, cb = 0.36 * side, 0.27 * side, 0.19 * side
                else:
                    R = t_rad[k]
                    ny = (z - t_zc[k]) / R
                    nx = o / R
                    light = 0.62 + 0.3 * ny + 0.12 * nx
                    leaf = 0.72 + 0.28 * _value_noise(o * 2.5, z * 2.5, k) + 0.22 * _value_noise(o * 7.0, z * 7.0, k + 1)
                    f = light * leaf
                    cr, cg, cb = t_col[k, 0] * f, t_col[k, 1] * f, t_col[k, 2] * f
                dist = s
            elif kind == K_BOARD:  # ---- a freestanding sign board
                j = post_sign[pid]
                q = s_slot[j]
                z = cam_h + s * tp
                o = tbuf[r, c]
                if q >= 0:
                    cr, cg, cb = _sign_rgb(q, (o - s_u0[j]) / (s_u1[j] - s_u0[j]), (s_z1[j] - z) / (s_z1[j] - s_z0[j]),
                                           s * px_m, a_off, a_tw, a_th, a_mean, atlas, s_z1[j] - s_z0[j])
                    cr *= 0.95
                    cg *= 0.95
                    cb *= 0.95
                    if s < col_sign_d[c]:
                        col_sign_d[c] = s
                        col_sign[c] = j
                    col_sign_rows[c] += 1
                dist = s
            elif kind == K_POLE:  # ---- a sign post's leg
                cr, cg, cb = 0.22, 0.23, 0.24
                dist = s
            elif tp < 0.0:  # ---- the ground
                g = -cam_h / tp
                gx = g * sin_az[c]
                gy = g * cos_az[c]
                # Bilinear blend of the four nearest raster cells: smooth kerbs.
                fx = gx / g_res + g0 - 0.5
                fy = g0 - gy / g_res - 0.5
                j0 = int(np.floor(fx))
                i0 = int(np.floor(fy))
                wx = fx - j0
                wy = fy - i0
                for di in range(2):
                    for dj in range(2):
                        ii = i0 + di
                        jj = j0 + dj
                        cls = 0
                        if ii >= 0 and ii < N and jj >= 0 and jj < N:
                            cls = ground[ii, jj]
                        wgt = (wy if di == 1 else 1.0 - wy) * (wx if dj == 1 else 1.0 - wx)
                        cr += wgt * g_pal[cls, 0]
                        cg += wgt * g_pal[cls, 1]
                        cb += wgt * g_pal[cls, 2]
                amp = 0.05 * max(0.0, 1.0 - g * px_m / 0.15)
                if amp > 0.0:  # smooth value noise in world metres: the grain of the surface
                    n = _value_noise((cam_x + gx) * 2.5, (cam_y + gy) * 2.5, 7) - 0.5
                    cr += amp * n
                    cg += amp * n
                    cb += amp * n
                dist = g
            else:  # ---- the sky: a precomputed dome, fixed to compass directions
                q = sky_col[c]
                out[r, c, 0] = sky[r, q, 0]
                out[r, c, 1] = sky[r, q, 1]
                out[r, c, 2] = sky[r, q, 2]
                continue
            f = 1.0 - np.exp(-dist / fog_m)
            cr = _mix(cr, sky_hor[0], f)
            cg = _mix(cg, sky_hor[1], f)
            cb = _mix(cb, sky_hor[2], f)
            out[r, c, 0] = min(255.0, max(0.0, cr * 255.0 + 0.5))
            out[r, c, 1] = min(255.0, max(0.0, cg * 255.0 + 0.5))
            out[r, c, 2] = min(255.0, max(0.0, cb * 255.0 + 0.5))


# --- the public renderer -----------------------------------------------------
@dataclass
class RenderMeta:
    """What each column of a rendered panorama shows.

    Per column (arrays of length W): ``yaw_deg`` relative to the centre and
    ``azimuth_deg`` (compass); ``building_index`` (row in ``scene.buildings``) and
    ``building_id`` (its ``osm_id``) of the nearest wall the column's ray hits,
    with ``building_dist_m``; ``sign_index`` (row in ``scene.pois``),
    ``sign_id`` (the POI's ``osm_id``) of the nearest visible sign, both -1
    for a building's own name lettered on its façade; ``sign_key`` (the
    scene's sign number, the key of ``sign_names``, which holds the text of
    every sign in view) and ``sign_rows`` (how many pixels of signs the column
    shows). ``-1`` / ``inf`` mean none. ``pixel_building`` (H x W) is the building index of every pixel.
    """

    heading_deg: float
    yaw_deg: np.ndarray
    azimuth_deg: np.ndarray
    building_index: np.ndarray
    building_id: np.ndarray
    building_dist_m: np.ndarray
    sign_index: np.ndarray
    sign_id: np.ndarray
    sign_rows: np.ndarray
    sign_key: np.ndarray
    sign_names: dict[int, str]
    pixel_building: np.ndarray


@functools.lru_cache(maxsize=4)
def _sky_dome(height: int) -> np.ndarray:
    """The upper half of the sky as uint8 (height // 2, 4 * height, 3), columns by compass azimuth.

    A gradient from the horizon haze to the zenith blue, with fractal-noise
    clouds on a flat layer overhead (so they shrink towards the horizon). It is
    the same for every panorama (a fixed seed), so it carries no information
    about the place.
    """
    rows, cols = height // 2, 4 * height
    pitch = (0.5 - (np.arange(rows) + 0.5) / height) * np.pi  # (rows,)
    az = (np.arange(cols) + 0.5) / cols * 2 * np.pi  # (cols,)
    sp = np.sin(pitch)[:, None]
    t = np.sqrt(sp)
    base = np.array(SKY_HORIZON)[None, None] + (np.array(SKY_TOP) - np.array(SKY_HORIZON))[None, None] * t[..., None]
    # Where each ray meets a cloud layer at unit height, in layer units.
    reach = np.minimum(1.0 / np.tan(pitch), 40.0)[:, None]
    px, py = reach * np.sin(az)[None, :], reach * np.cos(az)[None, :]
    rng = np.random.default_rng(20190708)
    lattice = rng.random((64, 64))
    fbm = np.zeros((rows, cols))
    for octave in range(4):
        f = 0.6 * 2.0**octave
        x, y = px * f, py * f
        ix, iy = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = x - ix, y - iy
        fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        a, b = lattice[iy % 64, ix % 64], lattice[iy % 64, (ix + 1) % 64]
        c, d = lattice[(iy + 1) % 64, ix % 64], lattice[(iy + 1) % 64, (ix + 1) % 64]
        fbm += ((a + (b - a) * fx) * (1 - fy) + (c + (d - c) * fx) * fy) * 0.5**octave
    fbm /= 1.875
    cover = np.clip((fbm - 0.5) / 0.22, 0.0, 1.0)
    cover *= np.clip((sp - 0.04) / 0.2, 0.0, 1.0)  # thin out near the horizon, where the noise aliases
    cloud = np.array([0.96, 0.96, 0.97])[None, None] - 0.12 * (1 - fbm)[..., None]
    sky = base + (cloud - base) * (0.85 * cover)[..., None]
    return np.clip(np.rint(sky * 255.0), 0, 255).astype(np.uint8)


def _trig_tables(heading_deg: float, width: int, height: int):
    yaw = ((np.arange(width) + 0.5) / width - 0.5) * 360.0
    az = np.radians(heading_deg + yaw)
    pitch = (0.5 - (np.arange(height) + 0.5) / height) * np.pi
    return yaw, np.sin(az), np.cos(az), np.tan(pitch)


def render_panorama(
    scene: Scene,
    lat: float,
    lon: float,
    heading_deg: float,
    *,
    width: int = 1024,
    height: int = 512,
    camera_height_m: float = 2.5,
    radius_m: float = 200.0,
    prefilter: bool = True,
    return_meta: bool = False,
):
    """Render the equirectangular panorama seen from ``(lat, lon)`` with its centre facing ``heading_deg``.

    Returns an ``(height, width, 3)`` uint8 array, or ``(image, RenderMeta)``
    with ``return_meta=True``. ``prefilter=False`` tests every wall and tree of
    the scene instead of the grid's neighbours (the brute-force baseline of
    ``bench/render.py``; the image is the same up to the radius cut-off).
    """
    if width < 8 or height < 4:
        msg = f"width x height must be at least 8 x 4, got {width!r} x {height!r}."
        raise ValueError(msg)
    if not np.isfinite([lat, lon, heading_deg]).all():
        msg = f"lat, lon and heading_deg must be finite, got {lat!r}, {lon!r}, {heading_deg!r}."
        raise ValueError(msg)
    if not (camera_height_m > 0 and radius_m > 0):
        msg = f"camera_height_m and radius_m must be positive, got {camera_height_m!r} and {radius_m!r}."
        raise ValueError(msg)
    cx, cy = scene.xy(lat, lon)
    heading = float(np.radians(heading_deg % 360.0))
    yaw, sin_az, cos_az, tanp = _trig_tables(heading_deg % 360.0, width, height)
    cam_h = float(camera_height_m)

    pieces = scene.wall_grid.query(cx, cy, radius_m) if prefilter else np.arange(len(scene.p_wall))
    trees = scene.tree_grid.query(cx, cy, TREE_RADIUS_M) if prefilter else np.arange(len(scene.t_x))
    posts = scene.post_grid.query(cx, cy, POST_RADIUS_M) if prefilter else np.arange(len(scene.posts))
    post_sign = scene.posts[posts]
    zbuf = np.full((height, width), np.inf)
    kbuf = np.zeros((height, width), np.uint8)
    idbuf = np.full((height, width), -1, np.int64)
    tbuf = np.zeros((height, width))
    col_d = np.full(width, np.inf)
    col_w = np.full(width, -1, np.int64)
    _raster_walls(scene.p_x0[pieces] - cx, scene.p_y0[pieces] - cy, scene.p_x1[pieces] - cx, scene.p_y1[pieces] - cy,
                  scene.p_h[pieces], sin_az, cos_az, heading, cam_h, zbuf, kbuf, idbuf, tbuf, col_d, col_w)
    _raster_trees(scene.t_x[trees] - cx, scene.t_y[trees] - cy, scene.t_rad[trees], scene.t_trunk[trees],
                  scene.t_zc[trees], sin_az, cos_az, heading, cam_h, zbuf, kbuf, idbuf, tbuf)
    sg = scene.signs
    _raster_posts(sg.x[post_sign] - cx, sg.y[post_sign] - cy, sg.u0[post_sign], sg.u1[post_sign], sg.z0[post_sign],
                  sg.z1[post_sign], sin_az, cos_az, heading, cam_h, zbuf, kbuf, idbuf, tbuf)

    # Street surfaces near the camera: sidewalks (1) first, asphalt (2) over them.
    half_extent = GROUND_N * GROUND_RES_M / 2.0
    roads = scene.road_grid.query(cx, cy, half_extent * 1.42) if prefilter else np.arange(len(scene.r_x0))
    ground = np.zeros((GROUND_N, GROUND_N), np.uint8)
    rx0, ry0 = scene.r_x0[roads] - cx, scene.r_y0[roads] - cy
    rx1, ry1 = scene.r_x1[roads] - cx, scene.r_y1[roads] - cy
    _raster_ground(ground, rx0, ry0, rx1, ry1, scene.r_walk_half[roads], 1, GROUND_RES_M)
    # City pavements run along the façades, whatever the street's nominal width.
    near = pieces[np.abs(scene.p_x0[pieces] - cx) + np.abs(scene.p_y0[pieces] - cy) < half_extent * 1.5]
    _raster_ground(ground, scene.p_x0[near] - cx, scene.p_y0[near] - cy, scene.p_x1[near] - cx, scene.p_y1[near] - cy,
                   np.full(len(near), FACADE_PAVING_M), 1, GROUND_RES_M)
    _raster_ground(ground, rx0, ry0, rx1, ry1, scene.r_road_half[roads], 2, GROUND_RES_M)

    # Sign textures of the walls in view, packed into one flat atlas for the kernel.
    walls = np.unique(scene.p_wall[pieces])
    starts, ends = scene.w_sign_start[walls], scene.w_sign_start[walls + 1]
    has = ends > starts
    sign_ids = np.concatenate([np.arange(a, b) for a, b in zip(starts[has], ends[has])] + [post_sign]).astype(np.int64)
    slot = np.full(len(sg.wall), -1, np.int64)
    slot[sign_ids] = np.arange(len(sign_ids))
    a_off = np.zeros((max(1, len(sign_ids)), 2), np.int64)
    a_tw = np.ones((max(1, len(sign_ids)), 2), np.int64)
    a_th = np.ones((max(1, len(sign_ids)), 2), np.int64)
    a_mean = np.zeros((max(1, len(sign_ids)), 3), np.float64)
    chunks, off = [], 0
    for q, j in enumerate(sign_ids):
        tex0, tex1, mean = sg.texture(int(j))
        for lvl, tex in enumerate((tex0, tex1)):
            a_off[q, lvl] = off
            a_th[q, lvl], a_tw[q, lvl] = tex.shape[:2]
            chunks.append(tex.reshape(-1))
            off += tex.size
        a_mean[q] = mean
    atlas = np.concatenate(chunks) if chunks else np.zeros(3, np.uint8)

    sky = _sky_dome(height)
    sky_col = (np.mod(heading_deg + yaw, 360.0) / 360.0 * sky.shape[1]).astype(np.int64) % sky.shape[1]
    sun_az, sun_el = np.radians(SUN_AZIMUTH_DEG), np.radians(SUN_ELEVATION_DEG)
    sun = np.array([np.sin(sun_az) * np.cos(sun_el), np.cos(sun_az) * np.cos(sun_el), np.sin(sun_el)])
    out = np.zeros((height, width, 3), np.uint8)
    col_sign = np.full(width, -1, np.int64)
    col_sign_d = np.full(width, np.inf)
    col_sign_rows = np.zeros(width, np.int64)
    px_bld = np.empty((height, width), np.int32)
    p_sub = (scene.p_wall[pieces], scene.p_u0[pieces], scene.p_len[pieces])
    _shade(out, zbuf, kbuf, idbuf, tbuf, sin_az, cos_az, tanp, cam_h, cx, cy,
           *p_sub,
           scene.w_bld, scene.w_len, scene.w_nx, scene.w_ny, scene.w_sign_start,
           scene.b_col, scene.b_h, scene.b_style,
           sg.u0, sg.u1, sg.z0, sg.z1, slot,
           a_off, a_tw, a_th, a_mean, atlas,
           scene.t_rad[trees], scene.t_zc[trees], scene.t_col[trees].astype(np.float64), post_sign,
           ground, GROUND_RES_M, GROUND_PALETTE,
           sky, sky_col, np.array(SKY_HORIZON), sun, FOG_M,
           col_sign, col_sign_d, col_sign_rows, px_bld)
    if not return_meta:
        return out

    b_index = np.where(col_w >= 0, scene.w_bld[scene.p_wall[pieces][np.maximum(col_w, 0)]] if len(pieces) else -1, -1)
    s_poi = np.where(col_sign >= 0, sg.poi[np.maximum(col_sign, 0)] if len(sg.poi) else -1, -1)
    poi_osm = scene.pois["osm_id"].to_numpy(np.int64) if "osm_id" in scene.pois else np.arange(len(scene.pois))
    names = {int(j): sg.name[j] for j in np.unique(col_sign[col_sign >= 0])}
    meta = RenderMeta(
        heading_deg=float(heading_deg),
        yaw_deg=yaw,
        azimuth_deg=np.mod(heading_deg + yaw, 360.0),
        building_index=b_index.astype(np.int64),
        building_id=np.where(b_index >= 0, scene.b_osm_id[np.maximum(b_index, 0)] if len(scene.b_osm_id) else -1, -1),
        building_dist_m=col_d,
        sign_index=s_poi.astype(np.int64),
        sign_id=np.where(s_poi >= 0, poi_osm[np.maximum(s_poi, 0)] if len(poi_osm) else -1, -1),
        sign_rows=col_sign_rows,
        sign_key=col_sign,
        sign_names=names,
        pixel_building=px_bld,
    )
    return out, meta


def visible_signs(meta: RenderMeta, yaw_from: float, yaw_to: float, *, min_rows: int = 1) -> list[str]:
    """Return the names of the signs visible between two yaws (degrees from the centre, left to right).

    The window runs clockwise from ``yaw_from`` to ``yaw_to`` and may wrap
    (``visible_signs(meta, 135, -135)`` is the rear quarter). Names are in left to
    right order, each once; ``min_rows`` drops columns showing fewer sign pixels
    (a sign a few pixels tall is not readable).
    """
    yaw = np.mod(meta.yaw_deg - yaw_from, 360.0)
    width = np.mod(yaw_to - yaw_from, 360.0)
    if width == 0 and yaw_to != yaw_from:
        width = 360.0
    inside = (yaw <= width) & (meta.sign_key >= 0) & (meta.sign_rows >= min_rows)
    order = np.argsort(yaw[inside], kind="stable")
    seen: list[str] = []
    for idx in meta.sign_key[inside][order]:
        name = meta.sign_names[int(idx)]
        if name not in seen:
            seen.append(name)
    return seen


class RenderProvider:
    """The offline panorama provider: renders each node's view from the region's OSM geometry.

    Construct it from the graph folder; the scene loads lazily and is not
    pickled, so a process pool can ship the provider to its workers cheaply.
    """

    name = "render"
    license = LICENSE
    attribution = ATTRIBUTION
    cpu_bound = True

    def __init__(self, graph_dir: str | Path | None = None, *, width: int = 1024, height: int = 512,
                 camera_height_m: float = 2.5, radius_m: float = 200.0, settings: Any = None,
                 scene: Scene | None = None):
        if graph_dir is None and scene is None:
            msg = "RenderProvider needs a graph folder or a Scene."
            raise ValueError(msg)
        if settings is not None:
            get = settings.get if isinstance(settings, Mapping) else lambda k, d=None: getattr(settings, k, d)
            width, height = int(get("width", width)), int(get("height", height))
            camera_height_m = float(get("camera_height_m", camera_height_m))
        self.graph_dir = Path(graph_dir) if graph_dir is not None else None
        self.width, self.height = int(width), int(height)
        self.camera_height_m = float(camera_height_m)
        self.radius_m = float(radius_m)
        self._scene = scene

    @property
    def scene(self) -> Scene:
        if self._scene is None:
            self._scene = Scene.from_graph_dir(self.graph_dir)
        return self._scene

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        if self.graph_dir is not None:
            state["_scene"] = None  # each worker loads the scene itself
        return state

    def preflight(self, request: PanoRequest | None = None) -> None:
        """Load the scene once, so a missing graph folder fails before any work."""
        _ = self.scene

    def fetch(self, request: PanoRequest) -> PanoResult:
        try:
            image = render_panorama(self.scene, request.lat, request.lon, request.heading_deg,
                                    width=self.width, height=self.height,
                                    camera_height_m=self.camera_height_m, radius_m=self.radius_m)
        except ValueError as e:
            return PanoResult.failed(f"render failed at node {request.node_id}: {e}")
        return PanoResult(
            status="found",
            image=image,
            source_pano_id=f"render-{request.node_id}",
            pano_lat=float(request.lat),
            pano_lon=float(request.lon),
            north_offset_deg=float(request.heading_deg) % 360.0,
            capture_date=None,
            attribution=ATTRIBUTION,
            license=LICENSE,
        )


def main(argv: list[str] | None = None) -> int:
    """Render one node's panorama and its four views to PNGs (a quick look at a region)."""
    import argparse

    from PIL import Image

    from navigation.projection import four_views

    ap = argparse.ArgumentParser(prog="python -m pipeline.panoramas.render", description=main.__doc__)
    ap.add_argument("--graph", required=True, help="the graph stage's folder (buildings.parquet, nodes.parquet, ...)")
    ap.add_argument("--node", type=int, required=True, help="node_id to stand at")
    ap.add_argument("--heading", type=float, help="compass heading of the image centre (default: the node's first out-edge)")
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--out", default="pano.png", help="output PNG; the views go beside it as <stem>.<view>.png")
    args = ap.parse_args(argv)
    nodes = pd.read_parquet(Path(args.graph) / "nodes.parquet")
    row = nodes.loc[nodes["node_id"] == args.node]
    if row.empty:
        msg = f"--node {args.node!r} is not in {str(Path(args.graph) / 'nodes.parquet')!r} (0..{len(nodes) - 1})."
        raise SystemExit(msg)
    row = row.iloc[0]
    bearings = list(row["out_bearings"]) if "out_bearings" in row and row["out_bearings"] is not None else []
    heading = args.heading if args.heading is not None else (float(bearings[0]) if len(bearings) else 0.0)
    scene = Scene.from_graph_dir(args.graph)
    img, meta = render_panorama(scene, float(row["lat"]), float(row["lon"]), heading,
                                width=args.width, height=args.width // 2, return_meta=True)
    out = Path(args.out)
    Image.fromarray(img).save(out)
    for name, view in four_views(img, fov_deg=90.0, size=256).items():
        Image.fromarray(view).save(out.with_name(f"{out.stem}.{name}.png"))
    signs = visible_signs(meta, -180.0, 180.0, min_rows=6)
    print(f"Rendered node {args.node} facing {heading:.0f} deg -> {out}; readable signs: {', '.join(signs) or 'none'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
