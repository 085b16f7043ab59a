"""Behaviour of the CollisionConeExpert beyond the paper scenarios."""

import dataclasses
import hashlib

import numpy as np
import pytest

from baselines.expert import BOTH, CollisionConeExpert, ExpertConfig, H, V, ordered_turns
from baselines.policy import ExpertPolicy
from training.runner import run_entries
from training.simulate import run_scenario
from uav_formation_env import FormationSim, ScenarioConfig, initial_state, make_scenario
from uav_formation_env.cones import analyze_cones, joint_heading_change, relative_geometry
from uav_formation_env.scenarios import scenario_names
from uav_formation_env.suites import base_config, load_suite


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
    for _ in range(1700):  # 85 s: through detection, decisions and the split (72 s)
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
    assert expert.memory.avoiding[0].any() and not expert.memory.avoiding[1].any()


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


@pytest.mark.slow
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
    assert logged[0].any() and not expert.memory.avoiding[0].any() and expert.memory.avoiding[1].any()


# --- issue 12: the resolutions of spec 9.2 and the paper preset -------------------------------------
#: SHA-256 of the setpoints u of the expert before issue 12 (commit b6b130b, ExpertConfig()), recorded
#: on this venv: the first 2,000 steps (fast test) and the whole runs plus 20 encounters_v0 entries (slow).
_REF_PREFIX = {"paper_iv_b": "1fd634c8c128aee8aa0347ce0a254b9aa2fdd8b826872c265a1e6a09f5c3bdae",
               "paper_iv_d": "021cdb6b5aeaa1819361dc071df66ff2eeb910ed1fe9f469813e5aeb8b87e8eb"}
_REF_FULL = {
    "paper_iv_b": "d1663550b4f997bf6230f6ce005a0001937ee3dfbd669581c9c2d8800cca117b",
    "paper_right_front": "48ccf386767020e45d442c7aae1ca3ca43c585117010ce7fb96363e2183f6ca3",
    "paper_left_back": "202f3980714bfed3c928755ba4c6047b0ed28c0cf7d84d0d8e7b421fcaf32b08",
    "paper_delay_1_5": "7a66f237a0244a2cb3c166cdcf6bd0bf204d2be9d649ca96e88baa98601d15ff",
    "paper_delay_3_0": "d205229885100cc8ad4cdb89239cbce9165db705f0b63ec477f6533e9d48ca4d",
    "paper_iv_d": "8ff843560e38d8ad1d203fc7da2b8ab7565d2539e6a9bae67b86e5891e5edd52",
    "paper_iv_d_1800": "976b56b86b63535b8fa7713aa7b94450ae688cd243dd9dce950da9ee8a3bffc9",
    "paper_keep_1800": "1350d365bd577c21d93a58d18650133e594dff8be2e58c747d18c47458c6c1a0",
    "unit_vertical": "cd17a558a20687626b224a63adced18b7e18fa46400d2e71f7b8113ca296718f",
    "unit_head_on_tie": "567c4ad7c56c1612d13aa4013c80561cf45a1002749e39a00c81710cf9a78f57",
    "suite20": "0a65b1c6161e4601710d5862f83c91ea1fc9cdaf0af27bd26398299a051e6c2f"}


def _digest(u):
    return hashlib.sha256(np.ascontiguousarray(u).tobytes()).hexdigest()


def _setpoints(name, expert_config, steps):
    """u (steps, N, 2) of the expert flying paper scenario ``name`` (as run_scenario does)."""
    cfg = make_scenario(name)
    sim, expert = FormationSim(cfg), CollisionConeExpert(cfg, expert_config)
    state = sim.reset(1)
    expert.reset(state)
    out = []
    for _ in range(steps):
        u = expert.act(sim.observed(state))
        out.append(u[0])
        state = sim.step(state, u).state
    return np.array(out)


def test_paper_preset_reproduces_the_expert_before_issue_12():
    """ExpertConfig.paper() gives bit-identical setpoints to the spec-5 expert (first 100 s)."""
    for name, ref in _REF_PREFIX.items():
        assert _digest(_setpoints(name, ExpertConfig.paper(), 2000)) == ref, name
    assert _digest(_setpoints("paper_iv_b", ExpertConfig(), 2000)) != _REF_PREFIX["paper_iv_b"]


