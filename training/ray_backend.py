"""The optional Ray scale-out (``pip install -e ".[ray]"``): RLlib PPO and Ray tasks for evaluation.

* :func:`train_rllib_ppo`: RLlib PPO (new API stack: RLModule + Learner, EnvRunner + connectors)
  on the PettingZoo ParallelEnv (``uav_formation_env.parallel_env``) behind RLlib's
  ``ParallelPettingZooEnv``, ONE policy module (``"shared"``) for every UAV. ``python -m
  training.ray_backend train --out DIR --timesteps N`` runs it from the shell.
* :func:`ray_map` (:mod:`training.ray_tasks`, re-exported): ``fn`` over ``items`` as Ray tasks on a
  local Ray instance, results in input order; ``training.runner`` uses it for ``backend="ray"``.
* :func:`load_rllib_policy`: a trained run as an object of the policy protocol
  (``baselines.policy``), the deterministic action (the Gaussian mean, clipped).

Ray is imported lazily: this module imports without it, and every entry point raises
:class:`RayUnavailableError` (an ImportError and a ValueError) naming ``pip install -e ".[ray]"``
when it is missing. ``ray[rllib]==2.60.0`` pins
gymnasium 1.2.2, so the extra lives in its own venv (the package accepts gymnasium >= 1.0, < 2).

Why ``UAVParallelPettingZooEnv`` (:func:`wrap_parallel_env`) subclasses RLlib's wrapper (both checked in ray 2.60's
``rllib/env/wrappers/pettingzoo_env.py``, both tested):

1. RLlib's wrapper takes its agent ids and spaces from the agents of one reset. With
   ``scenario="random"`` that reset may hold 1 of the 6 possible UAVs, and a later episode with
   more UAVs then has agents outside ``possible_agents`` and the spaces. The subclass declares
   every ``possible_agents`` of the ParallelEnv with its spaces.
2. UAVs leave the episode at different times (arrival). RLlib's wrapper sets
   ``__all__ = all(terminateds.values())`` over the agents of the last step only, so an episode
   that ends with one UAV arriving (terminated) and another hitting the time limit (truncated)
   in the same step gets neither ``__all__`` flag and RLlib would step an ended env. The
   subclass ends the episode exactly when the ParallelEnv has no agent left: truncated when any
   UAV of the last step was truncated, else terminated. Agents that leave earlier get their own
   terminated flag and final observation, and RLlib stops asking them for actions.

Run folder of :func:`train_rllib_ppo`:

* ``config.json``: algorithm ``rllib-ppo``, every parameter, the scenario, the env overrides, the
  full EnvConfig, the command line, library versions;
* ``checkpoint/``: ``Algorithm.save_to_path`` (restore with ``Algorithm.from_checkpoint``; the
  shared module alone is ``checkpoint/learner_group/learner/rl_module/shared``);
* ``progress.csv``: one row per ``Algorithm.train()`` iteration, columns :data:`COLUMNS`.
  ``timesteps`` counts UAV-decisions (agent steps, like the SB3 VecEnv's rows), ``env_steps``
  decisions of whole formations (``train_batch_size`` counts these: RLlib 2.60's agent-step
  counting fails when the set of UAVs changes between samples); ``ep_rew_mean`` is the return of
  one UAV (the mean over the UAVs of an episode, summed over every chunk RLlib cut the episode
  into), averaged over the same episodes as RLlib's own ``episode_return_mean`` (the formation's
  return: the sum over its UAVs): in ray 2.60 the episodes that ended in this iteration (at most
  the last 100; RLlib clears its windowed means at every reduce, and with several EnvRunners takes
  the mean of their means); ``success_rate`` over the same episodes. An iteration in which no
  episode ended leaves these cells empty.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import json
import math
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from .cli_args import parse_set
from .ray_tasks import DEFAULT_NUM_CPUS, INSTALL_HINT, RayUnavailableError, check_int, import_ray, init_ray, ray_map

ENV_NAME = "uav_formation_rllib_v0"
POLICY_ID = "shared"
COLUMNS = ["iteration", "timesteps", "env_steps", "wall_time_s", "ep_rew_mean", "episode_return_mean", "ep_len_mean",
           "success_rate", "episodes", "policy_loss", "vf_loss", "entropy", "mean_kl"]
#: At most this many episodes per iteration enter the episode metrics (RLlib's smoothing window).
SMOOTHING = 100


def _import_rllib():
    import_ray()
    try:
        import torch  # noqa: F401  (RLlib's default RLModules are torch)
        from ray.rllib.algorithms.ppo import PPOConfig  # noqa: F401
    except ImportError as exc:
        raise RayUnavailableError(f"RLlib PPO needs ray[rllib] and torch: {INSTALL_HINT} and "
                                  f"pip install torch==2.13.0; import failed: {exc}") from exc


# ---------------------------------------------------------------------------------------------
# the environment
@functools.cache  # one class per process (classes are built lazily: ray is optional)
def _wrapper_class():
    import gymnasium as gym
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    class UAVParallelPettingZooEnv(ParallelPettingZooEnv):
        """RLlib's ParallelPettingZooEnv with every possible UAV declared and the episode ending
        exactly when the ParallelEnv has no agent left (module docstring)."""

        def __init__(self, env):
            super().__init__(env)
            self.possible_agents = list(env.possible_agents)
            self.observation_spaces = {a: env.observation_space(a) for a in self.possible_agents}
            self.action_spaces = {a: env.action_space(a) for a in self.possible_agents}
            self.observation_space = gym.spaces.Dict(self.observation_spaces)
            self.action_space = gym.spaces.Dict(self.action_spaces)
            self.agents = list(env.agents)

        def reset(self, *, seed=None, options=None):
            out = super().reset(seed=seed, options=options)
            self.agents = list(self.par_env.agents)
            return out

        def step(self, action_dict):
            obs, rew, terminated, truncated, infos = super().step(action_dict)
            self.agents = list(self.par_env.agents)
            ended = not self.agents
            any_truncated = any(v for k, v in truncated.items() if k != "__all__")
            terminated["__all__"] = ended and not any_truncated
            truncated["__all__"] = ended and any_truncated
            return obs, rew, terminated, truncated, infos

    return UAVParallelPettingZooEnv


def wrap_parallel_env(par_env):
    """A UAVFormationParallelEnv behind :class:`UAVParallelPettingZooEnv` (RLlib's ParallelPettingZooEnv, fixed)."""
    _import_rllib()
    return _wrapper_class()(par_env)


def _scenario_from(spec):
    from uav_formation_env.config import ScenarioConfig
    from uav_formation_env.scenarios import SCENARIOS

    if isinstance(spec, ScenarioConfig):
        return spec
    if spec == "random" or spec in SCENARIOS:
        return spec
    raise ValueError(f"scenario must be 'random', a paper scenario name {list(SCENARIOS)} or a ScenarioConfig, "
                     f"got {spec!r}")


def env_config_for(scenario, env_overrides: dict | None = None):
    """The EnvConfig of the training env: ``make_scenario(name, **overrides)`` for a paper name, else
    ``random_config(**overrides)`` (decision every 0.5 s; a ScenarioConfig replaces its scenario)."""
    import dataclasses as dc

    from uav_formation_env.batch_env import random_config
    from uav_formation_env.config import ScenarioConfig
    from uav_formation_env.scenarios import make_scenario

    scenario = _scenario_from(scenario)
    over = dict(env_overrides or {})
    if isinstance(scenario, str) and scenario != "random":
        return make_scenario(scenario, **over)
    config = random_config(**over)
    return dc.replace(config, scenario=scenario) if isinstance(scenario, ScenarioConfig) else config


def make_rllib_env(env_config: dict | None = None):
    """The env creator registered with Ray Tune: the wrapped ParallelEnv.

    Args:
        env_config: ``scenario`` (name, ``"random"`` or a ScenarioConfig, shipped pickled),
            ``env_overrides`` (EnvConfig fields by name), ``labels`` (encounter labels at reset).
    """
    import uav_formation_env as ufe

    env_config = dict(env_config or {})
    scenario = _scenario_from(env_config.get("scenario", "random"))
    config = env_config_for(scenario, env_config.get("env_overrides"))
    return wrap_parallel_env(ufe.parallel_env(scenario, config=config, labels=bool(env_config.get("labels", False))))


def shared_policy_mapping(agent_id, *args, **kwargs) -> str:
    """Every UAV maps to the one shared module (parameter sharing)."""
    return POLICY_ID


@functools.cache  # one class per process (classes are built lazily: ray is optional)
def _callbacks_class():
    from ray.rllib.callbacks.callbacks import RLlibCallback

    class UAVMetrics(RLlibCallback):
        """Per-episode mean UAV return and success into the EnvRunner metrics: one value per episode,
        the same window as RLlib's ``episode_return_mean``."""

        def on_episode_end(self, *, episode, prev_episode_chunks=None, env_runner=None, metrics_logger=None,
                           **kwargs):
            returns: dict = {}
            # RLlib cuts episodes at sample boundaries: the earlier chunks hold the rest of the returns
            for chunk in [*(prev_episode_chunks or []), episode]:
                for aid, agent_episode in chunk.agent_episodes.items():
                    returns[aid] = returns.get(aid, 0.0) + float(agent_episode.get_return())
            config = env_runner.config
            window = max(1, math.ceil(config.metrics_num_episodes_for_smoothing / (config.num_env_runners or 1)))
            if returns:
                metrics_logger.log_value("uav_return", sum(returns.values()) / len(returns), window=window)
            ended = [a.get_infos(-1) for a in episode.agent_episodes.values() if len(a)]
            success = [bool(info["is_success"]) for info in ended if "is_success" in info]
            if success:  # every UAV of the final step carries the episode's outcome
                metrics_logger.log_value("success", float(success[0]), window=window)

    return UAVMetrics


# ---------------------------------------------------------------------------------------------
# training
def defaults() -> dict:
    """Every parameter of :func:`train_rllib_ppo` besides out / timesteps / seed / scenario, with its default."""
    return {"num_env_runners": 0, "num_envs_per_env_runner": 1, "train_batch_size": 4000, "minibatch_size": 500,
            "num_epochs": 10, "lr": 3e-4, "gamma": 0.99, "lambda_": 0.95, "clip_param": 0.2, "entropy_coeff": 0.0,
            "hidden": [64, 64], "num_cpus": DEFAULT_NUM_CPUS, "labels": False, "env_overrides": {}}


def _check_params(timesteps, seed, p: dict) -> None:
    check_int("timesteps", timesteps, 1)
    check_int("seed", seed, 0)
    cpus = check_int("num_cpus", p["num_cpus"], 1)
    check_int("num_env_runners", p["num_env_runners"], 0, cpus)
    check_int("num_envs_per_env_runner", p["num_envs_per_env_runner"], 1)
    batch = check_int("train_batch_size", p["train_batch_size"], 1)
    check_int("minibatch_size", p["minibatch_size"], 1, batch)
    check_int("num_epochs", p["num_epochs"], 1)
    for name, low, high in (("lr", 0.0, math.inf), ("gamma", 0.0, 1.0), ("lambda_", 0.0, 1.0),
                            ("clip_param", 0.0, math.inf), ("entropy_coeff", 0.0, math.inf)):
        v = p[name]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (low <= v <= high) or not math.isfinite(v) \
                or (name in ("lr", "clip_param") and v == 0):
            raise ValueError(f"{name} must be a finite number in {'(' if name in ('lr', 'clip_param') else '['}"
                             f"{low}, {high}], got {v!r}")
    hidden = p["hidden"]
    if not (isinstance(hidden, (list, tuple)) and hidden
            and all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in hidden)):
        raise ValueError(f"hidden must be a non-empty list of layer sizes >= 1, got {hidden!r}")
    if not isinstance(p["env_overrides"], dict):
        raise ValueError(f"env_overrides must be a dict of EnvConfig fields, got {type(p['env_overrides']).__name__}")


