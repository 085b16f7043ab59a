"""Point-mass UAV dynamics, Eq. (3)-(6), first-order attitude loop Eq. (4) and guidance Eq. (23).

Pure, batched over any leading axes. Angles in rad, rates in rad/s, distances in m.

The physics is compiled (numba) and written once: scalar functions, with the array API
(``wrap_angle``, ``heading_rate``, ``flight_path_rate``, ``velocity``, ``euler_step``, and the
search model's ``coarse_step``) built on them and the core's one-pass :func:`physics_step`
calling them. The step takes its data as NamedTuples of arrays (:class:`UavArrays`,
:class:`ObstacleArrays`, :class:`StepParams`, :class:`StepOutput`), not as a list of arguments.
``BatchedEnv.step`` flies a decision's substeps and the episode rules after each in one compiled
pass, :func:`decision_substeps`, so the rules' kernel and the arrays it reads (:class:`RuleTotals`,
:class:`StepArrays`, :class:`DecisionArrays`, :class:`RuleParams`) are defined here too.
Every compiled function that another one calls lives in this file: numba's on-disk cache only
notices edits to the file that defines a function, so a callee in another file could run stale.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np


@numba.vectorize(["float64(float64)"], cache=True)
def wrap_angle(a):
    """Wrap angles to [-pi, pi) (spec section 4), the value of ``(a + pi) mod 2pi - pi``.

    A compiled NumPy ufunc (any shape; a scalar gives a float64), so the compiled step calls the
    same function. Computed by rounding, which is several times faster than a floating-point mod.
    """
    w = a - (2.0 * np.pi) * np.rint(a / (2.0 * np.pi))
    return w - 2.0 * np.pi if w >= np.pi else w


@numba.njit(cache=True)
def _velocity(speed, psi, gamma):
    """Eq. (3) with Eq. (5)-(6) for one UAV: (v_x, v_y, v_z) = (v_H cos psi, v_H sin psi, v sin gamma),
    v_H = v cos gamma."""
    v_h = speed * np.cos(gamma)
    return v_h * np.cos(psi), v_h * np.sin(psi), speed * np.sin(gamma)


@numba.njit(cache=True)
def _velocities(speed, psi, gamma, out):
    for j in range(speed.size):
        out[j, 0], out[j, 1], out[j, 2] = _velocity(speed[j], psi[j], gamma[j])


def velocity(speed, psi, gamma):
    """Inertial velocity, Eq. (3), with Eq. (5)-(6): v_H = v cos(gamma), v_V = v sin(gamma).

    Args:
        speed, psi, gamma: (...,) ground speed [m/s], heading and flight-path angle [rad]
            (broadcast together).

    Returns:
        (..., 3) velocity [m/s].
    """
    s, p, g = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (speed, psi, gamma)))
    out = np.empty(s.shape + (3,))
    _velocities(s.ravel(), p.ravel(), g.ravel(), out.reshape(-1, 3))
    return out


@numba.vectorize(["float64(float64, float64, float64, float64)"], cache=True)
def heading_rate(u_psi, psi, tau_psi, r_lim):
    """Heading rate of Eq. (4) under the rate limit (spec 5.1), a ufunc [rad/s]:
    ``clip(wrap(u_psi - psi) / tau_psi, +-r_lim)``. The error is wrapped (Eq. 4 is written on raw
    angles)."""
    return np.minimum(np.maximum(wrap_angle(u_psi - psi) / tau_psi, -r_lim), r_lim)


@numba.vectorize(["float64(float64, float64, float64, float64)"], cache=True)
def flight_path_rate(u_gamma, gamma, tau_gamma, q_lim):
    """Flight-path-angle rate of Eq. (4) under the rate limit, a ufunc [rad/s]:
    ``clip((u_gamma - gamma) / tau_gamma, +-q_lim)``."""
    return np.minimum(np.maximum((u_gamma - gamma) / tau_gamma, -q_lim), q_lim)


@numba.njit(cache=True)
def _rate_setpoint(psi, gamma, a_psi, a_gamma, scale):
    """One UAV's rate-mode setpoints (u_psi, u_gamma) [rad] (see :func:`rate_setpoints`)."""
    return wrap_angle(psi + a_psi * scale[0]), gamma + a_gamma * scale[1]


@numba.njit(cache=True)
def _rate_setpoints(psi, gamma, actions, scale, out):
    for b in range(psi.shape[0]):
        for i in range(psi.shape[1]):
            out[b, i, 0], out[b, i, 1] = _rate_setpoint(psi[b, i], gamma[b, i], actions[b, i, 0], actions[b, i, 1],
                                                        scale)


def rate_setpoints(psi, gamma, actions, scale, out=None):
    """The rate mode's Eq. (4) setpoints (``actions.setpoints_from_actions``), anchored at the attitude:
    ``u = (wrap(psi + a_0 scale_0), gamma + a_1 scale_1)`` [rad], into ``out`` if given.

    Args:
        psi, gamma: (B, N) float64 observed attitude [rad]; actions: (B, N, 2) float64, already clipped
            to [-1, 1]; scale: (2,) float64 setpoint range per unit action [rad]; out: None or (B, N, 2) float64.

    Raises:
        ValueError: arrays of other shapes or not float64.
    """
    b_n = psi.shape
    if len(b_n) != 2 or gamma.shape != b_n or actions.shape != b_n + (2,) or np.shape(scale) != (2,) or any(
            x.dtype != np.float64 for x in (psi, gamma, actions, scale)):
        raise ValueError(f"rate_setpoints: psi, gamma (B, N), actions (B, N, 2) and scale (2,) must be float64, "
                         f"got {psi.shape}, {gamma.shape}, {actions.shape}, {np.shape(scale)}")
    if out is None:
        out = np.empty(b_n + (2,))
    elif out.shape != b_n + (2,) or out.dtype != np.float64:
        raise ValueError(f"rate_setpoints: out must be float64 of shape {b_n + (2,)}, got {out.shape} {out.dtype}")
    _rate_setpoints(psi, gamma, actions, scale, out)
    return out


def attitude_rates(u_psi, u_gamma, psi, gamma, tau_psi, tau_gamma, r_lim, q_lim):
    """Heading and flight-path-angle rates of Eq. (4) under the rate limits (spec 5.1).

    ``psi_dot = clip(wrap(u_psi - psi) / tau_psi, +-r_lim)`` and
    ``gamma_dot = clip((u_gamma - gamma) / tau_gamma, +-q_lim)``. The limits are on the realised
    rates, the ones the envelope of Eq. (27), (31) and (34) assumes.

    Returns:
        (psi_dot, gamma_dot), each (...,) [rad/s].
    """
    return heading_rate(u_psi, psi, tau_psi, r_lim), flight_path_rate(u_gamma, gamma, tau_gamma, q_lim)


@numba.njit(cache=True)
def _climb(gamma, gamma_dot, dt, gamma_max):
    """The flight-path angle after ``dt`` at rate ``gamma_dot``, clipped to [-gamma_max, gamma_max] [rad]."""
    return np.minimum(np.maximum(gamma + gamma_dot * dt, -gamma_max), gamma_max)


@numba.njit(cache=True)
def _euler_at(pos, vel, psi, gamma, psi_dot, gamma_dot, dt, gamma_max):
    """:func:`_euler` given the Eq. (3) velocity ``vel`` = :func:`_velocity` of (speed, psi, gamma)."""
    new_gamma = _climb(gamma, gamma_dot, dt, gamma_max)
    return (pos[0] + vel[0] * dt, pos[1] + vel[1] * dt, pos[2] + vel[2] * dt, wrap_angle(psi + psi_dot * dt),
            new_gamma, (new_gamma - gamma) / dt)


@numba.njit(cache=True)
def _euler(pos, psi, gamma, speed, psi_dot, gamma_dot, dt, gamma_max):
    """One UAV's explicit Euler step of Eq. (3)-(4) from ``pos`` = (x, y, z); see :func:`euler_step`."""
    return _euler_at(pos, _velocity(speed, psi, gamma), psi, gamma, psi_dot, gamma_dot, dt, gamma_max)


@numba.njit(cache=True)
def _euler_steps(pos, motion, out):
    """``out[j]`` (x, y, z, psi, gamma, gamma rate) after :func:`_euler` of UAV j: pos (M, 3), motion (M, 7) =
    (psi, gamma, speed, psi_dot, gamma_dot, dt, gamma_max)."""
    for j in range(pos.shape[0]):
        m = motion[j]
        out[j, 0], out[j, 1], out[j, 2], out[j, 3], out[j, 4], out[j, 5] = _euler(
            (pos[j, 0], pos[j, 1], pos[j, 2]), m[0], m[1], m[2], m[3], m[4], m[5], m[6])


def euler_step(pos, psi, gamma, speed, psi_dot, gamma_dot, dt, gamma_max):
    """One explicit Euler step of Eq. (3)-(4) with the flight-path-angle limit.

    Args:
        pos: (..., 3) position [m]; psi, gamma, speed, psi_dot, gamma_dot: (...,); dt [s] and
            gamma_max [rad] (all broadcast together).

    Returns:
        (pos, psi, gamma, gamma_dot): new position (..., 3), heading wrapped to [-pi, pi),
        gamma clipped to [-gamma_max, gamma_max], and the realised gamma rate after that clip.
    """
    pos = np.asarray(pos, dtype=float)
    if pos.ndim == 0 or pos.shape[-1] != 3:
        raise ValueError(f"euler_step: pos must have shape (..., 3), got {pos.shape}")
    scalars = [np.asarray(x, dtype=float) for x in (psi, gamma, speed, psi_dot, gamma_dot, dt, gamma_max)]
    shape = np.broadcast_shapes(pos.shape[:-1], *(x.shape for x in scalars))
    motion = np.stack([np.broadcast_to(x, shape).ravel() for x in scalars], -1)
    out = np.empty((motion.shape[0], 6))
    _euler_steps(np.broadcast_to(pos, shape + (3,)).reshape(-1, 3), motion, out)
    out = out.reshape(shape + (6,))
    return out[..., :3], out[..., 3], out[..., 4], out[..., 5]


@numba.njit(cache=True)
def _coarse_steps(pos, psi, gamma, speed, u_psi, u_gamma, moving, params):
    """:func:`coarse_step` on flat arrays: pos (M, 3), the others (M,); params = (dt, r_lim, q_lim, gamma_max)."""
    for j in range(psi.size):
        d_psi, new_gamma, mid_psi, mid_gamma = _coarse_angles(psi[j], gamma[j], u_psi[j], u_gamma[j], params)
        if moving[j]:
            vx, vy, vz = _velocity(speed[j], mid_psi, mid_gamma)
            pos[j, 0], pos[j, 1], pos[j, 2] = _coarse_move(pos[j, 0], pos[j, 1], pos[j, 2], vx, vy, vz, params[0])
        psi[j], gamma[j] = wrap_angle(psi[j] + d_psi), new_gamma


@numba.njit(cache=True)
def _coarse_angles(psi, gamma, u_psi, u_gamma, params):
    """One UAV's Eq. (4) on a coarse step (:func:`coarse_step`): the heading change, the new flight-path angle
    and the mid-step angles (psi, gamma) its Eq. (3) velocity is taken at [rad]."""
    dt, r_lim, q_lim, gamma_max = params
    d_psi = dt * heading_rate(u_psi, psi, dt, r_lim)
    new_gamma = _climb(gamma, flight_path_rate(u_gamma, gamma, dt, q_lim), dt, gamma_max)
    return d_psi, new_gamma, psi + 0.5 * d_psi, 0.5 * (gamma + new_gamma)


@numba.njit(cache=True)
def _coarse_move(x, y, z, vx, vy, vz, dt):
    """The position after a coarse step at velocity (vx, vy, vz) [m]."""
    return x + vx * dt, y + vy * dt, z + vz * dt


