"""Cone analysis (spec 5.4-5.8): the joint heading solved cell by cell equals the whole-batch solve."""

import numpy as np
import pytest

from uav_formation_env.cones import H, analyze_cones, joint_heading_change, relative_geometry
from uav_formation_env.config import DynamicsConfig
from uav_formation_env.state import initial_state


def _random_state(rng, b, n, k):
    """B envs of N UAVs near the origin with K obstacles 3-9 km away, some slots empty."""
    pos = rng.uniform(-800.0, 800.0, (b, n, 3)) * [1.0, 1.0, 0.1]
    ang, dist = rng.uniform(-1.0, 1.0, (b, k)), rng.uniform(3200.0, 9000.0, (b, k))
    obs = np.stack([dist * np.cos(ang), dist * np.sin(ang), rng.uniform(-200.0, 200.0, (b, k))], -1)
    vel = rng.uniform(-60.0, 60.0, (b, k, 3)) * [1.0, 1.0, 0.05]
    mask = rng.random((b, k)) < 0.8
    return initial_state(pos, rng.uniform(-0.5, 0.5, (b, n)), rng.uniform(-0.05, 0.05, (b, n)),
                         np.full((b, n), 56.0), obs, vel, mask, np.tile([[30000.0, 0.0, 0.0]], (b, 1)),
                         np.zeros((b, n, 3)))


def test_joint_heading_on_the_blocked_cells_only_equals_the_whole_batch_solve():
    """analyze_cones solves the joint heading only where >= 2 cones are to be cleared; the result is
    the 5.6 change elsewhere and the solver's answer there, as if it had solved every cell."""
    rng = np.random.default_rng(11)
    b, n, k = 40, 3, 4
    dyn = DynamicsConfig()
    state = _random_state(rng, b, n, k)
    geo = relative_geometry(state)
    avoiding = rng.random((b, n, k)) < 0.6
    block = rng.random((b, n, k)) < 0.5
    d_c, d_g = 2900.0, 3045.0
    paper = analyze_cones(state, geo, avoiding, d_c, d_g, dyn)
    got = analyze_cones(state, geo, avoiding, d_c, d_g, dyn, block=block)

    use = block & state.obs_mask[:, None, :]
    multi = use.sum(-1) >= 2
    assert 0 < multi.sum() < multi.size                    # both kinds of cell are in the batch
    joint, found = joint_heading_change(geo.r[..., :2], np.broadcast_to(state.obs_vel[:, None, :, :2], (b, n, k, 2)),
                                        state.uav_speed * np.cos(state.uav_gamma), state.uav_psi,
                                        use & multi[..., None], d_g)
    expect = np.where(found & multi, joint, paper.delta[H])
    assert (np.abs(expect - paper.delta[H]) > 1e-3).sum() >= 10   # the joint solve changes some cells
    np.testing.assert_allclose(got.delta[H], expect, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(got.reach[H], paper.reach[H] | (found & multi))
    np.testing.assert_array_equal(got.delta[H][:, ~multi], paper.delta[H][:, ~multi])


def test_bad_cell_masks_are_named():
    """analyze_cones names a mask that does not broadcast to (B, N, K) (the compiled kernel reads every cell)."""
    rng = np.random.default_rng(2)
    state = _random_state(rng, 3, 2, 4)
    geo = relative_geometry(state)
    with pytest.raises(ValueError, match=r"avoiding must broadcast to \(B, N, K\) = \(3, 2, 4\), got \(3, 2, 5\)"):
        analyze_cones(state, geo, np.ones((3, 2, 5), bool), 2900.0, 3045.0, DynamicsConfig())
    with pytest.raises(ValueError, match=r"block must broadcast to .* got \(3, 4\)"):
        analyze_cones(state, geo, np.ones((3, 1, 4), bool), 2900.0, 3045.0, DynamicsConfig(), block=np.ones((3, 4)))

