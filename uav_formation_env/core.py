"""FormationSim: the batched simulation core (B envs x N UAVs x K obstacles), no gym imports.

``step`` is a pure function of (state, command): it integrates Eq. (3)-(4) under the rate and
flight-path limits, moves the constant-velocity obstacles (Assumption 1; or turning ones, a
robustness perturbation), advances the delay buffer and reports every separation distance. No
Python loop over envs, UAVs or obstacles.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from . import dynamics
from .config import EnvConfig
from .dynamics import wrap_angle
from .state import WorldState, initial_state

#: obs_turn of constant-velocity obstacles (a read-only zero view once broadcast to (B, K), no allocation)
_ZERO_TURN = np.zeros((1, 1))


@functools.cache
def _zero_turn(b: int, k: int) -> np.ndarray:
    """``_ZERO_TURN`` as (B, K), one view per shape (np.broadcast_to takes about 4 us, a tenth of a B = 1 step)."""
    return np.broadcast_to(_ZERO_TURN, (b, k))


@functools.cache
def _all_moving(b: int) -> np.ndarray:
    """(B,) True, read-only: ``moving`` of a step of every env."""
    out = np.ones(b, bool)
    out.flags.writeable = False
    return out


def _frozen_history(state: WorldState, moving: np.ndarray) -> tuple:
    """The delay buffer after a step in which only the envs ``moving`` (B,) moved: theirs shifted by one
    snapshot (this state's appended), the frozen envs' as it was."""
    shifted = state.history[1:] + (state.snapshot(),)
    return tuple({f: np.where(moving.reshape((-1,) + (1,) * (a.ndim - 1)), new[f], a) for f, a in old.items()}
                 for old, new in zip(state.history, shifted))


@dataclass(frozen=True)
class Transition:
    """Result of one core step.

    Attributes:
        state: the new WorldState.
        d_obs: (B, N, K) UAV-obstacle distances after the step [m], inf for padded slots.
        d_uav: (B, N, N) UAV-UAV distances after the step [m], inf on the diagonal.
    """

    state: WorldState
    d_obs: np.ndarray
    d_uav: np.ndarray


def separations(state: WorldState):
    """Separations of Def. 2.1-2.2: ``||r_u - r_o||`` of Eq. (1)-(2) for every UAV-obstacle pair
    (B, N, K) and the UAV-UAV distances of Eq. (44) (B, N, N) [m]; inf for padded obstacle
    slots, UAVs that are not alive and the diagonal."""
    state.check_shapes()
    b, n = state.alive.shape
    d_obs, d_uav = np.empty((b, n, state.n_obstacles)), np.empty((b, n, n))
    dynamics.separation_distances(state.uav_pos, state.obs_pos, state.alive, state.obs_mask, d_obs, d_uav)
    return d_obs, d_uav


class FormationSim:
    """Batched core over one :class:`EnvConfig`.

    Commands are the Eq. (4) setpoints ``u = (u_psi, u_gamma)`` (B, N, 2) in rad, tracked against
    the *current* attitude; the guidance that makes them sees :meth:`observed` (the state
    ``delay_s`` ago, Sec. IV-C).

    Raises:
        ValueError: ``config`` is not an EnvConfig (a scenario name goes through ``make_scenario(name)``).
    """

    def __init__(self, config: EnvConfig):
        if not isinstance(config, EnvConfig):
            raise ValueError(f"FormationSim takes an EnvConfig (e.g. make_scenario(name)), got {config!r}")
        self.config = config
        d = config.dynamics
        #: the physics constants (``dynamics.StepParams``), built once
        self.params = dynamics.StepParams(d.tau_psi, d.tau_gamma, d.r_lim, d.q_lim, d.dt, d.gamma_max)

    def reset(self, batch_size: int = 1) -> WorldState:
        """B copies of the configured scenario at t = 0."""
        if not (isinstance(batch_size, (int, np.integer)) and batch_size >= 1):
            raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        sc, b = self.config.scenario, batch_size
        tile = lambda a: np.repeat(np.asarray(a, dtype=float)[None], b, axis=0)
        k = sc.n_obstacles
        return initial_state(
            uav_pos=tile(sc.uav_pos), uav_psi=tile(wrap_angle(sc.uav_psi)),
            uav_gamma=tile(sc.uav_gamma), uav_speed=np.full((b, sc.n_uavs), self.config.dynamics.speed),
            obs_pos=tile(sc.obs_pos), obs_vel=tile(sc.obs_vel), obs_mask=np.ones((b, k), bool),
            goal=tile(sc.goal), slots=tile(sc.slots), delay_steps=self.config.delay_steps)

    @staticmethod
    def observed(state: WorldState) -> WorldState:
        """What the guidance sees: the snapshot ``delay_s`` old (identity without delay)."""
        return state.delayed()

    def step(self, state: WorldState, command, obs_turn=None, moving=None) -> Transition:
        """Advance every env by dt under the setpoints ``command`` (B, N, 2) [rad]. Pure.

        ``obs_turn``: None (constant-velocity obstacles, Assumption 1) or (B, K) turn rates [rad/s]
        of manoeuvring obstacles (``PerturbationConfig.turn_rate``); their velocities then change.
        ``moving``: None (every env) or (B,) bool, the envs stepped: the others (ended episodes) keep
        their state exactly, ``t`` and delay buffer included; their separations are those of that state.

        Raises:
            ValueError: command, obs_turn or moving of the wrong shape, type or not finite.
        """
        state.check_shapes()
        u = np.asarray(command, dtype=float)
        if u.shape != state.uav_psi.shape + (2,):
            raise ValueError(f"command must have shape {state.uav_psi.shape + (2,)} "
                             f"(B, N, [u_psi, u_gamma]), got {u.shape}")
        if not np.isfinite(u).all():
            raise ValueError("command must be finite (no NaN or inf)")
        b, n = state.alive.shape
        k = state.n_obstacles
        if moving is None:
            moving = _all_moving(b)
        elif not (isinstance(moving, np.ndarray) and moving.shape == (b,) and moving.dtype == np.bool_):
            raise ValueError(f"moving must be None or a bool array of shape {(b,)} (the envs stepped), got "
                             f"{type(moving).__name__} {np.shape(moving)}")
        turn = None
        if obs_turn is not None:
            turn = np.asarray(obs_turn, dtype=float)
            if turn.shape != (b, k) or not np.isfinite(turn).all():
                raise ValueError(f"obs_turn must be None or a finite array of shape {(b, k)} [rad/s], "
                                 f"got shape {turn.shape}")
        return self.advance(state, u, turn, moving)

    def advance(self, state: WorldState, u: np.ndarray, obs_turn: np.ndarray | None, moving: np.ndarray) -> Transition:
        """:meth:`step` without its checks (about 10 us a call at B = 100), for a caller whose arrays are
        valid by construction (``BatchedEnv.step`` flies a decision's substeps in one compiled pass instead,
        ``dynamics.decision_substeps``, the same physics).

        Args:
            state: a WorldState whose arrays have the shapes it implies (built by ``reset`` or ``evolve``).
            u: (B, N, 2) finite float64 setpoints [rad]; obs_turn: None or (B, K) finite float64 [rad/s];
                moving: (B,) bool.
        """
        b, n = state.alive.shape
        k = state.n_obstacles
        # read-only either way (the zero view, or a broadcast of the rates): the same compiled step
        turn = _zero_turn(b, k) if obs_turn is None else np.broadcast_to(obs_turn, (b, k))
        out = dynamics.StepOutput(pos=np.empty((b, n, 3)), psi=np.empty((b, n)), gamma=np.empty((b, n)),
                                  psi_rate=np.empty((b, n)), gamma_rate=np.empty((b, n)),
                                  obs_pos=np.empty((b, k, 3)), obs_vel=np.empty((b, k, 3)),
                                  d_obs=np.empty((b, n, k)), d_uav=np.empty((b, n, n)))
        dynamics.physics_step(
            u, dynamics.UavArrays(state.uav_pos, state.uav_psi, state.uav_gamma, state.uav_speed, state.alive,
                                  state.psi_rate, state.gamma_rate),
            dynamics.ObstacleArrays(state.obs_pos, state.obs_vel, state.obs_mask, turn),
            self.params, moving, out)
        new = dict(t=state.t + moving, uav_pos=out.pos, uav_psi=out.psi, uav_gamma=out.gamma, psi_rate=out.psi_rate,
                   gamma_rate=out.gamma_rate, obs_pos=out.obs_pos)
        if obs_turn is not None:
            new["obs_vel"] = out.obs_vel
        if state.history and moving.all():
            new["history"] = state.history[1:] + (state.snapshot(),)  # drop the oldest, append this step's: no copy
        elif state.history:
            new["history"] = _frozen_history(state, moving)
        nxt = state.evolve(**new)
        return Transition(nxt, out.d_obs, out.d_uav)
