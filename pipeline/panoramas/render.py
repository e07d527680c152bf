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

The code is split along these steps: ``_scene`` builds the ``Scene`` (step 1),
``_kernels`` holds the numba rasterisers and the shading pass, ``_signs`` the
façade looks and the sign textures; this module assembles one panorama
(``render_panorama``), reads what it shows (``RenderMeta``, ``visible_signs``)
and is the provider (``RenderProvider``, and ``main`` for a quick look).
"""

from __future__ import annotations

import argparse
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from navigation.projection import four_views

from ._kernels import _raster_ground, _raster_posts, _raster_trees, _raster_walls, _shade
from ._scene import Scene
from ._signs import pack_atlas
from .base import PanoRequest, PanoResult

__all__ = ["ATTRIBUTION", "LICENSE", "RenderMeta", "RenderProvider", "Scene", "main", "render_panorama",
           "visible_signs"]

LICENSE = "ODbL-1.0"
ATTRIBUTION = "© OpenStreetMap contributors (rendered)"

# --- What a panorama draws and how it looks. Distances in metres. -----------
POST_RADIUS_M = 120.0  # sign posts and trees are drawn within these distances of the camera
TREE_RADIUS_M = 120.0
GROUND_RES_M = 0.5
GROUND_N = 512  # ground raster is GROUND_N x GROUND_N cells around the camera
FACADE_PAVING_M = 3.5  # paved strip along every wall
FOG_M = 320.0  # e-folding distance of the haze

GROUND_PALETTE = np.array([(0.47, 0.51, 0.40), (0.64, 0.62, 0.59), (0.31, 0.31, 0.33)])  # other, paving, asphalt
SKY_TOP = (0.36, 0.56, 0.84)
SKY_HORIZON = (0.80, 0.86, 0.92)
SUN_AZIMUTH_DEG = 215.0  # afternoon sun from the south-west (northern hemisphere)
SUN_ELEVATION_DEG = 35.0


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
    """Per column its yaw from the centre (degrees) and the sine and cosine of its azimuth; per row tan(pitch)."""
    yaw = ((np.arange(width) + 0.5) / width - 0.5) * 360.0
    az = np.radians(heading_deg + yaw)
    pitch = (0.5 - (np.arange(height) + 0.5) / height) * np.pi
    return yaw, np.sin(az), np.cos(az), np.tan(pitch)


def render_panorama(  # noqa: PLR0913  (the public call: a spot, then keyword-only image and camera options)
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
    _check_spot(lat, lon, heading_deg, width, height, camera_height_m, radius_m)
    cx, cy = scene.xy(lat, lon)
    heading = float(np.radians(heading_deg % 360.0))
    yaw, sin_az, cos_az, tanp = _trig_tables(heading_deg % 360.0, width, height)
    cam = (sin_az, cos_az, tanp, heading, float(camera_height_m), cx, cy)
    near = _Nearby.find(scene, cx, cy, radius_m, prefilter)
    frame, nearest = _depth_buffer(scene, near, cam, (height, width))
    slot, tex = _sign_atlas(scene, near)

    sky = _sky_dome(height)
    sky_col = (np.mod(heading_deg + yaw, 360.0) / 360.0 * sky.shape[1]).astype(np.int64) % sky.shape[1]
    sun_az, sun_el = np.radians(SUN_AZIMUTH_DEG), np.radians(SUN_ELEVATION_DEG)
    sun = np.array([np.sin(sun_az) * np.cos(sun_el), np.cos(sun_az) * np.cos(sun_el), np.sin(sun_el)])
    env = (_ground_raster(scene, near, cx, cy), GROUND_RES_M, GROUND_PALETTE, sky, sky_col, np.array(SKY_HORIZON), sun,
           FOG_M)
    # The outputs: the image, per column the nearest sign, its distance and sign pixel count, per pixel the building.
    hits = (np.zeros((height, width, 3), np.uint8), np.full(width, -1, np.int64), np.full(width, np.inf),
            np.zeros(width, np.int64), np.empty((height, width), np.int32))
    sg = scene.signs
    facades = (scene.p_wall[near.pieces], scene.p_u0[near.pieces], scene.p_len[near.pieces],
               scene.w_bld, scene.w_len, scene.w_nx, scene.w_ny, scene.w_sign_start,
               scene.b_col, scene.b_h, scene.b_style)
    signs = (sg.u0, sg.u1, sg.z0, sg.z1, slot, near.post_sign)
    trees = (scene.t_rad[near.trees], scene.t_zc[near.trees], scene.t_col[near.trees].astype(np.float64))
    _shade(hits, frame, cam, facades, signs, tex, trees, env)
    if not return_meta:
        return hits[0]
    return hits[0], _meta(scene, near, hits, nearest, float(heading_deg), yaw)


def _check_spot(lat, lon, heading_deg, width, height, camera_height_m, radius_m) -> None:
    """Raise ``ValueError`` for an image too small, a spot not finite, or a camera height or radius not positive."""
    if width < 8 or height < 4:
        msg = f"width x height must be at least 8 x 4, got {width!r} x {height!r}."
        raise ValueError(msg)
    if not np.isfinite([lat, lon, heading_deg]).all():
        msg = f"lat, lon and heading_deg must be finite, got {lat!r}, {lon!r}, {heading_deg!r}."
        raise ValueError(msg)
    if not (camera_height_m > 0 and radius_m > 0):
        msg = f"camera_height_m and radius_m must be positive, got {camera_height_m!r} and {radius_m!r}."
        raise ValueError(msg)


@dataclass(frozen=True)
class _Nearby:
    """What one panorama draws: indices of the scene's wall pieces, trees, posts and street segments near the camera.

    ``post_sign`` is the sign number of each post in view. With ``prefilter``
    off, everything in the scene.
    """

    pieces: np.ndarray
    trees: np.ndarray
    post_sign: np.ndarray
    roads: np.ndarray

    @classmethod
    def find(cls, scene: Scene, cx: float, cy: float, radius_m: float, prefilter: bool) -> _Nearby:
        """Query the scene's grids around ``(cx, cy)`` (scene metres)."""
        half_extent = GROUND_N * GROUND_RES_M / 2.0
        if not prefilter:
            return cls(np.arange(len(scene.p_wall)), np.arange(len(scene.t_x)),
                       scene.posts[np.arange(len(scene.posts))], np.arange(len(scene.r_x0)))
        return cls(scene.wall_grid.query(cx, cy, radius_m), scene.tree_grid.query(cx, cy, TREE_RADIUS_M),
                   scene.posts[scene.post_grid.query(cx, cy, POST_RADIUS_M)],
                   scene.road_grid.query(cx, cy, half_extent * 1.42))


