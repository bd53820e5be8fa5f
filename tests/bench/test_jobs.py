"""``bench.jobs.run_all``: calls side by side in spawned processes, one phase after the other."""

from __future__ import annotations

import subprocess

import pytest

from transcamp.bench.jobs import resolve_jobs, run_all


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_phase_starts_once_the_one_before_has_ended(tmp_path, jobs):
    """Phase 1 needs the file phase 0 writes after a second; every call is reported, phase 0's end first."""
    made = tmp_path / "made"
    calls = [(["sh", "-c", f"sleep 1; touch {made}"],), (["test", "-e", str(made)],), (["test", "-e", str(made)],)]
    started, ended = [], []
    results = run_all(subprocess.check_call, calls, jobs, 1, started.append, lambda i, r: ended.append(i),
                      phases=[0, 1, 1])
    assert results == [0, 0, 0] and sorted(started) == [0, 1, 2] and ended[0] == 0 and sorted(ended) == [0, 1, 2]


def test_errors_reach_the_caller_and_job_counts_resolve(tmp_path):
    with pytest.raises(subprocess.CalledProcessError):
        run_all(subprocess.check_call, [(["test", "-e", str(tmp_path / "none")],)] * 2, 2, 1, lambda i: None,
                lambda i, r: None)
    assert resolve_jobs(3, 1, "cpu") == 3 and resolve_jobs(None, 1, "cuda") == 1
    assert resolve_jobs(None, 1, "cpu") >= 1 and resolve_jobs(None, 64, "cpu") == 1
