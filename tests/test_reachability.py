"""The reachability test's compiled forward simulation (``reachability.best_separation``, spec section 9)."""

import math

import numpy as np
import pytest

from uav_formation_env.batch_env import random_config
from uav_formation_env.dynamics import attitude_rates, euler_step
from uav_formation_env.reachability import best_separation, hold_index, manoeuvres

DYN = random_config().dynamics


def numpy_best_separation(uav_pos, uav_psi, uav_gamma, uav_speed, obs_pos, obs_vel, obs_mask, dynamics, horizon,
                          dt=0.5, uav_mask=None):
    """The forward simulation as the array API writes it (the NumPy loop over time the kernel replaced)."""
    man = manoeuvres(dynamics.gamma_max)
    m = len(man)
    pos = np.repeat(uav_pos[:, :, None, :], m, axis=2)
    psi = np.repeat(uav_psi[:, :, None], m, axis=2)
    gam = np.repeat(uav_gamma[:, :, None], m, axis=2)
    speed = np.repeat(uav_speed[:, :, None], m, axis=2)
    target_psi = uav_psi[:, :, None] + man[:, 0]
    target_gam = np.broadcast_to(man[:, 1], gam.shape)
    opos, ovel, valid = obs_pos[:, None, None], obs_vel[:, None, None], obs_mask[:, None, None, :]
    best = np.full(pos.shape[:3], np.inf)
    for s in range(int(np.ceil(horizon / dt)) + 1):
        d = np.sqrt(np.sum((opos + ovel * (s * dt) - pos[..., None, :]) ** 2, axis=-1))
        best = np.minimum(best, np.where(valid, d, np.inf).min(-1, initial=np.inf))
        psi_dot, gam_dot = attitude_rates(target_psi, target_gam, psi, gam, dynamics.tau_psi, dynamics.tau_gamma,
                                          dynamics.r_lim, dynamics.q_lim)
        pos, psi, gam, _ = euler_step(pos, psi, gam, speed, psi_dot, gam_dot, dt, dynamics.gamma_max)
    return best if uav_mask is None else np.where(uav_mask[..., None], best, np.inf)


def _random_inputs(rng):
    b, n, k = rng.integers(1, 4), rng.integers(1, 4), rng.integers(0, 4)
    return (rng.normal(0, 2000, (b, n, 3)), rng.uniform(-4, 4, (b, n)), rng.uniform(-0.3, 0.3, (b, n)),
            rng.uniform(30, 70, (b, n)), rng.normal(0, 2000, (b, k, 3)), rng.normal(0, 40, (b, k, 3)),
            rng.random((b, k)) < 0.7)


@pytest.mark.parametrize("seed", range(12))
def test_compiled_forward_simulation_is_the_array_api_bit_for_bit(seed):
    """The kernel calls the core's scalar Eq. 3-4 functions: the distances are exactly those of the NumPy loop
    over ``attitude_rates`` and ``euler_step`` (padded obstacles, untested UAVs, K = 0 and odd steps included)."""
    rng = np.random.default_rng(seed)
    args = _random_inputs(rng)
    mask = rng.random(args[1].shape) < 0.7 if seed % 2 else None
    horizon, dt = float(rng.uniform(0, 80)), (0.5, 1.0, 0.3)[seed % 3]
    got = best_separation(*args, DYN, horizon, dt=dt, uav_mask=mask)
    np.testing.assert_array_equal(got, numpy_best_separation(*args, DYN, horizon, dt=dt, uav_mask=mask))
    assert got.shape == args[1].shape + (len(manoeuvres(DYN.gamma_max)),)


def test_hand_values_of_a_head_on_encounter():
    """A static obstacle 1,000 m dead ahead, 30 s at 56 m/s: holding the course runs into it (0 m at t = 1000/56),
    turning away keeps more; an obstacle that is not real counts as none (+inf)."""
    pos, psi, gam, speed = np.zeros((1, 1, 3)), np.zeros((1, 1)), np.zeros((1, 1)), np.full((1, 1), 56.0)
    obs_pos, obs_vel = np.array([[[1000.0, 0.0, 0.0]]]), np.zeros((1, 1, 3))
    best = best_separation(pos, psi, gam, speed, obs_pos, obs_vel, np.ones((1, 1), bool), DYN, 30.0, dt=0.5)[0, 0]
    hold = hold_index()
    step_miss = abs(1000.0 - 56.0 * 0.5 * round(1000.0 / 28.0))  # the nearest sample of the straight flight
    assert best[hold] == pytest.approx(step_miss, abs=1e-9)
    assert best.max() > 500.0 and best.argmax() != hold
    assert (best <= 1000.0).all()  # no manoeuvre starts farther than the start
    none = best_separation(pos, psi, gam, speed, obs_pos, obs_vel, np.zeros((1, 1), bool), DYN, 30.0)
    assert np.isinf(none).all()
    assert (best_separation(pos, psi, gam, speed, obs_pos, obs_vel, np.ones((1, 1), bool), DYN, 0.0) == 1000.0).all()


def test_bad_input_is_refused_naming_the_field():
    rng = np.random.default_rng(0)
    args = list(_random_inputs(rng))
    b, n = args[1].shape
    with pytest.raises(ValueError, match=r"best_separation: uav_gamma must have shape"):
        best_separation(*args[:2], np.zeros((b, n + 1)), *args[3:], DYN, 10.0)
    with pytest.raises(ValueError, match=r"best_separation: uav_mask must have shape"):
        best_separation(*args, DYN, 10.0, uav_mask=np.ones(n, bool))
    nan = args[0].copy()
    nan[0, 0, 1] = math.nan
    with pytest.raises(ValueError, match="best_separation: uav_pos must be finite"):
        best_separation(nan, *args[1:], DYN, 10.0)
    with pytest.raises(ValueError, match=r"horizon must be >= 0 and dt > 0"):
        best_separation(*args, DYN, -1.0)
    with pytest.raises(ValueError, match=r"horizon must be >= 0 and dt > 0"):
        best_separation(*args, DYN, 10.0, dt=0.0)
    with pytest.raises(ValueError, match=r"uav_pos must be \(B, N, 3\)"):
        best_separation(args[0][0], *args[1:], DYN, 10.0)
