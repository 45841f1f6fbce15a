"""funnel_arm.experiments.executor: the same results in this process, in local worker processes and as Ray
tasks; failures reported with their parameters; an unreachable Ray address is a ValueError naming --ray-address."""

from __future__ import annotations

import importlib.util
import io
import math

import pytest

from funnel_arm.experiments.executor import Job, JobsFailed, iter_results, resolve_ray_address, run_jobs
from funnel_arm.experiments.robustness import run_cell
from funnel_env.errors import ParamError
from funnel_env.metrics import without_timing

HAS_RAY = importlib.util.find_spec("ray") is not None


def _jobs() -> list[Job]:
    """Seeded episodes (lqr on random, two control periods) and plain arithmetic."""
    jobs = [
        Job(run_cell, ("lqr", {"dt": dt}, [2_000_000, 2_000_001, 2_000_002], "random", 0.5), params={"dt": dt})
        for dt in (0.01, 0.02)
    ]
    jobs += [Job(math.factorial, (k,), params={"k": k}) for k in (3, 10)]
    return jobs


def _results(value: object) -> object:
    """A job's value without its CPU times (:data:`funnel_env.metrics.TIMING_COLUMNS`), which differ run to run."""
    return without_timing(value) if isinstance(value, dict) else value


@pytest.fixture(scope="module")
def inline_values():
    results = run_jobs(_jobs(), workers=0)
    assert all(r.ok for r in results)
    return [r.value for r in results]


def test_inline_jobs_leave_the_callers_thread_settings_alone():
    import os

    before = dict(os.environ)
    assert run_jobs([Job(math.factorial, (4,))], workers=0)[0].value == 24
    assert dict(os.environ) == before


def test_results_in_job_order_and_identical_in_worker_processes(inline_values):
    assert inline_values[2:] == [6, 3628800]
    assert inline_values[0]["episodes"] == 3
    results = run_jobs(_jobs(), workers=2)
    assert [r.index for r in results] == [0, 1, 2, 3]
    assert [r.params for r in results] == [j.params for j in _jobs()]
    assert [_results(r.value) for r in results] == [_results(v) for v in inline_values]


def test_failed_job_is_reported_with_its_parameters_and_the_others_are_kept():
    jobs = [Job(math.sqrt, (4.0,), params={"x": 4}), Job(math.sqrt, (-1.0,), params={"x": -1})]
    jobs.append(Job(math.sqrt, (9.0,), params={"x": 9}))
    for workers in (0, 2):
        log = io.StringIO()
        results = run_jobs(jobs, workers=workers, progress=log)
        assert [r.ok for r in results] == [True, False, True]
        assert [results[0].value, results[2].value] == [2.0, 3.0]
        assert results[1].params == {"x": -1}
        assert results[1].error.startswith("ValueError") and "math domain error" in results[1].traceback
        assert "x=-1" in log.getvalue() and "FAILED" in log.getvalue()
    with pytest.raises(JobsFailed, match=r"1 of 3 jobs failed:\n  job 1 \(x=-1\): ValueError") as info:
        run_jobs(jobs, workers=0, raise_on_error=True)
    assert [r.value for r in info.value.results if r.ok] == [2.0, 3.0]


def test_a_dying_worker_fails_the_unfinished_jobs_and_keeps_every_result():
    import os

    jobs = [Job(math.factorial, (3,), params={"k": 3}), Job(os._exit, (3,), params={"exit": 3})]
    results = run_jobs(jobs, workers=1)
    assert [r.index for r in results] == [0, 1]
    assert results[0].ok and results[0].value == 6
    assert not results[1].ok and results[1].params == {"exit": 3} and "worker process died" in results[1].error


def test_results_arrive_as_they_finish():
    seen = []
    for r in iter_results([Job(math.factorial, (k,), params={"k": k}) for k in range(5)], workers=2):
        seen.append(r.index)
    assert sorted(seen) == list(range(5))


def test_bad_workers_and_ray_address(monkeypatch):
    with pytest.raises(ParamError, match="^workers must be an integer >= 0") as exc:  # the parameter's name
        iter_results([Job(abs, (1,))], workers=-1)
    assert exc.value.param == "workers"
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:9")
    assert resolve_ray_address(None) == "127.0.0.1:9"
    assert resolve_ray_address("10.0.0.1:6379") == "10.0.0.1:6379"
    monkeypatch.delenv("RAY_ADDRESS")
    assert resolve_ray_address(None) is None
    if not HAS_RAY:
        with pytest.raises(ValueError, match="^ray_address .*ray is not installed"):
            iter_results([Job(abs, (1,))], ray_address="127.0.0.1:1")
    else:
        # nothing listens on port 1: refused at once; a malformed address is named too
        with pytest.raises(ValueError, match="^ray_address 127.0.0.1:1: no Ray cluster reachable"):
            iter_results([Job(abs, (1,))], ray_address="127.0.0.1:1")
        with pytest.raises(ValueError, match="^ray_address must be HOST:PORT"):
            iter_results([Job(abs, (1,))], ray_address="nonsense")
        monkeypatch.setenv("RAY_ADDRESS", "nonsense")  # from the environment: the message names the variable
        with pytest.raises(ValueError, match=r"^RAY_ADDRESS \(environment variable\) must be HOST:PORT") as exc:
            iter_results([Job(abs, (1,))])
        assert not isinstance(exc.value, ParamError)


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray instance with 2 CPUs (the workers import this checkout)."""
    if not HAS_RAY:
        pytest.skip("ray is not installed (pip install 'funnel-arm[cluster]')")
    import ray

    from funnel_arm.experiments.executor import ray_runtime_env

    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, runtime_env=ray_runtime_env())
    yield ray
    ray.shutdown()


def test_ray_tasks_give_the_same_results(local_ray, inline_values):
    results = run_jobs(_jobs(), ray_address="auto")
    assert [r.params for r in results] == [j.params for j in _jobs()]
    assert [_results(r.value) for r in results] == [_results(v) for v in inline_values]
    failed = run_jobs([Job(math.sqrt, (-1.0,), params={"x": -1}), Job(abs, (-2,))], ray_address="auto")
    assert [r.ok for r in failed] == [False, True] and failed[1].value == 2
    assert failed[0].params == {"x": -1} and "math domain error" in failed[0].error
