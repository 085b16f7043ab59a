"""Formation shapes, slot positions and formation error (Fig. 10, spec 5.12).

Slot offsets are (forward, left, up) in metres in the leader's heading frame; slot 0 is the
leader at the origin. Every shape is built so that the nearest neighbours are ``spacing`` apart.
"""

from __future__ import annotations

import numpy as np

from .dynamics import _slot_gufunc, formation_slots, slot_point  # noqa: F401  (compiled in dynamics: the cache rule)
from .geometry import norm, off_diagonal, reduce_last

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
        (..., N) errors (0 for a UAV with no alive partner).
    """
    d = distances if distances is not None else norm(uav_pos[..., :, None, :] - uav_pos[..., None, :, :])
    d0 = nominal if nominal is not None else norm(offsets[..., :, None, :] - offsets[..., None, :, :])
    n = uav_pos.shape[-2]
    pair = off_diagonal(n)
    if alive is not None:
        pair = pair & alive[..., :, None] & alive[..., None, :]
    cnt = reduce_last(np.add, pair)
    total = reduce_last(np.add, np.where(pair, np.abs(d - d0), 0.0))
    return np.where(cnt > 0, total / np.maximum(cnt, 1), 0.0)
