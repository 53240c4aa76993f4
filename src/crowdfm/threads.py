"""The thread policy of every planning process: torch runs `torch_threads` intra-op threads (default 1), and so do
the BLAS/OpenMP pools of numpy and scipy (OpenBLAS, through threadpoolctl).

A planning cycle is a few small tensor operations; more threads than cores, or threads that share their cores
with another job, make OpenMP spin and wait (one median went from 35 ms to 725 ms with a busy neighbour:
bench/bench_busy.py). So `crowdfm run` and `crowdfm generate-data` pin torch to `torch_threads` threads in
every process that plans: in this process when it plans itself (`--workers 1`, `--workers 0`) and in each worker
of a pool. Parallelism comes from processes (`--workers N`), not threads. numpy's OpenBLAS is pinned with it:
left at its default (one thread per core), two `cohan` workers on 2 cores spent 28x the CPU time per cycle in the
banded Cholesky of their Levenberg-Marquardt steps (627.6 against 33.6 ms median, `bench/bench_cohan.py` with
OPENBLAS_NUM_THREADS 2 against 1 beside a running bench).

    with torch_threads(1):     # set, and restored on exit
        ...
    pool = ProcessPoolExecutor(n, initializer=set_torch_threads, initargs=(1,))
    make_planner("crowdfm", split=cycle_split(processes=n))   # one cycle over 2 threads only on cores of its own
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

from crowdfm.errors import ConfigError

DEFAULT_TORCH_THREADS = 1
"""torch intra-op threads per planning process"""


def check_threads(n, name: str = "torch_threads") -> int:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"{name} must be an integer >= 1, got {n!r}")
    return n


def set_torch_threads(n: int = DEFAULT_TORCH_THREADS) -> int:
    """Set torch's intra-op thread count, and numpy/scipy's BLAS threads, to `n` for the rest of the process;
    returns torch's previous count."""
    import torch
    from threadpoolctl import threadpool_limits

    previous = torch.get_num_threads()
    torch.set_num_threads(check_threads(n))
    threadpool_limits(limits=n, user_api="blas")
    return previous


@contextmanager
def torch_threads(n: int = DEFAULT_TORCH_THREADS) -> Iterator[int]:
    """Run the block with torch and the BLAS pools at `n` threads; the previous counts are restored afterwards."""
    import torch
    from threadpoolctl import threadpool_limits

    previous = torch.get_num_threads()
    torch.set_num_threads(check_threads(n))
    try:
        with threadpool_limits(limits=n, user_api="blas"):
            yield n
    finally:
        torch.set_num_threads(previous)


def cycle_split(cores: int | None = None, processes: int = 1) -> int:
    """The rule for `CrowdFMConfig.split`, how many threads one planning cycle's K candidates run on.

    Split only over cores that are the planner's alone: 2 when each planning process has at least two usable
    cores to itself (`cores // processes >= 2`: a robot's computer running one planner, `crowdfm run
    --workers 1` on an idle multi-core machine), else 1 (`crowdfm run --workers N` with N >= cores / 2, a core
    shared with another job, or a busy neighbour: a second thread then waits for a core and the cycle gets
    slower, as extra OpenMP threads do, bench/bench_busy.py). torch's own intra-op threads stay at 1 either way:
    the cycle's operations are too small for torch to split them well (bench/bench_threads.py measures 1 and 2
    torch threads and split = 2 side by side). Never more than 2: more was not measured.

    cores: usable cores (None: this process's CPU affinity); processes: planning processes sharing them.
    """
    import os

    cores = len(os.sched_getaffinity(0)) if cores is None else check_threads(cores, "cores")
    check_threads(processes, "processes")
    return 2 if cores // processes >= 2 else 1
