"""The expert's memory (ExpertMemory): a partial reset clears exactly its envs, on every field's env axis."""
import dataclasses

import numpy as np

from baselines.expert import IDLE, CollisionConeExpert, ExpertMemory
from uav_formation_env import FormationSim, make_scenario


def test_partial_reset_clears_every_field_of_those_envs_only():
    cfg = make_scenario("paper_iv_d")
    sim, expert = FormationSim(cfg), CollisionConeExpert(cfg)
    state = sim.reset(3)
    expert.reset(state)
    for _ in range(1600):  # 80 s: avoiding, decided, grouped
        state = sim.step(state, expert.act(state)).state
    before = expert.memory
    assert before.episode.all() and (before.plane != IDLE).all() and before.side.any() and before.turn.any()
    expert.reset(state, rows=[1])
    after, fresh = expert.memory, ExpertMemory.new(*before.avoiding.shape, state.t)
    for f in dataclasses.fields(ExpertMemory):
        old, new, empty = (np.moveaxis(getattr(m, f.name), f.metadata.get("env_axis", 0), 0)
                           for m in (before, after, fresh))
        np.testing.assert_array_equal(new[1], empty[1], err_msg=f.name)
        np.testing.assert_array_equal(new[[0, 2]], old[[0, 2]], err_msg=f.name)
        assert getattr(after, f.name) is not getattr(before, f.name), f.name  # info keeps the arrays it was given
    assert (after.side[:, 1] == 0).all() and (after.plane[1] == IDLE).all() and (after.t_seen[1] == state.t[1] - 1)
