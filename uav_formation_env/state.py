"""WorldState: the batched state of B envs x N UAVs x K obstacles, as plain data.

Float64 arrays with a leading env axis B. Obstacle slots are padded; ``obs_mask`` says which are
real. With a command delay the state carries the last ``H = delay steps`` snapshots of the moving
fields, oldest first (spec 5.13), so :meth:`WorldState.delayed` is a pure function of the state.
The history is a tuple of arrays that are never written to: a step appends one snapshot and drops
one, copying no array.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import InitVar, dataclass

import numpy as np

from .formation import slot_positions

#: The moving fields a delay snapshot holds.
HISTORY_FIELDS = ("uav_pos", "uav_psi", "uav_gamma", "psi_rate", "gamma_rate", "obs_pos")


@functools.cache
def _shapes(b: int, n: int, k: int) -> dict[str, tuple]:
    """The shape of every array field of a WorldState of B envs, N UAVs and K obstacles."""
    return {"t": (b,), "uav_pos": (b, n, 3), "uav_psi": (b, n), "uav_gamma": (b, n),
            "uav_speed": (b, n), "psi_rate": (b, n), "gamma_rate": (b, n), "obs_pos": (b, k, 3),
            "obs_vel": (b, k, 3), "obs_mask": (b, k), "goal": (b, 3), "slots": (b, n, 3),
            "uav_goal": (b, n, 3), "alive": (b, n)}


_FIELDS = tuple(_shapes(0, 0, 0))


@functools.cache
def _expected(b: int, n: int, k: int) -> tuple:
    return tuple(_shapes(b, n, k).values())


@dataclass(frozen=True)
class WorldState:
    """Batched world state. Shapes: B envs, N UAVs, K obstacle slots.

    Attributes:
        t: (B,) int, steps since reset.
        uav_pos: (B, N, 3) [m]; uav_psi, uav_gamma: (B, N) heading, flight-path angle [rad];
        uav_speed: (B, N) [m/s]; psi_rate, gamma_rate: (B, N) realised rates of the last step.
        obs_pos, obs_vel: (B, K, 3) [m], [m/s]; obs_mask: (B, K) bool, real obstacle slots.
        goal: (B, 3) formation goal point [m]; slots: (B, N, 3) formation slot offsets (forward,
            left, up); uav_goal: (B, N, 3) each UAV's own goal point (its slot at the goal).
        alive: (B, N) bool, UAVs still flying (a UAV that left the episode is frozen in place and
            ignored by separations and the expert).
        history: tuple of H dicts {field: array} for HISTORY_FIELDS, the states of steps
            t-H .. t-1, oldest first.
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
    history: tuple = ()
    validate: InitVar[bool] = True

    def __post_init__(self, validate):
        if not validate:
            return
        if np.ndim(self.uav_psi) != 2 or np.ndim(self.obs_mask) != 2:
            raise ValueError("WorldState.uav_psi and WorldState.obs_mask must be 2-D (B, N) and (B, K), "
                             f"got shapes {np.shape(self.uav_psi)} and {np.shape(self.obs_mask)}")
        b, n = np.shape(self.uav_psi)
        k = np.shape(self.obs_mask)[1]
        shapes = _shapes(b, n, k)
        for name, shape in shapes.items():
            _check_array(f"WorldState.{name}", getattr(self, name), shape, name)
        for i, snap in enumerate(self.history):
            if set(snap) != set(HISTORY_FIELDS):
                raise ValueError(f"WorldState.history[{i}] must hold exactly {HISTORY_FIELDS}")
            for name in HISTORY_FIELDS:
                _check_array(f"WorldState.history[{i}].{name}", snap[name], shapes[name], name)
        if (self.uav_speed <= 0).any():
            raise ValueError("WorldState.uav_speed must be > 0 m/s")

    def check_shapes(self):
        """Raise ValueError unless every array has the shape that ``uav_psi`` (B, N) and
        ``obs_mask`` (B, K) imply (the compiled passes index them without bounds checks; a state
        built by :meth:`evolve` is not validated). About a microsecond."""
        d = self.__dict__
        try:
            (b, n), (_, k) = d["uav_psi"].shape, d["obs_mask"].shape
            if tuple([d[name].shape for name in _FIELDS]) == _expected(b, n, k):
                return
        except (AttributeError, ValueError):
            raise ValueError("WorldState.uav_psi and obs_mask must be 2-D arrays (B, N) and (B, K)") from None
        for name, shape in _shapes(b, n, k).items():
            if np.shape(d[name]) != shape:
                raise ValueError(f"WorldState.{name} must have shape {shape}, got {np.shape(d[name])}")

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
        return len(self.history)

    def evolve(self, **changes) -> WorldState:
        """Copy with the fields ``changes`` replaced, not validated: for per-step updates built
        from valid arrays (``dataclasses.replace(..., validate=False)`` at a fraction of its cost,
        which matters at B = 1)."""
        if not changes.keys() <= self.__dict__.keys():
            raise TypeError(f"WorldState has no field(s) {sorted(set(changes) - set(self.__dict__))}")
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        new.__dict__.update(changes)
        return new

    def snapshot(self) -> dict:
        """The moving fields of this state, as a history entry."""
        return {f: getattr(self, f) for f in HISTORY_FIELDS}

    def delayed(self) -> WorldState:
        """The snapshot the guidance sees: the state ``H`` steps ago (spec 5.13).

        Before ``H`` steps have passed it is the initial state. With H = 0 it is ``self``.
        Obstacle velocities, speeds, masks, goals, slots and alive flags are taken as they are now.
        """
        h = self.delay_steps
        if h == 0:
            return self
        return self.evolve(t=np.maximum(self.t - h, 0), **self.history[0], history=())

    def with_history(self, h: int) -> WorldState:
        """Copy with a delay buffer of ``h`` steps, every slot holding this state."""
        if not (isinstance(h, (int, np.integer)) and h >= 0):
            raise ValueError(f"delay_steps must be an integer >= 0, got {h!r}")
        return dataclasses.replace(self, history=(self.snapshot(),) * h)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array of the state by name, history entries as ``history[i].field``."""
        out = {name: getattr(self, name) for name in _shapes(0, 0, 0)}
        for i, snap in enumerate(self.history):
            out.update({f"history[{i}].{f}": a for f, a in snap.items()})
        return out

    def take(self, rows) -> WorldState:
        """The envs ``rows`` (an index array or slice) as a state of their own."""
        fields = {name: getattr(self, name)[rows] for name in _shapes(0, 0, 0)}
        history = tuple({f: a[rows] for f, a in snap.items()} for snap in self.history)
        return self.evolve(**fields, history=history)

    def put(self, rows, other: WorldState) -> WorldState:
        """A new state with the envs ``rows`` replaced by ``other`` (same N, K and delay)."""
        if (other.n_uavs, other.n_obstacles, other.delay_steps) != (self.n_uavs, self.n_obstacles,
                                                                    self.delay_steps):
            raise ValueError("WorldState.put: (N, K, delay steps) differ: "
                             f"{(other.n_uavs, other.n_obstacles, other.delay_steps)} vs "
                             f"{(self.n_uavs, self.n_obstacles, self.delay_steps)}")

        def put(a, b):
            a = a.copy()
            a[rows] = b
            return a

        fields = {name: put(getattr(self, name), getattr(other, name)) for name in _shapes(0, 0, 0)}
        history = tuple({f: put(a, o[f]) for f, a in snap.items()}
                        for snap, o in zip(self.history, other.history, strict=True))
        return self.evolve(**fields, history=history)


def _check_array(label, a, shape, name):
    if np.shape(a) != shape:
        raise ValueError(f"{label} must have shape {shape}, got {np.shape(a)}")
    a = np.asarray(a)
    if name in ("obs_mask", "alive"):
        if a.dtype != bool:
            raise ValueError(f"{label} must be a bool array, got dtype {a.dtype}")
    elif name == "t":
        if not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"{label} must be an integer array, got dtype {a.dtype}")
    elif not np.isfinite(a).all():
        raise ValueError(f"{label} must be finite (no NaN or inf)")


def initial_state(uav_pos, uav_psi, uav_gamma, uav_speed, obs_pos, obs_vel, obs_mask, goal, slots,
                  delay_steps: int = 0, uav_goal=None, alive=None) -> WorldState:
    """Build and validate a WorldState at t = 0 from batched arrays (shapes as in WorldState).

    ``uav_goal`` defaults to each UAV's slot around the goal, in the leader's initial heading
    frame; ``alive`` to all True.
    """
    def f(a):
        return np.array(a, dtype=float)  # copies: the state owns its arrays

    uav_psi = f(uav_psi)
    obs_mask = np.array(obs_mask, dtype=bool)
    if uav_psi.ndim != 2 or obs_mask.ndim != 2:
        raise ValueError("WorldState.uav_psi and WorldState.obs_mask must be 2-D (B, N) and (B, K), "
                         f"got shapes {uav_psi.shape} and {obs_mask.shape}")
    b, n = uav_psi.shape
    goal, slots = f(goal), f(slots)
    for name, a, shape in (("goal", goal, (b, 3)), ("slots", slots, (b, n, 3))):
        if a.shape != shape:
            raise ValueError(f"WorldState.{name} must have shape {shape}, got {a.shape}")
    if uav_goal is None:
        uav_goal = slot_positions(goal, uav_psi[:, 0], slots)
    zeros = np.zeros((b, n))
    state = WorldState(
        t=np.zeros(b, dtype=np.int64), uav_pos=f(uav_pos), uav_psi=uav_psi, uav_gamma=f(uav_gamma),
        uav_speed=f(uav_speed), psi_rate=zeros, gamma_rate=zeros.copy(), obs_pos=f(obs_pos),
        obs_vel=f(obs_vel), obs_mask=obs_mask, goal=goal, slots=slots, uav_goal=f(uav_goal),
        alive=np.ones((b, n), bool) if alive is None else np.array(alive, dtype=bool))
    return state.with_history(delay_steps) if delay_steps else state
