"""A decision's one compiled pass over its physics substeps (``dynamics.decision_substeps``) against the
core's single step (``FormationSim.step``) flown substep by substep: the same state, delay buffer included."""

import numpy as np
import pytest

from uav_formation_env import dynamics as dyn
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.scenarios import make_scenario
from uav_formation_env.state import HISTORY_FIELDS


@pytest.mark.parametrize("delay_s", [0.0, 0.2, 0.75])  # no buffer; H = 4 < 10 substeps; H = 15 > 10
def test_the_pass_is_the_core_step_substep_by_substep(delay_s):
    failure = {} if delay_s else {"failure_t": 0.0}  # (a failure with a delay is not supported)
    cfg = make_scenario("paper_iv_b", decision_interval=10, delay_s=delay_s, turn_rate=np.radians(3.0), **failure)
    env = BatchedEnv("paper_iv_b", 3, config=cfg)
    env.reset(seeds=[0, 1, 2], observe=False)
    a = np.zeros((3, env.n_max, 2))
    a[..., 0], a[..., 1] = 0.4, -0.2
    env.step(a, observe=False)  # the buffer holds a decision of its own
    st = env.state
    obs_pos, alive = st.obs_pos.copy(), st.alive.copy()
    obs_pos[1, 0] = st.uav_pos[1, 1] + [100.0, 0.0, 0.0]  # env 1 loses separation in its first substep
    alive[2] = False  # env 2 ended before: frozen
    env.state = st = st.evolve(obs_pos=obs_pos, alive=alive)
    _, _, _, _, info = env.step(a, observe=False)
    assert info["lost_separation"][1].any() and not env.state.alive[1:].any() and env.state.alive[0].any()
    moved = np.array([10, 1, 0])
    assert np.array_equal(env.state.t - st.t, moved)

    ref, sim = st, env.sim
    for s in range(10):
        seen = sim.observed(ref)
        u = dyn.rate_setpoints(seen.uav_psi, seen.uav_gamma, a * st.alive[..., None], env.scale)
        ref = sim.step(ref, u, env._turn, moving=s < moved).state
    ref = ref.evolve(alive=env.state.alive)
    got = env.state
    for name in ("t", "uav_pos", "uav_psi", "uav_gamma", "psi_rate", "gamma_rate", "obs_pos", "obs_vel", "alive"):
        assert np.array_equal(getattr(got, name), getattr(ref, name)), name
    assert got.delay_steps == ref.delay_steps == round(delay_s / cfg.dynamics.dt)
    for j, (g, r) in enumerate(zip(got.history, ref.history)):
        for f in HISTORY_FIELDS:
            assert np.array_equal(g[f], r[f]), f"history[{j}].{f}"
    assert not np.shares_memory(got.uav_pos, st.uav_pos)  # the state before is left as it was
