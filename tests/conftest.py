"""Test session set-up: offline, headless, and one compute thread per pytest worker (CI: 2 workers, 2 cores)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
if "PYTEST_XDIST_WORKER" in os.environ:
    # Two pytest workers on two cores: one compute thread each (inherited by the subprocesses tests start).
    os.environ.setdefault("OMP_NUM_THREADS", "1")


import pytest  # noqa: E402  (after the environment set-up above)


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    """A `fixtures.segments_dataset` (real rollouts with label / intervention segments), one per test module."""
    from fixtures import segments_dataset

    return segments_dataset(tmp_path_factory.mktemp("ds") / "dagger")


#: The longest test files, longest first (`--durations=0`, 2 workers: 183, 145, 66, 51, 51, 49, 44, 39 s), handed out
#: first: pytest-xdist gives whole files (`--dist loadfile`) to the two workers in collection order, and a long file
#: started last would keep one worker busy alone at the end.
SLOW_FILES_FIRST = ("test_readme.py", "test_loop.py", "test_adoption.py", "test_benchmarks.py", "test_recorder.py",
                    "test_integrity.py", "test_residual.py", "test_rollout.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOW_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the order within a file is kept


@pytest.fixture(autouse=True)
def _root_logging_restored():
    """The root logger's handlers and level as they were before each test. LeRobot's trainer (`init_logging`)
    replaces them with a handler on the `sys.stderr` of that moment, under `capsys` a buffer closed when the test
    ends: a later test in the same worker would log into it and find "--- Logging error ---" in its own stderr."""
    import logging

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)
