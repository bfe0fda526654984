import os

import helpers  # noqa: F401  (puts the project on sys.path before any test file imports it)
import pytest
import torch

# Two threads (this machine's cores) unless OMP_NUM_THREADS says otherwise: a suite run beside a
# long experiment must not oversubscribe the cores, which slows both 10-80x.
THREADS = int(os.environ.get("OMP_NUM_THREADS", "2"))


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    torch.set_num_threads(THREADS)
