"""The offline OSM panorama renderer (pipeline/panoramas/render.py)."""

from __future__ import annotations

import pickle
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pytest
from PIL import Image, ImageDraw
from shapely.geometry import Point, Polygon

from core.errors import InputFileError
from core.geo import LocalProjection
from navigation.projection import four_views, perspective, roll_to_heading
from pipeline.panoramas._signs import _parse_colour
from pipeline.panoramas.base import PanoRequest
from pipeline.panoramas.render import (
    ATTRIBUTION,
    RenderProvider,
    Scene,
    render_panorama,
    visible_signs,
)

LAT0, LON0 = 60.17, 24.94
PROJ = LocalProjection(LAT0, LON0)
W, H = 512, 256


# --- synthetic scenes -------------------------------------------------------
def _box(x0, y0, x1, y1) -> Polygon:
    """A rectangle given in metres east/north of (LAT0, LON0), as a lon/lat polygon."""
    xs, ys = np.array([x0, x1, x1, x0]), np.array([y0, y0, y1, y1])
    lat, lon = PROJ.to_latlon(xs, ys)
    return Polygon(zip(lon, lat))


def _pt(x, y) -> Point:
    lat, lon = PROJ.to_latlon(x, y)
    return Point(float(lon), float(lat))


def _latlon(x, y) -> tuple[float, float]:
    lat, lon = PROJ.to_latlon(x, y)
    return float(lat), float(lon)


def _buildings(rows) -> gpd.GeoDataFrame:
    """rows: (osm_id, (x0, y0, x1, y1), height_m, colour)."""
    return gpd.GeoDataFrame(
        {
            "osm_id": [r[0] for r in rows],
            "height_m": [float(r[2]) for r in rows],
            "colour": [r[3] for r in rows],
            "name": [None] * len(rows),
            "building": ["yes"] * len(rows),
        },
        geometry=[_box(*r[1]) for r in rows],
        crs="EPSG:4326",
    )


def _pois(rows) -> gpd.GeoDataFrame:
    """rows: (osm_id, (x, y), category, kind, name)."""
    return gpd.GeoDataFrame(
        {
            "osm_id": [r[0] for r in rows],
            "category": [r[2] for r in rows],
            "kind": [r[3] for r in rows],
            "name": [r[4] for r in rows],
            "brand": [None] * len(rows),
        },
        geometry=[_pt(*r[1]) for r in rows],
        crs="EPSG:4326",
    )


def _street(y=0.0, half_len=150.0):
    """A straight east-west residential street through the camera."""
    xs = np.arange(-half_len, half_len + 1, 10.0)
    lat, lon = PROJ.to_latlon(xs, np.full_like(xs, y))
    nodes = pd.DataFrame({"node_id": np.arange(len(xs)), "lat": lat, "lon": lon})
    edges = pd.DataFrame({"u": np.arange(len(xs) - 1), "v": np.arange(1, len(xs)), "highway": "residential",
                          "name": ""})
    return nodes, edges


def _scene(buildings, pois=None, trees=None, street=True) -> Scene:
    nodes, edges = _street() if street else (None, None)
    return Scene(buildings=buildings, pois=pois, trees=trees, edges=edges, nodes=nodes, origin=(LAT0, LON0))


