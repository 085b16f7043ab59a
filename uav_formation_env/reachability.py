"""Direct reachability test of an encounter (spec.md section 9): the avoidability label.

From a state, every UAV flies each of a small set of rate-limited manoeuvres against the
constant-velocity obstacles: turn at the Eq. (4) rate limit to a fixed heading offset (10 deg
steps all round), or climb / dive to a flight-path angle, then hold. The best manoeuvre's minimum
distance decides the label: ``feasible`` when it clears d_C by a margin, ``no_simple_escape`` when no
single manoeuvre of the set reaches d_C, ``marginal`` in between. ``no_simple_escape`` is not
"infeasible": a closed loop that chains turns, holds, climbs and dives can do better (29 of the 85
entries encounters_v0 called ``infeasible`` were flown without a loss, 27 of them by ``search``), so
the v1 suites name the level for what it measures; the v0 files keep ``infeasible`` (V0_LABELS).
It is a compiled forward simulation of the same dynamics as the core (its scalar Eq. 3-4 functions,
:func:`~uav_formation_env.dynamics.manoeuvre_separations`), exact for the model, and independent of the
margin S (which section 9 shows can be wrong).
"""

from __future__ import annotations

import numpy as np

from .dynamics import ManoeuvreArrays, StepParams, manoeuvre_extremes, manoeuvre_separations

LABELS = ("feasible", "marginal", "no_simple_escape")
#: The names the v0 suites were written with (same levels; the third was called ``infeasible``).
V0_LABELS = ("feasible", "marginal", "infeasible")


def manoeuvres(gamma_max, heading_step_deg=10.0):
    """The manoeuvre set: (M, 2) targets (heading offset, flight-path angle) [rad].

    Heading offsets -180 .. +180 deg in ``heading_step_deg`` steps at level flight (the 0 offset
    is "hold": the no-avoidance counterfactual, at index :func:`hold_index`), then climbs and dives to +-gamma_max and
    +-gamma_max / 2 holding the heading.
    """
    offs = np.radians(np.arange(-180.0, 180.0 + 1e-9, heading_step_deg))
    turns = np.stack([offs, np.zeros_like(offs)], -1)
    g = np.array([gamma_max, -gamma_max, gamma_max / 2, -gamma_max / 2])
    return np.concatenate([turns, np.stack([np.zeros(4), g], -1)])


def hold_index(heading_step_deg=10.0) -> int:
    """Index of the hold (no-avoidance) manoeuvre in :func:`manoeuvres` of the same heading step."""
    return int(round(180.0 / heading_step_deg))


def best_separation(uav_pos, uav_psi, uav_gamma, uav_speed, obs_pos, obs_vel, obs_mask, dynamics,
                    horizon, dt=0.5, uav_mask=None):
    """Minimum obstacle distance of every manoeuvre, flown by every UAV independently.

    A compiled forward simulation (:func:`~uav_formation_env.dynamics.manoeuvre_separations`, the
    core's Eq. 3-4 functions) of ``ceil(horizon / dt)`` Euler steps, the distances taken at every
    step's start and after the last.

    Args:
        uav_pos: (B, N, 3); uav_psi, uav_gamma, uav_speed: (B, N).
        obs_pos, obs_vel: (B, K, 3); obs_mask: (B, K) bool.
        dynamics: a DynamicsConfig (rate limits, time constants, gamma_max).
        horizon: seconds to fly (>= 0); dt: step of the forward simulation [s] (> 0).
        uav_mask: optional (B, N) bool, UAVs to test (others get +inf).

    Returns:
        (B, N, M) minimum distance to any real obstacle over the horizon [m]; manoeuvre order as
        in :func:`manoeuvres` (index :func:`hold_index` is the hold manoeuvre).

    Raises:
        ValueError: an array of another shape or not finite, ``horizon`` < 0 or ``dt`` <= 0 (or not finite).
    """
    if not (np.isfinite(horizon) and horizon >= 0 and np.isfinite(dt) and dt > 0):
        raise ValueError(f"best_separation: horizon must be >= 0 and dt > 0 (finite) [s], got horizon={horizon!r}, "
                         f"dt={dt!r}")
    arrays, params = _kernel_inputs("best_separation", uav_pos, uav_psi, uav_gamma, uav_speed, obs_pos, obs_vel,
                                    obs_mask, dynamics, dt, uav_mask)
    b, n = arrays.psi.shape
    man = arrays.targets
    best = np.empty((b, n, len(man)))
    manoeuvre_separations(arrays, params, int(np.ceil(horizon / dt)), best)
    return best