def _depth_buffer(scene: Scene, near: _Nearby, cam: tuple, shape: tuple[int, int]) -> tuple[tuple, tuple]:
    """Rasterise the walls, trees and sign posts in view; return the frame and the per-column nearest wall.

    The frame is ``(zbuf, kbuf, idbuf, tbuf)`` and the nearest wall
    ``(col_d, col_w)`` (see ``_kernels``).
    """
    height, width = shape
    cx, cy = cam[5], cam[6]
    frame = (np.full((height, width), np.inf), np.zeros((height, width), np.uint8),
             np.full((height, width), -1, np.int64), np.zeros((height, width)))
    nearest = (np.full(width, np.inf), np.full(width, -1, np.int64))
    p = near.pieces
    _raster_walls((scene.p_x0[p] - cx, scene.p_y0[p] - cy, scene.p_x1[p] - cx, scene.p_y1[p] - cy, scene.p_h[p]),
                  cam, frame, nearest)
    t = near.trees
    _raster_trees((scene.t_x[t] - cx, scene.t_y[t] - cy, scene.t_rad[t], scene.t_trunk[t], scene.t_zc[t]), cam, frame)
    sg, ps = scene.signs, near.post_sign
    _raster_posts((sg.x[ps] - cx, sg.y[ps] - cy, sg.u0[ps], sg.u1[ps], sg.z0[ps], sg.z1[ps]), cam, frame)
    return frame, nearest


