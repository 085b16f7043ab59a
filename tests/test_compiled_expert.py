"""The compiled expert (issue 14) against the NumPy expert's recorded decisions.

``tests/data/expert_decisions.npz`` was recorded by ``benchmarks/record_expert_decisions.py`` at 4afa439,
the commit before the cone analysis, ``friendly_conflicts`` and ``reenters`` were compiled: NumPy code, not
the code under test. The compiled rules sum their 3-vector norms in another order than NumPy's einsum, so
the bar is the issue's: every decision the same, UAV positions within 1e-6 m.
"""

from pathlib import Path

import numpy as np
import pytest

from benchmarks.record_expert_decisions import DECISIONS, PAPER, RUNS, fly

REF = Path(__file__).parent / "data" / "expert_decisions.npz"
POS_TOL = 1e-6  # [m]
#: the paper scenario of the default run, and its decisions: detection at ~1,170, completion at ~2,470
SHORT, SHORT_DECISIONS = "paper_right_front", 2600


@pytest.fixture(scope="module")
def ref():
    with np.load(REF) as f:
        return {k: f[k] for k in f.files}


def _check(ref, name, decisions=None):
    """Fly run ``name`` of RUNS (its first ``decisions``, or as many as recorded): every decision equal at every
    step (the first differing step named), positions within POS_TOL."""
    make, _, pos_every = RUNS[name]
    n = ref[f"{name}/plane"].shape[0] if decisions is None else decisions
    got = fly(make(), n, pos_every)
    assert got["plane"].shape[0] == n, f"{name}: {got['plane'].shape[0]} decisions, expected {n}"
    for key in DECISIONS:
        bad = np.flatnonzero((got[key] != ref[f"{name}/{key}"][:n]).reshape(n, -1).any(-1))
        assert bad.size == 0, f"{name}: {key} differs first at decision {bad[:1]}"
    pos_ref, pos_got = ref[f"{name}/uav_pos"], got["uav_pos"]
    if decisions is not None:  # the snapshots within those decisions (the recorded end state is later)
        pos_ref, pos_got = pos_ref[:n // pos_every], pos_got[:n // pos_every]
    assert pos_got.shape == pos_ref.shape
    err = np.abs(pos_got - pos_ref).max()
    assert err <= POS_TOL, f"{name}: positions differ by {err} m"


def test_the_reference_holds_decisions_that_change():
    """The recorded runs avoid, on both sides, and the friendly guard acts: the comparison checks choices."""
    with np.load(REF) as f:
        enc, paper = (f[k].astype(bool) for k in ("encounters/episode", f"{SHORT}/episode"))
        paper = paper[:SHORT_DECISIONS]
        assert enc.any(-1).sum() > 1000 and f["encounters/friendly_guard"].max() >= 0
        assert set(np.unique(f["encounters/side_h"][enc])) == {0, 1}
        assert paper.any() and not paper[-1].any()         # the short paper run completes its avoidance


def test_random_encounters_decide_as_the_numpy_expert(ref):
    """40 encounters_v1 entries (B = 40), 150 decisions."""
    _check(ref, "encounters")


def test_a_paper_scenario_decides_as_the_numpy_expert(ref):
    """The first 2,600 decisions of paper_right_front (detection, avoidance and completion); every paper
    flight in the slow test."""
    _check(ref, SHORT, SHORT_DECISIONS)


@pytest.mark.slow
@pytest.mark.parametrize("name", PAPER)
def test_every_paper_flight_decides_as_the_numpy_expert(ref, name):
    """Every paper scenario's whole flight (about 45 s each)."""
    _check(ref, name)