def build_ppo_config(scenario, seed: int, params: dict):
    """The RLlib ``PPOConfig``: new API stack, one shared module, batches counted in formation decisions."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.tune.registry import register_env

    register_env(ENV_NAME, make_rllib_env)
    scenario = _scenario_from(scenario)
    env_config = {"scenario": scenario, "env_overrides": dict(params["env_overrides"]),
                  "labels": bool(params["labels"])}
    hidden = list(params["hidden"])
    return (PPOConfig()
            .api_stack(enable_rl_module_and_learner=True, enable_env_runner_and_connector_v2=True)
            .environment(ENV_NAME, env_config=env_config)
            .env_runners(num_env_runners=params["num_env_runners"],
                         num_envs_per_env_runner=params["num_envs_per_env_runner"], num_cpus_per_env_runner=1)
            .learners(num_learners=0)
            # env steps: RLlib 2.60 counting agent steps crashes (int(NaN)) once a UAV id seen in an earlier
            # sample is missing from the current one, as in random encounters of 1-6 UAVs
            .multi_agent(policies={POLICY_ID}, policy_mapping_fn=shared_policy_mapping, count_steps_by="env_steps")
            .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={POLICY_ID: RLModuleSpec(
                model_config=DefaultModelConfig(fcnet_hiddens=hidden, head_fcnet_hiddens=[]))}))
            .training(train_batch_size_per_learner=params["train_batch_size"],
                      minibatch_size=params["minibatch_size"], num_epochs=params["num_epochs"], lr=params["lr"],
                      gamma=params["gamma"], lambda_=params["lambda_"], clip_param=params["clip_param"],
                      entropy_coeff=params["entropy_coeff"])
            .callbacks(_callbacks_class())
            .reporting(metrics_num_episodes_for_smoothing=SMOOTHING)
            .debugging(seed=seed, log_level="ERROR"))


def _metric(x):
    """A progress.csv cell: a finite float, or '' (RLlib reports NaN before the first episode ends)."""
    if x is None:
        return ""
    x = float(x)
    return x if math.isfinite(x) else ""


def _progress_row(iteration: int, result: dict, wall: float) -> dict:
    er = result.get("env_runners", {})
    lr = result.get("learners", {}).get(POLICY_ID, {})
    # every UAV maps to the one module: its lifetime steps are all the UAV-decisions sampled
    uav_steps = er.get("num_module_steps_sampled_lifetime", {}).get(POLICY_ID, 0)
    return {"iteration": iteration, "timesteps": int(uav_steps),
            "env_steps": int(er.get("num_env_steps_sampled_lifetime", 0)), "wall_time_s": round(wall, 3),
            "ep_rew_mean": _metric(er.get("uav_return")), "episode_return_mean": _metric(er.get("episode_return_mean")),
            "ep_len_mean": _metric(er.get("episode_len_mean")), "success_rate": _metric(er.get("success")),
            "episodes": int(er.get("num_episodes_lifetime", 0)), "policy_loss": _metric(lr.get("policy_loss")),
            "vf_loss": _metric(lr.get("vf_loss")), "entropy": _metric(lr.get("entropy")),
            "mean_kl": _metric(lr.get("mean_kl_loss"))}


def _versions() -> dict:
    import gymnasium
    import pettingzoo
    import ray
    import torch

    return {"ray": ray.__version__, "torch": torch.__version__, "gymnasium": gymnasium.__version__,
            "pettingzoo": pettingzoo.__version__, "numpy": np.__version__, "python": sys.version.split()[0]}


def train_rllib_ppo(out, timesteps: int, seed: int = 0, scenario="random", num_env_runners: int = 0,
                    progress: bool = False, **params) -> dict:
    """Train RLlib PPO with one shared policy for every UAV; write a run folder.

    Args:
        out: run folder (created; must not already hold a ``config.json``).
        timesteps: budget in UAV-decisions (agent steps); training stops at the first iteration
            that reaches it. An iteration samples ``train_batch_size`` formation decisions (env
            steps), 1-6 UAV-decisions each.
        seed: RLlib's seed (torch, env resets: env ``i`` of runner ``w`` gets a seed derived from it).
        scenario: ``"random"`` (a new encounter every episode), a paper scenario name or a
            ScenarioConfig (every episode the same encounter).
        num_env_runners: remote EnvRunner actors (0: sample in this process). At most ``num_cpus``.
        progress: print one line per iteration.
        **params: any key of :func:`defaults` (num_envs_per_env_runner, train_batch_size,
            minibatch_size, num_epochs, lr, gamma, lambda_, clip_param, entropy_coeff, hidden,
            num_cpus, labels, env_overrides).

    Returns:
        ``{"out", "iterations", "timesteps", "wall_time_s", "checkpoint", "last": last progress row}``.

    Raises:
        RayUnavailableError: ray[rllib] or torch is missing (an ImportError and a ValueError; the
            message names the extra).
        ValueError: a bad parameter (named, with its allowed range), an unknown scenario or
            parameter, or a run folder that already holds a run.
    """
    unknown = set(params) - set(defaults())
    if unknown:
        raise ValueError(f"unknown parameter(s) {sorted(unknown)}; expected some of {sorted(defaults())}")
    p = {**defaults(), **params, "num_env_runners": num_env_runners}
    _check_params(timesteps, seed, p)
    scenario = _scenario_from(scenario)
    env_config = env_config_for(scenario, p["env_overrides"])  # validates the overrides before Ray starts
    out = Path(out)
    if (out / "config.json").exists():
        raise ValueError(f"out {str(out)!r} already holds a run (config.json); choose another folder")
    _import_rllib()
    init_ray(p["num_cpus"])
    import torch

    torch.set_num_threads(1)  # the cores are shared and the MLP is small
    out.mkdir(parents=True, exist_ok=True)
    from uav_formation_env.config import ScenarioConfig

    config_json = {"algo": "rllib-ppo", "timesteps": int(timesteps), "seed": int(seed),
                   "scenario": scenario.to_dict() if isinstance(scenario, ScenarioConfig) else scenario,
                   "params": p, "policy_id": POLICY_ID, "api_stack": "new (RLModule/Learner, EnvRunner/ConnectorV2)",
                   "env_config": json.loads(json.dumps(dataclasses.asdict(env_config),
                                                       default=lambda a: np.asarray(a).tolist())),
                   "command": shlex.join(sys.argv), "versions": _versions()}
    (out / "config.json").write_text(json.dumps(config_json, indent=2))
    algo = build_ppo_config(scenario, seed, p).build_algo()
    try:
        t0 = time.perf_counter()
        rows, sampled = [], 0
        with open(out / "progress.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=COLUMNS)
            writer.writeheader()
            while sampled < timesteps:
                result = algo.train()
                row = _progress_row(len(rows) + 1, result, time.perf_counter() - t0)
                if row["timesteps"] <= sampled:
                    raise RuntimeError(f"RLlib sampled no new steps in iteration {row['iteration']}")
                sampled = row["timesteps"]
                writer.writerow(row)
                f.flush()
                rows.append(row)
                if progress:
                    print(f"iter {row['iteration']:4d}  steps {row['timesteps']:9d}  {row['wall_time_s']:8.1f} s  "
                          f"ep_rew_mean {row['ep_rew_mean']}  success {row['success_rate']}", flush=True)
        checkpoint = out / "checkpoint"
        algo.save_to_path(str(checkpoint.resolve()))
    finally:
        algo.stop()
    return {"out": out, "iterations": len(rows), "timesteps": sampled, "wall_time_s": rows[-1]["wall_time_s"],
            "checkpoint": checkpoint, "last": rows[-1]}


# ---------------------------------------------------------------------------------------------
# the trained policy
def module_path(run) -> Path:
    """The shared RLModule's checkpoint inside a run folder (or an Algorithm checkpoint folder)."""
    run = Path(run)
    for base in (run / "checkpoint", run):
        path = base / "learner_group" / "learner" / "rl_module" / POLICY_ID
        if path.is_dir():
            return path
    raise ValueError(f"no RLlib checkpoint of module {POLICY_ID!r} in {str(run)!r} "
                     f"(expected checkpoint/learner_group/learner/rl_module/{POLICY_ID})")


