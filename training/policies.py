"""Policy names for the command line: baselines, the shipped learned models, or a model file.

``resolve_policy(spec)`` turns what a user types after ``--policy`` into an object of the policy
protocol (``baselines.policy``): a baseline name (``baselines.make_policy``), ``bc_dagger`` or
``ppo`` (the models shipped in ``training/models/<name>/model.zip``), or the path of a model zip:
one written by ``uav-formation train``, or any SB3 actor-critic zip whose spaces match the env
(``training.learned.load_policy``); ``shield:NAME`` is any of these behind the safety shield
(``baselines.shield``). The baselines and the learned
models are imported on first use, so evaluation of the expert needs neither torch nor SB3.
"""

from __future__ import annotations

import sys
from pathlib import Path

#: The learned models shipped with the package: name -> model zip (its run folder holds
#: ``config.json`` and ``progress.csv``).
MODELS_DIR = Path(__file__).parent / "models"
SHIPPED_MODELS = {name: MODELS_DIR / name / "model.zip" for name in ("bc_dagger", "ppo", "ppo_scratch")}
#: Prefix of a shielded policy: ``shield:NAME`` is NAME behind ``baselines.shield.ShieldPolicy``.
SHIELD_PREFIX = "shield:"


def baseline_names() -> tuple[str, ...]:
    """Every baseline name the ``baselines`` package knows (installed or not), in report order."""
    import baselines

    return baselines.POLICY_NAMES


def available_baselines() -> list[str]:
    """Baselines that can be built here (``baselines.available_policies()``: orca needs its extra)."""
    import baselines

    return list(baselines.available_policies())


def available_models() -> list[str]:
    """Shipped learned models whose zip exists and whose loader (``training.learned``) imports."""
    present = [name for name, path in SHIPPED_MODELS.items() if path.is_file()]
    if not present:
        return []
    try:
        import training.learned  # noqa: F401  (torch and SB3: the train extra)
    except ImportError:
        return []
    return present


def policy_choices() -> list[str]:
    """The names ``--policy`` accepts besides a path."""
    return list(baseline_names()) + list(SHIPPED_MODELS)


def _load_model(path: Path, name: str):
    try:
        from training.learned import load_policy
    except ImportError as exc:
        raise ValueError(f"policy {name!r} is a learned model, but training.learned cannot be imported ({exc}); "
                         "install the train extra (pip install -e '.[train]')") from exc
    try:
        return load_policy(path, name=name)
    except FileNotFoundError as exc:
        raise ValueError(str(exc)) from exc


def resolve_policy(spec: str):
    """The policy named by ``spec``.

    Args:
        spec: a baseline name (expert, search, goal, apf, orca), ``bc_dagger``, ``ppo`` or ``ppo_scratch`` (the
            shipped models), or the path of an existing model zip (or run folder with model.zip):
            one of ``uav-formation train`` or a plain SB3 PPO / A2C zip whose spaces match the env;
            or ``shield:`` before any of these (the policy behind the safety shield).

    Returns:
        An object with ``name``, ``reset(env, rows)`` and ``act(env, obs)``.

    Raises:
        ValueError: unknown name and no such path (the message lists the choices), a baseline that
            is not installed, a shipped model that is missing, a model file that does not load, or
            ``shield:`` with nothing, an unknown policy or another ``shield:`` after it.
    """
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"policy must be a non-empty name or path, got {spec!r}")
    if spec.startswith(SHIELD_PREFIX):
        return _shield(spec)
    names = baseline_names()
    if spec in names:
        import baselines

        return baselines.make_policy(spec)
    if spec in SHIPPED_MODELS:
        path = SHIPPED_MODELS[spec]
        if not path.is_file():
            raise ValueError(f"the shipped model {spec!r} is not there yet: no file {path} "
                             f"(train it with uav-formation train, or pass the path of a model zip)")
        return _load_model(path, spec)
    path = Path(spec)
    if path.exists():
        return _load_model(path, policy_label(spec))
    raise ValueError(f"unknown policy {spec!r}; expected one of {policy_choices()} or the path of an existing "
                     f"model zip (no file or folder {str(path)!r})")


def _shield(spec: str):
    """``shield:NAME``: the policy NAME behind :class:`baselines.shield.ShieldPolicy`."""
    inner = spec[len(SHIELD_PREFIX):]
    if not inner:
        raise ValueError(f"policy {spec!r}: name the policy to shield after {SHIELD_PREFIX!r}, e.g. shield:ppo "
                         f"(one of {policy_choices()} or a model zip path)")
    if inner.startswith(SHIELD_PREFIX):
        raise ValueError(f"policy {spec!r}: a shield cannot wrap another shield; use {SHIELD_PREFIX}NAME once")
    try:
        policy = resolve_policy(inner)
    except ValueError as exc:
        raise ValueError(f"policy {spec!r}: cannot shield {inner!r}: {exc}") from exc
    from baselines.shield import ShieldPolicy

    shield = ShieldPolicy(policy)
    shield.name = policy_label(spec)
    return shield


def policy_label(spec: str) -> str:
    """A short name for tables and folders: the name itself, or a model path's run folder / stem
    (``shield:`` kept in front of a shielded policy's label)."""
    if spec.startswith(SHIELD_PREFIX):
        return SHIELD_PREFIX + policy_label(spec[len(SHIELD_PREFIX):])
    if spec in policy_choices():
        return spec
    path = Path(spec)
    stem = path.stem if path.suffix == ".zip" else path.name
    return path.parent.name if stem in ("model", "checkpoint") and path.parent.name else stem


def needs_obs(policy) -> bool:
    """Whether ``policy.act`` reads ``obs``: its ``needs_obs`` attribute, else False for the scripted
    policies (``SetpointPolicy`` subclasses read ``env.world_state``) and True for anything else."""
    flag = getattr(policy, "needs_obs", None)
    if flag is not None:
        return bool(flag)
    from baselines.policy import SetpointPolicy

    return not isinstance(policy, SetpointPolicy)


def is_learned(policy) -> bool:
    """A trained model: a ``training.learned.LearnedPolicy`` or any policy with ``learned = True``."""
    if getattr(policy, "learned", False):
        return True
    learned = sys.modules.get("training.learned")  # loaded whenever a LearnedPolicy exists
    return learned is not None and isinstance(policy, learned.LearnedPolicy)