@numba.njit(cache=True)
def _memo_velocity(memo, m, i, speed, psi, gamma):
    """:func:`_velocity` of one UAV of one candidate (its speed fixed) remembering its last two inputs and
    values, ``memo[m, i]`` (2, 5) = (psi, gamma, v_x, v_y, v_z) rows (nan: none): a held attitude (or one
    swinging between two) needs no cos / sin (exact: the same inputs)."""
    for e in range(2):
        if psi == memo[m, i, e, 0] and gamma == memo[m, i, e, 1]:
            return memo[m, i, e, 2], memo[m, i, e, 3], memo[m, i, e, 4]
    vx, vy, vz = _velocity(speed, psi, gamma)
    for c in range(5):
        memo[m, i, 1, c] = memo[m, i, 0, c]
    memo[m, i, 0, 0], memo[m, i, 0, 1], memo[m, i, 0, 2], memo[m, i, 0, 3], memo[m, i, 0, 4] = psi, gamma, vx, vy, vz
    return vx, vy, vz


def coarse_step(pos, psi, gamma, speed, setpoints, moving, dt, limits):
    """One coarse step of ``dt`` of Eq. (3)-(4), in place: the search's forward model (baselines/search_model.py).

    Eq. (4) at tau = dt under the rate limits (:func:`heading_rate`, :func:`flight_path_rate`, the
    gamma_max clip of :func:`euler_step`): a step reaches a setpoint within ``r_lim dt`` and
    ``q_lim dt`` and never overshoots it. The position moves ``dt`` along the Eq. (3)
    :func:`velocity` of the mid-step angles, not the start's (Euler's, which on a coarse step lags a
    turn by half a step).

    Args:
        pos: (..., 3) positions [m]; psi, gamma: (...,) angles [rad]: C-contiguous float64, updated
            in place (psi wrapped to [-pi, pi)).
        speed: (...,) or broadcastable [m/s]; setpoints: (u_psi, u_gamma), each (...,) C-contiguous [rad];
        moving: (...,) bool C-contiguous, the UAVs that move (the others only turn);
        dt [s]; limits: (r_lim, q_lim, gamma_max) [rad/s], [rad/s], [rad].

    Raises:
        ValueError: an array of another shape, or not C-contiguous float64 (bool for ``moving``).
    """
    u_psi, u_gamma = setpoints
    shape = psi.shape
    flat = [psi, gamma, u_psi, u_gamma]
    if (pos.shape != shape + (3,) or any(a.shape != shape or a.dtype != np.float64 for a in flat)
            or moving.shape != shape or moving.dtype != np.bool_ or pos.dtype != np.float64
            or not all(a.flags.c_contiguous for a in (pos, *flat, moving))):
        raise ValueError(f"coarse_step: pos (..., 3) and psi, gamma, u_psi, u_gamma, moving (...,) must be "
                         f"C-contiguous float64 (moving bool) of one shape, got pos {pos.shape}, psi {shape}")
    speed = np.ascontiguousarray(np.broadcast_to(np.asarray(speed, dtype=float), shape))
    _coarse_steps(pos.reshape(-1, 3), psi.reshape(-1), gamma.reshape(-1), speed.reshape(-1), u_psi.reshape(-1),
                  u_gamma.reshape(-1), moving.reshape(-1), (float(dt), *(float(x) for x in limits)))


@numba.njit(cache=True)
def _squared(ax, ay, az, bx, by, bz):
    """|a - b|^2, summed in x, y, z order (NumPy's order for these sums)."""
    dx, dy, dz = ax - bx, ay - by, az - bz
    return dx * dx + dy * dy + dz * dz


@numba.njit(cache=True)
def _distance(p, q):
    return np.sqrt(_squared(q[0], q[1], q[2], p[0], p[1], p[2]))


@numba.njit(cache=True)
def separation_distances(uav_pos, obs_pos, alive, obs_mask, d_obs, d_uav):
    """Fill d_obs (B, N, K) and d_uav (B, N, N), the separations of Def. 2.1-2.2 and Eq. (44) [m]:
    UAV-obstacle and UAV-UAV distances, inf for padded obstacles, UAVs not alive and the diagonal."""
    n_env, n = alive.shape
    for b in range(n_env):
        for i in range(n):
            for k in range(obs_pos.shape[1]):
                d_obs[b, i, k] = _distance(uav_pos[b, i], obs_pos[b, k]) if alive[b, i] and obs_mask[b, k] else np.inf
            d_uav[b, i, i] = np.inf
            for j in range(i + 1, n):  # |p_j - p_i| is |p_i - p_j| bit for bit (the differences only change sign)
                d_uav[b, i, j] = d_uav[b, j, i] = _distance(uav_pos[b, i], uav_pos[b, j]) \
                    if alive[b, i] and alive[b, j] else np.inf


class UavArrays(NamedTuple):
    """The UAV arrays a physics step reads (views of a WorldState's, no copies).

    Attributes:
        pos: (B, N, 3) [m]; psi, gamma: (B, N) heading, flight-path angle [rad]; speed: (B, N) [m/s];
        alive: (B, N) bool, the UAVs that fly (the others stay where they are);
        psi_rate, gamma_rate: (B, N) the last step's rates [rad/s] (what a frozen env keeps).
    """

    pos: np.ndarray
    psi: np.ndarray
    gamma: np.ndarray
    speed: np.ndarray
    alive: np.ndarray
    psi_rate: np.ndarray
    gamma_rate: np.ndarray


class ObstacleArrays(NamedTuple):
    """The obstacle arrays a physics step reads.

    Attributes:
        pos, vel: (B, K, 3) [m], [m/s]; mask: (B, K) bool, the real obstacle slots;
        turn: (B, K) turn rates [rad/s], 0 for Assumption 1's constant velocity.
    """

    pos: np.ndarray
    vel: np.ndarray
    mask: np.ndarray
    turn: np.ndarray


class StepParams(NamedTuple):
    """The constants of a physics step (DynamicsConfig's), built once per simulator.

    Attributes:
        tau_psi, tau_gamma: Eq. (4) time constants [s]; r_lim, q_lim: rate limits [rad/s];
        dt: step [s]; gamma_max: flight-path-angle limit [rad].
    """

    tau_psi: float
    tau_gamma: float
    r_lim: float
    q_lim: float
    dt: float
    gamma_max: float


class StepOutput(NamedTuple):
    """The arrays a physics step writes: the new state's moving fields and its separations.

    Attributes:
        pos: (B, N, 3) [m]; psi, gamma, psi_rate, gamma_rate: (B, N) [rad], [rad/s] (rates 0 for
        UAVs not alive); obs_pos, obs_vel: (B, K, 3); d_obs: (B, N, K), d_uav: (B, N, N) [m], see
        :func:`separation_distances`.
    """

    pos: np.ndarray
    psi: np.ndarray
    gamma: np.ndarray
    psi_rate: np.ndarray
    gamma_rate: np.ndarray
    obs_pos: np.ndarray
    obs_vel: np.ndarray
    d_obs: np.ndarray
    d_uav: np.ndarray


class RateAnchor(NamedTuple):
    """What the rate mode's Eq. (4) setpoints of a physics step are made of, in its pass:
    ``u = rate_setpoints(psi, gamma, actions, scale)``.

    Attributes:
        psi, gamma: (B, N) float64 observed attitude [rad]; actions: (B, N, 2) float64, clipped to
        [-1, 1]; scale: (2,) float64 setpoint range per unit action [rad].
    """

    psi: np.ndarray
    gamma: np.ndarray
    actions: np.ndarray
    scale: np.ndarray


#: The anchor of a step whose setpoints are given: empty arrays of the anchor's types (one compiled step)
_NO_ANCHOR = (np.empty((0, 0)), np.empty((0, 0)), np.empty((0, 0, 2)), np.zeros(2))


def physics_step(u, uav: UavArrays, obs: ObstacleArrays, params: StepParams, moving, out: StepOutput,
                 anchor: RateAnchor | None = None) -> None:
    """One physics step of every env into ``out``, and the separations of the new state:
    Eq. (4) rates (:func:`heading_rate`, :func:`flight_path_rate`) and the Euler step of
    Eq. (3)-(4) for the UAVs alive (the others stay where they are, rates 0), and
    constant-velocity obstacles (Assumption 1): the scalar functions of the array API above.

    An obstacle with ``obs.turn != 0`` manoeuvres instead: its horizontal velocity turns by
    ``turn * dt`` (speed and climb rate kept), then it moves with the new velocity. With rate 0
    the step is Assumption 1's, bit for bit.

    Args:
        u: (B, N, 2) Eq. (4) setpoints (u_psi, u_gamma) [rad]; with ``anchor``, written first by
            :func:`rate_setpoints` of the anchor (the rate mode's setpoints of this step, in the same pass).
        moving: (B,) bool, the envs stepped; the others are frozen: ``out`` holds their state as it
            is (positions, angles, rates and obstacles), only their separations are computed.

    Raises:
        ValueError: an anchor of other shapes than u's.
    """
    if anchor is not None and (anchor.psi.shape != u.shape[:2] or anchor.gamma.shape != u.shape[:2]
                               or anchor.actions.shape != u.shape or anchor.scale.shape != (2,)):
        raise ValueError(f"physics_step: anchor psi, gamma {u.shape[:2]}, actions {u.shape} and scale (2,) must "
                         f"match u, got {anchor.psi.shape}, {anchor.gamma.shape}, {anchor.actions.shape}, "
                         f"{anchor.scale.shape}")
    # numba types a NamedTuple argument in Python (about 0.3 us a value: 8 us here, a fifth of a B = 1
    # step) and a plain tuple in C: the kernel takes plain tuples and names them again
    _physics_step(u, tuple(uav), tuple(obs), tuple(params), moving, tuple(out),
                  _NO_ANCHOR if anchor is None else tuple(anchor))


@numba.njit(cache=True)
def _physics_step(u, uav_t, obs_t, params_t, moving, out_t, anchor_t):
    uav, obs, p, out = UavArrays(*uav_t), ObstacleArrays(*obs_t), StepParams(*params_t), StepOutput(*out_t)
    anchor = RateAnchor(*anchor_t)
    if anchor.psi.shape[0] > 0:  # the rate mode: this step's setpoints from the observed attitude first
        _rate_setpoints(anchor.psi, anchor.gamma, anchor.actions, anchor.scale, u)
    for b in range(moving.shape[0]):
        if not moving[b]:  # a frozen env (its episode ended) keeps its state exactly
            out.pos[b], out.psi[b], out.gamma[b] = uav.pos[b], uav.psi[b], uav.gamma[b]
            out.psi_rate[b], out.gamma_rate[b] = uav.psi_rate[b], uav.gamma_rate[b]
            out.obs_pos[b], out.obs_vel[b] = obs.pos[b], obs.vel[b]
    _move(u, uav, obs, p, moving, out)
    separation_distances(out.pos, out.obs_pos, uav.alive, obs.mask, out.d_obs, out.d_uav)