class RLlibPolicy:
    """A trained shared RLModule behind the policy protocol: the clipped Gaussian mean, one batched forward.

    Args:
        module: the RLModule (e.g. ``Algorithm.get_module("shared")`` or from :func:`load_rllib_policy`).
        name: the policy's name in tables.
    """

    learned = True
    needs_obs = True

    def __init__(self, module, name: str = "rllib_ppo"):
        self.module = module
        self.name = name
        self.obs_size = int(module.observation_space.shape[0])

    def reset(self, env, rows) -> None:
        size = env.layout.size
        if size != self.obs_size:
            raise ValueError(f"the env's observation has {size} entries; this policy was trained on {self.obs_size}")

    def actions(self, obs: np.ndarray) -> np.ndarray:
        """(M, 2) deterministic actions in [-1, 1] for (M, D) observations."""
        import torch
        from ray.rllib.core.columns import Columns

        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.obs_size:
            raise ValueError(f"obs must have shape (M, {self.obs_size}), got {obs.shape}")
        with torch.no_grad():
            out = self.module.forward_inference({Columns.OBS: torch.from_numpy(obs)})
            dist = self.module.get_inference_action_dist_cls().from_logits(out[Columns.ACTION_DIST_INPUTS])
            act = dist.to_deterministic().sample().numpy()
        return np.clip(act, -1.0, 1.0)

    def act(self, env, obs: np.ndarray) -> np.ndarray:
        """(B, N, 2) actions for (B, N, D) observations (inactive rows are computed and ignored)."""
        obs = np.asarray(obs)
        b, n, d = obs.shape
        return self.actions(obs.reshape(b * n, d)).reshape(b, n, 2)

    def agent_actions(self, obs: dict) -> dict:
        """{agent: (2,) action} for a ParallelEnv observation dict."""
        agents = list(obs)
        if not agents:
            return {}
        act = self.actions(np.stack([obs[a] for a in agents]))
        return dict(zip(agents, act))


