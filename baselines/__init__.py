"""Scripted policies behind the policy protocol (:mod:`baselines.policy`).

``CollisionConeExpert`` is the paper's controller (spec.md section 5). The registry builds any
baseline by name: ``make_policy("search")``; ``available_policies()`` lists the ones that can be
built here (``orca`` needs the optional extra: ``pip install -e ".[orca]"``).
"""

from .expert import CollisionConeExpert, ExpertConfig
from .policy import ExpertPolicy, Policy, SetpointPolicy
from .potential_field import APFConfig, PotentialFieldPolicy
from .search import SearchConfig, SearchPolicy
from .simple import GoalPolicy

#: Every baseline name, in the order reports list them.
POLICY_NAMES = ("expert", "search", "goal", "apf", "orca")


def _orca_class():
    from .orca import ORCAPolicy  # imports the optional rvo library lazily

    return ORCAPolicy


def make_policy(name: str, **kwargs) -> Policy:
    """A fresh policy by name; ``kwargs`` go to its constructor (e.g. ``config=SearchConfig(...)``).

    Raises:
        ValueError: unknown name (the message lists the choices), or bad constructor arguments.
        ImportError: ``orca`` without its optional dependency.
    """
    classes = {"expert": lambda: ExpertPolicy, "search": lambda: SearchPolicy, "goal": lambda: GoalPolicy,
               "apf": lambda: PotentialFieldPolicy, "orca": _orca_class}
    if name not in classes:
        raise ValueError(f"unknown policy {name!r}; expected one of {POLICY_NAMES}")
    cls = classes[name]()
    try:
        return cls(**kwargs)
    except TypeError as exc:  # an unknown keyword: say which policy and what it takes
        raise ValueError(f"bad arguments for policy {name!r}: {exc}") from exc


def available_policies() -> tuple[str, ...]:
    """The names :func:`make_policy` can build in this environment (``orca`` only when its library
    is importable)."""
    from .orca import orca_available

    return tuple(n for n in POLICY_NAMES if n != "orca" or orca_available())


__all__ = ["APFConfig", "CollisionConeExpert", "ExpertConfig", "ExpertPolicy", "GoalPolicy", "POLICY_NAMES",
           "Policy", "PotentialFieldPolicy", "SearchConfig", "SearchPolicy", "SetpointPolicy",
           "available_policies", "make_policy"]
