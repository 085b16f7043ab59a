"""The observation (uav_formation_env/observations.py): entries by hand, layout, ranges, resolution."""

import numpy as np
import pytest

import uav_formation_env as ufe
from uav_formation_env.batch_env import BatchedEnv, random_config
from uav_formation_env.config import EncounterConfig
from uav_formation_env.observations import ObsLayout


def _random_actions(env, rng):
    return {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}


@pytest.mark.parametrize("n_envs", [1, 3])
def test_observation_entries_by_hand(n_envs):
    """Two UAVs flying north (+y), four obstacles: every entry of UAV 0's observation by hand.

    The heading frame is (forward, left, up); facing +y, forward is +y and left is -x. Obstacles
    0 and 1 tie at 5,000 m (index order decides), obstacle 2 is nearer, obstacle 3 is beyond
    d_RG = 6,000 m of both UAVs (not detected: its slot is zeros).
    """
    v, d_rg = 56.0, 6000.0
    p_sc, w_sc = 4 * d_rg, 2.5 * v  # ObsConfig position_scale, velocity_scale
    sc = ufe.ScenarioConfig(
        name="by_hand", uav_pos=np.array([[0.0, 0, 0], [-300.0, 0, 0]]), uav_psi=np.full(2, np.pi / 2),
        uav_gamma=np.zeros(2), obs_pos=np.array([[0.0, 5000, 0], [5000.0, 0, 0], [0.0, 3000, 400], [0, -9000.0, 0]]),
        obs_vel=np.array([[0.0, -10, 0], [0.0, 0, 0], [20.0, 0, 0], [0, 0, 0]]), goal=np.array([0.0, 50000, 0]),
        slots=np.array([[0.0, 0, 0], [0.0, 300, 0]]))
    env = BatchedEnv(sc, n_envs, labels=False)
    obs = env.reset()
    assert obs.dtype == np.float32 and obs.shape == (n_envs, 2, env.layout.size)
    o, lay = obs[-1, 0], env.layout
    near = lambda got, want: np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    near(o[lay["own"]], [0, 1, 0, 0])
    near(o[lay["goal"]], [1, 0, 0, 50000 / (10 * d_rg)])
    near(o[lay["slot"]], [0, 0, 0, 1])  # the leader sits in its own slot
    # obstacle 2 (forward 3000, up 400; closing at 56 m/s, drifting right at 20 m/s), then 0, then 1
    near(o[lay["obstacle", 0]], [3000 / p_sc, 0, 400 / p_sc, -56 / w_sc, -20 / w_sc, 0, np.hypot(3000, 400) / p_sc, 1])
    near(o[lay["obstacle", 1]], [5000 / p_sc, 0, 0, -66 / w_sc, 0, 0, 5000 / p_sc, 1])
    near(o[lay["obstacle", 2]], [0, -5000 / p_sc, 0, -56 / w_sc, 0, 0, 5000 / p_sc, 1])
    near(o[lay["obstacle", 3]], np.zeros(8))
    near(o[lay["other", 0]], [0, 300 / p_sc, 0, 0, 0, 0, 300 / p_sc, 1])
    near(o[lay["other"]][8:], 0.0)  # other slots beyond N - 1 are empty
    near(obs[-1, 1][lay["slot"]], [0, 0, 0, 0])  # UAV 1 is in its slot, not the leader
    np.testing.assert_array_equal(obs[0], obs[-1])  # every env the same
    # a UAV that is not observed is all zeros, and the others stop seeing it
    masked = env.observe(mask=np.array([[True, False]] * n_envs))
    assert not masked[:, 1].any() and not masked[:, 0][:, lay["other"]].any()
    np.testing.assert_array_equal(masked[:, 0, lay["obstacle"]], obs[:, 0, lay["obstacle"]])
    np.testing.assert_array_equal(env.observe(mask=np.array([[True, False]])), masked)  # (1, N) broadcasts
    with pytest.raises(ValueError, match=r"mask must have shape \(B, N\)"):
        env.observe(mask=np.ones((n_envs, 3), bool))


def test_obs_layout_names_and_table():
    layout = ObsLayout(k_obstacles=4, n_others=5, cone_features=True)
    assert layout.size == 4 + 4 + 4 + 4 * 8 + 4 * 5 + 5 * 8
    assert layout["obstacle", 1] == slice(12 + 8, 12 + 16)
    with pytest.raises(KeyError):
        layout["nope"]
    assert "`cone`" in layout.table()