def load_rllib_policy(run, name: str | None = None) -> RLlibPolicy:
    """The shared policy of a :func:`train_rllib_ppo` run folder as an :class:`RLlibPolicy`."""
    _import_rllib()
    from ray.rllib.core.rl_module.rl_module import RLModule

    path = module_path(run)
    return RLlibPolicy(RLModule.from_checkpoint(str(path.resolve())), name=name or Path(run).name)


# ---------------------------------------------------------------------------------------------
# command line
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.ray_backend", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    tr = sub.add_parser("train", help="RLlib PPO, one shared policy for every UAV, into a run folder")
    tr.add_argument("--out", required=True, help="run folder")
    tr.add_argument("--timesteps", type=int, required=True, help="budget in UAV-decisions (agent steps)")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--scenario", default="random", help="'random' or a paper scenario name")
    tr.add_argument("--num-env-runners", type=int, default=0, help="remote EnvRunners (default 0: in this process)")
    tr.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help=f"any of {', '.join(k for k in defaults() if k != 'env_overrides')} (repeatable); "
                         "other keys are EnvConfig overrides")
    args = parser.parse_args(argv)
    try:
        sets = dict(parse_set(args.set or []))
        params = {k: v for k, v in sets.items() if k in defaults()}
        params["env_overrides"] = {**params.get("env_overrides", {}),
                                   **{k: v for k, v in sets.items() if k not in defaults()}}
        res = train_rllib_ppo(args.out, args.timesteps, args.seed, args.scenario,
                              num_env_runners=args.num_env_runners, progress=True, **params)
    except ValueError as exc:  # RayUnavailableError included
        print(f"training.ray_backend: error: {exc}", file=sys.stderr)
        return 2
    last = res["last"]
    print(f"{res['iterations']} iterations, {res['timesteps']} UAV-decisions in {res['wall_time_s']:.1f} s; "
          f"ep_rew_mean {last['ep_rew_mean']}, success_rate {last['success_rate']}; wrote {res['out']}/config.json, "
          f"progress.csv, checkpoint/")
    return 0


#: ray_map and RayUnavailableError are training.ray_tasks', kept importable from here.
__all__ = ["RayUnavailableError", "load_rllib_policy", "main", "ray_map", "train_rllib_ppo", "wrap_parallel_env"]


if __name__ == "__main__":
    sys.exit(main())
