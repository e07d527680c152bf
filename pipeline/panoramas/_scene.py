"""The renderer's world: a region's buildings, signs, trees and streets in local metres.

``Scene`` projects the graph stage's tables (docs/ARTIFACTS.md) once, around
the region's centre: building rings become wall segments (exteriors
counter-clockwise, holes clockwise, so the outward normal is on the right and a
sign's text reads left to right from outside), split into pieces of at most
``WALL_PIECE_M`` and bucketed in a uniform grid (``_Grid``). Every named shop /
amenity / tourism POI becomes a sign board on the nearest wall within
``SIGN_SNAP_M``, or, with no wall near or no room left on it, a board on a
post; named buildings get their name lettered high on a street-facing wall.
Trees and street segments (with carriageway and sidewalk widths by OSM
highway class) get grids of their own. ``render.render_panorama`` draws a
scene; nothing here depends on the camera.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd
import shapely

from core.errors import InputFileError
from core.geo import LocalProjection

from ._signs import SIGN_TEXT_FRAC, _hash01, _sign_colour, _Signs, _text_width_em, facade_looks

log = logging.getLogger(__name__)

# --- Geometry. Distances in metres. ------------------------------------------
WALL_PIECE_M = 20.0  # long walls are split so the grid can use midpoints
GRID_CELL_M = 50.0
SIGN_SNAP_M = 20.0  # a POI further than this from any wall gets no façade sign
SIGN_H_M = 1.2  # sign board height
POST_Z_M = 2.0  # freestanding boards: bottom edge and height
POST_H_M = 0.9
SIDEWALK_M = 2.5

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
TREE_GREENS = np.array([(60, 110, 48), (74, 124, 52), (52, 96, 56), (88, 130, 60)], np.float32) / 255.0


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
    if len(df) == 0:
        return np.zeros(0), np.zeros(0)
    geoms = _geometry_wgs84(df)
    pts = shapely.point_on_surface(geoms)
    lon, lat = shapely.get_x(pts), shapely.get_y(pts)
    return proj.to_xy(lat, lon)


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
        b = self.buildings
        n = len(b)
        height = pd.to_numeric(b["height_m"], errors="coerce").to_numpy(float) if "height_m" in b else np.full(n, 10.0)
        height = np.where(np.isfinite(height) & (height > 0), height, 10.0)
        osm_id = b["osm_id"].to_numpy(np.int64) if "osm_id" in b else np.arange(n, dtype=np.int64)
        self.b_h = height.astype(np.float64)
        self.b_osm_id = osm_id
        cols = b["colour"].tolist() if "colour" in b else [None] * n
        self.b_col, self.b_style = facade_looks(osm_id, cols)  # storey, column spacing, window width, window height

        # Every ring of every polygon becomes walls; vectorised through shapely.
        if n:
            parts, part_bld = shapely.get_parts(geoms, return_index=True)
            polys = parts[shapely.get_type_id(parts) == 3]
            part_bld = part_bld[shapely.get_type_id(parts) == 3]
            rings, ring_poly = shapely.get_rings(polys, return_index=True)
            coords, ring_of = shapely.get_coordinates(rings, return_index=True)
        else:
            rings, ring_poly = np.zeros(0), np.zeros(0)
            coords, ring_of, part_bld = np.zeros((0, 2)), np.zeros(0, int), np.zeros(0, int)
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
        self.signs = _Signs(*(np.zeros(0, t) for t in (np.int64, float, float, float, float, np.int64, float, float)),
                            [], [])
        self.w_sign_start = np.zeros(len(self.w_len) + 1, np.int64)
        self.posts = np.zeros(0, np.int64)
        self.post_grid = _Grid(np.zeros(0), np.zeros(0), pad=0.0)
        rows, name, category, kind = _sign_candidates(self.pois)
        px, py = _point_xy(self.pois.iloc[rows], self.proj)
        wall_of = self._nearest_walls(px, py)
        if len(self.w_len):
            w = np.maximum(wall_of, 0)
            ex, ey = self.w_x1[w] - self.w_x0[w], self.w_y1[w] - self.w_y0[w]
            L = self.w_len[w]
            uc = np.clip(((px - self.w_x0[w]) * ex + (py - self.w_y0[w]) * ey) / L, 0.0, L)
        else:  # no walls at all: every sign stands on a post
            w = ex = ey = L = uc = np.zeros(rows.size)

        # Greedy placement, wall by wall, left to right along each wall.
        boards = _Boards()
        occupied: dict[tuple[int, int], list[tuple[float, float]]] = {}
        for i in np.lexsort((rows, uc, wall_of)):
            row = int(rows[i])
            text = str(name.iloc[row]).strip()
            rgb = _sign_colour(str(category.iloc[row]), str(kind.iloc[row]))
            board = _text_width_em(text) * SIGN_H_M * SIGN_TEXT_FRAC * 1.3 + 0.6
            wl = int(wall_of[i])
            if wl >= 0:
                spot = _room_on_wall(occupied, wl, float(self.b_h[self.w_bld[wl]]), uc[i], L[i], board)
                if spot is not None:
                    lo, width, z0 = spot
                    boards.add(wl, (lo, lo + width), (z0, z0 + SIGN_H_M), row, (np.nan, np.nan), text, rgb)
                    continue
                # No room on the wall: a post a metre in front of the façade.
                t = uc[i] / max(L[i], 1e-9)
                x = self.w_x0[w[i]] + t * ex[i] + 1.0 * self.w_nx[w[i]]
                y = self.w_y0[w[i]] + t * ey[i] + 1.0 * self.w_ny[w[i]]
            else:
                x, y = float(px[i]), float(py[i])
            width = min(6.0, max(1.5, board * POST_H_M / SIGN_H_M))
            boards.add(-1, (-width / 2, width / 2), (POST_Z_M, POST_Z_M + POST_H_M), row, (float(x), float(y)),
                       text, rgb)

        self._add_building_names(boards, set(boards.cols["name"]))
        out = boards.cols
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

    def _nearest_walls(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """The wall within ``SIGN_SNAP_M`` of each point that can carry a sign (-1 where none can)."""
        wall_of = np.full(px.size, -1, np.int64)
        usable = np.flatnonzero((self.w_len >= 2.5) & (self.b_h[self.w_bld] >= SIGN_H_M + 1.0))
        if usable.size:
            lines = shapely.linestrings(np.stack([
                np.stack([self.w_x0[usable], self.w_y0[usable]], 1),
                np.stack([self.w_x1[usable], self.w_y1[usable]], 1)], 1))
            qi, ti = shapely.STRtree(lines).query_nearest(shapely.points(px, py), max_distance=SIGN_SNAP_M,
                                                           all_matches=False)
            wall_of[qi] = usable[ti]
        return wall_of

    def _add_building_names(self, boards: _Boards, taken: set[str]) -> None:
        """Letter each named building's name high on its street-facing wall (``poi = -1``).

        Named buildings (a museum, a department store, a ministry) are what people
        give as landmarks. The board goes on the wall of at least 6 m whose
        outside is nearest to a street, below the roof line; a name some POI sign
        already shows is not repeated.
        """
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
            boards.add(int(w), ((L - width) / 2, (L + width) / 2), (z0, z0 + board_h), -1, (np.nan, np.nan), text, rgb)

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
        with_walks = np.where(np.isin(hw, list(NO_SIDEWALK)), road_w, road_w + 2 * SIDEWALK_M)
        walk_w = np.where(road_w > 0, with_walks, paved_w)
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


def _sign_candidates(p: pd.DataFrame) -> tuple[np.ndarray, pd.Series, pd.Series, pd.Series]:
    """The POIs that get a sign: named (or branded) shops, amenities that are businesses, tourism.

    Returns their row numbers in ``p`` and, for every row of ``p``, the sign text
    (the name, else the brand), the category and the kind.
    """
    n = len(p)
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
    return np.flatnonzero(keep), name, category, kind


def _room_on_wall(occupied: dict, wall: int, height: float, uc, length, board: float):
    """Find room for a board on ``wall`` (``height`` m tall, ``length`` m long) centred near ``uc``.

    Tries the first storey, then the one above, sliding right past the boards
    already on that level (``occupied[(wall, level)]``, updated in place).
    Returns ``(u0, width, z0)``, or ``None`` when neither level has room.
    """
    width = min(16.0, max(2.5, board), float(length) - 0.3)
    base = 3.2 if height >= 6.0 else max(0.3, height - SIGN_H_M - 0.4)
    for level in range(2):
        z0 = base + 1.8 * level
        if z0 + SIGN_H_M > height - 0.2:
            break
        lo = float(np.clip(uc - width / 2, 0.15, max(0.15, length - 0.15 - width)))
        taken = occupied.setdefault((wall, level), [])
        for a, b in sorted(taken):
            if lo < b + 0.3 and lo + width > a - 0.3:
                lo = b + 0.3
        if lo + width <= length - 0.15:
            taken.append((lo, lo + width))
            return lo, width, z0
    return None


class _Boards:
    """Sign boards in the order they are placed, one list per ``_Signs`` field."""

    def __init__(self):
        self.cols: dict[str, list] = {k: [] for k in ("wall", "u0", "u1", "z0", "z1", "poi", "x", "y", "name", "rgb")}

    def add(self, wall: int, u: tuple, z: tuple, poi: int, xy: tuple, text: str, rgb: tuple) -> None:
        """Add a board on ``wall`` (-1: on a post at ``xy``) spanning ``u`` along it and ``z`` in height."""
        for key, val in (("wall", wall), ("u0", u[0]), ("u1", u[1]), ("z0", z[0]), ("z1", z[1]), ("poi", poi),
                         ("x", xy[0]), ("y", xy[1]), ("name", text), ("rgb", rgb)):
            self.cols[key].append(val)
