"""The shipped learned models load by name, act on the suites' envs and keep their recorded command."""

import json

import numpy as np
import pytest

from training.policies import SHIPPED_MODELS, resolve_policy
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.suites import base_config, load_suite


@pytest.mark.parametrize("name", sorted(SHIPPED_MODELS))
def test_shipped_model_loads_and_acts(name):
    path = SHIPPED_MODELS[name]
    assert path.is_file() and path.stat().st_size < 1_000_000          # small enough to commit
    config = json.loads((path.parent / "config.json").read_text())
    assert "uav-formation train" in json.dumps(config)                  # the command that made it
    assert (path.parent / "progress.csv").read_text().count("\n") > 2   # learning curve rows
    policy = resolve_policy(name)
    entries = load_suite("encounters_v0")[:4]
    scs = [sc for sc, _ in entries]
    env = BatchedEnv(scs[0], len(scs), policy.env_config(base_config({})), max_uavs=6, max_obstacles=8,
                     labels=False)
    obs = env.reset(observe=True)
    for b, sc in enumerate(scs):
        env.reset(rows=[b], options={"scenario": sc}, observe=False)
    obs = env.observe()
    policy.reset(env, np.arange(len(scs)))
    for _ in range(5):
        a = policy.act(env, obs)
        assert a.shape == (len(scs), 6, 2) and np.isfinite(a).all() and np.abs(a).max() <= 1.0
        obs, *_ = env.step(a)
    assert np.abs(a[env.active]).max() > 0                              # it steers, not a zero policy