def test_slot_block_is_formation_slot_positions_in_the_heading_frame():
    """The observation writes formation.slot_positions out in its kernel: the two agree."""
    from uav_formation_env.formation import slot_positions

    env = BatchedEnv("random", 8, labels=False, encounter=EncounterConfig(n_uavs=(2, 6)))
    env.reset(seeds=list(range(8)))
    rng = np.random.default_rng(0)
    for _ in range(5):  # the formation turns and spreads
        env.step(rng.uniform(-1, 1, (8, env.n_max, 2)))
    st = env.state
    obs = env.observe(mask=np.ones_like(st.alive))  # every slot, leader UAV 0
    want = slot_positions(st.uav_pos[:, 0], st.uav_psi[:, 0], st.slots - st.slots[:, :1]) - st.uav_pos
    c, s = np.cos(st.uav_psi), np.sin(st.uav_psi)
    frame = np.stack([c * want[..., 0] + s * want[..., 1], c * want[..., 1] - s * want[..., 0], want[..., 2]], -1)
    p_sc = env.config.obs.position_scale * env.config.sensor.d_rg
    np.testing.assert_allclose(obs[..., env.layout["slot"]][..., :3], np.clip(frame / p_sc, -1, 1), atol=1e-6)


def test_fast_closing_speeds_stay_distinct_in_the_observation():
    """Relative velocities are scaled by 2.5 v: head-on obstacles at 0.3, 1.0 and 1.5 v differ."""
    feats = []
    for speed in (16.8, 56.0, 84.0):
        sc = ufe.ScenarioConfig(name="head_on", uav_pos=np.zeros((1, 3)), uav_psi=np.zeros(1), uav_gamma=np.zeros(1),
                                obs_pos=np.array([[5000.0, 0, 0]]), obs_vel=np.array([[-speed, 0, 0]]),
                                goal=np.array([30000.0, 0, 0]), slots=np.zeros((1, 3)))
        env = BatchedEnv(sc, 1, labels=False)
        obs = env.reset()[0, 0]
        feats.append(obs[env.layout["obstacle", 0]][3])  # forward relative velocity
    assert feats[0] > feats[1] > feats[2] >= -1.0  # 1.5 v head-on closes at exactly 2.5 v


def test_obs_in_space_over_3000_steps():
    env = ufe.parallel_env("random", config=ufe.make_scenario("paper_iv_b", decision_interval=4,
                                                              cone_features=True))
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    space = env.observation_space("uav_0")
    steps = episodes = 0
    while steps < 3_000:
        for o in obs.values():
            assert space.contains(o)
        obs, rew, term, trunc, infos = env.step(_random_actions(env, rng))
        assert all(np.isfinite(r) for r in rew.values())
        for info in infos.values():
            assert all(np.isfinite(v) for v in info["reward_terms"].values())
        steps += 1
        if not env.agents:
            episodes += 1
            obs, _ = env.reset()
    assert episodes > 5


def _margin_scenario():
    """One UAV flying +x at 56 m/s; obstacles: closing from the side, in the band but receding, undetected."""
    return ufe.ScenarioConfig(
        name="margins", uav_pos=np.zeros((1, 3)), uav_psi=np.zeros(1), uav_gamma=np.zeros(1),
        obs_pos=np.array([[3000.0, 3050, 0], [-100.0, 3100, 0], [9000.0, 0, 0]]),
        obs_vel=np.array([[-44.0, 0, 0], [0.0, 0, 0], [0.0, 0, 0]]), goal=np.array([50000.0, 0, 0]),
        slots=np.zeros((1, 3)))


def test_margin_block_by_hand():
    """(d - d_C) / (0.1 d_C), (CPA - d_C) / (0.1 d_C), t_CPA / 60 s, clipped, nearest obstacle first.

    d_C = 2,900 m, so 0.1 d_C = 290 m. Obstacle 1 (at (-100, 3100), behind and receding): not closing,
    its CPA is now, t = 0. Obstacle 0 (closing at 100 m/s along x, 3,050 m abeam): CPA 3,050 m in 30 s.
    Obstacle 2 is beyond d_RG: zeros.
    """
    env = BatchedEnv(_margin_scenario(), 1, config=random_config(margin_features=True), labels=False)
    o, lay = env.reset()[0, 0], env.layout
    assert [b[0] for b in lay.blocks] == ["own", "goal", "slot", "obstacle", "margin", "other"]
    d1 = np.hypot(100.0, 3100.0)
    np.testing.assert_allclose(o[lay["margin", 0]], [(d1 - 2900) / 290, (d1 - 2900) / 290, 0.0], rtol=1e-6)
    np.testing.assert_allclose(o[lay["margin", 1]], [1.0, (3050 - 2900) / 290, 30 / 60], rtol=1e-6)
    np.testing.assert_array_equal(o[lay["margin", 2]], 0.0)
    np.testing.assert_array_equal(o[lay["margin", 3]], 0.0)   # no fourth obstacle


