import os

import helpers  # puts the project on sys.path before any test file imports it
import pytest
import torch

# The suite runs in 2 pytest-xdist workers (pyproject's addopts), one torch thread each, on 2 cores,
# and so do the subprocesses a worker starts; without workers (`-n 0`), two threads. OMP_NUM_THREADS
# overrides both, for a suite run beside a long experiment: oversubscribed cores slow both 10-80x.
if "PYTEST_XDIST_WORKER" in os.environ:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
THREADS = int(os.environ.get("OMP_NUM_THREADS", "2"))


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    torch.set_num_threads(THREADS)


# Runs that several test files read. Each is made once per session; a test that changes one works on
# a copy of it.


@pytest.fixture(scope="session")
def point_without_oracle(tmp_path_factory):
    """`bmrl run point --preset smoke --no-oracle`: the folder and what the command printed."""
    out = tmp_path_factory.mktemp("point") / "no-oracle"
    result = helpers.invoke("run", "point", "--preset", "smoke", "--no-oracle", "--out", out)
    assert result.exit_code == 0, result.output
    return out, result.output


@pytest.fixture(scope="session")
def halfcheetah_smoke(tmp_path_factory):
    """halfcheetah `--mdps 4` on the smoke preset in 2 groups, serial, at one thread: the run of
    BCQ teachers that test_pipeline reads and the one test_groups compares the Ray engine's with."""
    out = tmp_path_factory.mktemp("hc") / "hc"
    with helpers.one_thread():
        result = helpers.invoke("run", "halfcheetah", "--mdps", "4", "--preset", "smoke", "--groups", "2",
                                "--out", out)
    assert result.exit_code == 0, result.output
    return out, result.output
