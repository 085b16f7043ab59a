"""BatchedEnv: B episodes over the batched core, the one mechanism behind every adapter.

It draws or builds each env's encounter, maps normalised actions to setpoints, runs
``decision_interval`` physics steps per decision, applies the episode rules (loss of
separation, arrival, time limit), computes the named reward terms, observations and the
per-episode metrics. The PettingZoo ParallelEnv (B = 1), the SB3 VecEnv (B envs x N rows) and
the single-agent Gymnasium env are thin wrappers around it. A decision's physics substeps and the
episode rules after each are one compiled pass (``dynamics.decision_substeps``); the accumulators
are compiled loops (numba) over envs and UAVs (:mod:`uav_formation_env.episode_rules`, whose names
this module re-exports); the only Python loop is, at reset, over the envs being reset.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .actions import action_scale, commands_from_setpoints, setpoints_from_actions
from .cones import analyze_cones, relative_geometry
from .config import EncounterConfig, EnvConfig, ScenarioConfig
from .core import FormationSim
from .dynamics import (
    HistoryRing,
    ObstacleArrays,
    SubstepInputs,
    SubstepOutput,
    UavArrays,
    decision_substeps,
    velocity,
)
from .episode_rules import (
    END_REASONS,
    EPISODE_FIELDS,
    DecisionArrays,
    DecisionTotals,
    EpisodeArrays,
    RuleParams,
    RuleTotals,
    StepArrays,
    decision_accumulate,
    decision_ends,
    decision_start,
    end_reason,
)
from .formation import shape_error
from .geometry import clip
from .observations import ObsLayout, observe
from .perturb import Tracks, perceive, receive
from .rewards import TERMS, reward_terms
from .scenarios import SCENARIOS, encounter_labels, make_scenario, sample_encounter
from .state import HISTORY_FIELDS, WorldState, initial_state

#: ``SubstepInputs.fail_col`` of a config without failures, ``.actions`` in setpoint mode, and the delay buffer
#: of a config without delay: empty arrays of the kernel's types (one compiled pass)
_NO_FAILURES = np.empty(0, np.int64)
_SETPOINT_MODE = np.empty((0, 0, 2))
_NO_RING = HistoryRing(np.empty((0, 0, 0, 3)), *(np.empty((0, 0, 0)) for _ in range(4)), np.empty((0, 0, 0, 3)))


def random_config(**overrides) -> EnvConfig:
    """Defaults for random encounters: spec section 2 parameters, a decision every 0.5 s."""
    return make_scenario("paper_iv_b", decision_interval=10, **overrides)


def residual_applied(actions, expert_actions, expert, config: EnvConfig) -> np.ndarray:
    """(B, N, 2) the action flown in ``action_mode="residual"``: ``clip(expert_actions + actions, -1, 1)``, with
    ``residual_gate="idle"`` the expert's own action for the UAVs it is avoiding with (:func:`expert_avoiding`).

    Args:
        actions: (B, N, 2) the residual actions in [-1, 1]; expert_actions: (B, N, 2) the expert's normalised
            actions; expert: the expert that gave them (its ``info`` is read with the gate); config: the env's
            EnvConfig.
    """
    if config.residual_gate == "idle":  # an avoiding UAV flies the expert's command as it is
        actions = np.where(expert_avoiding(expert.info)[..., None], 0.0, actions)
    return clip(expert_actions + actions, -1.0, 1.0)


def expert_avoiding(info: dict) -> np.ndarray:
    """(B, N) bool: the UAVs a ``CollisionConeExpert`` is avoiding with at its last ``act`` (its ``info``): an
    avoidance plane latched, an Eq. 44 friendly copy, the friendly guard or the reachable escape active.

    Raises:
        ValueError: ``info`` has no ``"plane"`` (the expert has not acted, or is not a CollisionConeExpert).
    """
    from baselines.expert_memory import IDLE  # baselines imports the core at import time

    if "plane" not in info:
        raise ValueError("residual_gate = 'idle' reads the expert's info['plane'] (a CollisionConeExpert's, after "
                         f"act); got info keys {sorted(info)}")
    on = info["plane"] != IDLE
    for key in ("friendly_active", "reachable_escape"):  # (B, N) bool
        if key in info:
            on = on | info[key]
    if "friendly_guard" in info:  # (B, N) the UAV each copies, -1 for none
        on = on | (info["friendly_guard"] >= 0)
    return on


def check_scenario_config(scenario, config: EnvConfig | None):
    """Refuse a paper scenario name given with a config of another encounter.

    ``BatchedEnv("paper_iv_b", config=make_scenario("unit_vertical"))`` would otherwise run
    ``unit_vertical`` under the name ``paper_iv_b``. With ``"random"`` or a ScenarioConfig the config
    supplies only the parameters, so any config goes.

    Raises:
        ValueError: ``config.scenario.name`` is not ``scenario``, naming both.
    """
    if isinstance(scenario, str) and scenario in SCENARIOS and config is not None \
            and config.scenario.name != scenario:
        raise ValueError(f"scenario={scenario!r} but config is the encounter {config.scenario.name!r}; pass "
                         f"config=make_scenario({scenario!r}, ...) for {scenario!r}, or "
                         f"scenario={config.scenario.name!r} for the config's own encounter")


def _pad_state(sc: ScenarioConfig, speed: float, n_max: int, k_max: int, delay_steps: int) -> WorldState:
    """One env's initial state with N padded to n_max (not alive) and K to k_max (masked)."""
    n, k = sc.n_uavs, sc.n_obstacles
    if n > n_max or k > k_max:
        raise ValueError(f"scenario {sc.name!r} has {n} UAVs and {k} obstacles; this env holds at most "
                         f"{n_max} UAVs and {k_max} obstacles")

    def pad(a, m, axis_len):
        out = np.zeros((axis_len,) + a.shape[1:])
        out[:m] = a
        return out[None]

    alive = np.zeros((1, n_max), bool)
    alive[0, :n] = True
    mask = np.zeros((1, k_max), bool)
    mask[0, :k] = True
    # padded UAVs sit far below the formation (never alive, so never seen by anything)
    pos = pad(sc.uav_pos, n, n_max)
    pos[0, n:, 2] = -1e6
    state = initial_state(pos, pad(sc.uav_psi, n, n_max), pad(sc.uav_gamma, n, n_max),
                          np.full((1, n_max), speed), pad(sc.obs_pos, k, k_max), pad(sc.obs_vel, k, k_max),
                          mask, sc.goal[None], pad(sc.slots, n, n_max), alive=alive)
    return state.with_history(delay_steps) if delay_steps else state


