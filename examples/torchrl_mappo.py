"""MAPPO with TorchRL over the PettingZoo ParallelEnv: shared actor, centralised critic.

TorchRL's ``PettingZooWrapper`` needs every possible agent present at reset, so the example uses
the fixed-size form of the random scenario, ``parallel_env("random", n_uavs=N)``. With
``use_mask=True`` and ``done_on_any=False`` an episode goes on until the last UAV has left; the
``("uav", "mask")`` entry marks the UAVs still flying and is the loss mask, so departed UAVs add
nothing to the PPO objective.

Run (needs the ``marl`` extra)::

    python examples/torchrl_mappo.py --iterations 10 --frames-per-batch 1000 --n-uavs 3

It prints one line per iteration: the decisions collected so far, the mean reward per live UAV
and decision in the batch, the episodes that ended in it and the last minibatch's losses.
"""

from __future__ import annotations

import argparse

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss, ValueEstimators

import uav_formation_env as ufe

GROUP = "uav"  # TorchRL groups agents by the prefix of their names (uav_0, uav_1, ...)


def make_env(n_uavs: int, seed: int) -> PettingZooWrapper:
    """The fixed-size random scenario as a TorchRL env (batch of one, agents in group ``uav``)."""
    return PettingZooWrapper(env=ufe.parallel_env("random", n_uavs=n_uavs), use_mask=True, done_on_any=False,
                             seed=seed)


def main(argv=None) -> dict:
    """Train; returns {"frames", "episodes", "mean_rewards" (per iteration), "losses"}."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--frames-per-batch", type=int, default=1000, help="decisions per iteration")
    p.add_argument("--n-uavs", type=int, default=3)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--minibatch", type=int, default=250, help="decisions per minibatch")
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    for name in ("iterations", "frames_per_batch", "epochs", "minibatch"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")

    torch.manual_seed(args.seed)
    torch.set_num_threads(1)  # networks this small run fastest on one thread
    env = make_env(args.n_uavs, args.seed)
    n, obs_dim = len(env.group_map[GROUP]), env.observation_spec[GROUP, "observation"].shape[-1]
    act_dim = env.full_action_spec[GROUP, "action"].shape[-1]

    actor_net = nn.Sequential(
        MultiAgentMLP(n_agent_inputs=obs_dim, n_agent_outputs=2 * act_dim, n_agents=n, centralised=False,
                      share_params=True, depth=2, num_cells=64, activation_class=nn.Tanh),
        NormalParamExtractor())
    policy = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "loc"), (GROUP, "scale")]),
        spec=env.full_action_spec[GROUP, "action"], in_keys=[(GROUP, "loc"), (GROUP, "scale")],
        out_keys=[(GROUP, "action")], distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=True)
    # centralised critic: each UAV's value sees every UAV's observation (MAPPO)
    critic = TensorDictModule(
        MultiAgentMLP(n_agent_inputs=obs_dim, n_agent_outputs=1, n_agents=n, centralised=True, share_params=True,
                      depth=2, num_cells=64, activation_class=nn.Tanh),
        in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "state_value")])

    loss = ClipPPOLoss(actor_network=policy, critic_network=critic, clip_epsilon=0.2, entropy_coeff=1e-3,
                       normalize_advantage=False)
    loss.set_keys(reward=(GROUP, "reward"), action=(GROUP, "action"), value=(GROUP, "state_value"),
                  done=(GROUP, "done"), terminated=(GROUP, "terminated"), sample_log_prob=policy.log_prob_keys[0])
    loss.loss_mask_key = (GROUP, "mask")  # departed UAVs are zero-padded rows: not in the objective
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
    opt = torch.optim.Adam(loss.parameters(), lr=args.lr)

    collector = Collector(env, policy, frames_per_batch=args.frames_per_batch,
                          total_frames=args.frames_per_batch * args.iterations, device="cpu",
                          auto_register_policy_transforms=False)  # a feed-forward policy needs no InitTracker
    frames, episodes, mean_rewards, losses = 0, 0, [], []
    for it, data in enumerate(collector):
        with torch.no_grad():
            loss.value_estimator(data, params=loss.critic_network_params,
                                 target_params=loss.target_critic_network_params)
        mask = data[GROUP, "mask"]
        reward = data["next", GROUP, "reward"].squeeze(-1)
        mean_rewards.append(float(reward[mask].mean()) if mask.any() else 0.0)
        ended = int(data["next", "done"].sum())
        episodes += ended
        frames += data.numel()
        flat = data.reshape(-1)
        for _ in range(args.epochs):
            for idx in torch.randperm(flat.numel()).split(args.minibatch):
                out = loss(flat[idx])
                total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                opt.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
                opt.step()
        collector.update_policy_weights_()
        last = {k: out[k].item() for k in ("loss_objective", "loss_critic", "loss_entropy")}
        losses.append(last)
        print(f"iter {it + 1:3d}  decisions {frames:7d}  mean reward {mean_rewards[-1]:8.4f}  "
              f"episodes ended {ended:3d}  objective {last['loss_objective']:8.4f}  critic {last['loss_critic']:9.4f}  "
              f"entropy {last['loss_entropy']:8.4f}", flush=True)
    collector.shutdown()
    return {"frames": frames, "episodes": episodes, "mean_rewards": mean_rewards, "losses": losses}


if __name__ == "__main__":
    main()