@pytest.mark.slow
def test_paper_preset_reproduces_the_expert_before_issue_12_everywhere():
    """The same over the ten whole paper runs and 20 encounters_v0 entries in one batch."""
    for name in scenario_names():
        assert _digest(run_scenario(name, ExpertConfig.paper())["u"]) == _REF_FULL[name], name

    class Recorder(ExpertPolicy):
        def setpoints(self, env, state):
            u = super().setpoints(env, state)
            self.log.append(u.copy())
            return u

    entries = load_suite("encounters_v0")[:20]  # every v0 entry carries the v0 rules (own-goal arrival)
    assert all(over == entries[0][1] for _, over in entries)
    rec = Recorder(ExpertConfig.paper())
    rec.log = []
    run_entries(rec, [sc for sc, _ in entries], base_config(entries[0][1]))
    assert _digest(np.stack(rec.log)) == _REF_FULL["suite20"]


def test_resolution_flags_are_checked():
    for bad in ({"completion": "never"}, {"escape": "union"}, {"leader": "first"},
                {"side_latch": 1}, {"empty_v_guard": "yes"}, {"friendly_guard": 1}, {"eq44_leader_free": 0},
                {"guard_radius": 0.0}, {"guard_horizon": float("nan")}, {"reachable_escape": 1},
                {"escape_horizon": -1.0}, {"escape_margin": float("inf")}, {"ordered_split": 1},
                {"split_margin": -1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ExpertConfig(**bad)
    paper = ExpertConfig.paper()
    assert (paper.completion, paper.escape, paper.side_latch, paper.leader, paper.empty_v_guard,
            paper.friendly_guard, paper.eq44_leader_free, paper.reachable_escape, paper.ordered_split) == (
        "paper", "most_demanding", False, "every_step", False, False, False, False, False)
    new = ExpertConfig()
    assert (new.completion, new.escape, new.side_latch, new.empty_v_guard, new.friendly_guard,
            new.eq44_leader_free, new.reachable_escape, new.ordered_split) == (
        "goal_clear", "joint", True, True, True, True, True, True)


def _one_uav_state(psi, obs_pos, obs_vel, goal):
    """One UAV at the origin flying ``psi`` at 56 m/s, static or moving obstacles (B = 1)."""
    k = len(obs_pos)
    return initial_state(np.zeros((1, 1, 3)), np.array([[psi]]), np.zeros((1, 1)), np.full((1, 1), 56.0),
                         np.array([obs_pos], float), np.array([obs_vel], float), np.ones((1, k), bool),
                         np.array([goal], float), np.zeros((1, 1, 3)))


def test_empty_v_guard_refuses_a_phantom_vertical_plane():
    """Spec 9.2 'phantom V': with S_H <= 0 and nothing closing in world XZ (a UAV flying along y),
    spec 5.9 picks V, whose sigma is 0, and the heading returns to goal tracking into the obstacle.
    The guard flies the horizontal escape instead and flags the decision unavoidable."""
    cfg = make_scenario("unit_head_on_tie")
    state = _one_uav_state(np.pi / 2, [[0.0, 3100.0, 0.0]], [[0.0, 0.0, 0.0]], [0.0, 30000.0, 0.0])
    goal_heading = np.pi / 2
    paper = CollisionConeExpert(cfg, ExpertConfig.paper())
    paper.reset(state)
    u_paper = paper.act(state)
    assert paper.info["plane"][0, 0] == V and np.isposinf(paper.info["S_dec"][0, 0, V]).all()
    assert np.isclose(u_paper[0, 0, 0], goal_heading)  # the heading keeps tracking the goal: the phantom
    guarded = CollisionConeExpert(cfg, ExpertConfig())
    guarded.reset(state)
    u = guarded.act(state)
    assert guarded.info["plane"][0, 0] == BOTH and guarded.info["unavoidable"][0, 0]
    assert abs(u[0, 0, 0] - goal_heading) > np.radians(5.0)


def _blocked(r, vo, v, heading, d_g):
    """(..., K) whether heading puts w inside each cone on d_g (brute force, for checking)."""
    w = v * np.stack([np.cos(heading), np.sin(heading)], -1)[..., None, :] - vo
    dot = np.sum(r * w, -1)
    ang = np.abs(np.arctan2(r[..., 0] * w[..., 1] - r[..., 1] * w[..., 0], dot))
    return (dot > 0) & (ang < np.arcsin(np.clip(d_g / np.linalg.norm(r, axis=-1), 0, 1)))


def test_joint_escape_clears_a_cone_the_most_demanding_escape_steers_into():
    """Spec 9.2: the 5.5/5.6 escape of the avoided cone A lands inside cone B of a detected obstacle
    (B is not yet a threat, so it is not merged): the next decision turns back. The joint heading
    clears both cones at once and is the smallest such turn on each side."""
    cfg = make_scenario("unit_head_on_tie")
    d_c, d_g = cfg.sensor.d_c, 1.05 * cfg.sensor.d_c
    los = np.radians([10.0, -50.0])
    obs = np.stack([[6000.0 * np.cos(los[0]), 6000.0 * np.sin(los[0]), 0.0],
                    [5800.0 * np.cos(los[1]), 5800.0 * np.sin(los[1]), 0.0]])
    state = _one_uav_state(0.0, obs, np.zeros((2, 3)), [30000.0, 0.0, 0.0])
    geo = relative_geometry(state)
    avoiding = np.array([[[True, False]]])
    paper = analyze_cones(state, geo, avoiding, d_c, d_g, cfg.dynamics)
    joint = analyze_cones(state, geo, avoiding, d_c, d_g, cfg.dynamics, block=np.ones((1, 1, 2), bool))
    r, vo = geo.r[0, 0, :, :2], np.zeros((2, 2))
    right_paper = paper.delta[H, 1, 0, 0]
    assert _blocked(r, vo, 56.0, right_paper - 1e-3, d_g)[1]            # the right escape of A enters B
    for side in (0, 1):
        d = joint.delta[H, side, 0, 0]
        assert not _blocked(r, vo, 56.0, d, d_g).any()
        between = np.linspace(0.0, d, 400)[:-1]
        assert _blocked(r, vo, 56.0, between, d_g).any(-1).all()         # nothing nearer is clear
    assert joint.delta[H, 1, 0, 0] < np.radians(-80.0) < right_paper
    np.testing.assert_allclose(joint.delta[H, 0, 0, 0], paper.delta[H, 0, 0, 0], atol=2e-4)  # B is not left


def test_joint_heading_is_the_nearest_clear_heading_for_moving_obstacles():
    """Random moving obstacles (B = 300, K = 3): each side's result is clear of every cone and no
    heading between it and the current one is (checked on a 0.1 deg grid)."""
    rng = np.random.default_rng(3)
    b, k, d_g = 300, 3, 3045.0
    ang, dist = rng.uniform(-1.2, 1.2, (b, 1, k)), rng.uniform(3200.0, 9000.0, (b, 1, k))
    r = np.stack([dist * np.cos(ang), dist * np.sin(ang)], -1)
    vo = rng.uniform(-40.0, 40.0, (b, 1, k, 2))
    psi = rng.uniform(-np.pi, np.pi, (b, 1))
    delta, found = joint_heading_change(r, vo, np.full((b, 1), 56.0), psi, np.ones((b, 1, k), bool), d_g)
    assert found.any(0).all()
    grid = np.radians(np.arange(0.0, 180.0, 0.1))
    for side, sign in ((0, 1.0), (1, -1.0)):
        for i in np.flatnonzero(found[side, :, 0]):
            d = delta[side, i, 0]
            assert sign * d >= 0 and not _blocked(r[i, 0], vo[i, 0], 56.0, psi[i, 0] + d, d_g).any()
            nearer = psi[i, 0] + sign * grid[grid < abs(d) - 1e-3]
            assert _blocked(r[i, 0], vo[i, 0], 56.0, nearer, d_g).any(-1).all()
        nowhere = np.flatnonzero(~found[side, :, 0])
        for i in nowhere:
            assert _blocked(r[i, 0], vo[i, 0], 56.0, psi[i, 0] + sign * grid, d_g).any(-1).all()


@pytest.mark.slow
def test_goal_clear_completion_does_not_turn_back_into_a_slow_obstacle():
    """Spec 9.2 turn-back: a UAV overtaking a slow obstacle (0.3 v) completes after t_m, goal tracking
    turns it back, it re-decides, ...; with goal_clear completion it decides once (2 x 900 s: slow)."""
    def decisions(expert_config):
        cfg = make_scenario("unit_head_on_tie", obs_pos=np.array([[7000.0, 900.0, 0.0]]),
                            obs_vel=np.array([[17.0, 0.0, 0.0]]), t_end=900.0)
        tr = run_scenario(cfg, expert_config)
        return int(tr["decide"].sum()), float(tr["d_obs"].min())

    n_paper, _ = decisions(ExpertConfig.paper())
    n_new, d_new = decisions(ExpertConfig())
    assert n_paper >= 2 and n_new == 1 and d_new > 2900.0


def test_friendly_guard_keeps_two_converging_uavs_apart():
    """Spec 9.1: Eq. 44 acts only after a completion, so two UAVs on converging courses (here a
    follower flying head-on past its leader towards its slot behind it, no obstacle) are not
    protected and pass within the 500 m friendly radius. With the friendly guard the follower
    copies the leader's command once the pair is in conflict and the two stay beyond 1,000 m."""
    slots = np.array([[0.0, 0.0, 0.0], [-1800.0, 0.0, 0.0]])
    sc = ScenarioConfig(name="converging", uav_pos=np.array([[0.0, 0.0, 0.0], [6000.0, 150.0, 0.0]]),
                        uav_psi=np.array([0.0, np.pi]), uav_gamma=np.zeros(2), obs_pos=np.zeros((0, 3)),
                        obs_vel=np.zeros((0, 3)), goal=np.array([30000.0, 0.0, 0.0]), slots=slots, t_end=90.0)
    cfg = dataclasses.replace(make_scenario("paper_keep_1800"), scenario=sc)
    paper = run_scenario(cfg, ExpertConfig(friendly_guard=False))
    guarded = run_scenario(cfg, ExpertConfig())
    assert paper["d_uav"][:, 0, 1].min() < 500.0
    assert guarded["d_uav"][:, 0, 1].min() > 1000.0


@pytest.mark.slow
def test_eq44_does_not_lock_the_leader_onto_a_follower():
    """Spec 5.11 side effect behind time-outs: only the follower avoids (obstacle on its side) and
    completes first; the idle leader, 1,400 m away, copies it under Eq. 44 while the follower tracks
    its slot on the leader, so both fly straight on and the leader never returns to its goal line.
    With eq44_leader_free the leader keeps its goal tracking and the pair keeps > 1,000 m (2 x 400 s: slow)."""
    slots = np.array([[0.0, 0.0, 0.0], [0.0, -1400.0, 0.0]])
    sc = ScenarioConfig(name="two_uav", uav_pos=slots, uav_psi=np.zeros(2), uav_gamma=np.zeros(2),
                        obs_pos=np.array([[9000.0, -3400.0, 0.0]]), obs_vel=np.zeros((1, 3)),
                        goal=np.array([30000.0, 0.0, 0.0]), slots=slots, t_end=400.0)
    cfg = dataclasses.replace(make_scenario("paper_keep_1800"), scenario=sc)
    locked = run_scenario(cfg, ExpertConfig(eq44_leader_free=False))
    free = run_scenario(cfg, ExpertConfig())
    for tr in (locked, free):
        assert np.argwhere(tr["done"])[0, 1] == 1  # the follower completes first
    assert locked["friendly_active"][-1, 0] and locked["friendly_active"][:, 0].mean() > 0.5
    assert abs(locked["uav_pos"][-1, 0, 1]) > 1500.0                     # the leader stays off its goal line
    assert not free["friendly_active"][:, 0].any() and abs(free["uav_pos"][-1, 0, 1]) < 500.0
    assert free["d_uav"][:, 0, 1].min() > 1000.0



def _fast_crossing(bearing_deg, v_o, t_end):
    """One UAV flying +x at 56 m/s; an obstacle 6,500 m away at ``bearing_deg``, ``v_o`` m/s, aimed at
    the point where the UAV will be when the obstacle reaches it (a collision course), ``t_end`` s."""
    bearing, v_u = np.radians(bearing_deg), np.array([56.0, 0.0, 0.0])
    p0 = 6500.0 * np.array([np.cos(bearing), np.sin(bearing), 0.0])
    a, b, c = v_u @ v_u - v_o ** 2, -2.0 * p0 @ v_u, p0 @ p0                # |v_u t - p0| = v_o t
    t_hit = (-b - np.sqrt(b * b - 4.0 * a * c)) / (2.0 * a)
    v = (v_u * t_hit - p0) / np.linalg.norm(v_u * t_hit - p0) * v_o
    sc = ScenarioConfig(name="fast_crossing", uav_pos=np.zeros((1, 3)), uav_psi=np.zeros(1), uav_gamma=np.zeros(1),
                        obs_pos=p0[None], obs_vel=v[None], goal=np.array([30000.0, 0.0, 0.0]), slots=np.zeros((1, 3)),
                        t_end=t_end)
    return dataclasses.replace(make_scenario("unit_head_on_tie"), scenario=sc)


def test_reachable_escape_keeps_d_c_from_a_faster_crossing_obstacle():
    """Spec 9: a 70 m/s obstacle (1.25 x the UAV's speed) crossing from 90 deg on a collision course.
    The tangent law keeps steering for a cone edge the obstacle sweeps over the UAV, its margin S_dec
    runs out and separation is lost. The reachable escape flies the avoidability label's best
    turn-and-hold manoeuvre once no plane's margin exceeds escape_margin, and keeps d_C."""
    cfg = _fast_crossing(90.0, 70.0, 200.0)                               # collision course at t = 155 s
    cone_law = run_scenario(cfg, ExpertConfig(reachable_escape=False))
    escaped = run_scenario(cfg, ExpertConfig())
    assert cone_law["d_obs"].min() < cfg.sensor.d_c
    assert escaped["d_obs"].min() > cfg.sensor.d_c


def test_side_relatch_leaves_an_emptied_side():
    """An 84 m/s obstacle crossing from 85 deg: the latched side's clear heading disappears (S_dec =
    -inf), its spec 5.6 fallback turns the other way, and the heading alternates between the two sides
    every decision until separation is lost. Re-choosing the side at once keeps d_C (the reachable
    escape is off here, so the cone law alone is measured)."""
    cfg = _fast_crossing(85.0, 84.0, 130.0)                               # collision course at t = 96 s
    latched = run_scenario(cfg, ExpertConfig(reachable_escape=False, side_relatch=False))
    relatched = run_scenario(cfg, ExpertConfig(reachable_escape=False))
    assert latched["d_obs"].min() < cfg.sensor.d_c
    assert relatched["d_obs"].min() > cfg.sensor.d_c


def test_friendly_guard_with_commanded_velocities_does_not_toggle():
    """A follower 1,400 m left of its leader whose slot is 1,400 m right of it turns across the
    leader's track. Judged on the current velocities, each copy ends the predicted conflict, the
    follower turns back the next decision, and the pair closes to 286 m (worse than no guard, 399 m);
    looking ahead with its own command as well, it keeps copying and stays beyond the 500 m radius."""
    slots = np.array([[0.0, 0.0, 0.0], [0.0, -1400.0, 0.0]])
    sc = ScenarioConfig(name="crossing_slot", uav_pos=np.array([[0.0, 0.0, 0.0], [0.0, 1400.0, 0.0]]),
                        uav_psi=np.zeros(2), uav_gamma=np.zeros(2), obs_pos=np.zeros((0, 3)), obs_vel=np.zeros((0, 3)),
                        goal=np.array([30000.0, 0.0, 0.0]), slots=slots, t_end=150.0)
    cfg = dataclasses.replace(make_scenario("paper_keep_1800"), scenario=sc)
    current = run_scenario(cfg, ExpertConfig(guard_commanded=False))
    commanded = run_scenario(cfg, ExpertConfig())
    radius = cfg.episode.friendly_radius
    assert current["d_uav"][:, 0, 1].min() < radius
    assert commanded["d_uav"][:, 0, 1].min() > radius


def test_leader_hysteresis_keeps_the_incumbent_for_a_small_margin_difference():
    """Two UAVs avoiding one static obstacle in the same group: the leader (S_min, Eq. 38) has S 8 m
    below the other's; one decision later the other's S is 196 m lower. Spec 5.10 hands it the
    leadership; with the 500 m hysteresis the incumbent stays."""
    cfg = make_scenario("paper_keep_1800")

    def state(x_b, t):
        pos = np.array([[[0.0, 300.0, 0.0], [x_b, 1700.0, 0.0]]])
        st = initial_state(pos, np.zeros((1, 2)), np.zeros((1, 2)), np.full((1, 2), 56.0),
                           np.array([[[5800.0, 0.0, 0.0]]]), np.zeros((1, 1, 3)), np.ones((1, 1), bool),
                           np.array([[30000.0, 0.0, 0.0]]), np.array([[[0.0, 0.0, 0.0], [0.0, 1400.0, 0.0]]]))
        return dataclasses.replace(st, t=np.full(1, t, np.int64))

    leads = {}
    for h in (0.0, 500.0):
        expert = CollisionConeExpert(cfg, ExpertConfig(leader_hysteresis=h))
        first = state(600.0, 0)
        expert.reset(first)
        expert.act(first)
        assert expert.info["group"][0, 0] == expert.info["group"][0, 1] > 0 and (expert.info["lead"][0] == 0).all()
        expert.act(state(800.0, 1))
        leads[h] = expert.info["lead"][0].tolist()
    assert leads == {0.0: [1, 1], 500.0: [0, 0]}


def _crossing_turns(pos, turn, episode):
    """(T,) bool: some UAV in an episode turns right (-1) while one on its right turns left (+1); pos (T,N,3)
    with the formation flying +x, so "left" is +y."""
    y = pos[..., 1]
    left_of = y[:, :, None] > y[:, None, :]                                       # (T,i,j): i left of j
    both = episode[:, :, None] & episode[:, None, :]
    return (left_of & both & (turn[:, :, None] < 0) & (turn[:, None, :] > 0)).any((1, 2))


def test_ordered_split_keeps_the_groups_of_a_split_from_turning_into_each_other():
    """Remark 3.3 chooses each group's command independently. Three UAVs abreast, 1,455 m apart (validation
    entry 195 reduced to two of its obstacles, rounded): a slow obstacle ahead-left, a fast one head-on from
    ahead-right. The leader and the left follower turn right, the right follower left (its own larger
    margin): the two groups turn into each other and the leader and the right follower close to 222 m at
    21.6 s. With the ordered split all three turn right (every flipped side keeps S_dec > split_margin):
    no crossing, the 1,455 m spacing is kept and the obstacles stay beyond d_C."""
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 1455.0, 0.0], [0.0, -1455.0, 0.0]])
    sc = ScenarioConfig(name="crossing_split", uav_pos=pos, uav_psi=np.zeros(3), uav_gamma=np.zeros(3),
                        obs_pos=np.array([[6400.0, 2400.0, 0.0], [6100.0, -3900.0, 0.0]]),
                        obs_vel=np.array([[-25.0, -6.0, 0.0], [-64.0, 0.0, 0.0]]), goal=np.array([12700.0, 0.0, 0.0]),
                        slots=pos, t_end=25.0)
    cfg = dataclasses.replace(make_scenario("paper_keep_1800"), scenario=sc)
    independent = run_scenario(cfg, ExpertConfig(ordered_split=False))
    ordered = run_scenario(cfg, ExpertConfig())
    crossing = _crossing_turns(independent["uav_pos"], independent["turn_dir"], independent["episode"])
    assert crossing.any() and independent["split"].any()
    assert (independent["d_uav"] + np.eye(3) * 1e9).min() < cfg.episode.friendly_radius
    assert not _crossing_turns(ordered["uav_pos"], ordered["turn_dir"], ordered["episode"]).any()
    assert ordered["episode"].all(-1).any()                                       # all three avoid, one way
    d = ordered["d_uav"] + np.eye(3) * 1e9
    assert d.min() > 1400.0 and ordered["d_obs"].min() > cfg.sensor.d_c



