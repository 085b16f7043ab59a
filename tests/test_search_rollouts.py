"""The compiled roll-outs of the search (dynamics.search_rollouts) are the NumPy forward model they replaced,
bit for bit: that model, flown here on the array API (coarse_step, nominal_angles), is the reference."""

import numpy as np
import pytest
from policy_helpers import env_of

from baselines.search import SearchConfig
from baselines.search_model import _FAR, forward_model
from uav_formation_env import ScenarioConfig
from uav_formation_env.dynamics import (
    _goal_angles_at,
    _shared_steps,
    _slot_angles_at,
    coarse_step,
    search_rollouts,
    search_trajectories,
)
from uav_formation_env.formation import slot_offsets
from uav_formation_env.guidance import nominal_angles, nominal_guidance


def _steps(model, tpsi, tgam, hold):
    """The NumPy forward model (baselines/search_model.py before the compiled roll-outs), step by step:
    yields (k, within (P,1,1), (x, y, z) (P,N,M) each, here (P,N,M))."""
    dyn, dt, s, e = model.config.dynamics, model.dt, model.s, model.config
    g_r2, g_max = e.episode.goal_radius ** 2, dyn.gamma_max
    m = tpsi.shape[2]
    tpsi, tgam, hold = (np.ascontiguousarray(a.transpose(0, 2, 1)) for a in (tpsi, tgam, hold))   # (P,M,N)
    rep = lambda a: np.repeat(a[:, None], m, axis=1)
    pos, psi, gam = rep(s.uav_pos), rep(s.uav_psi), rep(s.uav_gamma)
    speed, goal, offsets = s.uav_speed[:, None], s.uav_goal[:, None], (s.slots - s.slots[:, :1])[:, None]
    here = np.broadcast_to(model.alive[:, None], tpsi.shape).copy()
    horizon = model.horizon[:, None, None] + 1e-9
    for k in range(1, int(np.ceil(model.horizon.max() / dt - 1e-9)) + 1):
        held = (k - 1) * dt < hold
        psi_hat, gam_hat = nominal_angles(pos, psi, gam, goal, offsets, 0, g_max, e.formation.lookahead, 0.0)
        t_psi, t_gam = np.where(held, tpsi, psi_hat), np.where(held, tgam, gam_hat)
        coarse_step(pos, psi, gam, speed, (t_psi, t_gam), here, dt, (dyn.r_lim, dyn.q_lim, g_max))
        d = goal - pos
        here &= d[..., 0] ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2 >= g_r2
        x, y, z = (np.ascontiguousarray(pos[..., i].transpose(0, 2, 1)) for i in range(3))
        yield k, k * dt <= horizon, (x, y, z), here.transpose(0, 2, 1)


def _fly(model, tpsi, tgam, hold):
    p, n, m = tpsi.shape
    sep2 = np.full((model.obs_pos.shape[1], p, n, m), np.inf)                    # (K, P, N, M): per obstacle
    fr2, d_goal = np.full((p, n, m), np.inf), np.zeros((p, n, m))
    last = np.ceil(model.horizon / model.dt - 1e-9).astype(int)[:, None, None]
    diag = np.eye(n, dtype=bool)[:, None, :, None]
    o = np.where(model.valid[..., None], model.obs_pos, _FAR).transpose(1, 0, 2)
    o0 = [o[..., i][:, :, None, None] for i in range(3)]
    v0 = [model.obs_vel.transpose(1, 0, 2)[..., i][:, :, None, None] for i in range(3)]
    g = [model.s.uav_goal[..., i][..., None] for i in range(3)]
    for k, within, (x, y, z), here in _steps(model, tpsi, tgam, hold):
        live, t = within & here, k * model.dt
        d2 = (o0[0] + v0[0] * t - x) ** 2 + (o0[1] + v0[1] * t - y) ** 2 + (o0[2] + v0[2] * t - z) ** 2
        sep2 = np.where(live, np.minimum(sep2, d2), sep2)
        xj, yj, zj = (np.where(here, a, _FAR).transpose(1, 0, 2)[:, :, None, :] for a in (x, y, z))
        du2 = np.where(diag, np.inf, (xj - x) ** 2 + (yj - y) ** 2 + (zj - z) ** 2).min(0)
        fr2 = np.where(live, np.minimum(fr2, du2), fr2)
        dist = np.sqrt((g[0] - x) ** 2 + (g[1] - y) ** 2 + (g[2] - z) ** 2)
        d_goal = np.where(k == last, np.where(here, dist, 0), d_goal)
    return np.sqrt(sep2.transpose(1, 2, 3, 0)), np.sqrt(fr2), d_goal