@numba.njit(cache=True)
def _move(u, uav, obs, p, moving, out):
    """The physics of the envs ``moving`` (B,) from ``uav``, ``obs`` into ``out`` (a :class:`StepOutput`; its
    separations are not touched): Eq. (4) rates and the Euler step of Eq. (3)-(4) for the UAVs alive (the others
    stay where they are, rates 0), the obstacles moved (turned first where ``obs.turn != 0``). ``out`` may hold
    the very arrays of ``uav`` and ``obs`` (a step in place): each UAV's and obstacle's new values read only its
    own old ones, all read before any is written."""
    # the arrays as locals: each read of an array from a tuple in the loops would count a reference
    pos, psi, gamma, speed, alive = uav.pos, uav.psi, uav.gamma, uav.speed, uav.alive
    obs_pos, obs_vel, obs_turn = obs.pos, obs.vel, obs.turn
    pos_o, psi_o, gamma_o, psi_rate_o, gamma_rate_o = out.pos, out.psi, out.gamma, out.psi_rate, out.gamma_rate
    obs_pos_o, obs_vel_o = out.obs_pos, out.obs_vel
    n_env, n = alive.shape
    for b in range(n_env):
        if not moving[b]:
            continue
        for i in range(n):
            if alive[b, i]:
                psi_dot = heading_rate(u[b, i, 0], psi[b, i], p.tau_psi, p.r_lim)
                gamma_dot = flight_path_rate(u[b, i, 1], gamma[b, i], p.tau_gamma, p.q_lim)
                (pos_o[b, i, 0], pos_o[b, i, 1], pos_o[b, i, 2], psi_o[b, i], gamma_o[b, i],
                 gamma_rate_o[b, i]) = _euler((pos[b, i, 0], pos[b, i, 1], pos[b, i, 2]), psi[b, i], gamma[b, i],
                                              speed[b, i], psi_dot, gamma_dot, p.dt, p.gamma_max)
                psi_rate_o[b, i] = psi_dot
            else:
                for x in range(3):
                    pos_o[b, i, x] = pos[b, i, x]
                psi_o[b, i], gamma_o[b, i], psi_rate_o[b, i], gamma_rate_o[b, i] = psi[b, i], gamma[b, i], 0.0, 0.0
        for k in range(obs_pos.shape[1]):
            w = obs_turn[b, k] * p.dt
            if w != 0.0:
                c, s = np.cos(w), np.sin(w)
                vx, vy = obs_vel[b, k, 0], obs_vel[b, k, 1]
                obs_vel_o[b, k, 0], obs_vel_o[b, k, 1] = c * vx - s * vy, s * vx + c * vy
                obs_vel_o[b, k, 2] = obs_vel[b, k, 2]
            else:
                for x in range(3):
                    obs_vel_o[b, k, x] = obs_vel[b, k, x]
            for x in range(3):
                obs_pos_o[b, k, x] = obs_pos[b, k, x] + obs_vel_o[b, k, x] * p.dt


class RuleTotals(NamedTuple):
    """The episode arrays the rules after every physics step read and update, per UAV (B, N) unless said.

    Attributes:
        min_obs, min_uav: nearest obstacle, UAV so far [m]; lost_obs, lost_fr: lost separation to
        an obstacle, a UAV; arrived, arrive_t: arrived, and when [s]; path: flown length [m]; sat,
        sat_n: physics steps with a saturated rate, and steps flown; end_t: (B,) the step the
        episode ended; real: the env's real UAVs; slot_tol: (B,) slot radius of the formation
        rule [m]; limit: (B,) time limit [steps]; slot_goal: (B, N, 3) the slots around the arrived
        leader [m], slot_lead: (B,) that leader (-1: none arrived yet), slot_new: (B,) it arrived in
        this physics step (its slots due); fr_obs: the UAV's nearest obstacle at the physics step it first lost
        friendly separation [m] (inf: it has not; where a friendly loss happened, in open sky or beside an obstacle).
    """

    min_obs: np.ndarray
    min_uav: np.ndarray
    lost_obs: np.ndarray
    lost_fr: np.ndarray
    arrived: np.ndarray
    arrive_t: np.ndarray
    path: np.ndarray
    sat: np.ndarray
    sat_n: np.ndarray
    end_t: np.ndarray
    real: np.ndarray
    slot_tol: np.ndarray
    limit: np.ndarray
    slot_goal: np.ndarray
    slot_lead: np.ndarray
    slot_new: np.ndarray
    fr_obs: np.ndarray


class StepArrays(NamedTuple):
    """What the episode rules read after one physics step (the arrays themselves, no copies).

    Attributes:
        near_obs, near_uav: (B, N) each UAV's nearest obstacle and UAV in the new state (inf for none, and for
        a UAV not alive) [m] (:func:`_nearest`); alive: (B, N) the UAVs in their episode before the step;
        d_goal: (B, N) their distances to their goals after it [m]; speed, psi_rate, gamma_rate: (B, N),
        t: (B,), pos: (B, N, 3), psi: (B, N): the new state's; slots: (B, N, 3) slot offsets [m].
    """

    near_obs: np.ndarray
    near_uav: np.ndarray
    alive: np.ndarray
    d_goal: np.ndarray
    speed: np.ndarray
    psi_rate: np.ndarray
    gamma_rate: np.ndarray
    t: np.ndarray
    pos: np.ndarray
    psi: np.ndarray
    slots: np.ndarray


class DecisionArrays(NamedTuple):
    """One decision's running values, new every decision (``step`` returns them in info).

    Attributes:
        running: (B,) envs still in their episode; d_obs_min, d_uav_min: (B, N) nearest separations
        in the decision [m]; arrived, lost: (B, N) UAVs that arrived, lost separation in it;
        timeout: (B,) envs that reached their time limit.
    """

    running: np.ndarray
    d_obs_min: np.ndarray
    d_uav_min: np.ndarray
    arrived: np.ndarray
    lost: np.ndarray
    timeout: np.ndarray


class RuleParams(NamedTuple):
    """The episode rules' constants, built once per BatchedEnv from its config.

    Attributes:
        d_c: obstacle separation [m]; friendly_radius, goal_radius [m]; r_sat, q_sat: rates counted
        as saturated [rad/s]; dt [s]; terminate_on_loss; formation_rule: the ``formation`` arrival
        rule is on.
    """

    d_c: float
    friendly_radius: float
    goal_radius: float
    r_sat: float
    q_sat: float
    dt: float
    terminate_on_loss: bool
    formation_rule: bool


@numba.njit(cache=True)
def _physics_step_rules(step_t, totals_t, dec_t, params_t, still, finish):
    """The episode rules after one physics step, for every env and UAV (see :func:`decision_substeps`).

    Updates in place the per-UAV episode accumulators ``totals_t`` and the decision's running values
    ``dec_t``, and writes ``still`` (B, N), the UAVs that stay in their episode. With ``finish``, only the
    envs ``slot_new`` are decided, their slots in ``slot_goal`` (what is counted per step is not counted
    again). Returns (any env still running, any env ``slot_new``)."""
    st, acc, dec, p = StepArrays(*step_t), RuleTotals(*totals_t), DecisionArrays(*dec_t), RuleParams(*params_t)
    # the arrays as locals: each read of an array from a tuple in the loops would count a reference
    nearest_obs, nearest_uav, alive, d_goal, t = st.near_obs, st.near_uav, st.alive, st.d_goal, st.t
    speed, psi_rate, gamma_rate, pos = st.speed, st.psi_rate, st.gamma_rate, st.pos
    min_obs, min_uav, lost_obs, lost_fr, path = acc.min_obs, acc.min_uav, acc.lost_obs, acc.lost_fr, acc.path
    sat, sat_n, arrive_t, arrived_ep, end_t, limit = acc.sat, acc.sat_n, acc.arrive_t, acc.arrived, acc.end_t, acc.limit
    real, slot_tol, slot_goal, slot_lead, slot_new = acc.real, acc.slot_tol, acc.slot_goal, acc.slot_lead, acc.slot_new
    fr_obs = acc.fr_obs
    running, d_obs_min, d_uav_min, arrived, lost, timeout = (dec.running, dec.d_obs_min, dec.d_uav_min, dec.arrived,
                                                             dec.lost, dec.timeout)
    n_env, n = alive.shape
    loss, here = np.empty(n, np.bool_), np.empty(n, np.bool_)
    any_running, any_new = False, False
    for b in range(n_env):
        if finish and not slot_new[b]:
            any_running |= running[b]
            continue
        any_loss = False
        for i in range(n):
            near_obs, near_uav = nearest_obs[b, i], nearest_uav[b, i]
            d_obs_min[b, i] = min(d_obs_min[b, i], near_obs)
            d_uav_min[b, i] = min(d_uav_min[b, i], near_uav)
            a = alive[b, i]
            lo, lf = a and near_obs < p.d_c, a and near_uav < p.friendly_radius
            lost_obs[b, i] |= lo
            if lf and not lost_fr[b, i]:
                fr_obs[b, i] = near_obs
            lost_fr[b, i] |= lf
            min_obs[b, i] = min(min_obs[b, i], near_obs)  # inf when not alive
            min_uav[b, i] = min(min_uav[b, i], near_uav)
            if not finish:  # the sums (the rest is the same when the finishing pass does it again)
                path[b, i] += speed[b, i] * (p.dt if a else 0.0)
                if a and (abs(psi_rate[b, i]) >= p.r_sat or abs(gamma_rate[b, i]) >= p.q_sat):
                    sat[b, i] += 1.0
                if a:
                    sat_n[b, i] += 1.0
            here[i] = a and d_goal[b, i] < p.goal_radius
            if here[i]:
                arrive_t[b, i] = t[b] * p.dt
                arrived_ep[b, i] = True
                arrived[b, i] = True
            loss[i] = lo or lf
            lost[b, i] |= loss[i]
            any_loss |= loss[i]
        lead = -1  # the formation rule's leader: the first real UAV still flying or arrived
        for i in range(n if p.formation_rule else 0):
            if real[b, i] and (alive[b, i] or arrived_ep[b, i]):
                lead = i
                break
        if lead >= 0 and arrived_ep[b, lead]:
            if slot_lead[b] < 0:  # it arrived now: its followers' slots first (_slot_goals)
                slot_lead[b], slot_new[b], any_new = lead, True, True
                continue
            slot_new[b] = False
            # every UAV within slot_tol of its slot around the leader arrives too
            tol2 = slot_tol[b] * slot_tol[b]
            for i in range(n):
                if alive[b, i] and not here[i]:
                    dx, dy, dz = slot_goal[b, i, 0] - pos[b, i, 0], slot_goal[b, i, 1] - pos[b, i, 1], \
                        slot_goal[b, i, 2] - pos[b, i, 2]
                    if dx * dx + dy * dy + dz * dz < tol2:
                        here[i] = True
                        arrive_t[b, i] = t[b] * p.dt
                        arrived_ep[b, i] = True
                        arrived[b, i] = True
        timeout[b] |= running[b] and t[b] >= limit[b]
        was_running, running[b] = running[b], False
        for i in range(n):
            leave = here[i] or loss[i] or (p.terminate_on_loss and any_loss and alive[b, i])
            still[b, i] = alive[b, i] and not (leave or timeout[b])
            running[b] |= still[b, i]
        if was_running and not running[b]:
            end_t[b] = t[b]
        any_running |= running[b]
    return any_running, any_new


class SubstepInputs(NamedTuple):
    """What a decision's physics substeps read besides the state and the episode arrays.

    Attributes:
        u: (B, N, 2) Eq. (4) setpoints [rad]: setpoint mode's, held through the decision; rate mode writes
            each substep's there first. actions: (B, N, 2) the rate mode's clipped actions, or (0, 0, 2):
            setpoint mode. scale: (2,) setpoint range per unit action [rad]. goal: (B, N, 3) each UAV's own
            goal [m]; slots: (B, N, 3) slot offsets [m]; t: (B,) int64 steps, advanced in place.
            fail_col: (B,) int64 the UAV whose failed copy is env b's last obstacle slot (-1: none), or (0,):
            no failures (``PerturbationConfig.failure_t`` None). substeps: physics steps a decision;
            delay: the delay buffer's steps H (0: none).
    """

    u: np.ndarray
    actions: np.ndarray
    scale: np.ndarray
    goal: np.ndarray
    slots: np.ndarray
    t: np.ndarray
    fail_col: np.ndarray
    substeps: int
    delay: int