def _ground_raster(scene: Scene, near: _Nearby, cx: float, cy: float) -> np.ndarray:
    """The street surfaces near the camera as a GROUND_N x GROUND_N class raster (0 other, 1 paving, 2 asphalt)."""
    half_extent = GROUND_N * GROUND_RES_M / 2.0
    ground = np.zeros((GROUND_N, GROUND_N), np.uint8)
    roads = near.roads
    rx0, ry0 = scene.r_x0[roads] - cx, scene.r_y0[roads] - cy
    rx1, ry1 = scene.r_x1[roads] - cx, scene.r_y1[roads] - cy
    # Sidewalks (1) first, asphalt (2) over them.
    _raster_ground(ground, (rx0, ry0, rx1, ry1, scene.r_walk_half[roads]), 1, GROUND_RES_M)
    # City pavements run along the façades, whatever the street's nominal width.
    pieces = near.pieces
    fp = pieces[np.abs(scene.p_x0[pieces] - cx) + np.abs(scene.p_y0[pieces] - cy) < half_extent * 1.5]
    _raster_ground(ground, (scene.p_x0[fp] - cx, scene.p_y0[fp] - cy, scene.p_x1[fp] - cx, scene.p_y1[fp] - cy,
                            np.full(len(fp), FACADE_PAVING_M)), 1, GROUND_RES_M)
    _raster_ground(ground, (rx0, ry0, rx1, ry1, scene.r_road_half[roads]), 2, GROUND_RES_M)
    return ground


def _sign_atlas(scene: Scene, near: _Nearby) -> tuple[np.ndarray, tuple]:
    """Pack the textures of the signs on the walls in view and on the posts in view.

    Returns each scene sign's atlas slot (-1: not in view) and the atlas tuple
    of ``_signs.pack_atlas``.
    """
    walls = np.unique(scene.p_wall[near.pieces])
    starts, ends = scene.w_sign_start[walls], scene.w_sign_start[walls + 1]
    has = ends > starts
    sign_ids = np.concatenate([np.arange(a, b) for a, b in zip(starts[has], ends[has])]
                              + [near.post_sign]).astype(np.int64)
    slot = np.full(len(scene.signs.wall), -1, np.int64)
    slot[sign_ids] = np.arange(len(sign_ids))
    return slot, pack_atlas(scene.signs, sign_ids)


def _meta(scene: Scene, near: _Nearby, hits: tuple, nearest: tuple, heading_deg: float, yaw: np.ndarray) -> RenderMeta:
    """Name what each column shows, from the shading pass's outputs and the nearest wall per column."""
    _, col_sign, _, col_sign_rows, px_bld = hits
    col_d, col_w = nearest
    pieces, sg = near.pieces, scene.signs
    b_index = np.where(col_w >= 0, scene.w_bld[scene.p_wall[pieces][np.maximum(col_w, 0)]] if len(pieces) else -1, -1)
    s_poi = np.where(col_sign >= 0, sg.poi[np.maximum(col_sign, 0)] if len(sg.poi) else -1, -1)
    poi_osm = scene.pois["osm_id"].to_numpy(np.int64) if "osm_id" in scene.pois else np.arange(len(scene.pois))
    names = {int(j): sg.name[j] for j in np.unique(col_sign[col_sign >= 0])}
    return RenderMeta(
        heading_deg=heading_deg,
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
    from PIL import Image

    ap = argparse.ArgumentParser(prog="python -m pipeline.panoramas.render", description=main.__doc__)
    ap.add_argument("--graph", required=True, help="the graph stage's folder (buildings.parquet, nodes.parquet, ...)")
    ap.add_argument("--node", type=int, required=True, help="node_id to stand at")
    ap.add_argument("--heading", type=float,
                    help="compass heading of the image centre (default: the node's first out-edge)")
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
