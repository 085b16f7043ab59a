"""Trained models behind the policy protocol (``baselines.policy``): one file format, one loader.

Every model ``uav-formation train`` writes (BC, DAgger, PPO, BC-initialised PPO) is a
Stable-Baselines3 ``PPO.save`` zip whose policy is an SB3 ``ActorCriticPolicy``, so one loader
reads them all and a cloned policy can initialise PPO. The zip carries a ``uav_formation``
metadata dict (format version, algorithm, the observation config, action mode and action bins the
model was trained on; models written before the action mode existed act in ``"rate"``, before the
bins existed in continuous actions, before ``ObsConfig.time_feature`` existed observe without the time
entry). The reward weights (e.g. ``RewardConfig.timeout``) are not part of it: they change what a model
was trained for, not what its actions mean (the run's ``config.json`` holds them). A discrete model
(``EnvConfig.action_bins = n``: ``MultiDiscrete([n, n])``, a categorical head) acts with its
distribution's mode (argmax), mapped to the continuous action of its level
(``uav_formation_env.actions.level_actions``); the run's ``config.json`` sits beside it. Evaluation
also takes a plain SB3 actor-critic zip (e.g. the README's quick start: ``PPO("MlpPolicy",
make_vec_env(...))`` then ``model.save``); without metadata it observes the default ObsConfig and acts
in rate mode, and its spaces must match.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from uav_formation_env.actions import level_actions
from uav_formation_env.batch_env import random_config
from uav_formation_env.config import (
    ACTION_BINS_RANGE,
    ACTION_MODES,
    RESIDUAL_GATES,
    EnvConfig,
    ObsConfig,
    valid_action_bins,
)
from uav_formation_env.observations import ObsLayout

#: Version of the metadata written into every model zip (``model.uav_formation["format"]``).
MODEL_FORMAT = 1
#: Attribute of the SB3 model that holds the metadata (SB3 saves and restores plain attributes).
META_ATTR = "uav_formation"


def model_metadata(algo: str, config: EnvConfig) -> dict:
    """The metadata dict stored in a model zip: format, algorithm, observation config, action mode, residual
    gate and bins."""
    return {"format": MODEL_FORMAT, "algo": algo, "obs": dataclasses.asdict(config.obs),
            "decision_interval": int(config.decision_interval), "action_mode": config.action_mode,
            "residual_gate": config.residual_gate, "action_bins": int(config.action_bins)}


def _metadata_choice(meta: dict | None, key: str, default: str, allowed: tuple) -> str:
    """``meta[key]``, or ``default`` without metadata or for models saved before the key existed.

    Raises:
        ValueError: a value that is not one of ``allowed``, naming the key.
    """
    value = default if meta is None else meta.get(key, default)
    if value not in allowed:
        raise ValueError(f"model metadata {key} must be one of {allowed}, got {value!r}")
    return value


def metadata_action_mode(meta: dict | None) -> str:
    """The action mode of a model's metadata (``"rate"`` for models saved before the mode existed)."""
    return _metadata_choice(meta, "action_mode", "rate", ACTION_MODES)


def metadata_residual_gate(meta: dict | None) -> str:
    """The residual gate of a model's metadata (``"always"`` for models saved before the gate existed)."""
    return _metadata_choice(meta, "residual_gate", "always", RESIDUAL_GATES)


def metadata_action_bins(meta: dict | None) -> int:
    """The action bins of a model's metadata (0, continuous, without metadata or for models saved
    before the bins existed).

    Raises:
        ValueError: not 0 nor an odd integer in ``ACTION_BINS_RANGE``.
    """
    bins = 0 if meta is None else meta.get("action_bins", 0)
    if not valid_action_bins(bins):
        lo, hi = ACTION_BINS_RANGE
        raise ValueError(f"model metadata action_bins must be 0 or an odd integer in [{lo}, {hi}], got {bins!r}")
    return bins


def policy_action_bins(space) -> int:
    """The levels per channel of a policy's action space: 0 for ``Box(-1, 1, (2,))``, n for
    ``MultiDiscrete([n, n])`` with n odd in ``ACTION_BINS_RANGE``.

    Raises:
        ValueError: any other space, naming it.
    """
    if isinstance(space, spaces.Box) and space.shape == (2,) and (space.low == -1).all() and (space.high == 1).all():
        return 0
    if isinstance(space, spaces.MultiDiscrete) and space.nvec.shape == (2,) and space.nvec[0] == space.nvec[1] \
            and space.nvec[0] > 0 and valid_action_bins(int(space.nvec[0])):
        return int(space.nvec[0])
    lo, hi = ACTION_BINS_RANGE
    raise ValueError(f"the model's action space {space} does not match the env's Box(-1.0, 1.0, (2,), float32) "
                     f"(or MultiDiscrete([n, n]) with n odd in [{lo}, {hi}]: EnvConfig.action_bins)")


