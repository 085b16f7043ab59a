"""The README's examples run and its observation table is the ObsLayout's."""

import re
from pathlib import Path

from uav_formation_env.batch_env import random_config
from uav_formation_env.observations import ObsLayout

README = (Path(__file__).parent.parent / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", README, flags=re.S)


def test_observation_table_is_the_layout():
    assert ObsLayout.from_config(random_config()).table() in README


def test_environment_example_runs(capsys):
    code = next(b for b in BLOCKS if "parallel_env(" in b)
    exec(compile(code, "README", "exec"), {})
    assert "success" in capsys.readouterr().out


def test_training_example_runs(tmp_path, monkeypatch):
    code = next(b for b in BLOCKS if "make_vec_env(" in b and "PPO" in b)
    assert "TIMESTEPS = 200_000" in code
    monkeypatch.chdir(tmp_path)
    exec(compile(code.replace("TIMESTEPS = 200_000", "TIMESTEPS = 1_000").replace("n_envs=16", "n_envs=2"),
                 "README", "exec"), {})
    assert (tmp_path / "ppo_uav_formation.zip").exists()
