"""Equirectangular re-centring and perspective views (pipeline/panoramas/projection.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navigation.projection import VIEW_YAWS_DEG, four_views, perspective, roll_to_heading

W, H = 512, 256


def _marker_equi(yaw_deg: float, pitch_deg: float = 0.0, *, radius_px: int = 3) -> np.ndarray:
    """A black panorama with one white square centred at (yaw, pitch) relative to the centre."""
    img = np.zeros((H, W, 3), np.uint8)
    x = (yaw_deg / 360.0 + 0.5) * W
    y = (0.5 - pitch_deg / 180.0) * H
    cols = np.arange(int(np.floor(x)) - radius_px, int(np.floor(x)) + radius_px) % W
    rows = np.arange(int(np.floor(y)) - radius_px, int(np.floor(y)) + radius_px)
    img[np.ix_(rows, cols)] = 255
    return img


def _centroid(view: np.ndarray) -> tuple[float, float]:
    m = view[..., 0].astype(float)
    if m.sum() == 0:
        return (np.nan, np.nan)
    rr, cc = np.indices(m.shape)
    return (float((rr * m).sum() / m.sum()), float((cc * m).sum() / m.sum()))


@pytest.mark.parametrize("yaw", [0.0, 37.0, 90.0, -90.0, 180.0, -179.0, 271.0])
def test_marker_at_yaw_is_centred_in_the_view_looking_there(yaw):
    equi = _marker_equi(yaw)
    view = perspective(equi, yaw_deg=yaw, fov_deg=60, width=128, height=128)
    r, c = _centroid(view)
    assert abs(r - 63.5) < 1.0 and abs(c - 63.5) < 1.0
    # ...and it is outside a view looking the other way.
    assert perspective(equi, yaw_deg=yaw + 180, fov_deg=60, width=128, height=128).max() == 0


def test_marker_to_the_right_appears_right_of_centre_at_the_gnomonic_position():
    equi = _marker_equi(20.0)
    view = perspective(equi, yaw_deg=0.0, fov_deg=90, width=200, height=200)
    _, c = _centroid(view)
    # Pinhole: x = f * tan(20 deg) with f = (width / 2) / tan(45 deg).
    assert c == pytest.approx(99.5 + 100 * np.tan(np.radians(20)), abs=1.0)


def test_pitch_up_moves_a_high_marker_to_the_centre():
    equi = _marker_equi(0.0, pitch_deg=30.0)
    r, c = _centroid(perspective(equi, yaw_deg=0, pitch_deg=30, fov_deg=60, width=96, height=96))
    assert abs(r - 47.5) < 1.0 and abs(c - 47.5) < 1.0


def test_great_circles_become_straight_lines():
    """Gnomonic property: a great circle through the view is a straight image line."""
    # Draw the great circle through (yaw 0, pitch 20) and (yaw 40, pitch -10) on a fine grid.
    Hf, Wf = 1024, 2048
    img = np.zeros((Hf, Wf), np.float32)

    def unit(yaw, pitch):
        y, p = np.radians(yaw), np.radians(pitch)
        return np.array([np.cos(p) * np.sin(y), np.sin(p), np.cos(p) * np.cos(y)])

    a, b = unit(0, 20), unit(40, -10)
    n = np.cross(a, b)
    n /= np.linalg.norm(n)
    rows, cols = np.indices((Hf, Wf))
    lon = ((cols + 0.5) / Wf - 0.5) * 2 * np.pi
    lat = (0.5 - (rows + 0.5) / Hf) * np.pi
    d = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], axis=-1)
    img[np.abs(d @ n) < 0.004] = 1.0
    view = perspective(img, yaw_deg=20, fov_deg=90, width=300, height=300)
    rr, cc = np.nonzero(view > 0.3)
    assert rr.size > 200
    # Fit a line (total least squares) and check every lit pixel lies within 2 px of it.
    pts = np.stack([cc, rr], axis=1).astype(float)
    pts -= pts.mean(axis=0)
    _, s, vt = np.linalg.svd(pts, full_matrices=False)
    residual = np.abs(pts @ vt[1])
    assert residual.max() < 2.0
    assert s[1] / s[0] < 0.02


def test_four_views_look_left_front_right_rear():
    # Colour the panorama by quadrant of yaw: each view's centre pixel shows its own colour.
    yaw = ((np.arange(W) + 0.5) / W - 0.5) * 360
    img = np.zeros((H, W, 3), np.uint8)
    colours = {"left": (255, 0, 0), "front": (0, 255, 0), "right": (0, 0, 255), "rear": (255, 255, 0)}
    for name, centre in VIEW_YAWS_DEG.items():
        near = np.abs((yaw - centre + 180) % 360 - 180) < 45
        img[:, near] = colours[name]
    views = four_views(img, fov_deg=60, size=64)
    assert list(views) == ["left", "front", "right", "rear"]
    for name, view in views.items():
        assert view.shape == (64, 64, 3) and view.dtype == np.uint8
        assert tuple(view[32, 32]) == colours[name]
        assert (view == colours[name]).all(axis=-1).mean() > 0.95


def test_four_views_accepts_width_height():
    views = four_views(np.zeros((H, W, 3), np.uint8), fov_deg=90, size=(80, 40))
    assert all(v.shape == (40, 80, 3) for v in views.values())


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"fov_deg": 0}, "fov_deg must be between 0 and 180"),
        ({"fov_deg": 180}, "fov_deg must be between 0 and 180"),
        ({"width": 0}, "width and height must be positive"),
    ],
)
def test_bad_arguments_raise_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        perspective(np.zeros((H, W, 3), np.uint8), yaw_deg=0, **kwargs)


def test_roll_moves_a_known_bearing_to_the_centre():
    # Panorama centred on north with a marker due east (yaw +90): re-centre on east.
    equi = _marker_equi(90.0)
    rolled = roll_to_heading(equi, 0.0, 90.0)
    _, c = _centroid(rolled)
    assert c == pytest.approx(W / 2 - 0.5, abs=0.5)
    # The roll is (to - from) / 360 * W columns to the left, exactly.
    assert np.array_equal(rolled, np.roll(equi, -W // 4, axis=1))


@settings(max_examples=60, deadline=None)
@given(st.floats(-720, 720), st.floats(-720, 720))
def test_roll_then_inverse_roll_is_identity(a, b):
    rng = np.random.default_rng(0)
    equi = rng.integers(0, 256, size=(8, 64, 3), dtype=np.uint8)
    there = roll_to_heading(equi, a, b)
    assert np.array_equal(roll_to_heading(there, b, a), equi)


def test_linear_subpixel_roll_interpolates_and_is_exact_on_integers():
    equi = np.zeros((4, 8), np.float32)
    equi[:, 4] = 1.0
    half = roll_to_heading(equi, 0.0, 360.0 / 8 / 2, subpixel="linear")  # half a column
    assert half[0, 3] == pytest.approx(0.5) and half[0, 4] == pytest.approx(0.5)
    whole = roll_to_heading(equi, 0.0, 360.0 / 8, subpixel="linear")
    assert np.array_equal(whole, np.roll(equi, -1, axis=1))
    with pytest.raises(ValueError, match="subpixel must be"):
        roll_to_heading(equi, 0, 1, subpixel="cubic")