def best_and_hold(uav_pos, uav_psi, uav_gamma, uav_speed, obs_pos, obs_vel, obs_mask, dynamics, horizon, dt=0.5,
                  uav_mask=None):
    """Per UAV the best manoeuvre's and the hold manoeuvre's minimum obstacle distance, a horizon per env: bit for
    bit ``best.max(-1)`` and ``best[..., hold_index()]`` of :func:`best_separation` with env b's ``horizon[b]``, at
    a fraction of its cost (:func:`~uav_formation_env.dynamics.manoeuvre_extremes` drops the manoeuvres that can no
    longer be the best).

    Args:
        uav_pos .. uav_mask: as in :func:`best_separation`.
        horizon: (B,) seconds to fly per env (>= 0); dt: step of the forward simulation [s] (> 0).

    Returns:
        (best, hold): each (B, N) [m], +inf for UAVs outside ``uav_mask`` or with no real obstacle.

    Raises:
        ValueError: as :func:`best_separation`, or ``horizon`` not of shape (B,).
    """
    horizon = np.asarray(horizon, dtype=float)
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"best_and_hold: dt must be > 0 and finite [s], got {dt!r}")
    arrays, params = _kernel_inputs("best_and_hold", uav_pos, uav_psi, uav_gamma, uav_speed, obs_pos, obs_vel,
                                    obs_mask, dynamics, dt, uav_mask)
    b, n = arrays.psi.shape
    if horizon.shape != (b,) or not (np.isfinite(horizon).all() and (horizon >= 0).all()):
        raise ValueError(f"best_and_hold: horizon must be (B,) = ({b},) finite seconds >= 0, got {horizon!r}")
    steps = np.ceil(horizon / dt).astype(np.int64)   # best_separation's int(np.ceil(horizon / dt)) per env
    out = np.empty((2, b, n))
    manoeuvre_extremes(arrays, params, steps, hold_index(), out)
    return out[0], out[1]


def _kernel_inputs(fn, uav_pos, uav_psi, uav_gamma, uav_speed, obs_pos, obs_vel, obs_mask, dynamics, dt, uav_mask):
    """The checked, contiguous float64 / bool kernel inputs of :func:`best_separation` and :func:`best_and_hold`
    (``fn`` names the caller in the errors): (ManoeuvreArrays, StepParams)."""
    uav_pos, obs_pos = np.asarray(uav_pos), np.asarray(obs_pos)
    if uav_pos.ndim != 3 or obs_pos.ndim != 3:
        raise ValueError(f"{fn}: uav_pos must be (B, N, 3) and obs_pos (B, K, 3), got {uav_pos.shape} and "
                         f"{obs_pos.shape}")
    b, n, k = uav_pos.shape[0], uav_pos.shape[1], obs_pos.shape[1]
    if uav_mask is None:
        uav_mask = np.ones((b, n), bool)
    arrays = {"uav_pos": (uav_pos, (b, n, 3)), "uav_psi": (uav_psi, (b, n)), "uav_gamma": (uav_gamma, (b, n)),
              "uav_speed": (uav_speed, (b, n)), "uav_mask": (uav_mask, (b, n)), "obs_pos": (obs_pos, (b, k, 3)),
              "obs_vel": (obs_vel, (b, k, 3)), "obs_mask": (obs_mask, (b, k))}
    flat = {}
    for name, (x, shape) in arrays.items():
        x = np.asarray(x)
        if x.shape != shape:
            raise ValueError(f"{fn}: {name} must have shape {shape}, got {x.shape}")
        flat[name] = np.ascontiguousarray(x, dtype=bool if name.endswith("mask") else float)
        if not name.endswith("mask") and not np.isfinite(flat[name]).all():
            raise ValueError(f"{fn}: {name} must be finite (no NaN or inf)")
    man = manoeuvres(dynamics.gamma_max)
    arrays = ManoeuvreArrays(flat["uav_pos"], flat["uav_psi"], flat["uav_gamma"], flat["uav_speed"],
                             flat["uav_mask"], flat["obs_pos"], flat["obs_vel"], flat["obs_mask"], man)
    params = StepParams(float(dynamics.tau_psi), float(dynamics.tau_gamma), float(dynamics.r_lim),
                        float(dynamics.q_lim), float(dt), float(dynamics.gamma_max))
    return arrays, params


def label(best_min_distance, d_c, margin_frac=0.05):
    """Avoidability label index per row: 0 feasible, 1 marginal, 2 no_simple_escape (see LABELS).

    Args:
        best_min_distance: (...,) best minimum distance over the manoeuvres [m].
        d_c: collision radius; margin_frac: feasible needs ``> d_c * (1 + margin_frac)``.
    """
    return np.where(best_min_distance > d_c * (1 + margin_frac), 0,
                    np.where(best_min_distance > d_c, 1, 2))
