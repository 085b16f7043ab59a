"""Benchmark v1 rules: the formation arrival rule, the end reasons, the v0 rules reproduced exactly, the
time limit, and the honesty of the labels."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from training import metrics
from uav_formation_env import suites as S
from uav_formation_env.batch_env import BatchedEnv, end_reason, random_config
from uav_formation_env.config import EncounterConfig, EpisodeConfig, ScenarioConfig
from uav_formation_env.dynamics import attitude_rates, euler_step, velocity
from uav_formation_env.reachability import manoeuvres
from uav_formation_env.scenarios import sample_encounter

STREAM = Path(__file__).parent / "data" / "v0_stream.json"


def v0_stream(config, decisions=400, **enc_kw):
    """Observation and reward sums, terminations and episode metrics of 4 random formations flown with
    slow sinusoidal rate commands, ended envs reset (recorded in STREAM before the v1 rules existed)."""
    enc = EncounterConfig(n_uavs=(2, 4), n_obstacles=(0, 2), max_encounter_time=120.0, goal_margin=20.0, **enc_kw)
    env = BatchedEnv("random", 4, config, encounter=enc, labels=False)
    env.reset(seeds=[11, 12, 13, 14])
    phase = np.random.default_rng(5).uniform(0, 2 * np.pi, (4, env.n_max, 2))
    out = {"obs": [], "reward": [], "term": [], "trunc": [], "metrics": []}
    for k in range(decisions):
        obs, r, te, tr, info = env.step(0.1 * np.sin(0.05 * k + phase))
        out["obs"].append(obs.astype(np.float64).sum(axis=(1, 2)).tolist())
        out["reward"].append(r.sum(-1).tolist())
        out["term"].append(te.astype(int).tolist())
        out["trunc"].append(tr.astype(int).tolist())
        out["metrics"] += [info["episode_metrics"][b] for b in info["ended"]]
        if len(info["ended"]):
            env.reset(rows=info["ended"])
    return out


def test_own_goal_rule_reproduces_the_v0_stream():
    """Under the v0 rules (own-goal arrival, 1.3 x + 60 s) the env gives what it gave before v1 (bit-identical
    on the recording CPU; 1e-9 relative elsewhere, where NumPy's SIMD paths move the last bits)."""
    ref = json.loads(STREAM.read_text())
    got = v0_stream(random_config(arrival_rule="own_goal", collision=100.0), time_limit=(1.3, 60.0))  # v0 weights
    assert got["term"] == ref["term"] and got["trunc"] == ref["trunc"]
    for key in ("obs", "reward"):
        np.testing.assert_allclose(got[key], ref[key], rtol=1e-9, atol=1e-9)
    assert len(got["metrics"]) == len(ref["metrics"]) == 7
    for g, w in zip(got["metrics"], ref["metrics"]):
        assert set(g) - set(w) == {"end_reason", "friendly_loss_obstacle_m"}     # the only new keys
        for k, v in w.items():
            if k in ("approach", "speed_ratio") and isinstance(v, list):   # now padded to the obstacle slots
                assert g[k][:len(v)] == v and all(x is None for x in g[k][len(v):]), k
            elif isinstance(v, float):
                assert g[k] == pytest.approx(v, rel=1e-9), k
            else:
                assert g[k] == v, k


def formation(offsets, goal_x=5000.0, t_end=150.0, obstacles=(), psi=None):
    """A 3-UAV V-ish formation flying +x (slots (-1000, +-1000)) with UAV i displaced by offsets[i] from its slot."""
    slots = np.array([[0.0, 0, 0], [-1000.0, 1000, 0], [-1000.0, -1000, 0]])[:len(offsets)]
    k = len(obstacles)
    return ScenarioConfig(name="crafted", uav_pos=slots + np.asarray(offsets, float),
                          uav_psi=np.zeros(len(offsets)) if psi is None else np.asarray(psi, float),
                          uav_gamma=np.zeros(len(offsets)), obs_pos=np.array(obstacles, float).reshape(k, 3),
                          obs_vel=np.zeros((k, 3)), goal=np.array([goal_x, 0.0, 0.0]), slots=slots, t_end=t_end)


def fly(sc, rule="formation"):
    """Straight flight (zero rate commands): (decision at which each UAV arrived, -1 never; episode metrics)."""
    env = BatchedEnv(sc, 1, random_config(arrival_rule=rule), labels=False)
    env.reset()
    when, k = np.full(sc.n_uavs, -1), 0
    while env.active.any():
        _, _, _, _, info = env.step(np.zeros((1, env.n_max, 2)))
        when[(when < 0) & info["arrived"][0, :sc.n_uavs]] = k
        metrics, k = info["episode_metrics"][0], k + 1
    return when, metrics


def test_follower_in_its_slot_arrives_with_its_leader():
    # follower 1 is 300 m off its slot (inside max(500 m, 0.25 x 1,414 m)), follower 2 800 m (outside)
    sc = formation([[0, 0, 0], [0, 300, 0], [0, -800, 0]])
    when, m = fly(sc)
    assert when[0] >= 0 and when[1] == when[0]          # arrives in the leader's step
    assert when[2] == -1 and m["end_reason"] == "timeout" and not m["success"]
    assert m["episode_length_s"] == 150.0               # the far follower flew on until the time limit
    own, m_own = fly(sc, "own_goal")
    assert own[0] == when[0] and own[1] > own[0]        # v0: 300 m off its track, it reaches its goal later
    assert own[2] == -1 and m_own["end_reason"] == "timeout"


def test_follower_reaching_its_slot_after_its_leader_arrives_then():
    """The slots around the arrived leader are computed once, where it arrived (it stays there):
    formation.slot_positions; a follower drifting into its slot later arrives in that step."""
    from uav_formation_env.formation import slot_positions

    sc = formation([[0, 0, 0], [-700, 0, 0]])          # 700 m behind its slot: in it 4 s after the leader stops
    when, m = fly(sc)
    assert 0 <= when[0] < when[1] and m["success"] and m["end_reason"] == "arrived"
    env = BatchedEnv(sc, 1, random_config(), labels=False)
    env.reset()
    rules = env._acc.rules
    while not rules.arrived[0, 0]:
        assert rules.slot_lead[0] == -1
        env.step(np.zeros((1, env.n_max, 2)))
    st = env.state
    assert rules.slot_lead[0] == 0 and not rules.slot_new[0]
    np.testing.assert_array_equal(rules.slot_goal[0, :2], slot_positions(st.uav_pos[0, 0], st.uav_psi[0, 0],
                                                                         sc.slots - sc.slots[0]))
    env.reset()
    assert rules.slot_lead[0] == -1 and not rules.slot_new[0]           # reset with the episode


def test_formation_success_is_every_uav_arrived_without_loss():
    when, m = fly(formation([[0, 0, 0], [0, 300, 0], [0, -300, 0]]))
    assert (when == when[0]).all() and m["success"] and m["end_reason"] == "arrived"
    assert m["time_to_goal_s"] == pytest.approx(4500.0 / 56.0, abs=0.06)  # the leader's arrival, 500 m short
    single, m1 = fly(formation([[0, 0, 0]]))                               # one UAV: its own goal, as before
    assert m1["success"] and m1["time_to_goal_s"] == fly(formation([[0, 0, 0]]), "own_goal")[1]["time_to_goal_s"]


def test_end_reasons_of_the_four_endings():
    assert fly(formation([[0, 0, 0], [0, 0, 0]]))[1]["end_reason"] == "arrived"
    assert fly(formation([[0, 0, 0]], obstacles=[[4000.0, 0, 0]]))[1]["end_reason"] == "obstacle_loss"
    # the follower starts 300 m from the leader's track, converging on it
    converge = formation([[0, 0, 0], [1000, -700, 0]], psi=[0.0, -0.5])
    assert fly(converge)[1]["end_reason"] == "friendly_loss"
    assert fly(formation([[0, 0, 0]], goal_x=20000.0, t_end=60.0))[1]["end_reason"] == "timeout"
    # precedence: a loss beats arrival, an obstacle loss a friendly one in the same step
    assert end_reason(True, False, False) == "arrived" and end_reason(False, False, False) == "timeout"
    assert end_reason(False, True, True) == "obstacle_loss" and end_reason(False, False, True) == "friendly_loss"


def test_arrival_rule_and_time_limit_are_validated():
    with pytest.raises(ValueError, match="EpisodeConfig.arrival_rule"):
        EpisodeConfig(arrival_rule="leader")
    with pytest.raises(ValueError, match="EpisodeConfig.slot_tolerance"):
        EpisodeConfig(slot_tolerance=0.0)
    with pytest.raises(ValueError, match="EncounterConfig.time_limit"):
        EncounterConfig(time_limit=(0.5, 60.0))
    with pytest.raises(ValueError, match="EncounterConfig.time_limit"):
        EncounterConfig(time_limit=2.0)


def test_time_limit_sets_t_end():
    config = random_config()
    for tl in ((1.3, 60.0), (2.0, 60.0)):
        sc = sample_encounter(np.random.default_rng(3), EncounterConfig(time_limit=tl), config)
        assert sc.t_end == np.ceil(sc.goal[0] / 56.0 * tl[0] + tl[1])


def test_v1_suites_are_the_v0_encounters_under_the_v1_rules():
    for family in ("encounters", "dense", "vertical"):
        v0 = {sc.name.split("_v0_")[1]: sc for sc, _ in S.load_suite(f"{family}_v0")}
        v1 = {sc.name.split("_v1_")[1]: sc for sc, _ in S.load_suite(f"{family}_v1")}
        common = sorted(set(v0) & set(v1))
        assert len(common) >= 0.8 * len(v1), family
        for key in common[:50]:
            a, b = v0[key], v1[key]
            # the v0 files were written on another CPU: the last bits of the positions may differ
            np.testing.assert_allclose(b.obs_pos, a.obs_pos, rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose(b.goal, a.goal, rtol=1e-12)
            straight = a.goal[0] / 56.0
            assert a.t_end == np.ceil(straight * 1.3 + 60.0) and b.t_end == np.ceil(straight * 2.0 + 60.0)


#: SHA-256 of the v0 files as published (commit c33d881).
V0_SHA256 = {"paper_v0": "fd2e672eca94a570dd0fb299988b0811d723ce1d1836d00ebfdaa6a198b0d3ea",
             "encounters_v0": "9f384981fb2a1c530050f9017c59dc9c24e4a5bacc22d967bad459c526171da2",
             "dense_v0": "abcbc287c7d908af82c80295afdd356ae8090dcc6b6c3fa6bf9b02f28a5efebc",
             "vertical_v0": "5ec8d209694ed89e505a0ea7f5e5f5c6025cf570693a38887abc73b8dcfc43e3"}


def test_v0_files_are_unchanged_and_run_with_v0_rules():
    """A published suite never changes: the v0 files are byte-identical to the published ones."""
    for name, digest in V0_SHA256.items():
        raw = (S.SUITE_DIR / f"{name}.json").read_bytes()
        assert hashlib.sha256(raw).hexdigest() == digest, name
        data = json.loads(raw)
        assert data["version"] == 0 and "rules" not in data
        assert all(over["arrival_rule"] == "own_goal" for _, over in S.load_suite(name))
    v1 = json.loads((S.SUITE_DIR / "encounters_v1.json").read_text())
    assert v1["version"] == 1 and v1["rules"]["arrival_rule"] == "formation"
    assert v1["rules"]["time_limit"] == [2.0, 60.0]


def joint_assignment(sc, cfg, dt=1.0):
    """A joint check of the formation from detection: UAVs in order each take the manoeuvre of
    reachability's set with the largest obstacle distance among those that keep the friendly radius from
    the UAVs already assigned (the formation may split, it may not collide with itself).

    Returns:
        (min obstacle distance, min UAV-UAV distance) of the assignment [m], or None when a UAV has no
        manoeuvre left.
    """
    dyn = cfg.dynamics
    t, n, v = sc.info["t_detect"], sc.n_uavs, dyn.speed
    man = manoeuvres(dyn.gamma_max)
    m = len(man)
    pos = np.repeat((sc.uav_pos + velocity(np.full(n, v), sc.uav_psi, sc.uav_gamma) * t)[:, None], m, 1)
    psi, gam = np.repeat(sc.uav_psi[:, None], m, 1), np.repeat(sc.uav_gamma[:, None], m, 1)
    target_psi, target_gam = psi + man[:, 0], np.broadcast_to(man[:, 1], psi.shape)
    obs = sc.obs_pos + sc.obs_vel * t
    steps = int(np.ceil(min(sc.t_end - t, 600.0) / dt)) + 1   # the label's horizon and step
    traj, d_obs = np.empty((steps, n, m, 3)), np.full((n, m), np.inf)
    for s in range(steps):
        traj[s] = pos
        d_obs = np.minimum(d_obs, np.linalg.norm(obs + sc.obs_vel * (s * dt) - pos[:, :, None], axis=-1).min(-1))
        rates = attitude_rates(target_psi, target_gam, psi, gam, dyn.tau_psi, dyn.tau_gamma, dyn.r_lim, dyn.q_lim)
        pos, psi, gam, _ = euler_step(pos, psi, gam, np.full(psi.shape, v), *rates, dt, dyn.gamma_max)
    chosen, d_uav = [], np.inf
    for i in range(n):
        sep = np.full(m, np.inf)
        for j, k in chosen:
            sep = np.minimum(sep, np.linalg.norm(traj[:, i] - traj[:, j, k][:, None], axis=-1).min(0))
        ok = sep >= cfg.episode.friendly_radius
        if not ok.any():
            return None
        k = int(np.argmax(np.where(ok, d_obs[i], -np.inf)))
        chosen.append((i, k))
        d_uav = min(d_uav, sep[k])
    return min(d_obs[i, k] for i, k in chosen), d_uav


def test_feasible_label_holds_for_the_formation_jointly():
    """The label is per UAV (each flies its own best manoeuvre, alone); on a sample of the feasible
    formation entries the formation flying at once keeps d_C (+5 %, the label's margin) and its own
    friendly radius (all 736 of encounters_v1 checked once; one common manoeuvre for all would fail on 30)."""
    entries = [(sc, o) for sc, o in S.load_suite("encounters_v1")
               if sc.info["label"] == "feasible" and sc.n_uavs >= 2 and sc.info["t_detect"] is not None]
    assert len(entries) >= 700
    for sc, over in entries[::30]:
        cfg = S.base_config(over)
        got = joint_assignment(sc, cfg)
        assert got is not None and got[0] > 1.05 * cfg.sensor.d_c and got[1] >= cfg.episode.friendly_radius, sc.name


def test_end_reason_counts_in_aggregates_and_reports():
    rows = [{"success": True, "separation_loss_obstacle": 0, "separation_loss_friendly": 0, "end_reason": "arrived"},
            {"success": False, "separation_loss_obstacle": 1, "separation_loss_friendly": 1},   # no key: derived
            {"success": False, "separation_loss_obstacle": 0, "separation_loss_friendly": 2},
            {"success": False, "separation_loss_obstacle": 0, "separation_loss_friendly": 0, "end_reason": "timeout"}]
    er = metrics.end_reasons(rows)
    assert er["counts"] == {"arrived": 1, "obstacle_loss": 1, "friendly_loss": 1, "timeout": 1}
    assert er["rates"]["timeout"]["value"] == 0.25
    assert er["timeout_share_of_failures"]["value"] == pytest.approx(1 / 3, abs=1e-4)
    assert metrics.end_reasons(rows[:1])["timeout_share_of_failures"]["value"] is None


def test_compare_defaults_to_v1():
    from training.cli import build_parser

    assert S.DEFAULT_SUITE == "encounters_v1" and build_parser().parse_args(["compare"]).suite == "encounters_v1"
