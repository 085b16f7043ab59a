"""The README's examples run, its links resolve, and the reference tables in docs/ are the code's."""

import re
import shlex
from pathlib import Path

from training.cli import main as cli_main
from uav_formation_env.batch_env import random_config
from uav_formation_env.observations import ObsLayout

ROOT = Path(__file__).parent.parent
README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", README, flags=re.S)
DOCS = sorted((ROOT / "docs").glob("*.md"))


def test_readme_is_a_front_door():
    assert len(README.encode()) < 10_000
    assert "COMPARE_TABLE" not in README and "SUMMARY_TEXT" not in README


def test_links_resolve():
    """Every relative link of the README and of docs/ names a file of the repository."""
    for page in [ROOT / "README.md", *DOCS]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" in target:
                continue
            assert (page.parent / target).resolve().is_file(), f"{page.name}: broken link {target}"


def test_observation_table_is_the_layout():
    page = (ROOT / "docs" / "environment.md").read_text()
    assert ObsLayout.from_config(random_config()).table() in page
    assert ObsLayout.from_config(random_config(time_feature=True)).table() in page


def test_environment_example_runs(capsys):
    code = next(b for b in BLOCKS if "parallel_env(" in b)
    exec(compile(code, "README", "exec"), {})
    assert "success" in capsys.readouterr().out


def test_training_example_runs_and_its_model_is_evaluated(tmp_path, monkeypatch, capsys):
    """The quick start trains with plain SB3, saves, and the README's evaluate line scores that file."""
    code = next(b for b in BLOCKS if "make_vec_env(" in b and "PPO" in b)
    assert "TIMESTEPS = 200_000" in code
    monkeypatch.chdir(tmp_path)
    exec(compile(code.replace("TIMESTEPS = 200_000", "TIMESTEPS = 1_000").replace("n_envs=16", "n_envs=2"),
                 "README", "exec"), {})
    assert (tmp_path / "ppo_uav_formation.zip").exists()
    line = next(x for x in re.findall(r"```bash\n(.*?)```", README, flags=re.S) if "evaluate" in x).strip()
    argv = shlex.split(line)
    assert argv[:2] == ["uav-formation", "evaluate"] and "ppo_uav_formation.zip" in argv
    assert cli_main(argv[1:] + ["--limit", "2", "--workers", "1", "--out", str(tmp_path / "eval")]) == 0
    assert (tmp_path / "eval" / "results.json").is_file()
