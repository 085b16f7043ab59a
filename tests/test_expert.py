"""Behaviour of the CollisionConeExpert beyond the paper scenarios."""

import dataclasses

import numpy as np
import pytest

from baselines.expert import BOTH, CollisionConeExpert, ExpertConfig, H, V
from training.simulate import run_scenario
from uav_formation_env import FormationSim, ScenarioConfig, initial_state, make_scenario


def _two_uav_config(obs_pos, obs_vel=(0.0, 0.0, 0.0), lateral=-1400.0, t_end=250.0):
    slots = np.array([[0.0, 0.0, 0.0], [0.0, lateral, 0.0]])
    sc = ScenarioConfig(name="two_uav", uav_pos=slots, uav_psi=np.zeros(2), uav_gamma=np.zeros(2),
                        obs_pos=np.array([obs_pos], float), obs_vel=np.array([obs_vel], float),
                        goal=np.array([30000.0, 0.0, 0.0]), slots=slots, t_end=t_end)
    return dataclasses.replace(make_scenario("paper_keep_1800"), scenario=sc)


def test_eq44_copies_the_first_completer_within_d_fs():
    """Spec 7 extra test: two non-avoiding UAVs 1,400 m apart after a completion share u (Eq. 44)."""
    tr = run_scenario(_two_uav_config((9000.0, 2000.0, 0.0)))
    done = np.argwhere(tr["done"])
    assert done[0, 1] == 0  # only UAV 1 was threatened; it completes first
    t_done = done[0, 0]
    assert not tr["friendly_active"][:t_done].any()
    active = np.flatnonzero(tr["friendly_active"][:, 1])
    assert active[0] == t_done and tr["d_uav"][t_done, 0, 1] <= 1500.0
    np.testing.assert_array_equal(tr["u"][active, 1], tr["u"][active, 0])
    assert not tr["friendly_active"][:, 0].any()


def test_idle_member_copies_the_main_group_leader():
    """Spec 5.10: a non-threatened, non-split member copies the main group's command."""
    tr = run_scenario(_two_uav_config((9000.0, 2000.0, 0.0), lateral=-1800.0, t_end=120.0))
    idle = tr["episode"][:, 0] & ~tr["episode"][:, 1]
    assert idle.sum() > 100 and not tr["episode"][:, 1].any()
    np.testing.assert_array_equal(tr["u"][idle, 1, 0], tr["u"][idle, 0, 0])


def test_batched_expert_equals_single_runs():
    """B envs with different geometry in one batch give each env's own single-env commands."""
    names = ["paper_iv_d_1800", "paper_keep_1800", "paper_right_front"]
    configs = [make_scenario(n) for n in names]
    singles = [FormationSim(c).reset(1) for c in configs]
    cat = lambda f: np.concatenate([getattr(s, f) for s in singles])
    batch = initial_state(cat("uav_pos"), cat("uav_psi"), cat("uav_gamma"), cat("uav_speed"),
                          cat("obs_pos"), cat("obs_vel"), cat("obs_mask"), cat("goal"), cat("slots"))
    sim = FormationSim(configs[0])
    experts = [CollisionConeExpert(c) for c in configs]
    big = CollisionConeExpert(configs[0])
    big.reset(batch)
    for e, s in zip(experts, singles):
        e.reset(s)
    for _ in range(2400):  # 120 s: through detection, decisions and the split
        u = big.act(batch)
        us = [e.act(s) for e, s in zip(experts, singles)]
        np.testing.assert_array_equal(u, np.concatenate(us))
        batch = sim.step(batch, u).state
        singles = [sim.step(s, v).state for s, v in zip(singles, us)]
    assert big.info["split"].any()


def _fly(name, batch, steps):
    """The expert driving the core for ``steps`` steps: (config, sim, expert, state)."""
    cfg = make_scenario(name)
    sim, expert = FormationSim(cfg), CollisionConeExpert(cfg)
    state = sim.reset(batch)
    expert.reset(state)
    for _ in range(steps):
        state = sim.step(state, expert.act(state)).state
    return cfg, sim, expert, state


def test_reset_rows_clears_only_those_envs():
    _, _, expert, state = _fly("paper_iv_d", 2, 1600)
    assert expert.info["episode"].all()
    expert.reset(state, rows=[1])
    assert expert._avoiding[0].any() and not expert._avoiding[1].any()


