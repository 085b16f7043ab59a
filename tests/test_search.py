"""The search policy (baselines/search.py): avoidance, commitment, formation keeping."""

import dataclasses

import numpy as np
import pytest
from policy_helpers import GOAL_BEHIND, env_of, fly, goal_behind, random_env, sign_changes, single

from baselines import ExpertConfig, search
from baselines.expert import nominal_guidance
from baselines.policy import ExpertPolicy
from baselines.search import SearchConfig, SearchPolicy, _margin
from baselines.search_model import clears, forward_model, nearest
from baselines.simple import GoalPolicy
from training.batch_runs import draw_batch, generator
from training.runner import run_entries, run_suite_entries
from uav_formation_env import ScenarioConfig
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.config import PerturbationConfig
from uav_formation_env.formation import slot_offsets
from uav_formation_env.scenarios import make_scenario
from uav_formation_env.suites import base_config, load_suite


def test_search_avoids_a_faster_crossing_obstacle_the_spec_expert_loses():
    """Spec section 9's failure: an obstacle at 1.5 x the UAV's speed crossing from the left onto
    the UAV's path. The spec-5 expert's tangent law loses separation; the search keeps more than
    d_C and reaches the goal, and so does the default expert since its reachable escape (issue 12)."""
    v, t_c = 56.0, 110.0
    vel = np.array([0.0, -1.5 * v, 0.0])
    sc = single(np.array([v * t_c, 0.0, 0.0]) - vel * t_c, vel, goal=(20000.0, 0.0, 0.0), t_end=500.0)
    d_c = base_config({}).sensor.d_c
    spec, _, _, _ = fly(ExpertPolicy(ExpertConfig.paper()), env_of([sc]))
    exp, _, _, _ = fly(ExpertPolicy(), env_of([sc]))
    srch, _, _, _ = fly(SearchPolicy(), env_of([sc]))
    assert spec[0]["separation_loss_obstacle"] == 1 and spec[0]["min_separation_obstacle_m"] < d_c
    assert exp[0]["separation_loss_obstacle"] == 0 and exp[0]["min_separation_obstacle_m"] > d_c
    assert srch[0]["success"] and srch[0]["min_separation_obstacle_m"] > d_c


def test_search_commits_to_its_manoeuvres():
    """Over 150 s of 8 encounters with 2-4 obstacles each, the search's turn rate reverses far
    less often than the spec-5 expert's, whose most-demanding-obstacle rule chatters (measured: 3.1
    against 12.4 reversals per UAV, at most 12); the expert's side latch and joint escape (issue 12)
    chatter less than spec 5 too (measured: 1.0)."""
    seeds = list(range(100, 108))
    counts = {}
    for name, policy in (("search", SearchPolicy()), ("spec", ExpertPolicy(ExpertConfig.paper())),
                         ("expert", ExpertPolicy())):
        env = random_env(seeds)
        real = [(b, i) for b in range(len(seeds)) for i in range(env.scenarios[b].n_uavs)]
        _, _, rate, _ = fly(policy, env, decisions=300)
        counts[name] = np.array([sign_changes(rate[:, b, i]) for b, i in real])
    assert counts["search"].mean() < 0.5 * counts["spec"].mean()
    assert counts["expert"].mean() < 0.5 * counts["spec"].mean()
    assert counts["search"].max() <= 25


def test_search_keeps_the_formation_apart_and_flies_nominal_when_calm():
    """A 3-UAV triangle meeting a head-on obstacle: no loss of separation (obstacle or friendly)
    and, before anything is detected, exactly the GoalPolicy's actions."""
    slots = slot_offsets("triangle", 3, 1800.0)
    sc = ScenarioConfig(name="triangle_head_on", uav_pos=slots, uav_psi=np.zeros(3), uav_gamma=np.zeros(3),
                        obs_pos=np.array([[16000.0, 300.0, 0.0]]), obs_vel=np.array([[-56.0, 0.0, 0.0]]),
                        goal=np.array([25000.0, 0.0, 0.0]), slots=slots, t_end=600.0)
    env = env_of([sc])
    srch, goal = SearchPolicy(), GoalPolicy()
    srch.reset(env, np.arange(1))
    d_rg = env.config.sensor.d_rg
    while env.active.any():
        a = srch.act(env, None)
        ws = env.world_state
        if np.linalg.norm(ws.obs_pos[0, 0] - ws.uav_pos[0], axis=-1).min() >= d_rg:
            np.testing.assert_array_equal(a, goal.act(env, None))
        _, _, _, _, info = env.step(a, observe=False)
    m = info["episode_metrics"][0]
    assert m["success"] and m["separation_loss_obstacle"] == 0 and m["separation_loss_friendly"] == 0
    assert m["min_separation_obstacle_m"] > env.config.sensor.d_c
    assert srch.counts["searched"] > 0


