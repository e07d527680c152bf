"""Landmark selection solvers: the exact optimum equals brute-force enumeration."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline import _select
from pipeline._select import objective_of, solve_brute, solve_exact, solve_exact_threshold, solve_greedy


@st.composite
def instances(draw, max_n=12):
    """A random selection problem: positions (with ties), values (with ties), c and min gap (often infeasible)."""
    length = draw(st.sampled_from([1.0, 10.0, 100.0, 437.5, 1500.0]))
    n = draw(st.integers(0, max_n))
    if draw(st.booleans()):  # integer grid: many equal gaps and coincident positions
        grid = draw(st.integers(1, 40))
        s = np.sort(draw(st.lists(st.integers(0, grid), min_size=n, max_size=n))).astype(float) * (length / grid)
        s = np.minimum(s, length)  # grid * (length / grid) can round above length
    else:
        s = np.sort(draw(st.lists(st.floats(0.0, length, allow_nan=False), min_size=n, max_size=n))).astype(float)
    if draw(st.booleans()):
        a = np.array(draw(st.lists(st.sampled_from([0.0, 1.0, 2.5, 4.0]), min_size=n, max_size=n)), dtype=float)
    else:
        a = np.array(draw(st.lists(st.floats(0.0, 4.0, allow_nan=False), min_size=n, max_size=n)), dtype=float)
    w1 = draw(st.sampled_from([0.0, 0.1, 1.0, 5.0, 50.0]))
    c = w1 / (length / 4)
    mode = draw(st.sampled_from(["zero", "fraction", "exact_gap", "huge"]))
    if mode == "zero":
        g = 0.0
    elif mode == "fraction":
        g = draw(st.floats(0.0, 0.4)) * length
    elif mode == "huge":
        g = length  # never admissible with three landmarks
    else:  # a min gap equal to one of the instance's own gaps: the >= boundary
        pts = np.concatenate(([0.0], s, [length]))
        gaps = (pts[None, :] - pts[:, None])[np.triu_indices(pts.size, 1)]
        g = float(draw(st.sampled_from(sorted(set(gaps.tolist())))))
    return s, a, length, c, g


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(instances())
def test_exact_equals_brute_force(inst):
    s, a, length, c, g = inst
    want = solve_brute(s, a, length, c=c, min_gap_m=g)
    got = solve_exact(s, a, length, c=c, min_gap_m=g)
    assert got.feasible == want.feasible
    if want.feasible:
        assert abs(got.objective - want.objective) <= 1e-9
        assert got.objective == objective_of(s, a, length, got.indices, c=c, min_gap_m=g)
        assert np.all(_select.gaps_of(s, length, got.indices) >= g)


@settings(max_examples=800, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(instances(max_n=9), st.integers(1, 4))
def test_threshold_solver_equals_brute_force_for_any_k(inst, k):
    s, a, length, c, g = inst
    want = solve_brute(s, a, length, c=c, min_gap_m=g, k=k)
    got = solve_exact_threshold(s, a, length, c=c, min_gap_m=g, k=k)
    assert got.feasible == want.feasible
    if want.feasible:
        assert abs(got.objective - want.objective) <= 1e-9


@settings(max_examples=500, deadline=None)
@given(instances(max_n=9))
def test_vectorised_brute_force_equals_itertools(inst):
    s, a, length, c, g = inst
    want = max((objective_of(s, a, length, t, c=c, min_gap_m=g) for t in itertools.combinations(range(s.size), 3)),
               default=float("-inf"))
    got = solve_brute(s, a, length, c=c, min_gap_m=g)
    assert got.feasible == np.isfinite(want)
    if got.feasible:
        assert got.objective == pytest.approx(want, abs=1e-12)


@settings(max_examples=1000, deadline=None)
@given(instances())
def test_greedy_is_admissible_and_never_beats_exact(inst):
    s, a, length, c, g = inst
    got = solve_greedy(s, a, length, c=c, min_gap_m=g)
    best = solve_exact(s, a, length, c=c, min_gap_m=g)
    if got.feasible:
        assert best.feasible
        assert got.objective <= best.objective + 1e-9
        assert got.objective == objective_of(s, a, length, got.indices, c=c, min_gap_m=g)
        assert list(got.indices) == sorted(set(got.indices))


@pytest.mark.parametrize("n", [50, 200])
def test_exact_equals_brute_force_on_large_routes(n):
    rng = np.random.default_rng(n)
    for _ in range(3):
        length = 1500.0
        s = np.sort(rng.uniform(0, length, n))
        a = rng.uniform(0, 4, n)
        want = solve_brute(s, a, length, c=1 / 375, min_gap_m=60.0)
        for solver in (solve_exact, solve_exact_threshold):
            got = solver(s, a, length, c=1 / 375, min_gap_m=60.0)
            assert abs(got.objective - want.objective) <= 1e-9


def test_hand_built_instance():
    # Route of 400 m, candidates every 50 m. With c = 0 only values count: the best
    # three at gaps >= 100 m are 200 (a = 3), 300 (a = 3) and 100 (a = 2).
    s = np.array([50.0, 100.0, 150.0, 200.0, 250.0, 300.0, 350.0])
    a = np.array([5.0, 2.0, 0.0, 3.0, 0.0, 3.0, 5.0])
    got = solve_exact(s, a, 400.0, c=0.0, min_gap_m=100.0)
    assert got.indices == (1, 3, 5)
    assert got.objective == pytest.approx(8.0 / 3)
    # With no min gap the two 5s at the ends are admissible.
    assert solve_exact(s, a, 400.0, c=0.0).indices in {(0, 3, 6), (0, 5, 6)}
    # A big spread weight pulls the selection to even quarters.
    assert solve_exact(s, a, 400.0, c=100.0, min_gap_m=0.0).indices == (1, 3, 5)
    # Three landmarks and four gaps of 101 m do not fit in 400 m.
    assert not solve_exact(s, a, 400.0, c=1.0, min_gap_m=101.0).feasible


def test_inputs_are_checked():
    with pytest.raises(ValueError, match="non-decreasing"):
        solve_exact([3.0, 1.0, 2.0], [0.0, 0.0, 0.0], 10.0, c=1.0)
    with pytest.raises(ValueError, match="non-negative"):
        solve_exact([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], 10.0, c=-1.0)
    with pytest.raises(ValueError, match="one length"):
        solve_exact([1.0, 2.0, 3.0], [0.0, 0.0], 10.0, c=1.0)