class ObsNormalizer(BaseFeaturesExtractor):
    """Features ``(obs - mean) / std`` with a fixed per-entry mean and std (buffers, saved with the weights).

    The observation entries differ in spread by orders of magnitude (formation-slot offsets are a
    few hundredths of P, unit vectors span [-1, 1]); standardising them with the teacher data's
    statistics lets one learning rate fit all of them. Being part of the policy, it travels with
    the model into PPO and evaluation, which still feed the env's raw observations.

    An entry with ``std = inf`` is dropped: its feature is 0 for every finite observation (the
    env's are clipped to [-1, 1]); ``drop_own_rates`` in training. The critic shares this
    extractor, so in bc-ppo it does not see the dropped entries either.

    Args:
        observation_space: the (D,) Box. mean, std: (D,) sequences; mean finite, std > 0 (inf: dropped).
    """

    def __init__(self, observation_space: spaces.Box, mean=None, std=None):
        d = int(observation_space.shape[0])
        super().__init__(observation_space, d)
        mean = np.zeros(d) if mean is None else np.asarray(mean, float)
        std = np.ones(d) if std is None else np.asarray(std, float)
        if mean.shape != (d,) or std.shape != (d,) or not (np.isfinite(mean).all() and (std > 0).all()
                                                            and not np.isnan(std).any()):
            raise ValueError(f"ObsNormalizer: mean and std must be ({d},) arrays, mean finite, std > 0 (inf drops "
                             f"an entry), got shapes {mean.shape}, {std.shape}")
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return (observations - self.mean) / self.std


def normalizer_kwargs(obs: np.ndarray, min_std: float = 0.02, drop=()) -> dict:
    """SB3 ``policy_kwargs`` entries for an :class:`ObsNormalizer` fitted to observations (M, D).

    ``min_std`` caps the gain of rarely non-zero entries (e.g. the valid flag of the 4th obstacle)
    at 1 / min_std, so a state unseen in the data cannot blow up the first layer's input.
    ``drop``: indices of entries the policy does not see (std = inf).
    """
    obs = np.asarray(obs, dtype=np.float64)
    std = np.maximum(obs.std(0), min_std)
    std[list(drop)] = np.inf
    return {"features_extractor_class": ObsNormalizer,
            "features_extractor_kwargs": {"mean": obs.mean(0).tolist(), "std": std.tolist()}}


def own_rate_entries(layout) -> list[int]:
    """Indices of the own turn and climb rates (psi_rate / r_lim, gamma_rate / q_lim) in the
    observation of ``layout`` (an ObsLayout)."""
    start = layout["own"].start
    return [start + 2, start + 3]


def action_mean(policy: ActorCriticPolicy, obs: torch.Tensor) -> torch.Tensor:
    """The action head's output for observations (M, D): the Gaussian mean (M, 2) of a Box policy
    (the deterministic action before clipping; behaviour cloning regresses it), or the logits
    (M, 2 n) of a ``MultiDiscrete([n, n])`` policy (channel c's n levels at columns c n .. c n + n - 1,
    SB3's MultiCategorical split; behaviour cloning fits them by cross-entropy)."""
    features = BasePolicy.extract_features(policy, obs, policy.pi_features_extractor)
    return policy.action_net(policy.mlp_extractor.forward_actor(features))


