"""The expert's detection geometry and the nominal guidance in compiled passes (issue 14): the passes against
NumPy writings of the equations they replaced (within 1e-12: NumPy's trigonometry and einsum may differ from
libm's in the last bit on other CPUs; decisions exactly), and the compiled paths against each other bit for bit."""

import numpy as np
import pytest

from uav_formation_env.batch_env import random_config
from uav_formation_env.cones import detection_geometry, relative_geometry
from uav_formation_env.dynamics import guidance_command, velocity, wrap_angle
from uav_formation_env.geometry import EPS, detection_angle, is_opening, is_threat, line_of_sight, norm
from uav_formation_env.guidance import (
    NominalGains,
    eq23_setpoints,
    nominal_angles,
    nominal_flight,
    nominal_guidance,
    nominal_setpoints,
)
from uav_formation_env.state import initial_state

TOL = dict(rtol=1e-12, atol=1e-12)
G_MAX, AHEAD = 0.35, 3000.0


def _reference(pos, psi, gam, goal, offsets, lead, gamma_max, lookahead, freeze_radius):
    """The nominal guidance in NumPy (spec 5.12), as guidance.nominal_angles computed it before its kernel:
    arrays (M, N, ...), lead (M,)."""
    def goal_angles(p, g, pp, gg):
        t = g - p
        a = np.arctan2(t[..., 1], t[..., 0])
        c = np.clip(np.arctan2(t[..., 2], np.hypot(t[..., 0], t[..., 1])), -gamma_max, gamma_max)
        if freeze_radius > 0:
            near = np.hypot(t[..., 0], t[..., 1]) < freeze_radius
            a, c = np.where(near, pp, a), np.where(near, gg, c)
        return a, c

    m, n = psi.shape
    if n == 1:
        return goal_angles(pos, goal, psi, gam)
    rows = np.arange(m)
    psi_g, gam_g = goal_angles(pos[rows, lead], goal[rows, lead], psi[rows, lead], gam[rows, lead])
    cl, sl = np.cos(psi[rows, lead])[:, None], np.sin(psi[rows, lead])[:, None]
    lp = pos[rows, lead][:, None]
    sx = lp[..., 0] + (cl * offsets[..., 0] - sl * offsets[..., 1]) + lookahead * cl
    sy = lp[..., 1] + (sl * offsets[..., 0] + cl * offsets[..., 1]) + lookahead * sl
    sz = lp[..., 2] + offsets[..., 2]
    psi_f = np.arctan2(sy - pos[..., 1], sx - pos[..., 0])
    gam_f = np.clip(np.arctan2(sz - pos[..., 2], lookahead), -gamma_max, gamma_max)
    follower = np.arange(n) != lead[:, None]
    return np.where(follower, psi_f, psi_g[:, None]), np.where(follower, gam_f, gam_g[:, None])


def _arrays(rng, m, n):
    """M rows of N UAVs; goals 100 m to 3 km away (some inside a 500 m freeze radius)."""
    pos = rng.normal(size=(m, n, 3)) * [2000.0, 2000.0, 100.0]
    goal = pos + rng.normal(size=(m, n, 3)) * rng.choice([100.0, 600.0, 3000.0], (m, n, 1))
    return (pos, rng.uniform(-4.0, 4.0, (m, n)), rng.uniform(-0.3, 0.3, (m, n)), goal,
            rng.normal(size=(m, n, 3)) * 300.0)


@pytest.mark.parametrize("n", [1, 2, 6])
@pytest.mark.parametrize("freeze_radius", [0.0, 500.0])
def test_nominal_angles_equal_the_numpy_guidance(n, freeze_radius):
    """nominal_angles (the compiled pass) gives the NumPy guidance's angles: a leader array, an int leader and
    extra leading axes; within 1e-12, the frozen UAVs exactly their current angles."""
    rng = np.random.default_rng(n)
    m = 300
    pos, psi, gam, goal, off = _arrays(rng, m, n)
    lead = rng.integers(0, n, m)
    want = _reference(pos, psi, gam, goal, off, lead, G_MAX, AHEAD, freeze_radius)
    got = nominal_angles(pos, psi, gam, goal, off, lead, G_MAX, AHEAD, freeze_radius)
    np.testing.assert_allclose(got, want, **TOL)
    near = (np.hypot(*(goal - pos)[..., :2].transpose(2, 0, 1)) < freeze_radius) & (np.arange(n) == lead[:, None])
    assert (near.sum() > 10) == (freeze_radius > 0)
    np.testing.assert_array_equal(got[0][near], psi[near])
    np.testing.assert_array_equal(got[1][near], gam[near])
    # an int leader and leading axes (3, 100): the same values as the index array of zeros
    zero = nominal_angles(pos.reshape(3, 100, n, 3), psi.reshape(3, 100, n), gam.reshape(3, 100, n),
                          goal.reshape(3, 100, n, 3), off.reshape(3, 100, n, 3), 0, G_MAX, AHEAD, freeze_radius)
    assert zero[0].shape == (3, 100, n)
    np.testing.assert_array_equal(np.reshape(zero, (2, m, n)),
                                  nominal_angles(pos, psi, gam, goal, off, np.zeros(m, int), G_MAX, AHEAD,
                                                 freeze_radius))