def _fly_against(model, tpsi, tgam, hold, choice):
    p, n, m = tpsi.shape
    fr2, pair2 = np.full((p, n, m), np.inf), np.full((p, n, n), np.inf)
    diag = np.eye(n, dtype=bool)
    pi, ni = np.arange(p)[:, None], np.arange(n)[None]
    for _, within, (x, y, z), here in _steps(model, tpsi, tgam, hold):
        c = [np.where(here[pi, ni, choice], a[pi, ni, choice], _FAR) for a in (x, y, z)]
        cj = [a.T[:, :, None, None] for a in c]
        d2 = np.where(diag[:, None, :, None], np.inf, (cj[0] - x) ** 2 + (cj[1] - y) ** 2 + (cj[2] - z) ** 2).min(0)
        fr2 = np.where(within & here, np.minimum(fr2, d2), fr2)
        dc2 = sum((a[:, :, None] - a[:, None]) ** 2 for a in c)
        pair2 = np.where(within & ~diag, np.minimum(pair2, dc2), pair2)
    return np.sqrt(fr2), np.sqrt(pair2)


def _scenario(name, uav_offsets, goal, obs_pos, obs_vel):
    slots = slot_offsets("triangle", 3, 1800.0)
    return ScenarioConfig(name=name, uav_pos=slots + np.array(uav_offsets, float),
                          uav_psi=np.array([0.3, -0.4, 1.0]), uav_gamma=np.array([0.0, 0.05, -0.05]),
                          obs_pos=np.array(obs_pos, float), obs_vel=np.array(obs_vel, float),
                          goal=np.array(goal, float), slots=slots, t_end=600.0)


@pytest.fixture(scope="module")
def case():
    """Two 3-UAV envs with detected obstacles (one near its goal: UAVs arrive within the horizon, the
    third UAV of the second env not alive) and 11 candidates per UAV: held turns, climbs, dives,
    holds from 0 s to inf."""
    a = _scenario("a", [[0, 0, 0], [300, -900, 50], [-200, 700, 0]], [25000.0, 5000.0, 0.0],
                  [[6000.0, 1500.0, 0.0], [3000.0, -4000.0, 100.0]], [[-60.0, 0.0, 0.0], [0.0, 40.0, 0.0]])
    b = _scenario("b", [[0, 0, 0], [100, 200, -30], [0, 0, 0]], [4000.0, 300.0, 0.0],
                  [[2500.0, -800.0, 0.0], [9e5, 9e5, 0.0]], [[0.0, 30.0, 5.0], [0.0, 0.0, 0.0]])
    env = env_of([a, b])
    ws = env.world_state
    ws.alive[1, 2] = False
    psi_nom, gam_nom = nominal_guidance(ws, env.config, 0.0)
    det = np.array([[True, True], [True, False]])
    model, _ = forward_model(ws, np.arange(2), det, psi_nom, gam_nom, env.config, SearchConfig())
    rng = np.random.default_rng(5)
    shape = (2, 3, 11)
    tpsi = rng.uniform(-np.pi, np.pi, shape)
    tgam = rng.uniform(-0.6, 0.6, shape)               # beyond gamma_max too: the clip
    hold = rng.choice([0.0, 3.0, 12.0, 21.0, np.inf], shape)
    return model, tpsi, tgam, hold


def test_fly_is_the_numpy_forward_model_bit_for_bit(case):
    model, tpsi, tgam, hold = case
    got, want = model.fly(tpsi, tgam, hold), _fly(model, tpsi, tgam, hold)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    sep, fr, d_goal = got
    assert np.isinf(sep[1, 2]).all() and (d_goal[1] == 0).any() and np.isfinite(fr[0]).all()  # the case covers
    assert (d_goal[0] > 0).all() and np.isfinite(sep[0]).all()                          # not-alive and arrived


def test_fly_against_is_the_numpy_forward_model_bit_for_bit(case):
    model, tpsi, tgam, hold = case
    choice = np.array([[0, 4, 9], [2, 2, 7]])
    got, want = model.fly_against(tpsi, tgam, hold, choice), _fly_against(model, tpsi, tgam, hold, choice)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)


