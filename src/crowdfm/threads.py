"""The thread policy of every planning process: torch runs `torch_threads` intra-op threads (default 1).

A planning cycle is a few small tensor operations; more threads than cores, or threads that share their cores
with another job, make OpenMP spin and wait (one median went from 35 ms to 725 ms with a busy neighbour:
bench/bench_busy.py). So `crowdfm run` and `crowdfm generate-data` pin torch to `torch_threads` threads in
every process that plans: in this process when it plans itself (`--workers 1`, `--workers 0`) and in each worker
of a pool. Parallelism comes from processes (`--workers N`), not threads.

    with torch_threads(1):     # set, and restored on exit
        ...
    pool = ProcessPoolExecutor(n, initializer=set_torch_threads, initargs=(1,))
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
    """Set torch's intra-op thread count to `n`; returns the previous count."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(check_threads(n))
    return previous


@contextmanager
def torch_threads(n: int = DEFAULT_TORCH_THREADS) -> Iterator[int]:
    """Run the block with torch at `n` threads; the previous count is restored afterwards."""
    import torch

    previous = set_torch_threads(n)
    try:
        yield n
    finally:
        torch.set_num_threads(previous)
