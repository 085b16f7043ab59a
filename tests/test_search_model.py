"""The search's forward model (baselines/search_model.py) is the core's Eq. (3)-(4) and nominal guidance."""

import numpy as np
import pytest
from policy_helpers import env_of, single

from baselines.search import SearchConfig
from baselines.search_model import forward_model
from uav_formation_env import ScenarioConfig
from uav_formation_env.dynamics import coarse_step, flight_path_rate, heading_rate, velocity, wrap_angle
from uav_formation_env.formation import slot_offsets
from uav_formation_env.guidance import nominal_angles, nominal_guidance


def _model(sc):
    """The forward model of one env of ``sc`` with nothing detected (horizon horizon_min + pad clipped)."""
    env = env_of([sc])
    ws, cfg = env.world_state, SearchConfig()
    psi_nom, gam_nom = nominal_guidance(ws, env.config, 0.0)
    det = np.zeros((1, ws.n_obstacles), bool)
    return forward_model(ws, np.arange(1), det, psi_nom, gam_nom, env.config, cfg)[0], env.config, cfg


def test_model_flies_a_held_target_by_the_cores_eq4_with_a_mid_step_velocity_step():
    """One UAV holding a turn of 150 deg left and a climb: every step turns by plan_dt * heading_rate
    (tau = plan_dt, saturated at r_lim plan_dt until the target, no overshoot), climbs by
    flight_path_rate under the gamma_max clip, and moves plan_dt * velocity(...) along the mid-step
    angles; the same recursion on the core's functions gives the same positions."""
    model, config, cfg = _model(single([[9e5, 9e5, 0.0]], goal=(9e5, 0.0, 0.0)))
    dyn, dt = config.dynamics, cfg.plan_dt
    t_psi, t_gam = np.radians(150.0), dyn.gamma_max + 0.2          # beyond gamma_max: the clip must hold it
    tpsi, tgam, hold = (np.full((1, 1, 1), v) for v in (t_psi, t_gam, np.inf))
    s = model.s
    pos, psi, gam, v = s.uav_pos[0, 0].copy(), s.uav_psi[0, 0], s.uav_gamma[0, 0], s.uav_speed[0, 0]
    turns, steps = [], 0
    path, flying = model.trajectories(tpsi, tgam, hold)
    for k in range(1, path.shape[1] + 1):
        (x, y, z), here = path[0, k - 1, 0, 0], flying[0, k - 1, 0, 0]
        d_psi = dt * heading_rate(t_psi, psi, dt, dyn.r_lim)
        new_gam = np.clip(gam + dt * flight_path_rate(t_gam, gam, dt, dyn.q_lim), -dyn.gamma_max, dyn.gamma_max)
        pos = pos + dt * velocity(v, psi + 0.5 * d_psi, 0.5 * (gam + new_gam))
        psi, gam = wrap_angle(psi + d_psi), new_gam
        turns.append(d_psi)
        np.testing.assert_allclose([x, y, z], pos, rtol=0, atol=1e-9)
        assert here
        steps = k
    assert steps == round(model.horizon[0] / dt)
    turns = np.array(turns)
    r_max = dyn.r_lim * dt
    n_sat = int(np.floor(np.radians(150.0) / r_max))
    np.testing.assert_allclose(turns[:n_sat], r_max)                       # saturated at the rate limit
    np.testing.assert_allclose(turns.sum(), np.radians(150.0))              # then exactly to the target
    assert np.all(turns[n_sat + 1:] == 0.0)
    assert np.isclose(gam, dyn.gamma_max)


