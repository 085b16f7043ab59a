"""The search's roll-outs that stop early (ForwardModel.fly_until) and its candidates forked from a twin change no
choice: the search flown with them and with every candidate flown in full from the start (the path before them,
kept here as the reference) agree at every decision, the encounters included where a UAV has no candidate above
its threshold and the choice re-flies (in the formation pass and in the split pass behind the leader's choice)."""

import numpy as np

from baselines import search
from baselines.search import SearchPolicy
from baselines.search_model import ForwardModel
from training.runner import run_suite_entries
from uav_formation_env.suites import load_suite


class _Recording(SearchPolicy):
    log: list = []

    def setpoints(self, env, state, only=None):
        u = super().setpoints(env, state, only)
        self.log.append((u.copy(), {k: np.copy(v) for k, v in self.info.items()}))
        return u


def _flight(entries):
    _Recording.log = []
    rows = run_suite_entries(_Recording(), entries, workers=1)
    return rows, _Recording.log


def _in_full(self, tpsi, tgam, hold, req, twin=None):
    """The reference: every candidate flown to its horizon, every figure exact, no candidate forked from a twin."""
    sep, fr, d_goal = self.fly(tpsi, tgam, hold)
    return sep, fr, d_goal, np.ones(sep.shape[:3], bool)


def test_search_with_stopping_roll_outs_is_the_search_in_full(monkeypatch):
    # encounters_v1 entries 857 and 860 (no simple escape, 43 s): UAVs with no candidate above req, so the
    # search re-flies envs in both passes (counted: the split pass is the one with the leader's figures)
    entries = [load_suite("encounters_v1")[j] for j in (857, 860)]
    complete, refly = search._Flown.complete, []

    def counted(self, envs):
        if (envs & ~self.exact.all((1, 2))).any():
            refly.append(self.lead_of is not None)
        return complete(self, envs)

    monkeypatch.setattr(search._Flown, "complete", counted)
    rows, log = _flight(entries)
    assert refly.count(False) >= 2 and refly.count(True) >= 2
    monkeypatch.setattr(ForwardModel, "fly_until", _in_full)
    want_rows, want_log = _flight(entries)
    assert rows == want_rows
    assert len(log) == len(want_log) > 50
    for (u, info), (want_u, want_info) in zip(log, want_log):
        np.testing.assert_array_equal(u, want_u)
        assert info.keys() == want_info.keys()
        for k in info:
            np.testing.assert_array_equal(info[k], want_info[k])
