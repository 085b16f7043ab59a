"""Ego-centric observations with named slices (ObsLayout) and ``observe``.

Vectors are expressed in each UAV's heading frame (forward, left, up): rotated by -psi about z.
Positions are divided by d_RG, velocities by the UAV speed; every entry is clipped to [-1, 1],
the declared Box, so an observation is always inside its space. Obstacles are the k nearest
*detected* ones (within d_RG of any UAV of the formation, Assumption 2), nearest first; other UAVs
are the nearest alive ones. Empty slots are zeros with their ``valid`` flag 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import EnvConfig
from .formation import slot_positions
from .state import WorldState

#: Rows of the README observation table: (block, entries per item, description).
_BLOCKS = {
    "own": ("gamma / gamma_max, speed / v_ref, psi_rate / r_lim, gamma_rate / q_lim", 4),
    "goal": ("unit vector to the own goal (forward, left, up), distance / (10 d_RG)", 4),
    "slot": ("offset to the own formation slot (forward, left, up) / d_RG, is_leader", 4),
    "obstacle": ("relative position / d_RG (3), relative velocity / v_ref (3), distance / d_RG, valid", 8),
    "cone": ("phi_s_H / pi, beta_H / (pi/2), CPA / d_RG, S_H / d_RG, S_V / d_RG (0 where undefined)", 5),
    "other": ("relative position / d_RG (3), relative velocity / v_ref (3), distance / d_RG, valid", 8),
}


@dataclass(frozen=True)
class ObsLayout:
    """Where each named block sits in the flat observation vector.

    ``layout["obstacle", 2]`` is the slice of the third observed obstacle; ``layout["goal"]`` the
    goal block. Read observations by name, never by literal index.
    """

    k_obstacles: int
    n_others: int
    cone_features: bool

    @classmethod
    def from_config(cls, config: EnvConfig) -> ObsLayout:
        o = config.obs
        return cls(o.k_obstacles, o.n_others, o.cone_features)

    @property
    def blocks(self) -> list[tuple[str, int, int]]:
        """(name, count, width) in order."""
        out = [("own", 1, 4), ("goal", 1, 4), ("slot", 1, 4), ("obstacle", self.k_obstacles, 8)]
        if self.cone_features:
            out.append(("cone", self.k_obstacles, 5))
        out.append(("other", self.n_others, 8))
        return out

    @property
    def size(self) -> int:
        return sum(c * w for _, c, w in self.blocks)

    def __getitem__(self, key) -> slice:
        name, item = (key, None) if isinstance(key, str) else key
        start = 0
        for block, count, width in self.blocks:
            if block == name:
                if item is None:
                    return slice(start, start + count * width)
                if not 0 <= item < count:
                    raise IndexError(f"ObsLayout: {name} item {item} outside [0, {count})")
                return slice(start + item * width, start + (item + 1) * width)
            start += count * width
        raise KeyError(f"ObsLayout has no block {name!r}; blocks: {[b for b, _, _ in self.blocks]}")

    def table(self) -> str:
        """Markdown table of the layout (the README's observation table is made by this)."""
        rows = ["| indices | block | items x width | entries |", "|---|---|---|---|"]
        for name, count, width in self.blocks:
            s = self[name]
            rows.append(f"| {s.start}-{s.stop - 1} | `{name}` | {count} x {width} | {_BLOCKS[name][0]} |")
        return "\n".join(rows)


def _body(v, c, s):
    """World vectors (..., 3) into the heading frame given cos/sin of psi (broadcastable)."""
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1], v[..., 2]], -1)