def _centre_cols(width=W, half=4):
    return np.arange(width // 2 - half, width // 2 + half)


def _cols_facing(meta, yaw, half_deg=3.0):
    d = np.abs((meta.yaw_deg - yaw + 180.0) % 360.0 - 180.0)
    return np.flatnonzero(d < half_deg)


@pytest.fixture(scope="module")
def two_boxes() -> Scene:
    # Near box 20-30 m north, 8 m tall; far box 60-70 m north, 30 m tall; a box due east.
    return _scene(
        _buildings([
            (101, (-15, 20, 15, 30), 8.0, "white"),
            (102, (-100, 60, 100, 70), 30.0, "#c08040"),
            (103, (25, -10, 35, 10), 12.0, None),
        ]),
        _pois([(900, (0.0, 20.5), "shop", "bakery", "Leipomo Testi")]),
    )


# --- behaviour ----------------------------------------------------------------
def test_same_input_gives_the_same_bytes(two_boxes):
    a = render_panorama(two_boxes, LAT0, LON0, 10.0, width=W, height=H)
    b = render_panorama(two_boxes, LAT0, LON0, 10.0, width=W, height=H)
    assert a.shape == (H, W, 3) and a.dtype == np.uint8
    assert a.tobytes() == b.tobytes()
    # A freshly built scene from the same tables renders the same bytes too.
    again = _scene(two_boxes.buildings, two_boxes.pois)
    assert render_panorama(again, LAT0, LON0, 10.0, width=W, height=H).tobytes() == a.tobytes()


def test_default_size_is_1024_by_512(two_boxes):
    assert render_panorama(two_boxes, LAT0, LON0, 0.0).shape == (512, 1024, 3)


def test_near_building_occludes_the_one_behind_and_a_taller_one_shows_above(two_boxes):
    img, meta = render_panorama(two_boxes, LAT0, LON0, 0.0, width=W, height=H, return_meta=True)
    front = _cols_facing(meta, 0.0, half_deg=20)
    assert (meta.building_id[front] == 101).all()
    assert meta.building_dist_m[front].min() == pytest.approx(20.0, abs=0.1)
    # The far box is 30 m tall: above the near box's top it is what the pixels show.
    c = W // 2
    rows_far = np.flatnonzero(meta.pixel_building[:, c] == 1)
    rows_near = np.flatnonzero(meta.pixel_building[:, c] == 0)
    assert rows_far.size > 0 and rows_near.size > 0
    assert rows_far.max() < rows_near.min()  # far one strictly above the near one
    # Each shows its own building:colour: the far one orange (#c08040), the near one white.
    far_px = np.median(img[rows_far, c].astype(int), axis=0)
    assert far_px[0] > far_px[1] > far_px[2]
    near_px = np.max(img[rows_near, c].astype(int), axis=0)
    assert near_px.min() > 150 and near_px.max() - near_px.min() < 30
    # Its top edge sits where the elevation atan((30 - 2.5) / 60) says.
    top = (0.5 - np.arctan(27.5 / 60.0) / np.pi) * H
    assert rows_far.min() == pytest.approx(top, abs=1.0)
    # Beside the near box (it spans +-15 m at 20 m, i.e. +-36.9 deg), the far box is nearest.
    side = _cols_facing(meta, 45.0, half_deg=2)
    assert (meta.building_id[side] == 102).all()


def test_heading_recentres_a_facade_due_east(two_boxes):
    img0, m0 = render_panorama(two_boxes, LAT0, LON0, 0.0, width=W, height=H, return_meta=True)
    img90, m90 = render_panorama(two_boxes, LAT0, LON0, 90.0, width=W, height=H, return_meta=True)
    assert (m90.building_id[_centre_cols()] == 103).all()
    assert (m0.building_id[_cols_facing(m0, 90.0)] == 103).all()
    assert m90.building_dist_m[_centre_cols()].min() == pytest.approx(25.0, abs=0.1)
    # Rendering at heading 90 equals re-centring the heading-0 render (W/4 is an exact roll).
    rolled = roll_to_heading(img0, 0.0, 90.0)
    # (Equal up to float rounding of the azimuths at texture cell edges.)
    assert np.abs(rolled.astype(int) - img90.astype(int)).max() <= 8
    assert (rolled == img90).all(axis=-1).mean() > 0.995


def test_named_sign_is_visible_on_the_facade_it_belongs_to(two_boxes):
    img, meta = render_panorama(two_boxes, LAT0, LON0, 0.0, width=W, height=H, return_meta=True)
    assert visible_signs(meta, -30, 30) == ["Leipomo Testi"]
    assert visible_signs(meta, 150, -150) == []  # the rear window wraps around 180
    cols = np.flatnonzero(meta.sign_id == 900)
    assert cols.size > 5
    assert np.abs(meta.yaw_deg[cols]).max() < 15  # on the near box's south wall, straight ahead
    # The board shows two colours at least (the background and the text).
    rows = np.flatnonzero((meta.pixel_building[:, cols[cols.size // 2]] == 0))
    board = img[rows.min():rows.max(), cols.min():cols.max() + 1].reshape(-1, 3)
    assert len(np.unique(board // 32, axis=0)) >= 3
    # Looking the other way, it is not visible.
    _, back = render_panorama(two_boxes, LAT0, LON0, 180.0, width=W, height=H, return_meta=True)
    assert visible_signs(back, -30, 30) == []
    assert visible_signs(back, 150, -150) == ["Leipomo Testi"]


def test_poi_without_a_wall_gets_a_sign_post_facing_the_viewer():
    pois = _pois([(77, (0.0, 15.0), "shop", "kiosk", "R-Kioski"), (78, (0.0, 20.5), "amenity", "bench", "Penkki")])
    scene = _scene(_buildings([(1, (-10, 60, 10, 70), 10.0, None)]), pois)
    assert list(scene.signs.wall) == [-1]  # the bench is street furniture: no sign
    for x, y, heading, yaw in [(0.0, 0.0, 0.0, 0.0), (0.0, 30.0, 180.0, 0.0), (-15.0, 15.0, 0.0, 90.0)]:
        lat, lon = _latlon(x, y)
        img, meta = render_panorama(scene, lat, lon, heading, width=W, height=H, return_meta=True)
        assert visible_signs(meta, yaw - 20, yaw + 20, min_rows=3) == ["R-Kioski"], (x, y)
        cols = np.flatnonzero(meta.sign_id == 77)
        assert abs(np.median(meta.yaw_deg[cols]) - yaw) < 2.0


def test_a_named_building_wears_its_name_on_the_street_side():
    b = _buildings([(1, (-20, 15, 20, 25), 15.0, "#d0c090")])
    b["name"] = ["Kaupunginmuseo"]
    scene = _scene(b)
    board = scene.signs
    assert board.name == ["Kaupunginmuseo"] and board.poi.tolist() == [-1]
    assert board.z1[0] <= 15.0 - 0.5  # below the roof line
    _, front = render_panorama(scene, LAT0, LON0, 0.0, width=W, height=H, return_meta=True)
    assert visible_signs(front, -45, 45) == ["Kaupunginmuseo"]
    assert (front.sign_index[front.sign_key >= 0] == -1).all()
    lat, lon = _latlon(0.0, 45.0)  # behind the building, looking at its back wall
    _, back = render_panorama(scene, lat, lon, 180.0, width=W, height=H, return_meta=True)
    assert visible_signs(back, -45, 45) == []


def test_sky_above_the_horizon_and_ground_below():
    scene = _scene(_buildings([(1, (200, 200, 210, 210), 10.0, None)]))
    img = render_panorama(scene, LAT0, LON0, 0.0, width=W, height=H).astype(int)
    col = img[:, W // 2 + 40]  # no building that way
    sky, ground = col[: H // 2], col[H // 2:]
    assert (sky[:, 2] > sky[:, 0] + 10).all()  # blue above
    assert sky[: H // 8, 0].mean() < sky[H // 2 - H // 16:, 0].mean() - 20  # deeper blue towards the zenith
    assert (ground[H // 8:, 2] < ground[H // 8:, 0] + 15).all()  # not sky-blue below
    # Looking straight down the street: asphalt (grey) at the bottom of that column.
    street = img[-20:, _cols_facing_simple(90.0)]
    assert np.abs(street[..., 0] - street[..., 2]).max() < 20 and street.mean() < 110


def _cols_facing_simple(yaw):
    return int((yaw / 360.0 + 0.5) * W)


def test_trees_stand_on_the_ground_in_front_of_walls():
    trees = gpd.GeoDataFrame({"osm_id": [7]}, geometry=[_pt(0.0, 10.0)], crs="EPSG:4326")
    scene = _scene(_buildings([(1, (-30, 30, 30, 40), 20.0, "white")]), trees=trees)
    img, meta = render_panorama(scene, LAT0, LON0, 0.0, width=W, height=H, return_meta=True)
    c = W // 2
    # The trunk hides the wall in the centre column just above the horizon...
    assert meta.pixel_building[H // 2 - 2, c] == -1
    # ...and it is green-ish higher up (the crown) in front of the white wall.
    crown = img[H // 2 - 40: H // 2 - 15, c].astype(int)
    assert (crown[:, 1] > crown[:, 2]).mean() > 0.8


def test_four_views_look_where_they_should(two_boxes):
    img, meta = render_panorama(two_boxes, LAT0, LON0, 0.0, width=W, height=H, return_meta=True)
    views = four_views(img, fov_deg=90, size=128)
    assert set(views) == {"left", "front", "right", "rear"}
    assert all(v.shape == (128, 128, 3) for v in views.values())
    # Project masks of each box the same way: the east box fills the right view only.
    east = (meta.pixel_building == 2).astype(np.float32)
    near = (meta.pixel_building == 0).astype(np.float32)
    share = {k: perspective(east, yaw_deg=y, fov_deg=90, width=64, height=64).mean()
             for k, y in {"left": -90, "front": 0, "right": 90, "rear": 180}.items()}
    assert share["right"] > 0.05 and share["left"] == 0 and share["rear"] == 0 and share["front"] < 0.01
    right = perspective(east, yaw_deg=90, fov_deg=90, width=64, height=64)
    cols = np.flatnonzero(right.max(axis=0) > 0.5)
    assert abs((cols.min() + cols.max()) / 2 - 31.5) <= 1  # centred in the right view
    assert perspective(near, yaw_deg=0, fov_deg=90, width=64, height=64).mean() > 0.1
    # The front view is the panorama's centre: its middle pixel is the near façade's colour.
    assert np.array_equal(views["front"][64, 64], perspective(img, yaw_deg=0, width=128, height=128)[64, 64])


def test_camera_inside_a_footprint_sees_out():
    scene = _scene(_buildings([(1, (-50, -50, 50, 50), 20.0, None)]))
    img = render_panorama(scene, LAT0, LON0, 0.0, width=W, height=H)
    # Back faces are culled: from inside, the walls are invisible and the sky shows.
    assert img[: H // 4, :, 2].mean() > img[: H // 4, :, 0].mean() + 20


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("white", (1.0, 1.0, 1.0)),
        ("#aabbcc", (0xAA / 255, 0xBB / 255, 0xCC / 255)),
        ("aabbcc", (0xAA / 255, 0xBB / 255, 0xCC / 255)),
        ("#FFF", (1.0, 1.0, 1.0)),
        ("light_grey", (211 / 255, 211 / 255, 211 / 255)),
        ("yellow;red", (1.0, 1.0, 0.0)),
        ("not a colour", None),
        (None, None),
        ("", None),
    ],
)
def test_building_colour_values(value, expected):
    got = _parse_colour(value)
    if expected is None:
        assert got is None
    else:
        assert got == pytest.approx(expected)


def test_facade_colour_comes_from_the_tag_or_a_stable_hash(two_boxes):
    assert tuple(two_boxes.b_col[0]) == (1.0, 1.0, 1.0)
    again = _scene(two_boxes.buildings)
    assert np.array_equal(again.b_col, two_boxes.b_col)


def test_missing_columns_and_missing_files_give_clear_errors(tmp_path):
    with pytest.raises(InputFileError, match=r"edges lacks the column\(s\) \['v'\]"):
        Scene(buildings=_buildings([(1, (0, 0, 1, 1), 5, None)]), edges=pd.DataFrame({"u": [0]}))
    with pytest.raises(InputFileError, match="buildings.parquet' does not exist; run the graph stage first"):
        Scene.from_graph_dir(tmp_path)
    scene = _scene(_buildings([(1, (0, 0, 1, 1), 5, None)]))
    with pytest.raises(ValueError, match="lat, lon and heading_deg must be finite"):
        render_panorama(scene, float("nan"), LON0, 0.0)
    with pytest.raises(ValueError, match="camera_height_m and radius_m must be positive, got 0.0 and 200.0"):
        render_panorama(scene, LAT0, LON0, 0.0, camera_height_m=0.0)


def test_provider_returns_a_found_result_and_pickles_without_its_scene(tmp_path, two_boxes):
    nodes, edges = _street()
    two_boxes.buildings.to_parquet(tmp_path / "buildings.parquet")
    two_boxes.pois.to_parquet(tmp_path / "pois.parquet")
    nodes.to_parquet(tmp_path / "nodes.parquet")
    edges.to_parquet(tmp_path / "edges.parquet")
    provider = RenderProvider(tmp_path, width=W, height=H)
    assert provider.name == "render" and provider.license == "ODbL-1.0" and provider.cpu_bound
    res = provider.fetch(PanoRequest(node_id=12, lat=LAT0, lon=LON0, heading_deg=90.0))
    assert res.status == "found" and res.source_pano_id == "render-12"
    assert res.north_offset_deg == 90.0 and res.capture_date is None
    assert res.attribution == ATTRIBUTION and res.license == "ODbL-1.0"
    assert (res.pano_lat, res.pano_lon) == (LAT0, LON0)
    assert res.image.shape == (H, W, 3)
    clone = pickle.loads(pickle.dumps(provider))
    assert clone._scene is None  # the worker loads its own scene
    assert len(pickle.dumps(provider)) < 2000
    again = clone.fetch(PanoRequest(node_id=12, lat=LAT0, lon=LON0, heading_deg=90.0))
    assert again.image.tobytes() == res.image.tobytes()


def test_provider_reads_the_stage_settings_object():
    from pipeline.panoramas.base import PanosConfig
    from pipeline.panoramas.registry import get_provider

    provider = get_provider("render", PanosConfig(width=256, height=128), "/nonexistent")
    assert isinstance(provider, RenderProvider) and (provider.width, provider.height) == (256, 128)
    # The scene loads lazily; preflight makes a missing graph fail before any work.
    with pytest.raises(InputFileError, match="run the graph stage first"):
        provider.preflight(None)


def test_command_line_quick_look(tmp_path, helsinki_graph_dir, capsys):
    from pipeline.panoramas.render import main

    assert main(["--graph", str(helsinki_graph_dir), "--node", "0", "--width", "256",
                 "--out", str(tmp_path / "p.png")]) == 0
    with Image.open(tmp_path / "p.png") as im:
        assert im.size == (256, 128)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "p.front.png", "p.left.png", "p.png", "p.rear.png", "p.right.png"]
    assert "Rendered node 0 facing" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="--node 10000000 is not in"):
        main(["--graph", str(helsinki_graph_dir), "--node", "10000000"])


def test_a_scene_of_streets_only_renders_roads_and_posts():
    nodes, edges = _street()
    empty = gpd.GeoDataFrame({"osm_id": [], "height_m": []}, geometry=[], crs="EPSG:4326")
    scene = Scene(buildings=empty, nodes=nodes, edges=edges, pois=_pois([(5, (0.0, 12.0), "shop", "kiosk", "Kiosk")]))
    img, meta = render_panorama(scene, LAT0, LON0, 90.0, width=W, height=H, return_meta=True)
    assert (meta.building_index == -1).all()
    assert visible_signs(meta, -180, 180) == ["Kiosk"]
    assert img[-10:, W // 2].mean() < 110  # asphalt underfoot, looking down the street


# --- the bundled Helsinki region ---------------------------------------------------
@pytest.fixture(scope="module")
def helsinki(helsinki_graph_dir):
    """The graph stage's real output for the bundled extract (conftest builds it once)."""
    scene = Scene.from_graph_dir(helsinki_graph_dir)
    nodes = pd.read_parquet(helsinki_graph_dir / "nodes.parquet")
    edges = pd.read_parquet(helsinki_graph_dir / "edges.parquet")
    return {"nodes": nodes, "edges": edges}, scene


def _street_views(tables, scene, k=4):
    """Deterministic camera spots on the graph: the k-1 with most signs near (spread out), plus a quiet one."""
    nodes, edges = tables["nodes"], tables["edges"]
    car = edges[edges.highway.isin(["primary", "secondary", "tertiary", "residential", "unclassified"])]
    cand = np.unique(car.u.to_numpy())
    xs, ys = scene.proj.to_xy(nodes.lat.to_numpy()[cand], nodes.lon.to_numpy()[cand])
    g = scene.pois.geometry.iloc[scene.signs.poi]
    sign_xy = np.stack(scene.proj.to_xy(g.y.to_numpy(), g.x.to_numpy()), 1)
    d = np.hypot(xs[:, None] - sign_xy[None, :, 0], ys[:, None] - sign_xy[None, :, 1])
    count = (d < 35).sum(axis=1)
    picked: list[int] = []
    for i in np.lexsort((cand, -count)):
        if all(np.hypot(xs[i] - xs[j], ys[i] - ys[j]) > 150 for j in picked):
            picked.append(int(i))
        if len(picked) == k - 1:
            break
    # A quiet spot: no signs near, but buildings around.
    walls = np.array([scene.wall_grid.query(x, y, 40.0).size for x, y in zip(xs, ys)])
    picked.append(int(np.lexsort((cand, -walls, count))[0]))
    out = []
    for i in picked:
        e = car[car.u == cand[i]].sort_values("v").iloc[0]
        out.append((int(cand[i]), float(nodes.lat[cand[i]]), float(nodes.lon[cand[i]]), float(e.bearing_deg)))
    return out


def test_helsinki_renders_look_like_streets_and_show_signs(helsinki, artifacts_dir):
    tables, scene = helsinki
    assert len(scene.signs.wall) > 300  # most named shops found a wall
    spots = _street_views(tables, scene)
    rows = []
    for node, lat, lon, heading in spots:
        img, meta = render_panorama(scene, lat, lon, heading, return_meta=True)
        assert img.tobytes() == render_panorama(scene, lat, lon, heading).tobytes()
        sky = (img[..., 2].astype(int) > img[..., 0].astype(int) + 25).mean()
        assert 0.15 < sky < 0.55, f"node {node}: {sky:.0%} of the image is sky"
        assert (meta.pixel_building >= 0).mean() > 0.05, f"node {node} shows hardly any building"
        views = four_views(img, fov_deg=90, size=256)
        signs = {name: visible_signs(meta, y - 45, y + 45, min_rows=6)
                 for name, y in {"left": -90, "front": 0, "right": 90, "rear": 180}.items()}
        rows.append((node, heading, img, views, signs))
    # The sign-rich spots do show readable signs; places look different from each other.
    assert sum(bool(sum(s.values(), [])) for *_, s in rows[:-1]) >= 2
    means = np.array([r[2].reshape(-1, 3).mean(axis=0) for r in rows])
    assert np.unique(np.round(means), axis=0).shape[0] == len(rows)
    _contact_sheet(rows, artifacts_dir / "render_helsinki.png")


def _contact_sheet(rows, path: Path) -> None:
    """Each spot: the panorama, then its left/front/right/rear views with the signs each shows."""
    from pipeline.panoramas._signs import _font

    font = _font(14)
    block = 512 + 256 + 2 * 22
    sheet = Image.new("RGB", (1024, block * len(rows)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for k, (node, heading, img, views, signs) in enumerate(rows):
        y = k * block
        draw.text((4, y + 3), f"node {node}, heading {heading:.0f} deg", font=font, fill=(0, 0, 0))
        sheet.paste(Image.fromarray(img), (0, y + 22))
        for j, name in enumerate(["left", "front", "right", "rear"]):
            sheet.paste(Image.fromarray(views[name]), (256 * j, y + 22 + 512))
            label = f"{name}: " + (", ".join(signs[name]) or "no readable sign")
            draw.text((256 * j + 4, y + 22 + 512 + 256 + 3), label[:30], font=font, fill=(0, 0, 0))
    sheet.save(path)
