"""Training parameters: one frozen dataclass per algorithm, a docstring per field, validated on creation.

``uav-formation train ALGO --set KEY=VALUE`` overrides any field; a run folder's ``config.json``
holds ``dataclasses.asdict`` of the parameters (``params_for(algo, **values)`` rebuilds and checks
them). Each field declares its range once (:func:`param`); the generic check names the field and the
allowed range, e.g. ``batch_size must be an integer >= 2, got 1``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

ALGOS = ("ppo", "bc", "dagger", "bc-ppo")


def param(default, doc: str, kind: str, *bounds):
    """A field with its default, its docstring and its range: ``kind`` one of ``int`` (lower bound),
    ``num`` (lo, hi[, lo_open]), ``num_or_none`` (the same, or None), ``bool``, ``choice`` (options),
    ``str`` (what it names), ``layers`` (a list of layer widths)."""
    meta = {"doc": doc, "check": (kind, bounds)}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _allowed(kind: str, bounds: tuple, v) -> str | None:
    """What the value must be if ``v`` is outside the range, else None."""
    if kind == "int":
        return None if _is_int(v) and v >= bounds[0] else f"an integer >= {bounds[0]}"
    if kind in ("num", "num_or_none"):
        if kind == "num_or_none" and v is None:
            return None
        lo, hi, lo_open = (*bounds, False)[:3]
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) \
            and (v > lo if lo_open else v >= lo) and v <= hi
        text = f"a number in {'(' if lo_open else '['}{lo}, {hi}]" + (" or null" if kind == "num_or_none" else "")
        return None if ok else text
    if kind == "bool":
        return None if isinstance(v, bool) else "true or false"
    if kind == "choice":
        return None if v in bounds else "one of " + ", ".join(repr(b) for b in bounds)
    if kind == "str":
        return None if isinstance(v, str) else bounds[0]
    if kind == "layers":
        ok = isinstance(v, list) and len(v) >= 1 and all(_is_int(w) and w >= 1 for w in v)
        return None if ok else "a list of layer widths >= 1, e.g. [64, 64]"
    raise AssertionError(kind)


@dataclass(frozen=True)
class _Params:
    """Checks every field against its declared range, in field order, then the class's own rules."""

    seed: int = param(0, "seed of the envs, the network initialisation and the minibatches", "int", 0)
    threads: int = param(1, "torch threads", "int", 1)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            kind, bounds = f.metadata["check"]
            allowed = _allowed(kind, bounds, getattr(self, f.name))
            if allowed is not None:
                raise ValueError(f"{f.name} must be {allowed}, got {getattr(self, f.name)!r}")
        self._rules()

    def _rules(self) -> None:
        """Rules between fields (none by default)."""


def _need(ok: bool, key: str, allowed: str, value) -> None:
    if not ok:
        raise ValueError(f"{key} must be {allowed}, got {value!r}")


@dataclass(frozen=True)
class BCParams(_Params):
    """Behaviour cloning (``train bc``): a teacher flies random encounters, the policy regresses on its labels."""

    timesteps: int = param(300_000, "recorded teacher samples (UAV-decisions)", "int", 1)
    n_envs: int = param(128, "parallel envs the teacher flies", "int", 1)
    net_arch: list = param([128, 128], "hidden layer widths of the actor and the critic", "layers")
    learning_rate: float = param(1e-3, "Adam step size", "num", 0.0, 1.0, True)
    batch_size: int = param(1024, "minibatch size", "int", 1)
    teacher: str = param("expert", "the teacher: a baseline name (expert, search, ...)", "str",
                         "a policy name, e.g. expert")
    epochs: int = param(10, "passes over the data", "int", 1)
    loss: str = param("mse", "loss: of the action mean (mse, l1), or the cross-entropy of a discrete policy's "
                             "levels (ce: needed with action_bins > 0)", "choice", "mse", "l1", "ce")
    normalize: bool = param(True, "fit an observation normaliser to the teacher's observations", "bool")
    record_every: int = param(4, "record env b's samples at every k-th decision (near duplicates otherwise)", "int", 1)
    label_clip: float = param(1.0, "clip the teacher's commands to +-label_clip (> 1 keeps how far the target is)",
                              "num", 1.0, 1e3)
    drop_own_rates: bool = param(False, "zero the normaliser's weight of the own attitude rates", "bool")
    eval_episodes: int = param(64, "held-out random encounters for the success column (0: none)", "int", 0)

    def _rules(self) -> None:
        _need(self.normalize or not self.drop_own_rates, "drop_own_rates", "false when normalize is false",
              self.drop_own_rates)


@dataclass(frozen=True)
class DAggerParams(BCParams):
    """DAgger (``train dagger``): iteration 0 is BC; then mixture roll-outs relabelled by the teacher."""

    timesteps: int = param(1_760_000, "recorded samples over all iterations (split equally)", "int", 1)
    epochs: int = param(4, "passes over the aggregated data per iteration", "int", 1)
    dagger_iters: int = param(8, "iterations, iteration 0 = BC on teacher data", "int", 1)
    beta0: float = param(1.0, "teacher probability of iteration 1", "num", 0.0, 1.0)
    beta_decay: float = param(0.5, "factor of the teacher probability per iteration", "num", 0.0, 1.0)


