"""Where episodes run: in this process, in a pool of worker processes, or on Ray. One interface for all three.

`crowdfm run`, `crowdfm bench` (crowdfm.eval.runner) and `crowdfm generate-data` (crowdfm.data.generate) keep
their own loops (which jobs, what to write when one finishes, how to resume) and hand each job to an `Executor`:

    with make_executor(workers=2, ray=None, torch_threads=1) as ex:   # ray="local" or "ray://host:10001"
        jobs = [ex.submit(fn, *args) for args in work]
        for job in ex.as_completed(jobs):                               # or job.result() in submission order
            job.result()

Every job runs its function with torch at `torch_threads` threads (crowdfm.threads), wherever it runs. Ray is an
optional dependency (`pip install 'crowdfm[ray]'`), imported only when `ray` is given. A job's function and
arguments must be importable and picklable; on a Ray cluster of several machines every node needs this crowdfm
installed and the output folder on a shared filesystem (the jobs write their own files there).
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures import as_completed as _futures_as_completed

from crowdfm.errors import ConfigError
from crowdfm.threads import DEFAULT_TORCH_THREADS, check_threads, set_torch_threads
from crowdfm.threads import torch_threads as pinned_threads


def call_with_threads(threads: int, fn: Callable, *args):
    """Run fn(*args) with torch at `threads` threads (the Ray task; the previous count is restored)."""
    with pinned_threads(threads):
        return fn(*args)


class Job:
    """A submitted call: `result()` waits for it and returns its value or raises its exception."""

    def result(self):
        raise NotImplementedError


class Executor:
    """Runs submitted calls; used as a context manager, it shuts down on exit (cancelling what has not started
    when the block raised)."""

    kind = "executor"

    def submit(self, fn: Callable, *args) -> Job:
        raise NotImplementedError

    def as_completed(self, jobs: Iterable[Job]) -> Iterator[Job]:
        """The jobs as they finish (for the in-process executor: in order, each run when it is reached)."""
        raise NotImplementedError

    def shutdown(self, cancel: bool = False, stop_running: bool = False) -> None:
        """cancel: drop the calls not started yet; stop_running: also end the ones running (their work is lost)."""

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # an interrupt (Ctrl-C, or SIGTERM through `crowdfm.cli`) stops running calls too; another error lets
        # them finish, so that what they were about to write is kept
        self.shutdown(cancel=exc_type is not None,
                      stop_running=exc_type is not None and issubclass(exc_type, KeyboardInterrupt))


class _LazyJob(Job):
    def __init__(self, threads: int, fn: Callable, args: tuple):
        self._call = (threads, fn, args)
        self._done = False
        self._value = self._error = None

    def result(self):
        if not self._done:
            threads, fn, args = self._call
            try:
                self._value = call_with_threads(threads, fn, *args)
            except BaseException as e:  # noqa: BLE001 - kept and re-raised on every result(), like a future
                self._error = e
            self._done = True
        if self._error is not None:
            raise self._error
        return self._value


class InProcessExecutor(Executor):
    """Runs each call in this process when its result is asked for (in submission order)."""

    kind = "in-process"

    def __init__(self, torch_threads: int = DEFAULT_TORCH_THREADS):
        self.torch_threads = check_threads(torch_threads)

    def submit(self, fn, *args) -> Job:
        return _LazyJob(self.torch_threads, fn, args)

    def as_completed(self, jobs):
        for job in list(jobs):
            job.result()
            yield job


class _FutureJob(Job):
    def __init__(self, future):
        self.future = future

    def result(self):
        return self.future.result()


def _pool_context(preload: Sequence[str]):
    """forkserver where the platform has it (the server imports `preload` once, workers fork from it), else spawn."""
    if not preload or "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(preload))
    return context


class PoolExecutor(Executor):
    """A pool of `workers` processes (concurrent.futures), each running torch at `torch_threads` threads."""

    kind = "process-pool"

    def __init__(self, workers: int, torch_threads: int = DEFAULT_TORCH_THREADS, preload: Sequence[str] = ()):
        self.workers = workers
        self._pool = ProcessPoolExecutor(workers, mp_context=_pool_context(preload), initializer=set_torch_threads,
                                         initargs=(check_threads(torch_threads),))

    def submit(self, fn, *args) -> Job:
        return _FutureJob(self._pool.submit(fn, *args))

    def as_completed(self, jobs):
        by_future = {job.future: job for job in jobs}
        for future in _futures_as_completed(by_future):
            yield by_future[future]

    def shutdown(self, cancel: bool = False, stop_running: bool = False) -> None:
        if stop_running:
            # concurrent.futures has no public way to end running workers before Python 3.14
            # (ProcessPoolExecutor.terminate_workers), so its process table is read here. Without this a SIGTERM
            # to the main process leaves the workers running their jobs to the end, writing into the output folder
            # after the command has gone.
            for process in list((getattr(self._pool, "_processes", None) or {}).values()):
                process.terminate()
        self._pool.shutdown(wait=True, cancel_futures=cancel)


def import_ray():
    """The ray module, or ConfigError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ConfigError("ray: --ray needs the Ray package, which is not installed; "
                          "pip install 'crowdfm[ray]' (or run without --ray: a local process pool)") from None
    return ray