class HistoryRing(NamedTuple):
    """The delay buffer through one decision: for each of ``state.HISTORY_FIELDS``, (H + S, B, ...) with the H
    snapshots before the decision first (oldest first) and room for the S substeps' after them; after the pass
    ``[:H]`` holds the buffer after the decision (empty (0, ...) arrays without a delay).

    Attributes:
        pos: (H + S, B, N, 3); psi, gamma, psi_rate, gamma_rate: (H + S, B, N); obs_pos: (H + S, B, K, 3).
    """

    pos: np.ndarray
    psi: np.ndarray
    gamma: np.ndarray
    psi_rate: np.ndarray
    gamma_rate: np.ndarray
    obs_pos: np.ndarray


class SubstepOutput(NamedTuple):
    """What a decision's substeps write besides the state and the episode arrays (the last substep's values).

    Attributes:
        d_obs: (B, N, K), d_uav: (B, N, N) the separations of the state after the decision, among the UAVs
        still in their episode [m] (:func:`separation_distances`); d_goal: (B, N) distances to the own goals
        after the last substep [m]; near_obs, near_uav: (B, N) scratch, each substep's :func:`_nearest`;
        still: (B, N) bool scratch; moved: (B,) int64, zeros before: the substeps each env flew.
    """

    d_obs: np.ndarray
    d_uav: np.ndarray
    d_goal: np.ndarray
    near_obs: np.ndarray
    near_uav: np.ndarray
    still: np.ndarray
    moved: np.ndarray


def decision_substeps(uav: UavArrays, obs: ObstacleArrays, inputs: SubstepInputs, ring: HistoryRing,
                      params: tuple, totals: RuleTotals, dec: DecisionArrays, out: SubstepOutput) -> None:
    """A decision's physics substeps and the episode rules after each, in one compiled pass, in place.

    Each substep, for the envs still running (``dec.running``; the others stay exactly as they are): the rate
    mode's setpoints from the observed attitude (the delayed snapshot with a delay), the delay buffer's
    snapshot of the state, the physics (:func:`physics_step`'s, ``_move``), ``t + 1``; then for every env each
    UAV's nearest obstacle and UAV (:func:`_nearest`; a failed UAV's obstacle slot counts as a UAV: near it is
    a friendly loss), the goal distances and the episode rules, after which ``uav.alive`` becomes the UAVs
    still in their episode. It stops after the substep in which no env is running; then the separations of
    the final state (``out.d_obs``, ``out.d_uav``).

    The rules: loss of separation is an obstacle nearer than d_C or a UAV nearer than the friendly radius
    (with ``terminate_on_loss`` it ends the episode for the whole formation); arrival is within the goal
    radius, or (formation rule) once the leader (the first real UAV still in the episode or arrived) has
    arrived, within ``slot_tol`` of its slot (:func:`slot_point`) around the leader; timeout at the limit.
    The leader stays frozen where it arrived, so its followers' slots are computed once, in the physics step
    it arrives, into ``totals.slot_goal``, and a second pass over those envs decides them.

    Args:
        uav, obs: the new state's arrays (copies of the state's, which they replace): advanced in place;
            ``obs.turn`` (B, K) [rad/s], zeros for Assumption 1. inputs, ring, out: see :class:`SubstepInputs`,
            :class:`HistoryRing`, :class:`SubstepOutput`. params: (StepParams, RuleParams).
            totals, dec: the episode's and the decision's arrays the rules update.
    """
    # numba types a NamedTuple argument in Python (about 0.3 us a value) and a plain tuple in C
    _decision_substeps(tuple(uav), tuple(obs), tuple(inputs), tuple(ring), (tuple(params[0]), tuple(params[1])),
                       tuple(totals), tuple(dec), tuple(out))


@numba.njit(cache=True)
def _decision_substeps(uav_t, obs_t, inputs_t, ring_t, params_t, totals_t, dec_t, out_t):
    uav, obs, x, ring, out = (UavArrays(*uav_t), ObstacleArrays(*obs_t), SubstepInputs(*inputs_t),
                              HistoryRing(*ring_t), SubstepOutput(*out_t))
    p, acc, running = StepParams(*params_t[0]), RuleTotals(*totals_t), dec_t[0]
    pos, psi, gamma, alive, obs_pos = uav.pos, uav.psi, uav.gamma, uav.alive, obs.pos
    u, actions, scale, goal, t, fail_col, h = x.u, x.actions, x.scale, x.goal, x.t, x.fail_col, x.delay
    d_goal, still, moved = out.d_goal, out.still, out.moved
    n_env, n = alive.shape
    step = StepOutput(pos, psi, gamma, uav.psi_rate, uav.gamma_rate, obs_pos, obs.vel, out.d_obs, out.d_uav)
    rules_t = (out.near_obs, out.near_uav, alive, d_goal, uav.speed, uav.psi_rate, uav.gamma_rate, t, pos, psi,
               x.slots)
    for _ in range(x.substeps):
        if actions.shape[0] > 0:  # the rate mode: the setpoints from the observed attitude, H steps old
            if h == 0:
                _rate_setpoints(psi, gamma, actions, scale, u)
            else:
                for b in range(n_env):
                    m = moved[b]  # the oldest snapshot of env b's buffer
                    for i in range(n):
                        u[b, i, 0], u[b, i, 1] = _rate_setpoint(ring.psi[m, b, i], ring.gamma[m, b, i],
                                                                actions[b, i, 0], actions[b, i, 1], scale)
        for b in range(n_env):
            if running[b]:
                if h > 0:  # the state before the step joins the delay buffer
                    _snapshot(ring, h + moved[b], b, uav, obs_pos)
                moved[b] += 1
        _move(u, uav, obs, p, running, step)
        for b in range(n_env):
            t[b] += running[b]
        _nearest(pos, obs_pos, alive, obs.mask, fail_col, out.near_obs, out.near_uav)
        for b in range(n_env):
            for i in range(n):
                # summed (x^2 + z^2) + y^2, the order of NumPy's einsum for 3-vectors on x86-64 without AVX-512
                dx, dy, dz = goal[b, i, 0] - pos[b, i, 0], goal[b, i, 1] - pos[b, i, 1], goal[b, i, 2] - pos[b, i, 2]
                d_goal[b, i] = np.sqrt((dx * dx + dz * dz) + dy * dy)
        any_running, slots_due = _physics_step_rules(rules_t, totals_t, dec_t, params_t[1], still, False)
        if slots_due:  # a formation leader arrived in this step (once an episode)
            _slot_goals(acc, pos, psi, x.slots)
            any_running, _ = _physics_step_rules(rules_t, totals_t, dec_t, params_t[1], still, True)
        for b in range(n_env):
            for i in range(n):
                alive[b, i] = still[b, i]
        if not any_running:
            break
    separation_distances(pos, obs_pos, alive, obs.mask, out.d_obs, out.d_uav)
    if h > 0:  # env b's buffer after the decision: its last H snapshots, moved[b] on
        for b in range(n_env):
            for j in range(h):
                _snapshot_move(ring, moved[b] + j, j, b)


@numba.njit(cache=True)
def _nearest(pos, obs_pos, alive, mask, fail_col, near_obs, near_uav):
    """Each UAV's nearest obstacle and nearest UAV [m] into ``near_obs``, ``near_uav`` (B, N): the least of its
    :func:`separation_distances` (inf for a UAV not alive, and with none), as the root of the least square,
    which is that least distance bit for bit (sqrt is monotone and correctly rounded). With failures
    (``fail_col`` (B,) not empty) the last obstacle slot holds env b's failed UAV (-1: none yet): near it is
    near a UAV, not an obstacle."""
    n_env, n = alive.shape
    last = obs_pos.shape[1] - 1
    folds = fail_col.shape[0] > 0
    n_obs = last if folds else last + 1
    for b in range(n_env):
        failed = folds and fail_col[b] >= 0 and mask[b, last]
        for i in range(n):
            if not alive[b, i]:
                near_obs[b, i], near_uav[b, i] = np.inf, np.inf
                continue
            x, y, z = pos[b, i, 0], pos[b, i, 1], pos[b, i, 2]
            best = np.inf
            for k in range(n_obs):
                if mask[b, k]:
                    best = min(best, _squared(obs_pos[b, k, 0], obs_pos[b, k, 1], obs_pos[b, k, 2], x, y, z))
            near_obs[b, i] = np.sqrt(best)
            best = np.inf
            for j in range(n):  # (p_j - p_i) squared is (p_i - p_j) squared bit for bit
                if j != i and alive[b, j]:
                    best = min(best, _squared(pos[b, j, 0], pos[b, j, 1], pos[b, j, 2], x, y, z))
            if failed:
                best = min(best, _squared(obs_pos[b, last, 0], obs_pos[b, last, 1], obs_pos[b, last, 2], x, y, z))
            near_uav[b, i] = np.sqrt(best)


@numba.njit(cache=True)
def _snapshot(ring, j, b, uav, obs_pos):
    """Env b's moving fields into entry j of the delay buffer ``ring`` (element by element: a few values)."""
    for i in range(uav.psi.shape[1]):
        ring.psi[j, b, i], ring.gamma[j, b, i] = uav.psi[b, i], uav.gamma[b, i]
        ring.psi_rate[j, b, i], ring.gamma_rate[j, b, i] = uav.psi_rate[b, i], uav.gamma_rate[b, i]
        for x in range(3):
            ring.pos[j, b, i, x] = uav.pos[b, i, x]
    for k in range(obs_pos.shape[1]):
        for x in range(3):
            ring.obs_pos[j, b, k, x] = obs_pos[b, k, x]


@numba.njit(cache=True)
def _snapshot_move(ring, src, dst, b):
    """Env b's entry ``src`` of the delay buffer ``ring`` into entry ``dst`` (``dst <= src``)."""
    if src == dst:
        return
    for i in range(ring.psi.shape[2]):
        ring.psi[dst, b, i], ring.gamma[dst, b, i] = ring.psi[src, b, i], ring.gamma[src, b, i]
        ring.psi_rate[dst, b, i], ring.gamma_rate[dst, b, i] = ring.psi_rate[src, b, i], ring.gamma_rate[src, b, i]
        for x in range(3):
            ring.pos[dst, b, i, x] = ring.pos[src, b, i, x]
    for k in range(ring.obs_pos.shape[2]):
        for x in range(3):
            ring.obs_pos[dst, b, k, x] = ring.obs_pos[src, b, k, x]


@numba.njit(cache=True)
def _slot_goals(acc, pos, psi, slots):
    """The slots (:func:`slot_point`) around the leader ``acc.slot_lead`` of the envs ``acc.slot_new``, into
    ``acc.slot_goal`` (a :class:`RuleTotals`): the formation rule's goals once the leader has arrived."""
    for b in range(pos.shape[0]):
        if acc.slot_new[b]:
            ld = acc.slot_lead[b]
            c, s = np.cos(psi[b, ld]), np.sin(psi[b, ld])
            for i in range(pos.shape[1]):
                acc.slot_goal[b, i, 0], acc.slot_goal[b, i, 1], acc.slot_goal[b, i, 2] = slot_point(
                    (pos[b, ld, 0], pos[b, ld, 1], pos[b, ld, 2]), c, s,
                    (slots[b, i, 0] - slots[b, ld, 0], slots[b, i, 1] - slots[b, ld, 1],
                     slots[b, i, 2] - slots[b, ld, 2]))


class ManoeuvreArrays(NamedTuple):
    """What :func:`manoeuvre_separations` flies: UAVs, their constant-velocity obstacles and the manoeuvres.

    Attributes:
        pos: (B, N, 3) [m]; psi, gamma: (B, N) [rad]; speed: (B, N) [m/s]; test: (B, N) bool, the UAVs
        flown (the others get +inf); obs_pos, obs_vel: (B, K, 3) [m], [m/s]; obs_mask: (B, K) bool, the
        obstacles that count; targets: (M, 2) Eq. (4) setpoint offsets (heading added to the UAV's own,
        flight-path angle absolute) [rad].
    """

    pos: np.ndarray
    psi: np.ndarray
    gamma: np.ndarray
    speed: np.ndarray
    test: np.ndarray
    obs_pos: np.ndarray
    obs_vel: np.ndarray
    obs_mask: np.ndarray
    targets: np.ndarray


