"""Test session set-up: offline, headless, and small thread pools (the CI machine has 2 cores)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


import pytest  # noqa: E402  (after the environment set-up above)


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    """A `fixtures.segments_dataset` (real rollouts with label / intervention segments), one per test module."""
    from fixtures import segments_dataset

    return segments_dataset(tmp_path_factory.mktemp("ds") / "dagger")
