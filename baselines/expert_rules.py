"""The expert's stateless rules over the world state: turn directions, the reachable escape's manoeuvre
(spec 9), the ordered split, friendly conflicts (spec 9.1) and the nominal course's re-entry test.

Each is a pure function of batched arrays; :class:`~baselines.expert.CollisionConeExpert` calls them.
"""

from __future__ import annotations

import numpy as np

from uav_formation_env.dynamics import velocity
from uav_formation_env.geometry import EPS, norm
from uav_formation_env.reachability import best_separation, manoeuvres
from uav_formation_env.state import WorldState

from .expert_memory import LEFT_UP


def turn_direction(delta, side) -> np.ndarray:
    """Turn direction (+1 left / up, -1 right / down) of steering changes ``delta`` [rad] on ``side``
    (the side's own direction when the change is 0)."""
    return np.where(delta > 0, 1, np.where(delta < 0, -1, np.where(side == LEFT_UP, 1, -1)))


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
    b, n = turn.shape
    ref = np.arctan2(np.where(part, np.sin(psi), 0.0).sum(1), np.where(part, np.cos(psi), 0.0).sum(1))[:, None]
    y = np.where(part, np.cos(ref) * pos[..., 1] - np.sin(ref) * pos[..., 0], -np.inf)     # left of the mean track
    pair = part[:, :, None] & part[:, None, :] & (y[:, :, None] > y[:, None, :])            # i left of j
    cross = (pair & (turn[:, :, None] < 0) & (turn[:, None, :] > 0)).any((1, 2))
    rank = np.argsort(np.argsort(-y, axis=1, kind="stable"), axis=1)                        # 0: leftmost
    cand = np.where(rank[:, None, :] < np.arange(n + 1)[None, :, None], 1, -1)              # (B,C,N)
    changed = part[:, None] & (cand != turn[:, None])
    valid = cross[:, None] & ~(changed & ~can[:, None]).any(-1)
    n_changed = np.where(valid, changed.sum(-1), n + 1)
    s_min = np.where(part[:, None], np.where(changed, s_alt[:, None], s_own[:, None]), np.inf).min(-1)
    score = np.where(n_changed == n_changed.min(-1, keepdims=True), np.clip(s_min, -1e300, 1e300), -np.inf)
    best = np.argmax(score, axis=-1)
    return valid[np.arange(b), best][:, None] & changed[np.arange(b), best]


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
    n = pos.shape[1]
    r = pos[:, None] - pos[:, :, None]                                  # (B,i,j,3): p_j - p_i
    conflict = np.zeros(r.shape[:3], bool)
    for v in (vel,) if vel_cmd is None else (vel, vel_cmd):
        w = v[:, :, None] - v[:, None]                                  # v_i - v_j
        rw = np.sum(r * w, axis=-1)
        t_cpa = rw / np.maximum(np.sum(w * w, axis=-1), EPS)
        conflict |= (rw > 0.0) & (t_cpa < horizon) & (norm(r - w * t_cpa[..., None]) < radius)
    conflict &= alive[:, :, None] & alive[:, None] & ~np.eye(n, dtype=bool)
    m_i, m_j = margin[:, :, None], margin[:, None, :]
    idx = np.arange(n)
    copies = conflict & ((m_i > m_j) | ((m_i == m_j) & (idx[:, None] > idx[None])))
    target = np.argmin(np.where(copies, m_j, np.inf), axis=-1)
    return np.where(copies.any(-1), target, -1)


def reenters(state: WorldState, geo, psi_nom, gam_nom, d_g: float) -> np.ndarray:
    """Whether flying the nominal angles would put w inside each obstacle's cone on ``d_g``.

    Args:
        state: the world state; geo: its :func:`~uav_formation_env.cones.relative_geometry`.
        psi_nom, gam_nom: (B,N) nominal heading and flight-path angle [rad].
        d_g: guidance radius [m].

    Returns:
        (B,N,K) bool: closing and a miss distance below d_g with the nominal velocity.
    """
    w = velocity(state.uav_speed, psi_nom, gam_nom)[:, :, None, :] - state.obs_vel[:, None]
    closing = np.sum(geo.r * w, axis=-1) > 0.0
    miss = norm(np.cross(geo.r, w)) / np.maximum(norm(w), EPS)
    return closing & (miss < d_g)
