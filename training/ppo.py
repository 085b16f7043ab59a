"""Parameter-shared PPO (Stable-Baselines3) on the formation VecEnv, and PPO initialised from BC.

Rows of :func:`training.make_vec_env` are (env, UAV) pairs, so one policy flies every UAV. A
timestep is one row-decision: one per real UAV per env step (env b flies formations of a fixed
size n_b, so there are no padding rows; a UAV that left before its env's episode ended holds its
last observation with reward 0 until the env resets, and its episode is terminated there).

Hyper-parameters (:class:`training.params.PPOParams`), for a decision every 0.5 s and episodes of a few hundred
to ~2,000 decisions:

* ``gamma = 0.995``: a horizon of ~200 decisions (100 s), the time from detecting an obstacle
  (d_RG = 6 km at a closing speed of 40-150 m/s) to completing the avoidance, so the
  separation and collision terms reach back to the decision that causes them.
* ``gae_lambda = 0.95``, ``n_steps = 256`` decisions per row (128 s of flight, a whole
  avoidance) x 16 envs (52 UAV rows: sizes 1..6 spread over the envs) = 13,312 samples per
  rollout, ``batch_size = 4,096`` (3 full minibatches and a part; 6 when every env had 6 rows),
  ``n_epochs = 5``, ``learning_rate = 3e-4``, ``clip_range = 0.2``,
  ``max_grad_norm = 0.5``, ``ent_coef = 0`` (the Gaussian's own std explores).
* ``net_arch = [64, 64]`` for the actor and the critic (separate networks; ~10k parameters
  each, a model zip of ~100 kB).

BC-initialised PPO (``bc-ppo``, :class:`training.params.BCPPOParams`) loads the cloned actor and sets
``log_std = -1.2`` (std 0.3 of the +-1 action range): std 1 (PPO's default) would replace the
cloned mean by noise at the start, and the first returns would train the critic on behaviour
that is not the policy's. It then trains only the critic for ``vf_warmup_rollouts`` rollouts
(the actor frozen): the cloned critic head is untrained, and policy-gradient steps on the
advantages of a random critic are noise that degrades the clone before the critic is any good.
A smaller learning rate (1e-4) and ``target_kl = 0.02`` (SB3 stops an update's epochs early past
1.5 x target_kl) keep the updates close to the clone.

Residual PPO (``train ppo --set action_mode=residual``, docs/learning.md section 7) acts as a
correction to the collision-cone expert's command; the action net starts at zero
(:func:`zero_actor_mean`), so the untrained policy is the expert, and ``vf_warmup_rollouts`` (0 by default
for ``ppo``) trains the critic on the expert's returns before the actor moves.

``keep_best`` (the default) keeps the best evaluated checkpoint as ``model.zip``; the best of many
evaluations on the same 64 encounters is biased upwards, so judge it on the validation set
(``benchmarks/validation.py``). How these settings were reached: docs/experiments.md.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback

from .imitation import actor_parameters

_SB3_KEYS = ("learning_rate", "n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda", "clip_range",
             "ent_coef", "vf_coef", "max_grad_norm", "target_kl")


def make_ppo(env, params: dict, seed: int, tb_folder=None, policy_kwargs: dict | None = None) -> PPO:
    """A fresh SB3 PPO on ``env`` with ``params`` (fields of training.params.PPOParams) and ``seed``.

    ``policy_kwargs`` (e.g. a BC model's: its net_arch and observation normaliser) replace the
    ones built from ``params``.

    Raises:
        ValueError: a bad hyper-parameter (SB3's own assertions are turned into ValueError).
    """
    rows = env.num_envs * params["n_steps"]
    if params["batch_size"] > rows:
        raise ValueError(f"batch_size = {params['batch_size']} exceeds the rollout size n_steps x rows = "
                         f"{params['n_steps']} x {env.num_envs} = {rows}")
    try:
        model = PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0,
                    policy_kwargs={**({"net_arch": list(params["net_arch"])} if "net_arch" in params else {}),
                                   **(policy_kwargs or {}), "log_std_init": params["log_std_init"]},
                    **{k: params[k] for k in _SB3_KEYS})
    except (AssertionError, TypeError) as exc:
        raise ValueError(f"bad PPO hyper-parameter: {exc}") from exc
    if tb_folder is not None:
        from stable_baselines3.common.logger import configure

        model.set_logger(configure(str(tb_folder), ["tensorboard"]))
    return model


def init_from(model: PPO, source: PPO, log_std: float) -> None:
    """Copy ``source``'s policy weights (BC or DAgger) into ``model``, then set ``log_std`` (a Gaussian
    policy's; a discrete policy explores by its categorical distributions and has none).

    Raises:
        ValueError: the two policies differ in architecture or spaces.
    """
    if source.observation_space.shape != model.observation_space.shape:
        raise ValueError(f"--init model observes {source.observation_space.shape}, this env gives "
                         f"{model.observation_space.shape}")
    try:
        model.policy.load_state_dict(source.policy.state_dict(), strict=True)
    except RuntimeError as exc:
        raise ValueError(f"--init model's network differs from this PPO's: {exc}") from exc
    if hasattr(model.policy, "log_std"):
        with torch.no_grad():
            model.policy.log_std.fill_(float(log_std))


def zero_actor_mean(model: PPO) -> None:
    """Zero the action net's weights and bias, so the Gaussian policy's mean is 0 for every observation.

    ``train ppo`` does it in ``action_mode="residual"``: a mean of 0 adds nothing to the expert's command,
    so the untrained policy flies the expert and PPO explores corrections around it (SB3's own init,
    orthogonal with gain 0.01, gives means of a few hundredths: an expert with a bias). The gradients
    through the zero layer are not zero (they are the hidden activations), so it learns as usual.
    """
    with torch.no_grad():
        model.policy.action_net.weight.zero_()
        model.policy.action_net.bias.zero_()


def freeze_actor(model: PPO, frozen: bool) -> None:
    """Freeze (or unfreeze) the actor and log_std (if Gaussian), so PPO's update trains only the critic."""
    std = [model.policy.log_std] if hasattr(model.policy, "log_std") else []
    for p in actor_parameters(model.policy) + std:
        p.requires_grad_(not frozen)


class RolloutLog(BaseCallback):
    """One progress row per PPO rollout and update, a checkpoint every ``checkpoint_every`` rollouts.

    Episode statistics are those of the episodes that ended in the rollout: ``ep_rew_mean`` is
    the mean per-UAV return, ``ep_len_mean`` the mean row-episode length (the env episode's
    decisions), ``success_rate`` the share of env episodes that succeeded. The row
    is written at the start of the next rollout (or at the end of training), when SB3's logger
    holds the losses of the update that followed the rollout.

    Args:
        first_rows: (R,) bool, the rows that report their env's episode (UAV 0 of each env:
            ``FormationVecEnv.row_uav == 0``). write_row: called with the row dict.
        checkpoint: called with the model every ``checkpoint_every`` rollouts and at the end.
        wall_offset: wall time already spent by earlier sessions of this run [s].
        phase: label of the rows (``warmup`` or ``ppo``).
        progress: a tqdm bar to advance by the timesteps.
        validate: called with (model, rollouts done) before each row is written; its return
            value (None: no evaluation this rollout) is the row's ``eval_success_rate``.
    """

    LOSSES = {"loss": "train/loss", "policy_loss": "train/policy_gradient_loss", "value_loss": "train/value_loss",
              "entropy_loss": "train/entropy_loss", "approx_kl": "train/approx_kl",
              "clip_fraction": "train/clip_fraction", "explained_variance": "train/explained_variance",
              "std": "train/std"}

    def __init__(self, first_rows, write_row, checkpoint, checkpoint_every: int = 1, wall_offset: float = 0.0,
                 phase: str = "ppo", progress=None, rollouts_done: int = 0, validate=None):
        super().__init__()
        self.first_rows = np.asarray(first_rows, dtype=bool)
        self.write_row = write_row
        self.checkpoint = checkpoint
        self.every = max(int(checkpoint_every), 1)
        self.wall_offset = wall_offset
        self.phase = phase
        self.bar = progress
        self.rollouts = rollouts_done
        self.validate = validate
        self._pending = None
        self._t0 = time.perf_counter()
        self._returns, self._lengths, self._success = [], [], []

    def wall_time(self) -> float:
        return self.wall_offset + time.perf_counter() - self._t0

    def _on_rollout_start(self) -> None:
        self._flush()

    def _on_training_end(self) -> None:
        self._flush()

    def _flush(self):
        if self._pending is None:
            return
        values = self.logger.name_to_value
        row = {**self._pending, **{k: values.get(v) for k, v in self.LOSSES.items()}}
        self._pending = None
        self.rollouts += 1
        row["iteration"] = self.rollouts
        if self.validate is not None:
            row["eval_success_rate"] = self.validate(self.model, self.rollouts)
        self.write_row(row)
        if self.rollouts % self.every == 0:
            self.checkpoint(self.model, self.rollouts, self.wall_time())

    def _on_step(self) -> bool:
        dones, infos = self.locals["dones"], self.locals["infos"]
        for r in np.flatnonzero(dones):  # only rows whose episode ended now carry these keys
            info = infos[r]
            if "episode" in info:
                self._returns.append(info["episode"]["r"])
                self._lengths.append(info["episode"]["l"])
            if self.first_rows[r] and "episode_metrics" in info:
                self._success.append(bool(info["episode_metrics"]["success"]))
        if self.bar is not None:
            self.bar.update(self.training_env.num_envs)
        return True

    def _on_rollout_end(self) -> None:
        self._pending = {
            "phase": self.phase, "timesteps": int(self.num_timesteps), "wall_time_s": round(self.wall_time(), 2),
            "ep_rew_mean": float(np.mean(self._returns)) if self._returns else None,
            "ep_len_mean": float(np.mean(self._lengths)) if self._lengths else None,
            "success_rate": float(np.mean(self._success)) if self._success else None,
            "episodes": len(self._success)}
        self._returns, self._lengths, self._success = [], [], []