def manoeuvre_separations(arrays: ManoeuvreArrays, params: StepParams, steps: int, out) -> None:
    """Minimum obstacle distance of every UAV flying every manoeuvre, into ``out`` (B, N, M) [m].

    UAV i of env b holds the setpoints ``(psi_0 + targets[m, 0], targets[m, 1])`` for ``steps``
    Euler steps of ``params.dt`` (Eq. 4 rates :func:`heading_rate`, :func:`flight_path_rate` under
    the limits of ``params``, Eq. 3-4 by :func:`_euler_at`, the core's Euler step), against obstacles
    at constant velocity (Assumption 1); the distance is taken at t = 0, dt, ..., steps * dt, to the
    obstacles of ``obs_mask`` (+inf with none). A UAV's M trajectories in lockstep, the loop over
    time inside: the reachability test's forward simulation (``reachability.best_separation``).
    """
    _manoeuvre_separations(tuple(arrays), tuple(params), steps, out)


@numba.njit(cache=True)
def _manoeuvre_separations(arrays_t, params_t, steps, out):
    a, p = ManoeuvreArrays(*arrays_t), StepParams(*params_t)
    pos, psi, gamma, speed, test = a.pos, a.psi, a.gamma, a.speed, a.test
    obs_pos, obs_vel, obs_mask, targets = a.obs_pos, a.obs_vel, a.obs_mask, a.targets
    n_env, n = psi.shape
    n_man = targets.shape[0]
    track = np.empty((steps + 1, obs_pos.shape[1], 3))  # one env's real obstacles at every sample time
    # one UAV's M trajectories, flown in lockstep: M independent chains of divisions and roundings a step
    # (each step of one trajectory waits for the last), which the CPU overlaps
    state = np.empty((6, n_man))
    x, y, z, h, g, best = state[0], state[1], state[2], state[3], state[4], state[5]
    # the Eq. (3) velocities of each trajectory's last two attitudes: once a manoeuvre holds its attitude
    # (or, at dt > tau, swings between two), a step needs no cos / sin (exact: the same inputs)
    seen = np.empty((n_man, 2, 2))
    vel = np.empty((n_man, 2, 3))
    for b in range(n_env):
        n_obs = 0
        for k in range(obs_pos.shape[1]):
            if obs_mask[b, k]:
                for s in range(steps + 1):
                    for c in range(3):
                        track[s, n_obs, c] = obs_pos[b, k, c] + obs_vel[b, k, c] * (s * p.dt)
                n_obs += 1
        for i in range(n):
            if not test[b, i]:
                out[b, i, :] = np.inf
                continue
            for m in range(n_man):
                x[m], y[m], z[m], h[m], g[m], best[m] = pos[b, i, 0], pos[b, i, 1], pos[b, i, 2], psi[b, i], \
                    gamma[b, i], np.inf
                seen[m] = np.nan
            for s in range(steps + 1):
                for k in range(n_obs):
                    ox, oy, oz = track[s, k, 0], track[s, k, 1], track[s, k, 2]
                    for m in range(n_man):
                        # (obstacle + velocity * t) - UAV, squared and summed in x, y, z order, as NumPy did;
                        # the least square, its root at the end: sqrt is monotone and correctly rounded
                        best[m] = min(best[m], _squared(ox, oy, oz, x[m], y[m], z[m]))
                if s == steps:  # the last distance needs no step after it
                    break
                for m in range(n_man):
                    hm, gm = h[m], g[m]
                    if hm == seen[m, 0, 0] and gm == seen[m, 0, 1]:
                        v = (vel[m, 0, 0], vel[m, 0, 1], vel[m, 0, 2])
                    elif hm == seen[m, 1, 0] and gm == seen[m, 1, 1]:
                        v = (vel[m, 1, 0], vel[m, 1, 1], vel[m, 1, 2])
                    else:
                        v = _velocity(speed[b, i], hm, gm)
                        seen[m, 1], vel[m, 1] = seen[m, 0], vel[m, 0]
                        seen[m, 0, 0], seen[m, 0, 1] = hm, gm
                        vel[m, 0, 0], vel[m, 0, 1], vel[m, 0, 2] = v
                    psi_dot = heading_rate(psi[b, i] + targets[m, 0], hm, p.tau_psi, p.r_lim)
                    gamma_dot = flight_path_rate(targets[m, 1], gm, p.tau_gamma, p.q_lim)
                    x[m], y[m], z[m], h[m], g[m], _ = _euler_at((x[m], y[m], z[m]), v, hm, gm, psi_dot, gamma_dot,
                                                               p.dt, p.gamma_max)
            for m in range(n_man):
                out[b, i, m] = np.sqrt(best[m])


def manoeuvre_extremes(arrays: ManoeuvreArrays, params: StepParams, steps, hold: int, out) -> None:
    """The two figures of :func:`manoeuvre_separations` the encounter labels read, into ``out`` (2, B, N) [m]:
    the largest minimum distance over the manoeuvres and manoeuvre ``hold``'s, with ``steps[b]`` (B,) int64
    steps for env b. Bit for bit ``out[b, i].max()`` and ``out[b, i, hold]`` of that kernel run at ``steps[b]``.

    Exact, and a fraction of the cost of all M trajectories in full. Each trajectory is the same chain of
    operations as in :func:`manoeuvre_separations`, one manoeuvre at a time, ``hold`` first, then the others in
    the order of their straight-line miss distance (the likely best first). A trajectory stops early when the
    rest cannot change the figures: (1) its minimum only falls, so once it is sure to end at or below the
    largest final minimum found it cannot be the largest (:func:`_fly_manoeuvre`'s floor); (2) once its attitude
    repeats with period 1 or 2 (the Eq. 4 loop settled, or swinging at dt > tau), UAV and obstacles move on
    lines: opening from every obstacle, with the distances above the running minimum by more than the rounding
    of the remaining steps can move them, no later sample can be lower; closing, the sample nearest a line's
    vertex bounds the minimum from above (:func:`_line_fate`).
    """
    _manoeuvre_extremes(tuple(arrays), tuple(params), steps, hold, out)


