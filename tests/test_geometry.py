"""Relative geometry (spec sections 4, 5.2-5.6): hand-computed values and properties."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uav_formation_env import geometry as g

DEG = math.pi / 180.0


# ---------------------------------------------------------------- wrap_angle

@pytest.mark.parametrize("a, expected", [
    (0.0, 0.0),
    (math.pi, -math.pi),            # [-pi, pi): +pi maps to -pi
    (-math.pi, -math.pi),
    (1.5 * math.pi, -0.5 * math.pi),
    (-1.5 * math.pi, 0.5 * math.pi),
    (2.0 * math.pi, 0.0),
    (350 * DEG, -10 * DEG),
    (-350 * DEG, 10 * DEG),
    (7.0, 7.0 - 2.0 * math.pi),
])
def test_wrap_angle_values(a, expected):
    assert g.wrap_angle(a) == pytest.approx(expected, abs=1e-12)


def test_wrap_angle_is_vectorised():
    out = g.wrap_angle(np.array([[0.0, 3 * math.pi], [-3 * math.pi, 0.25]]))
    np.testing.assert_allclose(out, [[0.0, -math.pi], [-math.pi, 0.25]], atol=1e-12)


@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_angle_property(a):
    w = float(g.wrap_angle(a))
    assert -math.pi <= w <= math.pi
    k = (a - w) / (2 * math.pi)
    assert abs(k - round(k)) < 1e-9


@pytest.mark.parametrize("axis", [0, 1, 2, -1, -2])
def test_stack_matches_numpy(axis):
    rng = np.random.default_rng(0)
    arrays = [rng.normal(size=(2, 3)) for _ in range(4)]
    ref = np.stack(arrays, axis=axis)
    out = g.stack(arrays, axis=axis)
    assert out.dtype == ref.dtype and out.flags.c_contiguous
    np.testing.assert_array_equal(out, ref)
    mixed = g.stack([np.ones(3, np.float32), np.arange(3)])  # dtype promotion as np.stack does
    assert mixed.dtype == np.stack([np.ones(3, np.float32), np.arange(3)]).dtype


def test_clip_matches_numpy_with_nan_and_inf():
    x = np.array([-np.inf, -2.0, -0.5, 0.0, 0.7, 3.0, np.inf, np.nan])
    np.testing.assert_array_equal(g.clip(x, -1.0, 1.0), np.clip(x, -1.0, 1.0))


def test_off_diagonal_is_cached_and_read_only():
    m = g.off_diagonal(3)
    np.testing.assert_array_equal(m, ~np.eye(3, dtype=bool))
    assert g.off_diagonal(3) is m and not m.flags.writeable


# ---------------------------------------------------------------- LOS and relative velocity

def test_line_of_sight_pairs_and_sign():
    uav = np.array([[0.0, 0.0, 0.0], [100.0, -50.0, 10.0]])
    obs = np.array([[1000.0, 0.0, 0.0], [0.0, 2000.0, -300.0], [5.0, 5.0, 5.0]])
    r = g.line_of_sight(uav, obs)
    assert r.shape == (2, 3, 3)
    # r = r_o - r_u: UAV -> obstacle
    np.testing.assert_allclose(r[0, 0], [1000.0, 0.0, 0.0])
    np.testing.assert_allclose(r[1, 0], [900.0, 50.0, -10.0])
    np.testing.assert_allclose(r[1, 1], [-100.0, 2050.0, -310.0])
    np.testing.assert_allclose(r[1, 2], [-95.0, 55.0, -5.0])


def test_line_of_sight_batched():
    uav = np.zeros((4, 2, 3))
    uav[2, 1] = [1.0, 2.0, 3.0]
    obs = np.ones((4, 1, 3))
    r = g.line_of_sight(uav, obs)
    assert r.shape == (4, 2, 1, 3)
    np.testing.assert_allclose(r[2, 1, 0], [0.0, -1.0, -2.0])
    np.testing.assert_allclose(r[0, 0, 0], [1.0, 1.0, 1.0])


def test_relative_velocity_pairs_and_sign():
    vu = np.array([[56.0, 0.0, 0.0], [0.0, 56.0, 0.0]])
    vo = np.array([[-56.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    w = g.relative_velocity(vu, vo)
    assert w.shape == (2, 2, 3)
    # w = v_u - v_o
    np.testing.assert_allclose(w[0, 0], [112.0, 0.0, 0.0])
    np.testing.assert_allclose(w[0, 1], [56.0, 0.0, 0.0])
    np.testing.assert_allclose(w[1, 0], [56.0, 56.0, 0.0])
    np.testing.assert_allclose(w[1, 1], [0.0, 56.0, 0.0])


# ---------------------------------------------------------------- Eq. 8 detection angle

def test_detection_angle_hand_values():
    r = np.array([[3.0, 4.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    w = np.array([[4.0, 3.0, 0.0], [-5.0, 0.0, 0.0], [0.0, 0.0, 2.0], [7.0, 0.0, 0.0]])
    c, phi = g.detection_angle(r, w)
    np.testing.assert_allclose(c, [24 / 25, -1.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(phi, [math.acos(0.96), math.pi, math.pi / 2, 0.0], atol=1e-7)


@pytest.mark.parametrize("r, w", [
    ([0.0, 0.0, 0.0], [56.0, 0.0, 0.0]),   # r = 0
    ([1000.0, 0.0, 0.0], [0.0, 0.0, 0.0]),  # w = 0 (the paper's "and" is an "or", spec A4)
    ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
])
def test_detection_angle_zero_vectors(r, w):
    c, phi = g.detection_angle(np.array(r), np.array(w))
    assert c == 0.0
    assert phi == pytest.approx(math.pi / 2, abs=1e-15)


def test_detection_angle_2d():
    c, phi = g.detection_angle(np.array([1.0, 0.0]), np.array([1.0, 1.0]))
    assert c == pytest.approx(math.sqrt(0.5))
    assert phi == pytest.approx(math.pi / 4)


# ---------------------------------------------------------------- Eq. 9 CPA, Eq. 29 cone

def test_cpa_distance():
    assert g.cpa_distance(6000.0, math.asin(0.5)) == pytest.approx(3000.0)
    assert g.cpa_distance(5000.0, math.pi / 6) == pytest.approx(2500.0)
    assert g.cpa_distance(5000.0, 0.0) == 0.0
    assert g.cpa_distance(5000.0, math.pi / 2) == pytest.approx(5000.0)
    np.testing.assert_allclose(g.cpa_distance(np.array([1.0, 2.0]), np.array([math.pi / 2] * 2)),
                               [1.0, 2.0])


def test_cone_half_angle_values():
    assert g.cone_half_angle(5800.0, 2900.0) == pytest.approx(math.pi / 6)
    assert g.cone_half_angle(6000.0, 2900.0) == pytest.approx(math.asin(2900 / 6000))
    assert g.cone_half_angle(2900.0 * math.sqrt(2), 2900.0) == pytest.approx(math.pi / 4)


@pytest.mark.parametrize("d", [2900.0, 2000.0, 1.0, 0.0])
def test_cone_half_angle_clamped_inside_circle(d):
    # asin(d_C / D) with d_C / D >= 1 (or D = 0) must give pi/2, not NaN
    beta = g.cone_half_angle(d, 2900.0)
    assert np.isfinite(beta)
    assert beta == pytest.approx(math.pi / 2)


def test_cone_half_angle_decreases_with_distance():
    d = np.array([3000.0, 4000.0, 6000.0, 1e5])
    beta = g.cone_half_angle(d, 2900.0)
    assert np.all(np.diff(beta) < 0)
    assert beta[-1] == pytest.approx(0.029, abs=1e-3)


# ---------------------------------------------------------------- Eq. 19-20, Def. 3.3

def test_is_threat():
    d_c = 2900.0
    cases = [  # (phi, D, expected)
        (0.0, 6000.0, True),     # head-on, closing
        (0.3, 6000.0, True),     # CPA 1773 m
        (0.6, 6000.0, False),    # CPA 3388 m >= d_C
        (math.pi / 2, 2000.0, True),   # cos = 0 counts as closing (>= 0), CPA 2000 m
        (3.0, 6000.0, False),    # opening (cos < 0) though CPA 847 m < d_C
    ]
    phi = np.array([c[0] for c in cases])
    dist = np.array([c[1] for c in cases])
    cos_phi = np.cos(phi)
    cos_phi[3] = 0.0          # exactly perpendicular (np.cos(pi/2) is 6e-17, not 0)
    out = g.is_threat(cos_phi, dist, phi, d_c)
    assert out.tolist() == [c[2] for c in cases]


def test_is_threat_strict_radius():
    # CPA exactly d_C is not a threat (strict inequality of Eq. 20)
    phi = math.asin(0.5)
    assert not g.is_threat(math.cos(phi), 5800.0, phi, 5800.0 * math.sin(phi))
    assert g.is_threat(math.cos(phi), 5800.0, phi, 5800.0 * math.sin(phi) + 1e-6)


def test_is_opening():
    out = g.is_opening(np.array([-0.5, -1e-12, 0.0, 0.5, 1.0]))
    assert out.tolist() == [True, True, False, False, False]


# ---------------------------------------------------------------- signed angle and planes

def test_signed_angle_xy_left_positive():
    r = np.array([1.0, 0.0])
    assert g.signed_angle(r, np.array([1.0, 1.0])) == pytest.approx(math.pi / 4)
    assert g.signed_angle(r, np.array([math.cos(-0.3), math.sin(-0.3)])) == pytest.approx(-0.3)
    assert g.signed_angle(r, np.array([5.0, 0.0])) == pytest.approx(0.0)
    assert g.signed_angle(r, np.array([-1.0, 0.0])) == pytest.approx(math.pi)
    # general frame: LOS along +y, w rotated 20 deg counter-clockwise from it
    r2 = np.array([0.0, 3.0])
    w2 = 7.0 * np.array([math.cos(110 * DEG), math.sin(110 * DEG)])
    assert g.signed_angle(r2, w2) == pytest.approx(20 * DEG)
    assert g.signed_angle(w2, r2) == pytest.approx(-20 * DEG)


def test_signed_angle_xy_scenario_left():
    # UAV at the origin flying 10 deg left of the LOS to an obstacle dead ahead: phi_s = +10 deg
    uav = np.zeros((1, 3))
    obs = np.array([[5000.0, 0.0, 0.0]])
    r = g.line_of_sight(uav, obs)[0, 0]
    vu = 56.0 * np.array([[math.cos(10 * DEG), math.sin(10 * DEG), 0.0]])
    w = g.relative_velocity(vu, np.zeros((1, 3)))[0, 0]
    r_p = g.project(r, g.plane_axes(w))
    w_p = g.project(w, g.plane_axes(w))
    assert g.signed_angle(r_p[g.PLANE_H], w_p[g.PLANE_H]) == pytest.approx(10 * DEG)
    # no vertical component: in XZ the angle is 0
    assert g.signed_angle(r_p[g.PLANE_V], w_p[g.PLANE_V]) == pytest.approx(0.0)


def test_signed_angle_xz_up_positive():
    r = np.array([4000.0, 0.0, 0.0])
    w_up = np.array([100.0, 0.0, 100.0 * math.tan(5 * DEG)])    # w along +x, tilted up 5 deg
    w_dn = np.array([100.0, 0.0, -100.0 * math.tan(5 * DEG)])
    for w, sign in ((w_up, 1.0), (w_dn, -1.0)):
        ax = g.plane_axes(w, "xz")
        r_v = g.project(r, ax)[g.PLANE_V]
        w_v = g.project(w, ax)[g.PLANE_V]
        assert g.signed_angle(r_v, w_v) == pytest.approx(sign * 5 * DEG)


def test_plane_axes_xz():
    ax = g.plane_axes(np.array([3.0, 4.0, 5.0]), "xz")
    assert ax.shape == (2, 2, 3)
    np.testing.assert_array_equal(ax[g.PLANE_H], [[1, 0, 0], [0, 1, 0]])
    np.testing.assert_array_equal(ax[g.PLANE_V], [[1, 0, 0], [0, 0, 1]])
    p = g.project(np.array([3.0, 4.0, 5.0]), ax)
    np.testing.assert_allclose(p, [[3.0, 4.0], [3.0, 5.0]])


def test_plane_axes_relvel():
    w = np.array([[3.0, 4.0, 2.0], [7.0, 0.0, -1.0], [0.0, 0.0, 5.0]])
    ax = g.plane_axes(w, "relvel")
    assert ax.shape == (2, 3, 2, 3)
    np.testing.assert_allclose(ax[g.PLANE_V, 0], [[0.6, 0.8, 0.0], [0.0, 0.0, 1.0]])
    # w along +x: coincides with XZ
    np.testing.assert_allclose(ax[g.PLANE_V, 1], [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    # purely vertical w: falls back to +x
    np.testing.assert_allclose(ax[g.PLANE_V, 2], [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(ax[g.PLANE_H, 0], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    p = g.project(w, ax)
    assert p.shape == (2, 3, 2)
    np.testing.assert_allclose(p[g.PLANE_V, 0], [5.0, 2.0])     # (|w_h|, w_z)
    np.testing.assert_allclose(p[g.PLANE_H, 0], [3.0, 4.0])
    # relvel with w rotated in heading: r along w_h and tilted up still gives "up" positive
    r = np.array([[0.6, 0.8, 0.0]] * 3) * 1000.0
    ang = g.signed_angle(g.project(r, ax)[g.PLANE_V, 0], p[g.PLANE_V, 0])
    assert ang == pytest.approx(math.atan2(2.0, 5.0))


def test_plane_axes_rejects_unknown_plane():
    with pytest.raises(ValueError, match="vertical_plane"):
        g.plane_axes(np.ones(3), "yz")


# ---------------------------------------------------------------- escape union (spec 5.5)

def _union(lo, hi, use=None):
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    use = np.ones(lo.shape, bool) if use is None else np.asarray(use, bool)
    s_l, s_r, n = g.escape_union(lo, hi, use)
    return float(s_l), float(s_r), int(n)


def test_escape_union_single():
    assert _union([-0.3], [0.5]) == pytest.approx((0.5, -0.3, 1))


def test_escape_union_overlapping_gives_outer_edges():
    assert _union([-0.3, 0.2], [0.4, 0.9]) == pytest.approx((0.9, -0.3, 2))
    assert _union([0.2, -0.3], [0.9, 0.4]) == pytest.approx((0.9, -0.3, 2))   # order-free
    assert _union([-0.3, -0.8], [0.4, -0.1]) == pytest.approx((0.4, -0.8, 2))


def test_escape_union_disjoint_keeps_component_with_zero():
    assert _union([-0.1, 0.3], [0.2, 0.6]) == pytest.approx((0.2, -0.1, 1))
    assert _union([-0.9, -0.1], [-0.5, 0.2]) == pytest.approx((0.2, -0.1, 1))


def test_escape_union_nested_gives_outer():
    assert _union([-0.5, -0.2], [0.5, 0.1]) == pytest.approx((0.5, -0.5, 2))
    assert _union([-0.2, -0.5], [0.1, 0.5]) == pytest.approx((0.5, -0.5, 2))


def test_escape_union_no_interval_contains_zero():
    assert _union([0.1, -0.7], [0.4, -0.2]) == (0.0, 0.0, 0)
    assert _union([0.0], [0.4]) == (0.0, 0.0, 0)     # w on the right tangent: outside the cone


def test_escape_union_unused_ignored():
    # the overlapping interval is ignored when not used
    assert _union([-0.3, 0.2], [0.4, 0.9], [True, False]) == pytest.approx((0.4, -0.3, 1))
    # the only interval containing 0 is unused
    assert _union([-0.3, 0.2], [0.4, 0.9], [False, True]) == (0.0, 0.0, 0)


def test_escape_union_chain_of_three():
    # needs K passes: (−0.2,0.3) -> (0.2,0.6) -> (0.5,0.9), listed in the worst order
    lo, hi = [0.5, 0.2, -0.2], [0.9, 0.6, 0.3]
    assert _union(lo, hi) == pytest.approx((0.9, -0.2, 3))
    # chain on the right side too, with a disjoint extra interval
    lo, hi = [-0.9, -0.5, -0.1, 0.5], [-0.4, -0.05, 0.2, 0.8]
    assert _union(lo, hi) == pytest.approx((0.2, -0.9, 3))


def test_escape_union_batched():
    lo = np.array([[-0.3, 0.2], [0.1, 0.3], [-0.1, 0.3]])
    hi = np.array([[0.4, 0.9], [0.2, 0.5], [0.2, 0.6]])
    s_l, s_r, n = g.escape_union(lo, hi, np.ones((3, 2), bool))
    np.testing.assert_allclose(s_l, [0.9, 0.0, 0.2])
    np.testing.assert_allclose(s_r, [-0.3, 0.0, -0.1])
    assert n.tolist() == [2, 0, 1]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-1.5, 1.5), st.floats(0.01, 1.0), st.booleans()),
                min_size=1, max_size=5))
def test_escape_union_property(items):
    lo = np.array([a for a, _, _ in items])
    hi = lo + np.array([b for _, b, _ in items])
    use = np.array([u for _, _, u in items])
    s_l, s_r, n = g.escape_union(lo, hi, use)
    assert s_l >= 0.0 >= s_r
    # the escape edges are outside every used interval (no used cone still contains them)
    for a, b, u in zip(lo, hi, use):
        if u:
            assert not (a < s_l < b)
            assert not (a < s_r < b)
    # every point strictly between the edges is blocked by some used interval
    if s_l > s_r:
        for x in np.linspace(s_r, s_l, 41)[1:-1]:
            assert any(u and a < x < b for a, b, u in zip(lo, hi, use))
    assert (n == 0) == (s_l == 0.0 and s_r == 0.0)


# ---------------------------------------------------------------- heading solver (spec 5.6)

def _w_dir(psi_star, vo, v_h):
    """Direction and multiplier of w = v_u(psi*) - v_o."""
    w = v_h * np.array([math.cos(psi_star), math.sin(psi_star)]) - np.asarray(vo)
    return math.atan2(w[1], w[0]), np.linalg.norm(w), w


@pytest.mark.parametrize("psi, sigma", [(0.0, 0.3), (0.0, -0.5), (1.0, 0.2), (-2.5, -1.0)])
def test_heading_static_obstacle_is_sigma(psi, sigma):
    # w = v_u for a static obstacle: rotating w by sigma is rotating the heading by sigma
    direction = psi + sigma
    psi_star, ok = g.heading_for_relative_velocity(direction, np.zeros(2), 56.0, psi)
    assert ok
    assert float(g.wrap_angle(psi_star - psi)) == pytest.approx(sigma, abs=1e-12)


@pytest.mark.parametrize("sigma", [0.01, 0.05, -0.05, 0.2, -0.4])
def test_heading_equal_speed_head_on(sigma):
    vo = np.array([-56.0, 0.0])
    # UAV heading 0: w = (112, 0) along +x; desired w direction rotated by sigma
    psi_star, ok = g.heading_for_relative_velocity(sigma, vo, 56.0, 0.0)
    assert ok
    ang, lam, w = _w_dir(float(psi_star), vo, 56.0)
    assert lam > 1.0
    # parallel to the desired direction with a positive multiplier
    assert np.dot(w, [math.cos(sigma), math.sin(sigma)]) == pytest.approx(lam, rel=1e-12)
    assert ang == pytest.approx(sigma, abs=1e-12)
    # equal speeds head-on: the heading turns twice the w-rotation (exactly 2 sigma here)
    assert float(psi_star) == pytest.approx(2.0 * sigma, abs=1e-12)


def test_heading_equal_speed_head_on_small_sigma_ratio():
    vo = np.array([-56.0, 0.0])
    psi_star, _ = g.heading_for_relative_velocity(1e-3, vo, 56.0, 0.0)
    assert float(psi_star) / 1e-3 == pytest.approx(2.0, rel=1e-6)


def test_heading_overtaking_sign_flip():
    # obstacle at 84 m/s overtaking from behind: w = (56 - 84, 0) = (-28, 0) points backwards
    vo = np.array([84.0, 0.0])
    sigma = 0.1                                   # rotate w LEFT (counter-clockwise)
    direction = math.pi + sigma
    psi_star, ok = g.heading_for_relative_velocity(direction, vo, 56.0, 0.0)
    assert ok
    psi_star = float(psi_star)
    assert psi_star < 0.0                         # ... which needs a RIGHT heading turn
    ang, lam, _w = _w_dir(psi_star, vo, 56.0)
    assert float(g.wrap_angle(ang - direction)) == pytest.approx(0.0, abs=1e-12)
    assert lam > 0
    # first order: d(theta_w)/d(psi) = w.v_u / |w|^2 = -28*56/784 = -2, so dpsi ~ -sigma/2
    assert psi_star == pytest.approx(-0.05031554, abs=1e-7)
    assert psi_star == pytest.approx(-sigma / 2, rel=0.02)


def test_heading_picks_root_nearest_current_heading():
    vo = np.array([84.0, 0.0])
    direction = math.pi + 0.1
    near0, _ = g.heading_for_relative_velocity(direction, vo, 56.0, 0.0)
    near_pi, ok = g.heading_for_relative_velocity(direction, vo, 56.0, 3.0)
    assert ok
    assert abs(float(near0)) < 0.1
    # the other root (v_u ~ (-56, ...)) is the one near psi = 3
    assert abs(float(g.wrap_angle(near_pi - math.pi))) < 0.3
    ang, _lam, _ = _w_dir(float(near_pi), vo, 56.0)
    assert float(g.wrap_angle(ang - direction)) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("direction, boundary", [
    (math.pi / 2, math.pi - math.asin(56 / 84)),
    (-math.pi / 2, -math.pi + math.asin(56 / 84)),
    (0.3, math.pi - math.asin(56 / 84)),
])
def test_heading_unreachable_fallback(direction, boundary):
    # obstacle faster than the UAV: reachable w directions form a cone of half-angle
    # asin(56/84) = 41.8 deg about -v_o (= pi here); the requested direction is outside it
    vo = np.array([84.0, 0.0])
    psi_star, ok = g.heading_for_relative_velocity(direction, vo, 56.0, 0.0)
    assert not ok
    ang, lam, _w = _w_dir(float(psi_star), vo, 56.0)
    assert float(g.wrap_angle(ang - boundary)) == pytest.approx(0.0, abs=1e-9)
    # tangent point of the reachable circle: |w| = |v_o| cos(half-angle)
    assert lam == pytest.approx(84.0 * math.cos(math.asin(56 / 84)), rel=1e-9)


def test_heading_equal_speed_unreachable_matches_obstacle():
    # |v_o| == v_h and w asked to point along v_o's direction away: match the obstacle velocity
    vo = np.array([-56.0, 0.0])
    psi_star, ok = g.heading_for_relative_velocity(math.pi, vo, 56.0, 0.0)
    assert not ok
    assert abs(float(g.wrap_angle(psi_star - math.pi))) < 1e-12


def test_heading_batched():
    direction = np.array([0.1, 0.3, math.pi + 0.1, math.pi / 2])
    vo = np.array([[0.0, 0.0], [-56.0, 0.0], [84.0, 0.0], [84.0, 0.0]])
    psi_star, ok = g.heading_for_relative_velocity(direction, vo, np.full(4, 56.0), np.zeros(4))
    assert ok.tolist() == [True, True, True, False]
    np.testing.assert_allclose(psi_star[:3], [0.1, 0.6, -0.05031554], atol=1e-7)


@settings(max_examples=80, deadline=None)
@given(st.floats(0.0, 55.0), st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi),
       st.floats(-math.pi, math.pi))
def test_heading_slower_obstacle_always_reachable(vo_speed, vo_dir, direction, psi):
    vo = vo_speed * np.array([math.cos(vo_dir), math.sin(vo_dir)])
    psi_star, ok = g.heading_for_relative_velocity(direction, vo, 56.0, psi)
    assert ok
    ang, lam, _ = _w_dir(float(psi_star), vo, 56.0)
    assert lam > 0.5
    assert abs(float(g.wrap_angle(ang - direction))) < 1e-7


def test_heading_change_names_an_obstacle_velocity_that_is_not_2d():
    """The compiled solver reads (vx, vy): a 3-D velocity used to be cut to its first two components silently."""
    with pytest.raises(ValueError, match=r"obs_vel_h must have shape \(\.\.\., 2\), got \(3,\)"):
        g.heading_change(1.0, 0.0, np.array([-56.0, 0.0, 1.0]), 56.0, 0.0)
    with pytest.raises(ValueError, match=r"obs_vel_h must have shape \(\.\.\., 2\), got \(\)"):
        g.heading_for_relative_velocity(0.0, 0.0, 56.0, 0.0)


def test_heading_change_broadcasts_like_its_arguments():
    """(...,) arguments broadcast together; each element is the scalar solve of its own arguments."""
    psi = np.linspace(-1.0, 1.0, 6).reshape(2, 3)
    vo = np.array([[-56.0, 10.0]])                                    # (1, 2): one obstacle for all
    d, ok = g.heading_change(np.cos(0.3), np.sin(0.3), vo, np.full((2, 1), 56.0), psi)
    assert d.shape == ok.shape == (2, 3) and ok.dtype == bool
    for i, j in np.ndindex(2, 3):
        d1, ok1 = g.heading_change(np.cos(0.3), np.sin(0.3), vo[0], 56.0, psi[i, j])
        assert d1.shape == () and d[i, j] == d1 and ok[i, j] == ok1


def test_escape_union_needs_an_interval_axis():
    with pytest.raises(ValueError, match=r"escape_union: lo, hi and use must have shape \(\.\.\., K\), got \(\)"):
        g.escape_union(-0.1, 0.1, True)