def test_search_takes_a_safe_formation_manoeuvre_over_a_split_that_gives_up_the_obstacle_margin():
    """Validation entry 272 (6 UAVs in echelon, 5 obstacles, one 1.5 x faster) at t = 170 s of the
    search's own flight, flown from there. The split was cheaper than the formation manoeuvres, its
    friendly resolution left UAV 3 no candidate safe from both the obstacles and the others' paths,
    and the best-effort re-choice (predicted minimum 2,617-2,804 m) was flown although 8-21 safe
    formation manoeuvres existed: the distance fell to d_C in 28 s (measured before the fix:
    2,898.8 m, a loss). Now the formation manoeuvre is flown and no separation is lost."""
    step = np.array([-1671.3405895814667, 1671.3405895814667, 0.0])
    sc = ScenarioConfig(
        name="validation_272_at_170s", t_end=40.0, goal=np.array([17106.61533224, 0.0, 0.0]),
        slots=np.arange(6)[:, None] * step,
        uav_pos=np.array([[6277.78, 6095.49, 0.0], [3325.5, 5947.19, -2879.49], [4856.35, 7055.5, -97.71],
                          [2859.16, 7620.2, -61.29], [2479.44, 8660.94, 0.0], [1016.19, 7877.81, 0.0]]),
        uav_psi=np.array([0.73, 0.68, 0.89, 0.16, 0.16, -0.01]),
        uav_gamma=np.array([0.0, -0.44, 0.03, -0.02, 0.0, 0.0]),
        obs_pos=np.array([[8134.16, 2275.48, 0.0], [-5116.55, -581.85, 0.0], [-1231.54, -7485.71, 0.0],
                          [6338.08, 1764.96, 0.0], [2730.55, 4319.3, 0.0]]),
        obs_vel=np.array([[51.14, 51.55, 0.0], [-67.75, -4.62, 0.0], [-37.47, -66.37, 0.0], [0.0, 0.0, 0.0],
                          [80.36, 14.22, 0.0]]))
    env = BatchedEnv(sc, 1, base_config({"arrival_rule": "formation"}), labels=False)
    env.reset(observe=False)
    m, _, _, _ = fly(SearchPolicy(), env)
    assert m[0]["separation_loss_obstacle"] == 0 and m[0]["separation_loss_friendly"] == 0
    assert m[0]["min_separation_obstacle_m"] > env.config.sensor.d_c + 100.0


def test_search_split_re_choice_weighs_obstacle_and_friendly_margins_above_their_loss_lines():
    """Validation entry 250 (6 UAVs in echelon, 8 obstacles) at t = 50 s of the search's flight,
    flown for 30 s. No formation manoeuvre was safe; in the split, UAV 5's friendly re-choice had no
    candidate safe from both the obstacles and the others' paths and took the best ratio to the
    thresholds, min(sep / d_req, friendly / 1,000 m): a path predicted 2,740-2,857 m from an
    obstacle (a loss) ranked above one a few hundred metres nearer a UAV but beyond its 500 m loss
    line (measured before the fix: 2,899.5 m, a loss). Scored in margins above the loss lines, no
    separation is lost."""
    step = np.array([-1838.161004732372, -1838.161004732372, 0.0])
    sc = ScenarioConfig(
        name="validation_250_at_50s", t_end=30.0, goal=np.array([15605.872242376237, 0.0, 0.0]),
        slots=np.arange(6)[:, None] * step,
        uav_pos=np.array([[881.98, 2194.4, 0.0], [-1908.53, 416.55, 0.0], [-3281.47, -1840.37, 0.0],
                          [-4373.02, -3658.91, 64.12], [-8511.1, -7724.49, 0.0], [-9149.06, -8660.24, 0.0]]),
        uav_psi=np.array([0.73, 1.9, 1.8, 1.32, -2.61, 3.09]),
        uav_gamma=np.array([0.0, 0.0, 0.0, -0.04, 0.0, 0.0]),
        obs_pos=np.array([[4326.74, -3235.81, 0.0], [3433.55, -337.8, 0.0], [999.68, -3190.9, 0.0],
                          [-10597.53, -11903.05, 0.0], [-3978.98, -9541.48, 0.0], [4703.9, -1271.42, 0.0],
                          [6593.44, 1630.94, 0.0], [4492.91, 545.25, 0.0]]),
        obs_vel=np.array([[24.07, 59.28, 0.0], [-58.8, -17.87, 0.0], [-18.05, 77.24, 0.0], [74.61, 27.49, 0.0],
                          [0.41, 65.07, 0.0], [-33.13, -68.44, 0.0], [0.0, 0.0, 0.0], [-38.5, -0.72, 0.0]]))
    env = BatchedEnv(sc, 1, base_config({"arrival_rule": "formation"}), labels=False)
    env.reset(observe=False)
    m, _, _, _ = fly(SearchPolicy(), env)
    assert m[0]["separation_loss_obstacle"] == 0 and m[0]["separation_loss_friendly"] == 0
    assert m[0]["min_separation_obstacle_m"] > env.config.sensor.d_c + 50.0