class LearnedPolicy:
    """A trained SB3 actor-critic as a policy, one batched forward: the clipped Gaussian mean of a Box
    policy, or for a ``MultiDiscrete([n, n])`` policy the action of each channel's most probable level
    (the distribution's mode; ``action_bins``, read from the policy's action space).

    Args:
        policy: the SB3 ``ActorCriticPolicy`` (e.g. ``model.policy``).
        name: the policy's name in tables.
        obs_config: the observation config the policy was trained on (checked at ``reset``);
            None skips the layout check (the observation size is still checked).
        action_mode: the ``EnvConfig.action_mode`` its actions mean (checked at ``reset``).
        residual_gate: the ``EnvConfig.residual_gate`` it was trained under (checked at ``reset``).
    """

    def __init__(self, policy: ActorCriticPolicy, name: str = "learned", obs_config: ObsConfig | None = None,
                 action_mode: str = "rate", residual_gate: str = "always"):
        if not isinstance(policy, ActorCriticPolicy):
            raise ValueError(f"policy must be an SB3 ActorCriticPolicy, got {type(policy).__name__}")
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
        if residual_gate not in RESIDUAL_GATES:
            raise ValueError(f"residual_gate must be one of {RESIDUAL_GATES}, got {residual_gate!r}")
        self.policy = policy
        self.name = name
        self.obs_config = obs_config
        self.action_mode = action_mode
        self.residual_gate = residual_gate
        self.obs_size = int(policy.observation_space.shape[0])
        self.action_bins = policy_action_bins(policy.action_space)

    def env_config(self, config: EnvConfig) -> EnvConfig:
        """``config`` with this model's observation config, action mode and residual gate (build evaluation envs
        with it)."""
        config = dataclasses.replace(config, action_mode=self.action_mode, residual_gate=self.residual_gate)
        return config if self.obs_config is None else dataclasses.replace(config, obs=self.obs_config)

    def reset(self, env, rows, config: EnvConfig | None = None) -> None:
        """Check that ``env`` produces the observations this model was trained on (stateless otherwise).

        Args:
            env, rows: the env and the rows starting an episode.
            config: the EnvConfig whose action mode and gate the model's actions are flown in (default
                ``env.config``); a wrapper that applies the actions itself (the shield's residual adapter,
                ``baselines.shield.ExpertResidual``, in a rate-mode env) passes the model's own.

        Raises:
            ValueError: the observation size, the observation config, the action mode or the residual gate differ.
        """
        config = env.config if config is None else config
        size = env.layout.size
        if size != self.obs_size:
            raise ValueError(f"model {self.name!r} expects observations of size {self.obs_size}, this env gives "
                             f"{size} ({env.layout}); build the env with the model's observation config "
                             f"{self.obs_config}")
        if self.obs_config is not None and env.config.obs != self.obs_config:
            raise ValueError(f"model {self.name!r} was trained on {self.obs_config}, this env observes "
                             f"{env.config.obs} ({env.layout})")
        if config.action_mode != self.action_mode:
            raise ValueError(f"model {self.name!r} acts in action_mode={self.action_mode!r}, this env in "
                             f"{config.action_mode!r}; build the env with policy.env_config(config)")
        if config.residual_gate != self.residual_gate:
            raise ValueError(f"model {self.name!r} was trained with residual_gate={self.residual_gate!r}, this env "
                             f"has {config.residual_gate!r}; build the env with policy.env_config(config)")

    def act(self, env, obs: np.ndarray) -> np.ndarray:
        """(B, N, 2) actions in [-1, 1] from observations (B, N, D) (a discrete policy's are levels' actions).

        Only the rows of UAVs in their episode (``env.state.alive``, when ``env`` has one of shape (B, N)) go
        through the network; the others, which the env ignores (padding, UAVs that left), get 0. (Torch's
        kernels may round the last bits differently with the batch's shape, as they do with ``workers``.)
        """
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 3 or obs.shape[-1] != self.obs_size:
            raise ValueError(f"obs must have shape (B, N, {self.obs_size}), got {obs.shape}")
        b, n, d = obs.shape
        flat = obs.reshape(b * n, d)
        state = getattr(env, "state", None)  # an env not reset yet (or not a BatchedEnv): every row
        active = None if state is None else getattr(state, "alive", None)
        rows = active.reshape(-1) if isinstance(active, np.ndarray) and active.shape == (b, n) \
            and not active.all() else None
        if rows is not None and not rows.any():
            return np.zeros((b, n, 2))
        with torch.no_grad():
            out = action_mean(self.policy, torch.from_numpy(flat if rows is None else flat[rows]))
        if self.action_bins:
            act = level_actions(out.reshape(-1, 2, self.action_bins).argmax(-1).numpy(), self.action_bins)
        else:
            act = np.clip(out.numpy().astype(np.float64), -1.0, 1.0)
        if rows is None:
            return act.reshape(b, n, 2)
        full = np.zeros((b * n, 2))
        full[rows] = act
        return full.reshape(b, n, 2)