def _abreast_flips(rot, turn, can=(True, True, True), part=(True, True, True), s_alt=(3000.0, 3000.0, 3000.0)):
    """ordered_turns for three UAVs abreast 1,000 m apart (UAV 0 on the left), all flying heading ``rot``."""
    c, s = np.cos(rot), np.sin(rot)
    xy = np.array([[0.0, 1000.0], [0.0, 0.0], [0.0, -1000.0]]) @ np.array([[c, s], [-s, c]])
    pos = np.concatenate([xy, np.zeros((3, 1))], -1)[None]
    row = lambda a, dtype=float: np.array([a], dtype)
    return ordered_turns(pos, np.full((1, 3), rot), row(part, bool), row(turn, int), row(can, bool),
                         np.full((1, 3), 2000.0), row(s_alt))[0].tolist()


def test_ordered_turns_changes_the_fewest_allowed_uavs():
    """The contract of ordered_turns: where the turns cross, the ordering that changes the fewest UAVs
    allowed to change (ties: the larger smallest margin); nothing where they do not cross or no ordering is
    allowed; only participants count. The same along +x and along +y."""
    for rot in (0.0, np.pi / 2):
        assert _abreast_flips(rot, [-1, 1, 1]) == [True, False, False]       # the left UAV turns right
        assert _abreast_flips(rot, [-1, 1, 1], can=[False, True, True]) == [False, True, True]
        assert _abreast_flips(rot, [-1, 1, 1], can=[False, True, False]) == [False, False, False]
        assert _abreast_flips(rot, [1, 1, -1]) == [False, False, False]      # ordered already
        assert _abreast_flips(rot, [1, -1, 1], part=[True, True, False]) == [False, False, False]
        assert _abreast_flips(rot, [-1, 1, 1], part=[True, False, True], s_alt=[3000.0, 3000.0, 500.0]) == [
            True, False, False]
        # [-1, 1, -1]: flipping UAV 0 or UAV 1 orders them; UAV 1's other side has only 500 m
        assert _abreast_flips(rot, [-1, 1, -1], s_alt=[3000.0, 500.0, 3000.0]) == [True, False, False]
        assert _abreast_flips(rot, [-1, 1, -1], s_alt=[500.0, 3000.0, 3000.0]) == [False, True, False]


