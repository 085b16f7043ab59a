"""Dynamics Eq. (3)-(6), attitude loop Eq. (4), guidance Eq. (23) and the batched core."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from uav_formation_env import FormationSim, initial_state, make_scenario
from uav_formation_env import dynamics as dyn
from uav_formation_env.core import separations
from uav_formation_env.state import HISTORY_FIELDS

DEG = math.pi / 180.0
R_LIM, Q_LIM = 10 * DEG, 5 * DEG


# ---------------------------------------------------------------- Eq. 3, 5, 6

def test_velocity_hand_values():
    v = dyn.velocity(56.0, 0.0, 0.0)
    np.testing.assert_allclose(v, [56.0, 0.0, 0.0], atol=1e-12)
    v = dyn.velocity(56.0, math.pi / 2, 0.0)                # psi = 90 deg: +y (left / north)
    np.testing.assert_allclose(v, [0.0, 56.0, 0.0], atol=1e-12)
    v = dyn.velocity(100.0, 0.0, 30 * DEG)                  # gamma > 0 climbs
    np.testing.assert_allclose(v, [100 * math.sqrt(3) / 2, 0.0, 50.0], atol=1e-12)
    v = dyn.velocity(10.0, math.pi / 4, -math.pi / 6)
    c = 10.0 * math.cos(math.pi / 6)
    np.testing.assert_allclose(v, [c / math.sqrt(2), c / math.sqrt(2), -5.0], atol=1e-12)


@given(st.floats(1.0, 300.0), st.floats(-4.0, 4.0), st.floats(-1.5, 1.5))
def test_velocity_norm_and_components(speed, psi, gamma):
    v = dyn.velocity(speed, psi, gamma)
    assert np.linalg.norm(v) == pytest.approx(speed, rel=1e-12)
    # Eq. 5-6: horizontal part v cos(gamma), vertical part v sin(gamma)
    assert np.hypot(v[0], v[1]) == pytest.approx(speed * math.cos(gamma), rel=1e-9, abs=1e-9)
    assert v[2] == pytest.approx(speed * math.sin(gamma), rel=1e-12, abs=1e-12)


def test_velocity_batched_shape():
    v = dyn.velocity(np.full((4, 3), 56.0), np.zeros((4, 3)), np.zeros((4, 3)))
    assert v.shape == (4, 3, 3)


# ---------------------------------------------------------------- Eq. 4 attitude rates

def test_attitude_rates_linear_region():
    psi_dot, gam_dot = dyn.attitude_rates(0.1, 0.02, 0.0, 0.0, 0.5, 0.5, 1.0, 1.0)
    assert psi_dot == pytest.approx(0.2)
    assert gam_dot == pytest.approx(0.04)
    psi_dot, gam_dot = dyn.attitude_rates(1.0, -0.3, 1.2, -0.1, 2.0, 4.0, 10.0, 10.0)
    assert psi_dot == pytest.approx(-0.1)
    assert gam_dot == pytest.approx(-0.05)


def test_attitude_rates_saturation():
    psi_dot, gam_dot = dyn.attitude_rates(1.0, 0.5, 0.0, 0.0, 0.5, 0.5, R_LIM, Q_LIM)
    assert psi_dot == pytest.approx(R_LIM)
    assert gam_dot == pytest.approx(Q_LIM)
    psi_dot, gam_dot = dyn.attitude_rates(-1.0, -0.5, 0.0, 0.0, 0.5, 0.5, R_LIM, Q_LIM)
    assert psi_dot == pytest.approx(-R_LIM)
    assert gam_dot == pytest.approx(-Q_LIM)


def test_attitude_rates_heading_error_wrapped():
    # u_psi - psi = 350 deg is a -10 deg error: turn right, not left
    psi_dot, _ = dyn.attitude_rates(350 * DEG, 0.0, 0.0, 0.0, 0.5, 0.5, 1.0, 1.0)
    assert psi_dot == pytest.approx(-20 * DEG)            # -10 deg / 0.5 s
    psi_dot, _ = dyn.attitude_rates(175 * DEG, 0.0, -175 * DEG, 0.0, 0.5, 0.5, R_LIM, Q_LIM)
    assert psi_dot == pytest.approx(-R_LIM)               # error -10 deg, saturated right turn
    psi_dot, _ = dyn.attitude_rates(-175 * DEG, 0.0, 175 * DEG, 0.0, 1.0, 1.0, 1.0, 1.0)
    assert psi_dot == pytest.approx(10 * DEG)
    # the flight-path error is not wrapped (it is not periodic)
    _, gam_dot = dyn.attitude_rates(0.0, 350 * DEG, 0.0, 0.0, 1.0, 1.0, 100.0, 100.0)
    assert gam_dot == pytest.approx(350 * DEG)


# ---------------------------------------------------------------- Euler step

def test_euler_step_hand_values():
    pos = np.array([10.0, -5.0, 100.0])
    pos2, psi2, gam2, gam_rate = dyn.euler_step(pos, math.pi / 2, 0.0, 56.0, 0.1, 0.05, 0.5,
                                                30 * DEG)
    np.testing.assert_allclose(pos2, [10.0, 23.0, 100.0], atol=1e-12)  # velocity at the OLD state
    assert psi2 == pytest.approx(math.pi / 2 + 0.05)
    assert gam2 == pytest.approx(0.025)
    assert gam_rate == pytest.approx(0.05)


def test_euler_step_wraps_heading():
    _, psi2, _, _ = dyn.euler_step(np.zeros(3), math.pi - 0.001, 0.0, 56.0, 0.1, 0.0, 0.05, 0.5)
    assert psi2 == pytest.approx(-math.pi + 0.004)


def test_euler_step_clips_gamma_and_reports_realised_rate():
    gmax = 30 * DEG
    _, _, gam2, rate = dyn.euler_step(np.zeros(3), 0.0, gmax - 0.001, 56.0, 0.0, Q_LIM, 0.05, gmax)
    assert gam2 == pytest.approx(gmax)
    assert rate == pytest.approx(0.001 / 0.05)            # less than the commanded q_lim
    _, _, gam2, rate = dyn.euler_step(np.zeros(3), 0.0, -gmax, 56.0, 0.0, -Q_LIM, 0.05, gmax)
    assert gam2 == pytest.approx(-gmax)
    assert rate == pytest.approx(0.0)


# ---------------------------------------------------------------- Eq. 23 guidance

def test_guidance_command_k_tau_one_gives_setpoint():
    assert dyn.guidance_command(0.3, 1.1, 2.0, 0.5) == pytest.approx(1.1)
    assert dyn.guidance_command(-0.2, 0.4, 1.0, 1.0, wrap=True) == pytest.approx(0.4)
    # across the +-pi seam the command equals x_hat modulo 2 pi and lies on the short side
    u = dyn.guidance_command(3.1, -3.1, 1.0, 1.0, wrap=True)
    assert u == pytest.approx(2 * math.pi - 3.1)
    assert float(dyn.wrap_angle(u - (-3.1))) == pytest.approx(0.0, abs=1e-12)


def test_guidance_command_general_gain():
    # u = x - k tau (x - x_hat)
    assert dyn.guidance_command(1.0, 0.0, 1.0, 0.5) == pytest.approx(0.5)
    assert dyn.guidance_command(0.0, 0.2, 1.0, 0.25) == pytest.approx(0.05)
    # without wrap the raw difference is used
    assert dyn.guidance_command(3.1, -3.1, 1.0, 0.5) == pytest.approx(0.0)
    assert dyn.guidance_command(3.1, -3.1, 1.0, 0.5, wrap=True) == pytest.approx(
        3.1 + 0.5 * (2 * math.pi - 6.2))


def test_guidance_closed_loop_is_first_order():
    # Eq. 4 with Eq. 23 and no saturation: psi_dot = k (psi_hat - psi)
    k, tau = 1.0, 0.5
    psi, psi_hat = 0.2, 0.25
    u = dyn.guidance_command(psi, psi_hat, k, tau, wrap=True)
    psi_dot, _ = dyn.attitude_rates(u, 0.0, psi, 0.0, tau, tau, 10.0, 10.0)
    assert psi_dot == pytest.approx(k * (psi_hat - psi))


# ---------------------------------------------------------------- FormationSim properties

def _random_state(rng, b, n=3, k=2, delay_steps=0):
    return initial_state(
        uav_pos=rng.uniform(-5000, 5000, (b, n, 3)), uav_psi=rng.uniform(-math.pi, math.pi, (b, n)),
        uav_gamma=rng.uniform(-0.5, 0.5, (b, n)), uav_speed=rng.uniform(30, 90, (b, n)),
        obs_pos=rng.uniform(-9000, 9000, (b, k, 3)), obs_vel=rng.uniform(-80, 80, (b, k, 3)),
        obs_mask=rng.random((b, k)) < 0.7, goal=rng.uniform(0, 3e4, (b, 3)),
        slots=rng.uniform(-2000, 2000, (b, n, 3)), delay_steps=delay_steps)


def _arrays(state):
    return {name: np.array(a, copy=True) for name, a in state.arrays().items()}


def _row(state, i):
    return state.take(slice(i, i + 1))


SIM = FormationSim(make_scenario("paper_iv_b"))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1),
       cmd=hnp.arrays(np.float64, (4, 3, 2), elements=st.floats(-50.0, 50.0)))
def test_realised_rates_within_limits(seed, cmd):
    state = _random_state(np.random.default_rng(seed), 4)
    tr = SIM.step(state, cmd)
    s = tr.state
    assert np.all(np.abs(s.psi_rate) <= R_LIM + 1e-12)
    assert np.all(np.abs(s.gamma_rate) <= Q_LIM + 1e-12)
    # the state change agrees with the reported rates
    dpsi = dyn.wrap_angle(s.uav_psi - state.uav_psi) / 0.05
    assert np.all(np.abs(dpsi) <= R_LIM + 1e-9)
    np.testing.assert_allclose((s.uav_gamma - state.uav_gamma) / 0.05, s.gamma_rate, atol=1e-9)
    assert np.all(np.abs(s.uav_gamma) <= 30 * DEG + 1e-12)


def test_rates_saturate_for_large_commands():
    state = SIM.reset(2)
    cmd = np.zeros((2, 3, 2))
    cmd[0, :, 0] = 1.0        # 57 deg left: far beyond what 0.05 s at 10 deg/s gives
    cmd[1, :, 0] = -1.0
    cmd[0, :, 1] = 0.5
    cmd[1, :, 1] = -0.5
    s = SIM.step(state, cmd).state
    np.testing.assert_allclose(s.psi_rate[0], R_LIM)
    np.testing.assert_allclose(s.psi_rate[1], -R_LIM)
    np.testing.assert_allclose(s.gamma_rate[0], Q_LIM, rtol=1e-9)
    np.testing.assert_allclose(s.gamma_rate[1], -Q_LIM, rtol=1e-9)
    np.testing.assert_allclose(s.uav_psi[0], R_LIM * 0.05)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), b=st.integers(2, 5), delay=st.sampled_from([0, 3]))
def test_batched_step_equals_single_steps(seed, b, delay):
    rng = np.random.default_rng(seed)
    state = _random_state(rng, b, delay_steps=delay)
    for _ in range(4):            # several steps so the delay buffer is exercised too
        cmd = rng.uniform(-4, 4, (b, 3, 2))
        batched = SIM.step(state, cmd)
        for i in range(b):
            single = SIM.step(_row(state, i), cmd[i:i + 1])
            single_arrays = single.state.arrays()
            for name, a in batched.state.arrays().items():
                np.testing.assert_array_equal(a[i:i + 1], single_arrays[name], err_msg=name)
            np.testing.assert_array_equal(batched.d_obs[i:i + 1], single.d_obs)
            np.testing.assert_array_equal(batched.d_uav[i:i + 1], single.d_uav)
        state = batched.state


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), delay=st.sampled_from([0, 2]))
def test_step_does_not_mutate_input(seed, delay):
    rng = np.random.default_rng(seed)
    state = _random_state(rng, 3, delay_steps=delay)
    state = SIM.step(state, rng.uniform(-1, 1, (3, 3, 2))).state
    before = _arrays(state)
    cmd = rng.uniform(-4, 4, (3, 3, 2))
    cmd_before = cmd.copy()
    nxt = SIM.step(state, cmd).state
    after = state.arrays()
    for name, arr in before.items():
        np.testing.assert_array_equal(after[name], arr, err_msg=name)
    np.testing.assert_array_equal(cmd, cmd_before)
    # and the step really moved something
    assert not np.array_equal(nxt.uav_pos, state.uav_pos)
    assert (nxt.t == state.t + 1).all()


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), delay=st.sampled_from([0, 3]), turn=st.booleans())
def test_frozen_envs_keep_their_state_and_the_others_step_as_alone(seed, delay, turn):
    """``moving``: a frozen env keeps every field (t, rates, obstacles, delay buffer) as it was; a moving env
    steps exactly as in a step of every env; the separations are those of the new state."""
    rng = np.random.default_rng(seed)
    b = 4
    state = _random_state(rng, b, delay_steps=delay)
    obs_turn = rng.uniform(-0.05, 0.05, (b, state.n_obstacles)) if turn else None
    for _ in range(2):  # rates and delay buffer of a real step, not the initial zeros
        state = SIM.step(state, rng.uniform(-4, 4, (b, 3, 2)), obs_turn).state
    moving = np.array([True, False, True, False])
    cmd = rng.uniform(-4, 4, (b, 3, 2))
    part, full = SIM.step(state, cmd, obs_turn, moving=moving), SIM.step(state, cmd, obs_turn)
    got, stepped, kept = part.state.arrays(), full.state.arrays(), state.arrays()
    assert got.keys() == kept.keys()
    for name, a in got.items():
        np.testing.assert_array_equal(a[moving], stepped[name][moving], err_msg=name)
        np.testing.assert_array_equal(a[~moving], kept[name][~moving], err_msg=name)
    np.testing.assert_array_equal(part.d_obs[moving], full.d_obs[moving])
    np.testing.assert_array_equal(part.d_obs[~moving], separations(state)[0][~moving])
    np.testing.assert_array_equal(part.d_uav[~moving], separations(state)[1][~moving])
    assert not np.array_equal(got["uav_pos"][moving], kept["uav_pos"][moving])  # the moving envs did move


def test_step_rejects_a_bad_moving_mask():
    state = SIM.reset(2)
    for bad in (np.ones(3, bool), np.ones(2), [True, False]):
        with pytest.raises(ValueError, match=r"moving must be None or a bool array of shape \(2,\)"):
            SIM.step(state, np.zeros((2, 3, 2)), moving=bad)


def test_step_separations():
    state = SIM.reset(1)
    tr = SIM.step(state, np.zeros((1, 3, 2)))
    # paper_iv_b: UAV 1 flies +x at 56 m/s; obstacle 1 at (14000, 1200) moves at (-56, 0)
    p_u = np.array([56 * 0.05, 0.0, 0.0])
    p_o = np.array([14000 - 56 * 0.05, 1200.0, 0.0])
    assert tr.d_obs[0, 0, 0] == pytest.approx(np.linalg.norm(p_o - p_u))
    assert np.isinf(np.diagonal(tr.d_uav[0])).all()
    assert tr.d_uav[0, 0, 1] == pytest.approx(1800.0, abs=1e-6)


def test_step_rejects_bad_commands():
    state = SIM.reset(2)
    with pytest.raises(ValueError, match="shape"):
        SIM.step(state, np.zeros((2, 3)))
    bad = np.zeros((2, 3, 2))
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        SIM.step(state, bad)



def test_step_rejects_bad_obstacle_turn_rates():
    """``step`` keeps its checks of ``obs_turn`` (``advance`` is the unchecked path)."""
    state, cmd = SIM.reset(2), np.zeros((2, 3, 2))
    k = state.n_obstacles
    for bad in (np.zeros((2, k + 1)), np.full((2, k), np.nan), np.zeros(2)):
        with pytest.raises(ValueError, match=rf"obs_turn must be None or a finite array of shape \(2, {k}\)"):
            SIM.step(state, cmd, bad)
    zero_turn = SIM.step(state, cmd, np.zeros((2, k))).state
    np.testing.assert_array_equal(zero_turn.uav_pos, SIM.step(state, cmd).state.uav_pos)

# ---------------------------------------------------------------- delay buffer (spec 5.13)

def test_delay_buffer_indexing():
    cfg = make_scenario("paper_delay_1_5")
    assert cfg.delay_steps == 30
    sim = FormationSim(cfg)
    state = sim.reset(2)
    assert state.delay_steps == 30
    history = [state]
    rng = np.random.default_rng(0)
    for s in range(1, 75):
        cmd = np.stack([rng.uniform(-2, 2, (2, 3)), rng.uniform(-0.3, 0.3, (2, 3))], axis=-1)
        state = sim.step(state, cmd).state
        history.append(state)
        d = sim.observed(state)
        ref = history[max(s - 30, 0)]
        assert (d.t == max(s - 30, 0)).all()
        for f in HISTORY_FIELDS:
            np.testing.assert_array_equal(getattr(d, f), getattr(ref, f), err_msg=f"{f} s={s}")
        # constant fields are passed through
        np.testing.assert_array_equal(d.obs_vel, state.obs_vel)
    # the delayed state really lags: after 74 steps it is not the current one
    assert not np.array_equal(sim.observed(state).uav_pos, state.uav_pos)
    assert not np.array_equal(history[43].uav_pos, history[44].uav_pos)


def test_no_delay_observed_is_current():
    sim = FormationSim(make_scenario("paper_left_back"))
    state = sim.reset(1)
    state = sim.step(state, np.zeros((1, 3, 2))).state
    assert sim.observed(state) is state


def test_compiled_step_is_the_equation_functions_composed():
    """FormationSim.step (one compiled pass) equals attitude_rates, euler_step and separations
    called on the arrays, bit for bit: UAVs not alive stay put with zero rates, padded obstacles
    and the diagonal are inf, obstacles move at constant velocity."""
    rng = np.random.default_rng(0)
    b, n, k = 5, 4, 3
    d = SIM.config.dynamics
    alive = rng.random((b, n)) < 0.7
    mask = rng.random((b, k)) < 0.7
    state = initial_state(rng.normal(0, 3000, (b, n, 3)), rng.uniform(-np.pi, np.pi, (b, n)),
                          rng.uniform(-d.gamma_max, d.gamma_max, (b, n)), np.full((b, n), d.speed),
                          rng.normal(0, 3000, (b, k, 3)), rng.normal(0, 50, (b, k, 3)), mask,
                          np.zeros((b, 3)), rng.normal(0, 500, (b, n, 3)), alive=alive)
    u = np.stack([rng.uniform(-4, 4, (b, n)), rng.uniform(-0.5, 0.5, (b, n))], -1)
    tr = SIM.step(state, u)
    psi_dot, gam_dot = dyn.attitude_rates(u[..., 0], u[..., 1], state.uav_psi, state.uav_gamma,
                                          d.tau_psi, d.tau_gamma, d.r_lim, d.q_lim)
    pos, psi, gam, gam_rate = dyn.euler_step(state.uav_pos, state.uav_psi, state.uav_gamma, state.uav_speed,
                                             psi_dot, gam_dot, d.dt, d.gamma_max)
    s = tr.state
    np.testing.assert_array_equal(s.uav_pos, np.where(alive[..., None], pos, state.uav_pos))
    np.testing.assert_array_equal(s.uav_psi, np.where(alive, psi, state.uav_psi))
    np.testing.assert_array_equal(s.uav_gamma, np.where(alive, gam, state.uav_gamma))
    np.testing.assert_array_equal(s.psi_rate, np.where(alive, psi_dot, 0.0))
    np.testing.assert_array_equal(s.gamma_rate, np.where(alive, gam_rate, 0.0))
    np.testing.assert_array_equal(s.obs_pos, state.obs_pos + state.obs_vel * d.dt)
    d_obs = np.linalg.norm(s.obs_pos[:, None] - s.uav_pos[:, :, None], axis=-1)
    seen = alive[:, :, None] & mask[:, None, :]
    np.testing.assert_allclose(tr.d_obs[seen], d_obs[seen], rtol=1e-14)
    assert np.isinf(tr.d_obs[~seen]).all()
    pair = alive[:, :, None] & alive[:, None, :] & ~np.eye(n, dtype=bool)
    d_uav = np.linalg.norm(s.uav_pos[:, None] - s.uav_pos[:, :, None], axis=-1)
    np.testing.assert_allclose(tr.d_uav[pair], d_uav[pair], rtol=1e-14)
    assert np.isinf(tr.d_uav[~pair]).all()
    np.testing.assert_array_equal(tr.d_uav, tr.d_uav.transpose(0, 2, 1))  # one distance a pair, both ways


def test_equation_functions_broadcast_like_numpy():
    """The compiled ufuncs take scalars, ints, float32 and any broadcastable shapes."""
    psi_dot, gam_dot = dyn.attitude_rates(np.zeros((2, 1)), 0.0, np.full((1, 3), 0.1), np.zeros(3), 0.5, 0.5, 1, 1)
    assert psi_dot.shape == (2, 3) and gam_dot.shape == (3,) and psi_dot.dtype == np.float64
    np.testing.assert_allclose(psi_dot, -0.2)
    pos, psi, gam, rate = dyn.euler_step(np.zeros((2, 4, 3)), np.float32(0.0), 0, 56, 0.1, 0.0, 0.05, 0.5)
    assert pos.shape == (2, 4, 3) and psi.shape == gam.shape == rate.shape == (2, 4)
    np.testing.assert_allclose(pos[..., 0], 56 * 0.05)
    assert dyn.velocity(56, 0, 0).shape == (3,) and dyn.velocity(np.ones((2, 1)), np.zeros(3), 0.0).shape == (2, 3, 3)
    v = dyn.wrap_angle(7)
    assert isinstance(v, float) and v == pytest.approx(7 - 2 * math.pi)
    assert dyn.wrap_angle(np.float32(4.0)).dtype == np.float64
    with np.errstate(invalid="ignore"):  # the compiled ufunc reports the NaN comparison
        assert np.isnan(dyn.wrap_angle(np.nan))


def test_physics_step_takes_named_tuples_or_plain_tuples():
    """The NamedTuple entry point and the plain-tuple kernel behind it write the same step."""
    rng = np.random.default_rng(1)
    b, n, k = 3, 2, 2
    d = SIM.config.dynamics
    uav = dyn.UavArrays(rng.normal(0, 1000, (b, n, 3)), rng.uniform(-3, 3, (b, n)), rng.uniform(-0.1, 0.1, (b, n)),
                        np.full((b, n), 56.0), np.array([[True, False]] * b), rng.uniform(-0.05, 0.05, (b, n)),
                        rng.uniform(-0.05, 0.05, (b, n)))
    obs = dyn.ObstacleArrays(rng.normal(0, 1000, (b, k, 3)), rng.normal(0, 30, (b, k, 3)), np.ones((b, k), bool),
                             np.broadcast_to(np.array([[0.0, 0.05]]), (b, k)))  # as the core passes it
    params = dyn.StepParams(d.tau_psi, d.tau_gamma, d.r_lim, d.q_lim, d.dt, d.gamma_max)
    u = rng.uniform(-1, 1, (b, n, 2))

    def fresh():
        return dyn.StepOutput(*(np.empty(shape) for shape in ((b, n, 3), (b, n), (b, n), (b, n), (b, n), (b, k, 3),
                                                              (b, k, 3), (b, n, k), (b, n, n))))

    named, plain = fresh(), fresh()
    moving = np.ones(b, bool)
    dyn.physics_step(u, uav, obs, params, moving, named)
    dyn._physics_step(u, tuple(uav), tuple(obs), tuple(params), moving, tuple(plain), dyn._NO_ANCHOR)
    for field, x, y in zip(dyn.StepOutput._fields, named, plain):
        np.testing.assert_array_equal(x, y, err_msg=field)
    # the rate mode's anchor: its setpoints written into u by the same pass, the step as from rate_setpoints' u
    acts, scale = np.clip(rng.uniform(-1.5, 1.5, (b, n, 2)), -1.0, 1.0), np.array([0.4, 0.2])
    seen = rng.uniform(-3, 3, (b, n)), rng.uniform(-0.2, 0.2, (b, n))
    want_u, anchored, given = dyn.rate_setpoints(*seen, acts, scale), fresh(), fresh()
    dyn.physics_step(want_u, uav, obs, params, moving, given)
    written = np.full((b, n, 2), np.nan)
    dyn.physics_step(written, uav, obs, params, moving, anchored, dyn.RateAnchor(*seen, acts, scale))
    np.testing.assert_array_equal(written, want_u)
    for field, x, y in zip(dyn.StepOutput._fields, anchored, given):
        np.testing.assert_array_equal(x, y, err_msg=field)
    with pytest.raises(ValueError, match=r"physics_step: anchor psi, gamma \(3, 2\), actions \(3, 2, 2\)"):
        dyn.physics_step(written, uav, obs, params, moving, anchored, dyn.RateAnchor(*seen, acts[:, :1], scale))
    np.testing.assert_array_equal(named.pos[:, 1], uav.pos[:, 1])      # not alive: stays, rates 0
    assert (named.psi_rate[:, 1] == 0).all() and (named.gamma_rate[:, 1] == 0).all()
    np.testing.assert_array_equal(named.obs_vel[:, 0], obs.vel[:, 0])  # turn rate 0: constant velocity
    speed = np.linalg.norm(named.obs_vel[:, 1, :2], axis=-1)           # turning: horizontal speed kept
    np.testing.assert_allclose(speed, np.linalg.norm(obs.vel[:, 1, :2], axis=-1), rtol=1e-14)


def test_compiled_passes_refuse_inconsistent_shapes():
    """The kernels index without bounds checks, so shapes are checked before them."""
    with pytest.raises(ValueError, match=r"pos must have shape \(\.\.\., 3\)"):
        dyn.euler_step(np.zeros((2, 4)), 0.0, 0.0, 56.0, 0.1, 0.1, 0.05, 0.5)
    state = SIM.reset(2)
    bad = state.evolve(obs_mask=np.ones((2, state.n_obstacles + 3), bool))
    with pytest.raises(ValueError, match="WorldState.obs_pos must have shape"):
        separations(bad)
    with pytest.raises(ValueError, match="WorldState.slots must have shape"):
        SIM.step(state.evolve(slots=np.zeros((2, 2, 3))), np.zeros((2, 3, 2)))
