"""Frozen configuration dataclasses; defaults are spec.md section 2, validated on construction.

Units: metres, seconds, radians (``math.radians`` for the degree figures of the spec). Override
with ``dataclasses.replace`` or :func:`uav_formation_env.scenarios.make_scenario`'s keywords.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np


def _check(cond, name, allowed, value):
    if not cond:
        raise ValueError(f"{name} must be {allowed}, got {value!r}")


def _positive(obj, *names):
    for n in names:
        v = getattr(obj, n)
        _check(isinstance(v, (int, float)) and math.isfinite(v) and v > 0,
               f"{type(obj).__name__}.{n}", "a finite number > 0", v)


@dataclass(frozen=True)
class DynamicsConfig:
    """Point-mass UAV model, Eq. (3)-(6), and the Eq. (4) attitude loop with its limits."""

    speed: float = 56.0                    #: UAV ground speed v [m/s] (Sec. IV-A)
    r_lim: float = math.radians(10.0)      #: yaw-rate limit [rad/s]
    q_lim: float = math.radians(5.0)       #: pitch (flight-path) rate limit [rad/s]
    gamma_max: float = math.radians(30.0)  #: flight-path-angle limit [rad]
    tau_psi: float = 0.5                   #: heading time constant of Eq. (4) [s]
    tau_gamma: float = 0.5                 #: flight-path time constant of Eq. (4) [s]
    dt: float = 0.05                       #: integration step [s]

    def __post_init__(self):
        _positive(self, "speed", "r_lim", "q_lim", "gamma_max", "tau_psi", "tau_gamma", "dt")
        _check(self.gamma_max < math.pi / 2, "DynamicsConfig.gamma_max", "in (0, pi/2) rad",
               self.gamma_max)


@dataclass(frozen=True)
class SensorConfig:
    """Collision and detection radii (Def. 2.1, 2.2)."""

    d_c: float = 2900.0   #: collision (safety) radius d_C [m]
    d_rg: float = 6000.0  #: detection radius d_RG [m]

    def __post_init__(self):
        _positive(self, "d_c", "d_rg")
        _check(self.d_rg > self.d_c, "SensorConfig.d_rg", f"> d_c = {self.d_c} m", self.d_rg)


@dataclass(frozen=True)
class FormationConfig:
    """Formation keeping (Remark 3.4, spec 5.12); the slot geometry is in the scenario."""

    d_fs: float = 1500.0       #: friendly separation distance d_FS [m] (Remark 3.4: < d_C)
    lookahead: float = 3000.0  #: slot-tracking lookahead L_ah [m]

    def __post_init__(self):
        _positive(self, "d_fs", "lookahead")


@dataclass(frozen=True)
class ScenarioConfig:
    """Initial conditions of one encounter (our Table II, spec section 7).

    Arrays: ``uav_pos`` (N, 3), ``uav_psi`` and ``uav_gamma`` (N,), ``obs_pos`` and ``obs_vel``
    (K, 3), ``goal`` (3,). ``slots`` (N, 3) are the formation slot offsets (forward, left, up);
    row 0 is the leader.
    """

    name: str
    uav_pos: np.ndarray
    uav_psi: np.ndarray
    uav_gamma: np.ndarray
    obs_pos: np.ndarray
    obs_vel: np.ndarray
    goal: np.ndarray
    slots: np.ndarray
    t_end: float = 500.0  #: episode length [s]

    def __post_init__(self):
        def arr(name, shape):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.shape != shape:
                raise ValueError(f"ScenarioConfig.{name} must have shape {shape}, got {a.shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"ScenarioConfig.{name} must be finite, got {a.tolist()}")
            a = a.copy()
            a.setflags(write=False)
            object.__setattr__(self, name, a)

        n = np.shape(self.uav_pos)[0] if np.ndim(self.uav_pos) == 2 else -1
        k = np.shape(self.obs_pos)[0] if np.ndim(self.obs_pos) == 2 else -1
        _check(n >= 1, "ScenarioConfig.uav_pos", "an (N, 3) array with N >= 1", np.shape(self.uav_pos))
        _check(k >= 0, "ScenarioConfig.obs_pos", "a (K, 3) array", np.shape(self.obs_pos))
        arr("uav_pos", (n, 3))
        arr("uav_psi", (n,))
        arr("uav_gamma", (n,))
        arr("obs_pos", (k, 3))
        arr("obs_vel", (k, 3))
        arr("goal", (3,))
        arr("slots", (n, 3))
        _positive(self, "t_end")

    @property
    def n_uavs(self) -> int:
        return self.uav_pos.shape[0]

    @property
    def n_obstacles(self) -> int:
        return self.obs_pos.shape[0]


@dataclass(frozen=True)
class EnvConfig:
    """Everything the simulation core needs: models, sensors, formation, scenario, delay."""

    scenario: ScenarioConfig
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    formation: FormationConfig = field(default_factory=FormationConfig)
    delay_s: float = 0.0  #: command delay tau_d (Sec. IV-C): guidance acts on the state this old [s]

    def __post_init__(self):
        _check(isinstance(self.delay_s, (int, float)) and math.isfinite(self.delay_s)
               and self.delay_s >= 0, "EnvConfig.delay_s", "a finite number >= 0 s", self.delay_s)
        n = self.delay_s / self.dynamics.dt
        _check(abs(n - round(n)) < 1e-6, "EnvConfig.delay_s",
               f"a multiple of dt = {self.dynamics.dt} s", self.delay_s)
        _check(self.formation.d_fs < self.sensor.d_c, "FormationConfig.d_fs",
               f"< d_c = {self.sensor.d_c} m (Remark 3.4)", self.formation.d_fs)

    @property
    def delay_steps(self) -> int:
        """Delay in integration steps, ``round(delay_s / dt)``."""
        return int(round(self.delay_s / self.dynamics.dt))

    @property
    def n_steps(self) -> int:
        """Steps in an episode, ``ceil(t_end / dt)``."""
        return int(math.ceil(self.scenario.t_end / self.dynamics.dt - 1e-9))

    def replace(self, **changes) -> EnvConfig:
        """Copy with fields of this config or of any sub-config replaced by name.

        ``cfg.replace(d_rg=5000.0, delay_s=1.5)`` finds ``d_rg`` in :class:`SensorConfig`.

        Raises:
            ValueError: a name that no sub-config has.
        """
        remaining = dict(changes)
        out = {k: remaining.pop(k) for k in [f.name for f in dataclasses.fields(self)]
               if k in remaining}
        allowed = set(out)
        for sub in ("dynamics", "sensor", "formation", "scenario"):
            obj = out.get(sub, getattr(self, sub))
            names = [f.name for f in dataclasses.fields(obj)]
            allowed |= set(names)
            own = {k: remaining.pop(k) for k in names if k in remaining}
            if own:
                out[sub] = dataclasses.replace(obj, **own)
        if remaining:
            allowed |= {f.name for f in dataclasses.fields(self)}
            raise ValueError(f"unknown config field(s) {sorted(remaining)}; allowed: {sorted(allowed)}")
        return dataclasses.replace(self, **out)