def test_vertical_tie_goes_up_and_planes_are_reported(paper_runs):
    tr = paper_runs["unit_vertical"]
    s, i, _ = np.argwhere(tr["decide"])[0]
    assert tr["plane"][s, i] == V and tr["side_v"][s, i] == 0
    assert tr["uav_pos"][:, 0, 2].max() > 500.0
    assert set(np.unique(tr["plane"])) <= {-1, H, V, BOTH}


def test_unreachable_vertical_head_on_is_flagged_both():
    """Spec 8: a head-on 56 m/s obstacle with r_lim = 0.5 deg/s cannot be avoided vertically
    within gamma_max: the decision is BOTH and the event is logged as unavoidable."""
    cfg = make_scenario("unit_head_on_tie", r_lim=np.radians(0.5), t_end=120.0)
    tr = run_scenario(cfg)
    s, i, _ = np.argwhere(tr["decide"])[0]
    assert tr["plane"][s, i] == BOTH and tr["unavoidable"].any()


def test_act_before_reset_and_bad_config():
    cfg = make_scenario("paper_iv_b")
    expert = CollisionConeExpert(cfg)
    with pytest.raises(RuntimeError, match="reset"):
        expert.act(FormationSim(cfg).reset(1))
    for bad in ({"k_psi": 0.0}, {"t_m": -1.0}, {"guidance_margin": 0.9},
                {"heading_solver": "nope"}, {"vertical_plane": "yz"}, {"tie_tol_s": -1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ExpertConfig(**bad)


def test_relvel_plane_equals_xz_for_the_paper_runs(paper_runs):
    """The general vertical plane coincides with XZ when everything flies along x (spec 4)."""
    tr = run_scenario("unit_vertical", ExpertConfig(vertical_plane="relvel"))
    np.testing.assert_allclose(tr["uav_pos"], paper_runs["unit_vertical"]["uav_pos"], atol=1e-6)


def test_no_obstacles_flies_nominal():
    """K = 0: goal and slot tracking only, no decisions, formation stays put."""
    cfg = make_scenario("paper_keep_1800", obs_pos=np.zeros((0, 3)), obs_vel=np.zeros((0, 3)), t_end=60.0)
    tr = run_scenario(cfg)
    assert not tr["episode"].any()
    np.testing.assert_allclose(tr["uav_psi"], 0.0, atol=1e-12)
    np.testing.assert_allclose(tr["d_uav"][:, 0, 1], 1800.0, atol=1e-6)


def test_padded_obstacle_slots_change_nothing():
    """Masked obstacle slots with garbage in them leave every command unchanged."""
    cfg = make_scenario("paper_iv_d_1800")
    sim = FormationSim(cfg)
    base = sim.reset(1)
    pad = initial_state(base.uav_pos, base.uav_psi, base.uav_gamma, base.uav_speed,
                        np.concatenate([base.obs_pos, [[[3000.0, 0, 0], [0.0, 0, 0]]]], 1),
                        np.concatenate([base.obs_vel, [[[-56.0, 0, 0], [0.0, 0, 0]]]], 1),
                        np.array([[True, False, False]]), base.goal, base.slots)
    e1, e2 = CollisionConeExpert(cfg), CollisionConeExpert(cfg)
    e1.reset(base)
    e2.reset(pad)
    for _ in range(2400):
        u1, u2 = e1.act(base), e2.act(pad)
        np.testing.assert_array_equal(u1, u2)
        base, pad = sim.step(base, u1).state, sim.step(pad, u2).state
    assert e1.info["split"].any()


def test_masking_a_slot_releases_its_latch():
    """An obstacle slot that becomes invalid mid-avoidance stops being avoided."""
    _, _, expert, state = _fly("paper_keep_1800", 1, 1600)  # 80 s: avoiding
    assert expert.info["episode"].all()
    state = dataclasses.replace(state, obs_mask=np.zeros((1, 1), bool))
    expert.act(state)
    assert not expert.info["episode"].any() and not expert.info["avoiding"].any()


def test_reset_rows_keeps_logged_info():
    _, _, expert, state = _fly("paper_iv_d", 2, 1600)
    logged = expert.info["avoiding"]
    expert.reset(state, rows=[0])
    assert logged[0].any() and not expert._avoiding[0].any() and expert._avoiding[1].any()
