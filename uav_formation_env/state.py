"""WorldState: the batched state of B envs x N UAVs x K obstacles, as plain data.

Float64 arrays with a leading env axis B. Obstacle slots are padded; ``obs_mask`` says which are
real. With a command delay the state carries a ring buffer of the last ``H = delay steps``
snapshots (spec 5.13), so :meth:`WorldState.delayed` is a pure function of the state.
"""

from __future__ import annotations

import dataclasses
from dataclasses import InitVar, dataclass

import numpy as np

#: Per-UAV / per-obstacle fields kept in the delay ring buffer, as (field, history field).
HISTORY_FIELDS = (("uav_pos", "hist_uav_pos"), ("uav_psi", "hist_uav_psi"),
                  ("uav_gamma", "hist_uav_gamma"), ("psi_rate", "hist_psi_rate"),
                  ("gamma_rate", "hist_gamma_rate"), ("obs_pos", "hist_obs_pos"))


@dataclass(frozen=True)
class WorldState:
    """Batched world state. Shapes: B envs, N UAVs, K obstacle slots, H delay steps.

    Attributes:
        t: (B,) int, steps since reset.
        uav_pos: (B, N, 3) [m]; uav_psi, uav_gamma: (B, N) heading, flight-path angle [rad];
        uav_speed: (B, N) [m/s]; psi_rate, gamma_rate: (B, N) realised rates of the last step.
        obs_pos, obs_vel: (B, K, 3) [m], [m/s]; obs_mask: (B, K) bool, real obstacle slots.
        goal: (B, 3) formation goal point [m]; slots: (B, N, 3) formation slot offsets (forward,
            left, up); uav_goal: (B, N, 3) each UAV's own goal point (its slot at the goal).
        alive: (B, N) bool, UAVs still flying (a UAV that left the episode is frozen in place and
            ignored by separations and the expert).
        hist_*: (B, H, ...) snapshots of steps t-H .. t-1, slot ``s % H`` holding step s.
    """

    t: np.ndarray
    uav_pos: np.ndarray
    uav_psi: np.ndarray
    uav_gamma: np.ndarray
    uav_speed: np.ndarray
    psi_rate: np.ndarray
    gamma_rate: np.ndarray
    obs_pos: np.ndarray
    obs_vel: np.ndarray
    obs_mask: np.ndarray
    goal: np.ndarray
    slots: np.ndarray
    uav_goal: np.ndarray
    alive: np.ndarray
    hist_uav_pos: np.ndarray
    hist_uav_psi: np.ndarray
    hist_uav_gamma: np.ndarray
    hist_psi_rate: np.ndarray
    hist_gamma_rate: np.ndarray
    hist_obs_pos: np.ndarray
    validate: InitVar[bool] = True

    def __post_init__(self, validate):
        if not validate:
            return
        b, n = np.shape(self.uav_psi)
        k = np.shape(self.obs_mask)[1]
        h = np.shape(self.hist_uav_psi)[1]
        shapes = {"t": (b,), "uav_pos": (b, n, 3), "uav_psi": (b, n), "uav_gamma": (b, n),
                  "uav_speed": (b, n), "psi_rate": (b, n), "gamma_rate": (b, n),
                  "obs_pos": (b, k, 3), "obs_vel": (b, k, 3), "obs_mask": (b, k), "goal": (b, 3),
                  "slots": (b, n, 3), "uav_goal": (b, n, 3), "alive": (b, n),
                  "hist_uav_pos": (b, h, n, 3), "hist_uav_psi": (b, h, n),
                  "hist_uav_gamma": (b, h, n), "hist_psi_rate": (b, h, n),
                  "hist_gamma_rate": (b, h, n), "hist_obs_pos": (b, h, k, 3)}
        for name, shape in shapes.items():
            a = getattr(self, name)
            if np.shape(a) != shape:
                raise ValueError(f"WorldState.{name} must have shape {shape}, got {np.shape(a)}")
            if name not in ("t", "obs_mask", "alive") and not np.isfinite(a).all():
                raise ValueError(f"WorldState.{name} must be finite (no NaN or inf)")
        if (self.uav_speed <= 0).any():
            raise ValueError("WorldState.uav_speed must be > 0 m/s")

    @property
    def batch_size(self) -> int:
        return self.uav_psi.shape[0]

    @property
    def n_uavs(self) -> int:
        return self.uav_psi.shape[1]

    @property
    def n_obstacles(self) -> int:
        return self.obs_mask.shape[1]

    @property
    def delay_steps(self) -> int:
        return self.hist_uav_psi.shape[1]

    def delayed(self) -> WorldState:
        """The snapshot the guidance sees: the state ``H`` steps ago (spec 5.13).

        Before ``H`` steps have passed it is the initial state. With H = 0 it is ``self``.
        Obstacle velocities, speeds, masks, goals, slots and alive flags are taken as they are now.
        """
        h = self.delay_steps
        if h == 0:
            return self
        rows = np.arange(self.batch_size)
        slot = self.t % h
        snap = {f: getattr(self, hf)[rows, slot] for f, hf in HISTORY_FIELDS}
        return dataclasses.replace(self, t=np.maximum(self.t - h, 0), **snap, validate=False)

    def with_history(self, h: int) -> WorldState:
        """Copy with a delay buffer of ``h`` steps, every slot filled with this state."""
        hist = {hf: np.repeat(getattr(self, f)[:, None], h, axis=1) for f, hf in HISTORY_FIELDS}
        return dataclasses.replace(self, **hist)