def test_search_holds_friendly_separation_when_the_nominal_guidance_crosses_far_from_any_obstacle():
    """A formation whose goal lies behind it, nothing within d_RG: on the nominal guidance (GoalPolicy) the
    leader turns back and the followers, tracking slots that swing round with its heading, cross it and
    lose friendly separation. The search flies the friendly test of its check in open sky too (every
    env with more than one UAV is watched) and arrives with every pair beyond friendly_radius
    (measured: 1,217 / 1,012 / 1,093 m; the goal policy 499-500 m)."""
    fr = base_config({}).episode.friendly_radius
    for shape, goal in GOAL_BEHIND:
        bare, _, _, _ = fly(GoalPolicy(), env_of([goal_behind(shape, goal)]))
        assert bare[0]["separation_loss_friendly"] > 0, shape
        assert bare[0]["friendly_loss_obstacle_m"] > 100e3      # in open sky: the obstacle is 127 km away
        srch = SearchPolicy()
        m, _, _, _ = fly(srch, env_of([goal_behind(shape, goal)]))
        assert m[0]["success"] and m[0]["separation_loss_friendly"] == 0, (shape, goal)
        assert m[0]["min_separation_uav_m"] > 1.5 * fr and m[0]["friendly_loss_obstacle_m"] is None, (shape, goal)
        assert srch.counts["searched"] > 0


def test_search_predicts_the_paths_it_chooses_in_a_split():
    """Every searched plan, flown again by the forward model as chosen (each UAV its own target and hold, the
    followers behind the leader's chosen path), keeps the separations the search read for it. Before the
    split pass a follower's candidate was judged behind a leader flying that same candidate: in a split the
    leader flies its own, and on 250 montecarlo encounters 8,116 followers of 8,351 split plans came nearer an
    obstacle than the search had read (the plan was found unsafe a second later and searched again)."""
    checked = {"split": 0, "uavs": 0}

    class Checked(SearchPolicy):
        def _search(self, rows, slot, model, *args):
            super()._search(rows, slot, model, *args)
            info, alive = self.info, model.alive
            target = info["target"]
            sep, _, _ = model.fly(target[..., :1], target[..., 1:], info["hold"][..., None])
            np.testing.assert_allclose(np.where(alive, nearest(sep)[..., 0], 0.0), np.where(alive, info["sep"], 0.0),
                                       rtol=1e-12)
            checked["split"] += int((info["split"] & (alive.sum(-1) > 1)).sum())
            checked["uavs"] += int(alive.sum())

    run_suite_entries(Checked(), [load_suite("encounters_v1")[j] for j in (1, 9)], workers=1)
    assert checked["split"] >= 20 and checked["uavs"] >= 200



def test_search_keeps_its_margin_from_an_obstacle_while_a_failed_uav_flies_beside_it():
    """The requirement is per obstacle. Two UAVs 1,500 m apart, one fails at the reset (it flies on as an
    obstacle slot, judged at the friendly radius); a head-on obstacle 2,000 m off the other's path, beyond
    the failed UAV. A requirement per UAV (d_C (1 + sep_margin), or the nearest obstacle's distance now if
    less: 1,500 m for every obstacle) lost it (measured: 2,898 m at 119.5 s); now it passes beyond d_C (3,101 m)."""
    slots = np.array([[0.0, 0.0, 0.0], [0.0, 1500.0, 0.0]])
    sc = ScenarioConfig(name="beside_failed", uav_pos=slots, uav_psi=np.zeros(2), uav_gamma=np.zeros(2),
                        obs_pos=np.array([[16000.0, 0.0, 0.0]]), obs_vel=np.array([[-60.0, 0.0, 0.0]]),
                        goal=np.array([40000.0, 0.0, 0.0]), slots=slots, t_end=400.0)
    cfg = dataclasses.replace(base_config({}), perturb=PerturbationConfig(failure_t=0.0))
    env = BatchedEnv(sc, 1, cfg, labels=False)
    env.reset(seeds=[0], observe=False)
    st, f = env.state, int(env._fail_uav[0])
    j = 1 - f
    obs = st.obs_pos.copy()
    obs[0, 0] = st.uav_pos[0, j] + [16000.0, 2000.0 * np.sign(st.uav_pos[0, f, 1] - st.uav_pos[0, j, 1]), 0.0]
    env.state = st.evolve(obs_pos=obs)
    assert np.linalg.norm(env.state.obs_pos[0, 1] - env.state.uav_pos[0, j]) == 1500.0    # the failed UAV
    policy = SearchPolicy()
    policy.reset(env, np.arange(1))
    near = np.inf
    for _ in range(300):           # 150 s: the head-on obstacle passes at about 138 s
        _, _, _, _, info = env.step(policy.act(env, None), observe=False)
        assert info["episode_metrics"][0] is None
        near = min(near, np.linalg.norm(env.state.obs_pos[0, 0] - env.state.uav_pos[0, j]))
    assert near > cfg.sensor.d_c and near < 4000.0, near


