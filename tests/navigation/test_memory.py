"""Memory images (paper section 4.1.3) on hand-built paths."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.errors import ConfigError
from navigation import memory
from navigation.memory import MemoryStyle, render_memory, render_memory_steps, scale_for_extent


def test_defaults_follow_the_paper():
    s = MemoryStyle()
    assert (s.size, s.initial_scale, s.margin) == (200, 5.0, 10)
    assert s.reach_px == 90


@pytest.mark.parametrize(
    ("extent_m", "double", "minimal"),
    [
        (0.0, 5.0, 5.0),
        (100.0, 5.0, 5.0),
        (450.0, 5.0, 5.0),  # exactly 90 px from the centre: still fits at 5 m/px
        (450.01, 10.0, 450.01 / 90),
        (900.0, 10.0, 10.0),
        (900.5, 20.0, 900.5 / 90),
        (3600.0, 40.0, 40.0),
        (3601.0, 80.0, 3601.0 / 90),
    ],
)
def test_scale_grows_exactly_when_needed(extent_m, double, minimal):
    assert scale_for_extent(extent_m) == pytest.approx(double)
    assert scale_for_extent(extent_m, MemoryStyle(policy="minimal")) == pytest.approx(minimal)


def test_straight_east_path_markers_and_scale():
    xy = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]])
    m = render_memory(xy)
    assert m.scale_m_per_px == 5.0
    assert m.start_px == (100.0, 100.0)
    assert m.current_px == (140.0, 100.0)  # 200 m east at 5 m/px = 40 px right
    img = m.image
    assert img.shape == (200, 200) and img.dtype == np.uint8
    # Blue square centred on the start, blue disk on the current position, red between.
    assert img[100, 100] == 2 and img[97, 97] == 2  # square corner is filled
    assert img[100, 140] == 2 and img[97, 137] == 0  # the disk has no corners
    assert (img[99:102, 110:133] == 1).any(axis=0).all()
    assert set(np.unique(img)) == {0, 1, 2}


def test_north_is_up_and_path_is_drawn_from_the_centre():
    # 300 m north then 300 m east, starting elsewhere in the city.
    xy = np.array([[1000.0, 2000.0], [1000.0, 2300.0], [1300.0, 2300.0]])
    m = render_memory(xy)
    assert m.scale_m_per_px == 5.0
    assert m.start_px == (100.0, 100.0)
    assert m.current_px == (160.0, 40.0)
    assert m.image[70, 100] == 1  # the northward leg goes up the image
    assert m.image[130, 100] == 0


def test_scale_doubles_when_the_path_leaves_the_margin():
    fits = render_memory(np.array([[0.0, 0.0], [0.0, -450.0]]))
    assert fits.scale_m_per_px == 5.0
    assert fits.current_px == (100.0, 190.0)  # exactly on the 10-pixel margin
    grown = render_memory(np.array([[0.0, 0.0], [0.0, -451.0]]))
    assert grown.scale_m_per_px == 10.0
    assert grown.current_px == (100.0, 145.1)


def test_minimal_policy_puts_the_farthest_point_on_the_margin():
    m = render_memory(np.array([[0.0, 0.0], [-1234.0, 500.0]]), MemoryStyle(policy="minimal"))
    assert m.scale_m_per_px == pytest.approx(1234.0 / 90)
    assert m.current_px[0] == pytest.approx(10.0)


def test_single_point_path_has_both_markers_at_the_centre():
    m = render_memory(np.array([[5.0, 5.0]]))
    assert m.start_px == m.current_px == (100.0, 100.0)
    assert (m.image == 1).sum() == 0


def test_per_step_scales_never_shrink_and_grow_at_the_right_step():
    # Out 600 m east (needs 10 m/px from step 2 on), then back towards the start.
    xy = np.array([[0, 0], [300, 0], [600, 0], [100, 0]], dtype=float)
    steps = render_memory_steps(xy)
    assert [s.scale_m_per_px for s in steps] == [5.0, 5.0, 10.0, 10.0]
    assert steps[-1].current_px == (110.0, 100.0)


def test_rgb_colours_and_png_round_trip(tmp_path):
    m = render_memory(np.array([[0.0, 0.0], [200.0, 200.0]]))
    rgb = m.rgb()
    assert tuple(rgb[100, 100]) == memory.MARKER_BLUE
    assert tuple(rgb[0, 0]) == memory.BACKGROUND
    assert tuple(rgb[80, 120]) == memory.PATH_RED
    path = tmp_path / "m.png"
    memory.write_memory_png(path, m)
    assert (memory.load_memory_rgb(path) == rgb).all()
    assert m.png_bytes() == render_memory(np.array([[0.0, 0.0], [200.0, 200.0]])).png_bytes()


def test_latlon_projection_is_relative_to_the_start():
    # 0.001 degree of latitude is about 111.2 m.
    xy = memory.xy_from_latlon([60.0, 60.001], [24.9, 24.9])
    assert xy[0].tolist() == [0.0, 0.0]
    assert xy[1, 1] == pytest.approx(111.2, abs=0.1)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"policy": "grow"}, "policy must be one of ('double', 'minimal'), got 'grow'"),
        ({"initial_scale": 0}, "initial_scale must be positive, got 0"),
        ({"size": 20}, "size 20 leaves no room inside a margin of 10 pixels"),
    ],
)
def test_bad_style_is_rejected_with_a_sentence(kwargs, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        MemoryStyle(**kwargs)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-5000, 5000), st.floats(-5000, 5000)), min_size=1, max_size=30))
def test_every_point_lands_inside_the_margin(points):
    xy = np.array(points, dtype=float)
    for policy in memory.POLICIES:
        style = MemoryStyle(policy=policy)
        m = render_memory(xy, style)
        px = memory.pixels_from_xy(xy, m.scale_m_per_px, style)
        assert (px >= 10 - 1e-9).all() and (px <= 190 + 1e-9).all()
        # Minimal: no smaller scale (>= 5) would do. Double: half the scale would not fit.
        ext = memory.path_extent_m(xy)
        if m.scale_m_per_px > 5.0:
            smaller = m.scale_m_per_px / 2 if policy == "double" else m.scale_m_per_px * 0.999
            assert ext > 90 * smaller
