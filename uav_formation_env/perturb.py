"""Robustness perturbations (``PerturbationConfig``): what the policies see, and the failed UAV.

The random draws of a decision are a counter-based generator: a splitmix64 hash of (the env's key,
its step count, a stream and an index), so the view at a step is a pure function of the state and
the key. The key is drawn from the env's generator at reset (``BatchedEnv.reset(seeds=...)``), so
an env's draws depend on its seed only, not on the other envs of the batch, and reading
``world_state`` twice gives the same noise. Compiled loops over envs, UAVs and obstacles (numba);
every compiled function another one calls lives in this file (numba's cache notices edits only
to the file that defines a function).
"""

from __future__ import annotations

import numba
import numpy as np

from .state import WorldState

#: Streams of the counter-based draws (one per use, so no two uses share a number).
STREAM_OBS_POS, STREAM_OBS_VEL, STREAM_UAV_POS, STREAM_STALE = 1, 2, 3, 4


@numba.njit(cache=True)
def _mix(x):
    """splitmix64's finaliser on a uint64 (a bijection that scatters every input bit)."""
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@numba.njit(cache=True)
def _uniform(key, t, stream, j):
    """A uniform in (0, 1) for (key, step t, stream, index j): 53 bits of the hash, offset by half a step."""
    h = _mix(key ^ _mix(np.uint64(t) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(stream)))
    h = _mix(h + np.uint64(j))
    return ((h >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)


@numba.njit(cache=True)
def uniforms(key, t, stream, out):
    """Fill out (B, M) with uniforms in (0, 1), row b from (key[b], t[b], stream)."""
    for b in range(out.shape[0]):
        for j in range(out.shape[1]):
            out[b, j] = _uniform(key[b], t[b], stream, j)


@numba.njit(cache=True)
def normals(key, t, stream, out):
    """Fill out (B, M) with standard normals (Box-Muller), row b from (key[b], t[b], stream)."""
    for b in range(out.shape[0]):
        for j in range(out.shape[1]):
            u1, u2 = _uniform(key[b], t[b], stream, 2 * j), _uniform(key[b], t[b], stream, 2 * j + 1)
            out[b, j] = np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


def _noise(key, t, stream, shape) -> np.ndarray:
    out = np.empty((shape[0], int(np.prod(shape[1:]))))
    normals(key, t, stream, out)
    return out.reshape(shape)


def perceive(seen: WorldState, perturb, key: np.ndarray, t: np.ndarray, rx_pos: np.ndarray | None) -> WorldState:
    """What the policies see of ``seen`` (the delayed truth) under ``perturb``.

    Args:
        seen: the observed state (``FormationSim.observed``).
        perturb: the ``PerturbationConfig``.
        key: (B,) uint64 per-env keys; t: (B,) the true step counts (the draws' counter).
        rx_pos: (B, N, 3) the UAV positions last received (stale ones kept), or None without comm loss.

    Returns:
        ``seen`` with UAV positions as received plus N(0, noise_pos^2) per axis [m], and obstacle
        positions and velocities plus N(0, noise_pos^2) [m] and N(0, noise_vel^2) [m/s] (real
        obstacle slots only). Headings, flight-path angles and speeds are exact: each UAV's own
        attitude loop reads its own sensors, and the command is anchored at them.
    """
    uav_pos = seen.uav_pos if rx_pos is None else rx_pos
    obs_pos, obs_vel = seen.obs_pos, seen.obs_vel
    mask = seen.obs_mask[..., None]
    if perturb.noise_pos > 0:
        uav_pos = uav_pos + perturb.noise_pos * _noise(key, t, STREAM_UAV_POS, uav_pos.shape)
        obs_pos = obs_pos + np.where(mask, perturb.noise_pos * _noise(key, t, STREAM_OBS_POS, obs_pos.shape), 0.0)
    if perturb.noise_vel > 0:
        obs_vel = obs_vel + np.where(mask, perturb.noise_vel * _noise(key, t, STREAM_OBS_VEL, obs_vel.shape), 0.0)
    return seen.evolve(uav_pos=uav_pos, obs_pos=obs_pos, obs_vel=obs_vel)


def receive(rx_pos: np.ndarray, fresh_pos: np.ndarray, p: float, key: np.ndarray, t: np.ndarray) -> np.ndarray:
    """UAV positions received at a decision: each (env, UAV) keeps its last received value with
    probability ``p`` (a lost message), else gets ``fresh_pos``. rx_pos, fresh_pos: (B, N, 3) [m]."""
    u = np.empty(rx_pos.shape[:2])
    uniforms(key, t, STREAM_STALE, u)
    return np.where((u < p)[..., None], rx_pos, fresh_pos)