def _numpy_ordered_rows(pos, psi, part, turn, can, s_own, s_alt) -> np.ndarray:
    """The NumPy solve of ``ordered_turns`` before it was compiled (92d714b's ``_ordered_rows``), the reference."""
    b, n = turn.shape
    ref = np.arctan2(np.where(part, np.sin(psi), 0.0).sum(1), np.where(part, np.cos(psi), 0.0).sum(1))[:, None]
    y = np.where(part, np.cos(ref) * pos[..., 1] - np.sin(ref) * pos[..., 0], -np.inf)     # left of the mean track
    pair = part[:, :, None] & part[:, None, :] & (y[:, :, None] > y[:, None, :])            # i left of j
    cross = (pair & (turn[:, :, None] < 0) & (turn[:, None, :] > 0)).any((1, 2))
    rank = np.argsort(np.argsort(-y, axis=1, kind="stable"), axis=1)                        # 0: leftmost
    cand = np.where(rank[:, None, :] < np.arange(n + 1)[None, :, None], 1, -1)              # (B,C,N)
    changed = part[:, None] & (cand != turn[:, None])
    valid = cross[:, None] & ~(changed & ~can[:, None]).any(-1)
    n_changed = np.where(valid, changed.sum(-1), n + 1)
    s_min = np.where(part[:, None], np.where(changed, s_alt[:, None], s_own[:, None]), np.inf).min(-1)
    score = np.where(n_changed == n_changed.min(-1, keepdims=True), np.clip(s_min, -1e300, 1e300), -np.inf)
    best = np.argmax(score, axis=-1)
    return valid[np.arange(b), best][:, None] & changed[np.arange(b), best]