def _model_file(path: Path) -> Path:
    if path.is_dir():
        path = path / "model.zip"
    if not path.is_file():
        raise FileNotFoundError(f"no model file at {path} (expected a model.zip written by uav-formation train, "
                                f"or its run folder)")
    return path


def load_model(path, env=None, require_metadata: bool = True, **kwargs):
    """Load an SB3 actor-critic model zip (a PPO object), e.g. one written by ``uav-formation train``.

    Args:
        path: the zip, or a run folder holding ``model.zip``.
        env: passed to ``PPO.load`` (needed to continue training).
        require_metadata: refuse a zip without the ``uav_formation`` metadata (training resumes and
            initialises only from its own models); False accepts any SB3 ``PPO.save`` / ``A2C.save``
            zip with an ActorCriticPolicy and 2 actions (a Box, or MultiDiscrete([n, n]) levels).

    Raises:
        FileNotFoundError: no such file. ValueError: not such a model (the message names why).
    """
    from stable_baselines3 import PPO

    file = _model_file(Path(path))
    try:
        model = PPO.load(file, env=env, device="cpu", **kwargs)
    except Exception as exc:  # SB3 raises many kinds on a damaged zip; name the file instead
        raise ValueError(f"{file}: not a model saved by uav-formation train nor an SB3 PPO / A2C zip "
                         f"({type(exc).__name__}: {exc})") from exc
    meta = getattr(model, META_ATTR, None)
    if meta is not None or require_metadata:
        if not isinstance(meta, dict) or meta.get("format") != MODEL_FORMAT or not isinstance(meta.get("obs"), dict):
            raise ValueError(f"{file}: not a model saved by uav-formation train (no '{META_ATTR}' metadata of "
                             f"format {MODEL_FORMAT})")
    if not isinstance(model.policy, ActorCriticPolicy):
        raise ValueError(f"{file}: the model's policy is a {type(model.policy).__name__}, not an SB3 "
                         f"ActorCriticPolicy (PPO, A2C)")
    try:
        bins = policy_action_bins(model.action_space)
        if meta is not None and metadata_action_bins(meta) != bins:
            raise ValueError(f"its metadata says action_bins = {metadata_action_bins(meta)}, its action space is "
                             f"{model.action_space}")
    except ValueError as exc:
        raise ValueError(f"{file}: {exc}") from None
    return model


def load_policy(path, name: str | None = None) -> LearnedPolicy:
    """A :class:`LearnedPolicy` from a model zip (or run folder): one written by ``uav-formation train``,
    or any SB3 actor-critic model whose spaces match the env, e.g. a plain ``PPO("MlpPolicy",
    make_vec_env(...)).save(path)`` (without metadata it is taken to observe the default ObsConfig).

    Args:
        path: ``runs/NAME/model.zip``, ``runs/NAME/checkpoint.zip``, the folder ``runs/NAME`` or any zip.
        name: the policy's name (default: the run folder's name, or the file's stem).

    Raises:
        FileNotFoundError: no such file. ValueError: not such a model, or its observation space
            does not match its observation config (the message names both).
    """
    file = _model_file(Path(path))
    model = load_model(file, require_metadata=False)
    meta = getattr(model, META_ATTR, None)
    if meta is None:
        obs_config, source = ObsConfig(), "the default ObsConfig (the model has no uav_formation metadata)"
    else:
        try:
            obs_config = ObsConfig(**meta["obs"])
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{file}: not a model saved by uav-formation train (bad observation config: "
                             f"{exc})") from exc
        source = "the observation config of its metadata"
    layout = ObsLayout.from_config(dataclasses.replace(random_config(), obs=obs_config))
    expected = spaces.Box(-1.0, 1.0, (layout.size,), np.float32)
    got = model.observation_space
    if not (isinstance(got, spaces.Box) and got.shape == expected.shape):
        raise ValueError(f"{file}: the model's observation space {got} does not match the env's {expected} "
                         f"for {source}, {obs_config} (a model trained on other observations needs "
                         f"model.{META_ATTR} = training.learned.model_metadata(algo, env_config) before saving)")
    default = file.parent.name if file.name in ("model.zip", "checkpoint.zip") else file.stem
    model.policy.set_training_mode(False)
    try:
        mode, gate = metadata_action_mode(meta), metadata_residual_gate(meta)
    except ValueError as exc:
        raise ValueError(f"{file}: {exc}") from None
    return LearnedPolicy(model.policy, name=name or default, obs_config=obs_config, action_mode=mode,
                         residual_gate=gate)
