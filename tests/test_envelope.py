"""Collision-avoidance margin and envelope (spec sections 3 and 5.8, Eq. 26-36)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uav_formation_env import envelope as env

DEG = math.pi / 180.0
D_C = 2900.0


# ---------------------------------------------------------------- Fig. 6: Eq. 28 with sigma fixed

def test_required_clearance_fig6_head_on_is_3700():
    d = env.required_clearance(0.0, 20 * DEG, 400.0, 10 * DEG, D_C)
    assert d == pytest.approx(3700.0, abs=1e-9)


@pytest.mark.parametrize("phi_deg, expected", [(5, 3696.0), (20, 3639.0), (30, 3565.0)])
def test_required_clearance_fig6_off_axis(phi_deg, expected):
    d = env.required_clearance(phi_deg * DEG, 20 * DEG, 400.0, 10 * DEG, D_C)
    assert d == pytest.approx(expected, abs=1.0)
    assert d < 3700.0                       # head-on is the worst case


def test_required_clearance_vectorised_and_satisfies_eq28():
    phi = np.array([0.0, 5.0, 20.0, 30.0]) * DEG
    d = env.required_clearance(phi, 20 * DEG, 400.0, 10 * DEG, D_C)
    assert d.shape == (4,)
    # Eq. 28 at equality: D cos(phi) - sqrt(d_C^2 - D^2 sin^2 phi) = |w| sigma / rate = 800 m
    lhs = d * np.cos(phi) - np.sqrt(D_C**2 - (d * np.sin(phi)) ** 2)
    np.testing.assert_allclose(lhs, 800.0, atol=1e-6)


def test_required_clearance_zero_turn_is_d_c():
    assert env.required_clearance(0.0, 0.0, 400.0, 10 * DEG, D_C) == pytest.approx(D_C)


# ---------------------------------------------------------------- Eq. 30 (sigma from geometry)

def test_required_clearance_eq30_fig6_value():
    d = env.required_clearance_eq30(0.0, 400.0, 10 * DEG, D_C)
    assert d == pytest.approx(4503.5, abs=0.5)


@pytest.mark.parametrize("rate_deg, expected", [(10.0, 3521.0), (5.0, 3956.0)])
def test_eq35_lower_bounds(rate_deg, expected):
    # head-on at 56 + 56 m/s: d_RG must exceed these (spec section 2, d_RG = 6000 m)
    d = env.required_clearance_eq30(0.0, 112.0, rate_deg * DEG, D_C)
    assert d == pytest.approx(expected, abs=1.0)
    assert d < 6000.0


def test_required_clearance_eq30_is_root_of_margin():
    phi = np.array([0.0, 0.1, 0.3, 0.6])
    for w, rate in ((112.0, 10 * DEG), (112.0, 5 * DEG), (400.0, 10 * DEG), (56.0, 0.5 * DEG)):
        d = env.required_clearance_eq30(phi, w, rate, D_C)
        assert np.all(np.isfinite(d))
        np.testing.assert_allclose(env.margin(d, phi, w, rate, D_C), 0.0, atol=1e-3)
        # S changes sign at the root
        assert np.all(env.margin(d + 1.0, phi, w, rate, D_C) > 0)
        assert np.all(env.margin(d - 1.0, phi, w, rate, D_C) < 0)


def test_required_clearance_eq30_nan_without_collision_course():
    d = env.required_clearance_eq30(np.array([math.pi / 2, 2.0, 0.0]), 112.0, 10 * DEG, D_C)
    assert np.isnan(d[0]) and np.isnan(d[1])
    assert d[2] == pytest.approx(3521.0, abs=1.0)


def test_required_clearance_eq30_exceeds_fixed_sigma_reading():
    # spec section 3: at D = 3700 m the geometric sigma is asin(2900/3700) = 51.6 deg, not 20 deg
    assert math.degrees(math.asin(D_C / 3700.0)) == pytest.approx(51.6, abs=0.05)
    assert env.margin(3700.0, 0.0, 400.0, 10 * DEG, D_C) < 0


# ---------------------------------------------------------------- Eq. 26 margin

def test_margin_hand_values():
    # head-on: S = 6000 - 2900 - 112 * asin(2900/6000) / (10 deg/s)
    #          = 3100 - 112 * 0.504458 / 0.174533 = 3100 - 323.72 = 2776.28
    assert env.margin(6000.0, 0.0, 112.0, 10 * DEG, D_C) == pytest.approx(2776.28, abs=0.01)
    # phi = 0.2 rad: D cos = 5880.40, D sin = 1192.02, sqrt(2900^2 - 1192.02^2) = 2643.69,
    # turn 0.304458 rad -> 195.37 m;  S = 5880.40 - 2643.69 - 195.37 = 3041.33
    assert env.margin(6000.0, 0.2, 112.0, 10 * DEG, D_C) == pytest.approx(3041.33, abs=0.1)
    # vertical rate 5 deg/s doubles the turning term
    assert env.margin(6000.0, 0.0, 112.0, 5 * DEG, D_C) == pytest.approx(3100 - 2 * 323.7174,
                                                                          abs=0.01)


def test_margin_static_obstacle_limit():
    # w -> 0: no time cost, S is just the distance to the circle along w
    assert env.margin(5000.0, 0.0, 0.0, 10 * DEG, D_C) == pytest.approx(2100.0)


@pytest.mark.parametrize("d, phi", [
    (2900.0, 0.0),            # D = d_C
    (2000.0, 0.0),            # inside the circle
    (6000.0, 0.6),            # CPA = 3388 m >= d_C
    (5800.0, math.asin(0.5)),  # CPA exactly d_C
    (6000.0, math.pi / 2),    # phi = pi/2 (and CPA = D)
    (6000.0, 3.0),            # opening: phi > pi/2 with CPA 847 m < d_C
])
def test_margin_nan_outside_domain(d, phi):
    assert np.isnan(env.margin(d, phi, 112.0, 10 * DEG, D_C))


def test_margin_vectorised_mixed_domain():
    d = np.array([6000.0, 2000.0, 6000.0])
    phi = np.array([0.0, 0.0, 3.0])
    s = env.margin(d, phi, 112.0, 10 * DEG, D_C)
    assert s[0] == pytest.approx(2776.28, abs=0.01)
    assert np.isnan(s[1]) and np.isnan(s[2])


@settings(max_examples=60, deadline=None)
@given(st.floats(3000.0, 20000.0), st.floats(0.0, 0.4), st.floats(10.0, 400.0))
def test_margin_increases_with_distance_and_decreases_with_speed(d, phi, w):
    if d * math.sin(phi) >= D_C - 50.0:
        return
    s = env.margin(d, phi, w, 10 * DEG, D_C)
    assert env.margin(d + 20.0, phi, w, 10 * DEG, D_C) > s
    assert env.margin(d, phi, w + 10.0, 10 * DEG, D_C) < s
    assert env.margin(d, phi, w, 20 * DEG, D_C) > s          # more turn rate, more margin


# ---------------------------------------------------------------- Eq. 35 / 36 at detection

def test_margin_at_detection():
    phi = np.array([0.0, 0.2, 0.6])
    s = env.margin_at_detection(6000.0, phi, 112.0, 10 * DEG, D_C)
    assert s.shape == (3,)
    np.testing.assert_allclose(s[:2], [2776.28, 3041.33], atol=0.1)
    assert np.isnan(s[2])
    np.testing.assert_array_equal(s[:2], env.margin(np.full(2, 6000.0), phi[:2], 112.0,
                                                    10 * DEG, D_C))
    # positive above the Eq. 35 lower bound, negative below it
    assert env.margin_at_detection(3530.0, 0.0, 112.0, 10 * DEG, D_C) > 0
    assert env.margin_at_detection(3510.0, 0.0, 112.0, 10 * DEG, D_C) < 0
    assert env.margin_at_detection(3950.0, 0.0, 112.0, 5 * DEG, D_C) < 0
    assert env.margin_at_detection(3962.0, 0.0, 112.0, 5 * DEG, D_C) > 0
    bound = env.required_clearance_eq30(0.0, 112.0, 10 * DEG, D_C)
    assert env.margin_at_detection(bound, 0.0, 112.0, 10 * DEG, D_C) == pytest.approx(0.0,
                                                                                     abs=1e-3)