def test_nominal_angles_names_a_leader_out_of_range():
    """A leader index outside [0, N) is a ValueError naming lead (the kernel does not check bounds)."""
    pos, psi, gam, goal, off = _arrays(np.random.default_rng(0), 4, 3)
    with pytest.raises(ValueError, match=r"lead must be UAV indices in \[0, 3\), got 0 \.\. 3"):
        nominal_angles(pos, psi, gam, goal, off, np.array([0, 1, 2, 3]), G_MAX, AHEAD, 0.0)


def _state(rng, b, n, k, dead=True):
    """B envs of N UAVs and K obstacles; with ``dead`` the first UAVs of some envs gone (a later leader) and
    one env with none alive."""
    pos, psi, gam, goal, slots = _arrays(rng, b, n)
    obs = pos[:, :1] + rng.normal(size=(b, k, 3)) * [4000.0, 4000.0, 200.0]
    alive = np.ones((b, n), bool)
    if dead:
        alive[: b // 3] = np.arange(n) >= rng.integers(0, n, (b // 3, 1))    # the first 0 .. N-1 gone
        alive[-1] = False
    return initial_state(pos, psi, gam, rng.uniform(40.0, 70.0, (b, n)), obs, rng.normal(size=(b, k, 3)) * 40.0,
                         rng.random((b, k)) < 0.8, np.zeros((b, 3)), slots, uav_goal=goal, alive=alive)


@pytest.mark.parametrize("n", [1, 4])
def test_nominal_guidance_of_the_state_follows_the_first_alive_uav(n):
    """nominal_guidance: the leader is the first alive UAV (0 when none is), the followers' offsets from its
    slot; nominal_flight adds the velocities (Eq. 3) of those angles and of the state, bit for bit those of
    dynamics.velocity; nominal_setpoints is Eq. (23) of those angles, bit for bit eq23_setpoints'."""
    rng = np.random.default_rng(10 + n)
    cfg = random_config()
    s = _state(rng, 200, n, 3)
    lead = np.argmax(s.alive, axis=1)
    assert (lead > 0).any() or n == 1
    off = s.slots - s.slots[np.arange(200), lead][:, None]
    want = _reference(s.uav_pos, s.uav_psi, s.uav_gamma, s.uav_goal, off, lead, cfg.dynamics.gamma_max,
                      cfg.formation.lookahead, 500.0)
    psi_hat, gam_hat = nominal_guidance(s, cfg, 500.0)
    np.testing.assert_allclose((psi_hat, gam_hat), want, **TOL)
    f_psi, f_gam, vel_nom, vel = nominal_flight(s, cfg, 500.0)
    np.testing.assert_array_equal((f_psi, f_gam), (psi_hat, gam_hat))
    np.testing.assert_array_equal(vel_nom, velocity(s.uav_speed, psi_hat, gam_hat))
    np.testing.assert_array_equal(vel, velocity(s.uav_speed, s.uav_psi, s.uav_gamma))
    u = nominal_setpoints(s, cfg, 1.3, 0.7, 500.0)
    np.testing.assert_array_equal(u, eq23_setpoints(s, psi_hat, gam_hat, NominalGains(1.3, 0.7, 500.0), cfg))
    d = cfg.dynamics
    np.testing.assert_allclose(u[..., 0], s.uav_psi - 1.3 * d.tau_psi * wrap_angle(s.uav_psi - psi_hat), **TOL)
    np.testing.assert_allclose(u[..., 1], s.uav_gamma - 0.7 * d.tau_gamma * (s.uav_gamma - gam_hat), **TOL)
    with pytest.raises(ValueError, match="k_psi"):
        nominal_setpoints(s, cfg, 0.0, 0.7, 500.0)


def test_eq23_setpoints_broadcast_leading_axes_as_guidance_command():
    """eq23_setpoints of (S, B, N) desired angles: each slice the setpoints of guidance_command (Eq. 23)."""
    rng = np.random.default_rng(3)
    cfg = random_config()
    s = _state(rng, 20, 3, 2, dead=False)
    psi_hat, gam_hat = rng.uniform(-4.0, 4.0, (3, 20, 3)), rng.uniform(-0.3, 0.3, (3, 20, 3))
    u = eq23_setpoints(s, psi_hat, gam_hat, NominalGains(1.2, 0.8), cfg)
    assert u.shape == (3, 20, 3, 2)
    d = cfg.dynamics
    np.testing.assert_array_equal(u[..., 0], guidance_command(s.uav_psi, psi_hat, 1.2, d.tau_psi, wrap=True))
    np.testing.assert_array_equal(u[..., 1], guidance_command(s.uav_gamma, gam_hat, 0.8, d.tau_gamma))
    assert np.abs(u[..., 0] - s.uav_psi).max() <= 1.2 * d.tau_psi * np.pi + 1e-12   # the error is wrapped


def test_detection_geometry_equals_the_numpy_equations():
    """The one-pass geometry (Eq. 1, 8, 9) and its tests against the NumPy functions: r, w exactly (a
    subtraction), norms and angles within 1e-12, threat (|w| > EPS, Eq. 19-20) and opening (Def. 3.3) as
    is_threat / is_opening; the zero cases (a UAV on an obstacle, w = 0) too. relative_geometry is the same pass."""
    rng = np.random.default_rng(5)
    s = _state(rng, 150, 4, 5, dead=False)
    obs_pos, obs_vel = s.obs_pos.copy(), s.obs_vel.copy()
    obs_pos[0, 0] = s.uav_pos[0, 0]                                 # r = 0
    vel = velocity(s.uav_speed, s.uav_psi, s.uav_gamma)
    obs_vel[1, 2] = vel[1, 3]                                       # w = 0
    obs_pos[2, 1] = s.uav_pos[2, 1] + [2000.0, 0.0, 0.0]            # head-on, inside d_c, both closing and not
    obs_vel[2, 1] = vel[2, 1] + [-30.0, 0.0, 0.0]
    s = s.evolve(obs_pos=obs_pos, obs_vel=obs_vel)
    geo, threat, opening = detection_geometry(s, 2900.0)
    r = line_of_sight(s.uav_pos, s.obs_pos)
    w = vel[:, :, None] - s.obs_vel[:, None]
    np.testing.assert_array_equal(geo.r, r)
    np.testing.assert_array_equal(geo.w, w)
    np.testing.assert_array_equal(geo.vel, vel)
    np.testing.assert_allclose(geo.dist, norm(r), **TOL)
    np.testing.assert_allclose(geo.wn, norm(w), **TOL)
    cphi, phi = detection_angle(r, w)
    np.testing.assert_allclose(geo.cphi, cphi, **TOL)
    np.testing.assert_allclose(geo.phi, phi, **TOL)
    assert geo.dist[0, 0, 0] == 0.0 and geo.wn[1, 3, 2] == 0.0 and geo.cphi[0, 0, 0] == geo.cphi[1, 3, 2] == 0.0
    want = (norm(w) > EPS) & is_threat(cphi, norm(r), phi, 2900.0)
    np.testing.assert_array_equal(threat, want)
    np.testing.assert_array_equal(opening, is_opening(cphi))
    assert threat[2, 1, 1] and not threat[1, 3, 2] and 50 < threat.sum() < threat.size and opening.sum() > 500
    plain = relative_geometry(s)
    for f in ("r", "w", "vel", "dist", "wn", "cphi", "phi"):
        np.testing.assert_array_equal(getattr(plain, f), getattr(geo, f))


def test_lean_detection_geometry_holds_the_full_values_on_the_valid_cells():
    """The expert's lean pass: threat on the valid cells (real slot, alive UAV) as the full pass, False on the
    others; phi where that test reads it (valid, |w| > EPS, closing) bit for bit, NaN on the others; every other
    output on every cell of an alive UAV, NaN / False on the others; and relative_geometry's lean pass the same
    geometry, of the UAVs it is given."""
    rng = np.random.default_rng(8)
    s = _state(rng, 120, 4, 6)
    full, threat, opening = detection_geometry(s, 2900.0)
    geo, l_threat, l_opening = detection_geometry(s, 2900.0, lean=True)
    valid = s.obs_mask[:, None, :] & s.alive[:, :, None]
    assert 0 < valid.sum() < valid.size and threat[~valid].any()    # the full pass has threats off the valid cells
    read = valid & (full.wn > EPS) & (full.cphi >= 0.0)
    assert 0 < read.sum() < valid.sum()
    np.testing.assert_array_equal(geo.phi[read], full.phi[read])
    assert np.isnan(geo.phi[~read]).all()
    np.testing.assert_array_equal(l_threat, threat & valid)
    alive = s.alive
    assert 0 < alive.sum() < alive.size
    np.testing.assert_array_equal(l_opening[alive], opening[alive])
    assert not l_opening[~alive].any()
    for f in ("r", "w", "dist", "wn", "cphi"):
        np.testing.assert_array_equal(getattr(geo, f)[alive], getattr(full, f)[alive])
        assert np.isnan(getattr(geo, f)[~alive]).all()
    np.testing.assert_array_equal(geo.vel, full.vel)
    lean = relative_geometry(s, lean=True)      # the observation's pass: the same geometry without the tests
    for f in ("r", "w", "vel", "dist", "wn", "cphi", "phi"):
        np.testing.assert_array_equal(getattr(lean, f), getattr(geo, f))
    every = relative_geometry(s, lean=True, uavs=np.ones_like(alive))   # the UAVs observed: here every slot
    for f in ("r", "w", "dist", "wn", "cphi"):
        np.testing.assert_array_equal(getattr(every, f), getattr(full, f))
