"""CleanRL-style PPO over the PettingZoo ParallelEnv, one shared policy for every UAV.

The loop of PettingZoo's CleanRL tutorial, made to survive agents that leave mid-episode: every
possible agent owns a row of fixed-size buffers (T, N, ...), ``live`` marks the rows that acted,
actions are sent for every possible agent (the env ignores those of departed agents) and an
episode ends when ``env.agents`` is empty. Works on the variable ``random`` scenario (1-6 UAVs,
rows of absent UAVs stay masked) and on its fixed-size form ``--n-uavs 3``.

Run (needs the ``train`` extra)::

    python examples/cleanrl_ppo.py --iterations 20 --num-steps 512 --n-uavs 3

It prints one line per iteration: the agent-steps collected, the episodes finished so far, the
mean return per UAV of the episodes finished in it, and the policy, value and entropy losses.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from torch import nn

import uav_formation_env as ufe


class Agent(nn.Module):
    """Gaussian actor (state-independent log std) and critic, both MLPs of the ego observation."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 64):
        super().__init__()

        def mlp(out):
            return nn.Sequential(nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                                 nn.Linear(hidden, out))

        self.actor, self.critic = mlp(act_dim), mlp(1)
        self.log_std = nn.Parameter(torch.full((act_dim,), -0.5))

    def value(self, obs):
        return self.critic(obs).squeeze(-1)

    def act(self, obs, action=None):
        """(action, log-prob, entropy, value) for obs (..., obs_dim); samples when action is None."""
        dist = torch.distributions.Normal(self.actor(obs), self.log_std.exp())
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.value(obs)


def _rows(d: dict, names: list, fill) -> np.ndarray:
    """Dict {agent: value} to an array with one row per possible agent (``fill`` where absent)."""
    return np.stack([np.asarray(d.get(a, fill), dtype=np.float32) for a in names])


def main(argv=None) -> dict:
    """Train; returns {"agent_steps", "episodes", "returns" (per finished episode), "losses"}."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--num-steps", type=int, default=512, help="decisions per rollout")
    p.add_argument("--scenario", default="random")
    p.add_argument("--n-uavs", type=int, default=None, help="fixed formation size of the random scenario")
    p.add_argument("--update-epochs", type=int, default=4)
    p.add_argument("--minibatches", type=int, default=4)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--gae-lambda", type=float, default=0.95)
    p.add_argument("--clip", type=float, default=0.2)
    p.add_argument("--ent-coef", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    for name in ("iterations", "num_steps", "update_epochs", "minibatches"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")

    torch.manual_seed(args.seed)
    torch.set_num_threads(1)  # networks this small run fastest on one thread (and leave the other cores alone)
    env = ufe.parallel_env(args.scenario, n_uavs=args.n_uavs)
    names = env.possible_agents
    n, t_max = len(names), args.num_steps
    obs_dim, act_dim = env.observation_space(names[0]).shape[0], env.action_space(names[0]).shape[0]
    agent = Agent(obs_dim, act_dim)
    opt = torch.optim.Adam(agent.parameters(), lr=args.lr, eps=1e-5)
    zero_obs = np.zeros(obs_dim, np.float32)

    b_obs = torch.zeros(t_max, n, obs_dim)
    b_act = torch.zeros(t_max, n, act_dim)
    b_logp, b_rew, b_val = (torch.zeros(t_max, n) for _ in range(3))
    b_live, b_done = torch.zeros(t_max, n, dtype=torch.bool), torch.zeros(t_max, n, dtype=torch.bool)

    obs, _ = env.reset(seed=args.seed)
    ep_ret, returns, losses, episodes, agent_steps = np.zeros(n), [], [], 0, 0
    for it in range(args.iterations):
        first_return = len(returns)
        for t in range(t_max):
            live = torch.as_tensor([a in env.agents for a in names])
            x = torch.as_tensor(_rows(obs, names, zero_obs))
            with torch.no_grad():
                action, logp, _, value = agent.act(x)
            # an action for every possible agent, as the tutorial's unbatchify sends: the env ignores departed ones
            obs_next, rew, term, trunc, _ = env.step({a: action[i].numpy() for i, a in enumerate(names)})
            r = torch.as_tensor(_rows(rew, names, 0.0))
            left = torch.as_tensor(_rows(term, names, 0.0) + _rows(trunc, names, 0.0) > 0)
            b_obs[t], b_act[t], b_logp[t], b_val[t], b_rew[t] = x, action, logp, value, r * live
            b_live[t], b_done[t] = live, left | ~live   # an absent row never bootstraps from the next one
            ep_ret += r.numpy() * live.numpy()
            agent_steps += int(live.sum())
            # departed agents keep their last observation: their row is masked from the next step on
            obs = {**obs, **obs_next}
            if not env.agents:
                returns.append(float(ep_ret.sum() / env.scenario.n_uavs))
                episodes += 1
                ep_ret[:] = 0.0
                obs, _ = env.reset()
        with torch.no_grad():
            x = torch.as_tensor(_rows(obs, names, zero_obs))
            next_value = agent.value(x)
            adv, last = torch.zeros(t_max, n), torch.zeros(n)
            for t in reversed(range(t_max)):  # GAE, each possible agent on its own
                nxt = next_value if t == t_max - 1 else b_val[t + 1]
                keep = (~b_done[t]).float()
                delta = b_rew[t] + args.gamma * nxt * keep - b_val[t]
                last = delta + args.gamma * args.gae_lambda * keep * last
                adv[t] = last
            ret = adv + b_val
        m = b_live.reshape(-1)
        f_obs, f_act, f_logp = b_obs.reshape(-1, obs_dim)[m], b_act.reshape(-1, act_dim)[m], b_logp.reshape(-1)[m]
        f_adv, f_ret = adv.reshape(-1)[m], ret.reshape(-1)[m]
        size = len(f_adv)
        mb = max(size // args.minibatches, 1)
        for _ in range(args.update_epochs):
            perm = torch.randperm(size)
            for start in range(0, size, mb):
                i = perm[start:start + mb]
                _, logp, ent, value = agent.act(f_obs[i], f_act[i])
                a = f_adv[i]
                a = (a - a.mean()) / (a.std() + 1e-8) if len(i) > 1 else a
                ratio = (logp - f_logp[i]).exp()
                pg = torch.max(-a * ratio, -a * ratio.clamp(1 - args.clip, 1 + args.clip)).mean()
                v_loss = 0.5 * ((value - f_ret[i]) ** 2).mean()
                loss = pg + 0.5 * v_loss - args.ent_coef * ent.mean()
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
                opt.step()
        last_losses = {"policy": pg.item(), "value": v_loss.item(), "entropy": ent.mean().item()}
        losses.append(last_losses)
        new = returns[first_return:]
        mean_ret = f"{np.mean(new):9.2f}" if new else "      n/a"
        print(f"iter {it + 1:3d}  agent-steps {agent_steps:7d}  episodes {episodes:4d}  mean return {mean_ret}  "
              f"policy loss {last_losses['policy']:8.4f}  value loss {last_losses['value']:10.3f}  "
              f"entropy {last_losses['entropy']:6.3f}", flush=True)
    env.close()
    return {"agent_steps": agent_steps, "episodes": episodes, "returns": returns, "losses": losses}


if __name__ == "__main__":
    main()
