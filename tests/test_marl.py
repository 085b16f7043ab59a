"""MARL clients over the PettingZoo envs: the fixed-size random scenario, actions for departed
agents, episode metrics of one shape, TorchRL, Tianshou, a CleanRL-style loop and the examples."""

import importlib.util
import math
import pathlib

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import uav_formation_env as ufe
from uav_formation_env import single_env
from uav_formation_env.batch_env import BatchedEnv, random_config
from uav_formation_env.scenarios import make_scenario

EXAMPLES = pathlib.Path(__file__).resolve().parent.parent / "examples"
# UAVs that lose separation leave alone instead of ending the formation's episode: staggered departures
STAGGERED = random_config(terminate_on_loss=False)
SHORT_SEEDS = (4, 6, 9)  # 3-UAV encounters of 108-131 decisions whose UAVs leave at three different decisions


def _departures(env, actions_for):
    """Fly one episode of ``env`` (already reset); returns the number of live agents after each step."""
    live = []
    while env.agents:
        env.step(actions_for(env))
        live.append(len(env.agents))
    return live


# ---------------------------------------------------------------------------------- fixed size

@pytest.mark.parametrize("n", [1, 3, 6])
def test_fixed_size_random_has_exactly_n_agents_at_every_reset(n):
    env = ufe.parallel_env("random", n_uavs=n)
    assert env.possible_agents == [f"uav_{i}" for i in range(n)]
    assert env.state_space.shape == (7 * (n + 8),)
    for seed in range(3):
        env.reset(seed=seed)
        assert env.agents == env.possible_agents
        assert env.scenario.n_uavs == n
    aec = ufe.env("random", n_uavs=n)
    aec.reset(seed=0)
    assert aec.possible_agents == aec.agents == env.possible_agents


def test_fixed_size_random_passes_the_pettingzoo_api_test():
    parallel_api_test(ufe.parallel_env("random", n_uavs=2), num_cycles=50)


def test_fixed_size_keeps_the_rest_of_the_encounter_config():
    enc = ufe.config.EncounterConfig(n_obstacles=(2, 2))
    env = ufe.parallel_env("random", n_uavs=2, encounter=enc)
    env.reset(seed=1)
    assert (env.scenario.n_uavs, env.scenario.n_obstacles) == (2, 2)


@pytest.mark.parametrize("bad", [0, 7, -1, 2.5, True, "3", 3.0])
def test_n_uavs_out_of_range_is_refused(bad):
    with pytest.raises(ValueError, match=r"n_uavs must be None or an integer in \[1, 6\]"):
        ufe.parallel_env("random", n_uavs=bad)


def test_n_uavs_needs_the_random_scenario():
    with pytest.raises(ValueError, match="n_uavs applies to scenario='random' only.*paper_iv_b"):
        ufe.parallel_env("paper_iv_b", n_uavs=3)
    with pytest.raises(ValueError, match="n_uavs applies to scenario='random' only.*paper_keep_1800"):
        ufe.env(make_scenario("paper_keep_1800").scenario, n_uavs=3)
    assert ufe.parallel_env("paper_iv_b", n_uavs=None).possible_agents == ["uav_0", "uav_1", "uav_2"]


# ---------------------------------------------------------------------- actions of departed agents

def test_actions_for_departed_possible_agents_are_ignored():
    env, twin = (ufe.parallel_env("random", n_uavs=3, config=STAGGERED) for _ in range(2))
    env.reset(seed=SHORT_SEEDS[0])
    twin.reset(seed=SHORT_SEEDS[0])
    steps = 0
    while len(env.agents) == 3:
        env.step({a: np.zeros(2) for a in env.agents})
        twin.step({a: np.zeros(2) for a in twin.agents})
        steps += 1
    assert len(env.agents) == 2 and steps < 150
    gone = next(a for a in env.possible_agents if a not in env.agents)
    for _ in range(5):  # the departed agent's action, even a NaN one, changes nothing
        out = env.step({**{a: np.full(2, 0.3) for a in env.agents}, gone: np.array([np.nan, 7.0])})
        ref = twin.step({a: np.full(2, 0.3) for a in twin.agents})
        assert out[0].keys() == ref[0].keys() and gone not in out[0]
        for a in ref[0]:
            np.testing.assert_array_equal(out[0][a], ref[0][a])
            assert out[1][a] == ref[1][a]
    np.testing.assert_array_equal(env.state(), twin.state())
    live = {a: np.zeros(2) for a in env.agents}
    with pytest.raises(ValueError, match=r"unknown \['uav_3'\]"):   # not a possible agent of a 3-UAV env
        env.step({**live, "uav_3": np.zeros(2)})
    with pytest.raises(ValueError, match=r"unknown \['pilot'\]"):
        env.step({**live, "pilot": np.zeros(2)})
    with pytest.raises(ValueError, match=rf"missing \['{env.agents[0]}'\]"):
        env.step({a: np.zeros(2) for a in [*env.agents[1:], gone]})