def test_search_flies_the_formation_manoeuvre_of_larger_worst_margin_where_nothing_is_safe():
    """Montecarlo encounter 2,796 (seed 0: 4 UAVs, 8 obstacles, label feasible). Where no formation manoeuvre was
    safe, the split was taken whatever its margins, though its friendly re-choice could leave a UAV below its
    obstacle requirement (hemmed in by obstacles and a neighbour's path) while some formation manoeuvre kept every
    UAV farther above its loss lines: the encounter lost friendly separation (measured before: 497.8 m). Now,
    checked on every search: such a split is taken only if no formation manoeuvre keeps a larger worst margin
    above the loss lines (``_margin``), and one was flown instead at least once; the encounter keeps every pair
    beyond friendly_radius (measured: 673 m)."""
    gen = generator("encounters_v1", None)
    entry = draw_batch(0, 2, 797, gen, 2000, label=False)[0][796]
    seen = {"lost split": 0, "instead": 0}

    class Checked(SearchPolicy):
        def _search(self, rows, slot, model, tpsi, tgam, hold, req, fr_safe, *args):
            super()._search(rows, slot, model, tpsi, tgam, hold, req, fr_safe, *args)
            info, alive = self.info, model.alive
            ch = info["choice"][..., None]
            pick = lambda a: np.ascontiguousarray(np.take_along_axis(a, ch, 2))
            sep, fr, _ = model.fly(pick(tpsi), pick(tgam), pick(hold))           # the chosen paths, together
            kept = (clears(sep, np.take_along_axis(req, ch[..., None], 2)) | ~alive[..., None]).all((1, 2))
            formation = alive.sum(-1) > 1
            split, none_safe = info["split"] & formation, ~np.isfinite(info["best_formation_cost"]) & formation
            worst = lambda s, f: np.where(alive[..., None], _margin(model, nearest(s), f, fr_safe), np.inf).min(1)
            sep_all, fr_all, _ = model.fly(tpsi, tgam, hold)                        # every formation manoeuvre
            lost = split & ~kept & none_safe          # a split that gave up a UAV's obstacle margin
            assert (worst(sep, fr)[lost, 0] >= worst(sep_all, fr_all)[lost].max(-1) - 1e-9).all()
            seen["lost split"] += int(lost.sum())
            seen["instead"] += int((none_safe & ~split).sum())

    rows = run_suite_entries(Checked(), [entry], workers=1)
    assert entry[0].n_uavs == 4 and seen["instead"] >= 1, seen
    assert rows[0]["separation_loss_friendly"] == 0 and rows[0]["separation_loss_obstacle"] == 0
    assert rows[0]["min_separation_uav_m"] > base_config({}).episode.friendly_radius + 100.0


