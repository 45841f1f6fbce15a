"""Run a list of independent jobs in local worker processes or as Ray tasks on an existing cluster.

A :class:`Job` is a picklable callable with its arguments and a dict of parameters that describe it (for
progress lines and error reports). :func:`iter_results` runs the jobs and yields a :class:`JobResult` for
each as it finishes; :func:`run_jobs` collects them in job order. Where the jobs run:

===============================  ==========================================================================
``workers=0``                    in this process, one after the other (debugging, tiny lists; its thread
                                 settings are left as they are)
default / ``workers=N``          ``N`` local worker processes (default: the number of cores), started with
                                 ``spawn``; each worker sets torch (if imported), numba and the OpenMP/BLAS
                                 pools to one thread
``ray_address`` / RAY_ADDRESS    Ray tasks (``num_cpus=1`` each) on the cluster at that address
                                 (``ray.init(address=ADDR)``; a process that already called ``ray.init``
                                 uses that connection)
===============================  ==========================================================================

Results do not depend on where a job runs: a job must fix its own seeds (nothing here draws random
numbers) and a worker's thread settings do not change floating-point results of the code in this package.
A job that raises is reported as a failed :class:`JobResult` (its parameters, the exception and the
traceback) and the other jobs go on. A local worker process that dies (killed, out of memory) breaks the
process pool: the results received until then are kept and every job not finished is reported as failed
("worker process died"); a Ray task whose worker dies fails alone. Local workers end with the process
that started them, however it ends (even SIGKILL: :func:`_die_with_parent`), so a killed sweep leaves no
worker behind. A Ray cluster that stops answering while jobs run raises :class:`ClusterLost` from the
iterator (the results yielded until then stand).

The module imports nothing heavy (no numpy, torch or ray at import time), so it serves any sweep: the
robustness sweep (:mod:`funnel_arm.experiments.robustness`) and training several seeds per algorithm.
:func:`code_digest` identifies the code that jobs run (the source of this project's packages and the
versions of the numeric libraries), for caches of job results that must not outlive a change of the code.

Examples
--------
>>> from funnel_arm.experiments.executor import Job, run_jobs
>>> results = run_jobs([Job(pow, (2, k), params={"k": k}) for k in range(4)], workers=0)
>>> [r.value for r in results]
[1, 2, 4, 8]
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import importlib.util
import os
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from funnel_env.checks import check_int
from funnel_env.errors import PARAM, ParamError

__all__ = [
    "Job",
    "JobResult",
    "JobsFailed",
    "ClusterLost",
    "default_workers",
    "resolve_ray_address",
    "iter_results",
    "run_jobs",
    "single_thread",
    "ray_runtime_env",
    "code_digest",
    "source_digest",
    "CODE_PACKAGES",
    "NUMERIC_LIBRARIES",
]

_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


@dataclass(frozen=True)
class Job:
    """One unit of work: ``fn(*args, **kwargs)``.

    Attributes
    ----------
    fn : callable
        A module-level function (it is pickled by reference for worker processes and Ray).
    args : tuple
    kwargs : dict
    params : dict
        What the job is (for example ``{"policy": "lqr", "criterion": "delay", "level": 3}``): printed in
        progress lines and error reports, never passed to ``fn``.
    """

    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()
    kwargs: dict[str, Any] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)

    def describe(self) -> str:
        """``key=value`` pairs of :attr:`params` (or the function's name if there are none)."""
        if not self.params:
            return getattr(self.fn, "__qualname__", repr(self.fn))
        return ", ".join(f"{k}={v}" for k, v in self.params.items())


@dataclass
class JobResult:
    """What became of one job.

    Attributes
    ----------
    index : int
        Position of the job in the list given to :func:`iter_results`.
    params : dict
        The job's :attr:`Job.params`.
    value : Any
        ``fn``'s return value (None if the job failed).
    error : str or None
        ``"ExceptionType: message"`` if the job failed.
    traceback : str or None
        The formatted traceback of the failure.
    seconds : float
        Wall time of the job inside its worker.
    """

    index: int
    params: dict[str, Any]
    value: Any = None
    error: str | None = None
    traceback: str | None = None
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        """True if the job returned normally."""
        return self.error is None


class JobsFailed(RuntimeError):
    """Raised by :func:`run_jobs` with ``raise_on_error=True``; carries every result, failed or not.

    Attributes
    ----------
    results : list of JobResult
        In job order; the successful ones keep their values.
    """

    def __init__(self, results: list[JobResult]) -> None:
        self.results = results
        failed = [r for r in results if not r.ok]
        lines = [f"{len(failed)} of {len(results)} jobs failed:"]
        lines += [f"  job {r.index} ({_describe(r.params)}): {r.error}" for r in failed]
        super().__init__("\n".join(lines))


class ClusterLost(RuntimeError):
    """The Ray cluster stopped answering while jobs were running (the message names its address).

    Attributes
    ----------
    address : str
        The cluster's address.
    """

    def __init__(self, address: str, exc: BaseException) -> None:
        self.address = address
        super().__init__(f"the Ray cluster at {address} was lost while jobs were running ({type(exc).__name__}: {exc})")


CODE_PACKAGES = ("funnel_env", "baselines", "runner", "train", "funnel_arm")
"""The packages whose source :func:`code_digest` covers (every job of this project runs code of these only)."""
NUMERIC_LIBRARIES = ("numpy", "scipy", "numba", "torch", "stable-baselines3", "gymnasium", "casadi")
"""The libraries whose versions :func:`code_digest` covers (a new version may round differently)."""


def source_digest(roots: Iterable[str | Path]) -> str:
    """SHA-256 of every ``*.py`` file under ``roots`` (their paths relative to each root, and their bytes).

    Parameters
    ----------
    roots : iterable of path
        Directories (package roots).
    """
    h = hashlib.sha256()
    for root in roots:
        root = Path(root)
        h.update(f"root {root.name}\n".encode())
        for path in sorted(root.rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            data = path.read_bytes()
            h.update(f"{path.relative_to(root).as_posix()} {len(data)}\n".encode())
            h.update(data)
    return h.hexdigest()


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "absent"


@functools.cache
def code_digest() -> str:
    """A digest of the code that jobs run: the source of :data:`CODE_PACKAGES` and the versions of
    :data:`NUMERIC_LIBRARIES` and Python (computed once per process, without importing any of them).

    A cache of job results keyed on it is invalidated by any edit of the source or any upgrade.
    """
    roots = []
    for name in CODE_PACKAGES:
        spec = importlib.util.find_spec(name)
        roots += list(spec.submodule_search_locations or []) if spec is not None else []
    versions = {d: _version(d) for d in NUMERIC_LIBRARIES} | {"python": sys.version}
    tail = " ".join(f"{k}={v}" for k, v in sorted(versions.items()))
    return hashlib.sha256(f"{source_digest(roots)} {tail}".encode()).hexdigest()


def _describe(params: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in params.items()) or "no parameters"


def default_workers() -> int:
    """The number of cores this process may use (``os.sched_getaffinity`` where it exists)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return max(1, os.cpu_count() or 1)


def single_thread() -> None:
    """Limit this worker process to one compute thread: OpenMP/BLAS variables, numba's, and torch if imported.

    Called in every worker process (local or Ray) before and after each job (a job may import torch
    itself); never in the caller's process (``workers=0`` leaves its settings alone). ``NUMBA_NUM_THREADS``
    is only set before numba is imported: numba refuses a change once its thread pool exists.
    """
    for var in _THREAD_VARS:
        if var == "NUMBA_NUM_THREADS" and "numba" in sys.modules:
            continue
        os.environ[var] = "1"
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)


PARENT_POLL_S = 0.5
"""How often a local worker checks that the process that started it still runs (seconds)."""


def _die_with_parent(parent: int) -> None:
    """End this worker process when ``parent`` (the process that started it) ends, however it ends.

    On Linux the kernel sends SIGKILL on the parent's death (``prctl(PR_SET_PDEATHSIG)``); everywhere a
    daemon thread also checks every :data:`PARENT_POLL_S` that the parent is still this process's parent.
    So a killed sweep leaves no worker training (and writing) on behind it.
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # pragma: no cover - no libc prctl
            pass
    if os.getppid() != parent:  # died before the call above
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(PARENT_POLL_S)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="funnel-arm-parent-watch", daemon=True).start()


def _worker_init(parent: int) -> None:
    """Initializer of every local worker process: :func:`_die_with_parent`, then :func:`single_thread`."""
    _die_with_parent(parent)
    single_thread()


def _call(index: int, job: Job, limit_threads: bool = True) -> JobResult:
    """Run one job, catching its exception (runs inside the worker; ``limit_threads``: call :func:`single_thread`)."""
    if limit_threads:
        single_thread()
    t0 = time.perf_counter()
    try:
        value = job.fn(*job.args, **job.kwargs)
    except Exception as exc:  # noqa: BLE001 - every failure is reported, none stops the others
        return JobResult(
            index,
            dict(job.params),
            error=f"{type(exc).__name__}: {exc}",
            traceback=traceback.format_exc(),
            seconds=time.perf_counter() - t0,
        )
    finally:
        if limit_threads:
            single_thread()
    return JobResult(index, dict(job.params), value=value, seconds=time.perf_counter() - t0)


def _ray_call(index: int, job: Job) -> JobResult:  # pragma: no cover - runs in a Ray worker
    return _call(index, job)


def resolve_ray_address(ray_address: str | None) -> str | None:
    """The Ray address to use: ``ray_address`` if given, else the ``RAY_ADDRESS`` environment variable."""
    if ray_address is not None and str(ray_address).strip():
        return str(ray_address).strip()
    env = os.environ.get("RAY_ADDRESS", "").strip()
    return env or None


def _refusal(from_env: bool, template: str) -> ValueError:
    """The error about a Ray address: a ParamError of ``ray_address``, or one naming the ``RAY_ADDRESS`` variable
    when the address came from there (``from_env``)."""
    if from_env:
        return ValueError(template.replace(PARAM, "RAY_ADDRESS (environment variable)"))
    return ParamError("ray_address", template)


def _check_reachable(address: str, timeout: float = 3.0, from_env: bool = False) -> None:
    """Fail fast (:func:`_refusal`) if ``HOST:PORT`` or ``ray://HOST:PORT`` does not answer."""
    if address in ("auto", "local"):
        return
    hostport = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise _refusal(from_env, f"{{param}} must be HOST:PORT, ray://HOST:PORT or 'auto', got {address!r}")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise _refusal(from_env, f"{{param}} {address}: no Ray cluster reachable there ({exc})") from None
    if "://" not in address and not _gcs_answers(hostport, timeout):
        raise _refusal(from_env, f"{{param}} {address}: something listens there, but not a Ray cluster's GCS")


def _gcs_answers(hostport: str, timeout: float) -> bool:
    """True if a Ray GCS answers ``CheckAlive`` at ``hostport`` (True as well if the probe cannot be built)."""
    try:
        import grpc
        from ray.core.generated import gcs_service_pb2, gcs_service_pb2_grpc
    except ImportError:  # pragma: no cover - a ray without these modules: let ray.init decide
        return True
    with grpc.insecure_channel(hostport, options=[("grpc.enable_http_proxy", 0)]) as channel:
        stub = gcs_service_pb2_grpc.NodeInfoGcsServiceStub(channel)
        if not hasattr(stub, "CheckAlive") or not hasattr(gcs_service_pb2, "CheckAliveRequest"):
            return True  # pragma: no cover - a ray without this call: let ray.init decide
        try:
            stub.CheckAlive(gcs_service_pb2.CheckAliveRequest(), timeout=timeout)
        except grpc.RpcError as exc:
            # a GCS with token authentication answers without a token: it is there (ray.init sends the token)
            return exc.code() in (grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED)
    return True


def ray_runtime_env() -> dict[str, Any]:
    """The ``runtime_env`` that :func:`iter_results` gives ``ray.init``: one thread per worker, this
    checkout on the workers' ``PYTHONPATH`` (so that a local instance, or a cluster on a shared filesystem,
    runs this code rather than another installed copy), and this process's numerics (the pinned variables of
    :func:`funnel_env.numerics.pinned_environment`, or the opt-out): a Ray worker loads numpy before it
    imports funnel_env, so it must get them from its environment.

    Pass it to your own ``ray.init(..., runtime_env=ray_runtime_env())`` when you connect yourself.
    """
    root = str(Path(__file__).resolve().parents[2])  # the checkout
    path = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH", "")) if p)
    from funnel_env import numerics

    maths = {numerics.NATIVE_ENV: "1"} if numerics.is_native() else numerics.pinned_environment()
    return {"env_vars": {"PYTHONPATH": path, **maths, **{v: "1" for v in _THREAD_VARS}}}


def _ray_connect(address: str, from_env: bool = False) -> Any:
    """Import ray and connect to ``address`` (unless this process is already connected)."""
    try:
        import ray
    except ImportError:
        raise _refusal(
            from_env, f"{{param}} {address}: ray is not installed (pip install 'funnel-arm[cluster]')"
        ) from None
    if ray.is_initialized():
        return ray
    _check_reachable(address, from_env=from_env)
    try:
        ray.init(address=address, runtime_env=ray_runtime_env(), log_to_driver=False)
    except Exception as exc:  # noqa: BLE001 - ConnectionError, RuntimeError, ...: all mean "not reachable"
        raise _refusal(
            from_env, f"{{param}} {address}: cannot connect to a Ray cluster ({type(exc).__name__}: {exc})"
        ) from None
    return ray


def _iter_inline(jobs: list[Job]) -> Iterator[JobResult]:
    for i, job in enumerate(jobs):
        yield _call(i, job, limit_threads=False)


def _iter_processes(jobs: list[Job], workers: int) -> Iterator[JobResult]:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = mp.get_context("spawn")
    pool = ProcessPoolExecutor(
        max_workers=min(workers, len(jobs)), mp_context=ctx, initializer=_worker_init, initargs=(os.getpid(),)
    )
    try:
        pending = {pool.submit(_call, i, job): i for i, job in enumerate(jobs)}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                i = pending.pop(fut)
                try:
                    yield fut.result()
                except BrokenProcessPool as exc:
                    yield JobResult(i, dict(jobs[i].params), error=f"worker process died ({exc})")
                except Exception as exc:  # noqa: BLE001 - e.g. a result that cannot be pickled
                    yield JobResult(i, dict(jobs[i].params), error=f"{type(exc).__name__}: {exc}")
    except BaseException:  # Ctrl-C, SIGTERM, the caller stopped iterating: stop the workers now
        _stop_workers(pool)
        raise
    pool.shutdown(wait=True)


def _stop_workers(pool: Any) -> None:
    """Cancel the jobs not started and end the pool's worker processes (their jobs' results are not wanted).

    ``shutdown(wait=True)`` would wait for every job submitted: a SIGTERM sent to this process alone (not to
    its workers, as a terminal's Ctrl-C is) would then take effect only when the whole list has run.
    """
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        try:
            proc.terminate()
        except (OSError, AttributeError):  # pragma: no cover - already gone
            pass
    for proc in procs:
        try:
            proc.join(timeout=5)
        except (OSError, AttributeError, AssertionError):  # pragma: no cover
            pass


def _iter_ray(jobs: list[Job], ray: Any, address: str = "auto") -> Iterator[JobResult]:
    remote = ray.remote(num_cpus=1, max_retries=0)(_ray_call)
    refs = {remote.remote(i, job): i for i, job in enumerate(jobs)}
    while refs:
        try:
            done, _ = ray.wait(list(refs), num_returns=1)
        except Exception as exc:  # noqa: BLE001 - the head node or the connection to it is gone
            raise ClusterLost(address, exc) from exc
        for ref in done:
            i = refs.pop(ref)
            try:
                yield ray.get(ref)
            except Exception as exc:  # noqa: BLE001 - a worker crash, a lost node
                yield JobResult(i, dict(jobs[i].params), error=f"{type(exc).__name__}: {exc}")


def iter_results(
    jobs: Iterable[Job],
    workers: int | None = None,
    ray_address: str | None = None,
    progress: TextIO | None = None,
) -> Iterator[JobResult]:
    """Run ``jobs`` and yield a :class:`JobResult` for each as it finishes (in completion order).

    Parameters
    ----------
    jobs : iterable of Job
    workers : int, optional
        Local worker processes (default :func:`default_workers`); 0 runs the jobs in this process.
        Ignored when the jobs go to Ray.
    ray_address : str, optional
        Run the jobs as Ray tasks on the cluster at this address (``HOST:PORT``, ``ray://HOST:PORT`` or
        ``auto``); default the ``RAY_ADDRESS`` environment variable; neither: local processes.
    progress : file, optional
        Where to print one line per finished job (``[done/total] params  seconds``), e.g. ``sys.stderr``.

    Raises
    ------
    ValueError
        ``workers`` < 0; or the Ray cluster is unreachable or ray is not installed (the message names
        ``--ray-address``, or ``RAY_ADDRESS`` when the address came from there). Raised by the call itself,
        before any job runs.
    ClusterLost
        While iterating: the Ray cluster stopped answering (the results yielded until then stand).
    """
    jobs = list(jobs)
    if workers is None:
        workers = default_workers()
    check_int("workers", workers, 0)
    address = resolve_ray_address(ray_address)
    if not jobs:
        return iter(())
    if address is not None:
        it = _iter_ray(
            jobs, _ray_connect(address, from_env=ray_address is None or not str(ray_address).strip()), address
        )
    elif workers == 0:
        it = _iter_inline(jobs)
    else:
        it = _iter_processes(jobs, workers)
    return _with_progress(it, len(jobs), progress)


def _with_progress(it: Iterator[JobResult], total: int, progress: TextIO | None) -> Iterator[JobResult]:
    t0 = time.perf_counter()
    for n, result in enumerate(it, start=1):
        if progress is not None:
            status = "ok" if result.ok else f"FAILED: {result.error}"
            print(
                f"[{n}/{total}] {_describe(result.params)}  {result.seconds:.1f} s  {status}"
                f"  (elapsed {time.perf_counter() - t0:.0f} s)",
                file=progress,
                flush=True,
            )
        yield result


def run_jobs(
    jobs: Iterable[Job],
    workers: int | None = None,
    ray_address: str | None = None,
    progress: TextIO | None = None,
    on_result: Callable[[JobResult], None] | None = None,
    raise_on_error: bool = False,
) -> list[JobResult]:
    """Run ``jobs`` (see :func:`iter_results`) and return their results in job order.

    Parameters
    ----------
    jobs, workers, ray_address, progress
        As for :func:`iter_results`.
    on_result : callable, optional
        Called with each result as it finishes (save it, update a table, ...).
    raise_on_error : bool
        Raise :class:`JobsFailed` (which carries every result) if any job failed; by default the failed
        results are returned with the others (``result.ok`` is False, ``result.error`` says why).
    """
    jobs = list(jobs)
    results: list[JobResult | None] = [None] * len(jobs)
    for r in iter_results(jobs, workers=workers, ray_address=ray_address, progress=progress):
        results[r.index] = r
        if on_result is not None:
            on_result(r)
    out = [r for r in results if r is not None]
    if raise_on_error and any(not r.ok for r in out):
        raise JobsFailed(out)
    return out
