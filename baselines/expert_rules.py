"""The expert's stateless rules over the world state: turn directions, the reachable escape's manoeuvre
(spec 9), the ordered split, the groups (spec 5.10), friendly conflicts (spec 9.1) and the nominal course's
re-entry test.

Each is a pure function of batched arrays; :class:`~baselines.expert.CollisionConeExpert` calls them.
``turn_direction``, ``ordered_turns``, ``groups``, ``friendly_conflicts`` and ``reenters`` run as compiled loops
over envs, UAVs and obstacles, defined (their equations written once, in scalar numba functions) in
:mod:`baselines.expert_kernels`, whose passes call them too. Their 3-vector norms sum x, y, z in order, where
NumPy's einsum sums in an order that depends on the array's shape: the miss distances can differ from the NumPy
version's in the last bit (tests/test_compiled_expert.py holds the decisions to the NumPy version's).
"""

from __future__ import annotations

import numpy as np

from uav_formation_env.dynamics import velocity
from uav_formation_env.geometry import EPS
from uav_formation_env.reachability import best_separation, manoeuvres
from uav_formation_env.state import WorldState

from .expert_kernels import _friendly_conflicts, _groups, _ordered_turns, _reenters, turn_direction  # noqa: F401 (public API)


def best_manoeuvre(state: WorldState, rows, obstacles, dynamics, horizon: float) -> np.ndarray:
    """Setpoints of the avoidability label's best manoeuvre for the UAVs of ``rows`` (spec 9).

    Each selected UAV flies every manoeuvre of :func:`~uav_formation_env.reachability.manoeuvres`
    (:func:`~uav_formation_env.reachability.best_separation`, forward simulation at 0.5 s) against
    its own obstacles; the one with the largest minimum distance wins.

    Args:
        state: the world state; rows: (B,N) bool, the UAVs to plan for.
        obstacles: (B,N,K) or (B,1,K) bool, the obstacles each UAV must keep clear of (its detected ones).
        dynamics: DynamicsConfig; horizon: look-ahead [s].

    Returns:
        (R,2) Eq. (4) setpoints (heading, flight-path angle) [rad] of the R selected UAVs, in
        ``np.nonzero(rows)`` order.
    """
    bi, ni = np.nonzero(rows)
    mask = np.broadcast_to(obstacles, rows.shape + obstacles.shape[-1:])[bi, ni]          # (R,K)
    one = lambda a: a[bi, ni][:, None]                                                    # (R,1,...)
    best = best_separation(one(state.uav_pos), one(state.uav_psi), one(state.uav_gamma), one(state.uav_speed),
                           state.obs_pos[bi], state.obs_vel[bi], mask, dynamics, horizon)[:, 0]   # (R,M)
    man = manoeuvres(dynamics.gamma_max)[np.argmax(best, axis=-1)]
    psi = state.uav_psi[bi, ni] + man[:, 0]
    return np.stack([np.arctan2(np.sin(psi), np.cos(psi)), man[:, 1]], axis=-1)


def ordered_turns(pos, psi, part, turn, can, s_own, s_alt) -> np.ndarray:
    """Which UAVs take their other turn so that no split turns two members into each other.

    In the frame of the participants' mean heading, a split crosses when a UAV turns right while a
    UAV on its right turns left: the two groups' turns close them. Where the chosen turns cross, the
    ordered assignments (every UAV left of a lateral threshold turns left, the others right) are the
    candidates; those that change only UAVs allowed to (``can``) are valid, and the one changing the
    fewest wins (ties: the larger smallest margin S). No valid candidate: nothing changes.

    Args:
        pos: (B,N,3) positions [m]; psi: (B,N) headings [rad].
        part: (B,N) bool, the UAVs whose turn counts (avoiding in the horizontal plane).
        turn: (B,N) int, the chosen turn directions (+1 left, -1 right).
        can: (B,N) bool, the UAVs that may take their other turn (a side of theirs turns the other way
            with enough margin, and some UAV of their env chooses its side now).
        s_own, s_alt: (B,N) margins S_dec of the chosen and the other turn [m].

    Returns:
        (B,N) bool: the UAVs to flip.
    """
    flip = np.zeros(np.shape(turn), bool)
    _ordered_turns(tuple(np.ascontiguousarray(x, dtype) for x, dtype in (
        (pos, float), (psi, float), (part, bool), (turn, np.int64), (can, bool), (s_own, float), (s_alt, float))),
        flip)
    return flip