@pytest.mark.parametrize("n", [1, 2, 3, 5, 6, 7, 8, 9, 12, 17, 130])
def test_compiled_ordered_turns_flip_as_the_numpy_solve(n):
    """ordered_turns (compiled, only the envs with a participant allowed to flip solved) flips the UAVs the NumPy
    solve of the whole batch flips, on random crossing turns with half the envs without such a UAV, ties of
    position and margin, and margins that are infinite or NaN (N = 1..130: NumPy's row sums change their order
    at 8 and 128 terms)."""
    rng = np.random.default_rng(5 + n)
    b = 400 if n < 100 else 40
    pos, psi = rng.normal(0.0, 3000.0, (b, n, 3)), rng.uniform(-np.pi, np.pi, (b, n))
    pos[::7, :, :2] = np.round(pos[::7, :, :2] / 2000.0) * 2000.0                     # ties of the lateral offset
    psi[::7] = 0.0
    part, turn = rng.random((b, n)) < 0.8, rng.choice([-1, 1], (b, n))
    can = part & (rng.random((b, n)) < (0.6 if n < 8 else 1.0)) & (rng.random((b, 1)) < 0.5)  # many: all may
    s_own, s_alt = rng.normal(2000.0, 1000.0, (b, n)), rng.normal(2000.0, 1000.0, (b, n))
    s_alt[::5] = np.round(s_alt[::5] / 1000.0) * 1000.0                               # ties of the score
    s_alt[3::11, 0], s_own[4::13, -1], s_alt[5::17, -1] = np.inf, -np.inf, np.nan
    with np.errstate(invalid="ignore"):
        want = _numpy_ordered_rows(pos, psi, part, turn, can, s_own, s_alt)
    got = ordered_turns(pos, psi, part, turn, can, s_own, s_alt)
    assert got.dtype == bool and got.shape == (b, n)
    np.testing.assert_array_equal(got, want)
    if n > 1:
        assert got.any(1).sum() > b // 40 and not got[~(part & can).any(1)].any()


