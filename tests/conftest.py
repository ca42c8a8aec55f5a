"""Shared pytest set-up: the ``slow`` marker (run with ``--runslow``), free ports, GPU skip, a private cache,
one OpenMP thread per pytest-xdist worker.

Shared test helpers (services, taps, rig descriptions) live in ``tests/helpers.py``; no test
module imports another.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

from powerbeam.launcher import free_ports as pick_ports


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--runslow", action="store_true", default=False, help="also run heavy tests marked slow (minutes to hours)"
    )


def _xdist_workers(config: pytest.Config) -> int:
    """How many pytest-xdist workers this process starts: 0 in a worker, in a serial run and without xdist."""
    return 0 if hasattr(config, "workerinput") else int(getattr(config.option, "numprocesses", 0) or 0)


def pytest_configure(config: pytest.Config) -> None:
    # pytest-xdist's workers (``-n auto`` in pyproject.toml: one per core) share the cores: one OpenMP thread each
    # for torch (and the services they start), or two workers' thread pools spin against each other (measured on
    # 2 cores: 470 s with torch's default threads, 326 s with one, 523 s serial). Set before any worker starts.
    workers = _xdist_workers(config)
    if workers > 1:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
    # A cache of the session's own (FFTW wisdom, J_vac optima), inherited by every child process:
    # no test may pass or fail because of files an earlier run left in the home directory.
    # Under pytest-xdist the workers make one each, not the process that starts them: two workers planning the
    # same FFT shape at once can measure different plans (different last bits), and a test's child processes
    # must load the plan its own process made.
    if not workers and "POWERBEAM_TEST_CACHE" not in os.environ:  # a nested pytest (slow fuzz) shares its parent's
        path = tempfile.mkdtemp(prefix="powerbeam-test-cache-")
        config._powerbeam_cache = path  # type: ignore[attr-defined]
        os.environ["POWERBEAM_CACHE"] = path
        os.environ["POWERBEAM_TEST_CACHE"] = path
    # A sweep must not go to a cluster the developer's shell points at (Ray's own variable).
    os.environ.pop("RAY_ADDRESS", None)


def pytest_unconfigure(config: pytest.Config) -> None:
    path = getattr(config, "_powerbeam_cache", None)
    if path:
        shutil.rmtree(path, ignore_errors=True)
        os.environ.pop("POWERBEAM_TEST_CACHE", None)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    skip_slow = pytest.mark.skip(reason="slow test: run with --runslow")
    try:
        import torch

        has_cuda = torch.cuda.is_available()
    except Exception:
        has_cuda = False
    skip_gpu = pytest.mark.skip(reason="needs a CUDA GPU")
    for item in items:
        if "slow" in item.keywords and not config.getoption("--runslow"):
            item.add_marker(skip_slow)
        if "gpu" in item.keywords and not has_cuda:
            item.add_marker(skip_gpu)
    if hasattr(config, "workerinput"):
        # Under pytest-xdist the longest work first (the Ray modules, in-process runs, services), so no worker
        # starts a minute-long test while the other runs out of tests. Every worker sorts alike (xdist checks).
        def rank(item: pytest.Item) -> int:
            if item.get_closest_marker("xdist_group"):
                return 0
            return 1 if "long" in item.keywords else 2 if "hil" in item.keywords else 3

        items.sort(key=rank)


@pytest.fixture
def one_torch_thread():
    """One torch thread (the AI controller's small ops gain nothing from more), restored afterwards."""
    import torch  # on use: most tests never load it

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def free_port() -> int:
    """A TCP port on 127.0.0.1, free a moment ago and outside the ephemeral range (powerbeam.launcher.free_ports)."""
    return pick_ports(1)[0]


@pytest.fixture
def free_ports():
    """Factory of distinct free loopback ports (outside the ephemeral range, distinct within the test)."""
    taken: set[int] = set()

    def make(n: int = 1) -> list[int]:
        return pick_ports(n, taken)

    return make