def test_model_follower_flies_the_nominal_guidance_after_its_hold():
    """A 3-UAV triangle, nothing held (hold 0): the first step of every UAV turns toward
    nominal_angles of the start state (the leader to its goal, the followers to their slots'
    lookahead points), by plan_dt * heading_rate; the followers' targets differ from the leader's."""
    slots = slot_offsets("triangle", 3, 1800.0)
    sc = ScenarioConfig(name="tri", uav_pos=slots + [[0.0, 0.0, 0.0], [300.0, -900.0, 50.0], [-200.0, 700.0, 0.0]],
                        uav_psi=np.array([0.3, -0.4, 1.0]), uav_gamma=np.zeros(3),
                        obs_pos=np.array([[9e5, 9e5, 0.0]]), obs_vel=np.zeros((1, 3)),
                        goal=np.array([25000.0, 5000.0, 0.0]), slots=slots, t_end=600.0)
    model, config, cfg = _model(sc)
    dyn, dt, s = config.dynamics, cfg.plan_dt, model.s
    psi_hat, gam_hat = nominal_angles(s.uav_pos, s.uav_psi, s.uav_gamma, s.uav_goal, s.slots - s.slots[:, :1], 0,
                                      dyn.gamma_max, config.formation.lookahead, 0.0)
    z0 = np.zeros((1, 3, 1))
    first = model.trajectories(z0, z0, z0)[0][:, 0, :, 0]
    d_psi = dt * heading_rate(psi_hat, s.uav_psi, dt, dyn.r_lim)
    new_gam = np.clip(s.uav_gamma + dt * flight_path_rate(gam_hat, s.uav_gamma, dt, dyn.q_lim),
                      -dyn.gamma_max, dyn.gamma_max)
    want = s.uav_pos + dt * velocity(s.uav_speed, s.uav_psi + 0.5 * d_psi, 0.5 * (s.uav_gamma + new_gam))
    np.testing.assert_allclose(first, want, rtol=0, atol=1e-9)
    assert np.abs(wrap_angle(psi_hat[0, 1:] - psi_hat[0, 0])).min() > 0.01


def test_nominal_angles_takes_the_leader_as_an_index_array_or_an_int():
    """The guidance of a state (leader index per env) and of the model's layout (leader 0 everywhere)
    agree where the leader is UAV 0, and a later leader (UAV 0 not alive) is its own goal-seeker."""
    rng = np.random.default_rng(3)
    pos, goal = rng.uniform(-5e3, 5e3, (4, 3, 3)), rng.uniform(-5e3, 5e3, (4, 3, 3))
    psi, gam, off = rng.uniform(-3, 3, (4, 3)), rng.uniform(-0.2, 0.2, (4, 3)), rng.uniform(-2e3, 2e3, (4, 3, 3))
    a = nominal_angles(pos, psi, gam, goal, off, np.zeros(4, int), 0.3, 1000.0, 0.0)
    b = nominal_angles(pos, psi, gam, goal, off, 0, 0.3, 1000.0, 0.0)
    np.testing.assert_array_equal(a, b)
    lead1 = nominal_angles(pos, psi, gam, goal, off, np.ones(4, int), 0.3, 1000.0, 0.0)[0][:, 1]
    to_goal = goal[:, 1] - pos[:, 1]
    np.testing.assert_allclose(lead1, np.arctan2(to_goal[:, 1], to_goal[:, 0]))


def test_coarse_step_rejects_arrays_it_cannot_update_in_place():
    """coarse_step writes its arrays in place: a non-contiguous, float32 or mis-shaped one is an error
    naming the arrays, not a silent copy that drops the update."""
    pos, psi, gam, u = np.zeros((2, 3, 3)), np.zeros((2, 3)), np.zeros((2, 3)), np.ones((2, 3))
    moving = np.ones((2, 3), bool)
    coarse_step(pos, psi, gam, 50.0, (u, u), moving, 3.0, (0.1, 0.05, 0.3))
    assert np.allclose(psi, 0.3) and np.allclose(gam, 0.15) and np.all(pos[..., 0] > 0)
    for bad in (dict(psi=np.zeros((3, 2)).T), dict(psi=np.zeros((2, 3), np.float32)), dict(pos=np.zeros((2, 3, 2))),
                dict(moving=np.ones((2, 3)))):
        args = dict(pos=pos, psi=psi, gamma=gam, moving=moving) | bad
        with pytest.raises(ValueError, match="coarse_step: pos"):
            coarse_step(args["pos"], args["psi"], args["gamma"], 50.0, (u, u), args["moving"], 3.0, (0.1, 0.05, 0.3))
