import helpers  # noqa: F401  (puts the project on sys.path before any test file imports it)
import pytest
import torch


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    torch.set_num_threads(2)