def test_pairwise_sum_sums_as_numpy_row_sums():
    """The ordered split's mean heading sums as NumPy sums a row (its pairwise order: in order below 8 terms,
    8 running sums to 128, halves above), bit for bit (additions only), signed zeros included."""
    from baselines.expert_kernels import _pairwise_sum

    rng = np.random.default_rng(8)
    for n in [*range(1, 40), 127, 128, 129, 136, 255, 256, 300, 1000]:
        a = np.sin(rng.normal(size=(6, n)) * 3.0) * 10.0 ** rng.integers(-8, 8, size=(6, n))
        a[rng.random((6, n)) < 0.2] = 0.0
        a[rng.random((6, n)) < 0.1] = -0.0
        a[0] = -0.0
        want = a.sum(1)
        got = np.array([0.0 + _pairwise_sum(row, 0, n) for row in a])
        assert np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want)), n


def _numpy_groups(episode, event, plane, turn, lead0, m_group, m_main, m_split):
    """The NumPy grouping of ``CollisionConeExpert._group`` before it was compiled (44bb953), the reference."""
    env = np.arange(episode.shape[0])
    key = np.where(plane == H, 1 + (turn[H] > 0),
                   np.where(plane == V, 3 + (turn[V] > 0), 5 + 2 * (turn[H] > 0) + (turn[V] > 0)))
    key = np.where(episode, key, 0)
    env_event = event.any(1)
    same_new = (key[:, :, None] == key[:, None, :]) & episode[:, None, :]
    counts = np.where(episode, same_new.sum(-1), -1)
    main_idx = np.where(episode[env, lead0], lead0, np.argmax(counts, axis=1))
    main_new = key[env, main_idx]
    group = np.where(env_event[:, None] & episode, key, m_group)
    main = np.where(env_event, main_new, m_main)
    split = m_split | (env_event[:, None] & episode & (key != main_new[:, None]))
    same = (group[:, :, None] == group[:, None, :]) & (group > 0)[:, :, None]
    group = np.where((same & episode[:, None, :]).any(-1), group, 0)
    main = np.where(((group == main[:, None]) & episode).any(-1), main, 0)
    split &= episode.any(1, keepdims=True)
    return group, main, split


