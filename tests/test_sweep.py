"""Robustness perturbations (PerturbationConfig) and the ``uav-formation sweep`` command."""

import json
import math

import numpy as np
import pytest

from training import sweep
from training.cli import main
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.config import PerturbationConfig
from uav_formation_env.core import FormationSim
from uav_formation_env.scenarios import make_scenario


def _env(n_envs=1, seed=0, **perturb):
    """A paper_iv_b env (3 UAVs, 2 obstacles, a decision every 0.5 s) with the given perturbations."""
    env = BatchedEnv("paper_iv_b", n_envs, config=make_scenario("paper_iv_b", decision_interval=10, **perturb))
    env.reset(seeds=[seed + b for b in range(n_envs)], observe=False)
    return env


def _fly(env, steps):
    """``steps`` decisions with a fixed gentle left turn (the same actions for every env)."""
    a = np.zeros((env.n_envs, env.n_max, 2))
    a[..., 0] = 0.3
    for _ in range(steps):
        env.step(a, observe=False)


def test_defaults_are_the_paper_assumptions():
    p = PerturbationConfig()
    assert not p.active and not p.observer
    env = _env()
    assert env.world_state is env.state  # no delay, no perturbation: the truth itself, not a copy
    assert env.k_max == 2


def test_noise_changes_what_the_policy_sees_not_the_truth():
    plain, noisy = _env(4), _env(4, noise_pos=300.0, noise_vel=5.0)
    _fly(plain, 3)
    _fly(noisy, 3)
    for f in ("uav_pos", "uav_psi", "obs_pos", "obs_vel"):  # the truth is bit-identical
        assert np.array_equal(getattr(plain.state, f), getattr(noisy.state, f)), f
    ws, truth = noisy.world_state, noisy.state
    err_pos = (ws.obs_pos - truth.obs_pos).ravel()
    err_vel = (ws.obs_vel - truth.obs_vel).ravel()
    err_uav = (ws.uav_pos - truth.uav_pos).ravel()
    assert 150 < np.std(np.concatenate([err_pos, err_uav])) < 450 and 2.0 < np.std(err_vel) < 8.0
    assert np.array_equal(ws.uav_psi, truth.uav_psi)  # attitudes are the UAVs' own sensors: exact
    assert np.array_equal(noisy.world_state.obs_pos, ws.obs_pos)  # a second read: the same draw
    again = _env(4, noise_pos=300.0, noise_vel=5.0)
    _fly(again, 3)
    assert np.array_equal(again.world_state.obs_pos, ws.obs_pos)  # seeded: reproducible
    other = _env(4, seed=10, noise_pos=300.0, noise_vel=5.0)
    _fly(other, 3)
    assert not np.allclose(other.world_state.obs_pos, ws.obs_pos)
    assert not np.allclose(noisy.observe(), plain.observe())  # the learned policies' observation too


def _errors(env):
    """RMS errors of what the policy sees against the truth: obstacle positions [m], velocities [m/s], UAV
    positions [m]."""
    ws, truth = env.world_state, env.state
    m, a = truth.obs_mask, truth.alive
    rms = lambda d, mask: float(np.sqrt(np.mean(np.sum(d ** 2, -1)[mask])))
    return (rms(ws.obs_pos - truth.obs_pos, m), rms(ws.obs_vel - truth.obs_vel, m), rms(ws.uav_pos - truth.uav_pos, a))


def test_the_tracker_sees_through_the_noise():
    """800 m and 16 m/s of noise (the sweep's factor 8): after 60 s of decisions the tracker's obstacle positions
    and velocities and UAV positions are within a fifth of the raw measurements' errors (measured: 1,844 ->
    144 m, 21.9 -> 4.1 m/s, 1,301 -> 134 m); the truth is untouched, and the tracks are seeded like the
    noise (the same env again gives the same tracks)."""
    kw = dict(noise_pos=800.0, noise_vel=16.0)
    raw, tracked, again = _env(8, **kw), _env(8, **kw, track=True), _env(8, **kw, track=True)
    assert tracked.config.perturb.tracked and not raw.config.perturb.tracked
    for env in (raw, tracked, again):
        _fly(env, 120)
    assert np.array_equal(raw.state.obs_pos, tracked.state.obs_pos)
    assert np.array_equal(raw.state.uav_pos, tracked.state.uav_pos)
    e_raw, e_trk = _errors(raw), _errors(tracked)
    assert all(t < 0.2 * r for t, r in zip(e_trk, e_raw)), (e_raw, e_trk)
    assert np.array_equal(again.world_state.obs_pos, tracked.world_state.obs_pos)
    assert np.array_equal(tracked.world_state.uav_psi, tracked.state.uav_psi)    # attitudes: exact, as before


