"""The only place that re-implements, patches or hooks into LeRobot 0.6.1 internals.

Everything else in lerobot-dagger uses LeRobot's public API (`LeRobotDataset`, `lerobot_train.train`, policy
factories, processors). The modules here depend on private details of exactly one LeRobot version, so importing
this package checks it and refuses any other with a message saying what to install:

* `stats`: episode statistics, bit-identical to `compute_episode_stats` (vectorised);
* `writer`: the direct episode writer (LeRobot's `save_episode` files without its per-episode HF `Dataset`),
  writer rotation, the `embed_images` shortcut, LeRobot's JSON layout;
* `trainer`: the hooks into `lerobot.scripts.lerobot_train` (dataset view, sampler, loss, processors);
* `dataset_fixes`: repairs after LeRobot's `aggregate_datasets` / `delete_episodes` (meta pointers, NaN → null);
* `sampling`: stochastic action chunks (ACT's dropout active, diffusion's sampling) for doubt estimates;
* `policy_config`: a saved policy's config parsed as `PreTrainedConfig.from_pretrained` does, without its stray
  temporary file.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

#: The LeRobot release these modules were written against (`pyproject.toml` pins it).
LEROBOT_VERSION = "0.6.1"


def check_lerobot_version(found: str | None = None) -> None:
    """Raise `ImportError` unless the installed LeRobot (or `found`) is `LEROBOT_VERSION`."""
    if found is None:
        try:
            found = version("lerobot")
        except PackageNotFoundError:
            found = "none"
    if found != LEROBOT_VERSION:
        raise ImportError(
            f"lerobot-dagger needs lerobot=={LEROBOT_VERSION} (its writer, stats and trainer hooks use internals of "
            f"that release); found lerobot {found}. Install it with: pip install 'lerobot=={LEROBOT_VERSION}'"
        )


check_lerobot_version()