class _RayJob(Job):
    def __init__(self, ray, ref):
        self._ray, self.ref = ray, ref

    def result(self):
        return self._ray.get(self.ref)


class RayExecutor(Executor):
    """Ray tasks of one CPU each. `address`: "local" (a Ray instance started here with `num_cpus` CPUs, all of
    them when None) or a cluster address for ray.init ("auto", "ray://host:10001"). An instance that is already
    initialised in this process (ray.init called by the caller) is used as it is and left running."""

    kind = "ray"

    def __init__(self, address: str, torch_threads: int = DEFAULT_TORCH_THREADS, num_cpus: int | None = None):
        if not (isinstance(address, str) and address.strip()):
            raise ConfigError(f"ray must be 'local' or a Ray cluster address, got {address!r}")
        self.torch_threads = check_threads(torch_threads)
        ray = self._ray = import_ray()
        self._started = not ray.is_initialized()
        if self._started:
            kwargs = {"num_cpus": num_cpus} if address == "local" else {"address": address}
            try:
                ray.init(include_dashboard=False, configure_logging=True, logging_level="warning", **kwargs)
            except ConnectionError as e:
                raise ConfigError(f"ray: cannot connect to the Ray cluster at {address!r}: "
                                  f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
        self._task = ray.remote(num_cpus=1)(call_with_threads)

    @property
    def cpus(self) -> int:
        """The CPUs of the Ray instance (how many tasks run at once)."""
        return max(1, int(self._ray.cluster_resources().get("CPU", 1)))

    def submit(self, fn, *args) -> Job:
        return _RayJob(self._ray, self._task.remote(self.torch_threads, fn, *args))

    def as_completed(self, jobs):
        by_ref = {job.ref: job for job in jobs}
        pending = list(by_ref)
        while pending:
            done, pending = self._ray.wait(pending, num_returns=1)
            for ref in done:
                yield by_ref[ref]

    def shutdown(self, cancel: bool = False, stop_running: bool = False) -> None:
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()  # also ends the tasks still running
        self._started = False


def make_executor(workers: int, ray: str | None = None, torch_threads: int = DEFAULT_TORCH_THREADS,
                  jobs: int | None = None, preload: Sequence[str] = ()) -> Executor:
    """Ray when `ray` is given (workers: the CPUs of a "local" instance, all of them when 1); else a process
    pool of `workers`, or this process when workers <= 1 or there is at most one job (`jobs`, when known)."""
    check_threads(torch_threads)
    if ray is not None:
        return RayExecutor(ray, torch_threads, num_cpus=workers if workers > 1 else None)
    if workers <= 1 or (jobs is not None and jobs <= 1):
        return InProcessExecutor(torch_threads)
    return PoolExecutor(workers if jobs is None else min(workers, jobs), torch_threads, preload)