@numba.njit(cache=True)
def _line_fate(obs, s, steps, at, vels, dt, best, floor):
    """What the samples after ``s`` hold for a UAV at ``at`` = (x, y, z) moving by ``vels`` = (va, vb): va, vb,
    va, ... [m/s] per step, among ``obs`` = (track, vel_obs, n_obs), and in how many steps to ask again (the last
    vertex of a closing line, >= 1): fate 1 when none can come below ``best`` (squared [m^2]), 2 when one is
    sure to be at or below ``floor``, else 0.

    For each obstacle and each parity of the later samples the relative motion over two steps ``W`` is a line:
    ``|r + j W|^2`` grows with j when ``r . W >= 0``, else it is least at the sample nearest its vertex; either
    claim holds with a margin that absorbs the rounding of the remaining steps (a position error below
    ``delta``)."""
    track, vel_obs, n_obs = obs
    x, y, z = at
    va, vb = vels
    left = steps - s
    opening, wait = True, 1
    for k in range(n_obs):
        ox, oy, oz = vel_obs[k, 0], vel_obs[k, 1], vel_obs[k, 2]
        wx = 2.0 * dt * ox - (va[0] * dt + vb[0] * dt)
        wy = 2.0 * dt * oy - (va[1] * dt + vb[1] * dt)
        wz = 2.0 * dt * oz - (va[2] * dt + vb[2] * dt)
        ww = wx * wx + wy * wy + wz * wz
        # every coordinate stays within `scale` [m] over the remaining steps: the rounding error of a position
        # after `left` more additions is below left * scale * 2^-52; `delta` bounds it four times over
        scale = (abs(x) + abs(y) + abs(z) + abs(track[s, k, 0]) + abs(track[s, k, 1]) + abs(track[s, k, 2])
                 + (left + 2) * dt * (abs(va[0]) + abs(va[1]) + abs(va[2]) + abs(vb[0]) + abs(vb[1]) + abs(vb[2])
                                      + abs(ox) + abs(oy) + abs(oz)))
        delta = 4.0 * (left + 2) * scale * 2.220446049250313e-16 + 1e-9
        for q in range(2):  # the even samples s, s+2, ... and the odd ones s+1, s+3, ...
            px, py, pz = (x, y, z) if q == 0 else (x + va[0] * dt, y + va[1] * dt, z + va[2] * dt)
            rx, ry, rz = track[s + q, k, 0] - px, track[s + q, k, 1] - py, track[s + q, k, 2] - pz
            rw = rx * wx + ry * wy + rz * wz
            rr = rx * rx + ry * ry + rz * rz
            if rw >= 0.0:
                if rr * (1.0 - 1e-12) - 4.0 * np.sqrt(rr) * delta - 4.0 * delta * delta < best:
                    opening = False
                continue
            opening = False
            j = min(np.floor(-rw / ww + 0.5), float((left - q) // 2))   # the sample nearest the vertex, in range
            wait = max(wait, 2 * int(j))
            dx, dy, dz = rx + wx * j, ry + wy * j, rz + wz * j
            dd = dx * dx + dy * dy + dz * dz
            if dd * (1.0 + 1e-12) + 4.0 * np.sqrt(dd) * delta + 4.0 * delta * delta <= floor:
                return 2, wait
    return (1 if opening else 0), wait


@numba.njit(cache=True)
def _fly_manoeuvre(obs, steps, start, u, p, floor):
    """One UAV holding the setpoints ``u`` = (u_psi, u_gamma) from ``start`` = (x, y, z, psi0, gamma0, speed): its
    least squared distance to the ``n_obs`` obstacles of ``obs`` = (track, vel_obs, n_obs) over ``steps`` steps,
    or a value <= floor as soon as that least is sure to be <= floor (the running least is, or a later sample
    will be: :func:`_line_fate`). It stops once no later sample can be lower (:func:`_line_fate`)."""
    track, vel_obs, n_obs = obs
    x, y, z, psi0, gamma0, speed = start
    u_psi, u_gamma = u
    h, g, best = psi0, gamma0, np.inf
    # the Eq. (3) velocities of the last two attitudes, as in _manoeuvre_separations (exact: the same inputs);
    # the attitudes of the last two steps (ha, ga one step back with its velocity va, hb, gb two)
    h0, g0, h1, g1 = np.nan, np.nan, np.nan, np.nan
    ha, ga, hb, gb = np.nan, np.nan, np.nan, np.nan
    v0 = v1 = va = (0.0, 0.0, 0.0)
    check = 0  # the next step worth a _line_fate
    for s in range(steps + 1):
        for k in range(n_obs):
            best = min(best, _squared(track[s, k, 0], track[s, k, 1], track[s, k, 2], x, y, z))
        if best <= floor or s == steps:
            return best
        if h == h0 and g == g0:
            v = v0
        elif h == h1 and g == g1:
            v = v1
        else:
            v = _velocity(speed, h, g)
            h1, g1, v1 = h0, g0, v0
            h0, g0, v0 = h, g, v
        # the attitude two steps back again: period 1 or 2 from here on (the Eq. 4 update depends on it alone)
        if s >= check and h == hb and g == gb and s + 1 < steps:
            fate, wait = _line_fate(obs, s, steps, (x, y, z), (v, va), p.dt, best, floor)
            if fate == 1:
                return best
            if fate == 2:
                return floor
            check = s + wait
        hb, gb, ha, ga, va = ha, ga, h, g, v
        psi_dot = heading_rate(u_psi, h, p.tau_psi, p.r_lim)
        gamma_dot = flight_path_rate(u_gamma, g, p.tau_gamma, p.q_lim)
        x, y, z, h, g, _ = _euler_at((x, y, z), v, h, g, psi_dot, gamma_dot, p.dt, p.gamma_max)
    return best


@numba.njit(cache=True)
def _manoeuvre_extremes(arrays_t, params_t, steps, hold, out):
    a, p = ManoeuvreArrays(*arrays_t), StepParams(*params_t)
    pos, psi, gamma, speed, test = a.pos, a.psi, a.gamma, a.speed, a.test
    obs_pos, obs_vel, obs_mask, targets = a.obs_pos, a.obs_vel, a.obs_mask, a.targets
    n_env, n = psi.shape
    n_man = targets.shape[0]
    track = np.empty((steps.max() + 1 if n_env else 1, obs_pos.shape[1], 3))
    vel_obs = np.empty((obs_pos.shape[1], 3))
    miss = np.empty(n_man)
    for b in range(n_env):
        n_obs = 0
        for k in range(obs_pos.shape[1]):
            if obs_mask[b, k]:
                for s in range(steps[b] + 1):
                    for c in range(3):
                        track[s, n_obs, c] = obs_pos[b, k, c] + obs_vel[b, k, c] * (s * p.dt)
                vel_obs[n_obs] = obs_vel[b, k]
                n_obs += 1
        horizon = steps[b] * p.dt
        for i in range(n):
            if not test[b, i]:
                out[0, b, i] = out[1, b, i] = np.inf
                continue
            args = (pos[b, i, 0], pos[b, i, 1], pos[b, i, 2], psi[b, i], gamma[b, i], speed[b, i])
            obs = (track, vel_obs, n_obs)
            held = _fly_manoeuvre(obs, steps[b], args, (psi[b, i] + targets[hold, 0], targets[hold, 1]), p, -np.inf)
            # the order only: each manoeuvre's miss distance flying straight at its target attitude from now on
            for m in range(n_man):
                vx, vy, vz = _velocity(speed[b, i], psi[b, i] + targets[m, 0], targets[m, 1])
                miss[m] = np.inf
                for k in range(n_obs):
                    rx, ry, rz = track[0, k, 0] - args[0], track[0, k, 1] - args[1], track[0, k, 2] - args[2]
                    wx, wy, wz = vel_obs[k, 0] - vx, vel_obs[k, 1] - vy, vel_obs[k, 2] - vz
                    ww = wx * wx + wy * wy + wz * wz
                    t = min(max(-(rx * wx + ry * wy + rz * wz) / ww, 0.0), horizon) if ww > 0.0 else 0.0
                    miss[m] = min(miss[m], _squared(rx + wx * t, ry + wy * t, rz + wz * t, 0.0, 0.0, 0.0))
            top = held
            for m in np.argsort(-miss):
                if m != hold:
                    top = max(top, _fly_manoeuvre(obs, steps[b], args, (psi[b, i] + targets[m, 0], targets[m, 1]), p,
                                                  top))
            out[0, b, i], out[1, b, i] = np.sqrt(top), np.sqrt(held)


def guidance_command(angle, angle_hat, k, tau, wrap=False):
    """Lyapunov guidance law, Eq. (23): ``u = x - k tau (x - x_hat)``.

    With Eq. (4) it gives ``x_dot = -k (x - x_hat)`` and Eq. (25)'s ``V_dot <= 0``. That holds only
    for a constant x_hat and no rate saturation; with the rate limits and a moving x_hat the law
    is a saturated first-order tracker, nothing stronger (spec A14).

    Args:
        angle, angle_hat: (...,) current and desired angle [rad].
        k: gain > 0 [1/s]; tau: time constant of Eq. (4) [s].
        wrap: wrap the error (headings) or not (flight-path angles).
    """
    return eq23_command(angle, angle_hat, k * tau, bool(wrap))   # the ufunc of :func:`_eq23_at`, defined below


# ---------------------------------------------------------------------------------------------------------
# The formation's slots and the nominal guidance (spec 5.12), here because the search's roll-outs below call them
# (numba's cache rule); formation.py and guidance.py give their array API.


@numba.njit(cache=True)
def slot_point(lead, c, s, off):
    """One slot's world position ``p_L + R(psi_L) o`` (spec 5.12), the one writing of the rotation.

    Args:
        lead: (x, y, z) leader position [m]; c, s: cos and sin of the leader heading psi_L;
        off: (forward, left, up) slot offset from the leader [m].

    Returns:
        (x, y, z) slot position [m].
    """
    return lead[0] + (c * off[0] - s * off[1]), lead[1] + (s * off[0] + c * off[1]), lead[2] + off[2]


@numba.guvectorize(["void(f8[:], f8, f8[:, :], f8[:, :])"], "(c),(),(n,c)->(n,c)", cache=True)
def _slot_gufunc(lead, psi, off, out):
    c, s = np.cos(psi), np.sin(psi)
    for i in range(off.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = slot_point((lead[0], lead[1], lead[2]), c, s,
                                                     (off[i, 0], off[i, 1], off[i, 2]))


@numba.njit(cache=True)
def formation_slots(pos, psi, slots, mask):
    """Every env's leader and slot positions around it, as the observation reads them.

    Args:
        pos: (B, N, 3) UAV positions [m]; psi: (B, N) headings [rad]; slots: (B, N, 3) slot offsets
            [m]; mask: (B, N) bool, the UAVs present.

    Returns:
        (slot_pos, lead): (B, N, 3) slot positions around the leader [m] (:func:`slot_point`) and
        (B,) the leader, the first UAV present (0 if none).
    """
    n_env, n = mask.shape
    out, lead = np.empty((n_env, n, 3)), np.zeros(n_env, np.int64)
    for b in range(n_env):
        for i in range(n):
            if mask[b, i]:
                lead[b] = i
                break
        ld = lead[b]
        c, s = np.cos(psi[b, ld]), np.sin(psi[b, ld])
        for i in range(n):
            out[b, i, 0], out[b, i, 1], out[b, i, 2] = slot_point(
                (pos[b, ld, 0], pos[b, ld, 1], pos[b, ld, 2]), c, s,
                (slots[b, i, 0] - slots[b, ld, 0], slots[b, i, 1] - slots[b, ld, 1], slots[b, i, 2] - slots[b, ld, 2]))
    return out, lead


# ---------------------------------------------------------------------------------------------------------
# The manoeuvre search's roll-outs (baselines/search_model.py), compiled next to the coarse step they call.


class RolloutState(NamedTuple):
    """The P envs a search flies forward: alive UAV slots compacted first, detected obstacles.

    Attributes:
        pos, goal: (P, N, 3) [m]; psi, gamma: (P, N) [rad]; speed: (P, N) [m/s];
        offsets: (P, N, 3) slot offsets from the leader's (slot 0) [m]; alive: (P, N) bool;
        obs_pos, obs_vel: (P, K, 3) [m], [m/s], positions far away for slots not detected.
    """

    pos: np.ndarray
    psi: np.ndarray
    gamma: np.ndarray
    speed: np.ndarray
    goal: np.ndarray
    offsets: np.ndarray
    alive: np.ndarray
    obs_pos: np.ndarray
    obs_vel: np.ndarray


class RolloutPlan(NamedTuple):
    """Candidates and horizons of a roll-out.

    Attributes:
        psi, gamma, hold: (P, N, M) held targets [rad] and how long they are held [s];
        horizon: (P,) [s] (plus the 1e-9 s tolerance); last: (P,) int64, the step whose goal distance counts;
        params: (dt, r_lim, q_lim, gamma_max, goal_radius ** 2, lookahead, far) [s], [rad/s], [rad/s],
        [rad], [m^2], [m], [m] (far: the coordinate of a UAV gone).
    """

    psi: np.ndarray
    gamma: np.ndarray
    hold: np.ndarray
    horizon: np.ndarray
    last: np.ndarray
    params: tuple


@numba.njit(cache=True)
def _goal_angles_at(pos, goal, gamma_max):
    """The nominal guidance toward a goal without its freeze (``guidance.nominal_angles``, spec 5.12):
    (psi, gamma) [rad], in its operation order."""
    tx, ty, tz = goal[0] - pos[0], goal[1] - pos[1], goal[2] - pos[2]
    return np.arctan2(ty, tx), min(max(np.arctan2(tz, np.hypot(tx, ty)), -gamma_max), gamma_max)


@numba.njit(cache=True)
def _slot_angles_at(lead, cos_lead, sin_lead, off, pos, lookahead, gamma_max):
    """A follower's nominal guidance (``guidance.nominal_angles``, spec 5.12): toward its slot
    ``lead + R(psi_lead) off`` (:func:`slot_point`) ``lookahead`` ahead, in its operation order
    (``cos_lead``, ``sin_lead``: of the leader's heading)."""
    c, s = cos_lead, sin_lead
    sx, sy, sz = slot_point((lead[0], lead[1], lead[2]), c, s, (off[0], off[1], off[2]))
    aim_x, aim_y = sx + lookahead * c, sy + lookahead * s
    return np.arctan2(aim_y - pos[1], aim_x - pos[0]), min(max(np.arctan2(sz - pos[2], lookahead), -gamma_max),
                                                           gamma_max)


@numba.njit(cache=True)
def _rollout_step(p, k, st, plan, traj, u, active, memo):
    """Step k of every candidate of env p, in place: traj = (pos (M, N, 3), psi, gamma (M, N), here (M, N) bool);
    u: (2, N) scratch; active: (M, N) bool, the UAVs stepped (a candidate whose leader, slot 0, is not active
    is not stepped at all; the others need their leader's path); memo: (M, N, 2, 5), the velocities of
    :func:`_memo_velocity` (reset by :func:`_start`). A UAV holds its candidate's target while
    ``(k - 1) dt < hold``, then flies the nominal guidance, the leader to its goal, a follower to its slot;
    then :func:`_coarse_steps`' step."""
    dt, r_lim, q_lim, gamma_max, goal_r2, lookahead = plan.params[:6]
    pos, psi, gam, here = traj
    n, n_cand = psi.shape[1], psi.shape[0]
    t_rel = (k - 1) * dt
    for m in range(n_cand):
        if not active[m, 0]:
            continue
        trig = False    # the leader's cos / sin, once for all followers (NumPy's values: the same libm calls)
        c, s = 0.0, 0.0
        for i in range(n):
            if not active[m, i]:
                continue
            if t_rel < plan.hold[p, i, m]:
                u[0, i], u[1, i] = plan.psi[p, i, m], plan.gamma[p, i, m]
            elif i == 0:
                u[0, i], u[1, i] = _goal_angles_at(pos[m, 0], st.goal[p, 0], gamma_max)
            else:
                if not trig:
                    c, s, trig = np.cos(psi[m, 0]), np.sin(psi[m, 0]), True
                u[0, i], u[1, i] = _slot_angles_at(pos[m, 0], c, s, st.offsets[p, i], pos[m, i], lookahead,
                                                   gamma_max)
        for i in range(n):      # after every UAV's guidance: the followers aim from the leader's start of step
            if active[m, i]:
                d_psi, new_gamma, mid_psi, mid_gamma = _coarse_angles(psi[m, i], gam[m, i], u[0, i], u[1, i],
                                                                      (dt, r_lim, q_lim, gamma_max))
                if here[m, i]:
                    vx, vy, vz = _memo_velocity(memo, m, i, st.speed[p, i], mid_psi, mid_gamma)
                    pos[m, i, 0], pos[m, i, 1], pos[m, i, 2] = _coarse_move(pos[m, i, 0], pos[m, i, 1],
                                                                            pos[m, i, 2], vx, vy, vz, dt)
                psi[m, i], gam[m, i] = wrap_angle(psi[m, i] + d_psi), new_gamma
                here[m, i] = here[m, i] and _squared(st.goal[p, i, 0], st.goal[p, i, 1], st.goal[p, i, 2],
                                                     pos[m, i, 0], pos[m, i, 1], pos[m, i, 2]) >= goal_r2


def search_rollouts(state: RolloutState, plan: RolloutPlan, choice=None, req=None, need=None, twin=None):
    """Fly every (env, UAV, candidate) of the search forward (the coarse model of baselines/search_model.py).

    Args:
        state, plan: see :class:`RolloutState`, :class:`RolloutPlan` (C-contiguous float64, bool alive).
        choice: None, or (P, N) int64, each UAV's chosen candidate (then against the chosen paths).
        req: None, or (P, N, M, K) float64 [m], thresholds per obstacle that let a roll-out stop early (not
            with ``choice``).
        need: None (all), or with ``choice`` (P, N) bool, the UAVs whose fr2 is wanted: the others' fr2 stay
            inf and they fly their chosen candidate only (the leader flies every candidate a UAV flies).
        twin: None, or (M,) int64 (not with ``choice``): for each candidate another (-1: none) that flies its first
            steps the same (the same manoeuvre held longer): a candidate is not flown over the steps it shares
            with its twin (:func:`_shared_steps`, per env: every UAV on the same target while it holds it, the
            same thresholds) and takes the twin's state and figures after them. A twin that has a twin itself
            is not used. Only work changes: the figures are the same, bit for bit, with any ``twin``.

    Returns:
        without ``choice``: (sep2 (P, N, M, K), fr2, d_goal (P, N, M)): least squared distance to each
        obstacle and to another UAV on the same candidate over (0, horizon] [m^2], distance to the own goal at
        step ``last`` (0 once arrived) [m]. With ``choice``: (fr2 (P, N, M), pair2 (P, N, N)): least squared
        distance to another UAV's chosen path, and between the chosen paths of each pair [m^2].

        With ``req`` (P, N, M, K), a threshold per obstacle, (sep2, fr2, d_goal, exact): ``exact`` (P, N, M)
        bool. A UAV whose distance to some obstacle falls below its ``req`` (``sqrt(sep2) < req``: it stays
        below, the minimum only falls) is not flown on (a follower: its leader is flown while a follower needs
        it) and is not ``exact``: its sep2 are the minima so far (one of them below its req) and its d_goal
        unknown (0). Once any UAV of a candidate is below, that candidate's fr2 stops (a formation manoeuvre
        needs every UAV above req). Every ``exact`` value and every ``fr2`` of a candidate with every alive UAV
        ``exact`` is the value without ``req``, bit for bit.
    """
    p, n, m = _check_rollout(state, plan, choice)
    k = state.obs_pos.shape[1]
    if choice is None:
        if need is not None:
            raise ValueError("search_rollouts: need picks the UAVs flown against the chosen paths: only with choice")
        out = (np.full((p, n, m, k), np.inf), np.full((p, n, m), np.inf), np.zeros((p, n, m)))
        if twin is None:
            twin = np.empty(0, np.int64)
        elif not (isinstance(twin, np.ndarray) and twin.shape == (m,) and twin.dtype == np.int64
                  and twin.flags.c_contiguous and ((twin >= -1) & (twin < m)).all()):
            raise ValueError(f"search_rollouts: twin must be a C-contiguous int64 array of shape ({m},) (M,) of "
                             f"candidate indices in [-1, {m}), got {getattr(twin, 'dtype', type(twin).__name__)} "
                             f"{np.shape(twin)}")
        if req is None:
            _fly(tuple(state), tuple(plan), np.empty((0, 0, 0, 0)), twin, out, np.empty((0, 0, 0), np.bool_))
            return out
        if not (isinstance(req, np.ndarray) and req.shape == (p, n, m, k) and req.dtype == np.float64
                and req.flags.c_contiguous):
            raise ValueError(f"search_rollouts: req must be a C-contiguous float64 array of shape {(p, n, m, k)} "
                             f"(P, N, M, K), got {getattr(req, 'dtype', type(req).__name__)} {np.shape(req)}")
        exact = np.ones((p, n, m), np.bool_)
        _fly(tuple(state), tuple(plan), req, twin, out, exact)
        return out + (exact,)
    if req is not None or twin is not None:
        raise ValueError("search_rollouts: req and twin are for the roll-outs against the obstacles, not with choice")
    need = np.ones((p, n), np.bool_) if need is None else need
    if not (isinstance(need, np.ndarray) and need.shape == (p, n) and need.dtype == np.bool_
            and need.flags.c_contiguous):
        raise ValueError(f"search_rollouts: need must be a C-contiguous bool array of shape {(p, n)} (P, N), got "
                         f"{getattr(need, 'dtype', type(need).__name__)} {np.shape(need)}")
    out = (np.full((p, n, m), np.inf), np.full((p, n, n), np.inf))
    _fly_against(tuple(state), tuple(plan), np.ascontiguousarray(choice, dtype=np.int64), need, out)
    return out


def _check_rollout(state: RolloutState, plan: RolloutPlan, choice=None):
    """(P, N, M) of a roll-out, or ValueError naming the array of another shape or dtype (the kernels do not
    check bounds: a short array would be read past its end)."""
    if np.ndim(plan.psi) != 3:
        raise ValueError(f"search_rollouts: plan.psi must be (P, N, M), got shape {np.shape(plan.psi)}")
    p, n, m = plan.psi.shape
    k = np.shape(state.obs_pos)[1] if np.ndim(state.obs_pos) == 3 else -1
    want = {"psi": (p, n), "gamma": (p, n), "speed": (p, n), "alive": (p, n), "pos": (p, n, 3), "goal": (p, n, 3),
            "offsets": (p, n, 3), "obs_pos": (p, k, 3), "obs_vel": (p, k, 3)}
    arrays = [(f"state.{f}", getattr(state, f), shape) for f, shape in want.items()]
    arrays += [("plan.gamma", plan.gamma, (p, n, m)), ("plan.hold", plan.hold, (p, n, m)),
               ("plan.horizon", plan.horizon, (p,)), ("plan.last", plan.last, (p,))]
    for name, a, shape in arrays:
        kind = np.bool_ if name == "state.alive" else np.int64 if name == "plan.last" else np.float64
        if not isinstance(a, np.ndarray) or a.shape != shape or a.dtype != kind or not a.flags.c_contiguous:
            raise ValueError(f"search_rollouts: {name} must be a C-contiguous {np.dtype(kind).name} array of shape "
                             f"{shape} (P, N, M = {p}, {n}, {m}), got {getattr(a, 'dtype', type(a).__name__)} "
                             f"{np.shape(a)}")
    if len(plan.params) != 7:
        raise ValueError(f"search_rollouts: plan.params must be 7 numbers (dt, r_lim, q_lim, gamma_max, "
                         f"goal_radius ** 2, lookahead, far), got {len(plan.params)}")
    if p and plan.last.min() < 0:
        raise ValueError(f"search_rollouts: plan.last must be >= 0 steps, got {plan.last.min()}")
    if choice is not None and (np.shape(choice) != (p, n) or np.any((np.asarray(choice) < 0)
                                                                   | (np.asarray(choice) >= m))):
        raise ValueError(f"search_rollouts: choice must be (P, N) = ({p}, {n}) candidate indices in [0, {m}), "
                         f"got shape {np.shape(choice)}")
    return p, n, m


@numba.njit(cache=True)
def _start(p, st, traj, active, memo):
    """Every candidate of env p at the start state: traj = (pos, psi, gamma, here), see :func:`_rollout_step`;
    every UAV active (the leader always: the followers' guidance reads it)."""
    pos, psi, gam, here = traj
    for m in range(psi.shape[0]):
        for i in range(psi.shape[1]):
            pos[m, i] = st.pos[p, i]
            psi[m, i], gam[m, i], here[m, i] = st.psi[p, i], st.gamma[p, i], st.alive[p, i]
            active[m, i] = True
    memo[:] = np.nan        # env p's speeds: nothing remembered


@numba.njit(cache=True)
def _trajectory_arrays(n_cand, n):
    return (np.empty((n_cand, n, 3)), np.empty((n_cand, n)), np.empty((n_cand, n)), np.empty((n_cand, n), np.bool_))


@numba.njit(cache=True)
def _shared_steps(p, a, b, plan, req, stops):
    """How many first steps candidate ``a`` of env p flies exactly as candidate ``b`` (0: none).

    Every UAV must hold the same target in both while either holds it (the test of :func:`_rollout_step`,
    ``(k - 1) dt < hold``), or have the same target and hold in both (then its guidance is the same function
    of the same state at every step); and with ``stops`` every threshold of ``req`` must be the same."""
    dt, n = plan.params[0], plan.psi.shape[1]
    shared = plan.last[p]
    for i in range(n):
        ha, hb = plan.hold[p, i, a], plan.hold[p, i, b]
        same = plan.psi[p, i, a] == plan.psi[p, i, b] and plan.gamma[p, i, a] == plan.gamma[p, i, b]
        if same and ha == hb:
            continue
        k = 0          # the steps k + 1 that both hold, on the same target
        while k < shared and (k * dt < ha) and (k * dt < hb) and same:
            k += 1
        if not (k * dt < ha or k * dt < hb):      # neither holds on: the same guidance from here (or from the start)
            continue
        shared = k
    if stops:
        for i in range(n):
            for o in range(req.shape[3]):
                if req[p, i, a, o] != req[p, i, b, o]:
                    return 0
    return shared


@numba.njit(cache=True)
def _fork(p, a, b, traj, flags, out):
    """Candidate ``a`` of env p takes candidate ``b``'s state and figures so far (they flew the same steps):
    traj (pos, psi, gamma, here), flags (active, memo, below, hurt) and out (sep2, fr2, d_goal) of :func:`_fly`."""
    pos, psi, gam, here = traj
    active, memo, below, hurt = flags
    sep2, fr2, d_goal = out
    pos[a], psi[a], gam[a], here[a] = pos[b], psi[b], gam[b], here[b]
    active[a], memo[a], below[a], hurt[a] = active[b], memo[b], below[b], hurt[b]
    sep2[p, :, a], fr2[p, :, a], d_goal[p, :, a] = sep2[p, :, b], fr2[p, :, b], d_goal[p, :, b]


@numba.njit(cache=True)
def _fly(state_t, plan_t, req, twin, out, exact):
    """:func:`search_rollouts` without ``choice``; ``req`` (P, N, M, K), or empty for no early stop; ``twin``
    (M,), or empty: see :func:`search_rollouts`."""
    st, plan = RolloutState(*state_t), RolloutPlan(*plan_t)
    sep2, fr2, d_goal = out
    stops = req.size > 0
    dt, far = plan.params[0], plan.params[6]
    n_env, n, n_cand = plan.psi.shape
    traj = _trajectory_arrays(n_cand, n)
    pos, here = traj[0], traj[3]
    u = np.empty((2, n))
    active = np.empty((n_cand, n), np.bool_)
    memo = np.empty((n_cand, n, 2, 5))
    below = np.empty((n_cand, n), np.bool_)      # some sqrt(sep2) < req already: the UAV rejects the candidate
    hurt = np.empty(n_cand, np.bool_)            # some UAV below: the candidate's fr2 is no longer read
    wake = np.zeros(n_cand, np.int64)            # > 0: the candidate is not flown until it takes its twin's state
    for p in range(n_env):
        _start(p, st, traj, active, memo)
        below[:], hurt[:] = False, False
        for m in range(twin.size):
            b = twin[m]
            wake[m] = _shared_steps(p, m, b, plan, req, stops) if b >= 0 and twin[b] < 0 else 0
            if wake[m] > 0:
                active[m] = False
        for k in range(1, plan.last[p] + 1):
            _rollout_step(p, k, st, plan, traj, u, active, memo)
            within = k * dt <= plan.horizon[p]
            t = k * dt
            for m in range(n_cand):
                if not active[m, 0]:
                    continue
                for i in range(n):
                    if not active[m, i]:
                        continue
                    if k == plan.last[p]:
                        d_goal[p, i, m] = np.sqrt(_squared(st.goal[p, i, 0], st.goal[p, i, 1], st.goal[p, i, 2],
                                                           pos[m, i, 0], pos[m, i, 1], pos[m, i, 2])) \
                            if here[m, i] else 0.0
                    if not (within and here[m, i]):
                        continue
                    for o in range(st.obs_pos.shape[1]):
                        d2 = _squared(st.obs_pos[p, o, 0] + st.obs_vel[p, o, 0] * t,
                                      st.obs_pos[p, o, 1] + st.obs_vel[p, o, 1] * t,
                                      st.obs_pos[p, o, 2] + st.obs_vel[p, o, 2] * t,
                                      pos[m, i, 0], pos[m, i, 1], pos[m, i, 2])
                        if d2 < sep2[p, i, m, o]:
                            sep2[p, i, m, o] = d2
                            # the caller's test, np.sqrt(sep2) >= req, on the running minimum: once false it
                            # stays false (tested where the minimum falls)
                            if stops and not below[m, i] and np.sqrt(d2) < req[p, i, m, o]:
                                below[m, i], hurt[m] = True, True
                    if n > 1 and not hurt[m]:   # the other UAVs on the same candidate; one gone is far
                        best = np.inf
                        for j in range(n):
                            if j != i:
                                xj, yj, zj = (pos[m, j, 0], pos[m, j, 1], pos[m, j, 2]) if here[m, j] else \
                                    (far, far, far)
                                best = min(best, _squared(xj, yj, zj, pos[m, i, 0], pos[m, i, 1], pos[m, i, 2]))
                        fr2[p, i, m] = min(fr2[p, i, m], best)
                if hurt[m]:
                    # a follower below stops; the leader once no alive UAV of the candidate still needs a figure
                    needed = st.alive[p, 0] and not below[m, 0]
                    for i in range(1, n):
                        if below[m, i]:
                            active[m, i] = False
                        needed = needed or (active[m, i] and st.alive[p, i])
                    active[m, 0] = needed
            for m in range(twin.size):
                if wake[m] == k:
                    _fork(p, m, twin[m], traj, (active, memo, below, hurt), out)
        if stops:
            for m in range(n_cand):
                for i in range(n):
                    exact[p, i, m] = not below[m, i]


@numba.njit(cache=True)
def _fly_against(state_t, plan_t, choice, need, out):
    st, plan = RolloutState(*state_t), RolloutPlan(*plan_t)
    fr2, pair2 = out
    dt, far = plan.params[0], plan.params[6]
    n_env, n, n_cand = plan.psi.shape
    traj = _trajectory_arrays(n_cand, n)
    pos, here = traj[0], traj[3]
    u = np.empty((2, n))
    active = np.empty((n_cand, n), np.bool_)
    memo = np.empty((n_cand, n, 2, 5))
    cx, cy, cz = np.empty(n), np.empty(n), np.empty(n)
    for p in range(n_env):
        _start(p, st, traj, active, memo)
        for m in range(n_cand):     # the UAVs not needed fly their chosen path only; the leader what they fly
            lead = need[p, 0] or choice[p, 0] == m
            for i in range(1, n):
                active[m, i] = need[p, i] or choice[p, i] == m
                lead = lead or active[m, i]
            active[m, 0] = lead
        for k in range(1, plan.last[p] + 1):
            _rollout_step(p, k, st, plan, traj, u, active, memo)
            if not k * dt <= plan.horizon[p]:
                continue
            for j in range(n):      # the chosen paths; a UAV gone is far
                c = choice[p, j]
                if here[c, j]:
                    cx[j], cy[j], cz[j] = pos[c, j, 0], pos[c, j, 1], pos[c, j, 2]
                else:
                    cx[j], cy[j], cz[j] = far, far, far
            for i in range(n):
                for j in range(n):
                    if j != i:
                        pair2[p, i, j] = min(pair2[p, i, j], _squared(cx[i], cy[i], cz[i], cx[j], cy[j], cz[j]))
                if not need[p, i]:
                    continue
                for m in range(n_cand):
                    if here[m, i]:
                        best = np.inf
                        for j in range(n):
                            if j != i:
                                best = min(best, _squared(cx[j], cy[j], cz[j], pos[m, i, 0], pos[m, i, 1],
                                                          pos[m, i, 2]))
                        fr2[p, i, m] = min(fr2[p, i, m], best)

def search_trajectories(state: RolloutState, plan: RolloutPlan):
    """The paths :func:`search_rollouts` flies: positions (P, S, M, N, 3) [m] and still-flying masks
    (P, S, M, N) after each step k = 1..S, S = ``plan.last.max()`` (an env's steps past its ``last``: nan, False)."""
    p, n, m = _check_rollout(state, plan)
    steps = int(plan.last.max(initial=0))
    pos, here = np.full((p, steps, m, n, 3), np.nan), np.zeros((p, steps, m, n), np.bool_)
    _trajectories(tuple(state), tuple(plan), pos, here)
    return pos, here


@numba.njit(cache=True)
def _trajectories(state_t, plan_t, pos_out, here_out):
    st, plan = RolloutState(*state_t), RolloutPlan(*plan_t)
    n_env, n, n_cand = plan.psi.shape
    traj = _trajectory_arrays(n_cand, n)
    u = np.empty((2, n))
    active = np.empty((n_cand, n), np.bool_)
    memo = np.empty((n_cand, n, 2, 5))
    for p in range(n_env):
        _start(p, st, traj, active, memo)
        for k in range(1, plan.last[p] + 1):
            _rollout_step(p, k, st, plan, traj, u, active, memo)
            pos_out[p, k - 1] = traj[0]
            here_out[p, k - 1] = traj[3]


# ---------------------------------------------------------------------------------------------------------
# The nominal guidance of the world state in one pass (guidance.py's array API), and Eq. (23).


@numba.njit(cache=True)
def _eq23_at(angle, angle_hat, k_tau, wrap):
    """Eq. (23) for one angle, ``x - k tau (x - x_hat)`` with the error wrapped for headings; ``k_tau`` is the
    product k tau (:func:`guidance_command` multiplies it first too) [rad]."""
    err = angle - angle_hat
    if wrap:
        err = wrap_angle(err)
    return angle - k_tau * err


@numba.vectorize(["float64(float64, float64, float64, boolean)"], cache=True)
def eq23_command(angle, angle_hat, k_tau, wrap):
    """Eq. (23) (:func:`_eq23_at`) as a ufunc: angles (...) [rad], ``k_tau`` = k tau, ``wrap`` a bool."""
    return _eq23_at(angle, angle_hat, k_tau, wrap)


@numba.njit(cache=True)
def _goal_hold_at(pos, goal, psi, gamma, gamma_max, freeze_radius):
    """The leader's nominal guidance (spec 5.12): :func:`_goal_angles_at`, the current (psi, gamma) held within
    ``freeze_radius`` (horizontal, > 0; else never) of the goal [rad]."""
    psi_g, gam_g = _goal_angles_at(pos, goal, gamma_max)
    if freeze_radius > 0 and np.hypot(goal[0] - pos[0], goal[1] - pos[1]) < freeze_radius:
        return psi, gamma
    return psi_g, gam_g


class NominalInputs(NamedTuple):
    """What :func:`nominal_cells` reads, M rows of N UAVs.

    Attributes:
        pos, goal: (M, N, 3) positions and goal points [m]; psi, gamma: (M, N) [rad]; speed: (M, N) [m/s]
            (read for the velocities only).
        offsets: (M, N, 3) slot offsets from the leader's slot, or (``NominalParams.from_slots``) the slots,
            whose leader's is subtracted here [m].
        alive: (M, N) bool, read with ``NominalParams.first_alive``; lead: (M,) int64, the leader (read without
            ``first_alive``).
    """

    pos: np.ndarray
    psi: np.ndarray
    gamma: np.ndarray
    speed: np.ndarray
    goal: np.ndarray
    offsets: np.ndarray
    alive: np.ndarray
    lead: np.ndarray


class NominalParams(NamedTuple):
    """Constants of :func:`nominal_cells`: gamma_max [rad], lookahead L_ah [m], freeze_radius [m] (<= 0: never
    freeze), from_slots, first_alive (see :class:`NominalInputs`), k_tau: (k_psi tau_psi, k_gamma tau_gamma) of
    Eq. (23) [-], read when ``NominalOutputs.u`` has rows."""

    gamma_max: float
    lookahead: float
    freeze_radius: float
    from_slots: bool
    first_alive: bool
    k_tau: tuple


class NominalOutputs(NamedTuple):
    """What :func:`nominal_cells` writes: lead (M,) int64, the leader (with ``NominalParams.first_alive`` the
    first alive UAV, 0 if none); psi, gamma (M, N) the nominal angles [rad]; u: (M, N, 2) their
    Eq. (23) setpoints [rad], vel_nom: (M, N, 3) their velocity, vel: (M, N, 3) the current velocity [m/s]
    (each written only if it has M rows: pass an empty (0, N, C) array for none)."""

    lead: np.ndarray
    psi: np.ndarray
    gamma: np.ndarray
    u: np.ndarray
    vel_nom: np.ndarray
    vel: np.ndarray


def nominal_cells(inp: NominalInputs, params: NominalParams, out: NominalOutputs) -> None:
    """The nominal guidance of M rows into ``out`` (spec 5.12, 5.7): the leader toward its goal held within the
    freeze radius (:func:`_goal_hold_at`), a follower toward its slot ``lookahead`` ahead of the leader's heading
    frame (:func:`_slot_angles_at`, the leader's cos / sin once a row); with one UAV it is its own leader. Then,
    if wanted, Eq. (23) (:func:`_eq23_at`) and the velocities (:func:`_velocity`)."""
    _nominal_cells(tuple(inp), tuple(params), tuple(out))


@numba.njit(cache=True)
def _nominal_cells(inp_t, params_t, out_t):
    inp, p, out = NominalInputs(*inp_t), NominalParams(*params_t), NominalOutputs(*out_t)
    m_rows, n = inp.psi.shape
    pos, off = inp.pos, inp.offsets
    k_psi, k_gam = p.k_tau
    for j in range(m_rows):
        ld = 0
        if p.first_alive:
            for i in range(n):
                if inp.alive[j, i]:
                    ld = i
                    break
        else:
            ld = inp.lead[j]
        out.lead[j] = ld
        psi_l = inp.psi[j, ld]
        c, s = (np.cos(psi_l), np.sin(psi_l)) if n > 1 else (0.0, 0.0)
        for i in range(n):
            if i == ld:
                a, g = _goal_hold_at(pos[j, i], inp.goal[j, i], inp.psi[j, i], inp.gamma[j, i], p.gamma_max,
                                     p.freeze_radius)
            else:
                if p.from_slots:
                    o = (off[j, i, 0] - off[j, ld, 0], off[j, i, 1] - off[j, ld, 1], off[j, i, 2] - off[j, ld, 2])
                else:
                    o = (off[j, i, 0], off[j, i, 1], off[j, i, 2])
                a, g = _slot_angles_at(pos[j, ld], c, s, o, pos[j, i], p.lookahead, p.gamma_max)
            out.psi[j, i], out.gamma[j, i] = a, g
            if out.u.shape[0]:
                out.u[j, i, 0] = _eq23_at(inp.psi[j, i], a, k_psi, True)
                out.u[j, i, 1] = _eq23_at(inp.gamma[j, i], g, k_gam, False)
            if out.vel_nom.shape[0]:
                out.vel_nom[j, i, 0], out.vel_nom[j, i, 1], out.vel_nom[j, i, 2] = _velocity(inp.speed[j, i], a, g)
            if out.vel.shape[0]:
                out.vel[j, i, 0], out.vel[j, i, 1], out.vel[j, i, 2] = _velocity(inp.speed[j, i], inp.psi[j, i],
                                                                                  inp.gamma[j, i])