def test_fly_against_the_needed_uavs_only(case):
    """fly_against with ``need``: the needed UAVs' distances and every pair's as without it; the others inf."""
    model, tpsi, tgam, hold = case
    choice = np.array([[3, 4, 9], [2, 2, 7]])
    fr, pair = model.fly_against(tpsi, tgam, hold, choice)
    for need in (np.array([[False, False, True], [False, True, False]]), np.zeros((2, 3), bool),
                 np.array([[True, False, False], [True, True, True]])):
        got_fr, got_pair = model.fly_against(tpsi, tgam, hold, choice, need=need)
        np.testing.assert_array_equal(got_pair, pair)
        np.testing.assert_array_equal(got_fr[need], fr[need])
        assert np.isinf(got_fr[~need]).all()
    with pytest.raises(ValueError, match="search_rollouts: need"):
        model.fly_against(tpsi, tgam, hold, choice, need=need[:, :2])
    with pytest.raises(ValueError, match="search_rollouts: need"):
        search_rollouts(*model._arrays(tpsi, tgam, hold), need=need)


def test_twins_change_no_figure(case):
    """Candidates that fly their first steps as a twin (the same targets held longer, or not held at all) are
    forked from it: every figure, with and without early stops, is the one flown without twins, bit for bit;
    the shared steps are counted by the hold test itself (a twin on other targets shares none)."""
    model, tpsi, tgam, hold = case
    # candidates 11..16: candidates 0..5 with their holds cut (one to 0 s); 17: candidate 6 on other targets
    extra = np.r_[0:6, 6]
    cut = np.where(np.isinf(hold[..., :6]), 9.0, 0.5 * hold[..., :6])
    cut[:, :, 5] = 0.0
    tpsi2, tgam2 = np.concatenate([tpsi, tpsi[..., extra]], -1), np.concatenate([tgam, tgam[..., extra]], -1)
    tpsi2[..., 17] += 0.3
    hold2 = np.concatenate([hold, cut, hold[..., 6:7]], -1)
    twin = np.full(18, -1, np.int64)
    twin[11:] = extra
    twin[3] = 12                       # a twin that has a twin itself: not used
    plain, forked = model.fly(tpsi2, tgam2, hold2), model.fly(tpsi2, tgam2, hold2, twin)
    for g, w in zip(forked, plain):
        np.testing.assert_array_equal(g, w)
    sep = np.where(np.isfinite(plain[0]), plain[0], 1e5)
    req = np.ascontiguousarray(np.broadcast_to(np.median(sep, axis=2, keepdims=True), sep.shape))  # some stop
    got, want = model.fly_until(tpsi2, tgam2, hold2, req, twin), model.fly_until(tpsi2, tgam2, hold2, req)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    assert 5 < (~want[3]).sum() < want[3].size - 5
    _, plan = model._arrays(tpsi2, tgam2, hold2)
    shared = [[_shared_steps(p, m, twin[m], plan, req, True) for m in range(11, 18)] for p in range(2)]
    assert all(s[-1] == 0 for s in shared) and sum(x > 0 for s in shared for x in s) >= 8, shared
    with pytest.raises(ValueError, match="search_rollouts: twin"):
        model.fly(tpsi2, tgam2, hold2, twin[:5])
    with pytest.raises(ValueError, match="search_rollouts: twin"):
        model.fly(tpsi2, tgam2, hold2, np.full(18, 18, np.int64))


def test_trajectories_are_the_numpy_forward_models_paths(case):
    model, tpsi, tgam, hold = case
    path, flying = model.trajectories(tpsi, tgam, hold)
    last = np.ceil(model.horizon / model.dt - 1e-9).astype(int)
    for k, _, (x, y, z), here in _steps(model, tpsi, tgam, hold):
        for p in range(2):
            if k <= last[p]:
                np.testing.assert_array_equal(path[p, k - 1], np.stack([x[p], y[p], z[p]], -1))
                np.testing.assert_array_equal(flying[p, k - 1], here[p])
            else:
                assert np.isnan(path[p, k - 1]).all() and not flying[p, k - 1].any()


