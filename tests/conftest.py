"""Suite-wide setting: CROWDFM_TEST_THREADS=N runs torch at N intra-op threads (`.ci/run` runs the suite at 1
and at 2, so that no test depends on the thread count)."""

import os

_threads = os.environ.get("CROWDFM_TEST_THREADS")
if _threads:
    import torch

    torch.set_num_threads(int(_threads))