def test_search_moves_the_partner_of_a_boxed_follower_in_a_split():
    """Montecarlo encounters (seed 0) where a split's re-chooser had no candidate safe from both the obstacles and
    its partner's path, and flew a best effort that its own prediction put within friendly_radius of the partner:
    18,863 (4 UAVs, 6 obstacles, the partner a follower) and 506 (4 UAVs, 8 obstacles, the partner the leader);
    measured before, friendly losses at 496.4 and 499.5 m. Now the partner moves too (a follower: every pair of
    its safe candidates and the boxed UAV's; the leader: the split flown again behind its other safe candidates).
    Checked on every search where a leader's
    alternative was taken: the chosen paths flown together keep every UAV above its obstacle requirement and
    every pair beyond fr_safe. Both encounters keep every pair beyond friendly_radius."""
    gen = generator("encounters_v1", None)
    seen = {"give way": 0, "lead yields": 0}
    give_way, lead_yield = search._give_way, search._lead_yield

    def counted_give_way(*args):
        solved = give_way(*args)
        seen["give way"] += int(solved.sum())
        return solved

    def counted_lead_yield(flown, behind, sub, stuck, picked, *args):
        before = picked[1].copy()
        lead_yield(flown, behind, sub, stuck, picked, *args)
        seen["lead yields"] += int((picked[1][:, 0] != before[:, 0]).sum())
        seen["yielded"] = sub[picked[1][:, 0] != before[:, 0]]

    class Checked(SearchPolicy):
        def _search(self, rows, slot, model, tpsi, tgam, hold, req, fr_safe, *args):
            seen["yielded"] = np.zeros(0, int)
            super()._search(rows, slot, model, tpsi, tgam, hold, req, fr_safe, *args)
            y, alive = seen["yielded"], model.alive[seen["yielded"]]
            if y.size:
                assert self.info["split"][y].all()
                ch = self.info["choice"][y][..., None]
                pick = lambda a: np.ascontiguousarray(np.take_along_axis(a[y], ch, 2))
                sep, fr, _ = model.take(y).fly(pick(tpsi), pick(tgam), pick(hold))
                assert (clears(sep, np.take_along_axis(req[y], ch[..., None], 2)) | ~alive[..., None, None]).all()
                assert ((fr[..., 0] >= fr_safe) | ~alive).all()

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(search, "_give_way", counted_give_way)
        mp.setattr(search, "_lead_yield", counted_lead_yield)
        for idx, key in ((18863, "give way"), (506, "lead yields")):
            entry = draw_batch(0, idx // 1000, 1000, gen, idx // 1000 * 1000, label=False)[0][idx % 1000]
            n0 = seen[key]
            row = run_suite_entries(Checked(), [entry], workers=1)[0]
            assert seen[key] > n0, (idx, seen)
            assert row["separation_loss_friendly"] == 0, (idx, row["min_separation_uav_m"])
            assert row["min_separation_uav_m"] > base_config({}).episode.friendly_radius + 100.0, idx


def test_search_keeps_a_noise_margin_from_what_it_sees_under_sensing_noise():
    """Under 800 m of tracked sensing noise (the noise_tracked sweep's factor 8) every obstacle requirement grows by
    ``noise_margin`` stds of the seen position. A single UAV of a validation draw (seed 5, not a published one,
    encounter 65) lost separation at 2,899.6 m without it (noise_margin 0) and arrives with the default 2 (2,977.9
    m). The requirement is r + 2 sigma per obstacle, capped at the distance now; without noise nothing changes."""
    from training.sweep import PARAMS, encounter_seed

    gen = generator("encounters_v1")
    entries, _ = draw_batch(5, 6, 10, gen, 60)
    sc = dataclasses.replace(entries[5][0], info={**entries[5][0].info, "seed": encounter_seed(5, 65)})
    config = base_config({**gen["overrides"], **PARAMS["noise_tracked"][3](8.0)})
    bare, kept = (run_entries(SearchPolicy(SearchConfig(noise_margin=k)), [sc], config)[0] for k in (0.0, 2.0))
    assert bare["separation_loss_obstacle"] and bare["min_separation_obstacle_m"] < 2900.0
    assert not kept["separation_loss"] and kept["success"], kept["end_reason"]
    assert SearchConfig().noise_margin == 2.0
    # the requirement itself
    env = BatchedEnv("paper_iv_b", 1, config=make_scenario("paper_iv_b", noise_pos=500.0, track=True))
    env.reset(seeds=[0], observe=False)
    pol = SearchPolicy()
    pol.reset(env, np.arange(1))
    ws, c = env.world_state, pol.config
    det = np.ones((1, env.k_max), bool)
    psi, gam = nominal_guidance(ws, env.config, c.freeze_radius)
    noisy, _ = forward_model(ws, np.arange(1), det, psi, gam, env.config, c, env.obstacle_position_std)
    plain, _ = forward_model(ws, np.arange(1), det, psi, gam, env.config, c)
    r = np.array([3000.0, 3500.0])
    d_now = plain.obstacle_distances()[:, :, None, :]
    np.testing.assert_array_equal(plain.requirement(r), np.minimum(r[:, None], d_now))
    np.testing.assert_allclose(noisy.requirement(r), np.minimum(r[:, None] + 2.0 * 500.0, d_now))
    np.testing.assert_array_equal(noisy.take(np.zeros(2, int)).requirement(r), noisy.requirement(r)[[0, 0]])
    quiet = BatchedEnv("paper_iv_b", 1)
    assert quiet.obstacle_position_std is None
