"""A safety shield (runtime assurance): any policy, with the ``search`` manoeuvre where it is unsafe.

:class:`ShieldPolicy` wraps a policy of the protocol (``baselines.policy``). At every decision:

1. the wrapped policy acts; its actions become Eq. (4) setpoints with the env's own mapping
   (``env.setpoints_from_actions``), whatever the env's action mode;
2. every UAV's setpoint is flown forward with the search's reachability model
   (:func:`baselines.search_model.forward_model`: Eq. 3-4 under the rate and flight-path limits on a
   3 s grid, constant-velocity obstacles, the search's horizon). **Extrapolation:** the setpoint is
   held for ``hold_s`` (one model step by default: a rate command is taken to stop when its
   decision ends), then the nominal guidance (goal, slot keeping) takes over. This is the
   pessimistic reading of a rate command: a policy that is turning away must keep turning to be
   let through, so a policy that under-turns is caught before it is too late, not after;
3. a UAV whose predicted minimum distance to a detected obstacle falls below
   ``d_C (1 + sep_margin)`` (plus, under sensing noise, ``search.noise_margin`` stds of the obstacle's seen
   position; or below its distance now to that obstacle, if it is nearer already), or to another UAV below
   ``friendly_margin x friendly_radius``, is overridden: every UAV of its env flies the
   :class:`~baselines.search.SearchPolicy` command (``scope="uav"``: that UAV alone; the
   formation scope keeps friendly separation better, measured in docs/shield.md);
4. **hysteresis:** an override is held for at least ``min_override_s`` after the last unsafe
   prediction, and released only when the policy's own command is predicted to keep
   ``d_C (1 + release_margin)`` (release_margin >= sep_margin) and the friendly margin.

The search is stepped at every decision (its detections and plans follow the episode), but it
checks and searches only the envs the shield overrides (``SearchPolicy.setpoints(only=...)``).
Where nothing is overridden, the wrapped policy's actions pass through unchanged.

The friendly threshold is the search's (2 x the 500 m friendly radius), not d_FS (1,500 m): the
formations of the suites are 1,200-3,600 m apart, so a d_FS test would override tight formations
in open sky.

Counters per env (for the evaluation): UAV-decisions of active UAVs and how many were overridden
(:meth:`ShieldPolicy.episode_columns`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from uav_formation_env.batch_env import residual_applied
from uav_formation_env.config import is_real

from .expert import nominal_guidance
from .policy import ExpertPolicy, SetpointPolicy, config_or_default
from .search import SearchConfig, SearchPolicy
from .search_model import clears, forward_model, gather, watched

#: What an override covers: the UAV that is predicted unsafe, or every UAV of its env.
SCOPES = ("uav", "formation")


@dataclass(frozen=True)
class ShieldConfig:
    """Parameters of :class:`ShieldPolicy`.

    Attributes:
        sep_margin: override where the predicted obstacle distance < d_C (1 + sep_margin); at most
            the search's own ``sep_margin`` (else the search could call the nominal guidance safe
            where the shield does not, and fly into the band the shield guards).
        release_margin: release only where the policy's command keeps d_C (1 + release_margin).
        friendly_margin: override where another UAV comes within friendly_margin x friendly_radius.
        hold_s: how long the policy's setpoint is held in the prediction before the nominal
            guidance [s] (rounded up to whole model steps of ``search.plan_dt``; math.inf: held to
            the horizon).
        min_override_s: an override lasts at least this long after the last unsafe prediction [s].
        scope: ``"formation"`` (every UAV of an env with an unsafe UAV is overridden) or ``"uav"``
            (the unsafe UAVs only). Measured on the validation set with the shipped ppo (docs/shield.md):
            formation halved the friendly losses (0.013 -> 0.007) and raised success (0.797 -> 0.853).
        search: the :class:`~baselines.search.SearchConfig` of the fallback and of the model.
    """

    sep_margin: float = 0.05
    release_margin: float = 0.10
    friendly_margin: float = 2.0
    hold_s: float = 3.0
    min_override_s: float = 10.0
    scope: str = "formation"
    search: SearchConfig = field(default_factory=SearchConfig)

    def __post_init__(self):
        if not isinstance(self.search, SearchConfig):
            raise ValueError(f"ShieldConfig.search must be a SearchConfig, got {type(self.search).__name__}")
        m = self.search.sep_margin
        if not (is_real(self.sep_margin) and 0.0 <= self.sep_margin <= m):
            raise ValueError(f"ShieldConfig.sep_margin must be in [0, search.sep_margin = {m}], "
                             f"got {self.sep_margin!r}")
        if not (is_real(self.release_margin) and self.sep_margin <= self.release_margin <= 10.0):
            raise ValueError(f"ShieldConfig.release_margin must be in [sep_margin = {self.sep_margin}, 10], "
                             f"got {self.release_margin!r}")
        if not (is_real(self.friendly_margin) and 1.0 <= self.friendly_margin <= 100.0):
            raise ValueError(f"ShieldConfig.friendly_margin must be in [1, 100], got {self.friendly_margin!r}")
        if not (is_real(self.hold_s) and self.hold_s > 0):
            raise ValueError(f"ShieldConfig.hold_s must be a number > 0 [s] (math.inf allowed), got {self.hold_s!r}")
        if not (is_real(self.min_override_s) and 0.0 <= self.min_override_s <= 3600.0):
            raise ValueError(f"ShieldConfig.min_override_s must be in [0, 3600] s, got {self.min_override_s!r}")
        if self.scope not in SCOPES:
            raise ValueError(f"ShieldConfig.scope must be one of {SCOPES}, got {self.scope!r}")


class ExpertResidual:
    """A residual policy (``action_mode="residual"``: corrections to the expert's actions) flown in a rate-mode env.

    The shield must predict the action that is flown, and in a residual-mode env that action is made inside
    ``BatchedEnv.step`` (the env's expert plus the correction), out of the shield's sight. This adapter makes it
    here instead, with the env's own operations: its own ``CollisionConeExpert`` (an :class:`ExpertPolicy`'s, reset
    with every episode, called once a decision on the observed state), ``env.expert_actions`` and
    ``uav_formation_env.batch_env.residual_applied`` (the model's gate included), so that with nothing overridden
    the rate-mode env flies what the residual-mode env flies (a test holds the rows equal).

    Args:
        inner: a residual policy (``action_mode == "residual"``, ``env_config(config)``, ``reset(env, rows,
            config=...)``, ``act(env, obs)``): a ``training.learned.LearnedPolicy`` of a residual model.
    """

    def __init__(self, inner):
        self.inner = inner
        self.name = getattr(inner, "name", type(inner).__name__)
        self.needs_obs = True
        self.reference = ExpertPolicy()   # the expert the correction is added to (its memory, reset per episode)
        self._own = None    # the model's own (residual-mode) config of the env it flies in

    def env_config(self, config):
        """The model's env config in the rate mode (the actions this adapter returns are whole commands)."""
        return dataclasses.replace(self.inner.env_config(config), action_mode="rate", residual_gate="always")

    def reset(self, env, rows) -> None:
        if env.config.action_mode != "rate":
            raise ValueError(f"ExpertResidual flies {self.name!r} in a rate-mode env (env_config), got action_mode="
                             f"{env.config.action_mode!r}")
        self._own = self.inner.env_config(env.config)
        self.inner.reset(env, rows, config=self._own)
        self.reference.reset(env, rows)

    def act(self, env, obs) -> np.ndarray:
        """(B, N, 2) the actions the residual-mode env would fly: the expert's plus the model's correction."""
        expert = self.reference.expert
        if expert is None:
            raise RuntimeError("ExpertResidual.act: call reset(env, rows) after the env's reset")
        correction = np.clip(np.asarray(self.inner.act(env, obs), dtype=float), -1.0, 1.0)
        return residual_applied(correction, env.expert_actions(expert), expert, self._own)


class ShieldPolicy:
    """``inner`` behind a safety shield (name ``"shield:<inner name>"``); see the module docstring.

    Args:
        inner: a policy of the protocol (``reset(env, rows)``, ``act(env, obs)``, ``name``).
        config: a :class:`ShieldConfig`.
    """

    def __init__(self, inner, config: ShieldConfig | None = None):
        if not (callable(getattr(inner, "act", None)) and callable(getattr(inner, "reset", None))):
            raise ValueError(f"inner must be a policy with reset(env, rows) and act(env, obs), got "
                             f"{type(inner).__name__}")
        if isinstance(inner, ShieldPolicy):
            raise ValueError(f"inner is already shielded ({inner.name}); a shield of a shield is not supported")
        # a residual model's actions are corrections the env adds to its expert's: the shield flies the sum itself
        self.inner = ExpertResidual(inner) if getattr(inner, "action_mode", None) == "residual" else inner
        self.config = config_or_default(config, ShieldConfig, "config")
        self.search = SearchPolicy(self.config.search)
        self.name = f"shield:{getattr(inner, 'name', type(inner).__name__)}"
        flag = getattr(inner, "needs_obs", None)
        #: whether act reads obs: as the wrapped policy (scripted ones read the world state)
        self.needs_obs = bool(flag) if flag is not None else not isinstance(inner, SetpointPolicy)
        self._shape = None

    def env_config(self, config):
        """The wrapped policy's env config (a learned model's observation config), else ``config``."""
        own = getattr(self.inner, "env_config", None)
        return own(config) if callable(own) else config

    def reset(self, env, rows) -> None:
        """New episodes in the envs ``rows``: the wrapped policy, the search and the counters forget them."""
        self.inner.reset(env, rows)
        self.search.reset(env, rows)
        ws = env.world_state
        shape = (ws.batch_size, ws.n_uavs)
        if self._shape != shape:
            self._shape = shape
            self._over = np.zeros(shape, bool)        # UAV flies the search's command
            self._until = np.zeros(shape)             # earliest release [s]
            self.decisions = np.zeros(shape[0], np.int64)   #: UAV-decisions of active UAVs per env
            self.overrides = np.zeros(shape[0], np.int64)   #: ... of them overridden
            return
        rows = np.asarray(rows, dtype=int)
        self._over[rows] = False
        self._until[rows] = 0.0
        self.decisions[rows] = 0
        self.overrides[rows] = 0

    def act(self, env, obs) -> np.ndarray:
        """(B, N, 2) actions: the wrapped policy's, the search's for the overridden UAVs."""
        if self._shape is None:
            raise RuntimeError("ShieldPolicy.act: call reset(env, rows) after the env's reset")
        a = np.asarray(self.inner.act(env, obs), dtype=float)
        ws = env.world_state
        on = env.active
        c = self.config
        now = ws.t * env.config.dynamics.dt
        unsafe, clear = self.predict(env, env.setpoints_from_actions(a, ws))
        unsafe &= on
        if c.scope == "formation":
            unsafe = unsafe.any(-1, keepdims=True) & on
            clear = clear.all(-1, keepdims=True) | ~on
        self._over |= unsafe
        self._until = np.where(unsafe, now[:, None] + c.min_override_s, self._until)
        self._over &= ~(clear & (now[:, None] >= self._until))
        self._over &= on
        u_fb = self.search.setpoints(env, ws, only=self._over.any(-1))   # stepped always, plans where needed
        if self._over.any():
            a_fb = np.clip(env.commands_from_setpoints(u_fb, ws), -1.0, 1.0)
            a = np.where(self._over[..., None], a_fb, a)
        self.decisions += on.sum(-1)
        self.overrides += self._over.sum(-1)
        return a

    def predict(self, env, u) -> tuple[np.ndarray, np.ndarray]:
        """Fly the setpoints u (B, N, 2) [rad] forward (held ``hold_s``, then the nominal guidance).

        Returns:
            (unsafe, clear): (B, N) bool; unsafe: within the override margins of a detected obstacle
            (or nearer than now) or of another UAV; clear: beyond the release margins. UAVs of envs
            with nothing to meet (no detected obstacle, one UAV) are clear.
        """
        ws, e, c = env.world_state, env.config, self.config
        b, n = ws.alive.shape
        unsafe, clear = np.zeros((b, n), bool), np.ones((b, n), bool)
        det, watch = watched(ws, e.sensor.d_rg)
        rows = np.flatnonzero(watch)
        if not rows.size:
            return unsafe, clear
        psi_nom, gam_nom = nominal_guidance(ws, e, c.search.freeze_radius)
        model, slot = forward_model(ws, rows, det[rows], psi_nom[rows], gam_nom[rows], e, c.search,
                                    env.obstacle_position_std)
        u_c = gather(u[rows], slot)                                                          # (P,n,2)
        hold = np.full(u_c.shape[:2] + (1,), c.hold_s)
        sep, fr, _ = model.fly(u_c[..., :1], u_c[..., 1:], hold)
        fr, d_c = fr[..., 0], e.sensor.d_c
        fr_safe = c.friendly_margin * e.episode.friendly_radius
        req = model.requirement([d_c * (1.0 + c.sep_margin), d_c * (1.0 + c.release_margin)])   # (P,n,2,K)
        bad = ~clears(sep, req[:, :, :1])[..., 0] | (fr < fr_safe)
        good = clears(sep, req[:, :, 1:])[..., 0] & (fr >= fr_safe)
        live = model.alive
        r = rows[:, None]
        unsafe[r, slot] = bad & live
        clear[r, slot] = good | ~live
        return unsafe, clear

    def episode_columns(self, b: int) -> dict:
        """Env b's intervention columns: ``shield_decisions`` (UAV-decisions of active UAVs),
        ``shield_overrides`` (of them flown by the search), ``shield_override_share`` (their ratio,
        None without a decision) and ``shield_intervened`` (any override)."""
        n, k = int(self.decisions[b]), int(self.overrides[b])
        return {"shield_decisions": n, "shield_overrides": k, "shield_override_share": k / n if n else None,
                "shield_intervened": k > 0}


__all__ = ["SCOPES", "ExpertResidual", "ShieldConfig", "ShieldPolicy"]