def test_scalar_guidance_is_nominal_angles_bit_for_bit():
    """The kernel's guidance (leader to its goal, followers to their slots) is nominal_angles' writing of it."""
    rng = np.random.default_rng(11)
    pos, goal = rng.uniform(-5e4, 5e4, (200, 3, 3)), rng.uniform(-5e4, 5e4, (200, 3, 3))
    psi, gam, off = rng.uniform(-4, 4, (200, 3)), rng.uniform(-0.3, 0.3, (200, 3)), rng.uniform(-3e3, 3e3, (200, 3, 3))
    pos[:5, 0, :2] = goal[:5, 0, :2]                     # at the goal: atan2(0, 0), the climb clip
    g_max, ahead = 0.25, 1000.0
    want = np.stack(nominal_angles(pos, psi, gam, goal, off, 0, g_max, ahead, 0.0), -1)
    one = np.stack(nominal_angles(pos[:, :1], psi[:, :1], gam[:, :1], goal[:, :1], off[:, :1], 0, g_max, ahead, 0.0),
                   -1)
    for b in range(200):
        np.testing.assert_array_equal(_goal_angles_at(pos[b, 0], goal[b, 0], g_max), want[b, 0])
        np.testing.assert_array_equal(_goal_angles_at(pos[b, 0], goal[b, 0], g_max), one[b, 0])
        c, s = np.cos(psi[b, 0]), np.sin(psi[b, 0])
        for i in (1, 2):
            np.testing.assert_array_equal(_slot_angles_at(pos[b, 0], c, s, off[b, i], pos[b, i], ahead, g_max),
                                          want[b, i])


def test_rollouts_reject_arrays_the_kernel_would_read_past(case):
    """The kernels check no bounds: a short or mistyped array, or a choice out of range, is an error naming it."""
    model, tpsi, tgam, hold = case
    state, plan = model._arrays(tpsi, tgam, hold)
    bad = [(state._replace(goal=state.goal[:, :2]), plan, None, "state.goal"),
           (state._replace(alive=state.alive.astype(float)), plan, None, "state.alive"),
           (state._replace(obs_vel=state.obs_vel[:, :1]), plan, None, "state.obs_vel"),
           (state, plan._replace(hold=plan.hold[..., :3]), None, "plan.hold"),
           (state, plan._replace(last=plan.last.astype(float)), None, "plan.last"),
           (state, plan._replace(psi=plan.psi[0]), None, "plan.psi"),
           (state, plan, np.full((2, 3), 11), "choice"),
           (state, plan, np.zeros((2, 2), int), "choice")]
    for st, pl, choice, name in bad:
        with pytest.raises(ValueError, match=f"search_rollouts: {name}"):
            search_rollouts(st, pl, choice)
    with pytest.raises(ValueError, match="search_rollouts: state.goal"):
        search_trajectories(state._replace(goal=state.goal[:, :2]), plan)


def test_fly_until_stops_only_where_nothing_read_changes(case):
    """fly_until is fly wherever its figures are read: a UAV stops exactly when sep < req (a req equal to
    the full minimum keeps it flying to the end, one ulp above stops it), its leader flies on for it, and
    the friendly distance of a candidate with every UAV exact is fly's."""
    model, tpsi, tgam, hold = case
    sep, fr, d_goal = model.fly(tpsi, tgam, hold)
    rng = np.random.default_rng(3)
    pick = rng.integers(0, 4, sep.shape)
    pick[..., 1:] = np.where(rng.random(pick[..., 1:].shape) < 0.2, pick[..., 1:], 2)   # the others mostly clear
    finite = np.isfinite(sep)
    req = np.select([pick == 0, pick == 1, pick == 2], [sep, np.nextafter(sep, np.inf), 0.5 * sep], 2.0 * sep)
    req = np.where(finite, req, 1e5)
    req[0, 0, :3] = np.nextafter(sep[0, 0, :3], np.inf)      # leaders below, their followers on
    req[0, 1:, :3] = sep[0, 1:, :3]
    got_sep, got_fr, got_goal, exact = model.fly_until(tpsi, tgam, hold, req)
    want_exact = ~(sep < req).any(-1)
    assert ((sep < req)[..., 1] & ~(sep < req)[..., 0]).any()        # stopped by its second obstacle alone
    np.testing.assert_array_equal(exact, want_exact)
    assert exact[0, 1:, :3].all() and not exact[0, 0, :3].any() and (~exact).sum() > 10 and exact.sum() > 10
    np.testing.assert_array_equal(got_sep[exact], sep[exact])
    np.testing.assert_array_equal(got_goal[exact], d_goal[exact])
    assert (got_sep[~exact] < req[~exact]).any(-1).all() and (got_sep[~exact] >= sep[~exact]).all()
    whole = (exact | ~model.alive[..., None]).all(1)[:, None, :] & np.ones_like(exact)
    np.testing.assert_array_equal(got_fr[whole], fr[whole])
    assert whole.any()
    with pytest.raises(ValueError, match="search_rollouts: req"):
        model.fly_until(tpsi, tgam, hold, req[:, :, :3])
    with pytest.raises(ValueError, match="search_rollouts: req"):
        model.fly_until(tpsi, tgam, hold, req[..., :1])