def test_the_tracker_restarts_at_a_reset_and_changes_nothing_without_noise():
    """A reset row's tracks start at its first measurement (a restarted env sees what a fresh one sees); with
    ``track`` and no noise the policies see the truth (the tracker is not built)."""
    env = _env(2, noise_pos=500.0, noise_vel=10.0, track=True)
    _fly(env, 40)
    env.reset(rows=[1], seeds=[7], observe=False)
    fresh = _env(1, seed=7, noise_pos=500.0, noise_vel=10.0, track=True)
    np.testing.assert_array_equal(env.world_state.obs_pos[1], fresh.world_state.obs_pos[0])
    np.testing.assert_array_equal(env.world_state.uav_pos[1], fresh.world_state.uav_pos[0])
    quiet = _env(2, track=True)
    assert quiet.world_state is quiet.state and quiet._tracks is None
    with pytest.raises(ValueError, match="PerturbationConfig.track must be True or False"):
        PerturbationConfig(track=1)


def test_the_tracker_holds_a_uav_that_is_not_flying_and_fuses_the_draws_within_a_delay():
    """A failed UAV is not alive and the core holds its slot in place: its track stays there (measured: 184-188 m off
    after 30 s; 834-959 m when the tracker carried it along at its frozen speed). Within a 2 s delay after a
    reset every decision's draw (of the same delayed state) is fused, so the view changes at each decision."""
    env = _env(2, noise_pos=800.0, noise_vel=16.0, track=True, failure_t=0.0)
    failed = env._fail_uav
    _fly(env, 60)
    held = np.linalg.norm(env.world_state.uav_pos[[0, 1], failed] - env.state.uav_pos[[0, 1], failed], axis=-1)
    assert not env.state.alive[[0, 1], failed].any() and (held < 400.0).all(), held
    late = _env(1, noise_pos=800.0, noise_vel=16.0, track=True, delay_s=2.0)
    seen = [late.world_state.obs_pos.copy()]
    for _ in range(3):
        _fly(late, 1)
        seen.append(late.world_state.obs_pos.copy())
    assert all(not np.array_equal(a, b) for a, b in zip(seen, seen[1:]))


def test_a_stale_peer_keeps_its_last_received_value():
    env = _env(8, comm_loss=0.5)
    prev = env.world_state.uav_pos.copy()
    assert np.array_equal(prev, env.state.uav_pos)  # at reset every position is received
    stale_share = []
    for _ in range(4):
        _fly(env, 1)
        seen, truth = env.world_state.uav_pos, env.state.uav_pos
        stale = np.all(seen == prev, axis=-1)
        fresh = np.all(seen == truth, axis=-1)
        assert np.all(stale ^ fresh)  # each UAV's position is either the last received one or the current one
        stale_share.append(stale.mean())
        prev = seen.copy()
    assert 0.3 < np.mean(stale_share) < 0.7
    lost = _env(1, comm_loss=1.0)
    start = lost.world_state.uav_pos.copy()
    _fly(lost, 5)
    assert np.array_equal(lost.world_state.uav_pos, start)
    assert np.linalg.norm(lost.state.uav_pos - start, axis=-1).min() > 100.0


def test_a_failed_uav_holds_its_course_and_is_seen_as_an_obstacle():
    env = _env(1, failure_t=1.0)
    assert env.k_max == 3 and not env.state.obs_mask[0, 2]  # the failure slot waits, masked
    _fly(env, 1)  # t = 0.5 s: nobody failed yet
    assert env.state.alive[0].all()
    _fly(env, 1)  # t = 1 s: the failure
    f = int(env._fail_uav[0])
    st = env.state
    assert not st.alive[0, f] and st.alive[0].sum() == 2 and st.obs_mask[0, 2]
    assert np.array_equal(st.obs_pos[0, 2], st.uav_pos[0, f])
    v = st.obs_vel[0, 2].copy()
    assert np.linalg.norm(v) == pytest.approx(56.0)
    assert np.any(np.all(np.isclose(env.world_state.obs_pos[0], st.uav_pos[0, f]), axis=-1))  # seen by the others
    p0 = st.obs_pos[0, 2].copy()
    _fly(env, 4)  # 2 s later: straight on, at its velocity at the failure, while the others turn
    assert np.allclose(env.state.obs_pos[0, 2], p0 + 2.0 * v)
    assert np.array_equal(env.state.obs_vel[0, 2], v)
    assert not env._acc.rules.real[0, f]  # no longer needed for the formation's success


