"""Record, or compare against a recording, the full streams of seeded episodes of every adapter.

A refactor of the core or the episode engine must leave the simulation bit for bit as it was: this
script flies the PettingZoo ParallelEnv (B = 1), the SB3 VecEnv and the BatchedEnv (B = 64) in both
action modes, with a perturbation config (sensing noise, stale peers, a UAV failure, turning
obstacles) and with a command delay, and keeps every observation, reward, termination, truncation,
reward term, episode-metrics dict (as JSON text) and the true UAV and obstacle positions.

Run: ``python benchmarks/record_streams.py record /tmp/streams_before.npz`` before the change and
``python benchmarks/record_streams.py compare /tmp/streams_before.npz`` after it: it prints one
line per recorded array (``np.array_equal``, NaN equal to NaN) and exits 1 on any difference.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from baselines import CollisionConeExpert
from uav_formation_env import parallel_env
from uav_formation_env.batch_env import BatchedEnv, random_config
from uav_formation_env.config import EncounterConfig, PerturbationConfig

ENC = EncounterConfig(n_uavs=(2, 4), n_obstacles=(1, 3), max_encounter_time=100.0, goal_margin=20.0)
PERTURB = PerturbationConfig(noise_pos=20.0, noise_vel=1.0, comm_loss=0.3, failure_t=30.0,
                             turn_rate=np.radians(2.0))

#: name -> EnvConfig overrides of random_config()
CONFIGS = {
    "rate": {},
    "setpoint": {"action_mode": "setpoint"},
    "perturb": {"perturb": PERTURB},
    "delay": {"delay_s": 1.0},
    "setpoint_delay_fr": {"action_mode": "setpoint", "delay_s": 0.5, "terminate_on_loss": False},
}


def _actions(rng, shape, k, expert_actions):
    """Expert actions with a little noise (episodes that arrive), or slow random sweeps (losses, splits)."""
    wobble = np.sin(0.07 * k + rng.uniform(0, 2 * np.pi, shape))
    return np.clip(expert_actions + 0.05 * wobble, -1, 1) if expert_actions is not None else 0.3 * wobble


def _plain(x):
    """JSON form of the NumPy values in infos (exact: repr of float64 round-trips)."""
    return np.asarray(x).tolist()


def _keep(out, key, value):
    out.setdefault(key, []).append(np.asarray(value))


def batched_stream(name, overrides, decisions, b=64):
    cfg = random_config(**overrides)
    env = BatchedEnv("random", b, cfg, encounter=ENC, labels=False)
    expert = CollisionConeExpert(cfg)
    env.reset(seeds=list(range(100, 100 + b)))
    expert.reset(env.world_state)
    rng, out, metrics = np.random.default_rng(7), {}, []
    for k in range(decisions):
        ea = env.expert_actions(expert) if k % 40 < 30 else None
        obs, r, te, tr, info = env.step(_actions(rng, (b, env.n_max, 2), k, ea))
        for key, v in (("obs", obs), ("reward", r), ("term", te), ("trunc", tr), ("uav_pos", env.state.uav_pos),
                       ("obs_pos", env.state.obs_pos), ("alive", env.state.alive), ("d_obs_min", info["d_obs_min"]),
                       ("arrived", info["arrived"]), ("lost", info["lost_separation"])):
            _keep(out, key, v)
        _keep(out, "terms", np.stack(list(info["reward_terms"].values())))
        metrics += [json.dumps(info["episode_metrics"][e]) for e in info["ended"]]
        ret, length = zip(*(env.episode_stats(e) for e in range(b)))
        _keep(out, "ep_return", np.stack(ret))
        _keep(out, "ep_len", np.stack(length))
        if len(info["ended"]):
            env.reset(rows=info["ended"])
            expert.reset(env.world_state, rows=info["ended"])
    return {f"batched/{name}/{key}": np.stack(v) for key, v in out.items()} | {
        f"batched/{name}/metrics": np.array(metrics)}


def parallel_stream(name, overrides, episodes):
    cfg = random_config(**overrides)
    env = parallel_env("random", config=cfg, encounter=ENC, labels=False)
    expert = CollisionConeExpert(cfg)
    rng, out, metrics = np.random.default_rng(3), {}, []
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        expert.reset(env.unwrapped.world_state)
        k = 0
        while env.agents:
            core = env.unwrapped.core
            ea = core.expert_actions(expert)[0]
            acts = _actions(rng, ea.shape, k, ea if ep % 2 == 0 else None)
            obs, rew, term, trunc, infos = env.step({a: acts[i] for i, a in enumerate(env.possible_agents)
                                                     if a in env.agents})
            agents = sorted(obs)
            _keep(out, "obs", np.concatenate([obs[a] for a in agents] + [np.zeros(0, np.float32)]))
            _keep(out, "reward", np.array([rew[a] for a in agents]).reshape(-1))
            _keep(out, "term", np.array([term[a] for a in agents]).reshape(-1))
            _keep(out, "trunc", np.array([trunc[a] for a in agents]).reshape(-1))
            _keep(out, "uav_pos", core.state.uav_pos.reshape(-1))
            _keep(out, "obs_pos", core.state.obs_pos.reshape(-1))
            metrics += [json.dumps(infos[a], sort_keys=True, default=_plain) for a in agents]
            k += 1
    flat = {f"parallel/{name}/{key}": np.concatenate(v) for key, v in out.items()}
    return flat | {f"parallel/{name}/infos": np.array(metrics)}


def vec_stream(name, overrides, steps, n_envs=16):
    from training import make_vec_env

    cfg = random_config(**overrides)
    env = make_vec_env("random", n_envs=n_envs, seed=40, config=cfg, encounter=ENC)
    obs = env.reset()
    rng, out, infos_all = np.random.default_rng(9), {"obs": [obs]}, []
    for k in range(steps):
        acts = (0.5 * np.sin(0.05 * k + rng.uniform(0, 2 * np.pi, (env.num_envs, 2)))).astype(np.float32)
        obs, rew, done, infos = env.step(acts)
        for key, v in (("obs", obs), ("reward", rew), ("done", done)):
            _keep(out, key, v)
        for i in np.flatnonzero(done):
            info = dict(infos[i])
            info["terminal_observation"] = info["terminal_observation"].tolist()
            info.get("episode", {}).pop("t", None)  # wall time
            infos_all.append(json.dumps(info, sort_keys=True, default=_plain))
    return {f"vec/{name}/{key}": np.stack(v) for key, v in out.items()} | {f"vec/{name}/infos": np.array(infos_all)}


def record(decisions, episodes):
    data = {}
    for name, overrides in CONFIGS.items():
        data |= batched_stream(name, overrides, decisions)
        data |= parallel_stream(name, overrides, episodes)
        data |= vec_stream(name, overrides, decisions)
    return data


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=("record", "compare"))
    parser.add_argument("path")
    parser.add_argument("--decisions", type=int, default=300)
    parser.add_argument("--episodes", type=int, default=2)
    args = parser.parse_args()
    data = record(args.decisions, args.episodes)
    if args.mode == "record":
        np.savez_compressed(args.path, **data)
        print(f"recorded {len(data)} arrays, {sum(v.size for v in data.values()):,} values, to {args.path}")
        return
    ref = np.load(args.path)
    bad = sorted(set(ref.files) ^ set(data))
    for key in sorted(set(ref.files) & set(data)):
        a, b = ref[key], data[key]
        same = a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
        print(f"{'same' if same else 'DIFFERENT':>9}  {key}  {a.shape} {a.dtype}")
        if not same:
            bad.append(key)
    print(f"{len(ref.files) - len(bad)} of {len(ref.files)} arrays bit-identical" + (f"; differ: {bad}" if bad else ""))
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
