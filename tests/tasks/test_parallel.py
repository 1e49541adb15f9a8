"""The parallel runner: same results as a serial loop, in job order, under every runner."""

import os
import sys

import pytest
import torch

from cgp_gpytorch_tasks.evaluation.parallel import resolve_workers, run_jobs


def _seeded_job(job):
    """A job whose randomness comes only from its own seed (and that reports its thread count)."""
    seed, n = job
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(n, n, generator=gen, dtype=torch.float64)
    return {"seed": seed, "value": float((x @ x.T).trace()), "threads": torch.get_num_threads(),
            "omp": os.environ.get("OMP_NUM_THREADS")}


def _fails(job):
    raise RuntimeError(f"job {job} failed")


class FakeRay:
    """The few methods of ``ray`` the runner uses: ``remote(num_cpus=...)(fn).remote(...)``,
    ``wait(refs, num_returns=1)`` and ``get(ref)``; completes the refs in reverse order to check
    that results are put back in job order."""

    class _Ref:
        def __init__(self, value):
            self.value = value

    def __init__(self):
        self.calls = {"remote": [], "wait": 0, "get": 0}

    def remote(self, **options):
        self.calls["remote"].append(options)
        fake = self

        def decorate(fn):
            class _Remote:
                @staticmethod
                def remote(*args):
                    return fake._Ref(fn(*args))

            return _Remote()

        return decorate

    def wait(self, refs, num_returns=1):
        self.calls["wait"] += 1
        refs = list(refs)
        return refs[-num_returns:], refs[:-num_returns]

    def get(self, ref):
        self.calls["get"] += 1
        return ref.value


JOBS = [(s, 20) for s in range(5)]


def test_serial_and_process_pool_agree_in_job_order():
    serial = run_jobs(_seeded_job, JOBS, workers=0, progress=False)
    assert [r["seed"] for r in serial] == list(range(5))
    assert all(r["threads"] == 1 for r in serial)
    pooled = run_jobs(_seeded_job, JOBS, workers=2, progress=False)
    assert [r["value"] for r in pooled] == [r["value"] for r in serial]
    assert all(r["threads"] == 1 and r["omp"] == "1" for r in pooled)


def test_ray_path_with_a_fake_cluster():
    fake = FakeRay()
    results = run_jobs(_seeded_job, JOBS, ray=fake, progress=False)
    serial = run_jobs(_seeded_job, JOBS, workers=0, progress=False)
    assert [r["value"] for r in results] == [r["value"] for r in serial]
    assert fake.calls["remote"] == [{"num_cpus": 1}]
    assert fake.calls["wait"] == len(JOBS) and fake.calls["get"] == len(JOBS)


@pytest.mark.parametrize("runner", [{"workers": 0}, {"workers": 2}, {"ray": "fake"}])
def test_on_result_sees_every_result_once_as_it_finishes(runner):
    if runner.get("ray") == "fake":
        runner = {"ray": FakeRay()}
    seen = {}
    results = run_jobs(_seeded_job, JOBS, progress=False, on_result=seen.__setitem__, **runner)
    assert sorted(seen) == list(range(len(JOBS)))
    assert [seen[i]["value"] for i in range(len(JOBS))] == [r["value"] for r in results]
    with pytest.raises(ValueError, match="on_result"):
        run_jobs(_seeded_job, JOBS, progress=False, on_result=3, **runner)


def test_job_errors_propagate():
    with pytest.raises(RuntimeError, match="job 0 failed"):
        run_jobs(_fails, [0], workers=0, progress=False)
    with pytest.raises(RuntimeError, match="job 1 failed"):
        run_jobs(_fails, [1], ray=FakeRay(), progress=False)


def test_bad_arguments_name_the_argument():
    with pytest.raises(ValueError, match="workers"):
        run_jobs(_seeded_job, JOBS, workers=-1, progress=False)
    with pytest.raises(ValueError, match="workers"):
        resolve_workers(1.5, 3)
    with pytest.raises(ValueError, match="context"):
        run_jobs(_seeded_job, JOBS, context="fork", progress=False)
    with pytest.raises(ValueError, match="threads"):
        run_jobs(_seeded_job, JOBS, threads=0, progress=False)
    with pytest.raises(ValueError, match="jobs"):
        run_jobs(_seeded_job, "abc", progress=False)
    with pytest.raises(ValueError, match="fn"):
        run_jobs(42, JOBS, progress=False)
    with pytest.raises(ValueError, match="ray"):
        run_jobs(_seeded_job, JOBS, ray=object(), progress=False)
    assert resolve_workers(None, 1) == 1 and resolve_workers(8, 3) == 3


@pytest.mark.slow  # starts a local Ray cluster (≈ 1 min); Ray is the optional ``ray`` extra
def test_ray_path_with_a_real_local_cluster():
    ray = pytest.importorskip("ray")
    # the workers cannot import this test module: send its job function by value
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    try:
        results = run_jobs(_seeded_job, JOBS, ray="local", progress=False)
    finally:
        ray.shutdown()
    serial = run_jobs(_seeded_job, JOBS, workers=0, progress=False)
    assert [r["value"] for r in results] == [r["value"] for r in serial]
    assert all(r["threads"] == 1 for r in results)
