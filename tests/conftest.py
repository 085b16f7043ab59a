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


def pytest_configure(config):
    """One torch thread: the tests' networks are tiny, and on 2 busy cores a second thread makes a
    forward pass 100 x slower (measured: 4 ms against 27 us)."""
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)
