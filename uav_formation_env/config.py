"""Frozen configuration dataclasses; defaults are spec.md section 2, validated on construction.

Units: metres, seconds, radians (``math.radians`` for the degree figures of the spec). Override
with ``dataclasses.replace`` or :func:`uav_formation_env.scenarios.make_scenario`'s keywords.

Every float field has a documented range, far beyond anything physical, inside which every
observation and reward stays finite (float32 observations, float64 rewards): lengths and radii
in [1e-3, 1e7] m, positions within +-1e7 m, speeds up to 1e3 m/s, times up to 1e6 s. A value
outside its range raises ``ValueError`` naming ``Class.field`` and the range.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field

import numpy as np

#: Bounds of the documented ranges (see the module docstring).
LENGTH_RANGE = (1e-3, 1e7)   #: radii, distances, slot spacing [m]
POSITION_LIMIT = 1e7         #: |coordinate| of positions, goals and slot offsets [m]
SPEED_LIMIT = 1e3            #: UAV and obstacle speeds [m/s]
ANGLE_LIMIT = 1e3            #: |initial heading| [rad] (larger values lose the angle to rounding)
T_END_MAX = 1e6              #: episode length [s]


def _check(cond, name, allowed, value):
    if not cond:
        raise ValueError(f"{name} must be {allowed}, got {value!r}")


def is_real(v) -> bool:
    """A finite real number (bools are not numbers here; nor is an int too large for a float)."""
    if not isinstance(v, numbers.Real) or isinstance(v, (bool, np.bool_)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def check_bool(obj, *names):
    for n in names:
        v = getattr(obj, n)
        _check(isinstance(v, (bool, np.bool_)), f"{type(obj).__name__}.{n}", "True or False", v)


def check_positive(obj, *names):
    """ValueError naming ``Class.field`` unless every field ``names`` of ``obj`` is a finite number > 0."""
    for n in names:
        v = getattr(obj, n)
        _check(is_real(v) and v > 0, f"{type(obj).__name__}.{n}", "a finite number > 0", v)
        _as_python_float(obj, n, v)


def check_nonnegative(obj, *names):
    """ValueError naming ``Class.field`` unless every field ``names`` of ``obj`` is a finite number >= 0."""
    for n in names:
        v = getattr(obj, n)
        _check(is_real(v) and v >= 0, f"{type(obj).__name__}.{n}", "a finite number >= 0", v)
        _as_python_float(obj, n, v)


def check_range(obj, lo, hi, unit, *names, lo_open=False):
    """ValueError naming ``Class.field`` unless every field ``names`` of ``obj`` is a finite number in
    [lo, hi] ((lo, hi] with ``lo_open``)."""
    allowed = f"a finite number in {'(' if lo_open else '['}{lo:g}, {hi:g}] {unit}".rstrip()
    for n in names:
        v = getattr(obj, n)
        _check(is_real(v) and (v > lo if lo_open else v >= lo) and v <= hi, f"{type(obj).__name__}.{n}", allowed, v)
        _as_python_float(obj, n, v)


def _as_python_float(obj, name, v):
    """Store a NumPy float as a Python float: under NumPy 2's promotion rules a NumPy scalar would
    turn float32 observation arithmetic into float64, so 6000.0 and np.float64(6000.0) would give
    observations that differ in the last bit."""
    if isinstance(v, np.floating):
        object.__setattr__(obj, name, float(v))


@dataclass(frozen=True)
class DynamicsConfig:
    """Point-mass UAV model, Eq. (3)-(6), and the Eq. (4) attitude loop with its limits.

    Ranges: speed [0.1, 1e3] m/s, r_lim and q_lim (0, 10] rad/s, gamma_max (0, pi/2) rad, tau_psi and
    tau_gamma (0, 1e3] s, dt [1e-4, 10] s.

    Raises:
        ValueError: a field outside its range, naming it.
    """

    speed: float = 56.0                    #: UAV ground speed v [m/s] (Sec. IV-A)
    r_lim: float = math.radians(10.0)      #: yaw-rate limit [rad/s]
    q_lim: float = math.radians(5.0)       #: pitch (flight-path) rate limit [rad/s]
    gamma_max: float = math.radians(30.0)  #: flight-path-angle limit [rad]
    tau_psi: float = 0.5                   #: heading time constant of Eq. (4) [s]
    tau_gamma: float = 0.5                 #: flight-path time constant of Eq. (4) [s]
    dt: float = 0.05                       #: integration step [s]

    def __post_init__(self):
        check_positive(self, "gamma_max")
        check_range(self, 0.1, SPEED_LIMIT, "m/s", "speed")
        check_range(self, 0.0, 10.0, "rad/s", "r_lim", "q_lim", lo_open=True)
        check_range(self, 0.0, 1e3, "s", "tau_psi", "tau_gamma", lo_open=True)
        check_range(self, 1e-4, 10.0, "s", "dt")  # at most T_END_MAX / 1e-4 = 1e10 steps (int64)
        _check(self.gamma_max < math.pi / 2, "DynamicsConfig.gamma_max", "in (0, pi/2) rad",
               self.gamma_max)


@dataclass(frozen=True)
class SensorConfig:
    """Collision and detection radii (Def. 2.1, 2.2), each in [1e-3, 1e7] m, d_rg > d_c.

    Raises:
        ValueError: a radius outside its range, naming it.
    """

    d_c: float = 2900.0   #: collision (safety) radius d_C [m]
    d_rg: float = 6000.0  #: detection radius d_RG [m]

    def __post_init__(self):
        check_range(self, *LENGTH_RANGE, "m", "d_c", "d_rg")
        _check(self.d_rg > self.d_c, "SensorConfig.d_rg", f"> d_c = {self.d_c} m", self.d_rg)


@dataclass(frozen=True)
class FormationConfig:
    """Formation keeping (Remark 3.4, spec 5.12); the slot geometry is in the scenario.

    Raises:
        ValueError: d_fs or lookahead outside [1e-3, 1e7] m, naming it.
    """

    d_fs: float = 1500.0       #: friendly separation distance d_FS [m] (Remark 3.4: < d_C)
    lookahead: float = 3000.0  #: slot-tracking lookahead L_ah [m]

    def __post_init__(self):
        check_range(self, *LENGTH_RANGE, "m", "d_fs", "lookahead")


@dataclass(frozen=True)
class ScenarioConfig:
    """Initial conditions of one encounter (our Table II, spec section 7).

    Arrays: ``uav_pos`` (N, 3), ``uav_psi`` and ``uav_gamma`` (N,), ``obs_pos`` and ``obs_vel``
    (K, 3), ``goal`` (3,). ``slots`` (N, 3) are the formation slot offsets (forward, left, up);
    row 0 is the leader.

    Ranges: coordinates of ``uav_pos``, ``obs_pos``, ``goal`` and ``slots`` within +-1e7 m,
    obstacle speeds ``|obs_vel|`` <= 1e3 m/s, ``|uav_psi|`` <= 1e3 rad, ``t_end`` in (0, 1e6] s;
    the slots are distinct, every pair at least 1e-3 m apart (a formation error is measured in
    units of the slot spacing). ``uav_gamma`` is checked against gamma_max by :class:`EnvConfig`.

    Raises:
        ValueError: a field of the wrong type or shape, not finite or outside its range, naming it.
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
    info: dict = field(default_factory=dict, compare=False)  #: encounter metadata (labels, S)

    def __post_init__(self):
        _check(isinstance(self.name, str) and self.name != "", "ScenarioConfig.name", "a non-empty str", self.name)
        _check(isinstance(self.info, dict), "ScenarioConfig.info", "a dict", self.info)
        arrays = {}
        for name in ("uav_pos", "uav_psi", "uav_gamma", "obs_pos", "obs_vel", "goal", "slots"):
            v = getattr(self, name)
            try:
                raw = np.asarray(v)
            except (TypeError, ValueError):  # ragged nested lists
                raw = None
            _check(raw is not None and raw.dtype.kind in "fiu", f"ScenarioConfig.{name}", "an array of real numbers",
                   v)
            arrays[name] = raw
        shape = arrays["uav_pos"].shape
        n = shape[0] if len(shape) == 2 else -1
        k = arrays["obs_pos"].shape[0] if arrays["obs_pos"].ndim == 2 else -1
        _check(n >= 1, "ScenarioConfig.uav_pos", "an (N, 3) array with N >= 1", shape)
        _check(k >= 0, "ScenarioConfig.obs_pos", "a (K, 3) array", arrays["obs_pos"].shape)
        for name, want in (("uav_pos", (n, 3)), ("uav_psi", (n,)), ("uav_gamma", (n,)), ("obs_pos", (k, 3)),
                           ("obs_vel", (k, 3)), ("goal", (3,)), ("slots", (n, 3))):
            a = arrays[name].astype(float)  # a copy
            if a.shape != want:
                raise ValueError(f"ScenarioConfig.{name} must have shape {want}, got {a.shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"ScenarioConfig.{name} must be finite, got {a.tolist()}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        for name in ("uav_pos", "obs_pos", "goal", "slots"):
            a = getattr(self, name)
            _check(a.size == 0 or np.abs(a).max() <= POSITION_LIMIT, f"ScenarioConfig.{name}",
                   f"within +-{POSITION_LIMIT:g} m in every coordinate", a.tolist())
        _check(k == 0 or (np.abs(self.obs_vel).max() <= SPEED_LIMIT  # first: the norm of 1e300 overflows
                          and np.linalg.norm(self.obs_vel, axis=-1).max() <= SPEED_LIMIT), "ScenarioConfig.obs_vel",
               f"obstacle velocities of at most {SPEED_LIMIT:g} m/s", self.obs_vel.tolist())
        _check(np.abs(self.uav_psi).max() <= ANGLE_LIMIT, "ScenarioConfig.uav_psi", f"within +-{ANGLE_LIMIT:g} rad",
               self.uav_psi.tolist())
        gap = np.linalg.norm(self.slots[:, None] - self.slots[None], axis=-1) + np.diag(np.full(n, np.inf))
        i, j = np.unravel_index(np.argmin(gap), gap.shape)
        _check(n == 1 or gap[i, j] >= LENGTH_RANGE[0], "ScenarioConfig.slots",
               f"distinct slots at least {LENGTH_RANGE[0]:g} m apart (a formation needs one slot per UAV; "
               f"UAVs {min(i, j)} and {max(i, j)} are {gap[i, j]:g} m apart)", self.slots.tolist())
        check_range(self, 0.0, T_END_MAX, "s", "t_end", lo_open=True)

    @property
    def n_uavs(self) -> int:
        return self.uav_pos.shape[0]

    def to_dict(self) -> dict:
        """JSON-ready dict (arrays as lists); :meth:`from_dict` inverts it."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in out.items()}

    @classmethod
    def from_dict(cls, d: dict) -> ScenarioConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown ScenarioConfig field(s) {sorted(unknown)}")
        d = dict(d)
        for key in ("obs_pos", "obs_vel"):  # no obstacles: to_dict wrote [] for a (0, 3) array
            if key in d and isinstance(d[key], (list, tuple)) and len(d[key]) == 0:
                d[key] = np.zeros((0, 3))
        return cls(**d)

    @property
    def n_obstacles(self) -> int:
        return self.obs_pos.shape[0]


@dataclass(frozen=True)
class ObsConfig:
    """Ego-centric observation (see :class:`uav_formation_env.observations.ObsLayout`).

    Raises:
        ValueError: ``position_scale`` or ``velocity_scale`` outside [1e-3, 1e3] (beyond that the
            float32 observation loses the scaled entries to 0 or to the clip), a count outside
            [0, 64] or not an integer, a feature flag not a bool, naming the field.
    """

    k_obstacles: int = 4         #: nearest detected obstacles observed
    n_others: int = 5            #: other UAVs observed (nearest first)
    cone_features: bool = False  #: add phi_s, beta, CPA, S_H, S_V per observed obstacle
    #: add (d - d_C), (CPA - d_C) in units of 0.1 d_C and time to CPA / 60 s per observed obstacle
    margin_features: bool = False
    #: add the remaining fraction of the episode's time limit (1 at reset, 0 at the limit); a time-out is then a
    #: termination, not a truncation (the limit is part of the state the policy sees)
    time_feature: bool = False
    position_scale: float = 4.0  #: relative positions are divided by this x d_RG
    velocity_scale: float = 2.5  #: relative velocities are divided by this x the UAV speed

    def __post_init__(self):
        check_bool(self, "cone_features", "margin_features", "time_feature")
        check_range(self, 1e-3, 1e3, "", "position_scale", "velocity_scale")
        for name, hi in (("k_obstacles", 64), ("n_others", 64)):
            v = getattr(self, name)
            _check(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 0 <= v <= hi, f"ObsConfig.{name}",
                   f"an integer in [0, {hi}]", v)


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the named reward terms; every weighted term is reported in ``info``.

    Terms per UAV and decision: ``progress`` (closing on the own goal, 1 = straight at it at full
    speed), ``formation`` (minus the slot error over the formation spacing, capped at 1),
    ``separation`` (minus the intrusion into the warning band d_C .. warn_factor x d_C of the
    nearest obstacle, 0..1), ``friendly`` (the same for the nearest UAV between friendly_radius
    and d_FS), ``control`` (minus the mean squared normalised action), ``arrival`` (1 on reaching the
    goal region), ``collision`` (minus 1 on a loss of separation; with ``terminate_on_loss`` for
    every UAV of the formation, whose episode it ends: success is the formation's, so is this
    failure), ``expert_agreement`` (minus the mean squared difference from the expert's action;
    the expert runs only when this weight is not 0), ``timeout`` (minus 1 for every UAV still in its
    episode when the episode ends at its time limit; 0 by default: a time-out costs only the terms it
    forgoes).

    ``collision`` is sized against the progress a loss keeps: the progress of one episode reaches 640
    per UAV on the validation set, so with the former 100 a policy that flew at the goal and lost
    separation late earned more than one that avoided (the shipped PPO earned more than the expert
    at gamma 0.995 while losing separation in 62 % of the episodes against 43 %). With 1000 the
    returns of search, apf, the expert, the shipped models and goal rank as their (loss, success)
    do, undiscounted and at gamma 0.995 (docs/learning.md, section 1). Models trained before this
    change used 100: pass ``collision=100`` to compare their returns.

    Ranges: every weight within +-1e6 (so the summed reward stays finite), ``warn_factor`` in (1, 100].

    Raises:
        ValueError: a field outside its range or not a number, naming it.
    """

    progress: float = 1.0
    formation: float = 0.2
    separation: float = 0.1
    friendly: float = 0.5
    control: float = 0.05
    arrival: float = 10.0
    collision: float = 1000.0
    expert_agreement: float = 0.0
    timeout: float = 0.0
    warn_factor: float = 1.5     #: warning band of the separation term, in units of d_C

    def __post_init__(self):
        check_range(self, -1e6, 1e6, "", *self.terms)
        check_range(self, 1.0, 100.0, "(units of d_C)", "warn_factor", lo_open=True)

    @property
    def terms(self) -> tuple:
        return ("progress", "formation", "separation", "friendly", "control", "arrival", "collision",
                "expert_agreement", "timeout")


#: Arrival rules of :class:`EpisodeConfig`.
ARRIVAL_RULES = ("formation", "own_goal")


@dataclass(frozen=True)
class EpisodeConfig:
    """Episode rules: loss of separation, success, and who leaves the episode when.

    Arrival (``arrival_rule``): ``own_goal`` (the v0 rule) a UAV arrives within ``goal_radius`` of its
    own goal; ``formation`` (default) also when the formation's leader (its first real UAV that is
    still in the episode or has arrived) has arrived and the UAV is within ``max(goal_radius,
    slot_tolerance x spacing)`` of its slot ``p_L + R(psi_L) (o_i - o_L)`` (spacing: the
    nearest-neighbour slot distance): followers track their slot, not their goal, so under
    ``own_goal`` a formation whose leader arrives skewed can leave a follower 501-520 m from its
    goal for ever.

    Raises:
        ValueError: ``terminate_on_loss`` not a bool, a radius outside [1e-3, 1e7] m, an unknown
            ``arrival_rule`` or a ``slot_tolerance`` outside (0, 0.5), naming it.
    """

    terminate_on_loss: bool = True  #: a loss of separation ends the episode for every UAV
    friendly_radius: float = 500.0  #: UAV-UAV distance below which friendly separation is lost [m]
    goal_radius: float = 500.0      #: a UAV within this of its own goal has arrived [m]
    arrival_rule: str = "formation"  #: one of ARRIVAL_RULES
    slot_tolerance: float = 0.25    #: slot radius of the formation rule, in units of the slot spacing

    def __post_init__(self):
        check_bool(self, "terminate_on_loss")
        check_range(self, *LENGTH_RANGE, "m", "friendly_radius", "goal_radius")
        _check(is_real(self.slot_tolerance) and 0.0 < self.slot_tolerance < 0.5, "EpisodeConfig.slot_tolerance",
               "in (0, 0.5) (below half the slot spacing: no UAV may arrive in a neighbour's slot)",
               self.slot_tolerance)
        _check(self.arrival_rule in ARRIVAL_RULES, "EpisodeConfig.arrival_rule", f"one of {ARRIVAL_RULES}",
               self.arrival_rule)


#: The values of EnvConfig.action_mode.
ACTION_MODES = ("rate", "setpoint", "residual")
#: The values of EnvConfig.residual_gate: where a residual action corrects the expert.
RESIDUAL_GATES = ("always", "idle")
#: Inclusive range of the odd level counts of EnvConfig.action_bins (0: continuous Box actions).
ACTION_BINS_RANGE = (3, 101)


def valid_action_bins(bins) -> bool:
    """``bins`` is a value of EnvConfig.action_bins: 0, or an odd integer in ``ACTION_BINS_RANGE``."""
    lo, hi = ACTION_BINS_RANGE
    return (isinstance(bins, (int, np.integer)) and not isinstance(bins, (bool, np.bool_))
            and (bins == 0 or (lo <= bins <= hi and bins % 2 == 1)))


@dataclass(frozen=True)
class PerturbationConfig:
    """Departures from the paper's assumptions, for robustness sweeps (``uav-formation sweep``).

    The defaults are the paper's assumptions (exact sensing, Assumption 2's lossless communication,
    no failure, Assumption 1's constant-velocity obstacles) and change nothing. Noise and stale
    peers act on what the policies see (``BatchedEnv.world_state`` and the observation), never on
    the truth; a failure and manoeuvring obstacles act on the truth. Every random draw comes from
    the env's generator seeded at reset.

    Ranges: ``noise_pos`` [0, 1e4] m, ``noise_vel`` [0, 100] m/s, ``comm_loss`` [0, 1],
    ``failure_t`` None or [0, 1e6] s, ``turn_rate`` [0, 30 deg/s] in rad/s, ``track`` True or False.

    Raises:
        ValueError: a field outside its range, naming it.
    """

    noise_pos: float = 0.0   #: std of the Gaussian error on seen obstacle and UAV positions [m]
    noise_vel: float = 0.0   #: std of the Gaussian error on seen obstacle velocities [m/s]
    comm_loss: float = 0.0   #: probability per decision that a UAV's shared position goes stale
    failure_t: float | None = None  #: time a UAV of a formation fails [s since reset]; None: never
    turn_rate: float = 0.0   #: obstacles turn at this rate, left or right (drawn per obstacle) [rad/s]
    #: the policies see a constant-velocity Kalman tracker's estimates (``perturb.Tracks``: told the noise stds)
    #: instead of each decision's noisy measurement; changes nothing without sensing noise
    track: bool = False

    def __post_init__(self):
        check_range(self, 0.0, 1e4, "m", "noise_pos")
        check_range(self, 0.0, 100.0, "m/s", "noise_vel")
        check_range(self, 0.0, 1.0, "", "comm_loss")
        if self.failure_t is not None:
            check_range(self, 0.0, T_END_MAX, "s (or None: no failure)", "failure_t")
        check_range(self, 0.0, math.radians(30.0), "rad/s (30 deg/s)", "turn_rate")
        if not isinstance(self.track, (bool, np.bool_)):
            raise ValueError(f"PerturbationConfig.track must be True or False, got {self.track!r}")

    @property
    def observer(self) -> bool:
        """Whether what the policies see differs from the (delayed) truth."""
        return self.noise_pos > 0 or self.noise_vel > 0 or self.comm_loss > 0

    @property
    def tracked(self) -> bool:
        """Whether the policies see the tracker's estimates (``track`` with sensing noise)."""
        return self.track and (self.noise_pos > 0 or self.noise_vel > 0)

    @property
    def active(self) -> bool:
        """Whether any perturbation is on (the env then draws its perturbation key at reset)."""
        return self.observer or self.failure_t is not None or self.turn_rate > 0


@dataclass(frozen=True)
class EnvConfig:
    """Everything an environment needs: models, sensors, formation, scenario, delay, and the
    learning interface (decision interval, observation, reward, episode rules).

    Ranges: ``delay_s`` a multiple of dt in [0, 60] s and at most 10,000 steps, ``decision_interval``
    an integer in [1, 10,000]; d_fs < d_c, friendly_radius < d_fs; ``action_mode`` one of
    ``ACTION_MODES`` (see ``uav_formation_env.actions``); ``residual_gate`` one of ``RESIDUAL_GATES``,
    "idle" only with ``action_mode="residual"``; ``action_bins`` 0 or an odd integer in
    ``ACTION_BINS_RANGE``; no ``perturb.failure_t`` with a delay.

    Raises:
        ValueError: a sub-config of the wrong type or a field outside its range, naming it.
    """

    scenario: ScenarioConfig
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    formation: FormationConfig = field(default_factory=FormationConfig)
    delay_s: float = 0.0  #: command delay tau_d (Sec. IV-C): guidance acts on the state this old [s]
    decision_interval: int = 1  #: physics steps per policy decision (the action is held)
    obs: ObsConfig = field(default_factory=ObsConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    #: what a normalised action names: "rate" (turn and climb rates, the mission's action), "setpoint"
    #: (an offset from the nominal guidance's heading and flight path) or "residual" (a correction added to
    #: the collision-cone expert's rate command, clipped to [-1, 1]); ``uav_formation_env.actions``
    action_mode: str = "rate"
    #: where a residual action corrects the expert: "always" (every UAV in its episode) or "idle" (only
    #: UAVs whose expert is not avoiding; the others fly the expert's command unchanged); ``actions``
    residual_gate: str = "always"
    perturb: PerturbationConfig = field(default_factory=PerturbationConfig)
    #: 0: each agent acts in Box(-1, 1, (2,)); n (odd): in MultiDiscrete([n, n]), level k of a channel meaning
    #: a = -1 + 2 k / (n - 1) (``actions.level_actions``; the adapters map it, the core stays continuous)
    action_bins: int = 0

    def __post_init__(self):
        for name, cls in (("scenario", ScenarioConfig), ("dynamics", DynamicsConfig), ("sensor", SensorConfig),
                          ("formation", FormationConfig), ("obs", ObsConfig), ("reward", RewardConfig),
                          ("episode", EpisodeConfig), ("perturb", PerturbationConfig)):
            _check(isinstance(getattr(self, name), cls), f"EnvConfig.{name}", f"a {cls.__name__}",
                   getattr(self, name))
        _check(isinstance(self.decision_interval, (int, np.integer)) and not isinstance(self.decision_interval, bool)
               and 1 <= self.decision_interval <= 10_000,
               "EnvConfig.decision_interval", "an integer in [1, 10000]", self.decision_interval)
        check_range(self, 0.0, 60.0, "s", "delay_s")
        _check(isinstance(self.action_mode, str) and self.action_mode in ACTION_MODES, "EnvConfig.action_mode",
               f"one of {ACTION_MODES}", self.action_mode)
        _check(isinstance(self.residual_gate, str) and self.residual_gate in RESIDUAL_GATES, "EnvConfig.residual_gate",
               f"one of {RESIDUAL_GATES}", self.residual_gate)
        _check(self.residual_gate == "always" or self.action_mode == "residual", "EnvConfig.residual_gate",
               f"'always' unless action_mode = 'residual' (it gates the residual; action_mode = {self.action_mode!r})",
               self.residual_gate)
        lo, hi = ACTION_BINS_RANGE
        _check(valid_action_bins(self.action_bins), "EnvConfig.action_bins",
               f"0 (continuous actions) or an odd integer in [{lo}, {hi}] (levels per action channel)",
               self.action_bins)
        g_max = self.dynamics.gamma_max
        _check(bool((np.abs(self.scenario.uav_gamma) <= g_max).all()), "ScenarioConfig.uav_gamma",
               f"within +-gamma_max = {g_max:.4f} rad", self.scenario.uav_gamma.tolist())
        n = self.delay_s / self.dynamics.dt
        _check(abs(n - round(n)) < 1e-6, "EnvConfig.delay_s",
               f"a multiple of dt = {self.dynamics.dt} s", self.delay_s)
        _check(round(n) <= 10_000, "EnvConfig.delay_s", f"at most 10000 steps of dt = {self.dynamics.dt} s "
               "(one snapshot of the state is kept per step)", self.delay_s)
        _check(self.formation.d_fs < self.sensor.d_c, "FormationConfig.d_fs",
               f"< d_c = {self.sensor.d_c} m (Remark 3.4)", self.formation.d_fs)
        _check(self.episode.friendly_radius < self.formation.d_fs, "EpisodeConfig.friendly_radius",
               f"< d_fs = {self.formation.d_fs} m", self.episode.friendly_radius)
        # the failed UAV moves into an obstacle slot, which the delay buffer has no past for
        _check(self.perturb.failure_t is None or self.delay_s == 0, "PerturbationConfig.failure_t",
               f"None when delay_s > 0 (a failure with a delay is not supported; delay_s = {self.delay_s})",
               self.perturb.failure_t)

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
            ValueError: a name that no sub-config has, a sub-config of the wrong type (``formation=0.2``
                names the FormationConfig, not the reward weight), or a value outside its range.
        """
        remaining = dict(changes)
        out = {k: remaining.pop(k) for k in [f.name for f in dataclasses.fields(self)]
               if k in remaining}
        allowed = set(out)
        subs = ("dynamics", "sensor", "formation", "obs", "reward", "episode", "perturb", "scenario")
        for sub in subs:
            obj, cls = out.get(sub, getattr(self, sub)), type(getattr(self, sub))
            if not isinstance(obj, cls):  # a bad value for a whole sub-config: say so, not "unknown field"
                owner = [o for o in subs if sub in getattr(self, o).__dataclass_fields__]  # e.g. reward.formation
                hint = (f"; for {type(getattr(self, owner[0])).__name__}.{sub} pass {owner[0]}="
                        f"dataclasses.replace(config.{owner[0]}, {sub}=...)") if owner else ""
                raise ValueError(f"EnvConfig.{sub} must be a {cls.__name__}, got {obj!r}{hint}")
            names = [f.name for f in dataclasses.fields(obj)]
            allowed |= set(names)
            own = {k: remaining.pop(k) for k in names if k in remaining}
            if own:
                out[sub] = dataclasses.replace(obj, **own)
        if remaining:
            allowed |= {f.name for f in dataclasses.fields(self)}
            raise ValueError(f"unknown config field(s) {sorted(remaining)}; allowed: {sorted(allowed)}")
        return dataclasses.replace(self, **out)


APPROACHES = ("head_on", "crossing", "overtaking", "from_behind", "static")


@dataclass(frozen=True)
class EncounterConfig:
    """Ranges of the random encounter generator (``scenario="random"``).

    Every obstacle is aimed at a point on one UAV's straight path (its collision point), offset
    across the relative track by ``cpa_offset`` and vertically by ``altitude_offset`` (3-D
    encounters only), and starts ``start_range`` x d_RG from that UAV. Approach types (relative
    to the formation's track): ``head_on`` (obstacle heading 180 +- 20 deg), ``crossing``
    (+-45..135 deg), ``overtaking`` (the UAV catches a slower obstacle, 0 +- 20 deg),
    ``from_behind`` (a faster obstacle catches the formation, 10..50 deg either side), ``static``.
    ``fast_fraction`` of the moving head-on and crossing obstacles are faster than the UAV
    (1..``max_speed_ratio`` x): the stratum where the paper's method fails (spec section 9).

    Raises:
        ValueError: a field of the wrong type or outside its range, naming it.
    """

    n_uavs: tuple = (1, 6)               #: inclusive range of formation sizes
    shapes: tuple = ("v", "line_abreast", "echelon_left", "echelon_right", "diamond")
    spacing: tuple = (1200.0, 3600.0)    #: formation spacing range [m]
    n_obstacles: tuple = (0, 8)          #: inclusive range
    approach_weights: tuple = (0.25, 0.35, 0.1, 0.15, 0.15)  #: weights of APPROACHES, in order
    max_speed_ratio: float = 1.5         #: obstacle speed / UAV speed, upper bound
    fast_fraction: float = 0.4           #: share of head-on / crossing obstacles faster than the UAV
    cpa_offset: tuple = (-2500.0, 2500.0)     #: lateral offset of the obstacle's track [m]
    p_3d: float = 0.3                    #: probability that an encounter has altitude offsets
    altitude_offset: tuple = (-800.0, 800.0)  #: vertical offset range in 3-D encounters [m]
    start_range: tuple = (1.2, 1.8)      #: initial obstacle distance in units of d_RG
    max_encounter_time: float = 240.0    #: latest time an obstacle reaches its point [s]
    goal_margin: float = 90.0            #: goal lies this many seconds of flight past the last point [s]
    #: episode length (factor, pad): t_end = ceil(factor x straight time to the goal + pad) [-, s];
    #: v0 suites were drawn with (1.3, 60.0), shorter than search's own successes (up to 1.6 x)
    time_limit: tuple = (2.0, 60.0)

    def __post_init__(self):
        def rng(name, lo, hi, integer=False):
            v = getattr(self, name)
            ok = (isinstance(v, tuple) and len(v) == 2 and all(is_real(x) for x in v)
                  and lo <= v[0] <= v[1] <= hi and (not integer or all(float(x).is_integer() for x in v)))
            _check(ok, f"EncounterConfig.{name}", f"a (low, high) tuple within [{lo}, {hi}]", v)

        rng("n_uavs", 1, 6, True)
        rng("n_obstacles", 0, 8, True)
        rng("spacing", 100.0, 20000.0)
        rng("cpa_offset", -1e5, 1e5)
        rng("altitude_offset", -1e4, 1e4)
        rng("start_range", 1.0, 10.0)
        _check(self.start_range[1] > 1.06, "EncounterConfig.start_range",
               "a range reaching above 1.06 (obstacles start beyond 1.05 d_RG of every UAV)", self.start_range)
        w = self.approach_weights
        _check(isinstance(w, (tuple, list)) and len(w) == len(APPROACHES) and all(is_real(x) and x >= 0 for x in w)
               and sum(w) > 0, "EncounterConfig.approach_weights", f"a tuple of {len(APPROACHES)} weights >= 0 for "
               f"{APPROACHES}, not all 0", w)
        _check(isinstance(self.shapes, tuple) and len(self.shapes) > 0 and all(isinstance(x, str) for x in self.shapes),
               "EncounterConfig.shapes", "a non-empty tuple of formation shape names", self.shapes)
        tl = self.time_limit
        _check(isinstance(tl, tuple) and len(tl) == 2 and is_real(tl[0]) and is_real(tl[1])
               and 1.0 <= tl[0] <= 10.0 and 0.0 <= tl[1] <= 3600.0, "EncounterConfig.time_limit",
               "a (factor in [1, 10], pad in [0, 3600] s) tuple", tl)
        for name, lo, hi in (("max_speed_ratio", 1.0, 5.0), ("fast_fraction", 0.0, 1.0),
                             ("p_3d", 0.0, 1.0), ("max_encounter_time", 10.0, 3600.0),
                             ("goal_margin", 0.0, 3600.0)):
            v = getattr(self, name)
            _check(is_real(v) and lo <= v <= hi, f"EncounterConfig.{name}",
                   f"in [{lo}, {hi}]", v)
        _check(w[APPROACHES.index("from_behind")] == 0 or self.max_speed_ratio >= 1.2,
               "EncounterConfig.max_speed_ratio", ">= 1.2 when from_behind obstacles are drawn (they must be "
               "faster than the UAV)", self.max_speed_ratio)
