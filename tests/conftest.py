"""Shared fixtures: each paper scenario is simulated once per test session."""

import pytest

from training.simulate import run_scenario


class _Runs(dict):
    def __missing__(self, name):
        self[name] = run_scenario(name)
        return self[name]


@pytest.fixture(scope="session")
def paper_runs():
    """Lazily simulated expert trajectories of the paper scenarios, by name."""
    return _Runs()
