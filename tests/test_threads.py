"""The thread rules of a planning process (crowdfm.threads)."""

import numpy  # noqa: F401  (loads numpy's OpenBLAS, so that threadpoolctl sees its pool)
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from crowdfm.errors import ConfigError
from crowdfm.parallel import PoolExecutor
from crowdfm.threads import cycle_split, torch_threads


def blas_threads() -> list[int]:
    """The thread count of every BLAS pool loaded in this process (numpy's OpenBLAS)."""
    import numpy  # noqa: F401  (a pool worker's own import)

    return [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]


@pytest.mark.parametrize("cores,processes,split", [(1, 1, 1), (2, 1, 2), (2, 2, 1), (3, 2, 1), (4, 2, 2), (16, 1, 2),
                                                   (16, 8, 2), (16, 9, 1)])
def test_cycle_split_uses_a_second_thread_only_on_cores_of_its_own(cores, processes, split):
    assert cycle_split(cores, processes) == split


def test_cycle_split_defaults_to_this_process_and_checks_its_arguments():
    assert cycle_split() in (1, 2)
    with pytest.raises(ConfigError, match="processes must be an integer >= 1"):
        cycle_split(4, 0)
    with pytest.raises(ConfigError, match="cores must be an integer >= 1"):
        cycle_split(0)


def test_torch_threads_pins_the_blas_pools_and_restores_them():
    if not blas_threads():
        pytest.skip("numpy reports no BLAS thread pool here")
    with threadpool_limits(limits=None, user_api="blas"):
        before = blas_threads()
        with torch_threads(1):
            assert all(n == 1 for n in blas_threads())
        assert blas_threads() == before


def test_pool_workers_run_blas_at_the_torch_thread_count():
    """A worker left at OpenBLAS's default (a thread per core) made cohan's cycles 28x slower beside a neighbour."""
    if not blas_threads():
        pytest.skip("numpy reports no BLAS thread pool here")
    with PoolExecutor(1, torch_threads=1) as pool:
        in_worker = pool.submit(blas_threads).result()
    assert in_worker and all(n == 1 for n in in_worker)
