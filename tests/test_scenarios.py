"""Every paper scenario meets the outcome checks of spec.md section 7 (with its tolerances)."""

import numpy as np
import pytest

from baselines import expert
from baselines.expert import ExpertConfig
from training.paper_checks import REFERENCES, scenario_checks
from training.simulate import run_scenario
from uav_formation_env import make_scenario, scenario_names


@pytest.mark.parametrize("name", scenario_names())
def test_scenario_checks_pass(name, paper_runs):
    refs = {r: paper_runs[r] for r in REFERENCES.get(name, ())}
    failed = [f"{c.name}: {c.figure}" for c in scenario_checks(name, paper_runs[name], refs)
              if not c.passed]
    assert not failed, failed


@pytest.mark.parametrize("name", scenario_names())
def test_separation_recomputed_from_positions(name, paper_runs):
    """Independent of the logged distances: recompute every UAV-obstacle distance."""
    tr = paper_runs[name]
    d = np.linalg.norm(tr["uav_pos"][:, :, None] - tr["obs_pos"][:, None], axis=-1)
    assert d.min() > make_scenario(name).sensor.d_c
    # obstacles fly straight at constant velocity (Assumption 1)
    np.testing.assert_allclose(np.diff(tr["obs_pos"], axis=0) / tr["dt"], tr["obs_vel"][1:], atol=1e-6)


def test_iv_b_matches_the_paper_narrative(paper_runs):
    """Sec. IV-B: obstacle 1 avoided first, then obstacle 2, by right turns, formation kept."""
    tr = paper_runs["paper_iv_b"]
    dec = np.argwhere(tr["decide"])
    t_dec = {(i, k): tr["t"][s] for s, i, k in dec[::-1]}  # first decision per pair
    assert t_dec[(0, 0)] < t_dec[(0, 1)]
    assert (tr["uav_psi"][:, 0].min() < np.radians(-30)) and (tr["uav_psi"][:, 0].max() < np.radians(15))
    assert tr["n_intervals"].max() >= 2


def test_split_in_iv_d(paper_runs):
    """Sec. IV-D (spec A20): UAV 2 splits to the left, UAVs 1 and 3 stay together to the right."""
    tr = paper_runs["paper_iv_d"]
    assert tr["split"].any(0).tolist() == [False, True, False]
    assert tr["uav_psi"][:, 1].max() > np.radians(15) > np.radians(-15) > tr["uav_psi"][:, 0].min()
    d13 = tr["d_uav"][:, 0, 2]
    assert d13.min() >= 0.95 * 3600 and d13.max() <= 1.10 * 3600


@pytest.mark.slow
def test_rotate_sigma_ablation_fails_left_back():
    """Regression guard for spec A12: the paper-literal sigma rotation mishandles overtaking.

    Turning the heading left by sigma rotates w to the right for an overtaking obstacle, so sigma
    grows and the formation turns about instead of turning right as the exact solver does.
    """
    tr = run_scenario("paper_left_back", ExpertConfig(heading_solver="rotate_sigma"))
    checks = {c.name: c for c in scenario_checks("paper_left_back", tr)}
    assert not all(c.passed for c in checks.values())
    assert not checks["left tangent chosen, heading turns right (A12)"].passed
    assert np.abs(tr["uav_psi"]).max() > np.radians(90)  # the formation turns about


@pytest.mark.slow
def test_shared_detection_is_what_makes_iv_d_split():
    """Spec A17: with per-UAV detection the leader turns first, the others copy, nobody splits."""
    tr = run_scenario("paper_iv_d", ExpertConfig(shared_detection=False))
    dec = np.argwhere(tr["decide"])
    assert len(dec) >= 2 and (tr["turn_dir"][dec[:, 0], dec[:, 1]] == -1).all()  # all go right
    assert not tr["split"].any()
    assert tr["d_obs"].min() > 2900.0


# in this file so that it shares the session's unit_vertical run with the checks above (one pytest-xdist worker)
def test_vertical_tie_goes_up_and_planes_are_reported(paper_runs):
    tr = paper_runs["unit_vertical"]
    s, i, _ = np.argwhere(tr["decide"])[0]
    assert tr["plane"][s, i] == expert.V and tr["side_v"][s, i] == 0
    assert tr["uav_pos"][:, 0, 2].max() > 500.0
    assert set(np.unique(tr["plane"])) <= {-1, expert.H, expert.V, expert.BOTH}