class BatchedEnv:
    """B formation-flight episodes stepped together.

    Args:
        scenario: a paper scenario name (see ``SCENARIOS``), ``"random"`` or a ScenarioConfig.
        n_envs: B.
        config: the EnvConfig whose parameters apply (its scenario is the default encounter for a
            paper name). Defaults: ``make_scenario(name)`` for a paper name, :func:`random_config`
            otherwise. With a paper name the config must be that encounter's
            (``config.scenario.name == scenario``).
        encounter: EncounterConfig of the random generator.
        labels: compute each encounter's margins at detection and avoidability label at reset.
        max_uavs, max_obstacles: padding (defaults: the scenario's or the generator's maxima).
        reference_policy: the policy of the ``expert_agreement`` reward term (e.g. a
            ``baselines.CollisionConeExpert``); needed when that weight is not 0. In
            ``action_mode="residual"`` it is also the expert the actions correct (default there: a
            ``CollisionConeExpert(config)`` of its own).
        env_n_uavs: (B,) a fixed formation size for each env's random encounters (each within
            ``encounter.n_uavs``; env b draws with ``n_uavs = (n_b, n_b)``), or None: drawn per
            episode. The SB3 VecEnv uses it so that every row is a real UAV.

    Raises:
        ValueError: an argument of the wrong type or value, or a paper name with a config of another
            encounter (:func:`check_scenario_config`).
    """

    def __init__(self, scenario="random", n_envs: int = 1, config: EnvConfig | None = None,
                 encounter: EncounterConfig | None = None, labels: bool = True,
                 max_uavs: int | None = None, max_obstacles: int | None = None, reference_policy=None,
                 env_n_uavs=None):
        if not (isinstance(n_envs, (int, np.integer)) and n_envs >= 1):
            raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
        if isinstance(scenario, str) and scenario != "random" and scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; expected 'random' or one of {list(SCENARIOS)}")
        if not isinstance(scenario, (str, ScenarioConfig)):
            raise ValueError(f"scenario must be a name or a ScenarioConfig, got {type(scenario).__name__}")
        if config is not None and not isinstance(config, EnvConfig):
            raise ValueError(f"config must be an EnvConfig, got {type(config).__name__}")
        if encounter is not None and not isinstance(encounter, EncounterConfig):
            raise ValueError(f"encounter must be an EncounterConfig, got {type(encounter).__name__}")
        check_scenario_config(scenario, config)
        if config is None:
            config = make_scenario(scenario) if isinstance(scenario, str) and scenario != "random" \
                else random_config()
        if isinstance(scenario, ScenarioConfig):
            config = dataclasses.replace(config, scenario=scenario)
        self.source = scenario
        self.config = config
        self.encounter = encounter or EncounterConfig()
        self.labels = labels
        random = scenario == "random"
        for name, v in (("max_uavs", max_uavs), ("max_obstacles", max_obstacles)):
            if v is not None and not (isinstance(v, (int, np.integer)) and v >= (1 if name == "max_uavs" else 0)):
                raise ValueError(f"{name} must be None or an integer >= {1 if name == 'max_uavs' else 0}, got {v!r}")
        self.n_max = max_uavs if max_uavs is not None else (
            self.encounter.n_uavs[1] if random else config.scenario.n_uavs)
        self.k_max = max_obstacles if max_obstacles is not None else (
            self.encounter.n_obstacles[1] if random else config.scenario.n_obstacles)
        self.n_envs = int(n_envs)
        perturb = config.perturb
        self._perturb = perturb if perturb.active else None
        self._tracks = None                          # the tracker of what the policies see (perturb.track)
        if perturb.failure_t is not None:
            self.k_max += 1  # the last obstacle slot holds the failed UAV (masked until it fails)
        if self._perturb is not None:
            b = self.n_envs
            self._key = np.zeros(b, np.uint64)       # per-env key of the counter-based draws
            self._turn = np.zeros((b, self.k_max))   # obstacle turn rates [rad/s]
            self._fail_uav = np.full(b, -1)          # the UAV that fails (-1: none)
            self._failed = np.zeros(b, bool)
            self._rx_pos = np.zeros((b, self.n_max, 3))  # UAV positions last received
            if perturb.tracked:
                self._tracks = Tracks(b, self.n_max, self.k_max)
        # per-env encounter generators (None: the shared one, formation size drawn per episode)
        self._env_encounters = None
        if env_n_uavs is not None:
            if not random:
                raise ValueError(f"env_n_uavs applies to scenario='random' only, got scenario {scenario!r}")
            sizes = list(env_n_uavs) if isinstance(env_n_uavs, (list, tuple, np.ndarray)) else None
            lo, hi = self.encounter.n_uavs
            if sizes is None or len(sizes) != self.n_envs or not all(
                    isinstance(n, (int, np.integer)) and not isinstance(n, bool) and lo <= n <= min(hi, self.n_max)
                    for n in sizes):
                raise ValueError(f"env_n_uavs must be {self.n_envs} integers (one per env) within "
                                 f"EncounterConfig.n_uavs = {self.encounter.n_uavs} and max_uavs = {self.n_max}, "
                                 f"got {env_n_uavs!r}")
            by_size = {n: dataclasses.replace(self.encounter, n_uavs=(n, n)) for n in set(map(int, sizes))}
            self._env_encounters = [by_size[int(n)] for n in sizes]
        self.render_mode = None  # it does not render (the ParallelEnv does); SB3's VecEnv reads the attribute
        self.sim = FormationSim(config)
        self.layout = ObsLayout.from_config(config)
        self.scale = action_scale(config)
        self.rngs = [np.random.default_rng() for _ in range(self.n_envs)]
        self.scenarios: list[ScenarioConfig | None] = [None] * self.n_envs
        self.state: WorldState | None = None
        if reference_policy is None and config.action_mode == "residual":
            # the one place the core builds a baseline: imported here, baselines imports the core at import time
            from baselines.expert import CollisionConeExpert

            reference_policy = CollisionConeExpert(config)
        self._expert = reference_policy
        self._acc = EpisodeArrays.allocate(self.n_envs, self.n_max)
        d, ep = config.dynamics, config.episode
        # a rate counts as saturated within 1e-6 of its limit (the clip leaves it exactly there)
        self._rules = RuleParams(config.sensor.d_c, ep.friendly_radius, ep.goal_radius, d.r_lim * (1 - 1e-6),
                                 d.q_lim * (1 - 1e-6), d.dt, ep.terminate_on_loss, ep.arrival_rule == "formation")
        self._params = (self.sim.params, self._rules)  # decision_substeps' constants
        self._no_turn = np.zeros((self.n_envs, self.k_max))  # Assumption 1's obstacle turn rates
        self._ring: tuple | None = None  # (history, HistoryRing) of the last decision with a delay
        if config.reward.expert_agreement != 0.0 and reference_policy is None:
            raise ValueError("RewardConfig.expert_agreement is not 0: pass reference_policy= (e.g. "
                             "baselines.CollisionConeExpert(config)) to score agreement with it")

    # ------------------------------------------------------------------------------------------
    @property
    def world_state(self) -> WorldState:
        """What a policy sees: the state ``delay_s`` ago (identity without delay), with the sensing
        noise and stale peer positions of ``config.perturb`` (``perturb.perceive``), or with
        ``perturb.track`` the tracker's estimates from them (``perturb.Tracks``, updated at each decision)."""
        self._require_reset()
        seen = self.sim.observed(self.state)
        p = self._perturb
        if p is None or not p.observer:
            return seen
        if self._tracks is not None:
            return self._tracks.view(seen)
        return self._measured(seen)

    @property
    def obstacle_position_std(self) -> np.ndarray | None:
        """(B, K) the standard deviation of each obstacle slot's seen position, per axis [m]: with
        ``perturb.track`` the tracker's (it shrinks as the measurements are fused), else the sensing noise's
        ``noise_pos``; None without sensing noise (what a policy sees is then exact but for a delay)."""
        p = self._perturb
        if p is None or not p.observer or p.noise_pos <= 0:
            return None
        if self._tracks is not None:
            t = self._tracks
            return np.where(t.obs_on, np.sqrt(np.maximum(t.obs_p[..., 0], 0.0)), p.noise_pos)
        return np.full((self.n_envs, self.k_max), float(p.noise_pos))

    def _measured(self, seen: WorldState) -> WorldState:
        p = self._perturb
        return perceive(seen, p, self._key, self.state.t, self._rx_pos if p.comm_loss > 0 else None)

    def _draw_perturbation(self, b: int, sc: ScenarioConfig) -> None:
        """Env b's perturbation draws at reset, from its generator (reset time, one env)."""
        p, rng = self._perturb, self.rngs[b]
        self._key[b] = np.uint64(rng.integers(2**63))
        self._turn[b] = p.turn_rate * rng.choice((-1.0, 1.0), size=self.k_max)
        if p.failure_t is not None:
            self._turn[b, -1] = 0.0  # the failed UAV holds its course
            self._fail_uav[b] = rng.integers(sc.n_uavs) if sc.n_uavs >= 2 else -1  # a single UAV has no peers
        self._failed[b] = False

    def _decision_perturbations(self, rows=None) -> None:
        """At a decision boundary: fail the UAVs whose failure time has come, receive the UAV
        positions (each kept stale with probability comm_loss) and, with ``track``, feed the tracker
        this decision's measurement; ``rows``: the envs just reset."""
        p, st = self._perturb, self.state
        if p.failure_t is not None:
            due = (~self._failed & (self._fail_uav >= 0) & (st.t * self.config.dynamics.dt >= p.failure_t - 1e-9))
            due &= st.alive[np.arange(self.n_envs), np.maximum(self._fail_uav, 0)]
            if due.any():
                self._fail(np.flatnonzero(due))
        if p.comm_loss > 0:
            fresh = self.sim.observed(self.state).uav_pos
            if rows is not None:
                self._rx_pos[rows] = fresh[rows]
            else:
                self._rx_pos = receive(self._rx_pos, fresh, p.comm_loss, self._key, self.state.t)
        if self._tracks is not None:
            z = self._measured(self.sim.observed(self.state))
            if rows is not None:
                self._tracks.start(np.asarray(rows), z, p, self.state.t)
            else:
                self._tracks.update(z, p, self.config.dynamics.dt, self.state.t)

    def _fail(self, rows: np.ndarray) -> None:
        """The UAVs ``_fail_uav[rows]`` fail: each leaves its formation (not alive, not counted for
        success) and flies on as the last obstacle slot of its env, holding its course (a constant
        velocity), an obstacle to the others; separation to it is judged at the friendly radius."""
        st, f = self.state, self._fail_uav[rows]
        obs_pos, obs_vel, mask, alive = st.obs_pos.copy(), st.obs_vel.copy(), st.obs_mask.copy(), st.alive.copy()
        obs_pos[rows, -1] = st.uav_pos[rows, f]
        obs_vel[rows, -1] = velocity(st.uav_speed[rows, f], st.uav_psi[rows, f], st.uav_gamma[rows, f])
        mask[rows, -1] = True
        alive[rows, f] = False
        self.state = st.evolve(obs_pos=obs_pos, obs_vel=obs_vel, obs_mask=mask, alive=alive)
        self._acc.rules.real[rows, f] = False
        self._failed[rows] = True

    @property
    def active(self) -> np.ndarray:
        """(B, N) UAVs still in their episode."""
        self._require_reset()
        return self.state.alive

    def _require_reset(self):
        if self.state is None:
            raise RuntimeError("call reset() before step() or reading the state")

    def _draw(self, b: int, choice) -> ScenarioConfig:
        if choice is None:
            choice = self.source
        if isinstance(choice, ScenarioConfig):
            sc = choice
        elif choice == "random":
            enc = self.encounter if self._env_encounters is None else self._env_encounters[b]
            sc = sample_encounter(self.rngs[b], enc, self.config)
        elif isinstance(choice, str) and choice in SCENARIOS:
            if choice == self.source:
                sc = self.config.scenario
            else:
                own = make_scenario(choice)
                for field in ("dynamics", "sensor", "formation", "delay_s"):
                    if getattr(own, field) != getattr(self.config, field):
                        raise ValueError(
                            f"options['scenario'] = {choice!r} has its own {field} ({getattr(own, field)}); this env "
                            f"runs with {getattr(self.config, field)}: create an env with scenario={choice!r}")
                sc = own.scenario
        else:
            raise ValueError(f"options['scenario'] must be 'random', a paper scenario name {list(SCENARIOS)} "
                             f"or a ScenarioConfig, got {choice!r}")
        dataclasses.replace(self.config, scenario=sc)  # validates the encounter against this config
        if self._env_encounters is not None and sc.n_uavs != self._env_encounters[b].n_uavs[0]:
            raise ValueError(f"options['scenario'] has {sc.n_uavs} UAVs; env {b} flies formations of "
                             f"{self._env_encounters[b].n_uavs[0]} (env_n_uavs)")
        if self.labels and "label" not in sc.info:
            sc = dataclasses.replace(sc, info={**sc.info, **encounter_labels(sc, self.config)})
        return sc

    def reset(self, rows=None, seeds=None, options: dict | None = None, observe: bool = True):
        """Start new episodes in the envs ``rows`` (default: all).

        Args:
            rows: env indices; seeds: one seed (or None) per row, re-seeding that env's generator
                (None keeps its stream going, as Gymnasium does); options: {"scenario": name,
                "random" or a ScenarioConfig} for these rows, or one such dict (or None) per row, or
                None; other keys are ignored.

        Returns:
            (B, N, obs_dim) observations of every env (None with ``observe=False``).

        Raises:
            ValueError: ``rows`` not env indices, ``seeds`` not one per row, ``options`` not a dict,
                a list of one dict or None per row, or None; a bad seed or scenario choice.
        """
        per_row = isinstance(options, (list, tuple))
        if not (options is None or isinstance(options, dict)
                or per_row and all(o is None or isinstance(o, dict) for o in options)):
            raise ValueError("options must be a dict (e.g. {'scenario': 'paper_iv_b'}), a list of one dict "
                             f"(or None) per reset env, or None, got {options!r}")
        if rows is None:
            rows = np.arange(self.n_envs)
        else:
            r = np.atleast_1d(np.asarray(rows))
            if not (r.ndim == 1 and r.size and r.dtype.kind in "iu" and ((r >= 0) & (r < self.n_envs)).all()):
                raise ValueError(f"rows must be one or more env indices in [0, {self.n_envs}), got {rows!r}")
            rows = r.astype(int)
        if seeds is not None and not (isinstance(seeds, (list, tuple, np.ndarray)) and len(seeds) == len(rows)):
            raise ValueError(f"seeds must be a list with one entry per reset env ({len(rows)}), got {seeds!r}")
        if per_row and len(options) != len(rows):
            raise ValueError(f"options must have one entry per reset env ({len(rows)}), got {len(options)}")
        options = [o or {} for o in options] if per_row else [options or {}] * len(rows)  # other keys: ignored
        parts = []
        for j, b in enumerate(rows):  # reset time, not the per-step path
            if seeds is not None and seeds[j] is not None:
                s = seeds[j]
                if not (isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s >= 0):
                    raise ValueError(f"seed must be an integer >= 0 or None, got {s!r}")
                self.rngs[b] = np.random.default_rng(int(s))
            sc = self._draw(b, options[j].get("scenario"))
            self.scenarios[b] = sc
            if self._perturb is not None:
                self._draw_perturbation(b, sc)
            parts.append(_pad_state(sc, self.config.dynamics.speed, self.n_max, self.k_max,
                                    self.config.delay_steps))
        fresh = _concat(parts)
        if self.state is None and len(rows) != self.n_envs:
            raise ValueError("the first reset() must start every env (rows=None)")
        self.state = fresh if self.state is None else self.state.put(rows, fresh)
        self._reset_accumulators(rows)
        if self._perturb is not None:
            self._decision_perturbations(rows)
        if self._expert is not None:
            self._expert.reset(self.world_state, rows=rows)
        return self.observe() if observe else None

    def _reset_accumulators(self, rows):
        """Reset the accumulators of the envs ``rows`` and set the episode constants of their encounters."""
        acc, st, n = self._acc, self.state, self.n_max
        for name, a in acc.named().items():
            if EPISODE_FIELDS[name][2] is not None:
                a[rows] = EPISODE_FIELDS[name][2]
        rules, dec = acc.rules, acc.decision
        real = st.alive[rows]
        rules.real[rows] = real
        dec.formation[rows, 0] = real.sum(-1) > 1
        d0 = np.linalg.norm(st.slots[rows][:, :, None] - st.slots[rows][:, None], axis=-1)
        acc.d0[rows] = d0
        pairs = real[:, :, None] & real[:, None, :] & ~np.eye(n, dtype=bool)
        spacing = np.where(pairs, d0, np.inf).min(axis=(1, 2))     # nearest-neighbour slot distance
        dec.scale[rows, 0] = np.where(np.isfinite(spacing), spacing, 1000.0)
        ep = self.config.episode
        rules.slot_tol[rows] = np.maximum(ep.goal_radius, ep.slot_tolerance * dec.scale[rows, 0])
        to_goal = np.linalg.norm(st.uav_goal[rows] - st.uav_pos[rows], axis=-1)
        acc.straight[rows] = np.maximum(to_goal, 1.0)
        acc.d_goal[rows] = to_goal
        dt = self.config.dynamics.dt
        rules.limit[rows] = [math.ceil(self.scenarios[r].t_end / dt - 1e-9) for r in rows]

    # ------------------------------------------------------------------------------------------
    def observe(self, rows=None, mask=None) -> np.ndarray:
        """(B, N, obs_dim) float32 observations of the state the policy sees (only envs ``rows``;
        ``mask`` (B, N): the UAVs to observe, default the alive ones)."""
        ws = self.world_state if rows is None else self.world_state.take(np.asarray(rows))
        cone = None
        if self.layout.cone_features:
            seen = ws.alive if mask is None else mask
            geo = relative_geometry(ws, lean=True, uavs=seen)   # the cone analysis reads r, w and the velocities only
            c = self.config
            # lean, with every heading-plane cone, for the UAVs observed: the cells the features read (phi_s, beta
            # and d_p sin|phi| of the heading plane, S_paper of both), the same values as the full analysis' (a test)
            cone = analyze_cones(ws, geo, np.zeros(geo.dist.shape, bool), c.sensor.d_c,
                                 1.05 * c.sensor.d_c, c.dynamics, full=False, heading_cones=True, uavs=seen)
        time_left = None
        if self.layout.time_feature:  # the true clock (not the delayed snapshot's): a UAV knows the time
            r = slice(None) if rows is None else np.asarray(rows)
            time_left = 1.0 - self.state.t[r] / self._acc.rules.limit[r]
        return observe(ws, self.config, self.layout, cone, mask=mask, time_left=time_left)

    def setpoints_from_actions(self, actions, observed: WorldState | None = None) -> np.ndarray:
        """(B, N, 2) Eq. (4) setpoints [rad] that normalised actions (B, N, 2) command from ``observed``
        (default: the state the policy sees, ``world_state``) in ``config.action_mode``. The one action
        mapping of the env."""
        return setpoints_from_actions(actions, self.world_state if observed is None else observed, self.scale,
                                      self.config)

    def commands_from_setpoints(self, u, observed: WorldState | None = None) -> np.ndarray:
        """(B, N, 2) normalised commands, before the clip to [-1, 1], that reproduce setpoints u (B, N, 2)
        from ``observed`` (default ``world_state``) in ``config.action_mode``; |c| > 1: the rate saturates
        (rate mode), a target beyond the offset range (setpoint mode)."""
        return commands_from_setpoints(u, self.world_state if observed is None else observed, self.scale,
                                       self.config)

    def expert_actions(self, expert) -> np.ndarray:
        """(B, N, 2) normalised actions of a CollisionConeExpert acting on the observed state."""
        ws = self.world_state
        return clip(self.commands_from_setpoints(expert.act(ws), ws), -1.0, 1.0)

    def step(self, actions, observe: bool = True):
        """One decision: ``decision_interval`` physics steps under the normalised actions.

        Args:
            actions: (B, N, 2) in [-1, 1] (finite values outside are clipped); rows of UAVs not in
                their episode are ignored. In ``action_mode="residual"`` the action applied is
                ``clip(expert_actions + actions, -1, 1)`` (the clipped actions added to the expert's);
                with ``residual_gate="idle"`` a UAV whose expert is avoiding (:func:`expert_avoiding`)
                gets ``expert_actions`` whatever its action.

        Raises:
            RuntimeError: before the first reset(). ValueError: actions not numbers, of the wrong
                shape, or not finite for a UAV in its episode.

        Returns:
            (obs, rewards, terminated, truncated, info): (B, N, D) (None with ``observe=False``),
            (B, N), (B, N), (B, N) and a
            dict of (B, N) arrays (``reward_terms``, separations, events) plus ``ended`` (the int
            indices of the envs whose episode ended in this step) and ``episode_metrics``, a list
            with a dict for each of those envs (else None). A UAV still flying when its episode reaches
            the time limit is truncated and pays ``RewardConfig.timeout``; with ``ObsConfig.time_feature``
            (the time left is observed, so the limit is part of the state) it is terminated instead, and
            ``truncated`` is all False.
        """
        self._require_reset()
        try:
            a = np.asarray(actions, dtype=float)
        except (TypeError, ValueError, OverflowError):  # not numbers, ragged, or an int beyond float
            raise ValueError(f"actions must be a {(self.n_envs, self.n_max, 2)} array of numbers, "
                             f"got {type(actions).__name__}") from None
        if a.shape != (self.n_envs, self.n_max, 2):
            raise ValueError(f"actions must have shape {(self.n_envs, self.n_max, 2)}, got {a.shape}")
        st = self.state
        active0 = st.alive
        clipped, dec, bad = decision_start(a, active0)  # dec: fresh every decision, info returns its arrays
        if bad is not None:  # rows not in an episode may hold anything
            b, i = bad
            raise ValueError(f"action of env {b}, UAV {i} is not finite: {a[b, i].tolist()}")
        a = clipped
        cfg, acc = self.config, self._acc
        agreement = None
        if self._expert is not None:  # one expert call per decision: the expert keeps a memory between calls
            expert = self.expert_actions(self._expert)
            if cfg.action_mode == "residual":
                a = np.where(active0[..., None], residual_applied(a, expert, self._expert, cfg), 0.0)
            agreement = np.mean((a - expert) ** 2, axis=-1)
        running0 = dec.running.copy()
        # rate mode re-anchors at the observed attitude every physics step (a held rate); setpoint mode holds
        # the decision's setpoints, as Eq. (4) flies a scripted policy's setpoints
        held = self.setpoints_from_actions(a, self.sim.observed(st)) if cfg.action_mode == "setpoint" else None
        sub = self._substeps(st, a, held, dec)
        if self._perturb is not None:
            self._decision_perturbations()
        st = self.state
        terminated, truncated, lost_all, effort = decision_ends(active0, st.alive, dec.arrived, dec.lost,
                                                                 dec.timeout, a, cfg.episode.terminate_on_loss)
        # rewards (d_goal: the distances to the goals after the last physics step)
        ferr = shape_error(st.uav_pos, st.slots, st.alive, nominal=acc.d0, distances=sub.d_uav)
        terms, reward = reward_terms(cfg, active0, progress_m=acc.d_goal - sub.d_goal, formation_err=ferr,
                                     formation_scale=acc.decision.scale, d_obs_min=dec.d_obs_min,
                                     d_uav_min=dec.d_uav_min, effort=effort, arrived=dec.arrived, lost=lost_all,
                                     agreement=agreement, timed_out=truncated)
        if cfg.obs.time_feature:  # the time left is observed, so the limit is part of the state: a real end
            terminated, truncated = terminated | truncated, np.zeros_like(truncated)
        acc.d_goal[...] = sub.d_goal
        decision_accumulate(active0, ferr, effort, reward, st.t, cfg.dynamics.dt, acc.decision)
        ended = (running0 & ~dec.running).nonzero()[0]
        metrics = [None] * self.n_envs
        for b in ended:  # the envs whose episode ended now
            metrics[b] = self._metrics(b)
        info = {"reward_terms": dict(zip(TERMS, terms)), "d_obs_min": dec.d_obs_min, "d_uav_min": dec.d_uav_min,
                "arrived": dec.arrived, "lost_separation": dec.lost, "ended": ended, "episode_metrics": metrics}
        # the last observation of a UAV that left in this decision is a real one, not zeros
        return (self.observe(mask=active0) if observe else None), reward, terminated, truncated, info

    def _substeps(self, st: WorldState, a: np.ndarray, held: np.ndarray | None,
                  dec: DecisionArrays) -> SubstepOutput:
        """A decision's ``decision_interval`` physics substeps and the episode rules after each, from ``st`` under
        the clipped actions ``a`` (rate mode) or the held setpoints ``held`` (setpoint mode): one compiled pass
        (``dynamics.decision_substeps``) into copies of the state's moving arrays, the new ``self.state`` built
        once. An env whose episode ended (earlier in this decision or before it) stays exactly as it ended.

        Returns:
            the final separations and goal distances (:class:`dynamics.SubstepOutput`).
        """
        b, n, k = self.n_envs, self.n_max, self.k_max
        turning = self._perturb is not None and self._perturb.turn_rate > 0
        new = {f: getattr(st, f).copy() for f in ("t", "uav_pos", "uav_psi", "uav_gamma", "psi_rate", "gamma_rate",
                                                   "obs_pos", "obs_vel", "alive")}
        uav = UavArrays(new["uav_pos"], new["uav_psi"], new["uav_gamma"], st.uav_speed, new["alive"], new["psi_rate"],
                        new["gamma_rate"])
        obs = ObstacleArrays(new["obs_pos"], new["obs_vel"], st.obs_mask, self._turn if turning else self._no_turn)
        if self._perturb is not None and self._perturb.failure_t is not None:
            fail_col = np.where(self._failed, self._fail_uav, -1)
        else:
            fail_col = _NO_FAILURES
        h, steps = st.delay_steps, self.config.decision_interval
        ring = self._history_ring(st, steps)
        u, actions = (np.empty((b, n, 2)), a) if held is None else (held, _SETPOINT_MODE)
        inputs = SubstepInputs(u, actions, self.scale, st.uav_goal, st.slots, new["t"], fail_col, steps, h)
        out = SubstepOutput(np.empty((b, n, k)), np.empty((b, n, n)), np.empty((b, n)), np.empty((b, n)),
                            np.empty((b, n)), np.empty((b, n), bool), np.zeros(b, np.int64))
        decision_substeps(uav, obs, inputs, ring, self._params, self._acc.rules, dec, out)
        if h:
            new["history"] = tuple({f: r[j] for f, r in zip(HISTORY_FIELDS, ring)} for j in range(h))
            self._ring = (new["history"], ring)
        self.state = st.evolve(**new)
        return out

    def _history_ring(self, st: WorldState, steps: int) -> HistoryRing:
        """The delay buffer of ``st`` as a :class:`dynamics.HistoryRing` with room for ``steps`` snapshots (empty
        arrays without a delay): the last decision's ring if ``st`` still holds its buffer, else its entries."""
        h = st.delay_steps
        if not h:
            return _NO_RING
        ring = HistoryRing(*(np.empty((h + steps,) + getattr(st, f).shape) for f in HISTORY_FIELDS))
        if self._ring is not None and st.history is self._ring[0]:
            for r, last in zip(ring, self._ring[1]):
                r[:h] = last[:h]
        else:  # a new buffer (a reset): its entries one by one
            for j, snap in enumerate(st.history):
                for r, f in zip(ring, HISTORY_FIELDS):
                    r[j] = snap[f]
        return ring

    def _metrics(self, b: int) -> dict:
        """The episode metrics of env b (called once, at its episode end).

        ``approach`` and ``speed_ratio`` hold one entry per obstacle slot (``k_max`` of them, the
        same every episode, as clients that stack infos such as Tianshou need): the generator's
        label of each real obstacle, None for padding slots and for encounters without labels.
        """
        acc, sc = self._acc, self.scenarios[b]
        rules, dec = acc.rules, acc.decision
        real = rules.real[b]
        arrived = rules.arrived[b] & real
        lost_o, lost_f = rules.lost_obs[b] & real, rules.lost_fr[b] & real
        success = bool(arrived[real].all() and not lost_o.any() and not lost_f.any())

        def num(x):
            return None if not np.isfinite(x) else round(float(x), 4)

        def pad(per_obstacle):
            per_obstacle = list(per_obstacle or ())
            return per_obstacle + [None] * (self.k_max - len(per_obstacle))

        info = sc.info
        tot = {k: a[b].sum() for k, a in acc.named().items() if k in (
            "ferr_sum", "ferr_n", "effort_sum", "effort_n", "sat", "sat_n", "rejoin_sum", "rejoin_n")}  # over the UAVs
        return {
            "success": success,
            "separation_loss": bool(lost_o.any() or lost_f.any()),
            "separation_loss_obstacle": int(lost_o.sum()), "separation_loss_friendly": int(lost_f.sum()),
            "min_separation_obstacle_m": num(rules.min_obs[b].min()),
            "min_separation_uav_m": num(rules.min_uav[b].min()),
            "friendly_loss_obstacle_m": num(rules.fr_obs[b][lost_f].min()) if lost_f.any() else None,
            "formation_error_mean_m": num(tot["ferr_sum"] / tot["ferr_n"]) if tot["ferr_n"] else None,
            "formation_error_max_m": num(dec.ferr_max[b].max()) if tot["ferr_n"] else None,
            "time_to_goal_s": num(rules.arrive_t[b][real].max()) if success else None,
            "path_efficiency": (num(np.mean(rules.path[b][arrived] / np.maximum(
                acc.straight[b][arrived] - self.config.episode.goal_radius, 1.0))) if arrived.any() else None),
            "control_effort": num(tot["effort_sum"] / max(tot["effort_n"], 1)),
            "rate_saturation_fraction": num(tot["sat"] / max(tot["sat_n"], 1)),
            "splits": int(dec.split_ever[b].sum()),
            "rejoin_time_s": num(tot["rejoin_sum"] / tot["rejoin_n"]) if tot["rejoin_n"] else None,
            "episode_length_s": round(float(rules.end_t[b] * self.config.dynamics.dt), 3),
            "envelope_label": info.get("label"), "counterfactual_loss": info.get("counterfactual_loss"),
            "S_paper_h": info.get("S_paper_h"), "S_paper_v": info.get("S_paper_v"), "S_dec": info.get("S_dec"),
            "scenario": sc.name, "n_uavs": int(sc.n_uavs), "n_obstacles": int(sc.n_obstacles),
            "approach": pad(info.get("approach")), "speed_ratio": pad(info.get("speed_ratio")),
            "end_reason": end_reason(success, bool(lost_o.any()), bool(lost_f.any())),
        }

    def episode_stats(self, b: int):
        """(return per UAV, length per UAV in decisions) of env b's current episode."""
        dec = self._acc.decision
        return dec.ep_return[b].copy(), dec.ep_len[b].copy()


def _concat(states: list[WorldState]) -> WorldState:
    """Stack single-env states along the env axis."""
    first = states[0]
    names = [f.name for f in dataclasses.fields(first) if f.name != "history"]
    fields = {n: np.concatenate([getattr(s, n) for s in states]) for n in names}
    history = tuple({f: np.concatenate([s.history[i][f] for s in states]) for f in first.history[i]}
                    for i in range(first.delay_steps))
    return dataclasses.replace(first, **fields, history=history, validate=False)


__all__ = ["END_REASONS", "EPISODE_FIELDS", "BatchedEnv", "DecisionArrays", "DecisionTotals", "EpisodeArrays",
           "RuleParams", "RuleTotals", "StepArrays", "check_scenario_config", "decision_accumulate", "end_reason",
           "random_config"]
