"""Suite-wide settings: CROWDFM_TEST_THREADS=N runs torch at N intra-op threads (`.ci/run` runs the suite at 1
and at 2, so that no test depends on the thread count); HYPOTHESIS_PROFILE=ci (set by `.ci/run`) makes the
property tests draw the same examples on every run, so that a CI result depends on the code only (run without it
locally to explore new examples; a failure found there becomes an @example)."""

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

_threads = os.environ.get("CROWDFM_TEST_THREADS")
if _threads:
    import torch

    torch.set_num_threads(int(_threads))


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def ray_local():
    """One local Ray instance of two CPUs for every Ray test of the session (Ray's start takes ~17 s on two cores,
    much more on loaded ones); skipped when Ray is not installed."""
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'crowdfm[ray]'): the Ray path is untested")
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False)
    yield ray
    if started:
        ray.shutdown()
