"""Robustness perturbations (``PerturbationConfig``): what the policies see, and the failed UAV; the
tracker of what they see (:class:`Tracks`, ``track``: NumPy over envs, slots and axes, not compiled).

The random draws of a decision are a counter-based generator: a splitmix64 hash of (the env's key,
its step count, a stream and an index), so the raw view at a step is a pure function of the state and
the key (the tracked view, ``track``, a function of the env's decisions since its reset). The key is
drawn from the env's generator at reset (``BatchedEnv.reset(seeds=...)``), so an env's draws depend on
its seed only, not on the other envs of the batch, and reading ``world_state`` twice gives the same
noise. Compiled loops over envs, UAVs and obstacles (numba);
every compiled function another one calls lives in this file (numba's cache notices edits only
to the file that defines a function).
"""

from __future__ import annotations

import numba
import numpy as np

from .dynamics import velocity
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


#: The tracker's process noise: white acceleration of an obstacle [m^2/s^3] (an obstacle turning at 2 deg/s at
#: 80 m/s accelerates by 2.8 m/s^2), and a random walk of a UAV position between decisions [m^2/s] (its
#: displacement is integrated from its exact velocities, so this only keeps the gain above zero).
TRACK_Q_OBS, TRACK_Q_UAV = 1.0, 1.0
_VAR_FLOOR = 1e-6   # [m^2], [m^2/s^2]: a measurement std of 0 is read as exact, without a singular gain


class Tracks:
    """A constant-velocity Kalman tracker of what the policies see under sensing noise (``perturb.track``).

    Obstacles: a position and a velocity per slot and axis, fed by the noisy position and velocity at every
    decision (known stds ``noise_pos``, ``noise_vel``; process noise ``TRACK_Q_OBS``); one 2 x 2 covariance per
    slot serves its three axes. UAVs: a position per axis, moved by the trapezoid of the exact velocities between
    two decisions and fed by the noisy (or stale) received position. A track starts at a slot's first
    measurement (a reset, or an obstacle slot that appears: a failed UAV). NumPy over (envs, slots, axes).
    """

    def __init__(self, b: int, n: int, k: int):
        self.obs_x, self.obs_v = np.zeros((b, k, 3)), np.zeros((b, k, 3))
        self.obs_p = np.zeros((b, k, 3))          # covariance (pp, pv, vv) per slot [m^2, m^2/s, m^2/s^2]
        self.obs_on = np.zeros((b, k), bool)      # the slot has a track
        self.uav_x, self.uav_v, self.uav_var = np.zeros((b, n, 3)), np.zeros((b, n, 3)), np.zeros((b, n))
        self.t = np.zeros(b, np.int64)            # step count of the last measurement (of the state it saw)
        self.drawn = np.zeros(b, np.int64)        # the env's own step count then (the noise draw's counter)

    def start(self, rows: np.ndarray, z: WorldState, perturb, drawn: np.ndarray) -> None:
        """Start every track of envs ``rows`` at the measurement ``z`` (the perceived state of all envs, drawn at
        the envs' step counts ``drawn``)."""
        rp, rv = _variances(perturb)
        self.obs_on[rows] = False
        self.uav_x[rows], self.uav_var[rows] = z.uav_pos[rows], rp
        self.uav_v[rows] = _uav_velocity(z, rows)
        self.t[rows], self.drawn[rows] = z.t[rows], drawn[rows]
        self._start_obstacles(z, rp, rv)

    def _start_obstacles(self, z, rp, rv):
        new = z.obs_mask & ~self.obs_on
        self.obs_x = np.where(new[..., None], z.obs_pos, self.obs_x)
        self.obs_v = np.where(new[..., None], z.obs_vel, self.obs_v)
        self.obs_p = np.where(new[..., None], np.array([rp, 0.0, rv]), self.obs_p)
        self.obs_on |= z.obs_mask

    def update(self, z: WorldState, perturb, dt: float, drawn: np.ndarray) -> None:
        """Predict the tracks to the measurement ``z`` (the perceived state of every env, drawn at the envs' step
        counts ``drawn``) and fuse it, in every env with a new draw (an ended env, whose step count stands still,
        is measured again with the same draw: not fused twice; with a delay the first measurements after a reset
        are new draws of the same state, fused with no prediction)."""
        r = np.flatnonzero(drawn != self.drawn)
        if not r.size:
            return
        rp, rv = _variances(perturb)
        d = ((z.t[r] - self.t[r]) * dt)[:, None]                         # (R, 1) [s]
        # UAVs: the exact velocities carry the positions, the measurement corrects them
        v_now = _uav_velocity(z, r)
        x = self.uav_x[r] + 0.5 * (self.uav_v[r] + v_now) * d[..., None]
        var = self.uav_var[r] + TRACK_Q_UAV * d
        gain = var / (var + rp)
        self.uav_x[r] = x + gain[..., None] * (z.uav_pos[r] - x)
        self.uav_var[r], self.uav_v[r] = (1.0 - gain) * var, v_now
        # obstacles: predict at constant velocity, then fuse position and velocity
        q = TRACK_Q_OBS
        pp, pv, vv = np.moveaxis(self.obs_p[r], -1, 0)
        v = self.obs_v[r]
        x = self.obs_x[r] + v * d[..., None]
        pp, pv, vv = pp + 2 * d * pv + d * d * vv + q * d ** 3 / 3, pv + d * vv + q * d * d / 2, vv + q * d
        a, c = pp + rp, vv + rv
        det = a * c - pv * pv
        k11, k12 = (pp * c - pv * pv) / det, (pv * a - pp * pv) / det
        k21, k22 = (pv * c - vv * pv) / det, (vv * a - pv * pv) / det
        yp, yv = z.obs_pos[r] - x, z.obs_vel[r] - v
        m = self.obs_on[r][..., None]
        self.obs_x[r] = np.where(m, x + k11[..., None] * yp + k12[..., None] * yv, self.obs_x[r])
        self.obs_v[r] = np.where(m, v + k21[..., None] * yp + k22[..., None] * yv, v)
        p_new = np.stack([(1 - k11) * pp - k12 * pv, (1 - k11) * pv - k12 * vv, (1 - k22) * vv - k21 * pv], -1)
        self.obs_p[r] = np.where(m, p_new, self.obs_p[r])
        self.t[r], self.drawn[r] = z.t[r], drawn[r]
        self._start_obstacles(z, rp, rv)

    def view(self, seen: WorldState) -> WorldState:
        """``seen`` with the tracked UAV positions and obstacle positions and velocities (real slots)."""
        m = (seen.obs_mask & self.obs_on)[..., None]
        return seen.evolve(uav_pos=self.uav_x.copy(), obs_pos=np.where(m, self.obs_x, seen.obs_pos),
                           obs_vel=np.where(m, self.obs_v, seen.obs_vel))


def _uav_velocity(z: WorldState, rows) -> np.ndarray:
    """(R, N, 3) the velocities of envs ``rows``' UAVs, 0 where one is not alive (the core holds it in place)."""
    v = velocity(z.uav_speed[rows], z.uav_psi[rows], z.uav_gamma[rows])
    return np.where(z.alive[rows][..., None], v, 0.0)


def _variances(perturb):
    return max(perturb.noise_pos ** 2, _VAR_FLOOR), max(perturb.noise_vel ** 2, _VAR_FLOOR)
