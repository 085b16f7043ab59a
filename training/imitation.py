"""Behaviour cloning and DAgger from a scripted teacher (default: the paper's expert).

Data: a teacher policy flies B random encounters (``BatchedEnv("random", B)``); every decision
of every *active* UAV gives one sample (its observation (D,), the teacher's action (2,)). The
teacher is stateful (avoidance latches, completion timers, groups), so it acts at every decision
of every episode it watches, also when another policy's action is executed: its action at the
state actually visited is the label.

BC fits an SB3 ``ActorCriticPolicy`` (the class PPO trains, so the weights initialise PPO) by
regressing its Gaussian mean on the teacher action, or, for a discrete policy
(``EnvConfig.action_bins``), by the cross-entropy of its categorical heads on the teacher action's
nearest level. DAgger (Ross et al., 2011) then rolls out a
per-env, per-decision mixture of teacher and learner, has the teacher relabel every visited
state, aggregates the data and retrains.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from stable_baselines3.common.policies import ActorCriticPolicy

from uav_formation_env.actions import nearest_levels
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.config import EncounterConfig, EnvConfig

from .learned import LearnedPolicy, action_mean, policy_action_bins


def make_teacher(teacher="expert"):
    """A teacher policy: a policy object, or a baseline name of ``baselines.make_policy`` (e.g. search).

    Raises:
        ValueError: an unknown name or an object that is not a policy.
    """
    if not isinstance(teacher, str):
        if not (hasattr(teacher, "reset") and hasattr(teacher, "act")):
            raise ValueError(f"teacher must be a policy (reset, act) or a name, got {type(teacher).__name__}")
        return teacher
    from baselines import make_policy

    try:
        return make_policy(teacher)
    except (ValueError, ImportError) as exc:
        raise ValueError(f"unknown teacher {teacher!r}: {exc}") from exc


@dataclasses.dataclass
class Rollouts:
    """Samples recorded while a (mixture) policy flew random encounters.

    Attributes:
        obs: (M, D) float32 observations of the active UAVs, decision by decision, rows in
            (env, UAV) order within a decision.
        labels: (M, 2) float32 teacher actions on those observations.
        episodes: ``episode_metrics`` of every episode that ended during the collection.
        executed: with ``trace=True``, the (B, N, 2) actions stepped at each decision.
        learner_used: with ``trace=True``, (B,) bool per decision: the learner's action was executed.
    """

    obs: np.ndarray
    labels: np.ndarray
    episodes: list
    executed: list | None = None
    learner_used: list | None = None

    @property
    def success_rate(self) -> float | None:
        """Share of the ended episodes that succeeded (None: no episode ended)."""
        return float(np.mean([m["success"] for m in self.episodes])) if self.episodes else None


def collect(teacher, n_samples: int, *, n_envs: int = 16, seed: int = 0, config: EnvConfig | None = None,
            encounter: EncounterConfig | None = None, learner=None, beta: float = 1.0, record_every: int = 1,
            label_clip: float = 1.0, trace: bool = False, progress=None) -> Rollouts:
    """Fly random encounters and record (observation, teacher action) for every active UAV.

    At each decision each env executes the teacher's action with probability ``beta``, else the
    learner's (one draw per env and decision); the teacher acts on every decision either way.
    An env whose episode ends starts the next encounter of its own generator stream at once.

    Args:
        teacher: a policy (the labeller). n_samples: stop after the decision that reaches this
            many samples (so M >= n_samples, whole decisions). n_envs: B. seed: env b is seeded
            ``seed + b``; the mixture draws use a generator seeded from ``(seed, 1)``.
        config, encounter: the env and encounter generator configs (defaults: random encounters).
        learner: the policy mixed in (needed when ``beta < 1``). beta: teacher probability in [0, 1].
        record_every: record env b's samples only at decisions t with ``(t + b) % record_every == 0``
            (the policies still act at every decision). Decisions 0.5 s apart are near duplicates,
            so recording every k-th spreads the same number of samples over k times as many
            encounters: the learner generalises over encounters, not over the frames of a few.
        label_clip: labels are the teacher's commands clipped to [-label_clip, label_clip] (the
            env clips what it executes to [-1, 1]). A scripted teacher's command saturates the
            rate for most of an avoidance turn (it is many action units from its target heading);
            clipped at 1, the turn and the small corrections near its end give similar labels, and
            a regression that is unsure whether to turn averages them into a weak turn (a
            measured failure, docs/experiments.md). With label_clip > 1 the label says how far the target is, and the
            clone's clipped mean saturates where the teacher's would. Teachers without
            ``commands`` (e.g. learned ones) give their actions.
        trace: also record the executed actions and mixture draws (for replays and tests).
        progress: called with the number of new samples after each decision (e.g. tqdm.update).

    Raises:
        ValueError: a bad count, beta outside [0, 1], or beta < 1 without a learner.
    """
    if not (isinstance(n_samples, (int, np.integer)) and n_samples >= 1):
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    if not (isinstance(beta, (int, float)) and 0.0 <= beta <= 1.0):
        raise ValueError(f"beta must be a number in [0, 1], got {beta!r}")
    if beta < 1.0 and learner is None:
        raise ValueError(f"beta = {beta} < 1 mixes in a learner: pass learner=")
    if not (isinstance(record_every, (int, np.integer)) and record_every >= 1):
        raise ValueError(f"record_every must be an integer >= 1, got {record_every!r}")
    if not (isinstance(label_clip, (int, float)) and math.isfinite(label_clip) and label_clip >= 1.0):
        raise ValueError(f"label_clip must be a finite number >= 1, got {label_clip!r}")
    commands = getattr(teacher, "commands", teacher.act)
    env = BatchedEnv("random", n_envs, config, encounter, labels=False)
    obs = env.reset(seeds=[seed + b for b in range(n_envs)])
    everyone = np.arange(n_envs)
    policies = [teacher] if learner is None else [teacher, learner]
    for pol in policies:
        pol.reset(env, everyone)
    mix = np.random.default_rng([seed, 1])
    xs, ys, episodes, executed, used = [], [], [], [], []
    count, t = 0, 0
    stagger = np.arange(n_envs)
    while count < n_samples:
        raw = commands(env, obs)
        action = np.clip(raw, -1.0, 1.0)
        label = np.clip(raw, -label_clip, label_clip)
        if learner is not None:
            use_learner = mix.random(n_envs) >= beta
            if use_learner.any():
                action = np.where(use_learner[:, None, None], learner.act(env, obs), action)
            if trace:
                used.append(use_learner)
        active = env.active & ((t + stagger) % record_every == 0)[:, None]
        t += 1
        xs.append(obs[active])
        ys.append(label[active].astype(np.float32))
        if trace:
            executed.append(np.array(action, dtype=float))
        n_new = int(active.sum())
        count += n_new
        _, _, _, _, info = env.step(action, observe=False)
        ended = info["ended"]
        episodes += [info["episode_metrics"][b] for b in ended]
        if len(ended):  # the next encounter of each ended env's own stream
            env.reset(rows=ended.tolist(), observe=False)
            for pol in policies:
                pol.reset(env, ended)
        obs = env.observe()
        if progress is not None:
            progress(n_new)
    return Rollouts(np.concatenate(xs).astype(np.float32), np.concatenate(ys), episodes,
                    executed if trace else None, used if trace and learner is not None else None)


def success_rate(policy, n_episodes: int, *, seed: int, config: EnvConfig | None = None,
                 encounter: EncounterConfig | None = None) -> float:
    """Share of ``n_episodes`` random encounters (env b seeded ``seed + b``, one episode each) that
    ``policy`` flies to success. One batch of ``n_episodes`` envs, so long episodes count as much
    as short ones."""
    env = BatchedEnv("random", n_episodes, config, encounter, labels=False)
    obs = env.reset(seeds=[seed + b for b in range(n_episodes)])
    policy.reset(env, np.arange(n_episodes))
    success = np.zeros(n_episodes, bool)
    while env.active.any():
        obs, _, _, _, info = env.step(policy.act(env, obs))
        for b in info["ended"]:
            success[b] = info["episode_metrics"][b]["success"]
    return float(success.mean())


def actor_parameters(policy: ActorCriticPolicy) -> list[torch.nn.Parameter]:
    """The parameters that shape the action mean (not the critic, not log_std)."""
    modules = [policy.pi_features_extractor, policy.mlp_extractor.policy_net, policy.action_net]
    seen, out = set(), []
    for m in modules:
        for p in m.parameters():
            if id(p) not in seen:
                seen.add(id(p))
                out.append(p)
    return out


#: Behaviour-cloning losses: on the action mean m against the teacher action y (a Box policy), or the
#: cross-entropy of a discrete policy's levels.
BC_LOSSES = ("mse", "l1", "ce")


class BCTrainer:
    """Behaviour cloning of an SB3 actor-critic: its Gaussian mean regressed on the teacher action, or
    its categorical heads fitted to the teacher action's level.

    Not the Gaussian NLL: the teacher is deterministic, so the NLL would drive log_std towards
    -inf and couple the fit of the mean to it; a loss on the mean alone leaves log_std for PPO to
    set (bc-ppo sets it explicitly). Two losses:

    * ``"mse"`` (default): mean squared error (the NLL at a fixed std). Where the observation
      does not determine the teacher's side (it decides on the world state, latched), it predicts
      the average of -1 and +1, a weaker turn.
    * ``"l1"``: mean absolute error, whose minimiser is the conditional median: the majority side
      at full rate. Its gradient has the same size for small and large errors, so it fits the
      small corrections of formation keeping and goal tracking worse; in a 4-iteration DAgger
      (1.2 M samples, [128, 128]) L1 flew 0-5 % of 64 random encounters to success, MSE 12.5 %.
    * ``"ce"``, the loss of a discrete policy (``MultiDiscrete([n, n])``, ``EnvConfig.action_bins``)
      and only of one: the cross-entropy of each channel's categorical distribution on the label's
      nearest level (``actions.nearest_levels``; the labels stay continuous in the data and are binned
      here). A classifier acting by its mode cannot average a left and a right turn into none.

    Only the actor's parameters are trained.

    Args:
        policy: the ActorCriticPolicy to train in place.
        learning_rate: Adam step size. batch_size: samples per minibatch. loss: one of BC_LOSSES.
        seed: seeds the torch generator that shuffles the minibatches.
    """

    def __init__(self, policy: ActorCriticPolicy, learning_rate: float = 1e-3, batch_size: int = 1024,
                 seed: int = 0, loss: str = "mse"):
        if not (isinstance(batch_size, (int, np.integer)) and batch_size >= 1):
            raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        if not (isinstance(learning_rate, (int, float)) and math.isfinite(learning_rate) and learning_rate > 0):
            raise ValueError(f"learning_rate must be a finite number > 0, got {learning_rate!r}")
        if loss not in BC_LOSSES:
            raise ValueError(f"loss must be one of {BC_LOSSES}, got {loss!r}")
        self.bins = policy_action_bins(policy.action_space)
        if (loss == "ce") != bool(self.bins):
            raise ValueError(f"loss={loss!r} does not fit a policy acting in {policy.action_space}: a discrete "
                             f"policy (action_bins > 0) is trained with loss='ce', a Box policy with 'mse' or 'l1'")
        self.policy = policy
        self.batch_size = int(batch_size)
        self.loss_name = loss
        self.optimizer = torch.optim.Adam(actor_parameters(policy), lr=float(learning_rate))
        self.generator = torch.Generator().manual_seed(int(seed))

    def _loss(self, mean: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """Sum over the batch and both action channels (``mean``: the head's output, logits for "ce")."""
        if self.bins:
            target = torch.from_numpy(nearest_levels(labels.numpy(), self.bins)).reshape(-1)
            return torch.nn.functional.cross_entropy(mean.reshape(-1, self.bins), target, reduction="sum")
        err = mean - labels
        return torch.sum(err * err) if self.loss_name == "mse" else torch.sum(torch.abs(err))

    def epoch(self, obs: torch.Tensor, labels: torch.Tensor) -> float:
        """One pass over (obs (M, D), labels (M, 2)) in shuffled minibatches; mean loss per entry."""
        self.policy.set_training_mode(True)
        order = torch.randperm(len(obs), generator=self.generator)
        total = 0.0
        for start in range(0, len(obs), self.batch_size):
            idx = order[start:start + self.batch_size]
            loss = self._loss(action_mean(self.policy, obs[idx]), labels[idx])
            self.optimizer.zero_grad()
            (loss / (2 * len(idx))).backward()
            self.optimizer.step()
            total += float(loss.detach())
        self.policy.set_training_mode(False)
        return total / (2 * len(obs))

    def loss(self, obs: torch.Tensor, labels: torch.Tensor, chunk: int = 65536) -> float:
        """Mean loss per entry of the current mean on (obs, labels), no update."""
        with torch.no_grad():
            total = sum(float(self._loss(action_mean(self.policy, obs[i:i + chunk]), labels[i:i + chunk]))
                        for i in range(0, len(obs), chunk))
        return total / (2 * len(obs))

    def state_dict(self) -> dict:
        """Optimizer and shuffling-generator state (to resume exactly)."""
        return {"optimizer": self.optimizer.state_dict(), "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])


def as_tensors(obs: np.ndarray, labels: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """float32 torch views of a dataset (M, D), (M, 2)."""
    return torch.from_numpy(np.ascontiguousarray(obs, np.float32)), torch.from_numpy(
        np.ascontiguousarray(labels, np.float32))


def beta_schedule(iteration: int, beta0: float = 1.0, decay: float = 0.5) -> float:
    """Teacher probability of DAgger iteration i: ``beta0 * decay**i`` (iteration 0 is pure teacher: 1).

    With the defaults: 1 (BC data), 0.5, 0.25, 0.125, ...
    """
    if not (0.0 <= beta0 <= 1.0 and 0.0 <= decay <= 1.0):
        raise ValueError(f"beta0 and decay must be in [0, 1], got beta0={beta0!r}, decay={decay!r}")
    return 1.0 if iteration == 0 else float(beta0 * decay ** iteration)


def dagger_seed(seed: int, iteration: int) -> int:
    """Env seed base of DAgger iteration i (env b: + b): every iteration flies new encounters."""
    return seed + 100_003 * iteration


class DAgger:
    """DAgger (Ross et al., 2011) with a scripted teacher, one :meth:`iteration` at a time.

    Iteration 0 collects pure teacher data and builds the learner (``make_trainer`` gets those
    observations, e.g. for the observation statistics). Iteration i >= 1 flies the mixture with
    teacher probability ``beta_schedule(i, beta0, decay)``, the teacher labelling every visited
    state. The data of all iterations are aggregated; training warm-starts from the current
    weights and runs ``epochs`` epochs over the whole aggregate.

    Args:
        teacher: the labelling policy. make_trainer: (obs (M, D)) -> BCTrainer of a new learner.
        samples: samples collected per iteration. epochs: epochs per iteration. n_envs: B.
        seed: iteration i's envs are seeded ``dagger_seed(seed, i) + b``.
        beta0, decay: the teacher-probability schedule. record_every, label_clip: see :func:`collect`.
        config, encounter: env configs.
    """

    def __init__(self, teacher, make_trainer, *, samples: int, epochs: int, n_envs: int, seed: int,
                 beta0: float = 1.0, decay: float = 0.5, record_every: int = 1, label_clip: float = 1.0,
                 config: EnvConfig | None = None,
                 encounter: EncounterConfig | None = None):
        beta_schedule(1, beta0, decay)  # validates
        self.teacher, self.make_trainer = teacher, make_trainer
        self.samples, self.epochs, self.n_envs, self.seed = samples, epochs, n_envs, seed
        self.beta0, self.decay, self.config, self.encounter = beta0, decay, config, encounter
        self.record_every, self.label_clip = record_every, label_clip
        self.trainer: BCTrainer | None = None
        self.dataset: tuple[np.ndarray, np.ndarray] | None = None

    def iteration(self, i: int, progress=None, on_epoch=None) -> dict:
        """Run iteration i (collect, relabel, aggregate, retrain).

        Args:
            progress: called with the number of new samples per decision. on_epoch: called with
                (epoch, loss) after each epoch.

        Returns:
            iteration, beta, samples (aggregate size), new_samples, new_data_loss (the learner's
            loss on the new states before retraining; None at iteration 0), loss (last epoch),
            rollout_success_rate and rollout_episodes (the mixture's episodes).
        """
        if (i == 0) != (self.trainer is None):
            raise ValueError(f"DAgger iteration {i}: iteration 0 must come first and only once")
        beta = beta_schedule(i, self.beta0, self.decay)
        mode = "rate" if self.config is None else self.config.action_mode   # BatchedEnv's default config: rate
        learner = None if i == 0 else LearnedPolicy(self.trainer.policy, name="dagger", action_mode=mode)
        ro = collect(self.teacher, self.samples, n_envs=self.n_envs, seed=dagger_seed(self.seed, i),
                     config=self.config, encounter=self.encounter, learner=learner, beta=beta,
                     record_every=self.record_every, label_clip=self.label_clip, progress=progress)
        if self.trainer is None:
            self.trainer = self.make_trainer(ro.obs)
        new_loss = None if i == 0 else self.trainer.loss(*as_tensors(ro.obs, ro.labels))
        if self.dataset is None:
            self.dataset = (ro.obs, ro.labels)
        else:
            self.dataset = (np.concatenate([self.dataset[0], ro.obs]), np.concatenate([self.dataset[1], ro.labels]))
        obs_t, lab_t = as_tensors(*self.dataset)
        loss = None
        for e in range(self.epochs):
            loss = self.trainer.epoch(obs_t, lab_t)
            if on_epoch is not None:
                on_epoch(e, loss)
        return {"iteration": i, "beta": beta, "samples": len(self.dataset[0]), "new_samples": len(ro.obs),
                "new_data_loss": new_loss, "loss": loss, "rollout_success_rate": ro.success_rate,
                "rollout_episodes": len(ro.episodes)}
