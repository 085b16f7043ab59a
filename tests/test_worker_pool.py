"""A worker pool kept across run_suite_entries calls (montecarlo, sweep): same rows, workers reused,
a worker resolves a named policy once and flies a fresh copy each task."""

import os

import training.runner as runner
from training.batch_runs import draw_batch, generator


def test_a_kept_pool_gives_the_same_rows_and_keeps_its_workers():
    entries, _ = draw_batch(1, 0, 4, generator("encounters_v1", None), 0)
    expected = runner.run_suite_entries("expert", entries, 1, rows=2)
    with runner.worker_pool(2) as pool:
        pids = {pool.submit(os.getpid).result() for _ in range(6)}
        first = runner.run_suite_entries("expert", entries, 2, rows=2, pool=pool)
        goal = runner.run_suite_entries("goal", entries, 2, pool=pool)
        after = {pool.submit(os.getpid).result() for _ in range(6)}
    assert first == expected
    assert goal == runner.run_suite_entries("goal", entries, 1)
    assert len(pids | after) <= 2 and os.getpid() not in pids | after   # its two workers throughout, not new ones
    assert runner.worker_pool(1) is None and runner.worker_pool(2, "ray") is None


def test_a_worker_resolves_a_name_once_and_flies_copies(monkeypatch):
    entries, _ = draw_batch(1, 0, 2, generator("encounters_v1", None), 0)
    calls = []
    real = runner.resolve_policy
    monkeypatch.setattr(runner, "resolve_policy", lambda spec: calls.append(spec) or real(spec))
    monkeypatch.setattr(runner, "_PROTOTYPES", {})
    task = runner._tasks("expert", entries, 1)[0]
    one, two = runner._run_task(task), runner._run_task(task)
    assert calls == ["expert"]                                  # loaded once
    assert one == two                                           # no state carried from the first task
    assert runner._PROTOTYPES["expert"].expert is None          # the prototype itself never flew