def observe(state: WorldState, config: EnvConfig, layout: ObsLayout, cone=None) -> np.ndarray:
    """Observation of every UAV, (B, N, layout.size) float32 in [-1, 1].

    Args:
        state: the state the policy sees (the delayed snapshot with a command delay).
        config: the env config (scales, limits, d_RG).
        layout: the ObsLayout.
        cone: optional :class:`uav_formation_env.cones.ConeAnalysis` of ``state`` (required when
            ``layout.cone_features``).
    """
    d, sen = config.dynamics, config.sensor
    b, n = state.uav_psi.shape
    rows = np.arange(b)
    d_rg, v_ref = sen.d_rg, d.speed
    c, s = np.cos(state.uav_psi), np.sin(state.uav_psi)
    cb, sb = c[..., None], s[..., None]
    out = np.zeros((b, n, layout.size))
    alive = state.alive
    out[..., layout["own"]] = np.stack([state.uav_gamma / d.gamma_max, state.uav_speed / v_ref,
                                        state.psi_rate / d.r_lim, state.gamma_rate / d.q_lim], -1)
    to_goal = _body(state.uav_goal - state.uav_pos, c, s)
    dist_goal = np.linalg.norm(to_goal, axis=-1, keepdims=True)
    out[..., layout["goal"]] = np.concatenate([to_goal / np.maximum(dist_goal, 1e-9),
                                               dist_goal / (10 * d_rg)], -1)
    lead = np.argmax(alive, axis=1)
    slots = slot_positions(state.uav_pos[rows, lead], state.uav_psi[rows, lead],
                           state.slots - state.slots[rows, lead][:, None])
    out[..., layout["slot"]] = np.concatenate(
        [_body(slots - state.uav_pos, c, s) / d_rg, (np.arange(n) == lead[:, None])[..., None]], -1)
    vel = np.stack([state.uav_speed * np.cos(state.uav_gamma) * c,
                    state.uav_speed * np.cos(state.uav_gamma) * s,
                    state.uav_speed * np.sin(state.uav_gamma)], -1)

    def items(rel_pos, rel_vel, valid, count, extra=None):
        """Nearest ``count`` valid items per UAV: (B, N, count, 8) and the chosen indices."""
        dist = np.linalg.norm(rel_pos, axis=-1)
        key = np.where(valid, dist, np.inf)
        order = np.argsort(key, axis=-1, kind="stable")[..., :count]
        take = lambda a: np.take_along_axis(a, order[..., None] if a.ndim == 4 else order, 2)  # noqa: E731
        ok = np.isfinite(take(key))
        feats = np.concatenate([_body(take(rel_pos), cb, sb) / d_rg, _body(take(rel_vel), cb, sb) / v_ref,
                                (take(dist) / d_rg)[..., None], ok[..., None]], -1)
        return np.where(ok[..., None], feats, 0.0), order, ok

    k_obs = layout.k_obstacles
    if k_obs and state.n_obstacles:
        rel = state.obs_pos[:, None] - state.uav_pos[:, :, None]          # (B,N,K,3)
        relv = state.obs_vel[:, None] - vel[:, :, None]
        detected = ((np.linalg.norm(rel, axis=-1) < d_rg) & alive[:, :, None]).any(1, keepdims=True)
        valid = detected & state.obs_mask[:, None, :]
        feats, order, ok = items(rel, relv, valid, min(k_obs, state.n_obstacles))
        m = feats.shape[2]
        out[..., layout["obstacle"]][..., : m * 8] = feats.reshape(b, n, m * 8)
        if layout.cone_features:
            if cone is None:
                raise ValueError("observe: cone features need the ConeAnalysis of the state (cone=)")
            pick = lambda a: np.take_along_axis(a, order, 2)  # noqa: E731
            cf = np.stack([pick(cone.phi_s[0]) / np.pi, pick(cone.beta[0]) / (np.pi / 2),
                           pick(cone.d_p[0] * np.sin(cone.aphi[0])) / d_rg,
                           np.nan_to_num(pick(cone.s_paper[0]) / d_rg),
                           np.nan_to_num(pick(cone.s_paper[1]) / d_rg)], -1)
            out[..., layout["cone"]][..., : m * 5] = np.where(ok[..., None], cf, 0.0).reshape(b, n, m * 5)
    if layout.n_others and n > 1:
        rel = state.uav_pos[:, None] - state.uav_pos[:, :, None]          # (B,N,N,3) j rel. to i
        relv = vel[:, None] - vel[:, :, None]
        valid = alive[:, None, :] & ~np.eye(n, dtype=bool)[None]
        feats, _, _ = items(rel, relv, valid, min(layout.n_others, n))
        m = feats.shape[2]
        out[..., layout["other"]][..., : m * 8] = feats.reshape(b, n, m * 8)
    out = np.where(alive[..., None], out, 0.0)
    return np.clip(out, -1.0, 1.0).astype(np.float32)