def test_margin_block_goes_negative_inside_d_c_and_clips():
    """An obstacle 2,755 m ahead, head-on: d and CPA are 0.5 band below d_C; the CPA is the collision (clipped -1)."""
    sc = ufe.ScenarioConfig(name="inside", uav_pos=np.zeros((1, 3)), uav_psi=np.zeros(1), uav_gamma=np.zeros(1),
                            obs_pos=np.array([[2755.0, 0, 0]]), obs_vel=np.array([[-56.0, 0, 0]]),
                            goal=np.array([50000.0, 0, 0]), slots=np.zeros((1, 3)))
    env = BatchedEnv(sc, 1, config=random_config(margin_features=True), labels=False)
    o = env.reset()[0, 0]
    np.testing.assert_allclose(o[env.layout["margin", 0]], [-0.5, -1.0, 2755 / 112 / 60], rtol=1e-6)


def test_margin_flag_off_is_bit_identical_and_on_only_adds_its_block():
    """With margin_features off the observation is the one of before (no margin block); with it on, every
    other entry is bit for bit the same, over random flights with cone features."""
    enc = EncounterConfig(n_uavs=(1, 6), n_obstacles=(1, 8))
    base = random_config(cone_features=True)
    envs = [BatchedEnv("random", 6, base.replace(margin_features=m), enc, labels=False) for m in (False, True)]
    assert ObsLayout.from_config(base) == ObsLayout(4, 5, True)   # the default layout keeps its size
    rng = np.random.default_rng(3)
    obs = [e.reset(seeds=list(range(6))) for e in envs]
    lay = envs[1].layout
    keep = np.ones(lay.size, bool)
    keep[lay["margin"]] = False
    seen = 0
    for _ in range(60):
        np.testing.assert_array_equal(obs[1][..., keep], obs[0])
        seen += int(np.abs(obs[1][..., lay["margin"]]).sum() > 0)
        a = rng.uniform(-1, 1, (6, envs[0].n_max, 2))
        obs = [e.step(a)[0] for e in envs]
    assert seen > 0


def test_margin_features_must_be_a_bool():
    with pytest.raises(ValueError, match=r"ObsConfig\.margin_features.*True or False"):
        random_config(margin_features="yes")


def test_cone_block_is_the_readme_formula_of_the_full_cone_analysis():
    """Each observed obstacle's cone entries are phi_s_H / pi, beta_H / (pi/2), d_p sin|phi| / d_RG, S_H / d_RG and
    S_V / d_RG (0 where undefined) of the heading plane's full cone analysis (d_g = 1.05 d_C, no cone merged),
    over random flights; the obstacle of an item found by its distance entry."""
    from uav_formation_env.cones import analyze_cones, relative_geometry

    enc = EncounterConfig(n_uavs=(1, 1), n_obstacles=(1, 3), max_encounter_time=100.0, goal_margin=20.0)
    cfg = random_config(cone_features=True)
    env = BatchedEnv("random", 8, cfg, enc, labels=False)
    obs, lay, r0 = env.reset(seeds=list(range(40, 48))), env.layout, cfg.sensor.d_rg
    p_sc = r0 * cfg.obs.position_scale
    rng = np.random.default_rng(5)
    checked = s_seen = 0
    for _ in range(80):
        ws = env.world_state
        geo = relative_geometry(ws)
        cone = analyze_cones(ws, geo, np.zeros(geo.dist.shape, bool), cfg.sensor.d_c, 1.05 * cfg.sensor.d_c,
                             cfg.dynamics)
        want = np.stack([cone.phi_s[0] / np.pi, cone.beta[0] / (np.pi / 2), cone.d_p[0] * np.sin(cone.aphi[0]) / r0,
                         np.nan_to_num(cone.s_paper[0] / r0), np.nan_to_num(cone.s_paper[1] / r0)], -1)
        for b in np.nonzero(env.active[:, 0])[0]:
            for r in range(lay.k_obstacles):
                item = obs[b, 0, lay["obstacle", r]]
                got = obs[b, 0, lay["cone", r]]
                if item[7] == 0:
                    assert not got.any()
                    continue
                j = np.argmin(np.abs(geo.dist[b, 0] / p_sc - item[6]) + 1e9 * ~ws.obs_mask[b])
                np.testing.assert_allclose(got, np.clip(want[b, 0, j], -1, 1), rtol=1e-6, atol=1e-7)
                checked += 1
                s_seen += int(got[3] != 0)
        obs = env.step(rng.uniform(-0.3, 0.3, (8, env.n_max, 2)))[0]
    assert checked > 100 and s_seen > 10