@dataclass(frozen=True)
class _PPOCommon(_Params):
    """Parameter-shared PPO (Stable-Baselines3) on the formation VecEnv (training/ppo.py explains the values)."""

    timesteps: int = param(2_000_000, "row-decisions (one per real UAV per env step)", "int", 1)
    n_envs: int = param(16, "parallel envs B (rows: the UAVs of fixed formation sizes 1..6)", "int", 1)
    learning_rate: float = param(3e-4, "Adam step size", "num", 0.0, 1.0, True)
    n_steps: int = param(256, "decisions per row and rollout", "int", 2)
    batch_size: int = param(4096, "minibatch size (>= 2: SB3 normalises advantages per batch)", "int", 2)
    n_epochs: int = param(5, "passes over a rollout", "int", 1)
    gamma: float = param(0.995, "discount per decision (0.5 s)", "num", 0.0, 1.0)
    gae_lambda: float = param(0.95, "GAE lambda", "num", 0.0, 1.0)
    clip_range: float = param(0.2, "PPO clip range", "num", 0.0, 10.0, True)
    ent_coef: float = param(0.0, "entropy bonus", "num", 0.0, 10.0)
    vf_coef: float = param(0.5, "value-loss weight", "num", 0.0, 100.0)
    max_grad_norm: float = param(0.5, "gradient clip", "num", 0.0, 1e6, True)
    target_kl: float | None = param(None, "stop an update's epochs past 1.5 x this KL (null: never)",
                                    "num_or_none", 0.0, 10.0, True)
    log_std_init: float = param(0.0, "initial log standard deviation of the Gaussian policy", "num", -20.0, 5.0)
    checkpoint_every: int = param(4, "rollouts between checkpoints", "int", 1)
    eval_every: int = param(8, "rollouts between held-out evaluations (0: none)", "int", 0)
    eval_episodes: int = param(64, "held-out random encounters per evaluation", "int", 0)
    keep_best: bool = param(True, "model.zip is the checkpoint of the best held-out success", "bool")
    keep_weights: bool = param(False, "also keep every checkpoint's weights, weights/<steps>.zip (to choose a model "
                               "on a validation set afterwards)", "bool")
    vf_warmup_rollouts: int = param(0, "rollouts that train only the critic (the actor frozen)", "int", 0)

    def _rules(self) -> None:
        # a best is committed with the checkpoint of its rollout, so a resume never keeps a discarded one
        _need(self.eval_every % self.checkpoint_every == 0, "eval_every",
              f"0 or a multiple of checkpoint_every = {self.checkpoint_every}", self.eval_every)


@dataclass(frozen=True)
class PPOParams(_PPOCommon):
    """PPO from scratch (``train ppo``); in ``action_mode=residual`` its action net starts at zero (the expert)."""

    net_arch: list = param([64, 64], "hidden layer widths of the actor and the critic", "layers")


@dataclass(frozen=True)
class BCPPOParams(_PPOCommon):
    """PPO from a BC / DAgger model (``train bc-ppo --init``): the network is the model's."""

    learning_rate: float = param(1e-4, "Adam step size", "num", 0.0, 1.0, True)
    target_kl: float | None = param(0.02, "stop an update's epochs past 1.5 x this KL (null: never)",
                                    "num_or_none", 0.0, 10.0, True)
    log_std_init: float = param(-1.2, "initial log standard deviation (std 0.3: the clone's mean is kept)",
                                "num", -20.0, 5.0)
    vf_warmup_rollouts: int = param(3, "rollouts that train only the critic (the actor frozen: the clone's "
                                       "critic head is untrained)", "int", 0)
    init: str | None = param(None, "the BC or DAgger model to start from", "str",
                             "the path of a BC or DAgger model (--init runs/NAME/model.zip)")


PARAMS = {"bc": BCParams, "dagger": DAggerParams, "ppo": PPOParams, "bc-ppo": BCPPOParams}


def params_class(algo: str):
    """The parameter dataclass of ``algo``, or a ValueError naming the algorithms."""
    if algo not in PARAMS:
        raise ValueError(f"unknown algorithm {algo!r}; expected one of {list(ALGOS)}")
    return PARAMS[algo]


def defaults(algo: str) -> dict:
    """Every parameter of ``algo`` with its default (``--set KEY=VALUE`` overrides any of them)."""
    cls = params_class(algo)
    return {f.name: (f.default_factory() if f.default is dataclasses.MISSING else f.default)
            for f in dataclasses.fields(cls)}


def params_for(algo: str, **values):
    """The checked parameters of ``algo`` (a frozen dataclass); a ValueError names the first bad field."""
    return params_class(algo)(**values)


def describe(algo: str) -> dict[str, str]:
    """Field name -> its docstring, for ``--help``."""
    return {f.name: f.metadata["doc"] for f in dataclasses.fields(params_class(algo))}