def initial_state(uav_pos, uav_psi, uav_gamma, uav_speed, obs_pos, obs_vel, obs_mask, goal, slots,
                  delay_steps: int = 0, uav_goal=None, alive=None) -> WorldState:
    """Build and validate a WorldState at t = 0 from batched arrays (shapes as in WorldState).

    ``uav_goal`` defaults to each UAV's slot around the goal, in the leader's initial heading
    frame; ``alive`` to all True.
    """
    f = lambda a: np.array(a, dtype=float)
    uav_psi = f(uav_psi)
    b, n = uav_psi.shape if uav_psi.ndim == 2 else (None, None)
    if b is None:
        raise ValueError(f"WorldState.uav_psi must have shape (B, N), got {uav_psi.shape}")
    obs_mask = np.array(obs_mask, dtype=bool)
    k = obs_mask.shape[1] if obs_mask.ndim == 2 else 0
    zeros = np.zeros((b, n))
    goal, slots = f(goal), f(slots)
    for name, a, shape in (("goal", goal, (b, 3)), ("slots", slots, (b, n, 3))):
        if a.shape != shape:
            raise ValueError(f"WorldState.{name} must have shape {shape}, got {a.shape}")
    if uav_goal is None:
        c, s = np.cos(uav_psi[:, :1]), np.sin(uav_psi[:, :1])
        uav_goal = goal[:, None, :] + np.stack([c * slots[..., 0] - s * slots[..., 1],
                                                s * slots[..., 0] + c * slots[..., 1], slots[..., 2]], -1)
    alive = np.ones((b, n), bool) if alive is None else np.array(alive, dtype=bool)
    state = WorldState(
        t=np.zeros(b, dtype=np.int64), uav_pos=f(uav_pos), uav_psi=uav_psi, uav_gamma=f(uav_gamma),
        uav_speed=f(uav_speed), psi_rate=zeros, gamma_rate=zeros.copy(), obs_pos=f(obs_pos),
        obs_vel=f(obs_vel), obs_mask=obs_mask, goal=goal, slots=slots, uav_goal=f(uav_goal), alive=alive,
        hist_uav_pos=np.zeros((b, 0, n, 3)), hist_uav_psi=np.zeros((b, 0, n)),
        hist_uav_gamma=np.zeros((b, 0, n)), hist_psi_rate=np.zeros((b, 0, n)),
        hist_gamma_rate=np.zeros((b, 0, n)), hist_obs_pos=np.zeros((b, 0, k, 3)))
    return state.with_history(delay_steps) if delay_steps else state
