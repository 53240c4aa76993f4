"""The thread rules of a planning process (crowdfm.threads)."""

import pytest

from crowdfm.errors import ConfigError
from crowdfm.threads import cycle_split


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
