"""Formation shapes, slot positions and formation error (Fig. 10, spec 5.12).

Slot offsets are (forward, left, up) in metres in the leader's heading frame; slot 0 is the
leader at the origin. Every shape is built so that the nearest neighbours are ``spacing`` apart.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .dynamics import _slot_gufunc, formation_slots, slot_point  # noqa: F401  (compiled in dynamics: the cache rule)
from .geometry import norm

#: Shapes that exist for one formation size only.
FIXED_SIZE = {"triangle": 3, "obtuse120": 3, "diamond": 4, "single": 1}
SHAPES = ("triangle", "obtuse120", "line_abreast", "echelon_left", "echelon_right", "v", "diamond",
          "single")


def _v_offsets(n, spacing, half_angle):
    """Leader at the apex, wingmen alternating left/right along two arms ``half_angle`` off aft."""
    out = np.zeros((n, 3))
    for i in range(1, n):
        rank = (i + 1) // 2
        side = 1.0 if i % 2 == 1 else -1.0
        out[i] = [-rank * spacing * np.cos(half_angle), side * rank * spacing * np.sin(half_angle), 0.0]
    return out


def slot_offsets(shape, n, spacing):
    """Slot offsets of an n-UAV formation.

    Shapes:
        ``triangle``: Fig. 10 read as equilateral (spec A18): UAV 2 left-rear, UAV 3 right-rear,
        30 deg off the backward axis, all pairs ``spacing`` apart (n = 3). ``obtuse120``: the
        other reading of Fig. 10, wingmen 30 deg off the lateral axis (n = 3). ``v``: a V of any
        size with 30 deg arms (n >= 1; equals ``triangle`` for n = 3). ``line_abreast``: all
        abreast, alternating left/right of the leader. ``echelon_left`` / ``echelon_right``: a
        45 deg diagonal behind the leader. ``diamond``: leader, two wingmen, one tail (n = 4).
        ``single``: one UAV.

    Returns:
        (n, 3) offsets [m].

    Raises:
        ValueError: unknown shape, bad n for the shape, or spacing <= 0.
    """
    if shape not in SHAPES:
        raise ValueError(f"formation shape must be one of {SHAPES}, got {shape!r}")
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"formation size n must be an integer >= 1, got {n!r}")
    if not spacing > 0:
        raise ValueError(f"formation spacing must be > 0 m, got {spacing!r}")
    if shape in FIXED_SIZE and n != FIXED_SIZE[shape]:
        raise ValueError(f"formation shape {shape!r} needs n = {FIXED_SIZE[shape]}, got {n}")
    if shape in ("triangle", "v"):
        return _v_offsets(n, spacing, np.deg2rad(30.0))
    if shape == "obtuse120":
        return _v_offsets(n, spacing, np.deg2rad(60.0))
    if shape == "line_abreast":
        return _v_offsets(n, spacing, np.deg2rad(90.0))
    if shape in ("echelon_left", "echelon_right"):
        side = 1.0 if shape == "echelon_left" else -1.0
        i = np.arange(n)[:, None]
        return i * spacing * np.array([[-np.sqrt(0.5), side * np.sqrt(0.5), 0.0]])
    if shape == "diamond":
        h = spacing * np.cos(np.deg2rad(30.0))
        return np.array([[0, 0, 0], [-h, spacing / 2, 0], [-h, -spacing / 2, 0], [-2 * h, 0, 0]], float)
    return np.zeros((1, 3))


def slot_positions(leader_pos, leader_psi, offsets):
    """World positions of the slots, ``p_L + R(psi_L) o`` (spec 5.12; :func:`slot_point` per slot).

    Args:
        leader_pos: (..., 3) leader position [m].
        leader_psi: (...,) leader heading [rad].
        offsets: (..., N, 3) slot offsets (forward, left, up) [m].

    Returns:
        (..., N, 3) slot positions [m] (float64).

    Raises:
        ValueError: leader_pos or offsets without a last axis of 3.
    """
    leader_pos, offsets = np.asarray(leader_pos, dtype=float), np.asarray(offsets, dtype=float)
    if leader_pos.shape[-1:] != (3,) or offsets.ndim < 2 or offsets.shape[-1] != 3:
        # the gufunc only checks that the two last axes agree
        raise ValueError(f"slot_positions: leader_pos must have shape (..., 3) and offsets (..., N, 3), got "
                         f"{leader_pos.shape} and {offsets.shape}")
    return _slot_gufunc(leader_pos, leader_psi, offsets)


def formation_error(uav_pos, leader_psi, offsets):
    """Distance of every UAV from its slot, the leader (slot 0) defining the frame [m].

    Args:
        uav_pos: (..., N, 3) positions; index 0 is the leader.
        leader_psi: (...,) leader heading [rad].
        offsets: (..., N, 3) slot offsets.

    Returns:
        (..., N) slot errors (0 for the leader).
    """
    slots = slot_positions(uav_pos[..., 0, :], leader_psi, offsets)
    return np.linalg.norm(uav_pos - slots, axis=-1)


def shape_error(uav_pos, offsets, alive=None, nominal=None, distances=None):
    """Formation shape error per UAV: mean |d_ij - d0_ij| over the other UAVs [m].

    d_ij are the current and d0_ij the nominal (slot) distances, so the error is blind to where
    the formation is and which way it points: a formation that turns or translates rigidly,
    as command sharing makes it (Remark 3.3), has zero error; a split UAV has a large one.

    Args:
        uav_pos: (..., N, 3) positions; offsets: (..., N, 3) slot offsets.
        alive: optional (..., N) bool; UAVs not alive neither have nor cause an error.
        nominal: optional (..., N, N) precomputed slot distances d0 (they are constant).
        distances: optional (..., N, N) current UAV-UAV distances (any value where a pair is not
            alive, e.g. the core's separations), so they are not computed twice.

    Returns:
        (..., N) float64 errors (0 for a UAV with no alive partner); one compiled pass (:func:`_shape_errors`).
    """
    d = distances if distances is not None else norm(uav_pos[..., :, None, :] - uav_pos[..., None, :, :])
    d0 = nominal if nominal is not None else norm(offsets[..., :, None, :] - offsets[..., None, :, :])
    n = np.shape(uav_pos)[-2]
    d, d0 = np.asarray(d, dtype=float), np.asarray(d0, dtype=float)
    alive = np.ones((n,), bool) if alive is None else np.asarray(alive, dtype=bool)
    lead = alive.shape[:-1]
    if not d.shape[:-2] == d0.shape[:-2] == lead:  # (the env's arrays match: no broadcast to work out)
        lead = np.broadcast_shapes(d.shape[:-2], d0.shape[:-2], lead)
    m = math.prod(lead)

    def flat(x, tail):  # (M,) + tail, C-contiguous (no copy for the env's own arrays)
        if x.shape != lead + tail:
            x = np.broadcast_to(x, lead + tail)
        return np.ascontiguousarray(x).reshape((m,) + tail)

    out = np.empty((m, n))
    # the order of the sum over the other UAVs as NumPy's reduce_last added them, for the same last bits: a
    # (..., N, N) array of more than 64 values in order along a leading axis, of at most 64 each row pairwise
    _shape_errors(flat(d, (n, n)), flat(d0, (n, n)), flat(alive, (n,)), m * n * n <= 64, out)
    return out.reshape(lead + (n,))


@numba.njit(cache=True)
def _pairwise_sum(x):
    """NumPy's pairwise sum of a contiguous row of at most 128 values (``np.add.reduce`` along it): in order below
    8 values, else 8 running sums combined as a tree, the rest added in order."""
    n = x.shape[0]
    if n < 8:
        res = 0.0
        for i in range(n):
            res += x[i]
        return res
    r = x[:8].copy()
    i = 8
    while i < n - n % 8:
        for j in range(8):
            r[j] += x[i + j]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += x[i]
        i += 1
    return res


@numba.njit(cache=True)
def _shape_errors(d, d0, alive, pairwise, out):
    """``out[b, i]``: mean ``|d[b, i, j] - d0[b, i, j]|`` over the UAVs ``j != i`` alive with ``i`` (0 with none),
    d, d0 (M, N, N), alive (M, N); the sum over j in order, or with ``pairwise`` :func:`_pairwise_sum`'s."""
    n_env, n = alive.shape
    e = np.empty(n)
    for b in range(n_env):
        for i in range(n):
            cnt = 0
            for j in range(n):
                pair = j != i and alive[b, i] and alive[b, j]
                e[j] = abs(d[b, i, j] - d0[b, i, j]) if pair else 0.0
                cnt += pair
            if pairwise:
                total = _pairwise_sum(e)
            else:
                total = 0.0
                for j in range(n):
                    total += e[j]
            out[b, i] = total / cnt if cnt > 0 else 0.0