def friendly_conflicts(pos, vel, alive, margin, radius: float, horizon: float, vel_cmd=None) -> np.ndarray:
    """The UAV each UAV copies to resolve a friendly conflict (spec 9.1), or -1.

    A pair (i, j) is in conflict when it is closing and, at the current velocities (or, with
    ``vel_cmd``, also at the commanded ones), its closest approach is nearer than ``radius`` within
    ``horizon`` s. Copying the other's command (as Eq. 44 does) makes the two velocities equal, so
    the distance stops shrinking. Of each pair, the UAV with the larger obstacle margin (S_dec of its
    decision, 1e300 when not avoiding; ties: the higher index) copies; with several conflicts it
    copies the one with the smallest margin.

    Args:
        pos, vel: (B,N,3) positions [m] and velocities [m/s]; alive: (B,N) bool.
        margin: (B,N) each UAV's obstacle margin [m], finite (1e300 when it is not avoiding).
        radius: conflict miss distance [m]; horizon: conflict look-ahead [s].
        vel_cmd: optional (B,N,3) velocities of the UAVs' own commands [m/s] (before any copy).

    Returns:
        (B,N) int: the index of the UAV to copy, -1 for none.
    """
    vels = (vel,) if vel_cmd is None else (vel, vel_cmd)
    vels = np.stack([np.broadcast_to(np.asarray(v, dtype=float), pos.shape) for v in vels])
    out = np.empty(pos.shape[:2], np.int64)
    _friendly_conflicts(np.asarray(pos, dtype=float), vels, np.asarray(alive, dtype=bool),
                        np.asarray(margin, dtype=float), (float(radius), float(horizon), EPS), out)
    return out


def reenters(state: WorldState, geo, psi_nom, gam_nom, d_g: float) -> np.ndarray:
    """Whether flying the nominal angles would put w inside each obstacle's cone on ``d_g``.

    Args:
        state: the world state; geo: its :func:`~uav_formation_env.cones.relative_geometry`.
        psi_nom, gam_nom: (B,N) nominal heading and flight-path angle [rad].
        d_g: guidance radius [m].

    Returns:
        (B,N,K) bool: closing and a miss distance below d_g with the nominal velocity.
    """
    out = np.empty(geo.r.shape[:3], bool)
    _reenters(geo.r, velocity(state.uav_speed, psi_nom, gam_nom), np.asarray(state.obs_vel, dtype=float),
              (float(d_g), EPS), out)
    return out


def groups(episode, event, plane, turn, lead0, group, main, split):
    """Spec 5.10 grouping at events by (plane, turn) key, splitting (Remark 3.3, Eq. 39-43) and the dissolution
    of groups without avoiding members.

    Args:
        episode, event: (B,N) bool, avoiding some obstacle / some obstacle newly latched.
        plane: (B,N) plane codes (H, V, BOTH; IDLE when not avoiding); turn: (2P,B,N) turn directions.
        lead0: (B,) the formation leader (the main group is its key when it avoids).
        group, main, split: the remembered (B,N) group keys (0: none), (B,) main keys, (B,N) split flags.

    Returns:
        (group, main, split) after this decision, new arrays of the same shapes (int64, int64, bool).
    """
    return _groups(*(np.ascontiguousarray(x, dtype) for x, dtype in (
        (episode, np.bool_), (event, np.bool_), (plane, np.int64), (turn, np.int64), (lead0, np.int64),
        (group, np.int64), (main, np.int64), (split, np.bool_))))