def test_coming_near_the_failed_uav_is_a_friendly_loss():
    env = _env(1, failure_t=0.0)  # it fails at the reset
    f = int(env._fail_uav[0])
    j = (f + 1) % 3
    st = env.state
    # UAV j flies beside the failed one, 2 m off: nearer than d_C and the friendly radius
    pos = st.uav_pos.copy()
    pos[0, j] = st.obs_pos[0, 2] + [0.0, 2.0, 0.0]
    psi, gamma = st.uav_psi.copy(), st.uav_gamma.copy()
    psi[0, j], gamma[0, j] = st.uav_psi[0, f], st.uav_gamma[0, f]
    env.state = st.evolve(uav_pos=pos, uav_psi=psi, uav_gamma=gamma)
    _, _, _, _, info = env.step(np.zeros((1, 3, 2)), observe=False)
    rules = env._acc.rules
    assert 2.0 < env.config.episode.friendly_radius and 2.0 < env.config.sensor.d_c
    assert rules.lost_fr[0, j] and not rules.lost_obs[0].any()
    # the failed copy counts among the UAVs, not the obstacles
    assert info["d_uav_min"][0, j] == pytest.approx(2.0) and info["d_obs_min"][0, j] > env.config.sensor.d_c
    m = info["episode_metrics"][0]
    assert m["end_reason"] == "friendly_loss" and m["separation_loss_obstacle"] == 0
    single = BatchedEnv("unit_head_on_tie", 1, config=make_scenario("unit_head_on_tie", failure_t=0.0))
    single.reset(seeds=[0], observe=False)
    assert single._fail_uav[0] == -1 and single.state.alive.all()  # a single UAV has nobody to fail for


def test_a_manoeuvring_obstacle_turns_at_the_given_rate():
    rate = math.radians(2.0)
    sim = FormationSim(make_scenario("paper_iv_b"))
    st = sim.reset(1)
    v0 = st.obs_vel[0].copy()
    turn = np.array([[rate, -rate]])
    u = np.stack([st.uav_psi, st.uav_gamma], -1)
    for _ in range(200):  # 10 s
        st = sim.step(st, u, turn).state
    h0, h1 = np.arctan2(v0[:, 1], v0[:, 0]), np.arctan2(st.obs_vel[0, :, 1], st.obs_vel[0, :, 0])
    moving = np.linalg.norm(v0[:, :2], axis=-1) > 0
    assert moving.any()
    dh = (h1 - h0 + np.pi) % (2 * np.pi) - np.pi
    assert np.allclose(dh[moving], np.array([rate, -rate])[moving] * 10.0, atol=1e-9)
    assert np.allclose(np.linalg.norm(st.obs_vel[0], axis=-1), np.linalg.norm(v0, axis=-1))
    env = _env(2, turn_rate=rate)  # the env draws a direction per obstacle from its generator
    assert set(np.abs(env._turn[:, :2]).ravel()) == {rate}
    straight = FormationSim(make_scenario("paper_iv_b")).reset(1)
    a = sim.step(straight, u, np.zeros((1, 2))).state
    b = sim.step(straight, u).state
    assert np.array_equal(a.obs_pos, b.obs_pos) and np.array_equal(a.obs_vel, b.obs_vel)  # rate 0: Assumption 1


@pytest.mark.parametrize("field, value, message", [
    ("noise_pos", -1.0, "PerturbationConfig.noise_pos must be a finite number in [0, 10000] m"),
    ("noise_vel", float("nan"), "PerturbationConfig.noise_vel"),
    ("comm_loss", 1.5, "PerturbationConfig.comm_loss must be a finite number in [0, 1]"),
    ("failure_t", -2.0, "PerturbationConfig.failure_t"),
    ("turn_rate", 1.0, "PerturbationConfig.turn_rate must be a finite number in [0, 0.523599]"),
])
def test_bad_perturbations_are_refused(field, value, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("(", r"\(")):
        make_scenario("paper_iv_b", **{field: value})


def test_failure_with_delay_is_refused():
    with pytest.raises(ValueError, match="PerturbationConfig.failure_t must be None when delay_s > 0"):
        make_scenario("paper_iv_b", delay_s=1.0, failure_t=10.0)


@pytest.mark.parametrize("param, values, message", [
    ("delay", ["6"], r"--values for --param delay must be numbers in \[0, 5\]"),
    ("delay", ["0.03"], "--values 0.03 for --param delay: EnvConfig.delay_s must be a multiple of dt"),
    ("noise", ["abc"], "--values for --param noise must be numbers"),
    ("comm_loss", ["0.2", "0.2"], "given twice"),
    ("manoeuvre", ["none"], "--values for --param manoeuvre must be numbers in"),
    ("wind", ["1"], "--param must be one of"),
])
def test_bad_sweep_values_are_refused(param, values, message):
    with pytest.raises(ValueError, match=message):
        sweep.parse_values(param, values)