def test_actions_for_possible_agents_absent_from_a_smaller_encounter_are_ignored():
    env = ufe.parallel_env("random")            # 6 possible agents, fewer drawn
    env.reset(seed=1)
    assert len(env.agents) < len(env.possible_agents)
    obs = env.step({a: np.zeros(2) for a in env.possible_agents})[0]
    assert set(obs) == set(env.agents)


# ------------------------------------------------------------------------------- episode metrics

def test_per_obstacle_metrics_have_one_entry_per_obstacle_slot_every_episode():
    core = BatchedEnv("random", 6, STAGGERED)
    core.reset(seeds=list(range(6)))
    metrics = [None] * 6
    while core.active.any():
        info = core.step(np.zeros((6, core.n_max, 2)), observe=False)[4]
        for b in info["ended"]:
            metrics[b] = info["episode_metrics"][b]
    counts = {sc.n_obstacles for sc in core.scenarios}
    assert len(counts) > 1                                   # the draws differ in obstacle count
    for sc, m in zip(core.scenarios, metrics):
        k = sc.n_obstacles
        assert len(m["approach"]) == len(m["speed_ratio"]) == core.k_max == 8
        assert m["approach"][:k] == sc.info["approach"] and m["speed_ratio"][:k] == sc.info["speed_ratio"]
        assert m["approach"][k:] == [None] * (8 - k) and m["speed_ratio"][k:] == [None] * (8 - k)
        assert m["n_obstacles"] == k


def test_per_obstacle_metrics_of_unlabelled_encounters_are_padding():
    env = ufe.parallel_env("paper_iv_b")
    env.reset(seed=0)
    info = {}
    while env.agents:
        info = env.step({a: np.zeros(2) for a in env.agents})[4]
    m = next(iter(info.values()))["episode_metrics"]
    assert m["approach"] == [None, None] and m["speed_ratio"] == [None, None]


# ------------------------------------------------------------------------------ CleanRL-style loop

def test_cleanrl_style_loop_over_episodes_where_agents_leave():
    """The loop of PettingZoo's CleanRL tutorial (batchify the observations of every possible agent,
    unbatchify the actions onto every possible agent), run until the last agent left, episode after
    episode: departed agents keep their last observation and their action is sent and ignored."""
    # seeds of short episodes whose UAVs leave at different decisions (3 UAVs; 3 and 4 of 6 possible)
    for kwargs, seeds in (({"n_uavs": 3}, SHORT_SEEDS[:2]), ({}, (24, 25))):
        env = ufe.parallel_env("random", config=STAGGERED, **kwargs)
        names = env.possible_agents
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            last = {a: obs.get(a, np.zeros(env.layout.size, np.float32)) for a in names}
            counts, returns = [len(env.agents)], dict.fromkeys(names, 0.0)
            while env.agents:
                x = np.stack([last[a] for a in names])                   # batchify
                act = np.zeros((len(x), 2))                              # the policy: straight flight
                obs, rew, term, trunc, _ = env.step({a: act[i] for i, a in enumerate(names)})  # unbatchify
                assert set(rew) == set(obs) and all(term[a] or trunc[a] or a in env.agents for a in rew)
                for a, r in rew.items():
                    returns[a] += r
                last.update(obs)
                counts.append(len(env.agents))
            assert counts[-1] == 0 and all(math.isfinite(r) for r in returns.values())
            assert len(set(counts)) == counts[0] + 1                     # one UAV left at a time


# -------------------------------------------------------------------------------------- TorchRL

def _torchrl_rollout(env, steps):
    import torch

    def straight(td):
        return td.set(("uav", "action"), torch.zeros(td["uav", "observation"].shape[:-1] + (2,)))

    return env.rollout(steps, policy=straight, break_when_any_done=True, auto_reset=True)


@pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested")
def test_torchrl_wrapper_fixed_size_runs_episodes_where_agents_leave():
    pytest.importorskip("torchrl")
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    env = PettingZooWrapper(env=ufe.parallel_env("random", n_uavs=3, config=STAGGERED), use_mask=True,
                            done_on_any=False, seed=SHORT_SEEDS[0])   # resets once with the seed
    assert env.group_map == {"uav": ["uav_0", "uav_1", "uav_2"]}
    td = _torchrl_rollout(env, 400)                                 # resets again, without a seed
    mask = td["uav", "mask"]                                        # (T, 3): the UAVs acting at t
    live = mask.sum(-1)
    assert bool(td["next", "done"][-1]) and not td["next", "done"][:-1].any()   # one episode, to its end
    assert mask[0].all() and {int(x) for x in live.unique()} == {1, 2, 3}     # UAVs left one at a time
    departed = ~mask
    assert (td["next", "uav", "reward"].squeeze(-1)[departed] == 0).all()
    assert td["next", "uav", "done"].squeeze(-1)[departed].all()
    twin = ufe.parallel_env("random", n_uavs=3, config=STAGGERED)   # the same two resets, flown straight
    twin.reset(seed=SHORT_SEEDS[0])
    twin.reset()
    assert _departures(twin, lambda e: {a: np.zeros(2) for a in e.agents}) == live[1:].tolist() + [0]


# -------------------------------------------------------------------------------------- Tianshou

def test_tianshou_collector_over_the_variable_random_aec_env():
    pytest.importorskip("tianshou")
    from tianshou.algorithm.algorithm_base import Policy
    from tianshou.data import Batch, Collector, VectorReplayBuffer
    from tianshou.env import DummyVectorEnv, PettingZooEnv

    class Straight(Policy):
        def forward(self, batch, state=None, **kwargs):
            return Batch(act=np.zeros((len(batch.obs.obs), 2)), state=state)

    venv = DummyVectorEnv([lambda: PettingZooEnv(ufe.env("random"))])
    venv.seed(4)
    collector = Collector(Straight(venv.action_space[0]), venv, VectorReplayBuffer(2000, 1))
    collector.reset()
    stats = collector.collect(n_episode=3, reset_before_collect=False)
    assert stats.n_collected_episodes == 3
    buf = collector.buffer
    ends = np.flatnonzero(buf.done[:len(buf)])
    m = buf.info.episode_metrics
    assert len(set(m.n_obstacles[ends].tolist())) > 1            # lists of 6, 8 and 7 obstacles before padding
    assert m.approach[ends].shape == m.speed_ratio[ends].shape == (len(ends), 8)


# ------------------------------------------------------------------------------------ SingleUAV

def test_single_uav_render_title_is_in_seconds(monkeypatch):
    titles = []
    real = single_env.render_frame
    monkeypatch.setattr(single_env, "render_frame", lambda *a, **k: titles.append(k.get("title")) or real(*a, **k))
    env = gym.make("uav_formation/SingleUAV-v0", render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.zeros(2))
    frame = env.render()
    dt, steps = env.unwrapped.core.config.dynamics.dt, int(env.unwrapped.core.state.t[0])
    assert titles == [f"t = {steps * dt:.1f} s"] and steps == 3 * env.unwrapped.core.config.decision_interval
    assert frame.ndim == 3 and frame.dtype == np.uint8


def test_record_video_of_single_uav(tmp_path):
    pytest.importorskip("moviepy", reason="the video extra (pip install -e '.[video]') is not installed")
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(gym.make("uav_formation/SingleUAV-v0", render_mode="rgb_array"), str(tmp_path),
                      episode_trigger=lambda episode: True)
    env.reset(seed=0)
    for _ in range(4):
        env.step(np.zeros(2))
    env.close()  # ends the recording: the clip is written
    videos = list(tmp_path.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


# -------------------------------------------------------------------------------------- examples

def _example(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cleanrl_example_trains_on_the_variable_random_env(capsys):
    pytest.importorskip("torch")
    out = _example("cleanrl_ppo").main(["--iterations", "2", "--num-steps", "150", "--update-epochs", "1",
                                        "--minibatches", "2", "--seed", "4"])
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("iter")]
    assert len(lines) == 2 and len(out["losses"]) == 2
    assert out["episodes"] >= 1 and out["agent_steps"] > 150
    assert all(math.isfinite(v) for loss in out["losses"] for v in loss.values())
    with pytest.raises(SystemExit):
        _example("cleanrl_ppo").main(["--iterations", "0"])


@pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested")
def test_torchrl_mappo_example_trains(capsys):
    pytest.importorskip("torchrl")
    out = _example("torchrl_mappo").main(["--iterations", "2", "--frames-per-batch", "80", "--minibatch", "40",
                                          "--epochs", "1", "--n-uavs", "2"])
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("iter")]
    assert len(lines) == 2 and out["frames"] == 160
    assert all(math.isfinite(v) for loss in out["losses"] for v in loss.values())