def test_compiled_groups_equal_the_numpy_grouping():
    """groups (compiled) gives the NumPy grouping's keys, main keys and split flags, dtypes too, on random
    episodes, events, planes, turns and memories (N = 1..6), and leaves its inputs as they were."""
    from baselines.expert_rules import groups

    rng = np.random.default_rng(11)
    for n in range(1, 7):
        b = 300
        episode = rng.random((b, n)) < 0.6
        event = episode & (rng.random((b, n)) < 0.3)
        plane = np.where(episode, rng.integers(0, 3, (b, n)), -1)
        turn = rng.choice([-1, 1], (2, b, n))
        lead0 = rng.integers(0, n, b)
        m_group = np.where(rng.random((b, n)) < 0.5, rng.integers(1, 9, (b, n)), 0)
        m_main, m_split = rng.integers(0, 9, b), rng.random((b, n)) < 0.2
        before = [a.copy() for a in (m_group, m_main, m_split)]
        got = groups(episode, event, plane, turn, lead0, m_group, m_main, m_split)
        want = _numpy_groups(episode, event, plane, turn, lead0, m_group, m_main, m_split)
        for g, w in zip(got, want):
            assert g.dtype == w.dtype
            np.testing.assert_array_equal(g, w)
        assert all(np.array_equal(a, c) for a, c in zip((m_group, m_main, m_split), before))
        assert (got[0] > 0).any() and (got[1] > 0).any()