def test_sweep_values_map_to_the_config():
    assert sweep.parse_values("uav_failure", ["none", "0", "60"]) == [None, 0.0, 60.0]
    noise = sweep.PARAMS["noise"][3](2.0)
    assert noise == {"noise_pos": 200.0, "noise_vel": 4.0}
    assert sweep.PARAMS["manoeuvre"][3](1.0) == {"turn_rate": math.radians(1.0)}
    assert sweep.PARAMS["noise_tracked"][3](2.0) == {**noise, "track": True}


def test_sweep_writes_its_report_and_resumes(tmp_path, capsys):
    args = ["sweep", "--policy", "goal", "--param", "comm_loss", "--values", "0", "1", "--encounters", "2",
            "--batch", "1", "--seed", "3"]
    assert main(args + ["--out", str(tmp_path / "whole")]) == 0
    whole = tmp_path / "whole"
    rep = json.loads((whole / "report.json").read_text())
    assert [(e["value"], e["policy"], e["n"]) for e in rep["rows"]] == [(0.0, "goal", 2), (1.0, "goal", 2)]
    assert (whole / "sweep_comm_loss.png").stat().st_size > 0 and "| comm_loss |" in (whole / "report.md").read_text()
    rows = [json.loads(line) for line in (whole / "rows.jsonl").read_text().splitlines()]
    assert len(rows) == 4 and sorted({r["index"] for r in rows}) == [0, 1]

    class Crash(Exception):
        pass

    def crash(i):
        if i == 0:
            raise Crash

    part = tmp_path / "part"
    with pytest.raises(Crash):
        sweep.run_sweep(["goal"], "comm_loss", ["0", "1"], 2, part, seed=3, batch=1, progress=False, on_batch=crash)
    with open(part / "rows.jsonl", "a") as f:
        f.write(json.dumps(rows[-1]) + "\n" + '{"torn')  # a half-written second batch
    assert main(args + ["--out", str(part)]) == 2
    assert "pass --resume" in capsys.readouterr().err
    assert main(args + ["--out", str(part), "--resume"]) == 0
    assert (part / "rows.jsonl").read_text() == (whole / "rows.jsonl").read_text()
    assert (part / "report.json").read_text() == (whole / "report.json").read_text()
    assert (part / "report.md").read_text() == (whole / "report.md").read_text()
    assert main(args[:-1] + ["4", "--out", str(part), "--resume"]) == 2  # other settings: refused
    assert "other settings (seed" in capsys.readouterr().err


def test_a_sweep_extends_with_more_encounters(tmp_path):
    kw = dict(seed=5, batch=1, progress=False, plots=False)
    sweep.run_sweep(["goal"], "manoeuvre", ["0", "2"], 2, tmp_path / "whole", **kw)
    sweep.run_sweep(["goal"], "manoeuvre", ["0", "2"], 1, tmp_path / "grown", **kw)
    sweep.run_sweep(["goal"], "manoeuvre", ["0", "2"], 2, tmp_path / "grown", resume=True, **kw)
    assert (tmp_path / "grown" / "rows.jsonl").read_text() == (tmp_path / "whole" / "rows.jsonl").read_text()
    with pytest.raises(ValueError, match="other settings"):  # fewer encounters than flown: refused
        sweep.run_sweep(["goal"], "manoeuvre", ["0", "2"], 1, tmp_path / "grown", resume=True, **kw)


def test_the_obstacle_position_std_is_the_noise_or_the_tracks():
    """What the search widens its requirements by: the raw noise's std, or the tracker's, which starts there and
    shrinks as the decisions are fused (107.4 m after 60 decisions at 800 m: the covariance does not depend on the
    draws); none without noise."""
    raw, tracked = _env(2, noise_pos=800.0, noise_vel=16.0), _env(2, noise_pos=800.0, noise_vel=16.0, track=True)
    np.testing.assert_array_equal(raw.obstacle_position_std, np.full((2, 2), 800.0))
    np.testing.assert_allclose(tracked.obstacle_position_std, 800.0)
    _fly(tracked, 60)
    std = tracked.obstacle_position_std
    assert std.shape == (2, 2) and np.allclose(std, 107.4, atol=0.1), std
    np.testing.assert_array_equal(std, np.sqrt(tracked._tracks.obs_p[..., 0]))
    assert _env(1).obstacle_position_std is None and _env(1, delay_s=2.0).obstacle_position_std is None
