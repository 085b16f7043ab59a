"""BatchedEnv.step with envs whose episode has ended: they stay as they ended, without per-step copies."""

import numpy as np
import pytest

import uav_formation_env as ufe
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.state import WorldState


def _straight(goal_x):
    """One UAV flying +x to a goal ``goal_x`` m ahead, no obstacle."""
    return ufe.ScenarioConfig(name=f"to_{goal_x:.0f}", uav_pos=np.zeros((1, 3)), uav_psi=np.zeros(1),
                              uav_gamma=np.zeros(1), obs_pos=np.zeros((0, 3)), obs_vel=np.zeros((0, 3)),
                              goal=np.array([goal_x, 0, 0]), slots=np.zeros((1, 3)), t_end=200.0)


def _env_with_one_ended(delay_s=0.0):
    """Two envs, decision_interval 10: env 0 arrives inside a decision, env 1 (a far goal) flies on."""
    cfg = ufe.make_scenario("paper_iv_b", decision_interval=10, delay_s=delay_s)
    env = BatchedEnv(_straight(2000.0), 2, config=cfg, labels=False, max_obstacles=1)
    env.reset()
    env.reset(rows=[1], options={"scenario": _straight(50000.0)})
    while True:
        _, _, _, _, info = env.step(np.zeros((2, 1, 2)))
        if info["episode_metrics"][0] is not None:
            return env


@pytest.mark.parametrize("delay_s", [0.0, 1.0])
def test_an_ended_env_keeps_its_whole_state_and_delay_buffer(delay_s):
    """Every field of the ended env, the delay buffer (what its last observation read) and its clock included,
    stays as it ended while the other env flies decisions on; the other env's clock runs."""
    env = _env_with_one_ended(delay_s)
    assert env.state.delay_steps == round(delay_s / env.config.dynamics.dt)
    ended = {name: a[0].copy() for name, a in env.state.arrays().items()}
    seen = env.world_state.uav_pos[0].copy()
    t1 = int(env.state.t[1])
    for _ in range(3):
        env.step(np.zeros((2, 1, 2)))
    for name, a in env.state.arrays().items():
        np.testing.assert_array_equal(a[0], ended[name], err_msg=name)
    np.testing.assert_array_equal(env.world_state.uav_pos[0], seen)
    assert env.state.t[1] == t1 + 30 and env.state.alive[1, 0]


def test_the_step_copies_no_state_for_ended_envs(monkeypatch):
    """The ended env is frozen by the compiled step (``moving``), not restored by ``WorldState.put`` /
    ``take`` after it (a copy of every field, every physics step: a third of the step's time at B = 150)."""
    env = _env_with_one_ended()

    def refuse(*args, **kwargs):
        raise AssertionError("WorldState copied rows in BatchedEnv.step")

    monkeypatch.setattr(WorldState, "put", refuse)
    monkeypatch.setattr(WorldState, "take", refuse)
    pos0 = env.state.uav_pos[0].copy()
    env.step(np.zeros((2, 1, 2)))
    np.testing.assert_array_equal(env.state.uav_pos[0], pos0)
